"""Rerun recordings of episodes and training runs (docs/design.md §6, docs/rerun.md).

:class:`RerunRecorder` owns one ``rr.RecordingStream`` (never rerun's global one) and plugs into the project's
hooks: ``on_step`` matches :func:`marl_isac.evaluate.rollout`'s ``on_step(env, actions, rewards, infos)`` and
``on_episode`` matches :meth:`marl_isac.train.Trainer.fit`'s ``on_episode(trainer, rows)``.

Entity layout (all positions in metres, world frame, z up):

* static: ``world/bs``, ``world/cus``, ``world/targets`` (labelled points), ``world/area`` (flight area outline at
  the UAV altitude and on the ground), ``world/uav_k/start`` and ``world/uav_k/end`` (q_I, q_F markers);
* per slot: ``world/uav_k/position``, ``world/uav_k/trajectory`` (the path so far), ``world/uav_k/an_beam`` (one arrow
  per target, length d_ut * |a_t^H w_u|^2 / (L P_um): it reaches the target at full array gain),
  ``world/uav_k/null`` (a short arrow toward the BS, labelled with the null depth |a_bs^H w_u|^2 / (L P_um) in dB),
  ``world/bs/beam`` (arrows toward each target scaled by |a_bt^H w_b|^2 / (M P_bm)), and the beam patterns
  ``world/uav_k/pattern`` and ``world/bs/pattern``: the normalised gain over theta in [-90 deg, 90 deg] drawn as a
  polar line strip around the array, in the plane spanned by the array axis and the direction to the (first)
  target, radius ``pattern_radius_m`` at gain 1 (so the main lobe points at the target and the null at the BS is
  visible);
* scalars: ``metrics/crb/target_t``, ``metrics/sinr_db/cu_c``, ``metrics/sinr_db/threshold``,
  ``metrics/uav_power_w/uav_k``, ``metrics/reward/<agent>``, ``metrics/safety_correction/uav_k``;
* training (``episode`` timeline only): ``train/reward/run_r``, ``train/crb_time_avg/run_r``,
  ``train/critic_loss/run_r``, ``train/actor_loss/run_r``, ``train/alpha/run_r``, ``train/eval_crb_time_avg/run_r``.

Timelines: ``slot`` (slot index within the episode, 0 = the reset slot), ``episode`` (episode index) and ``step``
(a global slot counter over the whole recording, so that several episodes do not overlap on one axis).

Cost: ``on_step`` only buffers references to the slot's arrays; everything is sent column-wise
(``send_columns``, one chunk per entity) after every ``flush_episodes`` finished episodes (or every ``flush_every``
slots, or on :meth:`RerunRecorder.close`), with gains and patterns computed for all buffered slots at once. See the
"paper exact + Rerun recorder" row of ``benchmarks/env_step.py`` for the measured overhead.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np

#: default gRPC and web-viewer ports of ``marl-isac view --web`` (rerun's own defaults)
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
LOCALHOST = "127.0.0.1"

_DB_FLOOR = -120.0
_UAV_COLORS = [[80, 220, 220], [170, 120, 250], [120, 230, 120], [250, 150, 90], [240, 240, 240]]


def rerun_executable() -> list[str]:
    """The ``rerun`` viewer binary of the installed rerun-sdk (``rerun_cli/rerun``), else ``rerun`` on PATH.

    The binary itself, not the venv's ``bin/rerun`` Python wrapper: that wrapper runs the binary as a child
    process, so stopping the wrapper by its PID would leave the server running.
    """
    if "RERUN_CLI_PATH" in os.environ:
        return [os.environ["RERUN_CLI_PATH"]]
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
        if binary.exists():
            return [str(binary)]
    except ImportError:
        pass
    local = Path(sys.executable).parent / "rerun"
    if local.exists():
        return [str(local)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun_cli"]


#: the first rerun-sdk release whose servers name their gRPC endpoint ``/relay``; earlier ones name it ``/proxy``
#: (0.47 still accepts ``/proxy``)
RELAY_SINCE = (0, 47)


def rerun_endpoint_path(version: str | None = None) -> str:
    """The path of a Rerun server's gRPC endpoint for rerun-sdk ``version`` (default: the installed one):
    ``"/relay"`` from :data:`RELAY_SINCE` on, ``"/proxy"`` before."""
    if version is None:
        from importlib.metadata import version as installed

        version = installed("rerun-sdk")
    release = tuple(int(x) for x in re.findall(r"\d+", version)[:2])
    return "/relay" if release >= RELAY_SINCE else "/proxy"


def grpc_url(port: int = DEFAULT_GRPC_PORT) -> str:
    """The ``rerun+http://`` URL of the gRPC server on 127.0.0.1:``port`` (a viewer's or ``--serve-web``'s)."""
    return f"rerun+http://{LOCALHOST}:{port}{rerun_endpoint_path()}"


