"""The autograd SAC backend (marl_isac.agents.sac_autograd): the kernel's gradients and parameters from the same
weights, batch and noise; any nn.Module through factories; checkpoints; the backend in the training loop."""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn
from torch.func import functional_call

from marl_isac import checkpoint as ckpt
from marl_isac.agents.learner import Learner
from marl_isac.agents.replay import Batch, ReplayBuffer
from marl_isac.agents.sac import AgentConfig, BatchedSAC, SACConfig, load_sac_config
from marl_isac.agents.sac_autograd import AutogradSAC, copy_kernel_weights
from marl_isac.agents.sac_backends import make_sac
from marl_isac.config import load_scenario
from marl_isac.errors import ConfigError
from marl_isac.train import Trainer, make_envs, open_run, start_run

SMALL = SACConfig(hidden=32, layers=2, batch_size=16, buffer_size=256, warmup_steps=0, backend="autograd")


@pytest.fixture(autouse=True, scope="module")
def _one_thread() -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _fill(buf: ReplayBuffer, n: int, rng: np.random.Generator) -> None:
    R = buf.n_runs
    for _ in range(n):
        buf.add(rng.normal(size=(R, buf.obs_dim)), rng.uniform(-1, 1, size=(R, buf.act_dim)), rng.normal(size=R),
                rng.normal(size=(R, buf.obs_dim)), (rng.random(R) < 0.1).astype(np.float32))


def _kernel_view(agent: BatchedSAC, kind: str, grads: bool = False) -> list[torch.Tensor]:
    """The kernel's layers in nn.Linear layout: per layer weight (G, out, in) then bias (G, out)."""
    if kind == "actor":
        ws, bs = (agent._actor_gw, agent._actor_gb) if grads else (agent.actor_w, agent.actor_b)
    elif kind == "critic":
        ws, bs = (agent._critic_gw, agent._critic_gb) if grads else (agent.critic_w, agent.critic_b)
    else:
        ws, bs = agent.target_w, agent.target_b
    out = []
    for w, b in zip(ws, bs, strict=True):
        out += [w.detach().transpose(1, 2), b.detach()[:, 0]]
    return out


def _autograd_view(agent: AutogradSAC, kind: str, grads: bool = False) -> list[torch.Tensor]:
    d = agent.gradients(kind) if grads else agent.parameters(kind)
    return [t.detach().reshape(-1, *t.shape[(1 if kind == "actor" else 2):]) for t in d.values()]


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / max(float(b.norm()), 1e-30))


