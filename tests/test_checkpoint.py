"""Checkpoints and run directories under hostile conditions: tampered, corrupted and foreign checkpoint files, two
trainings on one directory, SIGKILL during a save, read-only directories and a full disk."""

from __future__ import annotations

import builtins
import ctypes
import errno
import json
import math
import os
import pickle
import re
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_isac import checkpoint as ckpt
from marl_isac.cli import main
from marl_isac.config import load_scenario
from marl_isac.train import RunDirError, Trainer, make_envs, open_run, start_run

ROOT = Path(__file__).resolve().parents[1]
TINY_SAC = """kind = "sac"
action = "velocity"
[sac]
hidden = 32
warmup_steps = 60
batch_size = 32
buffer_size = 2000
"""


@pytest.fixture()
def spec(tmp_path: Path) -> str:
    p = tmp_path / "tiny_sac.toml"
    p.write_text(TINY_SAC)
    return str(p)


@pytest.fixture()
def one_thread() -> Iterator[None]:
    """Trainers in this process and in child processes use one torch thread (identical float reductions)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg", "RERUN_ANALYTICS": "0"}


def _one_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert "Traceback" not in text
    return lines[0]


# ----------------------------------------------------------------------------------------------- the format
def test_tensors_and_json_round_trip_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    rng.random(3)
    gen = torch.Generator().manual_seed(11)
    torch.rand(5, generator=gen)
    state = {"counts": [0, 2**64 + 1, -3], "x": 0.1 + 0.2, "tiny": 5e-324, "flag": True, "none": None,
             "name": "ü", "rng": rng.bit_generator.state, "gen": gen.get_state(),
             "nested": {"w": [torch.arange(6.0).view(2, 3)[:, 1:], torch.zeros(0, 4)], "t": (1, 2)}}
    path = tmp_path / "c.pt"
    ckpt.write_checkpoint(path, "test", state)
    back = ckpt.read_checkpoint(path, "test")
    assert back["counts"] == [0, 2**64 + 1, -3] and back["x"] == 0.1 + 0.2 and back["tiny"] == 5e-324
    assert back["flag"] is True and back["none"] is None and back["name"] == "ü" and back["nested"]["t"] == [1, 2]
    assert torch.equal(back["nested"]["w"][0], torch.tensor([[1.0, 2.0], [4.0, 5.0]]))
    assert back["nested"]["w"][1].shape == (0, 4)
    # the generators continue exactly where the saved ones were
    rng2, gen2 = np.random.default_rng(0), torch.Generator()
    ckpt.set_numpy_state(rng2, back["rng"], "rng")
    ckpt.set_torch_state(gen2, back["gen"], "gen")
    np.testing.assert_array_equal(rng.random(4), rng2.random(4))
    assert torch.equal(torch.rand(4, generator=gen), torch.rand(4, generator=gen2))
    # a view is stored without the rest of its storage
    big = torch.zeros(1_000_000)
    ckpt.write_checkpoint(path, "test", {"v": big[:10]})
    assert path.stat().st_size < 100_000
    for bad in ({"x": math.nan}, {"x": math.inf}, {"x": object()}, {1: 2}, {"x": np.zeros(3)}):
        with pytest.raises(TypeError):
            ckpt.write_checkpoint(tmp_path / "bad.pt", "test", bad)
    assert not (tmp_path / "bad.pt").exists() and not list(tmp_path.glob(".*.tmp"))


class _Payload:
    """A pickle whose loading opens (creates) a marker file: what an attacker's ``__reduce__`` would do."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple:
        return (builtins.open, (self.marker, "w"))


