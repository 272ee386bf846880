"""Rerun recorder: recordings read back equal the environment, entity layout, blueprint, CLI wiring, view --web."""

from __future__ import annotations

import os
import subprocess
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlparse

import numpy as np
import pytest

pytest.importorskip("rerun")

from rerun.chunk import RrdReader  # noqa: E402

from marl_isac.agents.scripted import FixedBeam, HoverAt, StraightLine  # noqa: E402
from marl_isac.cli import main  # noqa: E402
from marl_isac.envs.uav_isac import parallel_env  # noqa: E402
from marl_isac.evaluate import rollout  # noqa: E402
from marl_isac.viz import rerun as viz  # noqa: E402
from marl_isac.viz.rerun import RerunRecorder, view_command, web_viewer_url  # noqa: E402

SEED = 7


@pytest.fixture(scope="module", autouse=True)
def _no_analytics() -> Iterator[None]:
    """Rerun's analytics off for everything these tests run (env var and the CLI's persistent switch)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RERUN_ANALYTICS", "0")
        try:
            subprocess.run([*viz.rerun_executable(), "analytics", "disable"], capture_output=True, timeout=30,
                           check=False)
        except (OSError, subprocess.TimeoutExpired):
            pass
        yield


def _policies(env: Any) -> dict[str, Any]:
    pol: dict[str, Any] = {a: StraightLine() for a in env.uav_agents}
    pol[env.uav_agents[0]] = HoverAt([30.0, 30.0])
    pol["bs_0"] = FixedBeam(1.0)
    return pol


def read_rrd(path: Path) -> dict[str, dict[str, Any]]:
    """Every entity's temporal rows sorted by (episode, slot) as {entity: {column: values}}.

    Static rows go to ``entity["static"]`` ({column: values}); ``entity["_static"]`` is True for static-only ones.
    """
    rows: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    static: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        out = (static if chunk.is_static else rows)[chunk.entity_path]
        for name in batch.schema.names:
            if name in ("rerun.controls.RowId", "log_time", "log_tick"):
                continue
            out[name].extend(batch.column(name).to_pylist())
    result: dict[str, dict[str, Any]] = {}
    for entity in set(rows) | set(static):
        cols: dict[str, Any] = dict(rows.get(entity, {}))
        if "slot" in cols:
            order = np.lexsort((np.asarray(cols["slot"]), np.asarray(cols.get("episode", cols["slot"]))))
            cols = {k: [v[i] for i in order] for k, v in cols.items()}
        cols["static"] = dict(static.get(entity, {}))
        cols["_static"] = entity not in rows
        result[entity] = cols
    return result


@pytest.fixture(scope="module")
def paper_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One paper-scenario episode (exact beamformer, seed 7) recorded to a file, and the file read back."""
    path = tmp_path_factory.mktemp("rerun") / "paper.rrd"
    env = parallel_env("paper", beamformer="exact")
    with RerunRecorder(path) as rec:
        rollout(env, _policies(env), seed=SEED, on_step=rec.on_step)
    return path, read_rrd(path)


def _reference(seed: int, scenario: str = "paper") -> tuple[np.ndarray, np.ndarray, Any]:
    """Positions (N, K, 3) and CRBs (N, T) of a fresh env flown with the same policies and seed, no recorder."""
    env = parallel_env(scenario, beamformer="exact")
    pos, crb = [], []

    def hook(e: Any, actions: dict, rewards: dict, infos: dict) -> None:
        pos.append(e.positions)
        crb.append(infos["bs_0"]["crb"])

    rollout(env, _policies(env), seed=seed, on_step=hook)
    return np.array(pos), np.array(crb), env


def test_positions_and_crb_equal_the_environment(paper_recording: tuple[Path, dict]) -> None:
    _, data = paper_recording
    pos, crb, env = _reference(SEED)
    n = env.n_slots + 1
    got_pos = np.array([p[0] for p in data["/world/uav_0/position"]["Points3D:positions"]])
    assert data["/world/uav_0/position"]["slot"] == list(range(n))
    np.testing.assert_allclose(got_pos, pos[:, 0, :], rtol=0, atol=1e-4)  # stored as float32
    got_crb = np.array([v[0] for v in data["/metrics/crb/target_0"]["Scalars:scalars"]])
    np.testing.assert_allclose(got_crb, crb[:, 0], rtol=1e-12, atol=0)
    # a different seed would not match (the check has teeth): the fading changes the CRB
    _, crb_other, _ = _reference(SEED + 1)
    assert not np.allclose(got_crb, crb_other[:, 0], rtol=1e-9, atol=0)