def web_viewer_url(port: int = DEFAULT_GRPC_PORT, web_port: int = DEFAULT_WEB_PORT) -> str:
    """The URL of the web viewer served by :func:`view_command` with ``web=True``: the viewer page on ``web_port``,
    reading the gRPC server on ``port`` (:func:`grpc_url`)."""
    return f"http://{LOCALHOST}:{web_port}/?url={quote(grpc_url(port), safe='')}"


def view_command(path: str | Path, web: bool = False, port: int | None = None, web_port: int | None = None
                 ) -> list[str]:
    """The ``rerun`` command line that opens ``path``: the native viewer, or (``web``) a web viewer server.

    Every server it starts binds 127.0.0.1 only (``--bind``; rerun's default is 0.0.0.0). ``None`` ports are the
    defaults; port 0 is refused here (:func:`view` replaces it by a free port first, so the printed URL is right).
    """
    for flag, value in (("--port", port), ("--web-port", web_port)):
        if value is not None and not 1 <= value <= 65535:
            raise ValueError(f"{flag} {value}: must be a port in [1, 65535] here (view() resolves 0 to a free port)")
    cmd = [*rerun_executable(), "--bind", LOCALHOST]
    if web:
        cmd += ["--serve-web", "--port", str(DEFAULT_GRPC_PORT if port is None else port),
                "--web-viewer-port", str(DEFAULT_WEB_PORT if web_port is None else web_port)]
    elif port is not None:
        cmd += ["--port", str(port)]
    return [*cmd, str(path)]


