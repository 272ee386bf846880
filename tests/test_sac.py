"""Tests of the batched SAC learner and its replay buffer (marl_isac.agents.sac / .replay)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from marl_isac.agents.replay import Batch, ReplayBuffer
from marl_isac.agents.sac import (
    AgentConfig,
    AgentReplayBuffer,
    BatchedSAC,
    PerAgentSAC,
    SACConfig,
    load_sac_config,
    squashed_gaussian_log_prob,
)
from marl_isac.agents.sac_backends import make_sac
from marl_isac.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
SMALL = SACConfig(hidden=32, layers=2, batch_size=16, buffer_size=256, warmup_steps=0)


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    """Tiny networks: one intra-op thread is fastest and avoids OpenMP spinning on a shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _fill(buf: ReplayBuffer, n: int, rng: np.random.Generator, scale: np.ndarray | None = None) -> None:
    """Add ``n`` random transitions per run; ``scale[r]`` multiplies run r's observations and rewards."""
    R = buf.n_runs
    s = np.ones(R) if scale is None else scale
    for _ in range(n):
        buf.add(
            rng.normal(size=(R, buf.obs_dim)) * s[:, None],
            rng.uniform(-1, 1, size=(R, buf.act_dim)),
            rng.normal(size=R) * s,
            rng.normal(size=(R, buf.obs_dim)) * s[:, None],
            (rng.random(R) < 0.1).astype(np.float32),
        )


def _params(agent: BatchedSAC, run: int) -> list[torch.Tensor]:
    """Run ``run``'s actor, critic and target tensors plus its temperature."""
    R = agent.n_runs
    out = [t.detach()[run] for t in agent.actor_w + agent.actor_b]
    for group in (agent.critic_w, agent.critic_b, agent.target_w, agent.target_b):
        out += [t.detach()[c * R + run] for t in group for c in range(2)]
    return [*out, agent.log_alpha.detach()[run : run + 1]]


# ---------------------------------------------------------------- shapes, bounds, densities


def test_act_shapes_and_bounds() -> None:
    agent = BatchedSAC(5, 3, 4, SMALL, seed=1)
    obs = np.random.default_rng(0).normal(size=(4, 5)) * 100.0  # large inputs: saturated tanh
    for det in (False, True):
        a = agent.act(obs, deterministic=det)
        assert a.shape == (4, 3) and a.dtype == np.float32
        assert np.all(np.abs(a) <= 1.0)
    many = agent.act(np.zeros((4, 7, 5)), deterministic=False)
    assert many.shape == (4, 7, 3)
    np.testing.assert_array_equal(agent.act(obs, True), agent.act(obs, True))
    mean, _ = agent._actor_head(torch.as_tensor(obs, dtype=torch.float32).unsqueeze(1))
    np.testing.assert_allclose(agent.act(obs, True), torch.tanh(mean)[:, 0].detach().numpy(), rtol=1e-6)
    r = agent.random_action()
    assert r.shape == (4, 3) and np.all(np.abs(r) <= 1.0)
    with pytest.raises(ValueError):
        agent.act(np.zeros((3, 5)))