def test_entity_layout_and_timelines(paper_recording: tuple[Path, dict]) -> None:
    _, data = paper_recording
    per_slot = ["/world/uav_0/position", "/world/uav_0/trajectory", "/world/uav_0/an_beam", "/world/uav_0/null",
                "/world/uav_0/pattern", "/world/bs/beam", "/world/bs/pattern", "/metrics/crb/target_0",
                "/metrics/sinr_db/cu_0", "/metrics/sinr_db/threshold", "/metrics/uav_power_w/uav_0",
                "/metrics/reward/uav_0", "/metrics/reward/bs_0", "/metrics/safety_correction/uav_0"]
    static = ["/world/bs", "/world/cus", "/world/targets", "/world/area", "/world/uav_0/start", "/world/uav_0/end"]
    for entity in per_slot:
        assert entity in data, entity
        assert "slot" in data[entity] and "episode" in data[entity], entity
        assert set(data[entity]["episode"]) == {0}
    for entity in static:
        assert entity in data and data[entity]["_static"], entity
    assert data["/world/bs"]["static"]["Points3D:labels"] == [["BS"]]
    n = 61
    assert len(data["/metrics/reward/uav_0"]["slot"]) == n - 1  # no reward at the reset slot
    strips = data["/world/uav_0/trajectory"]["LineStrips3D:strips"]
    assert [len(s[0]) for s in strips] == list(range(1, n + 1))  # growing
    assert len(data["/world/uav_0/pattern"]["LineStrips3D:strips"][0][0]) == 121
    threshold = {v[0] for v in data["/metrics/sinr_db/threshold"]["Scalars:scalars"]}
    assert threshold == {10.0}


def test_beam_arrows_are_the_achieved_gains(paper_recording: tuple[Path, dict]) -> None:
    _, data = paper_recording
    env = parallel_env("paper", beamformer="exact")
    pol = _policies(env)
    obs, _ = env.reset(seed=SEED)
    for _ in range(20):
        obs, *_ = env.step({a: pol[a].act(obs[a], env.context(a)) for a in env.agents})
    out, sc = env.last_outcome, env.scene
    assert out.slot == 20
    np.testing.assert_array_equal(out.positions_m, env.positions)
    gain = abs(np.vdot(out.physics.csi.a_target[0, 0], out.w_u[0])) ** 2 / (sc.n_uav * sc.p_max[0])
    expected = (sc.target_pos[0] - out.positions_m[0]) * gain
    got = np.array(data["/world/uav_0/an_beam"]["Arrows3D:vectors"][20][0])
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-4)
    assert 0.0 <= gain <= 1.0 + 1e-9
    # the pattern at theta = angle of the target equals the achieved gain (pattern radius scales it)
    bs_gain = abs(np.vdot(sc.a_bt[0], out.w_b)) ** 2 / (sc.n_bs * sc.p_bs)
    got_bs = np.array(data["/world/bs/beam"]["Arrows3D:vectors"][20][0])
    np.testing.assert_allclose(got_bs, (sc.target_pos[0] - sc.bs_pos) * bs_gain, rtol=1e-5, atol=1e-4)


def test_blueprint_is_in_the_file(paper_recording: tuple[Path, dict]) -> None:
    path, _ = paper_recording
    reader = RrdReader(path)
    blueprints = reader.blueprints()
    assert blueprints and blueprints[0].application_id == "marl_isac"
    entities = {c.entity_path for c in reader.stream(store=blueprints[0])}
    assert any("view" in e for e in entities) and any("container" in e for e in entities)


def test_episodes_timeline_and_multi_uav(tmp_path: Path) -> None:
    path = tmp_path / "three.rrd"
    env = parallel_env("envs/three_uav.toml", beamformer="mrt")
    with RerunRecorder(path, pattern_every=10) as rec:
        for ep in range(2):
            rollout(env, _policies(env), seed=ep, on_step=rec.on_step)
    data = read_rrd(path)
    for k in range(3):
        d = data[f"/world/uav_{k}/position"]
        assert d["episode"] == [0] * 61 + [1] * 61
        assert d["slot"] == list(range(61)) * 2
        assert d["step"] == sorted(d["step"]) and len(set(d["step"])) == 122
        # trajectories restart with each episode
        assert len(data[f"/world/uav_{k}/trajectory"]["LineStrips3D:strips"][61][0]) == 1
        assert data[f"/world/uav_{k}/pattern"]["slot"] == [0, 10, 20, 30, 40, 50, 60] * 2
        assert f"/metrics/safety_correction/uav_{k}" in data
    # the fixed BS beam's pattern is sent once per episode (the viewer holds it)
    assert data["/world/bs/pattern"]["episode"] == [0, 1] and data["/world/bs/pattern"]["slot"] == [0, 0]


