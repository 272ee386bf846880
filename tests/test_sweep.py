"""The sweep engine and sweep files: identical rows on every backend, failures recorded, transient failures retried,
resume after a kill, a loopback-only local Ray, and one clear error per bad sweep file.

One local Ray instance serves the whole module (starting one costs seconds); a subprocess test covers the command
starting and stopping its own.
"""

from __future__ import annotations

import csv
import ipaddress
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest
from sweep_tasks import _crash_once, _flaky, _power

from marl_isac.cli import main
from marl_isac.config import load_scenario, scenario_from_dict, scenario_to_dict
from marl_isac.errors import ConfigError
from marl_isac.experiments.reproduction import scripted_task
from marl_isac.experiments.sweep import (
    WORKERS_PER_CPU,
    SweepError,
    Task,
    check_shared_dirs,
    max_workers,
    ray_session,
    ray_temp_dir,
    run_sweep,
    unwrap,
)
from marl_isac.experiments.sweepfile import load_sweep, result_rows, run_sweep_file, tasks

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# a SAC small enough to train for real within two 60-slot episodes (updates start after one episode)
SMALL_SAC = """kind = "sac"
action = "velocity"
[sac]
hidden = 32
layers = 2
batch_size = 32
buffer_size = 5000
warmup_steps = 60
"""
FOUR_TRIALS = """name = "four"
episodes = 2
eval_episodes = 1
[grid]
uav.power_dbm = [33, 40]
agent = ["straight_line", "small_sac.toml"]
"""


def _write_sweep(tmp: Path, text: str, name: str = "sweep.toml") -> Path:
    (tmp / "small_sac.toml").write_text(SMALL_SAC)
    path = tmp / name
    path.write_text(text)
    return path


def _config_and_metrics(rows: list[dict]) -> list[dict]:
    """The rows without the wall time (the only column allowed to differ between backends)."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]


# --------------------------------------------------------------------------------------- Ray helpers
def _is_loopback_v4(ip: str) -> bool:
    addr = ipaddress.ip_address(ip)
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return str(addr) == "127.0.0.1"


def _ray_listeners(temp_dir: Path) -> list[tuple[str, str, int]]:
    """Listening sockets of this process (the driver's core worker), its descendants (GCS, raylet, workers,
    agents) and any process whose command line mentions the session's temp dir."""
    me = psutil.Process()
    procs = {p.pid: p for p in me.children(recursive=True)}
    for p in psutil.process_iter(["cmdline"]):
        if str(temp_dir) in " ".join(p.info["cmdline"] or []):
            procs.setdefault(p.pid, p)
    procs[me.pid] = me
    out = []
    for p in procs.values():
        try:
            name = p.name()
            out += [(name, c.laddr.ip, c.laddr.port) for c in p.net_connections(kind="inet")
                    if c.status == psutil.CONN_LISTEN]
        except psutil.NoSuchProcess:  # an idle worker that exited meanwhile
            continue
    return out