@pytest.mark.parametrize("autotune,layers,act_dim", [(True, 2, 2), (False, 1, 3)])
def test_same_weights_batch_and_noise_give_the_kernels_gradients_and_parameters(autotune: bool, layers: int,
                                                                                 act_dim: int) -> None:
    """Same initial weights (copied from the kernel), same batches, same noise: the actor, critic and
    temperature gradients agree to 1e-5 relative (float32) at every step, and so do the parameters after it."""
    cfg = SACConfig(hidden=32, layers=layers, batch_size=32, buffer_size=512, warmup_steps=0, autotune=autotune)
    R = 3
    kernel = BatchedSAC(5, act_dim, R, cfg, seed=2)
    auto = AutogradSAC(5, act_dim, R, dataclasses.replace(cfg, backend="autograd"), seed=2)
    with torch.no_grad():  # make sure the copy matters: start the autograd ensemble from other weights
        for p in auto.parameters("actor").values():
            p.normal_()
    copy_kernel_weights(auto, kernel)
    for kind in ("actor", "critic", "target"):
        for k, a in zip(_kernel_view(kernel, kind), _autograd_view(auto, kind), strict=True):
            torch.testing.assert_close(a, k, rtol=0, atol=0)
    buf = kernel.make_buffer()
    _fill(buf, 200, np.random.default_rng(0))
    for _ in range(6):
        batch = Batch(*(t.clone() for t in buf.sample(cfg.batch_size)))
        ik, ia = kernel.update(batch), auto.update(batch)
        for key in ik:
            np.testing.assert_allclose(ia[key], ik[key], rtol=1e-5, atol=1e-6)
        for kind in ("actor", "critic"):
            for k, a in zip(_kernel_view(kernel, kind, grads=True), _autograd_view(auto, kind, grads=True),
                            strict=True):
                assert float(k.norm()) > 0
                assert _rel(a, k) < 1e-5, (kind, _rel(a, k))
        if autotune:
            assert _rel(auto._alpha_grad, kernel._alpha_grad) < 1e-5
        else:
            assert float(auto._alpha_grad.abs().max()) == 0.0 and float(kernel._alpha_grad.abs().max()) == 0.0
    for kind in ("actor", "critic", "target"):
        for k, a in zip(_kernel_view(kernel, kind), _autograd_view(auto, kind), strict=True):
            torch.testing.assert_close(a, k, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(auto.log_alpha, kernel.log_alpha, rtol=1e-6, atol=1e-7)
    # ... and the networks did move: after six Adam steps the actor is not where it started
    fresh = BatchedSAC(5, act_dim, R, cfg, seed=2)
    assert not torch.allclose(kernel.actor_w[0], fresh.actor_w[0])


def test_default_networks_start_from_the_kernels_weights_and_act_alike() -> None:
    kernel = BatchedSAC(4, 2, 2, dataclasses.replace(SMALL, backend="kernel"), seed=9)
    auto = AutogradSAC(4, 2, 2, SMALL, seed=9)
    assert isinstance(auto, Learner) and auto.learns and not auto.box_actions
    assert isinstance(make_sac(4, 2, 2, dataclasses.replace(SMALL, sharing="independent"), n_agents=2), Learner)
    for kind in ("actor", "critic", "target"):
        for k, a in zip(_kernel_view(kernel, kind), _autograd_view(auto, kind), strict=True):
            torch.testing.assert_close(a, k, rtol=0, atol=0)
    obs = np.random.default_rng(1).normal(size=(2, 3, 4))
    np.testing.assert_allclose(auto.act(obs, deterministic=True), kernel.act(obs, deterministic=True),
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(auto.act(obs), kernel.act(obs), rtol=1e-5, atol=1e-6)  # same noise streams
    np.testing.assert_array_equal(auto.random_action(3), kernel.random_action(3))


class TanhActor(nn.Module):
    """A network the kernel cannot differentiate: LayerNorm, tanh, a separate log-std head."""

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Linear(obs_dim, config.hidden), nn.LayerNorm(config.hidden), nn.Tanh())
        self.mean = nn.Linear(config.hidden, act_dim)
        self.log_std = nn.Linear(config.hidden, act_dim)
        self.register_buffer("scale", torch.full((obs_dim,), 0.5))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        h = self.body(obs * self.scale)
        return torch.cat((self.mean(h), self.log_std(h)), -1)


class BilinearCritic(nn.Module):
    """Q(s, a) = f(s)^T W a + g(s), returning (N,)."""

    def __init__(self, obs_dim: int, act_dim: int, config: SACConfig) -> None:
        super().__init__()
        self.f = nn.Sequential(nn.Linear(obs_dim, config.hidden), nn.SiLU())
        self.w = nn.Linear(act_dim, config.hidden, bias=False)
        self.g = nn.Linear(config.hidden, 1)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        h = self.f(obs)
        return (h * self.w(act)).sum(-1) + self.g(h)[:, 0]


def test_any_module_gets_each_runs_own_autograd_gradient() -> None:
    """With custom networks, every run's gradient equals plain autograd on that run's own modules (no vmap)."""
    R, B = 3, 16
    auto = AutogradSAC(4, 2, R, SMALL, seed=1, actor=TanhActor, critic=BilinearCritic)
    buf = auto.make_buffer()
    _fill(buf, 100, np.random.default_rng(5))
    auto.update(buf.sample(B))  # targets now differ from critics, Adam has a state
    before = {k: {n: t.detach().clone() for n, t in auto.parameters(k).items()} for k in ("actor", "critic",
                                                                                          "target")}
    noise_state = [g.get_state() for g in auto._noise_gens]
    alpha = float(auto.alpha[1])
    batch = Batch(*(t.clone() for t in buf.sample(B)))
    auto.update(batch)
    actor_mod, critic_mod = TanhActor(4, 2, SMALL), BilinearCritic(4, 2, SMALL)
    buffers = {"scale": torch.full((4,), 0.5)}
    r = 1
    eps = torch.randn((2, B, 2), generator=torch.Generator().manual_seed(0).set_state(noise_state[r]))
    pa = {n: t[r].clone().requires_grad_(True) for n, t in before["actor"].items()}

    def policy(obs: torch.Tensor, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = functional_call(actor_mod, (pa, buffers), (obs,)).split(2, -1)
        log_std = log_std.clamp(SMALL.log_std_min, SMALL.log_std_max)
        u = mean + log_std.exp() * e
        normal = torch.distributions.Normal(mean, log_std.exp())
        return torch.tanh(u), (normal.log_prob(u) - torch.log1p(-torch.tanh(u) ** 2)).sum(-1)

    def q(params: dict[str, torch.Tensor], c: int, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return functional_call(critic_mod, {n: t[c, r] for n, t in params.items()}, (obs, act))

    obs, act, rew, next_obs, done = (t[r] for t in batch)
    with torch.no_grad():
        a2, lp2 = policy(next_obs, eps[0])
        tgt = before["target"]
        y = rew + SMALL.gamma * (1 - done) * (torch.minimum(q(tgt, 0, next_obs, a2), q(tgt, 1, next_obs, a2))
                                              - alpha * lp2)
    pc = {n: t.clone().requires_grad_(True) for n, t in before["critic"].items()}
    sum(((q(pc, c, obs, act) - y) ** 2).mean() for c in range(2)).backward()
    got = auto.gradients("critic")
    for n, t in pc.items():
        assert t.grad is not None
        torch.testing.assert_close(got[n][:, r], t.grad[:, r], rtol=1e-4, atol=1e-6)
        assert float(got[n][:, r].norm()) > 0
    after = {n: t.detach() for n, t in auto.parameters("critic").items()}
    pi, lp = policy(obs, eps[1])
    (alpha * lp - torch.minimum(q(after, 0, obs, pi), q(after, 1, obs, pi))).mean().backward()
    for n, t in pa.items():
        assert t.grad is not None
        torch.testing.assert_close(auto.gradients("actor")[n][r], t.grad, rtol=1e-4, atol=1e-6)


def test_runs_do_not_depend_on_how_many_are_batched() -> None:
    one = AutogradSAC(4, 2, 1, SMALL, seed=7, actor=TanhActor, critic=BilinearCritic)
    three = AutogradSAC(4, 2, 3, SMALL, seed=7, actor=TanhActor, critic=BilinearCritic)
    for n, t in one.parameters("actor").items():
        torch.testing.assert_close(t[0], three.parameters("actor")[n][0], rtol=0, atol=0)
    b1, b3 = one.make_buffer(), three.make_buffer()
    rng, garbage = np.random.default_rng(0), np.random.default_rng(1)
    for _ in range(40):
        x = [rng.normal(size=4), rng.uniform(-1, 1, 2), rng.normal(), rng.normal(size=4)]
        b1.add(x[0][None], x[1][None], [x[2]], x[3][None], [0.0])
        b3.add(np.stack([x[0], *garbage.normal(size=(2, 4)) * 100]), np.stack([x[1], *garbage.uniform(-1, 1, (2, 2))]),
               [x[2], 1e3, -1e3], np.stack([x[3], *garbage.normal(size=(2, 4))]), [0.0, 1.0, 0.0])
    for _ in range(5):
        i1, i3 = one.update(b1.sample(16)), three.update(b3.sample(16))
        for k in i1:
            np.testing.assert_allclose(i3[k][0], i1[k][0], rtol=1e-5, atol=1e-6)
    for n, t in one.parameters("critic").items():
        torch.testing.assert_close(three.parameters("critic")[n][:, 0], t[:, 0], rtol=1e-5, atol=1e-6)


def test_state_dict_round_trip_continues_bit_identically(tmp_path: Path) -> None:
    auto = AutogradSAC(3, 2, 2, SMALL, seed=4, actor=TanhActor, critic=BilinearCritic)
    buf = auto.make_buffer()
    _fill(buf, 50, np.random.default_rng(1))
    for _ in range(4):
        auto.update(buf.sample(SMALL.batch_size))
    auto.act(np.zeros((2, 3)))
    state, buf_state = auto.state_dict(), buf.state_dict()

    def continue_(ag: AutogradSAC, bf: ReplayBuffer) -> list[np.ndarray]:
        out: list[np.ndarray] = []
        rng = np.random.default_rng(2)
        for _ in range(3):
            _fill(bf, 3, rng)
            out += [ag.act(np.ones((2, 3))), ag.random_action()]
            out += list(ag.update(bf.sample(SMALL.batch_size)).values())
        return out + [t.detach().numpy().copy() for t in ag._tensors().values()]

    first = continue_(auto, buf)
    fresh = AutogradSAC(3, 2, 2, SMALL, seed=99, actor=TanhActor, critic=BilinearCritic)
    fresh_buf = fresh.make_buffer()
    path = tmp_path / "auto.ckpt"  # through the checkpoint file format (module buffers included)
    ckpt.write_checkpoint(path, "test", {"learner": state})
    assert "actor_buffer.scale" in state["tensors"]
    fresh.load_state_dict(ckpt.read_checkpoint(path, "test")["learner"])
    fresh_buf.load_state_dict(buf_state)
    second = continue_(fresh, fresh_buf)
    for x, y in zip(first, second, strict=True):
        np.testing.assert_array_equal(x, y)
    # a state of another network or backend is refused, and the learner is left as it was
    other = AutogradSAC(3, 2, 2, SMALL, seed=0)
    with pytest.raises(ValueError, match="actor_params"):
        other.load_state_dict(state)
    kernel_state = BatchedSAC(3, 2, 2, dataclasses.replace(SMALL, backend="kernel"), seed=0).state_dict()
    with pytest.raises(ValueError, match="config|format|backend"):
        other.load_state_dict(kernel_state)
    same = AutogradSAC(3, 2, 2, SMALL, seed=0, actor=TanhActor, critic=BilinearCritic)
    kept = same.state_dict()["tensors"]["actor"].clone()
    bad = dict(state, tensors=dict(state["tensors"], actor=torch.zeros(3)))
    with pytest.raises(ValueError, match="tensors.actor"):
        same.load_state_dict(bad)
    torch.testing.assert_close(same.state_dict()["tensors"]["actor"], kept, rtol=0, atol=0)


def test_backend_and_networks_are_validated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for field, value, allowed in (("backend", "jax", "kernel"), ("sharing", "mixed", "independent"),
                                  ("backend", 1, "autograd"), ("actor", "not a path", "package.module:function")):
        with pytest.raises(ConfigError, match=rf"sac\.{field} = .*{allowed}") as exc:
            SACConfig.from_mapping({field: value})
        assert "\n" not in str(exc.value)
    with pytest.raises(ConfigError, match=r"sac\.actor = 'a.b:c'.*backend = 'autograd'"):
        SACConfig(actor="a.b:c")
    p = tmp_path / "bad.toml"
    p.write_text('kind = "sac"\n[sac]\nbackend = "gpu"\n')
    with pytest.raises(ConfigError, match=r"bad.toml: sac\.backend = 'gpu': must be one of 'kernel', 'autograd'"):
        load_sac_config(p)
    # a factory by import path, as a TOML file names it
    (tmp_path / "my_nets.py").write_text(
        "from torch import nn\n"
        "def actor(obs_dim, act_dim, config):\n"
        "    return nn.Sequential(nn.Linear(obs_dim, 8), nn.Tanh(), nn.Linear(8, 2 * act_dim))\n"
        "def wrong(obs_dim, act_dim, config):\n"
        "    return nn.Linear(obs_dim, act_dim)\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = SACConfig(backend="autograd", actor="my_nets:actor", hidden=8, layers=1, batch_size=4, buffer_size=8)
    agent = make_sac(3, 2, 2, cfg, seed=0)
    assert isinstance(agent, AutogradSAC) and agent.act(np.zeros((2, 3))).shape == (2, 2)
    assert list(agent.parameters("actor")) == ["0.weight", "0.bias", "2.weight", "2.bias"]
    with pytest.raises(ConfigError, match=r"sac\.actor = 'my_nets:wrong'.*expected \(N, 2 act_dim\)"):
        make_sac(3, 2, 2, dataclasses.replace(cfg, actor="my_nets:wrong"))
    with pytest.raises(ConfigError, match=r"sac\.critic = 'my_nets:nope'.*no attribute"):
        make_sac(3, 2, 2, dataclasses.replace(cfg, critic="my_nets:nope"))
    with pytest.raises(ConfigError, match=r"sac\.critic = 'no_such_module_xyz:f'.*cannot import"):
        make_sac(3, 2, 2, dataclasses.replace(cfg, critic="no_such_module_xyz:f"))
    sys.modules.pop("my_nets", None)


TINY = SACConfig(hidden=32, warmup_steps=60, batch_size=32, buffer_size=2000)


def test_autograd_trains_like_the_kernel_in_the_training_loop() -> None:
    """A short real run on the paper scenario: learning moves the critic loss and the policy, and the autograd
    backend follows the kernel's run (same weights, batches and noise) to float rounding."""
    runs = {}
    for backend in ("kernel", "autograd"):
        spec = AgentConfig(sac=dataclasses.replace(TINY, backend=backend))
        trainer = Trainer(make_envs([load_scenario("paper")] * 2, "exact"), {"uav": spec, "bs": "bs_fixed"}, seed=1,
                          eval_every=0, threads=1)
        untrained = trainer.evaluate(1)
        trainer.fit(4, progress=False)
        runs[backend] = (trainer, untrained, trainer.evaluate(1))
    (k, k0, k1), (a, a0, a1) = runs["kernel"], runs["autograd"]
    np.testing.assert_allclose(a0, k0, rtol=1e-7)  # same initial actor (float rounding of the forward pass)
    loss_k = np.array([[r["critic_loss"], r["actor_loss"], r["alpha"]] for r in k.metrics if r["episode"] > 1])
    loss_a = np.array([[r["critic_loss"], r["actor_loss"], r["alpha"]] for r in a.metrics if r["episode"] > 1])
    np.testing.assert_allclose(loss_a, loss_k, rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(a1, k1, rtol=1e-4)
    crb_k = np.array([r["crb_time_avg"] for r in k.metrics])
    np.testing.assert_allclose([r["crb_time_avg"] for r in a.metrics], crb_k, rtol=1e-4)
    # learning happened: the critic loss falls from the first learning episode to the last, the policy moved
    first, last = loss_a[:2, 0], loss_a[-2:, 0]
    assert np.all(last < first), (first, last)
    assert np.all(np.abs(a1 / a0 - 1) > 1e-4), (a0, a1)


def test_resume_with_the_autograd_backend_is_exact(tmp_path: Path) -> None:
    spec = AgentConfig(sac=dataclasses.replace(TINY, backend="autograd"))
    paper = [load_scenario("paper")]
    full = Trainer(make_envs(paper, "exact"), {"uav": spec}, seed=3, eval_every=0)
    full.fit(3, progress=False)
    with start_run(tmp_path / "part", paper, "exact", {"uav": spec}, seed=3, eval_every=0,
                   checkpoint_every=1) as part:
        part.fit(2, progress=False)
    resumed = open_run(tmp_path / "part")
    resumed.fit(3, progress=False)
    for x, y in zip(full.groups[0].learner._tensors().values(), resumed.groups[0].learner._tensors().values(),
                    strict=True):
        assert torch.equal(x, y)
    assert [r["crb_time_avg"] for r in full.metrics] == [r["crb_time_avg"] for r in resumed.metrics]


def test_the_training_docs_network_example_trains(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """docs/training.md's own-network example, as written: the module and the spec load, the networks are the
    ones it defines, and a short run in the training loop learns with them."""
    import re

    text = (Path(__file__).resolve().parents[1] / "docs" / "training.md").read_text()
    start = text.index("\n## SAC backends, independent UAVs and your own networks\n")
    section = text[start: text.index("\n## ", start + 1)]
    (code,) = re.findall(r"^```python\n(.*?)^```", section, flags=re.S | re.M)
    (toml,) = re.findall(r"^```toml\n(.*?)^```", section, flags=re.S | re.M)
    (tmp_path / "my_nets.py").write_text(code)
    spec = tmp_path / "my_sac.toml"
    spec.write_text(toml + "warmup_steps = 60\nbatch_size = 32\nbuffer_size = 2000\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    cfg = load_sac_config(spec).sac
    assert (cfg.backend, cfg.actor, cfg.critic) == ("autograd", "my_nets:actor", "my_nets:Critic")
    trainer = Trainer(make_envs([load_scenario("paper")], "exact"), {"uav": str(spec)}, seed=0, eval_every=0,
                      threads=1)
    learner = trainer.groups[0].learner
    assert isinstance(learner, AutogradSAC)
    assert any("1.weight" in k for k in learner.parameters("actor"))  # the LayerNorm of the example
    assert list(learner.parameters("critic"))[0].startswith("net.")
    before = learner.state_dict()["tensors"]["actor"].clone()
    trainer.fit(2, progress=False)
    losses = [r["critic_loss"] for r in trainer.metrics if r["episode"] == 2]
    assert np.isfinite(losses).all()
    assert float((learner.state_dict()["tensors"]["actor"] - before).abs().max()) > 1e-4
    sys.modules.pop("my_nets", None)