def test_flush_every_and_episode_batching_record_the_same(tmp_path: Path) -> None:
    """Mid-episode flushes (live viewers) and multi-episode batches give the same rows as one flush per episode."""
    env = parallel_env("envs/two_uav.toml", beamformer="mrt")
    out = {}
    for name, kwargs in {"per_episode": {"flush_episodes": 1}, "every7": {"flush_every": 7, "flush_episodes": 1},
                         "batched": {"flush_episodes": 8}}.items():
        path = tmp_path / f"{name}.rrd"
        with RerunRecorder(path, **kwargs) as rec:
            for ep in range(2):
                rollout(env, _policies(env), seed=ep, on_step=rec.on_step)
        out[name] = read_rrd(path)
    ref = out["per_episode"]
    for name in ("every7", "batched"):
        for entity in ("/world/uav_1/trajectory", "/world/uav_0/position", "/metrics/reward/uav_1",
                       "/world/uav_0/pattern", "/metrics/crb/target_0"):
            for col in ref[entity]:
                if col != "static":
                    assert out[name][entity][col] == ref[entity][col], (name, entity, col)


def test_on_step_without_reset_call_starts_episodes(tmp_path: Path) -> None:
    """A hook that never sees the reset slot (e.g. the step benchmark) still splits episodes."""
    path = tmp_path / "bench.rrd"
    env = parallel_env("paper", beamformer="exact")
    with RerunRecorder(path) as rec:
        for ep in range(2):
            env.reset(seed=ep)
            while env.agents:
                out = env.step({"uav_0": np.array([0.0, 1.0], dtype=np.float32)})
                rec.on_step(env, {}, out[1], out[4])
    d = read_rrd(path)["/metrics/crb/target_0"]
    assert d["episode"] == [0] * 60 + [1] * 60 and d["slot"] == list(range(1, 61)) * 2


def test_on_episode_training_curves(tmp_path: Path) -> None:
    path = tmp_path / "train.rrd"
    with RerunRecorder(path) as rec:
        for ep in (1, 2, 3):
            rows = [{"episode": ep, "run": r, "reward": 10.0 * ep + r, "crb_time_avg": 1e-3 / ep, "alpha": 0.2,
                     "critic_loss": "" if ep == 1 else 1.0 / ep, "actor_loss": -1.0, "alpha_loss": 0.1,
                     "eval_crb_time_avg": ""} for r in range(2)]
            rec.on_episode(None, rows)
    data = read_rrd(path)
    assert data["/train/reward/run_1"]["episode"] == [1, 2, 3]
    assert [v[0] for v in data["/train/reward/run_1"]["Scalars:scalars"]] == [11.0, 21.0, 31.0]
    assert data["/train/critic_loss/run_0"]["episode"] == [2, 3]  # empty losses are skipped
    for key in ("crb_time_avg", "actor_loss", "alpha"):
        assert f"/train/{key}/run_0" in data and f"/train/{key}/run_1" in data
    assert "/train/eval_crb_time_avg/run_0" not in data
    assert len(RrdReader(path).blueprints()) >= 1


def test_view_web_binds_localhost_only(capsys: pytest.CaptureFixture[str]) -> None:
    cmd = view_command("run.rrd", web=True, port=12345, web_port=12346)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert "--serve-web" in cmd and cmd[-1] == "run.rrd"
    assert cmd[cmd.index("--port") + 1] == "12345" and cmd[cmd.index("--web-viewer-port") + 1] == "12346"
    assert "0.0.0.0" not in cmd and "::" not in cmd
    native = view_command("run.rrd")
    assert native[native.index("--bind") + 1] == "127.0.0.1" and "--serve-web" not in native
    web = urlparse(web_viewer_url(12345, 12346))
    assert (web.scheme, web.hostname, web.port, web.path) == ("http", "127.0.0.1", 12346, "/")
    inner = urlparse(parse_qs(web.query)["url"][0])
    assert (inner.scheme, inner.hostname, inner.port) == ("rerun+http", "127.0.0.1", 12345)
    assert main(["view", "run.rrd", "--web", "--port", "12345", "--web-port", "12346", "--dry-run"]) == 0
    printed = capsys.readouterr().out.split()
    assert printed[printed.index("--bind") + 1] == "127.0.0.1" and "--serve-web" in printed