@pytest.fixture(scope="module")
def empty_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A paper run with a checkpoint at episode 0 (no training)."""
    d = tmp_path_factory.mktemp("base")
    spec = d / "tiny_sac.toml"
    spec.write_text(TINY_SAC)
    with start_run(d / "run", [load_scenario("paper")], "exact", {"uav": str(spec)}, seed=1, eval_every=0) as t:
        t.fit(0, progress=False)
    return d / "run"


def _copy_run(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for name in ("run.json", "checkpoint.pt"):
        shutil.copy(src / name, dst / name)
    return dst


@pytest.mark.parametrize("how", ["bare pickle", "inside a torch checkpoint"])
def test_a_tampered_checkpoint_is_refused_and_its_payload_never_runs(
        tmp_path: Path, empty_run: Path, how: str, capsys: pytest.CaptureFixture) -> None:
    marker = tmp_path / "marker"
    # the payload is live: an ordinary unpickler runs it
    pickle.loads(pickle.dumps(_Payload(marker)))
    assert marker.exists()
    marker.unlink()
    run = _copy_run(empty_run, tmp_path / "run")
    path = run / "checkpoint.pt"
    if how == "bare pickle":
        path.write_bytes(pickle.dumps(_Payload(marker)))
    else:
        obj = torch.load(path, weights_only=True)
        obj["kind"] = _Payload(marker)
        torch.save(obj, path)
    with pytest.raises(ckpt.CheckpointError, match="checkpoint.pt"):
        ckpt.read_checkpoint(path, "trainer")
    for argv in (["evaluate", "--checkpoint", str(run), "--episodes", "1"],
                 ["train", "--resume", "--out", str(run), "--episodes", "1", "--no-progress"]):
        assert main(argv) == 2
        line = _one_line(capsys.readouterr().err)
        assert str(path) in line
        assert ("refused" in line) if how != "bare pickle" else ("never loaded" in line)
    assert not marker.exists()


def _edit(path: Path, change: Callable[[dict, dict], None]) -> None:
    """Rewrite a checkpoint with ``change(obj, meta)`` applied to its top-level mapping and its parsed meta (the
    edited meta is written back unless ``change`` replaced ``obj["meta"]`` itself)."""
    obj = torch.load(path, weights_only=True)
    original = obj["meta"]
    meta = json.loads(original)
    change(obj, meta)
    if obj.get("meta") is original:
        obj["meta"] = json.dumps(meta)
    torch.save(obj, path)


def _set(meta: dict, keys: str, value: object) -> None:
    node = meta
    parts = keys.split("/")
    for k in parts[:-1]:
        node = node[int(k)] if isinstance(node, list) else node[k]
    node[int(parts[-1]) if isinstance(node, list) else parts[-1]] = value


def _raw(data: bytes) -> Callable[[Path], None]:
    return lambda p: p.write_bytes(data)


def _torch(obj: object) -> Callable[[Path], None]:
    return lambda p: torch.save(obj, p)


def _edited(change: Callable[[dict, dict], None]) -> Callable[[Path], None]:
    return lambda p: _edit(p, change)


def _zip_archive(p: Path) -> None:
    with zipfile.ZipFile(p, "w") as z:
        z.writestr("data.pkl", b"not a pickle")


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


_LEARNER = "state/groups/uav/learner"
_BUFFER = "state/groups/uav/buffer"
CORRUPTIONS: dict[str, tuple[Callable[[Path], None], str]] = {
    "empty": (_raw(b""), "empty file"),
    "truncated": (_truncate, "not a marl-isac checkpoint"),
    "random bytes": (_raw(np.random.default_rng(0).bytes(4096)), "not a marl-isac checkpoint"),
    "zip magic then random bytes": (_raw(b"PK\x03\x04" + np.random.default_rng(1).bytes(4096)), "checkpoint"),
    "bare pickle of plain data": (_raw(pickle.dumps({"format": ckpt.FORMAT})), "never loaded"),
    "zip archive, not torch": (_zip_archive, "unreadable checkpoint"),
    "foreign torch file": (_torch({"weights": torch.zeros(3)}), "not a marl-isac checkpoint"),
    "older marl-isac format": (_torch({"episode": 1, "env_steps": 60, "groups": {}}), "older marl-isac"),
    "future version": (_edited(lambda o, m: o.update(version=99)), "version 99"),
    "another kind": (_edited(lambda o, m: o.update(kind="batched_sac")), "'batched_sac'"),
    "extra top-level entry": (_edited(lambda o, m: o.update(extra=1)), "unexpected top-level"),
    "meta not JSON": (_edited(lambda o, m: o.update(meta="{not json")), "not standard JSON"),
    "meta with NaN": (_edited(lambda o, m: o.update(
        meta=json.dumps({**m, "trainer": {**m["trainer"], "eval_every": math.nan}}))),
        "not standard JSON"),
    "tensors not a mapping": (_edited(lambda o, m: o.update(tensors=[1])), "'tensors'"),
    "missing tensor": (_edited(lambda o, m: o["tensors"].pop(f"{_LEARNER}/actor_w/0")), "not stored"),
    "wrong weight shape": (_edited(lambda o, m: o["tensors"].update(
        {f"{_LEARNER}/actor_w/0": torch.zeros(1, 99, 32)})), "actor_w.0: shape (1, 99, 32)"),
    "wrong weight dtype": (_edited(lambda o, m: o["tensors"].update(
        {f"{_LEARNER}/log_alpha": torch.zeros(1, dtype=torch.float64)})), "log_alpha"),
    "generator state not bytes": (_edited(lambda o, m: o["tensors"].update(
        {f"{_LEARNER}/noise_gens/0": torch.zeros(5056)})), "noise_gens.0"),
    "numpy generator state malformed": (_edited(lambda o, m: _set(
        m, f"{_LEARNER}/explore_rngs/0/state/state", "x")), "explore_rngs.0"),
    "numpy generator of another kind": (_edited(lambda o, m: _set(
        m, f"{_BUFFER}/rng/0/bit_generator", "MT19937")), "rng.0"),
    "buffer larger than its capacity": (_edited(lambda o, m: _set(m, f"{_BUFFER}/size", 10**6)), "size = 1000000"),
    "learner dims": (_edited(lambda o, m: _set(m, f"{_LEARNER}/obs_dim", 99)), "obs_dim = 99"),
    "learner config": (_edited(lambda o, m: _set(m, f"{_LEARNER}/config/hidden", 0)), "hidden"),
    "missing field": (_edited(lambda o, m: m["state"].pop("env_steps")), "env_steps: missing"),
    "negative counter": (_edited(lambda o, m: _set(m, "state/episode", -1)), "episode = -1"),
    "field of the wrong type": (_edited(lambda o, m: _set(m, "state/episode", "1")), "state.episode"),
    "learner state missing": (_edited(lambda o, m: m["state"]["groups"]["uav"].pop("learner")),
                              "checkpoint.pt: state.groups.uav.learner: missing"),
    "unknown learning group": (_edited(lambda o, m: _set(m, "state/groups", {"bs": {}})), "state.groups"),
    "scenario edited, hash kept": (_edited(lambda o, m: _set(m, "identity/scenarios/0/uav/0/power_dbm", 30.0)),
                                   "scenario_sha256"),
    "metrics of the wrong shape": (_edited(lambda o, m: o["tensors"].update(
        {"metrics/rows": torch.zeros(2, 3, dtype=torch.float64)})), "metrics"),
}


@pytest.mark.parametrize("case", sorted(CORRUPTIONS))
def test_a_corrupt_checkpoint_gives_one_clear_line(tmp_path: Path, empty_run: Path, case: str,
                                                   capsys: pytest.CaptureFixture) -> None:
    corrupt, named = CORRUPTIONS[case]
    run = _copy_run(empty_run, tmp_path / "run")
    corrupt(run / "checkpoint.pt")
    assert main(["evaluate", "--checkpoint", str(run), "--episodes", "1"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert line.startswith("marl-isac: error: ") and str(run / "checkpoint.pt") in line, line
    assert named in line, (named, line)
    assert main(["train", "--resume", "--out", str(run), "--episodes", "1", "--no-progress"]) == 2
    assert _one_line(capsys.readouterr().err).endswith(line.split(": error: ", 1)[1])


def test_an_intact_copy_of_the_base_run_loads(tmp_path: Path, empty_run: Path) -> None:
    """The corruption table starts from a checkpoint that is fine as it is."""
    run = _copy_run(empty_run, tmp_path / "run")
    assert open_run(run, lock=False, require_checkpoint=True).episode == 0


# ----------------------------------------------------------------------------------------------- locks and kills
# A child `marl-isac train` whose fsync of the n-th checkpoint temporary file pauses (after the file was
# written): the moment to SIGKILL it "during a save".
_PAUSING_CHILD = r"""
import os, sys, time
marker, nth = sys.argv[1], int(sys.argv[2])
real_fsync, count = os.fsync, [0]
def fsync(fd):
    try:
        name = os.path.basename(os.readlink(f"/proc/self/fd/{fd}"))
    except OSError:
        name = ""
    if name.startswith(".checkpoint.pt.") and name.endswith(".tmp"):
        count[0] += 1
        if count[0] == nth:
            open(marker, "w").close()
            time.sleep(600)
    real_fsync(fd)