def _short_dir() -> Iterator[Path]:
    """A fresh directory right below the system's temp dir, removed afterwards: Ray's Unix sockets below a temp dir
    need it short (sweep.MAX_RAY_TEMP_CHARS), and pytest's own (with pytest-xdist's popen-gwN level) can be longer."""
    path = Path(tempfile.mkdtemp(prefix="ray-"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def short_tmp() -> Iterator[Path]:
    yield from _short_dir()


@pytest.fixture(scope="module")
def ray_temp() -> Iterator[Path]:
    yield from _short_dir()


@pytest.fixture(scope="module")
def ray_local(ray_temp: Path):
    """One local Ray instance for the module (ray_session, as run_sweep starts it); its workers can import the
    tests' modules (sweep_tasks, for the crash test)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("PYTHONPATH", os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep))
        with ray_session(temp_dir=ray_temp, num_cpus=2) as ray:
            yield ray


# --------------------------------------------------------------------------------------- the engine
def test_unknown_backend_and_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="backend = 'slurm': must be one of serial, process, ray"):
        run_sweep([Task(_power, {"base": 2, "exponent": 2})], backend="slurm")
    with pytest.raises(ValueError, match="retries = -1: must be an integer >= 0"):
        run_sweep([], retries=-1)
    for cpus in (0, 100_000):  # 100,000 threads crashed the worker
        with pytest.raises(ValueError, match=rf"cpus = {cpus}: must be an integer in \[1, 256\]"):
            Task(_power, {"base": 2, "exponent": 2}, cpus=cpus)
    limit = max_workers()
    assert limit == WORKERS_PER_CPU * os.cpu_count()
    for workers in (0, limit + 1, 10**9, True, 2.0):
        with pytest.raises(ValueError, match=rf"workers = {workers!r}: must be an integer in \[1, {limit}\]"):
            run_sweep([Task(_power, {"base": 2, "exponent": 2})], backend="process", workers=workers)


@pytest.mark.parametrize("backend", ["serial", "process"])
def test_results_in_order_and_a_failure_is_recorded(backend: str) -> None:
    bases = [3, 1, -2, 4, 0]
    results = run_sweep([Task(_power, {"base": b, "exponent": 3}, name=f"b{b}") for b in bases], backend=backend,
                        workers=2)
    assert [r.name for r in results] == [f"b{b}" for b in bases]
    assert [r.value for r in results if r.ok] == [27, 1, 64, 0]
    bad = results[2]
    assert bad.status == "failed" and bad.value is None and bad.attempts == 1  # not transient: no retry
    assert bad.error == "ValueError: base = -2: negative (second line)"
    with pytest.raises(SweepError, match=r"1 of 5 trials failed: b-2: ValueError: base = -2"):
        unwrap(results)
    assert run_sweep([], backend=backend) == []


def test_transient_failures_are_retried(tmp_path: Path) -> None:
    flaky = run_sweep([Task(_flaky, {"marker": str(tmp_path / "flaky")})], backend="serial")[0]
    assert (flaky.status, flaky.value, flaky.attempts) == ("ok", "ok", 2)
    # a worker killed under its task breaks the pool: a fresh pool reruns it, with the task's thread limit
    crashed = run_sweep([Task(_crash_once, {"marker": str(tmp_path / "crash")}, cpus=2),
                         Task(_power, {"base": 5, "exponent": 2})], backend="process", workers=2)
    assert crashed[0].ok and crashed[0].value == 202 and crashed[0].attempts == 2
    assert crashed[1].value == 25
    no_retry = run_sweep([Task(_crash_once, {"marker": str(tmp_path / "crash2")})], backend="process", workers=1,
                         retries=0)[0]
    assert no_retry.status == "failed" and "worker process died" in no_retry.error and "\n" not in no_retry.error
    # retry_on names what counts as transient: a ValueError is retried when listed, a ConnectionError not
    negative = Task(_power, {"base": -1, "exponent": 2})
    assert run_sweep([negative], backend="serial", retries=2, retry_on=(ValueError,))[0].attempts == 3
    strict = run_sweep([Task(_flaky, {"marker": str(tmp_path / "flaky2")})], backend="process", workers=1,
                       retry_on=())[0]
    assert (strict.status, strict.attempts) == ("failed", 1) and strict.error.startswith("ConnectionError")


def test_ray_temp_dir_follows_ray_tmpdir_and_must_be_short(short_tmp: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    tmp_path = short_tmp
    monkeypatch.setenv("RAY_TMPDIR", str(tmp_path))
    assert ray_temp_dir() == tmp_path.resolve() / "ray"
    assert ray_temp_dir(tmp_path / "r") == tmp_path.resolve() / "r"
    with pytest.raises(SweepError, match=r"is \d+ characters long: .* at most 43"):
        ray_temp_dir(tmp_path / ("x" * 60))


def test_store_resumes_and_refuses_to_overwrite(tmp_path: Path) -> None:
    ts = [Task(_power, {"base": b, "exponent": 2}, name=str(b)) for b in range(4)]
    first = run_sweep(ts[:2], backend="serial", store=tmp_path)
    assert len(list(tmp_path.glob("*.json"))) == 2 and not any(r.resumed for r in first)
    with pytest.raises(FileExistsError, match="resume it"):
        run_sweep(ts, backend="serial", store=tmp_path)
    again = run_sweep(ts, backend="serial", store=tmp_path, resume=True)
    assert [r.resumed for r in again] == [True, True, False, False]
    assert [r.value for r in again] == [0, 1, 4, 9]


def test_scripted_evaluations_are_identical_across_backends() -> None:
    paper = scenario_to_dict(load_scenario("paper"))
    ts = [Task(scripted_task, dict(scenario=paper, beamformer=bf, policy="straight_line", episodes=1, seed=3))
          for bf in ("exact", "off")]
    serial = unwrap(run_sweep(ts, backend="serial"))
    assert serial == unwrap(run_sweep(ts, backend="process", workers=2))
    assert serial[0]["crb"][0] < 0.9 * serial[1]["crb"][0]


# --------------------------------------------------------------------------------------- Ray
def test_run_sweep_starts_a_private_loopback_ray_and_stops_it(tmp_path_factory: pytest.TempPathFactory,
                                                              monkeypatch: pytest.MonkeyPatch, short_tmp: Path) -> None:
    """Before the module's shared instance exists: run_sweep starts its own and shuts it down."""
    import ray

    assert not ray.is_initialized(), "this test must run before the module's shared Ray instance starts"
    home, ray_tmp = tmp_path_factory.mktemp("home"), short_tmp  # short: Ray's sockets
    monkeypatch.setenv("HOME", str(home))
    before = dict(os.environ)
    older = {p.pid for p in psutil.Process().children(recursive=True)}  # e.g. multiprocessing's resource tracker
    seen: list[tuple[str, str, int]] = []
    pids: list[int] = []

    def look(index: int, result) -> None:
        if not seen:
            seen.extend(_ray_listeners(ray_tmp))
            pids.extend(p.pid for p in psutil.Process().children(recursive=True) if p.pid not in older)

    paper = scenario_to_dict(load_scenario("paper"))
    ts = [Task(scripted_task, dict(scenario=paper, beamformer="off", policy="straight_line", episodes=1, seed=s))
          for s in range(3)]
    res = run_sweep(ts, backend="ray", workers=1, temp_dir=ray_tmp, on_result=look)
    assert [r.status for r in res] == ["ok"] * 3
    assert {"gcs_server", "raylet"} <= {n for n, _, _ in seen}
    assert all(_is_loopback_v4(ip) for _, ip, _ in seen), seen
    assert not ray.is_initialized() and dict(os.environ) == before  # disconnected, environment restored
    alive = [p for p in pids if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]
    assert pids and alive == [], f"Ray processes still running after the sweep: {alive}"
    assert any(ray_tmp.glob("session_*")), "the session's files belong under temp_dir"
    assert list(home.iterdir()) == [], "nothing (no ~/.ray/auth_token) written in HOME"


def test_four_trials_identical_on_every_backend_and_ray_listens_on_loopback_only(
        tmp_path: Path, ray_local, ray_temp: Path) -> None:
    spec = load_sweep(_write_sweep(tmp_path, FOUR_TRIALS))
    ts = tasks(spec)
    assert len(ts) == 4
    rows = {b: result_rows(spec, run_sweep(ts, backend=b, workers=2)) for b in ("serial", "process")}
    seen: list[tuple[str, str, int]] = []

    def look(index: int, result) -> None:  # while the other trials still run on Ray's workers
        if not seen:
            seen.extend(_ray_listeners(ray_temp))

    rows["ray"] = result_rows(spec, run_sweep(ts, backend="ray", on_result=look))
    for r in rows["serial"]:
        assert r["status"] == "ok", r
        assert 1e-5 < r["crb_time_avg"] < 1e-2
    assert _config_and_metrics(rows["process"]) == _config_and_metrics(rows["serial"])
    assert _config_and_metrics(rows["ray"]) == _config_and_metrics(rows["serial"])
    # the trained SAC differs from the shortest path (so the comparison covers real training)
    assert rows["serial"][1]["crb_time_avg"] != rows["serial"][0]["crb_time_avg"]
    names = {n for n, _, _ in seen}
    assert {"gcs_server", "raylet"} <= names and len(seen) >= 4, seen
    outside = [s for s in seen if not _is_loopback_v4(s[1])]
    assert not outside, f"listening beyond 127.0.0.1: {outside}"


def test_a_trial_that_raises_is_recorded_and_the_others_finish_on_ray(ray_local) -> None:
    """(serial and process: test_results_in_order_and_a_failure_is_recorded)"""
    paper = scenario_to_dict(load_scenario("paper"))
    good = dict(scenario=paper, beamformer="off", seed=0, episodes=1, eval_episodes=1)
    specs = ['kind = "straight_line"', 'kind = "straight_line"\npower_fraction = 0.5', 'kind = "warp_drive"',
             'kind = "hover_at"\npoint = [25.0, 25.0]']
    from marl_isac.experiments.sweepfile import run_trial

    ts = [Task(run_trial, good | {"agent_spec": s}, name=f"t{i}") for i, s in enumerate(specs)]
    res = run_sweep(ts, backend="ray")
    assert [r.status for r in res] == ["ok", "ok", "failed", "ok"]
    assert res[2].error.startswith("ConfigError: ") and "kind = 'warp_drive'" in res[2].error
    assert res[2].attempts == 1 and "\n" not in res[2].error
    assert [r.value for r in res if r.ok] == [ts[i]() for i in (0, 1, 3)]  # what the trials give in this process


def test_ray_retries_a_crashed_worker_and_limits_threads(tmp_path: Path, ray_local) -> None:
    res = run_sweep([Task(_crash_once, {"marker": str(tmp_path / "m")}, cpus=2)], backend="ray")[0]
    assert res.ok and res.attempts == 2 and res.value == 202


def test_shared_dirs_must_be_absolute_and_visible_from_every_node(tmp_path: Path, ray_local) -> None:
    with pytest.raises(SweepError, match="must be an absolute path"):
        check_shared_dirs(ray_local, ["runs/relative"])

    check_shared_dirs(ray_local, [tmp_path / "runs"])  # one node: it sees the driver's files
    assert list((tmp_path / "runs").iterdir()) == []  # the markers are cleaned up


def test_cli_on_an_existing_cluster_by_address(tmp_path: Path, ray_local) -> None:
    address = ray_local.get_runtime_context().gcs_address
    sweep = _write_sweep(tmp_path, FOUR_TRIALS.replace('"small_sac.toml"', '"hover_at_centre.toml"').replace(
        "[33, 40]", "[36]"))
    (tmp_path / "hover_at_centre.toml").write_text('kind = "hover_at"\npoint = [25.0, 25.0]\n')
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "marl_isac.cli", "sweep", str(sweep), "--address", address,
                           "--out", str(out), "--no-progress"], capture_output=True, text=True, timeout=300,
                          cwd=tmp_path)  # the session's token travels in this process's environment
    assert proc.returncode == 0, proc.stderr[-2000:]
    with (out / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["agent"], r["status"]) for r in rows] == [("straight_line", "ok"), ("hover_at_centre.toml", "ok")]