def _served_relay_path() -> str:
    """The path of the gRPC endpoint the installed rerun serves: a relay started in this process on 127.0.0.1 (an
    ephemeral port), stopped again by disconnecting its recording."""
    import inspect

    import rerun as rr

    serve = getattr(rr, "serve_relay", None) or getattr(rr, "serve_grpc", None)
    if serve is None or "bind_ip" not in inspect.signature(serve).parameters:
        pytest.skip("this rerun cannot serve on 127.0.0.1 only")
    rec = rr.RecordingStream("marl_isac_url_probe")
    try:
        return urlparse(serve(bind_ip="127.0.0.1", grpc_port=0, recording=rec)).path
    finally:
        rec.disconnect()


def test_printed_urls_name_the_endpoint_the_installed_rerun_serves() -> None:
    """``view --web``'s URL and the live viewer's sink use the path the installed rerun serves (/relay from 0.47 on,
    /proxy before: rerun_endpoint_path derives it from the installed version)."""
    from marl_isac.viz.rerun import grpc_url, rerun_endpoint_path

    served = _served_relay_path()
    inner = urlparse(parse_qs(urlparse(web_viewer_url(12345, 12346)).query)["url"][0])
    assert inner.path == served
    assert urlparse(grpc_url(4321)).path == served and urlparse(grpc_url(4321)).port == 4321
    assert rerun_endpoint_path() == served
    assert rerun_endpoint_path("0.46.3") == "/proxy" and rerun_endpoint_path("0.27.0") == "/proxy"
    assert rerun_endpoint_path("0.47.0") == "/relay" and rerun_endpoint_path("0.48.0rc1") == "/relay"
    assert rerun_endpoint_path("1.2.0") == "/relay"


def test_view_without_display_points_to_web(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "x.rrd"
    path.write_bytes(b"")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(viz.sys, "platform", "linux")

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("no viewer may start without a display")

    monkeypatch.setattr(viz.subprocess, "call", refuse)
    monkeypatch.setattr(viz.subprocess, "Popen", refuse)
    assert main(["view", str(path)]) == 2
    assert "--web" in capsys.readouterr().err
    assert viz.has_display({"DISPLAY": ":0"}) and not viz.has_display({})


def test_a_spawned_viewer_that_never_listens_is_stopped(monkeypatch: pytest.MonkeyPatch) -> None:
    """spawn=True and no port within the wait: one RuntimeError, and the viewer process does not run on."""
    import sys

    started: list[subprocess.Popen] = []
    real_popen = subprocess.Popen

    def popen(cmd: list[str], **kwargs: Any) -> subprocess.Popen:
        started.append(real_popen(cmd, **kwargs))
        return started[-1]

    monkeypatch.setattr(viz, "rerun_executable", lambda: [sys.executable, "-c", "import time; time.sleep(120)"])
    monkeypatch.setattr(viz, "_wait_for_port", lambda port, timeout: False)
    monkeypatch.setattr(viz.subprocess, "Popen", popen)
    with pytest.raises(RuntimeError, match="did not open port"):
        RerunRecorder(spawn=True)
    (proc,) = started
    assert proc.poll() is not None  # stopped and reaped
    with pytest.raises(ProcessLookupError):
        os.kill(proc.pid, 0)


def test_cli_evaluate_writes_a_readable_file(tmp_path: Path) -> None:
    path = tmp_path / "x.rrd"
    assert main(["evaluate", "--rerun", str(path), "--episodes", "1", "--json"]) == 0
    data = read_rrd(path)
    assert data["/world/uav_0/position"]["slot"] == list(range(61))
    assert set(data["/metrics/crb/target_0"]["episode"]) == {0}
    assert RrdReader(path).blueprints()


def test_env_var_for_analytics_is_set() -> None:
    assert os.environ.get("RERUN_ANALYTICS") == "0"
