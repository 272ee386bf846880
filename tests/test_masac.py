"""MASAC (marl_isac.agents.masac): the hand-written gradients against autograd, the centralised critic's input,
run independence, a short real training on a two-UAV scenario, exact resume, spec errors, and the BS as a learner
on its beam parameter."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from marl_isac.agents.masac import MASAC, JointBatch, JointReplayBuffer, MASACSpec
from marl_isac.agents.sac import SACConfig
from marl_isac.agents.spec import load_agent_spec, spec_from_mapping
from marl_isac.cli import main
from marl_isac.config import load_scenario
from marl_isac.envs.uav_isac import UavIsacEnv
from marl_isac.envs.vector import VectorUavIsacEnv
from marl_isac.errors import ConfigError
from marl_isac.train import Trainer, episode_seed, make_envs, open_run, spec_to_dict, start_run

TINY = SACConfig(hidden=32, layers=2, batch_size=32, warmup_steps=60, buffer_size=2000)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ----------------------------------------------------------------------------------------------- gradients
def _mlp(x: torch.Tensor, ws: list[torch.Tensor], bs: list[torch.Tensor]) -> torch.Tensor:
    for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
        x = x @ w + b
        if i < len(ws) - 1:
            x = torch.relu(x)
    return x


def _log_prob(mean: torch.Tensor, log_std: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    gauss = torch.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
    return gauss - (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)  # log(1 - tanh(u)^2)


def _batch(R: int, B: int, n: int, D: int, A: int, S: int) -> JointBatch:
    g = torch.Generator().manual_seed(7)
    return JointBatch(obs=torch.randn(R, B, n, D, generator=g), act=torch.rand(R, B, n, A, generator=g) * 2 - 1,
                      rew=torch.randn(R, B, n, generator=g), next_obs=torch.randn(R, B, n, D, generator=g),
                      done=(torch.rand(R, B, generator=g) < 0.3).float(), state=torch.randn(R, B, S, generator=g),
                      next_state=torch.randn(R, B, S, generator=g))


@pytest.mark.parametrize("sharing", ["shared", "independent"])
def test_hand_written_gradients_equal_autograd(sharing: str) -> None:
    """Critic, actor and temperature gradients of one update, recomputed from the losses with autograd: agent i's
    twin critics regress y_i; agent i's actor gradient flows through a_i only (the others' actions held)."""
    R, n, D, A, S, B = 2, 3, 5, 2, 7, 6
    cfg = SACConfig(hidden=8, layers=2, batch_size=B, buffer_size=50, warmup_steps=0, gamma=0.9, init_alpha=0.3)
    m = MASAC(n, D, A, S, R, cfg, sharing=sharing, seed=1)
    P = m.n_actors
    batch = _batch(R, B, n, D, A, S)
    leaf = lambda ts: [t.detach().clone().requires_grad_(True) for t in ts]  # noqa: E731
    aw, ab, cw, cb = leaf(m.actor_w), leaf(m.actor_b), leaf(m.critic_w), leaf(m.critic_b)
    tw, tb = [t.clone() for t in m.target_w], [t.clone() for t in m.target_b]
    log_alpha = m.log_alpha.detach().clone().requires_grad_(True)
    gens = [g.get_state() for g in m._noise_gens]
    info = m.update(batch)

    eps = torch.stack([torch.randn((2, n, B, A), generator=torch.Generator().set_state(st)) for st in gens])
    alpha = log_alpha.exp()

    def actor(r: int, i: int, o: torch.Tensor, e: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        g = (0 if P == 1 else i) * R + r
        out = _mlp(o, [w[g] for w in aw], [b[g] for b in ab])
        mean, log_std = out[:, :A], out[:, A:].clamp(cfg.log_std_min, cfg.log_std_max)
        u = mean + log_std.exp() * e
        return torch.tanh(u), _log_prob(mean, log_std, u)

    def q(ws: list[torch.Tensor], bs: list[torch.Tensor], r: int, j: int, i: int, s: torch.Tensor,
          joint: list[torch.Tensor]) -> torch.Tensor:
        g = (j * n + i) * R + r
        return _mlp(torch.cat([s, *joint], -1), [w[g] for w in ws], [b[g] for b in bs])[:, 0]

    critic_loss, actor_loss, alpha_loss = 0.0, 0.0, 0.0
    critic_loss_r = []
    for r in range(R):
        nxt = [actor(r, i, batch.next_obs[r, :, i], eps[r, 0, i]) for i in range(n)]
        now = [actor(r, i, batch.obs[r, :, i], eps[r, 1, i]) for i in range(n)]
        a_alpha = [alpha[(0 if P == 1 else i) * R + r] for i in range(n)]
        lr = 0.0
        for i in range(n):
            with torch.no_grad():
                qn = [q(tw, tb, r, j, i, batch.next_state[r], [a for a, _ in nxt]) for j in range(2)]
                y = batch.rew[r, :, i] + cfg.gamma * (1 - batch.done[r]) * (
                    torch.minimum(*qn) - a_alpha[i].detach() * nxt[i][1].detach())
            for j in range(2):
                lr = lr + ((q(cw, cb, r, j, i, batch.state[r], list(batch.act[r].unbind(1))) - y) ** 2).mean()
            joint = [now[k][0] if k == i else now[k][0].detach() for k in range(n)]
            q_pi = [q(list(m.critic_w), list(m.critic_b), r, j, i, batch.state[r], joint) for j in range(2)]
            actor_loss = actor_loss + (P / n) * (a_alpha[i].detach() * now[i][1] - torch.minimum(*q_pi)).mean()
        critic_loss = critic_loss + lr
        critic_loss_r.append(float(lr.detach()) / n)
        for p in range(P):
            members = range(n) if P == 1 else [p]
            mean_logp = torch.stack([now[i][1].detach() for i in members]).mean()
            alpha_loss = alpha_loss - alpha[p * R + r] * (mean_logp + m.target_entropy)

    def check(got: list[torch.Tensor], want: tuple[torch.Tensor, ...], what: str) -> None:
        for k, (x, y) in enumerate(zip(got, want, strict=True)):
            scale = float(y.abs().max())
            assert scale > 0, f"{what}[{k}] has no gradient"
            np.testing.assert_allclose(x.numpy(), y.numpy(), rtol=1e-4, atol=1e-5 * scale, err_msg=f"{what}[{k}]")

    check([*m._critic_gw, *m._critic_gb], torch.autograd.grad(critic_loss, [*cw, *cb]), "critic")
    check([*m._actor_gw, *m._actor_gb], torch.autograd.grad(actor_loss, [*aw, *ab]), "actor")
    check([m._alpha_grad], torch.autograd.grad(alpha_loss, [log_alpha]), "log_alpha")
    np.testing.assert_allclose(info["critic_loss"], critic_loss_r, rtol=1e-5)
    assert np.all(np.isfinite(info["actor_loss"])) and np.all(info["alpha"] > 0)


def test_centralised_critic_sees_state_and_joint_action() -> None:
    R, n, D, A, S, N = 2, 3, 4, 2, 9, 5
    m = MASAC(n, D, A, S, R, SACConfig(hidden=16, layers=2, batch_size=4, buffer_size=10), seed=0)
    g = torch.Generator().manual_seed(3)
    state, joint = torch.randn(R, N, S, generator=g), torch.rand(R, N, n * A, generator=g) * 2 - 1
    x = m.critic_input(state, joint)
    assert x.shape == (2 * n * R, N, S + n * A)
    for j in range(2):
        for i in range(n):
            for r in range(R):  # critic j of agent i of run r reads run r's state and the whole joint action
                torch.testing.assert_close(x[(j * n + i) * R + r], torch.cat((state[r], joint[r]), -1))
    q = m.q_values(state, joint)
    assert q.shape == (2, n, R, N) and torch.isfinite(q).all()
    # the critic depends on every agent's action (centralised), the actor only on its own observation
    joint2 = joint.clone()
    joint2[..., (n - 1) * A:] = -joint2[..., (n - 1) * A:]
    assert not torch.allclose(m.q_values(state, joint2)[:, 0], q[:, 0])
    with pytest.raises(ValueError, match=r"MASAC: obs has shape \(2, 2, 4\), expected \(R=2, n=3, obs_dim=4\)"):
        m.act(np.zeros((R, 2, D)))


def test_update_names_a_misshapen_batch_field() -> None:
    R, n, D, A, S, N = 2, 3, 4, 2, 9, 5
    m = MASAC(n, D, A, S, R, SACConfig(hidden=16, layers=2, batch_size=4, buffer_size=10), seed=0)
    good = JointBatch(torch.zeros(R, N, n, D), torch.zeros(R, N, n, A), torch.zeros(R, N, n), torch.zeros(R, N, n, D),
                      torch.zeros(R, N), torch.zeros(R, N, S), torch.zeros(R, N, S))
    for field in JointBatch._fields:
        value = getattr(good, field)
        for bad in (value[:1], value[..., :1, None], value[:, :0]):
            with pytest.raises(ValueError, match=rf"^MASAC\.update: batch\.{field} has shape"):
                m.update(good._replace(**{field: bad}))
    with pytest.raises(ValueError, match=r"^MASAC\.update: batch has 6 fields, expected 7"):
        m.update(tuple(good)[:6])
    assert m.n_updates == 0
    assert np.all(np.isfinite(m.update(good)["critic_loss"])) and m.n_updates == 1
    assert np.all(np.isfinite(m.update(tuple(good))["critic_loss"]))  # a plain tuple in field order, as before


def test_runs_are_independent() -> None:
    """Run 0 of an R = 2 learner is the R = 1 learner with the same seed (weights, actions, an update)."""
    cfg = SACConfig(hidden=16, layers=2, batch_size=4, buffer_size=10)
    one = MASAC(2, 4, 2, 6, 1, cfg, sharing="independent", seed=5)
    two = MASAC(2, 4, 2, 6, 2, cfg, sharing="independent", seed=5)
    b2 = _batch(2, 4, 2, 4, 2, 6)
    b1 = JointBatch(*(t[:1] for t in b2))
    one.update(b1)
    two.update(b2)
    per_run = lambda t, R: t.view(2, R, *t.shape[1:])[:, 0]  # noqa: E731  (actor p of run r at p R + r)
    for x, y in zip(one.actor_w, two.actor_w, strict=True):
        torch.testing.assert_close(per_run(x, 1), per_run(y, 2), rtol=1e-6, atol=1e-7)
    obs = np.random.default_rng(0).normal(size=(2, 2, 4))
    np.testing.assert_allclose(one.act(obs[:1], deterministic=True)[0], two.act(obs, deterministic=True)[0],
                               rtol=1e-6, atol=1e-7)


# ----------------------------------------------------------------------------------------------- training
@pytest.mark.parametrize("sharing", ["shared", "independent"])
def test_short_masac_training_on_two_uavs(sharing: str) -> None:
    scenario = load_scenario("two_uav")
    spec = MASACSpec(sharing=sharing, sac=TINY)
    trainer = Trainer(make_envs([scenario] * 2, "mrt"), {"uav": spec}, seed=2, eval_every=0, threads=1)
    g = trainer.groups[0]
    assert isinstance(g.learner, MASAC) and g.learner.uses_state and g.agents == ["uav_0", "uav_1"]
    trainer.fit(3, progress=False)
    rows = [r for r in trainer.metrics if r["episode"] > 1]  # the warm-up is the first episode
    for key in ("critic_loss", "actor_loss", "alpha_loss", "alpha"):
        assert all(math.isfinite(r[key]) for r in rows), key
    env = trainer.envs[0]
    buf = g.buffer
    assert isinstance(buf, JointReplayBuffer) and len(buf) == 3 * env.n_slots
    batch = buf.sample(8)
    assert batch.state.shape == (2, 8, env.state_space.shape[0]) == (2, 8, 2 * 2 + 1 + 1 + 2)
    assert batch.act.shape == (2, 8, 2, 2) and float(batch.act.abs().max()) <= 1.0
    # the stored state is the environment's: the first transition of run 1 starts at the reset of its episode 0
    v = VectorUavIsacEnv(scenario, 1, beamformer="mrt")
    v.reset(seed=[episode_seed(2, 1, 0)])
    np.testing.assert_array_equal(buf._store["state"][1, 0].numpy(), v.state()[0])
    crb = trainer.evaluate(1)
    assert crb.shape == (2,) and np.all(np.isfinite(crb)) and np.all(crb > 0)
    # evaluation policies act for their own agent: independent actors differ on the same observation
    pol = trainer.policies(0)
    o = np.zeros(env.observation_space("uav_0").shape, dtype=np.float32)
    a0, a1 = pol["uav_0"].act(o, None), pol["uav_1"].act(o, None)
    assert a0.shape == (2,) and np.all(np.abs(a0) <= 1.0)
    assert np.array_equal(a0, a1) == (sharing == "shared")


def test_masac_resume_is_bit_identical(tmp_path: Path) -> None:
    two = [load_scenario("two_uav")] * 2
    spec = MASACSpec(sharing="independent", sac=TINY)
    full = start_run(tmp_path / "full", two, "mrt", {"uav": spec}, seed=4, eval_every=0, checkpoint_every=1)
    full.fit(3, progress=False)
    with start_run(tmp_path / "part", two, "mrt", {"uav": spec}, seed=4, eval_every=0, checkpoint_every=1) as part:
        part.fit(2, progress=False)
    resumed = open_run(tmp_path / "part")
    assert resumed.episode == 2 and isinstance(resumed.groups[0].learner, MASAC)
    resumed.fit(3, progress=False)
    a, b = full.groups[0].learner.state_dict(), resumed.groups[0].learner.state_dict()
    for key in ("actor", "critic", "target", "log_alpha"):
        assert torch.equal(a[key], b[key]), key
    assert a["n_updates"] == b["n_updates"] > 0
    assert [r["reward"] for r in full.metrics] == [r["reward"] for r in resumed.metrics]
    assert torch.equal(full.groups[0].buffer.state_dict()["next_state"],
                       resumed.groups[0].buffer.state_dict()["next_state"])
    full.close()
    resumed.close()


# ----------------------------------------------------------------------------------------------- specs
def test_masac_spec_round_trips_and_ships() -> None:
    spec = load_agent_spec("masac")
    assert isinstance(spec, MASACSpec) and spec.sharing == "shared" and spec.sac == SACConfig()
    data = spec_to_dict(spec)
    assert data["kind"] == "masac" and spec_from_mapping(data, "specs.uav") == spec
    other = MASACSpec(sharing="independent", sac=TINY)
    assert spec_from_mapping(spec_to_dict(other), "x") == other


@pytest.mark.parametrize(("text", "message"), [
    ('kind = "masac"\nsharing = "both"\n', "sharing = 'both': must be one of 'shared', 'independent'"),
    ('kind = "masac"\naction = "thrust"\n', "action = 'thrust': must be one of 'velocity', 'velocity_power'"),
    ('kind = "masac"\ncritic = 3\n', "critic = 3: unknown key; allowed keys: kind, action, sharing, sac"),
    ('kind = "masac"\n[sac]\ngamma = 1.5\n', "sac.gamma = 1.5: must be in (0, 1)"),
])
def test_masac_spec_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str,
                                        message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_agent_spec(path)
    assert str(info.value).startswith(str(path)) and message in str(info.value) and "\n" not in str(info.value)
    rc = main(["train", "--env", "two_uav", "--agent", f"uav={path}", "--episodes", "1", "--no-progress",
               "--out", str(tmp_path / "run")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert rc == 2 and len(err) == 1 and message in err[0] and "Traceback" not in err[0]
    with pytest.raises(ValueError, match=r"^specs\.uav\.sharing = 'both'"):
        spec_from_mapping({"kind": "masac", "sharing": "both"}, "specs.uav")


# ----------------------------------------------------------------------------------------------- the BS learns rho
def _rho_over_an_episode(trainer: Trainer, seed: int) -> np.ndarray:
    env = UavIsacEnv(trainer.envs[0].scenario, beamformer="mrt")
    policies = trainer.policies(0)
    obs, _ = env.reset(seed=seed)
    rho = []
    while env.agents:
        actions = {a: policies[a].act(obs[a], env.context(a)) for a in env.agents}
        obs, _, _, _, infos = env.step(actions)
        rho.append(infos["bs_0"]["rho"])
    return np.array(rho)


def test_bs_learns_its_beam_parameter() -> None:
    """``bs.beam = "param"``, ``--agent bs=sac_bs``: SAC acts for the BS on rho in [0, 1]; a short run updates it
    (finite losses) and its deterministic policy moves rho with its observation over an episode."""
    scenario = load_scenario("paper", {"bs.beam": "param"})
    trainer = Trainer(make_envs([scenario], "mrt"), {"uav": "straight_line", "bs": "sac_bs"}, seed=0,
                      eval_every=0, threads=1)
    (g,) = trainer.groups
    assert g.name == "bs" and g.agents == ["bs_0"] and g.learner.act_dim == 1
    before = _rho_over_an_episode(trainer, 11)
    trainer.fit(3, progress=False)
    rows = [r for r in trainer.metrics if r["episode"] > 1]
    assert rows and all(math.isfinite(r["critic_loss"]) and math.isfinite(r["actor_loss"]) for r in rows)
    rho = _rho_over_an_episode(trainer, 11)
    assert rho.shape == (scenario.n_slots,) and np.all((rho >= 0.0) & (rho <= 1.0))
    assert np.ptp(rho) > 1e-3  # rho follows the observation (time left, log CRB, SINR margin) within the episode
    assert np.max(np.abs(rho - before)) > 1e-3  # training changed the policy


def test_a_learning_bs_needs_the_param_beam() -> None:
    with pytest.raises(ConfigError, match=r"^--agent bs: a learning BS acts on its beam parameter rho.*bs\.beam = "
                                          r"'sensing'.*--set bs\.beam=param"):
        Trainer(make_envs([load_scenario("paper")], "mrt"), {"bs": "sac_bs"}, seed=0)