# --------------------------------------------------------------------------------------- the command
def test_killed_sweep_resumes_and_reruns_only_unfinished_trials(tmp_path: Path) -> None:
    text = """name = "kill"
eval_episodes = 6
[grid]
uav.power_dbm = [33, 36, 38, 40]
agent = ["straight_line"]
"""
    sweep = _write_sweep(tmp_path, text)
    out = tmp_path / "out"
    store = out / "trials"
    proc = subprocess.Popen([sys.executable, "-m", "marl_isac.cli", "sweep", str(sweep), "--backend", "serial",
                             "--out", str(out), "--no-progress"], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while not list(store.glob("*.json")) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = {p: p.read_bytes() for p in store.glob("*.json")}
    assert 1 <= len(finished) < 4, f"{len(finished)} trials finished before the kill"
    assert not (out / "results.csv").exists()
    assert main(["sweep", str(sweep), "--out", str(out), "--backend", "serial", "--no-progress"]) == 2  # no --resume
    _, results, _ = run_sweep_file(sweep, out=out, backend="serial", resume=True)
    assert sum(r.resumed for r in results) == len(finished)
    assert {p: p.read_bytes() for p in finished} == finished  # finished trials were not rerun
    assert len(list(store.glob("*.json"))) == 4
    _, fresh, _ = run_sweep_file(sweep, out=tmp_path / "fresh", backend="serial")
    with (out / "results.csv").open() as a, (tmp_path / "fresh" / "results.csv").open() as b:
        assert _config_and_metrics(list(csv.DictReader(a))) == _config_and_metrics(list(csv.DictReader(b)))
    assert (out / "sweep.png").read_bytes()[:8] == PNG_MAGIC


BASE = '[grid]\nagent = ["straight_line"]\n'


@pytest.mark.parametrize(("text", "field"), [
    ('episodez = 3\n' + BASE, "unknown key 'episodez'"),
    ("name = 'x'\n[grid]\n", "grid is empty"),
    ("name = 'x'\n", "grid is empty"),
    ('[grid]\nuav.power_dbm = [33]\n', "grid.agent is missing"),
    (BASE + "seed = []\n", "grid.seed = []: must be a non-empty list"),
    (BASE + "seed = [1, 1]\n", "grid.seed = [1, 1]: values must be distinct"),
    (BASE + "seed = [-1]\n", "grid.seed = -1: must be an integer >= 0"),
    (BASE + 'uav.power_dbm = ["x"]\n', "grid.uav.power_dbm = 'x'"),
    (BASE + "uav.power_dbm = [400]\n", "grid.uav.power_dbm = 400"),
    (BASE + "uav.powr_dbm = [33]\n", "grid.uav.powr_dbm"),
    (BASE + 'beamformer = ["maximal"]\n', "grid.beamformer = 'maximal'"),
    ('[grid]\nagent = ["no_such_agent"]\n', "grid.agent = 'no_such_agent'"),
    ('[grid]\nagent = ["sac"]\nbeamformer = ["mrt_power"]\n', "grid.agent = 'sac'"),
    ('episodes = 0\n' + BASE, "episodes = 0: must be an integer in [1, 100000]"),
    ('episodes = 1000000000000\n' + BASE, "episodes = 1000000000000: must be an integer in [1, 100000]"),
    ('cpus = 100000\n' + BASE, "cpus = 100000: must be an integer in [1, 256]"),  # was a segfault
    ('name = "a\\nb"\n' + BASE, "name = 'a\\nb': must be a name of 1 to 64 letters, digits"),
    # checked at load (they failed only when their trial ran)
    ('[grid]\nagent = ["bs_fixed"]\n', "grid.agent = 'bs_fixed': kind = 'bs_fixed' drives the BS"),
    ('[grid]\nagent = ["straight_line"]\nbeamformer = ["sdr"]\n"uav.antennas" = [64]\n',
     "uav[0].antennas = 64: must be at most 32 with grid.beamformer = 'sdr'"),
    ('eval_episodes = 20000\n' + BASE, "eval_episodes = 20000: must be an integer in [1, 10000]"),
    (BASE + 'beamformer.kind = ["mrt"]\n', "grid.beamformer.kind"),
    ('env = "nowhere"\n' + BASE, "scenario = 'nowhere'"),
    ('[set]\nradio.sinr_threshold_db = "high"\n' + BASE, "radio.sinr_threshold_db"),
    (BASE + '[plot]\nx = "uav.altitude_m"\n', "plot.x = 'uav.altitude_m'"),
    (BASE + '[plot]\nmetric = "reward"\n', "plot.metric = 'reward'"),
])
def test_bad_sweep_files_give_one_error_naming_the_field(tmp_path: Path, text: str, field: str,
                                                         capsys: pytest.CaptureFixture) -> None:
    path = _write_sweep(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_sweep(path)
    message = str(info.value)
    assert field in message and "\n" not in message, message
    assert main(["sweep", str(path), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and field in err


def test_the_documented_sweep_file_is_valid(tmp_path: Path) -> None:
    doc = (ROOT / "docs" / "sweeps.md").read_text()
    block = doc.split("```toml\n", 1)[1].split("```", 1)[0]
    spec = load_sweep(_write_sweep(tmp_path, block))
    assert spec.grid == {"uav.power_dbm": [33, 40], "agent": ["straight_line", "sac"], "beamformer": ["exact"],
                         "seed": [0, 1]}
    assert scenario_from_dict(spec.base).radio.sinr_threshold_db == 10.0


def test_example_sweep_file_is_valid() -> None:
    spec = load_sweep(ROOT / "examples" / "sweep.toml")
    assert len(tasks(spec)) == 8
    assert spec.columns == ["uav.power_dbm", "agent", "beamformer", "seed"] and spec.plot_x == "uav.power_dbm"