os.fsync = fsync
from marl_isac.cli import main
sys.exit(main(sys.argv[3:]))
"""


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 300.0) -> None:
    t0 = time.monotonic()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"child exited with {proc.returncode}: {proc.stderr.read() if proc.stderr else ''}")
        if time.monotonic() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"{path} did not appear within {timeout} s")
        time.sleep(0.05)


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc/self/fd to spot the save")
def test_sigkill_during_a_save_then_resume_equals_an_uninterrupted_run(
        tmp_path: Path, spec: str, one_thread: None, capsys: pytest.CaptureFixture) -> None:
    out, marker = tmp_path / "run", tmp_path / "paused"
    args = ["train", "--env", "paper", "--beamformer", "exact", "--agent", f"uav={spec}", "--seed", "5",
            "--episodes", "3", "--checkpoint-every", "1", "--eval-every", "0", "--out", str(out), "--no-progress",
            "--threads", "1"]
    child = subprocess.Popen([sys.executable, "-c", _PAUSING_CHILD, str(marker), "2", *args], env=_env(),
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(marker, child)  # paused inside the save of episode 2, its temporary file written
        temps = list(out.glob(".checkpoint.pt.*.tmp"))
        assert len(temps) == 1 and temps[0].stat().st_size > 0
        # a second training on the same directory refuses at once, whatever its flags
        for argv in (args, [*args, "--force"], ["train", "--resume", "--out", str(out), "--episodes", "3",
                                                 "--no-progress"]):
            t0 = time.monotonic()
            assert main(argv) == 2
            line = _one_line(capsys.readouterr().err)
            assert "in use by another training" in line and f"pid {child.pid}" in line and str(out) in line
            assert time.monotonic() - t0 < 30.0
        with pytest.raises(RunDirError, match="in use"):
            open_run(out)
        assert open_run(out, lock=False).episode == 1  # readers need no lock: the last complete checkpoint
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
        if child.stderr:
            child.stderr.close()
    assert temps[0].exists()  # the dead writer's temporary file ...
    resumed = open_run(out, threads=1)  # ... the lock was released by the OS with the process
    assert not temps[0].exists() and resumed.removed_temp_files == temps  # ... and removed under the lock
    assert resumed.episode == 1
    resumed.fit(3, progress=False)
    resumed.close()
    full = Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": spec}, seed=5, eval_every=0, threads=1)
    full.fit(3, progress=False)
    for x, y in zip(_weights(full), _weights(resumed), strict=True):
        assert torch.equal(x, y)
    assert [(r["episode"], r["reward"], r["crb_time_avg"]) for r in full.metrics] == \
        [(r["episode"], r["reward"], r["crb_time_avg"]) for r in resumed.metrics]
    assert not list(out.glob(".*.tmp"))


def _weights(trainer: Trainer) -> list[torch.Tensor]:
    g = trainer.groups[0]
    return [*g.learner.actor_w, *g.learner.critic_w, *g.learner.target_w, g.learner.log_alpha,
            *g.learner.critic_opt.exp_avg_sq, g.buffer.state_dict()["obs"]]


def test_a_full_disk_during_a_save_fails_clearly_and_keeps_the_previous_checkpoint(
        tmp_path: Path, spec: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    real_save, calls = torch.save, [0]

    def save(obj: object, f: object, *args: object, **kwargs: object) -> None:
        calls[0] += 1
        if calls[0] == 2:  # the second checkpoint: half written, then the disk is full
            f.write(b"PK\x03\x04 partial")  # type: ignore[attr-defined]
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", save)
    out = tmp_path / "run"
    rc = main(["train", "--agent", f"uav={spec}", "--episodes", "3", "--checkpoint-every", "1", "--eval-every", "0",
               "--out", str(out), "--no-progress"])
    line = _one_line(capsys.readouterr().err)
    assert rc == 2 and str(out / "checkpoint.pt") in line and os.strerror(errno.ENOSPC) in line
    assert "previous file is intact" in line and "episode 2" in line
    assert open_run(out, lock=False).episode == 1
    assert not list(out.glob(".*.tmp"))


@pytest.mark.parametrize("existing", ["metrics.csv", "run.json", "checkpoint.pt"])
def test_a_directory_holding_any_run_file_is_not_overwritten(tmp_path: Path, spec: str, existing: str,
                                                             capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / existing).write_text("someone's results\n")
    assert main(["train", "--agent", f"uav={spec}", "--episodes", "1", "--out", str(out), "--no-progress"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert f"{out} already holds a run ({existing})" in line and "--resume" in line and "--force" in line
    assert (out / existing).read_text() == "someone's results\n"
    assert sorted(p.name for p in out.iterdir()) == sorted([existing, ".lock"])
    (tmp_path / "file").write_text("x")
    assert main(["train", "--agent", f"uav={spec}", "--episodes", "1", "--out", str(tmp_path / "file")]) == 2
    assert "is not a directory" in _one_line(capsys.readouterr().err)


# ----------------------------------------------------------------------------------------------- unwritable paths
def _without_permission_override() -> None:
    """``preexec_fn``: a root child loses CAP_DAC_OVERRIDE / CAP_DAC_READ_SEARCH at its exec (dropped from the
    bounding set), so permission bits apply to it as to any user. A no-op for other users."""
    if os.geteuid() == 0:
        libc = ctypes.CDLL(None, use_errno=True)
        for cap in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
            libc.prctl(24, cap, 0, 0, 0)  # PR_CAPBSET_DROP


def _permission_bits_apply(directory: Path) -> bool:
    probe = subprocess.run([sys.executable, "-c", f"open({str(directory / 'probe')!r}, 'w')"],
                           capture_output=True, preexec_fn=_without_permission_override)
    return probe.returncode != 0


def test_unwritable_run_directories_fail_at_once_naming_the_path(tmp_path: Path, spec: str) -> None:
    base = tmp_path / "ro"
    base.mkdir()
    dirs = (base, base / "empty", base / "run")
    try:
        shutil.copy(spec, base / "tiny_sac.toml")
        os.chmod(base / "tiny_sac.toml", 0o644)
        with start_run(base / "run", [load_scenario("paper")], "exact", {"uav": str(base / "tiny_sac.toml")},
                       seed=0):
            pass  # a run that has not saved a checkpoint yet
        (base / "empty").mkdir()
        for d in dirs:
            os.chmod(d, 0o555)
        if not _permission_bits_apply(base):
            pytest.skip("cannot make a directory read-only for a child process here")
        cases = {  # --out flags -> the path the error must name
            "existing read-only directory": (["--out", str(base / "empty")], base / "empty"),
            "new directory below a read-only one": (["--out", str(base / "new" / "run")], base / "new" / "run"),
            "resume in a read-only directory": (["--out", str(base / "run"), "--resume"], base / "run"),
        }
        for name, (flags, path) in cases.items():
            t0 = time.monotonic()
            proc = subprocess.run(
                [sys.executable, "-m", "marl_isac.cli", "train", "--agent", f"uav={base / 'tiny_sac.toml'}",
                 "--episodes", "300", "--no-progress", *flags],
                env={**_env(), "HOME": str(base)}, cwd=base, capture_output=True, text=True, timeout=300,
                preexec_fn=_without_permission_override)
            line = _one_line(proc.stderr)
            assert proc.returncode == 2, (name, proc.stderr)
            assert f"{path}: " in line and ("not writable" in line or "cannot create" in line), (name, line)
            assert time.monotonic() - t0 < 120.0  # failed before training (300 episodes take many minutes)
        assert not (base / "run" / "checkpoint.pt").exists()
    finally:
        for d in dirs:
            if d.exists():
                os.chmod(d, 0o755)  # let pytest clean up


class _FillingFile:
    """A file object over ``fh`` whose writes fail with ENOSPC once ``room`` bytes are written: a disk that fills
    during the save (what torch's zip writer meets on a full tmpfs)."""

    def __init__(self, fh: object, room: int) -> None:
        self.fh, self.room = fh, room

    def write(self, data: bytes) -> int:
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        self.room -= len(data)
        return self.fh.write(data)  # type: ignore[attr-defined]

    def __getattr__(self, name: str) -> object:
        return getattr(self.fh, name)

    def __enter__(self) -> _FillingFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.fh.close()  # type: ignore[attr-defined]


def test_a_disk_that_fills_inside_torch_save_is_one_line_and_keeps_the_checkpoint(
        tmp_path: Path, spec: str, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    """Full disk during a checkpoint: torch's zip writer turned the ENOSPC of the file's write into
    ``RuntimeError: [enforce fail at inline_container.cc:...] unexpected pos`` (a traceback). Now one line naming the
    file, the error and the free space, the previous checkpoint byte-identical, no temporary file left."""
    out = tmp_path / "run"
    assert main(["train", "--agent", f"uav={spec}", "--episodes", "1", "--checkpoint-every", "1", "--eval-every", "0",
                 "--out", str(out), "--no-progress"]) == 0
    capsys.readouterr()
    before = (out / "checkpoint.pt").read_bytes()
    real_fdopen = os.fdopen
    monkeypatch.setattr(os, "fdopen", lambda fd, *a, **k: _FillingFile(real_fdopen(fd, *a, **k), 4096))
    rc = main(["train", "--resume", "--out", str(out), "--episodes", "2", "--no-progress"])
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert err.startswith(f"resuming {out} at episode 1\n"), err
    line = _one_line(err.split("\n", 1)[1])
    assert rc == 2 and str(out / "checkpoint.pt") in line and os.strerror(errno.ENOSPC) in line, line
    assert "previous file is intact" in line and "episode 2" in line, line
    shown = re.search(r"; ([0-9.]+) (B|kB|MB|GB|TB) free on its file system\)", line)
    assert shown, line
    free = os.statvfs(out).f_bavail * os.statvfs(out).f_frsize  # what the message reported, to its rounding
    value = float(shown.group(1)) * {"B": 1, "kB": 1e3, "MB": 1e6, "GB": 1e9, "TB": 1e12}[shown.group(2)]
    assert abs(value - free) <= 0.05 * free + 1e6, (line, free)
    assert (out / "checkpoint.pt").read_bytes() == before
    assert not list(out.glob(".*.tmp"))
    assert open_run(out, lock=False).episode == 1