@pytest.mark.parametrize("backend", ["kernel", "autograd"])
def test_update_names_a_misshapen_batch_field_and_changes_nothing(backend: str) -> None:
    R, B, D, A = 2, 6, 5, 3
    agent = make_sac(D, A, R, dataclasses.replace(SMALL, backend=backend), seed=0)
    good = Batch(torch.zeros(R, B, D), torch.zeros(R, B, A), torch.zeros(R, B), torch.zeros(R, B, D),
                 torch.zeros(R, B))
    before = [t.clone() for t in _params(agent, 0) + _params(agent, 1)] if backend == "kernel" else None
    for field in Batch._fields:
        value = getattr(good, field)
        for bad in (value[:1], value[..., None], value[:, :0]):
            with pytest.raises(ValueError, match=rf"update: batch\.{field} has shape"):
                agent.update(good._replace(**{field: bad}))
    assert agent.n_updates == 0
    if before is not None:
        for x, y in zip(before, _params(agent, 0) + _params(agent, 1), strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
    assert set(agent.update(good)) >= {"critic_loss", "actor_loss", "alpha"} and agent.n_updates == 1


def test_tanh_gaussian_log_prob_analytic_and_normalised() -> None:
    torch.manual_seed(0)
    mean = torch.tensor([[0.3, -1.2, 2.0]], dtype=torch.float64)
    log_std = torch.tensor([[-0.5, 0.4, -2.0]], dtype=torch.float64)
    u = mean + log_std.exp() * torch.randn(1000, 3, dtype=torch.float64)
    got = squashed_gaussian_log_prob(mean, log_std, u)
    # Independent change of variables: p_a(a) = N(atanh a; mean, std) / (1 - a^2), a = tanh(u).
    a = torch.tanh(u)
    normal = torch.distributions.Normal(mean, log_std.exp())
    want = (normal.log_prob(u) - torch.log1p(-a.square())).sum(-1)
    finite = torch.isfinite(want)
    torch.testing.assert_close(got[finite], want[finite], rtol=1e-9, atol=1e-8)
    # The squashed 1-D density integrates to one over (-1, 1).
    for m, ls in ((0.3, -0.5), (-1.2, 0.4), (1.5, -1.0)):
        grid_u = torch.linspace(-12, 12, 200_001, dtype=torch.float64)
        grid_a = torch.tanh(grid_u)
        dens = squashed_gaussian_log_prob(
            torch.tensor([[m]], dtype=torch.float64), torch.tensor([[ls]], dtype=torch.float64), grid_u[:, None]
        ).exp()
        assert abs(torch.trapezoid(dens, grid_a).item() - 1.0) < 1e-4
    # Monte-Carlo: E[-log p(a)] of the learner's own sampler matches the entropy estimated via a histogram.
    agent = BatchedSAC(2, 1, 1, SMALL, seed=3)
    obs = torch.zeros(1, 200_000, 2)
    eps = torch.randn(1, 200_000, 1, generator=torch.Generator().manual_seed(5))
    with torch.no_grad():
        act, logp = agent._sample(obs, eps)
    mean1, log_std1 = agent._actor_head(obs[:, :1])
    ref = squashed_gaussian_log_prob(mean1.detach(), log_std1.detach(), torch.atanh(act.clamp(-1 + 1e-7, 1 - 1e-7)))
    torch.testing.assert_close(logp[0, :1000], ref[0, :1000], rtol=1e-3, atol=1e-3)
    hist, edges = np.histogram(act.numpy().ravel(), bins=400, range=(-1, 1), density=True)
    width = edges[1] - edges[0]
    nz = hist > 0
    hist_entropy = -np.sum(hist[nz] * np.log(hist[nz]) * width)
    assert abs(float(-logp.mean()) - hist_entropy) < 0.02


# ---------------------------------------------------------------- update mechanics


def test_soft_update_math_and_losses() -> None:
    cfg = SACConfig(hidden=16, layers=2, batch_size=8, buffer_size=64, tau=0.1)
    agent = BatchedSAC(3, 2, 2, cfg, seed=0)
    buf = agent.make_buffer()
    _fill(buf, 40, np.random.default_rng(0))
    agent.update(buf.sample(8))  # targets and critics now differ
    old_target = [t.clone() for t in agent.target_w + agent.target_b]
    info = agent.update(buf.sample(8))
    new_critic = [t.detach() for t in agent.critic_w + agent.critic_b]
    for tgt, old, new in zip(agent.target_w + agent.target_b, old_target, new_critic, strict=True):
        torch.testing.assert_close(tgt, 0.9 * old + 0.1 * new, rtol=1e-6, atol=1e-7)
    assert set(info) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy"}
    for v in info.values():
        assert v.shape == (2,) and np.all(np.isfinite(v))
    assert np.all(info["critic_loss"] >= 0)


def test_one_adam_over_stacked_params_is_independent_adams() -> None:
    g = torch.Generator().manual_seed(0)
    R = 3
    stacked = torch.randn(R, 5, 4, generator=g).requires_grad_(True)
    singles = [stacked[r].detach().clone().requires_grad_(True) for r in range(R)]
    opt = torch.optim.Adam([stacked], lr=1e-2, fused=True)
    opts = [torch.optim.Adam([p], lr=1e-2, fused=True) for p in singles]
    for _ in range(20):
        grads = torch.randn(R, 5, 4, generator=g) * torch.tensor([1e-3, 1.0, 1e3])[:, None, None]
        stacked.grad = grads.clone()
        opt.step()
        for r in range(R):
            singles[r].grad = grads[r].clone()
            opts[r].step()
    for r in range(R):
        torch.testing.assert_close(stacked.detach()[r], singles[r].detach(), rtol=0, atol=0)


def test_runs_in_a_batch_are_independent() -> None:
    """Run 0 of an R=2 model whose run 1 sees garbage equals the single run of an R=1 model, same seed."""
    steps = 15
    one = BatchedSAC(4, 2, 1, SMALL, seed=7)
    two = BatchedSAC(4, 2, 2, SMALL, seed=7)
    for a, b in zip(_params(one, 0), _params(two, 0), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    buf1 = one.make_buffer()
    buf2 = two.make_buffer()
    rng1 = np.random.default_rng(11)
    garbage = np.random.default_rng(99)
    for _ in range(steps):
        o, a, r, o2, d = rng1.normal(size=4), rng1.uniform(-1, 1, 2), rng1.normal(), rng1.normal(size=4), 0.0
        buf1.add(o[None], a[None], [r], o2[None], [d])
        buf2.add(
            np.stack([o, garbage.normal(size=4) * 1e3]),
            np.stack([a, garbage.uniform(-1, 1, 2)]),
            [r, garbage.normal() * 1e4],
            np.stack([o2, garbage.normal(size=4) * 1e3]),
            [d, 1.0],
        )
        act1 = one.act(o[None])
        act2 = two.act(np.stack([o, garbage.normal(size=4)]))
        np.testing.assert_array_equal(act1[0], act2[0])
        info1 = one.update(buf1.sample(SMALL.batch_size))
        info2 = two.update(buf2.sample(SMALL.batch_size))
        for k in info1:
            np.testing.assert_allclose(info1[k][0], info2[k][0], rtol=1e-6, atol=1e-7)
    for a, b in zip(_params(one, 0), _params(two, 0), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    # ... and run 1 really did learn something different.
    assert not torch.allclose(two.actor_w[1].detach()[0], two.actor_w[1].detach()[1])


def test_save_load_round_trip_continues_identically(tmp_path: Path) -> None:
    cfg = SMALL
    agent = BatchedSAC(3, 2, 2, cfg, seed=4)
    buf = agent.make_buffer()
    _fill(buf, 50, np.random.default_rng(1))
    for _ in range(5):
        agent.update(buf.sample(cfg.batch_size))
    agent.act(np.zeros((2, 3)))
    path = tmp_path / "ckpt" / "sac.pt"
    agent.save(path, extra={"replay": buf.state_dict(), "episode": 3})
    assert [p.name for p in path.parent.iterdir()] == ["sac.pt"]  # no temp file left behind

    def continue_(ag: BatchedSAC, bf: ReplayBuffer) -> list[np.ndarray]:
        out = []
        rng = np.random.default_rng(2)
        for _ in range(4):
            _fill(bf, 3, rng)
            out.append(ag.act(np.ones((2, 3))))
            out.append(ag.random_action())
            out.extend(ag.update(bf.sample(cfg.batch_size)).values())
        out += [p.detach().numpy().copy() for p in ag.actor_w + ag.critic_w + ag.target_w]
        return out

    first = continue_(agent, buf)
    fresh = BatchedSAC(3, 2, 2, cfg, seed=123)
    fresh_buf = ReplayBuffer(2, 3, 2, cfg.buffer_size, seed=123)
    extra = fresh.load(path)
    assert extra["episode"] == 3
    fresh_buf.load_state_dict(extra["replay"])
    second = continue_(fresh, fresh_buf)
    assert len(first) == len(second)
    for x, y in zip(first, second, strict=True):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError):
        BatchedSAC(3, 2, 3, cfg, seed=0).load(path)


def test_atomic_save_keeps_old_file_on_failure(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    agent = BatchedSAC(2, 1, 1, SMALL, seed=0)
    path = tmp_path / "a.pt"
    agent.save(path)
    before = path.read_bytes()

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        agent.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["a.pt"]


# ---------------------------------------------------------------- replay buffer


def test_replay_buffer_wraparound_sampling_and_state() -> None:
    buf = ReplayBuffer(2, 1, 1, capacity=5, seed=0)
    for i in range(7):
        buf.add([[i], [100 + i]], [[0.0], [0.0]], [i, 100 + i], [[i + 1], [101 + i]], [0, 0])
    assert len(buf) == 5
    b = buf.sample(64)
    assert isinstance(b, Batch)
    assert b.obs.shape == (2, 64, 1) and b.rew.shape == (2, 64) and b.done.shape == (2, 64)
    assert set(b.obs[0, :, 0].tolist()) <= {2.0, 3.0, 4.0, 5.0, 6.0}
    assert set(b.obs[1, :, 0].tolist()) <= {102.0, 103.0, 104.0, 105.0, 106.0}
    torch.testing.assert_close(b.next_obs, b.obs + 1)
    torch.testing.assert_close(b.rew, b.obs[..., 0])
    state = buf.state_dict()
    again = ReplayBuffer(2, 1, 1, capacity=5, seed=42)
    again.load_state_dict(state)
    x, y = buf.sample(16), again.sample(16)
    for u, v in zip(x, y, strict=True):
        torch.testing.assert_close(u, v, rtol=0, atol=0)
    buf.add(np.zeros((2, 3, 1)), np.zeros((2, 3, 1)), np.zeros((2, 3)), np.zeros((2, 3, 1)), np.zeros((2, 3)))
    assert len(buf) == 5
    with pytest.raises(ValueError):
        buf.add(np.zeros((3, 1)), np.zeros((3, 1)), np.zeros(3), np.zeros((3, 1)), np.zeros(3))
    with pytest.raises(RuntimeError):
        ReplayBuffer(1, 1, 1, 4, 0).sample(2)


# ---------------------------------------------------------------- configuration


def test_config_defaults_follow_table_1() -> None:
    c = SACConfig()
    assert (c.hidden, c.layers, c.batch_size, c.gamma, c.tau) == (128, 3, 128, 0.99, 0.005)
    assert SACConfig.from_mapping(c.to_dict()) == c


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lr_actor", 0.0),
        ("lr_critic", -1e-3),
        ("lr_alpha", float("nan")),
        ("gamma", 1.0),
        ("gamma", 0.0),
        ("tau", 0.0),
        ("tau", 1.5),
        ("batch_size", 0),
        ("batch_size", 12.5),
        ("hidden", True),
        ("layers", "3"),
        ("warmup_steps", -1),
        ("updates_per_step", 0),
        ("init_alpha", 0.0),
        ("autotune", 1),
        ("backend", "cuda"),
        ("backend", None),
        ("sharing", "per_uav"),
        ("actor", "mlp2"),
        ("critic", 3),
    ],
)
def test_config_rejects_bad_values(field: str, value: object) -> None:
    with pytest.raises(ConfigError) as exc:
        SACConfig.from_mapping({field: value})
    msg = str(exc.value)
    assert field in msg and repr(value) in msg and "must be" in msg


def test_config_rejects_unknown_keys_and_inconsistent_sizes(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown key.*learning_rate"):
        SACConfig.from_mapping({"learning_rate": 1e-3})
    with pytest.raises(ConfigError, match="buffer_size = 64.*batch_size = 128"):
        SACConfig.from_mapping({"buffer_size": 64})
    with pytest.raises(ConfigError, match="log_std_min"):
        SACConfig(log_std_min=3.0)
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "sac"\naction = "teleport"\n[sac]\n')
    with pytest.raises(ConfigError, match="action = 'teleport'"):
        load_sac_config(bad)
    bad.write_text('kind = "ppo"\n')
    with pytest.raises(ConfigError, match="kind = 'ppo'"):
        load_sac_config(bad)
    bad.write_text("[sac]\ngamma = 2.0\n")
    with pytest.raises(ConfigError, match="bad.toml.*sac.gamma = 2.0"):
        load_sac_config(bad)
    bad.write_text("[sac\n")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_sac_config(bad)


def test_shipped_agent_files() -> None:
    main = load_sac_config(REPO / "agents" / "sac.toml")
    mrt = load_sac_config(REPO / "agents" / "sac_mrt_power.toml")
    assert isinstance(main, AgentConfig) and main.kind == "sac"
    assert main.action == "velocity" and mrt.action == "velocity_power"
    assert main.sac.batch_size == 128 and main.sac.buffer_size == 100_000 and main.sac.warmup_steps == 1000
    assert (main.sac.backend, main.sac.sharing, main.sac.actor, main.sac.critic) == ("kernel", "shared", "mlp", "mlp")
    ind = load_sac_config(REPO / "agents" / "sac_independent.toml")
    auto = load_sac_config(REPO / "agents" / "sac_autograd.toml")
    assert (ind.sac.sharing, ind.sac.backend) == ("independent", "kernel")
    assert (auto.sac.sharing, auto.sac.backend) == ("shared", "autograd")
    paper = load_sac_config(REPO / "agents" / "sac_paper.toml")  # Algorithm 2 as published: the code's defaults
    assert {k for k, v in paper.sac.to_dict().items() if SACConfig().to_dict()[k] != v} == set()
    beyond = {"shaping", "reward_norm", "exploration", "warmup_actions", "time_input", "n_step"}
    # apart from what they are about, the others are agents/sac_paper.toml
    multi = load_sac_config(REPO / "agents" / "sac_multi.toml")  # the default learner without its reward handling
    for other, changed in ((main, beyond), (multi, beyond - {"shaping", "reward_norm", "n_step"}), (ind, {"sharing"}),
                           (auto, {"backend"})):
        diff = {k for k, v in other.sac.to_dict().items() if paper.sac.to_dict()[k] != v}
        assert diff == changed, diff


# ---------------------------------------------------------------- real learning


class PointOnLine:
    """x in [-2, 2] starts at +-U(0.5, 2); action a in [-1, 1] moves it by 0.25 a; reward -|x'|; 20 steps."""

    horizon = 20

    def __init__(self, n_runs: int, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.n = n_runs
        self.x = np.zeros(n_runs)
        self.t = 0

    def reset(self) -> np.ndarray:
        self.x = self.rng.uniform(0.5, 2.0, self.n) * self.rng.choice([-1.0, 1.0], self.n)
        self.t = 0
        return self.obs()

    def obs(self) -> np.ndarray:
        return np.stack([self.x, np.full(self.n, self.t / self.horizon)], axis=1).astype(np.float32)

    def step(self, a: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        self.x = np.clip(self.x + 0.25 * a[:, 0], -2.0, 2.0)
        self.t += 1
        return self.obs(), -np.abs(self.x), self.t >= self.horizon


def _evaluate(policy: Callable[[np.ndarray], np.ndarray], n_runs: int, episodes: int, seed: int) -> np.ndarray:
    env = PointOnLine(n_runs, seed)
    total = np.zeros(n_runs)
    for _ in range(episodes):
        o = env.reset()
        done = False
        while not done:
            o, r, done = env.step(policy(o))
            total += r
    return total / episodes


@pytest.mark.parametrize("backend", ["kernel", pytest.param("autograd", marks=pytest.mark.slow)])
def test_sac_learns_point_on_a_line(backend: str) -> None:
    torch.manual_seed(0)
    cfg = SACConfig(hidden=64, layers=2, batch_size=64, buffer_size=5000, warmup_steps=200,
                    lr_actor=1e-3, lr_critic=1e-3, lr_alpha=1e-3, gamma=0.9, tau=0.01, backend=backend)
    R = 2
    agent = make_sac(2, 1, R, cfg, seed=0)
    buf = agent.make_buffer()
    env = PointOnLine(R, seed=1)
    o = env.reset()
    for step in range(1800):
        a = agent.random_action() if step < cfg.warmup_steps else agent.act(o)
        o2, r, trunc = env.step(a)
        buf.add(o, a, r, o2, np.zeros(R))  # time-limit end: truncation, so it bootstraps
        o = env.reset() if trunc else o2
        if step >= cfg.warmup_steps:
            agent.update(buf.sample(cfg.batch_size))
    rng = np.random.default_rng(3)
    learned = _evaluate(lambda x: agent.act(x, deterministic=True), R, 10, seed=5)
    random = _evaluate(lambda x: rng.uniform(-1, 1, (R, 1)), R, 10, seed=5)
    # Random: about -24 (|x| stays ~1.2 for 20 steps); reaching 0 in <= 8 steps and staying: about -5.
    assert np.all(random < -15.0), random
    assert np.all(learned > -9.0), (learned, random)
    assert np.all(learned > random + 10.0), (learned, random)
    assert math.isfinite(float(agent.alpha.mean()))


def test_hand_written_gradients_match_autograd() -> None:
    """The update's hand-written backward passes give autograd's gradients of eqs. (18)-(19) and J(kappa)."""
    cfg = SACConfig(hidden=24, layers=2, batch_size=32, buffer_size=256, warmup_steps=0)
    R = 3
    agent = BatchedSAC(4, 2, R, cfg, seed=6)
    buf = agent.make_buffer()
    _fill(buf, 100, np.random.default_rng(4))
    for _ in range(3):
        agent.update(buf.sample(cfg.batch_size))
    before = agent.state_dict()
    batch = Batch(*(t.clone() for t in buf.sample(cfg.batch_size)))
    agent.update(batch)
    B, A = cfg.batch_size, 2

    def leaves(ts: list[torch.Tensor]) -> list[torch.Tensor]:
        return [t.detach().clone().double().requires_grad_(True) for t in ts]

    def mlp(x: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor]) -> torch.Tensor:
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            x = torch.baddbmm(b, x, w)
            x = x.relu() if i < len(ws) - 1 else x
        return x

    def q(o: torch.Tensor, a: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor]) -> torch.Tensor:
        x = torch.cat((o, a), -1).repeat(2, 1, 1)
        return mlp(x, ws, bs).view(2, R, -1)

    def sample(o: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor], eps: torch.Tensor):
        mean, log_std = mlp(o, ws, bs).split(A, -1)
        log_std = log_std.clamp(cfg.log_std_min, cfg.log_std_max)
        u = mean + log_std.exp() * eps
        return torch.tanh(u), squashed_gaussian_log_prob(mean, log_std, u)

    obs, act, rew, next_obs, done = (t.double() for t in batch)
    gens = [torch.Generator().manual_seed(0) for _ in range(R)]
    for g, st in zip(gens, before["noise_gens"], strict=True):
        g.set_state(st)
    eps = torch.stack([torch.randn((2, B, A), generator=g) for g in gens]).double()
    alpha = before["log_alpha"].double().exp().unsqueeze(1)
    aw, ab = leaves(before["actor_w"]), leaves(before["actor_b"])
    cw, cb = leaves(before["critic_w"]), leaves(before["critic_b"])
    with torch.no_grad():
        next_a, next_logp = sample(next_obs, aw, ab, eps[:, 0])
        qn = q(next_obs, next_a, [t.double() for t in before["target_w"]], [t.double() for t in before["target_b"]])
        y = rew + (1 - done) * cfg.gamma * (torch.minimum(qn[0], qn[1]) - alpha * next_logp)
    (q(obs, act, cw, cb) - y).square().mean(2).sum().backward()
    got_w, got_b = agent._critic_gw, agent._critic_gb
    for ref, got in zip([t.grad for t in cw + cb], got_w + got_b, strict=True):
        torch.testing.assert_close(got.double(), ref, rtol=1e-4, atol=1e-6)
    # The actor's gradient is taken against the critics after their step (the weights the agent now has).
    pi, logp = sample(obs, aw, ab, eps[:, 1])
    qp = q(obs, pi, [t.detach().double() for t in agent.critic_w], [t.detach().double() for t in agent.critic_b])
    (alpha * logp - torch.minimum(qp[0], qp[1])).mean(1).sum().backward()
    for ref, got in zip([t.grad for t in aw + ab], agent._actor_gw + agent._actor_gb, strict=True):
        torch.testing.assert_close(got.double(), ref, rtol=1e-4, atol=1e-6)
    la = before["log_alpha"].double().requires_grad_(True)
    (-la.exp() * (logp.detach().mean(1) + agent.target_entropy)).sum().backward()
    torch.testing.assert_close(agent._alpha_grad.double(), la.grad, rtol=1e-5, atol=1e-7)


# ---------------------------------------------------------------- independent SAC (sharing = "independent")


def _member_tensors(agent: PerAgentSAC, agent_index: int) -> dict[str, list[torch.Tensor]]:
    """Every run's actor, critic and target tensors of UAV ``agent_index`` (member r * n + i), either backend."""
    inner, n, R = agent.inner, agent.n_agents, agent.n_runs
    members = [r * n + agent_index for r in range(R)]
    if isinstance(inner, BatchedSAC):
        M = inner.n_runs
        crit = [m + c * M for c in range(2) for m in members]
        return {"actor": [t.detach()[members] for t in inner.actor_w + inner.actor_b],
                "critic": [t.detach()[crit] for t in inner.critic_w + inner.critic_b],
                "target": [t.detach()[crit] for t in inner.target_w + inner.target_b]}
    return {"actor": [t.detach()[members] for t in inner.parameters("actor").values()],
            "critic": [t.detach()[:, members] for t in inner.parameters("critic").values()],
            "target": [t.detach()[:, members] for t in inner.parameters("target").values()]}


@pytest.mark.parametrize("backend", ["kernel", "autograd"])
def test_independent_agents_learn_only_from_their_own_transitions(backend: str) -> None:
    """Two UAVs, two runs: zeroing UAV 1's rewards changes UAV 1's critics and actor, and leaves UAV 0's networks
    exactly as they were; the two UAVs' actors differ, and each is moved by its updates."""
    cfg = dataclasses.replace(SMALL, sharing="independent", backend=backend)
    R, n = 2, 2
    learners = [make_sac(3, 2, R, cfg, seed=5, n_agents=n) for _ in range(2)]
    assert all(isinstance(x, PerAgentSAC) and x.inner.n_runs == R * n for x in learners)
    start = _member_tensors(learners[0], 1)
    buffers = [x.make_buffer() for x in learners]
    assert isinstance(buffers[0], AgentReplayBuffer) and buffers[0].n_runs == R * n
    rng = np.random.default_rng(0)
    for _ in range(60):
        o, a = rng.normal(size=(R, n, 3)), rng.uniform(-1, 1, (R, n, 2))
        rew, o2, d = rng.normal(size=(R, n)) + 1.0, rng.normal(size=(R, n, 3)), np.zeros((R, n))
        buffers[0].add(o, a, rew, o2, d)
        buffers[1].add(o, a, rew * np.array([1.0, 0.0]), o2, d)  # UAV 1 never rewarded in the second learner
    for _ in range(8):
        for x, b in zip(learners, buffers, strict=True):
            info = x.update(b.sample(cfg.batch_size))
            assert all(v.shape == (R,) for v in info.values())
    same, other = _member_tensors(learners[0], 0), _member_tensors(learners[1], 0)
    for kind in same:
        for p, q in zip(same[kind], other[kind], strict=True):
            torch.testing.assert_close(p, q, rtol=0, atol=0)
    mine, zeroed = _member_tensors(learners[0], 1), _member_tensors(learners[1], 1)
    for kind in ("critic", "actor"):
        assert max(float((p - q).abs().max()) for p, q in zip(mine[kind], zeroed[kind], strict=True)) > 1e-4, kind
    for p, q in zip(same["actor"], mine["actor"], strict=True):  # the two UAVs' actors are not one network
        assert not torch.allclose(p, q)
    assert max(float((p - q).abs().max()) for p, q in zip(mine["actor"], start["actor"], strict=True)) > 1e-4
    # acting: UAV i of run r uses its own actor (changing UAV 0's observation leaves UAV 1's action alone)
    obs = rng.normal(size=(R, n, 3))
    act = learners[0].act(obs, deterministic=True)
    obs[:, 0] += 5.0
    act2 = learners[0].act(obs, deterministic=True)
    np.testing.assert_array_equal(act[:, 1], act2[:, 1])
    assert not np.allclose(act[:, 0], act2[:, 0])


def test_independent_state_dict_round_trip() -> None:
    cfg = dataclasses.replace(SMALL, sharing="independent")
    agent = make_sac(3, 2, 2, cfg, seed=1, n_agents=3)
    buf = agent.make_buffer()
    rng = np.random.default_rng(0)
    for _ in range(20):
        buf.add(rng.normal(size=(2, 3, 3)), rng.uniform(-1, 1, (2, 3, 2)), rng.normal(size=(2, 3)),
                rng.normal(size=(2, 3, 3)), np.zeros((2, 3)))
    agent.update(buf.sample(cfg.batch_size))
    state, bstate = agent.state_dict(), buf.state_dict()
    twin, tbuf = make_sac(3, 2, 2, cfg, seed=8, n_agents=3), agent.make_buffer()
    twin.load_state_dict(state)
    tbuf.load_state_dict(bstate)
    for x, y in ((agent, buf), (twin, tbuf)):
        x.update(y.sample(cfg.batch_size))
    np.testing.assert_array_equal(twin.act(np.ones((2, 3, 3))), agent.act(np.ones((2, 3, 3))))
    with pytest.raises(ValueError, match="n_agents"):
        make_sac(3, 2, 2, cfg, seed=8, n_agents=2).load_state_dict(state)
    with pytest.raises(ValueError, match="expected \\(2, 3, 3\\)"):
        buf.add(np.zeros((2, 2, 3)), np.zeros((2, 2, 2)), np.zeros((2, 2)), np.zeros((2, 2, 3)), np.zeros((2, 2)))


def test_independent_with_one_uav_is_shared_sac() -> None:
    """n = 1: sharing = "independent" is the shared learner, step for step (paper scenario, training loop)."""
    from marl_isac.config import load_scenario
    from marl_isac.train import Trainer, make_envs

    tiny = SACConfig(hidden=32, warmup_steps=60, batch_size=32, buffer_size=2000)
    trainers = []
    for sharing in ("shared", "independent"):
        spec = AgentConfig(sac=dataclasses.replace(tiny, sharing=sharing))
        t = Trainer(make_envs([load_scenario("paper")] * 2, "exact"), {"uav": spec}, seed=2, eval_every=0, threads=1)
        t.fit(3, progress=False)
        trainers.append(t)
    shared, independent = trainers
    assert isinstance(independent.groups[0].learner, PerAgentSAC)
    keys = ("reward", "crb_time_avg", "critic_loss", "actor_loss", "alpha")
    assert [[r[k] for k in keys] for r in shared.metrics] == [[r[k] for k in keys] for r in independent.metrics]
    inner = independent.groups[0].learner.inner
    for a, b in zip(_params(shared.groups[0].learner, 1), _params(inner, 1), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_independent_uavs_in_the_training_loop(tmp_path: Path) -> None:
    """Two UAVs with agents/sac_independent.toml (made tiny): one replay memory per UAV, per-run metrics,
    each UAV's evaluation policy is its own actor, and resume is exact."""
    from marl_isac.config import load_scenario
    from marl_isac.train import Trainer, make_envs, open_run, start_run

    text = (REPO / "agents" / "sac_independent.toml").read_text()
    for old, new in (("hidden = 128", "hidden = 32"), ("batch_size = 128", "batch_size = 32"),
                     ("buffer_size = 100_000", "buffer_size = 2000"), ("warmup_steps = 1000", "warmup_steps = 60")):
        assert old in text
        text = text.replace(old, new)
    spec = tmp_path / "ind.toml"
    spec.write_text(text)
    two = [load_scenario("two_uav")]
    full = Trainer(make_envs(two, "exact"), {"uav": str(spec)}, seed=4, eval_every=0, threads=1)
    full.fit(3, progress=False)
    g = full.groups[0]
    assert g.agents == ["uav_0", "uav_1"] and isinstance(g.learner, PerAgentSAC)
    assert isinstance(g.buffer, AgentReplayBuffer) and len(g.buffer) == 180  # 3 episodes x 60 steps per UAV
    obs = np.random.default_rng(0).normal(size=(1, 2, g.learner.obs_dim)).astype(np.float32)
    want = g.learner.act(obs, deterministic=True)
    policies = full.policies(0)
    for i, agent in enumerate(g.agents):
        np.testing.assert_allclose(policies[agent].act(obs[0, i], None), g.to_env(want[0, i]), rtol=1e-6)
    with start_run(tmp_path / "part", two, "exact", {"uav": str(spec)}, seed=4, eval_every=0,
                   checkpoint_every=1) as part:
        part.fit(2, progress=False)
    resumed = open_run(tmp_path / "part")
    resumed.fit(3, progress=False)
    for a, b in zip(_params(full.groups[0].learner.inner, 1), _params(resumed.groups[0].learner.inner, 1),
                    strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert [r["crb_time_avg"] for r in full.metrics] == [r["crb_time_avg"] for r in resumed.metrics]


# ---------------------------------------------------------------- exploration noise
def test_colored_noise_has_unit_variance_and_the_spectrum_asked_for() -> None:
    from marl_isac.agents.sac import colored_noise

    rng = np.random.default_rng(0)
    for n in (1, 2, 7, 60, 61):  # odd and even lengths (with and without a Nyquist bin)
        z = colored_noise(rng, (20_000,), n)
        assert z.shape == (20_000, n)
        assert np.all(np.abs(z.var(axis=0) - 1.0) < 0.06)  # every step of unit variance (4 sigma: 0.04)
    # the spectrum falls as 1 / f^exponent: pink halves the power per octave, white is flat
    for exponent, slope in ((1.0, -1.0), (0.0, 0.0), (2.0, -2.0)):
        z = colored_noise(rng, (20_000,), 64, exponent)
        power = (np.abs(np.fft.rfft(z, axis=-1)) ** 2).mean(axis=0)
        fitted = np.polyfit(np.log([2, 4, 8, 16]), np.log(power[[2, 4, 8, 16]]), 1)[0]
        assert abs(fitted - slope) < 0.1, (exponent, fitted)
    white = colored_noise(rng, (20_000,), 64, 0.0)
    pink = colored_noise(rng, (20_000,), 64)
    assert abs(np.corrcoef(white[:, 10], white[:, 11])[0, 1]) < 0.03
    assert np.corrcoef(pink[:, 10], pink[:, 11])[0, 1] > 0.4  # neighbouring steps move together


def test_pink_exploration_follows_the_episode_and_white_is_as_before() -> None:
    """With exploration = "pink" an episode's warm-up actions are uniform on [-1, 1] at every step but correlated
    over the episode, drawn again at every begin_episode; with "white" they are the independent draws of before."""
    pink = BatchedSAC(3, 2, 2, dataclasses.replace(SMALL, exploration="pink"), seed=4)
    steps = 50
    warm = []
    for _ in range(40):
        pink.begin_episode(steps)
        warm.append(np.stack([pink.random_action(1)[:, 0] for _ in range(steps)], axis=1))  # (R, steps, A)
    warm = np.stack(warm)  # (episodes, R, steps, A)
    assert np.all(np.abs(warm) <= 1.0)
    hist = np.histogram(warm, bins=4, range=(-1, 1))[0] / warm.size
    assert np.all(np.abs(hist - 0.25) < 0.02)  # uniform marginals
    lag1 = np.corrcoef(warm[:, :, :-1].ravel(), warm[:, :, 1:].ravel())[0, 1]
    assert lag1 > 0.4
    assert not np.allclose(warm[0], warm[1])  # a new sequence every episode
    # past the announced episode, and without one, the noise is white (the old draws)
    white = BatchedSAC(3, 2, 2, dataclasses.replace(SMALL, exploration="white"), seed=4)
    white.begin_episode(steps)
    fresh = BatchedSAC(3, 2, 2, dataclasses.replace(SMALL, exploration="white"), seed=4)
    assert np.array_equal(white.random_action(2), fresh.random_action(2))
    obs = np.zeros((2, 1, 3), dtype=np.float32)
    assert np.array_equal(white.act(obs), fresh.act(obs))
    # the stochastic actions of a pink episode use the episode's sequence: the same seed gives the same episode
    a, b = (BatchedSAC(3, 2, 8, dataclasses.replace(SMALL, exploration="pink"), seed=9) for _ in range(2))
    for learner in (a, b):
        learner.begin_episode(60)
    obs = np.zeros((8, 1, 3), dtype=np.float32)
    first = np.stack([a.act(obs) for _ in range(60)])  # (steps, R, 1, A), the same mean at every step
    assert all(np.array_equal(x, b.act(obs)) for x in first)
    centred = first - first.mean(axis=0)
    assert np.corrcoef(centred[:-1].ravel(), centred[1:].ravel())[0, 1] > 0.3
    white.begin_episode(60)
    steps = np.stack([white.act(obs[:2]) for _ in range(60)])
    centred = steps - steps.mean(axis=0)
    assert abs(np.corrcoef(centred[:-1].ravel(), centred[1:].ravel())[0, 1]) < 0.25
