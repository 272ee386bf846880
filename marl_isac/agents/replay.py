"""Replay buffer for R independent runs stored side by side.

Every array has a leading run axis ``R``: run ``r`` only ever reads and writes row ``r``, and it draws its
sample indices from its own generator, seeded from ``(seed, r)``. Consequently run 0 of an ``R = 2`` buffer
behaves bit-identically to the single run of an ``R = 1`` buffer with the same seed, whatever run 1 holds.

Storage is preallocated torch tensors of shape ``(R, capacity, ...)`` (float32) on the learner's device, so
:meth:`ReplayBuffer.sample` is one ``index_select`` per field into preallocated output tensors on that device and no
numpy -> torch copy of the batch (on a GPU only each step's transition and the sampled indices cross the bus).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch

from marl_isac import checkpoint as ckpt
from marl_isac.errors import positive_integers

__all__ = ["Batch", "NStepTransition", "NStepWindow", "ReplayBuffer", "batch_size_of", "read_cursor",
           "reward_moments", "run_seed_sequence", "sample_rows", "terminal"]

# Tags that separate the random streams derived from one user seed (see run_seed_sequence).
STREAM_REPLAY = 0
STREAM_INIT = 1
STREAM_NOISE = 2
STREAM_EXPLORE = 3


def run_seed_sequence(seed: int, run: int, stream: int) -> np.random.SeedSequence:
    """The seed sequence of random stream ``stream`` of run ``run`` for the user seed ``seed``.

    Each (seed, run, stream) triple gives an independent, reproducible stream; run ``r``'s streams do not
    depend on how many runs are batched together.
    """
    return np.random.SeedSequence([int(seed), int(run), int(stream)])


class Batch(NamedTuple):
    """A sampled minibatch, one row per run.

    Attributes:
        obs: ``(R, B, obs_dim)`` float32.
        act: ``(R, B, act_dim)`` float32, in ``[-1, 1]``.
        rew: ``(R, B)`` float32.
        next_obs: ``(R, B, obs_dim)`` float32.
        done: ``(R, B)`` float32, 1.0 where the episode *terminated* at this transition (not for time-limit
            truncation: a truncated transition must be stored with ``done = 0`` so that it bootstraps).
    """

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor
    next_obs: torch.Tensor
    done: torch.Tensor


def terminal(done: torch.Tensor) -> torch.Tensor:
    """Which stored transitions ended their episode: ``done == 1`` exactly (an n-step transition that bootstraps
    stores ``1 - gamma^(n - 1)`` < 1, :class:`NStepTransition`; ``SACConfig`` refuses an ``n_step`` whose weight
    rounds to 1 in float32)."""
    return done >= 1.0


class NStepTransition(NamedTuple):
    """An n-step transition of every run: ``obs`` / ``act`` / ``state`` of step t, the discounted return ``ret``
    ``(R, n_agents)`` of steps t .. t + m - 1 (m <= n, float64), ``next_obs`` / ``next_state`` after step t + m - 1,
    ``terminal`` (the episode ended within the m steps: no bootstrap) and ``done`` the value a buffer stores so
    that the critic target ``ret + gamma (1 - done) V(next)`` of eq. (18) discounts the bootstrap by gamma^n:
    ``1 - gamma^(n - 1)`` (0 for n = 1), or 1 when terminal."""

    obs: np.ndarray
    act: np.ndarray
    ret: np.ndarray
    next_obs: np.ndarray
    terminal: bool
    done: float
    state: np.ndarray | None = None
    next_state: np.ndarray | None = None


class NStepWindow:
    """The last ``n`` one-step transitions of every run's current episode (all runs step together), turned into
    n-step transitions: once n steps are held, each step releases the oldest with the return
    ``sum_k discount^k r_(t+k)`` (k < n) and the observation n steps later; the episode's last step releases every
    step held, each with its return to the end (terminal). ``n = 1`` gives the one-step transitions unchanged.
    Nothing is kept across episodes (an episode always ends with a terminal step), so checkpoints at episode
    boundaries need no state of it.
    """

    def __init__(self, n: int, discount: float) -> None:
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"n_step = {n!r}: must be an integer >= 1")
        if not 0.0 < float(discount) <= 1.0:
            raise ValueError(f"discount = {discount!r}: must be in (0, 1]")
        self.n, self.discount = int(n), float(discount)
        self._held: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]] = []

    def push(self, obs: np.ndarray, act: np.ndarray, rew: np.ndarray, next_obs: np.ndarray, done: bool,
             state: np.ndarray | None = None, next_state: np.ndarray | None = None) -> list[NStepTransition]:
        """Add step t (``obs``, ``act``, ``rew`` ``(R, n_agents)``, ``next_obs``, whether the episode ended, and the
        centralised ``state`` / ``next_state`` where the learner stores them); returns the transitions released."""
        self._held.append((np.array(obs, copy=True), np.array(act, copy=True), np.asarray(rew, dtype=float),
                           None if state is None else np.array(state, copy=True)))
        out: list[NStepTransition] = []
        while self._held and (done or len(self._held) == self.n):
            ret = self._held[0][2].copy()
            for k, step in enumerate(self._held[1:], start=1):
                ret += self.discount ** k * step[2]
            o, a, _, st = self._held.pop(0)
            out.append(NStepTransition(o, a, ret, next_obs, bool(done),
                                       1.0 if done else 1.0 - self.discount ** (self.n - 1), st, next_state))
            if not done:
                break
        return out


def batch_size_of(batch: tuple[torch.Tensor, ...], tails: Mapping[str, tuple[int, ...]], n_runs: int,
                  owner: str) -> int:
    """The batch size B of a minibatch (a :class:`Batch` or another named tuple of tensors) whose field ``name``
    must have shape ``(n_runs, B, *tails[name])``.

    Raises:
        ValueError: one line naming ``owner``, the first field of another shape, its shape and the expected one.
    """
    if len(batch) != len(tails):
        raise ValueError(f"{owner}.update: batch has {len(batch)} fields, expected {len(tails)}: {', '.join(tails)}")
    fields = dict(zip(tails, batch, strict=True))  # by position: a plain tuple in field order works too
    first = next(iter(tails))
    lead = tuple(fields[first].shape[:2])
    size = lead[1] if len(lead) == 2 else -1
    for name, tail in tails.items():
        shape = tuple(fields[name].shape)
        if shape != (n_runs, size, *tail) or size < 1:
            dims = ", ".join(["R=" + str(n_runs), "B", *map(str, tail)])
            where = f" with B = {size} as in batch.{first}" if size >= 1 and name != first else ""
            raise ValueError(f"{owner}.update: batch.{name} has shape {shape}, expected ({dims})"
                             + (where if size >= 1 else " with B >= 1"))
    return int(size)


def sample_rows(rngs: Sequence[np.random.Generator], size: int, batch_size: int, run_offset: np.ndarray,
                owner: str, device: torch.device | None = None) -> torch.Tensor:
    """Flat row indices ``(R batch_size,)`` into run-major storage of capacity C: for run r, ``batch_size`` slots
    drawn uniformly with replacement from the ``size`` filled ones by ``rngs[r]``, offset by ``run_offset[r]``
    (= r C, shape (R, 1)); on ``device`` (the indices are drawn by numpy, so they are the same on every device).

    Raises:
        RuntimeError: the buffer is empty (``owner`` names it).
    """
    if size == 0:
        raise RuntimeError(f"{owner}.sample: the buffer is empty")
    idx = np.empty((len(rngs), batch_size), dtype=np.int64)
    for r, rng in enumerate(rngs):
        idx[r] = rng.integers(0, size, size=batch_size)
    flat = torch.from_numpy((idx + run_offset).reshape(-1))
    return flat if device is None or device.type == "cpu" else flat.to(device)


def reward_moments(rew: torch.Tensor, done: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rew`` ``(R, S, ...)`` and ``done`` ``(R, S)`` (1.0 terminal) -> per run and trailing index, float64: the mean
    of the non-terminal rewards, the mean of the terminal ones (NaN where there is none) and the standard deviation
    (population) of the non-terminal ones; ``(R, ...)`` each."""
    r = rew.detach().to("cpu", torch.float64).numpy()
    d = terminal(done.detach().cpu()).numpy().reshape(*done.shape, *([1] * (r.ndim - 2)))
    with np.errstate(invalid="ignore", divide="ignore"):
        live = np.sum(~d, axis=1)
        mean = np.sum(np.where(d, 0.0, r), axis=1) / live
        mean_done = np.sum(np.where(d, r, 0.0), axis=1) / np.sum(d, axis=1)
        std = np.sqrt(np.sum(np.where(d, 0.0, (r - np.expand_dims(mean, 1)) ** 2), axis=1) / live)
    return mean, np.where(np.isfinite(mean_done), mean_done, np.nan), std