def has_display(environ: Mapping[str, str] | None = None) -> bool:
    """True where a native window can open ($DISPLAY or $WAYLAND_DISPLAY set, or not Linux)."""
    env = os.environ if environ is None else environ
    if not sys.platform.startswith("linux"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def _wait_for_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex((LOCALHOST, port)) == 0:
                return True
        time.sleep(0.1)
    return False


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind((LOCALHOST, 0))
        return int(s.getsockname()[1])


def _pattern_column(rr: Any, strips: np.ndarray) -> Any:
    """``send_columns`` column of one equal-length strip (G points) per row, from (N, G, 3)."""
    arr = _strips_array(strips.reshape(-1, 3), np.full(len(strips), strips.shape[1]))
    return rr.LineStrips3D.columns(strips=arr).partition([1] * len(strips))


def _arrows_column(rr: Any, origins: np.ndarray, vectors: np.ndarray) -> Any:
    """``send_columns`` column of T arrows per row from ``origins`` (N, 3) along ``vectors`` (N, T, 3)."""
    n, t = vectors.shape[:2]
    return rr.Arrows3D.columns(origins=np.repeat(origins, t, axis=0), vectors=vectors.reshape(-1, 3)).partition([t] * n)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _db(x: np.ndarray) -> np.ndarray:
    return np.maximum(10.0 * np.log10(np.maximum(x, 1e-300)), _DB_FLOOR)


def _strips_array(points: np.ndarray, lengths: np.ndarray) -> Any:
    """Arrow list array of line strips: consecutive runs of ``lengths`` points of ``points`` (P, 3).

    Built directly (one float32 copy plus offsets), bypassing rerun's per-strip Python conversion.
    """
    import pyarrow as pa
    from rerun.components import LineStrip3DBatch

    offsets = np.zeros(len(lengths) + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = np.ascontiguousarray(points, dtype=np.float32).reshape(-1)
    dtype = LineStrip3DBatch._ARROW_DATATYPE
    inner = pa.FixedSizeListArray.from_arrays(pa.array(flat), type=dtype.value_type)
    return pa.ListArray.from_arrays(pa.array(offsets), inner, type=dtype)


@dataclass
class _Buffer:
    """The slots not sent yet, of one or several episodes (references, no copies of the big arrays).

    ``path`` holds the UAV positions (K, 3) of the buffered slots, preceded by those of the current episode that an
    earlier mid-episode flush already sent (the growing trajectory strips need them): the N buffered slots are
    ``path[-N:]``, and slot i's episode starts at ``path[traj_start[i]]``.
    """

    steps: list[int] = field(default_factory=list)
    episodes: list[int] = field(default_factory=list)
    ends: list[bool] = field(default_factory=list)  # the slot is its episode's last
    path: list[np.ndarray] = field(default_factory=list)
    traj_start: list[int] = field(default_factory=list)
    outcomes: list[Any] = field(default_factory=list)  # EnvOutcome (env.last_outcome)
    rewards: list[Mapping[str, float]] = field(default_factory=list)  # empty at the reset slot

    def __len__(self) -> int:
        return len(self.outcomes)


class RerunRecorder:
    """Records episodes (``on_step``) and training curves (``on_episode``) to a .rrd file and/or a viewer.

    Parameters
    ----------
    path:
        Save the recording to this .rrd file (parent folders are created). ``None`` and ``spawn=False`` records
        nothing anywhere (rerun buffers in memory), which is only useful for tests of the hooks.
    application_id:
        Rerun application id (the viewer keys blueprints by it).
    spawn:
        Also start a native viewer (``rerun --bind 127.0.0.1 --port <free>``) and stream to it live; the viewer
        keeps running after :meth:`close`.
    flush_every:
        Also send the buffered slots every this many slots (``None``: only at episode ends). A spawned viewer
        defaults to 1 (live).
    flush_episodes:
        Send the buffer after this many finished episodes (default 8 for a file, 1 with a viewer): every send costs
        a fixed overhead per entity, so batching episodes is what keeps the recorder cheap. :meth:`close` sends
        the rest.
    pattern_every:
        Log the UAV beam patterns every this many slots (1 = every slot; the last slot of an episode always). The
        BS pattern is logged where the BS beam changes (a fixed beam: once per episode).
    pattern_points:
        Angles of the pattern grid over [-90 deg, 90 deg].
    pattern_radius_m:
        Radius of a pattern line strip at normalised gain 1 (UAV arrays; the BS pattern is 1.5 times larger).
    """

    def __init__(
        self,
        path: str | Path | None = None,
        application_id: str = "marl_isac",
        spawn: bool = False,
        flush_every: int | None = None,
        flush_episodes: int | None = None,
        pattern_every: int = 1,
        pattern_points: int = 121,
        pattern_radius_m: float = 10.0,
    ) -> None:
        import rerun as rr

        if pattern_every < 1:
            raise ValueError(f"pattern_every = {pattern_every}: must be >= 1")
        for name, value in (("flush_every", flush_every), ("flush_episodes", flush_episodes)):
            if value is not None and value < 1:
                raise ValueError(f"{name} = {value}: must be >= 1 or None")
        self._rr = rr
        self.path = Path(path) if path is not None else None
        self.application_id = application_id
        self.rec = rr.RecordingStream(application_id, make_default=False, make_thread_default=False)
        self.flush_every = flush_every if flush_every is not None else (1 if spawn else None)
        self.flush_episodes = flush_episodes if flush_episodes is not None else (1 if spawn else 8)
        self.pattern_every = pattern_every
        self.pattern_radius_m = float(pattern_radius_m)
        theta = np.linspace(-np.pi / 2.0, np.pi / 2.0, int(pattern_points))
        self._sin = np.sin(theta)
        self._cos = np.cos(theta)
        self._steer_cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.viewer: subprocess.Popen | None = None
        self.blueprint = default_blueprint()
        sinks: list[Any] = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        if spawn:
            port = free_port()
            self.viewer = subprocess.Popen(
                [*rerun_executable(), "--bind", LOCALHOST, "--port", str(port), "--expect-data-soon"])
            if not _wait_for_port(port, 20.0):
                pid = self.viewer.pid
                self.viewer.kill()  # it would run on, unused: nothing holds it once this constructor fails
                self.viewer.wait()
                raise RuntimeError(f"the spawned Rerun viewer (pid {pid}) did not open port {port} within 20 s; "
                                   "it was stopped")
            sinks.append(rr.GrpcSink(grpc_url(port)))
        if sinks:
            self.rec.set_sinks(*sinks)
        self._timeline = "slot"
        self._eye: tuple[np.ndarray, np.ndarray] | None = None
        self._blueprint_sent = False
        self.episode = -1  # index of the episode being recorded
        self._next_episode = 0
        self._step = 0
        self._last_slot = -1
        self._scene_env: weakref.ref | None = None  # the env whose scene was logged last (id() could be reused)
        self._buf = _Buffer()
        self._ep_start = 0  # index in self._buf.path where the current episode's positions begin
        self._env: Any | None = None
        self._closed = False

    # -------------------------------------------------------------------------------------------- scene
    def log_scene(self, env: Any) -> None:
        """Static geometry of ``env.scene``: BS, CUs, targets, flight area, UAV start/end markers, axes."""
        rr = self._rr
        sc = env.scene
        s = env.scenario

        def static(entity: str, data: Any) -> None:
            self.rec.log(entity, data, static=True)

        static("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        static("world/bs", rr.Points3D([sc.bs_pos], labels=["BS"], colors=[[230, 60, 60]], radii=[1.2]))
        static("world/cus", rr.Points3D(sc.cu_pos, labels=[f"CU {c}" for c in range(len(sc.cu_pos))],
                                        colors=[[60, 120, 230]], radii=[1.0]))
        static("world/targets", rr.Points3D(sc.target_pos, labels=[f"target {t}" for t in range(len(sc.target_pos))],
                                            colors=[[240, 170, 30]], radii=[1.0]))
        (x0, x1), (y0, y1) = s.area_x_m, s.area_y_m
        z_fly = float(np.mean(env.start[:, 2]))
        rect = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], dtype=float)
        strips = [np.c_[rect, np.full(5, z)] for z in (0.0, z_fly)]
        static("world/area", rr.LineStrips3D(strips, colors=[[150, 150, 150], [90, 200, 90]], radii=[0.1],
                                             labels=["ground", "flight area"]))
        for k in range(env.n_uavs):
            color = _UAV_COLORS[k % len(_UAV_COLORS)]
            # static styling; the per-slot geometry comes column-wise from _flush and combines with it
            static(f"world/uav_{k}/position", rr.Points3D.from_fields(colors=[color], radii=[1.0], labels=[f"UAV {k}"]))
            static(f"world/uav_{k}/trajectory", rr.LineStrips3D.from_fields(colors=[color], radii=[0.25]))
            static(f"world/uav_{k}/an_beam", rr.Arrows3D.from_fields(colors=[[250, 210, 60]], radii=[0.25]))
            static(f"world/uav_{k}/null", rr.Arrows3D.from_fields(colors=[[90, 200, 240]], radii=[0.2]))
            static(f"world/uav_{k}/pattern", rr.LineStrips3D.from_fields(colors=[[250, 140, 40]], radii=[0.12]))
            static(f"world/uav_{k}/start", rr.Points3D([env.start[k]], labels=[f"q_I {k}"], colors=[[120, 220, 120]],
                                                       radii=[0.6]))
            static(f"world/uav_{k}/end", rr.Points3D([env.goal[k]], labels=[f"q_F {k}"], colors=[[220, 120, 220]],
                                                     radii=[0.6]))
        for c in range(len(sc.cu_pos)):
            static(f"metrics/sinr_db/cu_{c}", rr.SeriesLines(names=f"CU {c}"))
        static("metrics/sinr_db/threshold", rr.SeriesLines(names="gamma", colors=[[200, 60, 60]]))
        for t in range(len(sc.target_pos)):
            static(f"metrics/crb/target_{t}", rr.SeriesLines(names=f"CRB target {t} (rad^2)"))
        static("world/bs/beam", rr.Arrows3D.from_fields(colors=[[230, 60, 60]], radii=[0.25]))
        static("world/bs/pattern", rr.LineStrips3D.from_fields(colors=[[240, 90, 160]], radii=[0.12]))
        self._scene_env = weakref.ref(env)
        # look at the flight area from the south-west, above the UAVs
        span = float(max(x1 - x0, y1 - y0))
        center = np.array([(x0 + x1) / 2.0, (y0 + y1) / 2.0, z_fly / 3.0])
        self._eye = (center + np.array([-0.5 * span, -0.95 * span, 0.6 * span + z_fly]), center)
        self._send_blueprint()

    # -------------------------------------------------------------------------------------------- episodes
    def begin_episode(self, index: int) -> None:
        """Make the next recorded episode carry ``index`` on the ``episode`` timeline (default: 0, 1, 2, ...)."""
        self._next_episode = int(index)

    def on_step(self, env: Any, actions: Mapping[str, Any], rewards: Mapping[str, float],
                infos: Mapping[str, Mapping[str, Any]]) -> None:
        """Hook of :func:`marl_isac.evaluate.rollout`: buffer one slot (the reset slot has empty ``rewards``).

        The slot's data come from ``env.last_outcome`` (:class:`~marl_isac.envs.uav_isac.EnvOutcome`); ``infos``
        is accepted for the hook's signature and not read.

        A new episode starts at slot 0 (or whenever the slot index does not increase); the buffer is sent after
        ``flush_episodes`` finished episodes (``env.agents`` empty), every ``flush_every`` slots, and on close.
        """
        if self._closed:
            raise RuntimeError("RerunRecorder.on_step after close()")
        if self._scene_env is None or self._scene_env() is not env:
            self._flush()  # the buffered slots belong to the previous env
            self.log_scene(env)
        out = env.last_outcome  # the public, typed outcome of the slot (beams, CRB, SINR, positions, statuses)
        slot = int(out.slot)
        b = self._buf
        if slot == 0 or slot <= self._last_slot or self.episode < 0:
            self.episode = self._next_episode
            self._next_episode += 1
            self._ep_start = len(b.path)
        self._last_slot = slot
        self._env = env
        end = not env.agents
        b.steps.append(self._step)
        b.episodes.append(self.episode)
        b.ends.append(end)
        b.traj_start.append(self._ep_start)
        b.path.append(out.positions_m)
        b.outcomes.append(out)
        b.rewards.append(dict(rewards))
        self._step += 1
        if (end and sum(b.ends) >= self.flush_episodes) or (
                self.flush_every is not None and len(b) >= self.flush_every):
            self._flush()

    def _steer(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Real and imaginary parts of conj(a(theta))^T on the pattern grid, (n, G) each (cached per n)."""
        a = self._steer_cache.get(n)
        if a is None:
            from marl_isac.physics.arrays import steering_vector

            c = steering_vector(self._sin, n).conj().T
            a = (np.ascontiguousarray(c.real), np.ascontiguousarray(c.imag))
            self._steer_cache[n] = a
        return a

    def _pattern_strips(self, origin: np.ndarray, axis: np.ndarray, toward: np.ndarray, w: np.ndarray,
                        norm: float, radius: float) -> np.ndarray:
        """Polar line strips (N, G, 3) of |a(theta)^H w|^2 / norm around ``origin`` (N, 3) for beams w (N, n)."""
        # real GEMMs, not a complex one: small zgemm calls were seen to stall for ~30 ms in this OpenBLAS
        br, bi = self._steer(w.shape[-1])
        wr, wi = np.ascontiguousarray(w.real), np.ascontiguousarray(w.imag)
        re = wr @ br - wi @ bi
        im = wr @ bi + wi @ br
        gain = (re * re + im * im) / norm  # (N, G)
        d = toward - origin
        perp = d - (d @ axis)[:, None] * axis[None, :]
        bad = np.linalg.norm(perp, axis=-1) < 1e-9
        if np.any(bad):
            fallback = np.cross(axis, [0.0, 0.0, 1.0])
            if np.linalg.norm(fallback) < 1e-9:
                fallback = np.array([1.0, 0.0, 0.0])
            perp[bad] = fallback
        perp = _unit(perp)
        r = radius * gain
        rs, rc = r * self._sin, r * self._cos
        # per coordinate into one float32 block: (N, G, 3) float64 temporaries cost more than all the maths
        out = np.empty((*r.shape, 3), dtype=np.float32)
        for j in range(3):
            out[..., j] = origin[:, j, None] + axis[j] * rs + perp[:, j, None] * rc
        return out

    def _flush(self) -> None:
        """Send the buffered slots column-wise (one chunk per entity) and start a new buffer."""
        b = self._buf
        if not len(b):
            return
        env = self._env
        rr = self._rr
        rec = self.rec
        sc = env.scene
        n = len(b)
        slots = np.asarray([o.slot for o in b.outcomes], dtype=np.int64)
        episodes = np.asarray(b.episodes, dtype=np.int64)
        steps = np.asarray(b.steps, dtype=np.int64)

        def times(rows: np.ndarray | slice = slice(None)) -> list[Any]:
            """The three time columns of the buffered slots selected by ``rows``."""
            return [rr.TimeColumn(name, sequence=seq[rows])
                    for name, seq in (("slot", slots), ("episode", episodes), ("step", steps))]

        idx = times()
        path = np.stack(b.path)  # (P, K, 3)
        pidx = np.arange(len(path) - n, len(path))
        pos = path[pidx]  # (N, K, 3)
        take = np.concatenate([np.arange(s0, p0 + 1) for s0, p0 in zip(b.traj_start, pidx, strict=True)])
        lengths = pidx - np.asarray(b.traj_start) + 1
        k_uav = pos.shape[1]
        w_u = np.stack([o.w_u for o in b.outcomes])  # (N, K, L)
        w_b = np.stack([o.w_b for o in b.outcomes])  # (N, M)
        a_t = np.stack([o.physics.csi.a_target for o in b.outcomes])  # (N, K, T, L)
        a_bs = np.stack([o.physics.csi.a_bs for o in b.outcomes])  # (N, K, L)
        n_uav = w_u.shape[-1]
        tgt = sc.target_pos
        p_max = sc.p_max
        # achieved AN gains toward every target and toward the BS, normalised by L P_um
        g_t = np.abs(np.einsum("nktl,nkl->nkt", a_t.conj(), w_u)) ** 2 / (n_uav * p_max[None, :, None])
        g_b = np.abs(np.einsum("nkl,nkl->nk", a_bs.conj(), w_u)) ** 2 / (n_uav * p_max[None, :])
        pat = ((slots % self.pattern_every) == 0) | np.asarray(b.ends, dtype=bool)
        pat_idx = times(pat)
        for k in range(k_uav):
            e = f"world/uav_{k}"
            p = pos[:, k, :]
            rec.send_columns(f"{e}/position", idx, rr.Points3D.columns(positions=p))
            rec.send_columns(f"{e}/trajectory", idx, rr.LineStrips3D.columns(
                strips=_strips_array(path[take, k, :], lengths)).partition([1] * n))
            vec = (tgt[None, :, :] - p[:, None, :]) * g_t[:, k, :, None]  # (N, T, 3)
            rec.send_columns(f"{e}/an_beam", idx, _arrows_column(rr, p, vec))
            null = _unit(sc.bs_pos[None, :] - p) * 0.6 * self.pattern_radius_m
            labels = [f"null {x:.0f} dB" for x in _db(g_b[:, k])]
            rec.send_columns(f"{e}/null", idx, rr.Arrows3D.columns(origins=p, vectors=null, labels=labels))
            if pat.any():
                patt = self._pattern_strips(p[pat], sc.uav_axis[k], tgt[0], w_u[pat, k, :], n_uav * p_max[k],
                                            self.pattern_radius_m)
                rec.send_columns(f"{e}/pattern", pat_idx, _pattern_column(rr, patt))
        m = w_b.shape[-1]
        g_bs = np.abs(np.einsum("nm,tm->nt", w_b, sc.a_bt.conj())) ** 2 / (m * sc.p_bs)  # (N, T), no zgemm
        vec = (tgt - sc.bs_pos)[None, :, :] * g_bs[..., None]
        rec.send_columns("world/bs/beam", idx, _arrows_column(rr, np.broadcast_to(sc.bs_pos, (n, 3)), vec))
        # the BS pattern only where its beam changed (a fixed beam: once per episode); the viewer holds the last one
        prev = [None, *b.outcomes[:-1]]
        changed = np.array([p is None or b.episodes[i] != b.episodes[i - 1]
                            or (o.w_b is not p.w_b and not np.array_equal(o.w_b, p.w_b))
                            for i, (o, p) in enumerate(zip(b.outcomes, prev, strict=True))])
        bs_pat = pat & changed
        if bs_pat.any():
            patt = self._pattern_strips(np.broadcast_to(sc.bs_pos, (int(bs_pat.sum()), 3)).copy(), sc.bs_axis,
                                        tgt[0], w_b[bs_pat], m * sc.p_bs, 1.5 * self.pattern_radius_m)
            rec.send_columns("world/bs/pattern", times(bs_pat), _pattern_column(rr, patt))
        def scalars(entity: str, values: np.ndarray, rows: list[Any] | None = None) -> None:
            """Send one scalar per buffered slot (or per slot of ``rows``, time columns from ``times``)."""
            rec.send_columns(entity, idx if rows is None else rows, rr.Scalars.columns(scalars=values))

        crb = np.stack([o.crb for o in b.outcomes])
        for t in range(crb.shape[1]):
            scalars(f"metrics/crb/target_{t}", crb[:, t])
        sinr = np.stack([o.sinr_db for o in b.outcomes])
        for c in range(sinr.shape[1]):
            scalars(f"metrics/sinr_db/cu_{c}", sinr[:, c])
        scalars("metrics/sinr_db/threshold", np.full(n, env.scenario.radio.sinr_threshold_db))
        power = np.stack([o.uav_power_w for o in b.outcomes])
        corr = np.asarray([o.safety_correction for o in b.outcomes], dtype=float)
        for k in range(k_uav):
            scalars(f"metrics/uav_power_w/uav_{k}", power[:, k])
            scalars(f"metrics/safety_correction/uav_{k}", corr[:, k])
        rewarded = np.array([bool(r) for r in b.rewards])
        if rewarded.any():
            ridx = times(rewarded)
            rewards = [r for r in b.rewards if r]
            for agent in rewards[0]:
                scalars(f"metrics/reward/{agent}", np.array([r.get(agent, np.nan) for r in rewards], dtype=float), ridx)
        carry = [] if b.ends[-1] else b.path[self._ep_start:]  # mid-episode: keep the path for the strips
        self._buf = _Buffer(path=list(carry))
        self._ep_start = 0

    # -------------------------------------------------------------------------------------------- training
    def on_episode(self, trainer: Any, rows: Sequence[Mapping[str, Any]]) -> None:
        """Hook of :meth:`marl_isac.train.Trainer.fit`: per-run training metrics on the ``episode`` timeline."""
        rr = self._rr
        rec = self.rec
        if self._timeline != "episode":  # training curves live on the episode timeline: show that one
            self._timeline = "episode"
            self._send_blueprint()
        rec.reset_time()
        for row in rows:
            rec.set_time("episode", sequence=int(row["episode"]))
            r = int(row.get("run", 0))
            for key in ("reward", "crb_time_avg", "critic_loss", "actor_loss", "alpha", "alpha_loss",
                        "eval_crb_time_avg"):
                v = row.get(key)
                if v is not None and v != "":
                    rec.log(f"train/{key}/run_{r}", rr.Scalars(float(v)))
        rec.reset_time()

    # -------------------------------------------------------------------------------------------- teardown
    def _send_blueprint(self) -> None:
        """(Re)send the default blueprint for the current timeline and camera; the last one sent is active."""
        self.blueprint = default_blueprint(self._timeline, self._eye)
        self.rec.send_blueprint(self.blueprint, make_active=True, make_default=True)
        self._blueprint_sent = True

    def flush(self) -> None:
        """Send what is buffered (a partly recorded episode) and flush the stream."""
        self._flush()
        self.rec.flush()

    def close(self) -> None:
        """Send anything buffered, flush and close the file (idempotent). A spawned viewer keeps running."""
        if self._closed:
            return
        self.flush()
        if not self._blueprint_sent:
            self._send_blueprint()
        self.rec.flush()
        self.rec.disconnect()
        self._closed = True

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def default_blueprint(timeline: str = "slot", eye: tuple[np.ndarray, np.ndarray] | None = None) -> Any:
    """The default layout: the 3-D view of ``world/`` beside time-series panels (CRB, SINR, power, reward, train).

    ``timeline`` is the time panel's timeline; ``eye`` = (camera position, look-at point) of the 3-D view.
    """
    import rerun.blueprint as rrb

    controls = None
    if eye is not None:
        controls = rrb.EyeControls3D(position=eye[0].tolist(), look_target=eye[1].tolist(), eye_up=[0.0, 0.0, 1.0])
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="scene", eye_controls=controls),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="metrics/crb", name="CRB (rad^2)"),
                rrb.TimeSeriesView(origin="metrics/sinr_db", name="SINR (dB)"),
                rrb.TimeSeriesView(origin="metrics/uav_power_w", name="UAV AN power (W)"),
                rrb.Tabs(
                    rrb.TimeSeriesView(origin="metrics/reward", name="reward"),
                    rrb.TimeSeriesView(origin="metrics/safety_correction", name="safety correction"),
                    rrb.TimeSeriesView(origin="train", name="train"),
                    active_tab=2 if timeline == "episode" else 0,
                ),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=timeline),
        rrb.SelectionPanel(state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        collapse_panels=False,
    )


def record_evaluation_episode(recorder: RerunRecorder, trainer: Any, seed: int | None = None) -> float:
    """Record one deterministic evaluation episode of run 0 of ``trainer`` (on episode index ``trainer.episode``).

    Returns its time-averaged CRB (7a). ``seed`` defaults to the trainer's first evaluation seed.
    """
    from marl_isac.evaluate import rollout
    from marl_isac.train import EVAL_SEED_BASE

    recorder.begin_episode(trainer.episode)
    result = rollout(trainer.envs[0], trainer.policies(0), EVAL_SEED_BASE if seed is None else seed,
                     deterministic=True, on_step=recorder.on_step)
    return result.crb_time_avg


#: prctl(2) option: the signal the calling process gets when its parent dies (Linux).
_PR_SET_PDEATHSIG = 1


def _tie_to_parent(sig: int = signal.SIGTERM) -> Any:
    """A ``preexec_fn`` that makes the child receive ``sig`` when this process dies, even by SIGKILL (Linux only).

    It runs in the forked child before ``exec``: ``prctl(PR_SET_PDEATHSIG, sig)``, then, if the parent already died
    between fork and prctl (the child was re-parented), the child signals itself. None where prctl is unavailable.
    """
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # libc's, resolved here: nothing is loaded in the child
    except (OSError, AttributeError):
        return None
    parent = os.getpid()

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        if os.getppid() != parent:
            os.kill(os.getpid(), sig)

    return preexec


def spawn_tied(cmd: Sequence[str], **kwargs: Any) -> subprocess.Popen:
    """Start ``cmd`` in its own process group (session), tied to this process's lifetime (see :func:`_tie_to_parent`).

    Its own session keeps a terminal's Ctrl-C from reaching it directly; :func:`stop_group` stops it and anything
    it started. The parent-death signal covers the case no ``finally`` can: this process killed by SIGKILL.
    """
    return subprocess.Popen(list(cmd), start_new_session=True, preexec_fn=_tie_to_parent(), **kwargs)


def stop_group(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """Stop the process group of ``proc`` (started by :func:`spawn_tied`): SIGTERM, then SIGKILL after ``timeout_s``."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(timeout=timeout_s)
    proc.wait()


def _resolve_port(port: int | None, default: int, flag: str, check: bool, taken: int | None = None) -> int:
    """The port to use for ``flag``: ``None`` is ``default``, 0 a free port; a busy one is a ConfigError."""
    from marl_isac.errors import ConfigError

    if port == 0:
        while True:
            chosen = free_port()
            if chosen != taken:
                return chosen
    value = default if port is None else port
    if value == taken:
        raise ConfigError(f"{flag} {value}: the same port as the other server port; give two different ports")
    if check:
        with socket.socket() as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                probe.bind((LOCALHOST, value))
            except OSError as exc:
                raise ConfigError(
                    f"{flag} {value}: {LOCALHOST}:{value} is not available ({exc.strerror}); "
                    f"pass {flag} 0 for a free port"
                ) from None
    return value


def view(path: str | Path, web: bool = False, port: int | None = None, web_port: int | None = None,
         dry_run: bool = False) -> int:
    """``marl-isac view``: open ``path`` in the native viewer, or serve the web viewer on 127.0.0.1.

    Port 0 is replaced by a free port (the printed command / URL carry the real one); a busy port is a ConfigError.
    The native viewer needs a display ($DISPLAY or $WAYLAND_DISPLAY); without one this is a ConfigError pointing to
    ``--web``. ``--web`` runs ``rerun --serve-web --bind 127.0.0.1 ...`` as a child process in its own process
    group, tied to this process (it gets SIGTERM when this process dies, even by SIGKILL, on Linux), prints the URL
    and stops the group on Ctrl-C or SIGTERM. ``dry_run`` prints the command line and starts nothing.
    """
    from marl_isac.errors import ConfigError

    path = Path(path)
    grpc = None if port is None and not web else _resolve_port(port, DEFAULT_GRPC_PORT, "--port", not dry_run)
    http = _resolve_port(web_port, DEFAULT_WEB_PORT, "--web-port", not dry_run, taken=grpc) if web else None
    cmd = view_command(path, web=web, port=grpc, web_port=http)
    if dry_run:
        print(" ".join(cmd))
        return 0
    if not path.is_file():
        raise ConfigError(f"{path}: no such recording (a .rrd file written by --rerun)")
    if not web and not has_display():
        raise ConfigError(
            f"no display ($DISPLAY / $WAYLAND_DISPLAY unset) for the native viewer: serve the web viewer instead "
            f"with: marl-isac view {path} --web [--port {DEFAULT_GRPC_PORT}] [--web-port {DEFAULT_WEB_PORT}] "
            f"and open the printed http://127.0.0.1:... URL (forward the ports with ssh -L if remote)"
        )
    proc = spawn_tied(cmd)
    if not web:
        try:
            return proc.wait()
        finally:
            stop_group(proc)
    url = web_viewer_url(grpc, http)
    print(f"serving {path} (pid {proc.pid}); open {url}\npress Ctrl-C to stop", flush=True)

    def _stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    try:
        previous = signal.signal(signal.SIGTERM, _stop)  # a SIGTERM to us stops the server too
    except ValueError:  # not the main thread
        previous = None
    try:
        return proc.wait()
    except KeyboardInterrupt:
        return 0
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        stop_group(proc)