def read_cursor(state: Mapping[str, Any], buffer: Any, dims: Sequence[str], where: str) -> tuple[int, int, int]:
    """Check a buffer state's ``dims`` (integers that must equal the attributes of ``buffer`` of the same names) and
    return its (size, ptr, seed), with 0 <= size <= capacity and ptr == size until the buffer is full.

    Raises:
        ValueError: a mismatch or a malformed entry (the message names it, under ``where``).
    """
    for key in dims:
        if ckpt.get(state, key, int, where) != getattr(buffer, key):
            raise ValueError(f"{where}.{key} = {state[key]} in the state, {getattr(buffer, key)} here")
    n = ckpt.get(state, "size", int, where)
    ptr = ckpt.get(state, "ptr", int, where)
    seed = ckpt.get(state, "seed", int, where)
    capacity = buffer.capacity
    if not 0 <= n <= capacity:
        raise ValueError(f"{where}.size = {n}: must be in [0, capacity = {capacity}]")
    if not 0 <= ptr < capacity or (n < capacity and ptr != n):
        raise ValueError(f"{where}.ptr = {ptr}: must be size = {n} until the buffer is full, then in [0, {capacity})")
    return n, ptr, seed


class ReplayBuffer:
    """FIFO replay memory for ``n_runs`` independent runs.

    Args:
        n_runs: number of runs R (leading axis of everything).
        obs_dim: observation length.
        act_dim: action length.
        capacity: transitions kept per run; the oldest are overwritten.
        seed: user seed; run r samples with a generator seeded from ``(seed, r)``.
        device: where the storage and the sampled batches live (the learner's device; default CPU).
    """

    def __init__(self, n_runs: int, obs_dim: int, act_dim: int, capacity: int, seed: int,
                 device: str | torch.device = "cpu") -> None:
        self.n_runs, self.obs_dim, self.act_dim, self.capacity = positive_integers(
            "ReplayBuffer", n_runs=n_runs, obs_dim=obs_dim, act_dim=act_dim, capacity=capacity)
        self.seed = int(seed)
        self.device = dev = torch.device(device)
        shape = (self.n_runs, self.capacity)
        self._obs = torch.zeros((*shape, self.obs_dim), dtype=torch.float32, device=dev)
        self._next_obs = torch.zeros((*shape, self.obs_dim), dtype=torch.float32, device=dev)
        self._act = torch.zeros((*shape, self.act_dim), dtype=torch.float32, device=dev)
        self._rew = torch.zeros(shape, dtype=torch.float32, device=dev)
        self._done = torch.zeros(shape, dtype=torch.float32, device=dev)
        self._ptr = 0
        self._size = 0
        self._rngs = [np.random.default_rng(run_seed_sequence(seed, r, STREAM_REPLAY)) for r in range(self.n_runs)]
        # Offsets that turn per-run indices into indices of the (R * capacity) flattened storage.
        self._run_offset = (np.arange(self.n_runs, dtype=np.int64) * self.capacity)[:, None]
        self._out: dict[int, Batch] = {}

    def __len__(self) -> int:
        """Transitions stored per run (the same for every run)."""
        return self._size

    def _as_rows(self, x: Any, width: int | None, name: str) -> np.ndarray:
        """``x`` as float32 ``(R, n, width)`` (or ``(R, n)`` when ``width`` is None), checking its shape."""
        arr = np.asarray(x, dtype=np.float32)
        lead = arr.shape if width is None else arr.shape[:-1]
        if arr.ndim < 1 or arr.shape[0] != self.n_runs or len(lead) > 2 or (
            width is not None and (arr.ndim < 2 or arr.shape[-1] != width)
        ):
            want = "(R,) or (R, n)" if width is None else f"(R, {width}) or (R, n, {width})"
            raise ValueError(f"ReplayBuffer.add: {name} has shape {arr.shape}, expected {want} with R={self.n_runs}")
        if width is None:
            return arr.reshape(self.n_runs, -1)
        return arr.reshape(self.n_runs, -1, width)

    def add(self, obs: Any, act: Any, rew: Any, next_obs: Any, done: Any) -> None:
        """Store one transition per run (or ``n`` per run, e.g. one per UAV sharing a policy).

        Args:
            obs: ``(R, obs_dim)`` or ``(R, n, obs_dim)``.
            act: ``(R, act_dim)`` or ``(R, n, act_dim)``.
            rew: ``(R,)`` or ``(R, n)``.
            next_obs: like ``obs``.
            done: like ``rew``; true only for termination (see :class:`Batch`).
        """
        o = self._as_rows(obs, self.obs_dim, "obs")
        n = o.shape[1]
        parts = (
            (self._obs, o),
            (self._act, self._as_rows(act, self.act_dim, "act")),
            (self._rew, self._as_rows(rew, None, "rew")),
            (self._next_obs, self._as_rows(next_obs, self.obs_dim, "next_obs")),
            (self._done, self._as_rows(done, None, "done")),
        )
        for _, arr in parts:
            if arr.shape[1] != n:
                raise ValueError(f"ReplayBuffer.add: inconsistent transition counts {arr.shape[1]} vs {n}")
        if n > self.capacity:
            raise ValueError(f"ReplayBuffer.add: {n} transitions per run exceed the capacity {self.capacity}")
        idx = (self._ptr + np.arange(n)) % self.capacity
        idx_t = torch.from_numpy(idx).to(self.device)
        for store, arr in parts:
            store[:, idx_t] = torch.from_numpy(arr).to(self.device)
        self._ptr = int((self._ptr + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)

    def sample(self, batch_size: int) -> Batch:
        """Draw ``batch_size`` transitions per run, uniformly with replacement, run r from its own generator.

        The returned tensors are reused by the next call with the same ``batch_size``; copy them if kept.
        """
        flat = sample_rows(self._rngs, self._size, batch_size, self._run_offset, "ReplayBuffer", self.device)
        out = self._out.get(batch_size)
        if out is None:
            dev = self.device
            out = Batch(
                obs=torch.empty((self.n_runs, batch_size, self.obs_dim), device=dev),
                act=torch.empty((self.n_runs, batch_size, self.act_dim), device=dev),
                rew=torch.empty((self.n_runs, batch_size), device=dev),
                next_obs=torch.empty((self.n_runs, batch_size, self.obs_dim), device=dev),
                done=torch.empty((self.n_runs, batch_size), device=dev),
            )
            self._out[batch_size] = out
        rc = self.n_runs * self.capacity
        torch.index_select(self._obs.view(rc, self.obs_dim), 0, flat, out=out.obs.view(-1, self.obs_dim))
        torch.index_select(self._act.view(rc, self.act_dim), 0, flat, out=out.act.view(-1, self.act_dim))
        torch.index_select(self._rew.view(rc), 0, flat, out=out.rew.view(-1))
        torch.index_select(self._next_obs.view(rc, self.obs_dim), 0, flat, out=out.next_obs.view(-1, self.obs_dim))
        torch.index_select(self._done.view(rc), 0, flat, out=out.done.view(-1))
        return out

    def reward_moments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per run, over the stored transitions: the mean reward of the non-terminal ones, of the terminal ones (NaN
        when none is stored) and the standard deviation of the non-terminal ones; each ``(R, 1)`` float64 (the
        layout of :class:`~marl_isac.agents.learner.RewardNorm` for a memory shared by a group's agents)."""
        mean, mean_done, std = reward_moments(self._rew[:, : self._size], self._done[:, : self._size])
        return mean[:, None], mean_done[:, None], std[:, None]

    def normalize_rewards(self, norm: Any) -> None:
        """Map every stored reward with ``norm`` (a :class:`~marl_isac.agents.learner.RewardNorm` whose arrays hold
        one value per run, or per member for :class:`~marl_isac.agents.sac.AgentReplayBuffer`)."""
        n = self._size
        shift, shift_done, scale = (
            torch.as_tensor(np.reshape(x, (self.n_runs, 1)), dtype=torch.float64, device=self.device)
            for x in (norm.shift, norm.shift_done, norm.scale))
        rew = self._rew[:, :n].to(torch.float64)
        done = terminal(self._done[:, :n])
        self._rew[:, :n] = ((rew - torch.where(done, shift_done, shift)) / scale).to(torch.float32)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly: the stored transitions (filled part only, as tensors), the cursor
        and each run's numpy generator state (a JSON-able mapping; see :mod:`marl_isac.checkpoint`)."""
        n = self._size
        return {
            "n_runs": self.n_runs,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "capacity": self.capacity,
            "seed": self.seed,
            "ptr": self._ptr,
            "size": n,
            "obs": self._obs[:, :n].clone(),
            "act": self._act[:, :n].clone(),
            "rew": self._rew[:, :n].clone(),
            "next_obs": self._next_obs[:, :n].clone(),
            "done": self._done[:, :n].clone(),
            "rng": [rng.bit_generator.state for rng in self._rngs],
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict`; the buffer's shape (runs, dims, capacity) must match.

        Every entry is checked before anything changes.

        Raises:
            ValueError: another shape, or a malformed entry (type, shape, dtype, cursor out of range; the message
                names it).
        """
        where = "buffer"
        n, ptr, seed = read_cursor(state, self, ("n_runs", "obs_dim", "act_dim", "capacity"), where)
        R = self.n_runs
        shapes = {"obs": (R, n, self.obs_dim), "act": (R, n, self.act_dim), "rew": (R, n),
                  "next_obs": (R, n, self.obs_dim), "done": (R, n)}
        data = {name: ckpt.get_tensor(state, name, shape, torch.float32, where) for name, shape in shapes.items()}
        rng_states = ckpt.get_list(state, "rng", R, where)
        for r, st in enumerate(rng_states):  # validate on a scratch generator first
            ckpt.set_numpy_state(np.random.default_rng(0), st, f"{where}.rng.{r}")
        for name, src in data.items():
            store = getattr(self, f"_{name}")
            store.zero_()
            store[:, :n] = src
        self._size = n
        self._ptr = ptr
        self.seed = seed
        for r, (rng, st) in enumerate(zip(self._rngs, rng_states, strict=True)):
            ckpt.set_numpy_state(rng, st, f"{where}.rng.{r}")
