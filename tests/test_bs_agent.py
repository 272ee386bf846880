"""The BS as an agent with room to learn (issue 22, item 1): the leak / split parameterisation of ``bs.beam = "leak"``
(its mapping, its beam, the fixed beam at action 0), the per-slot BS oracle of ``bs.beam = "oracle"`` against an
independent brute-force grid, the scripted BS policies under these rules, the learned-BS preset on several scenarios
and a short real training run."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marl_isac.agents.scripted import BsOracle, FixedBeam, StraightLine
from marl_isac.agents.spec import bs_scenario, load_agent_spec
from marl_isac.beamforming import make_beamformer
from marl_isac.beamforming.base import aggregate
from marl_isac.bs_action import BsActionRule, leak_thresholds
from marl_isac.config import load_scenario
from marl_isac.envs import parallel_env
from marl_isac.envs.vector import VectorUavIsacEnv
from marl_isac.errors import ConfigError
from marl_isac.evaluate import evaluate, rollout
from marl_isac.scene import Scene
from marl_isac.train import Trainer, make_envs, start_run

RULES = [BsActionRule(1), BsActionRule(2), BsActionRule(3, leak_min_db=-90.0, split_range_db=30.0)]


# ------------------------------------------------------------------------------------------------ the mapping
@pytest.mark.parametrize("rule", RULES)
def test_leak_mapping_is_monotone_with_exact_ends(rule: BsActionRule) -> None:
    a = np.linspace(-1.0, 1.0, 4001)
    leak = rule.leak(a)
    assert np.all(leak[a <= 0.0] == 0.0)  # the residual form: a_0 <= 0 is the fixed beam exactly
    assert rule.leak(0.0) == 0.0 and rule.leak(1.0) == 1.0
    pos = leak[a > 0.0]
    assert np.all(np.diff(pos) > 0.0) and pos[0] > 0.0
    # the log scale: 10 log10 l = leak_min_db (1 - a_0) wherever the leak is well above the floor
    upper = a >= 0.4  # 24 dB above the floor: within 0.02 dB
    np.testing.assert_allclose(10.0 * np.log10(leak[upper]), rule.leak_min_db * (1.0 - a[upper]), atol=0.05)
    # the inverse
    np.testing.assert_allclose(rule.leak(rule.leak_action(pos)), pos, rtol=1e-9)
    assert rule.leak_action(0.0) == 0.0 and rule.leak_action(1.0) == 1.0


def test_split_mapping_is_monotone_with_exact_ends() -> None:
    rule = RULES[2]
    a = np.linspace(-1.0, 1.0, 201)
    w = rule.weights(np.stack([a, -a], axis=-1))  # (201, 3)
    assert np.all(w[:, 0] == 1.0)
    assert np.all(np.diff(w[:, 1]) > 0.0) and np.all(np.diff(w[:, 2]) < 0.0)
    np.testing.assert_allclose(w[[0, -1], 1], [10.0 ** -3.0, 10.0 ** 3.0], rtol=1e-12)  # +-30 dB
    assert np.all(rule.weights(np.zeros(2)) == 1.0)
    np.testing.assert_allclose(rule.action(0.01, split_db=[15.0, -6.0])[1:], [0.5, -0.2], rtol=1e-12)
    assert np.all(rule.action() == 0.0) and rule.dim == 3 and RULES[0].dim == 1


# ------------------------------------------------------------------------------------------------ the beam
def _channels(scene: Scene, n: int, seed: int = 0) -> np.ndarray:
    return scene.bs_channel(scene.draw_scatter_slots([np.random.default_rng(seed)], n)[0])  # (n, C, M)


@pytest.mark.parametrize("name", ["paper", "two_uav_two_target", "three_uav_three_target"])
def test_action_zero_is_the_fixed_sensing_beam(name: str) -> None:
    fixed = Scene(load_scenario(name, {"bs.beam": "sensing"}))
    scene = Scene(load_scenario(name, {"bs.beam": "leak"}))
    h = _channels(scene, 16)
    want = fixed.bs_beam(h)
    n = scene.bs_rule.dim
    np.testing.assert_allclose(scene.bs_beam(h, bs_action=np.zeros((16, n))), want, rtol=0, atol=1e-12 * np.abs(
        want).max())
    np.testing.assert_allclose(scene.bs_beam(h), want, rtol=0, atol=1e-12 * np.abs(want).max())  # None: zeros
    # negative leak entries are the fixed beam too (the residual form's dead zone)
    a = np.zeros((16, n))
    a[:, 0] = -np.linspace(0.0, 1.0, 16)
    np.testing.assert_allclose(scene.bs_beam(h, bs_action=a), want, rtol=0, atol=1e-12 * np.abs(want).max())


@pytest.mark.parametrize("name", ["paper", "two_uav_two_target"])
def test_leak_is_the_power_off_the_sensing_direction(name: str) -> None:
    scene = Scene(load_scenario(name, {"bs.beam": "leak"}))
    rule = scene.bs_rule
    rng = np.random.default_rng(1)
    h = _channels(scene, 64)
    a = rng.uniform(-1.0, 1.0, (64, rule.dim))
    w = scene.bs_beam(h, bs_action=a)
    np.testing.assert_allclose(np.sum(np.abs(w) ** 2, axis=-1), scene.p_bs, rtol=1e-12)
    leak, sense, _ = scene._leak_directions(h, a)
    on_sense = np.abs(np.einsum("...m,...m->...", np.conj(np.broadcast_to(sense, w.shape)), w)) ** 2
    np.testing.assert_allclose(on_sense / scene.p_bs, 1.0 - leak, rtol=1e-9, atol=1e-12)
    if name == "paper":  # one target: the BS sensing gain is P M (1 - l) exactly
        gain = np.abs(w @ np.conj(scene.a_bt[0])) ** 2
        np.testing.assert_allclose(gain, scene.p_bs * scene.n_bs * (1.0 - leak), rtol=1e-9)
    else:  # a split toward target 2 raises its BS gain and lowers target 1's
        a0 = np.zeros((1, rule.dim))
        a1 = a0.copy()
        a1[0, 1] = 0.5
        g = [np.abs(scene.bs_beam(h[:1], bs_action=x)[0] @ np.conj(scene.a_bt).T) ** 2 for x in (a0, a1)]
        assert g[1][1] > g[0][1] and g[1][0] < g[0][0]


def test_cu_thresholds_are_the_first_served_leak() -> None:
    scene = Scene(load_scenario("paper", {"bs.beam": "leak"}))
    h = _channels(scene, 400, seed=2)
    zero = np.zeros((400, 1))
    ell = scene.bs_thresholds(h, zero)[:, 0]
    need = scene._gamma * scene._noise_cu
    signal = np.abs(np.einsum("scm,sm->sc", h, scene.bs_beam(h, bs_action=zero)))[:, 0] ** 2
    assert np.all((ell == 0.0) == (signal >= need))
    hard = np.flatnonzero(ell > 0.0)
    assert hard.size >= 3  # some draws leave the CU below gamma under the sensing beam
    for s in hard:
        a = scene.bs_rule.leak_action(ell[s] * np.array([1.0 - 1e-6, 1.0 + 1e-6]))[:, None]
        got = np.abs(np.einsum("cm,gm->gc", h[s], scene.bs_beam(np.broadcast_to(h[s], (2, *h[s].shape)),
                                                                  bs_action=a)))[:, 0] ** 2
        assert got[0] < need <= got[1]
        # no smaller leak serves it (a fine grid below the threshold)
        below = scene.bs_rule.leak_action(np.linspace(0.0, ell[s] * (1.0 - 1e-6), 200))[:, None]
        sig = np.abs(np.einsum("cm,gm->gc", h[s], scene.bs_beam(np.broadcast_to(h[s], (200, *h[s].shape)),
                                                                  bs_action=below)))[:, 0] ** 2
        assert np.all(sig < need)
    # the closed form against the definition on random complex gains
    rng = np.random.default_rng(3)
    x, y = rng.normal(size=(2, 500)) + 1j * rng.normal(size=(2, 500))
    ell = leak_thresholds(x, y, 1.5)
    grid = np.linspace(0.0, 1.0, 20001)
    f = np.abs(np.sqrt(1 - grid)[:, None] * x + np.sqrt(grid)[:, None] * y) ** 2
    first = np.where((f >= 1.5).any(axis=0), grid[np.argmax(f >= 1.5, axis=0)], np.nan)
    np.testing.assert_allclose(ell, first, atol=1e-4)


# ------------------------------------------------------------------------------------------------ the oracle
def _slot_objective(scene: Scene, bf, pos, h, phase, actions: np.ndarray) -> np.ndarray:
    """Brute force, independent of the oracle's search: the objective (G, S) of actions (G, S, n)."""
    g = actions.shape[0]
    hb = np.broadcast_to(h, (g, *h.shape))
    w = scene.leak_beam(hb, actions)
    csi = scene.csi(np.broadcast_to(pos, (g, *pos.shape)), hb, w,
                    None if phase is None else np.broadcast_to(phase, (g, *phase.shape)))
    return aggregate(scene.crb(w, csi, bf(csi, None).w), "mean")


def _paper_slots(n: int) -> tuple[Scene, np.ndarray, np.ndarray]:
    """Slots of the paper scenario on the straight line, with fading draws that include CUs below gamma under the
    sensing beam."""
    scene = Scene(load_scenario("paper", {"bs.beam": "oracle"}))
    h = _channels(scene, 600, seed=5)
    hard = np.flatnonzero(scene.bs_thresholds(h, np.zeros((600, 1)))[:, 0] > 0)[: n // 3]
    pick = np.concatenate([hard, np.arange(n - len(hard))])
    y = np.linspace(1.0, 49.0, n)
    pos = np.stack([[[25.0, yy, 30.0]] for yy in y])  # (n, 1, 3)
    return scene, pos, h[pick]


def test_oracle_beats_fixed_and_every_constant_leak_per_slot() -> None:
    scene, pos, h = _paper_slots(24)
    bf = make_beamformer("exact")
    action, value = scene.oracle_action(pos, h, bf)
    fixed = _slot_objective(scene, bf, pos, h, None, np.zeros((1, 24, 1)))[0]
    np.testing.assert_allclose(_slot_objective(scene, bf, pos, h, None, action[None])[0], value, rtol=1e-12)
    assert np.all(value <= fixed)
    assert np.all(value[:8] < 0.99 * fixed[:8])  # where the sensing beam leaves the CU below gamma it gains a lot
    # an independent grid: 400 leaks (log-spaced over 1e-9 .. 1, and 0), constant over the slots
    leaks = np.concatenate([[0.0], np.logspace(-9.0, 0.0, 399)])
    grid = scene.bs_rule.leak_action(leaks)
    brute = _slot_objective(scene, bf, pos, h, None, np.broadcast_to(grid[:, None, None], (400, 24, 1)))
    assert np.all(value <= brute.min(axis=0) * (1.0 + 1e-7))  # per slot, as good as the best leak of the grid
    assert np.mean(value) < np.min(np.mean(brute, axis=1))  # and better than any constant leak over the slots


def test_oracle_on_two_targets_beats_fixed_and_every_constant_action() -> None:
    scene = Scene(load_scenario("two_uav_two_target", {"bs.beam": "oracle", "bs.oracle_points": 17}))
    bf = make_beamformer("mrt")
    rng = np.random.default_rng(7)
    s = 10
    pos = np.stack([[[20.0, 6.0 * i, 30.0], [40.0, 60.0 - 6.0 * i, 30.0]] for i in range(s)])
    h = scene.bs_channel(scene.draw_scatter_slots([rng], s)[0])
    phase = scene.draw_phase_slots([rng], s)[0]
    proposal = rng.uniform(-1.0, 1.0, (s, 2))
    action, value = scene.oracle_action(pos, h, bf, phase=phase, proposal=proposal)
    fixed = _slot_objective(scene, bf, pos, h, phase, np.zeros((1, s, 2)))[0]
    mine = _slot_objective(scene, bf, pos, h, phase, proposal[None])[0]
    assert np.all(value <= fixed) and np.all(value <= mine)
    axes = np.meshgrid(np.linspace(0.0, 1.0, 21), np.linspace(-1.0, 1.0, 21), indexing="ij")
    grid = np.stack(axes, axis=-1).reshape(-1, 1, 2)
    brute = _slot_objective(scene, bf, pos, h, phase, np.broadcast_to(grid, (len(grid), s, 2)))
    assert np.mean(value) < np.min(np.mean(brute, axis=1))
    assert np.all(value <= brute.min(axis=0) * (1.0 + 1e-3))  # a coordinate search: near the grid's best per slot


def test_oracle_env_never_worse_than_the_fixed_beam_on_the_same_episodes() -> None:
    straight = StraightLine()
    fixed = evaluate(parallel_env("paper"), {"uav_0": straight, "bs_0": FixedBeam()}, 3, 11)
    leak = evaluate(parallel_env("paper", overrides={"bs.beam": "leak"}), {"uav_0": straight, "bs_0": FixedBeam()},
                    3, 11)
    oracle_env = parallel_env("paper", overrides={"bs.beam": "oracle", "bs.oracle_points": 9})
    oracle = evaluate(oracle_env, {"uav_0": straight, "bs_0": BsOracle()}, 3, 11)
    assert math.isclose(leak["crb_time_avg"], fixed["crb_time_avg"], rel_tol=1e-12)
    assert oracle["crb_time_avg"] < fixed["crb_time_avg"]
    assert oracle["infeasible_slots"] <= fixed["infeasible_slots"]
    res = rollout(oracle_env, {"uav_0": straight, "bs_0": BsOracle()}, 11)
    assert res.crb.shape == (61,)


def test_leak_rollout_with_the_fixed_beam_is_the_sensing_rollout() -> None:
    """Action 0 under "leak" is the paper's beam: the same CRBs, SINRs, rewards and UAV observations as
    ``bs.beam = "sensing"`` (two targets and two CUs too)."""
    for name, bf in (("paper", "exact"), ("two_uav_two_target", "mrt")):
        out = []
        for beam in ("sensing", "leak"):
            e = VectorUavIsacEnv(name, 2, beamformer=bf, overrides={"bs.beam": beam})
            obs, _ = e.reset(seed=[3, 4])
            rows = []
            while not e.done:
                acts = {a: np.full((2, e.action_space(a).shape[0]), 0.3, dtype=np.float32) for a in e.uav_agents}
                acts["bs_0"] = np.stack([FixedBeam().act(obs["bs_0"][i], e.context("bs_0", i)) for i in range(2)])
                obs, rew, _, _, info = e.step(acts)
                rows.append(np.concatenate([info["bs_0"]["crb"].ravel(), info["bs_0"]["sinr_db"].ravel(),
                                            rew["uav_0"], rew["bs_0"], obs["uav_0"].ravel(), info["bs_0"]["rho"]]))
            out.append(np.array(rows))
        np.testing.assert_allclose(out[1], out[0], rtol=1e-12, atol=1e-12 * np.abs(out[0]).max())


# ------------------------------------------------------------------------------------------------ the env's side
def test_leak_spaces_observations_and_infos() -> None:
    e = VectorUavIsacEnv("three_uav_three_target", 2, beamformer="mrt", overrides={"bs.beam": "leak"})
    k, t, c = 3, 3, e.scenario.n_cus
    assert e.action_space("bs_0").shape == (3,) and e.action_space("bs_0").low[0] == -1.0
    assert e.observation_space("bs_0").shape == (2 + c + 2 * k + t,)
    obs, infos = e.reset(seed=0)
    assert obs["bs_0"].shape == (2, 2 + c + 2 * k + t)
    np.testing.assert_allclose(obs["bs_0"][:, 2 + c:2 + c + 2 * k], e.state()[:, :2 * k], rtol=1e-6)
    np.testing.assert_allclose(obs["bs_0"][:, 2 + c + 2 * k:], e.state()[:, 2 * k + 1:2 * k + 1 + t], rtol=1e-6)
    np.testing.assert_array_equal(infos["bs_0"]["rho"], 1.0)
    acts = {a: np.zeros((2, 2), dtype=np.float32) for a in e.uav_agents}
    acts["bs_0"] = np.array([[0.5, 0.0, 0.0], [-0.5, 0.2, 0.1]], dtype=np.float32)
    _, _, _, _, infos = e.step(acts)
    np.testing.assert_allclose(infos["bs_0"]["rho"], [1.0 - e.bs_rule.leak(np.float32(0.5)), 1.0], rtol=1e-12)
    np.testing.assert_allclose(e.state()[:, -1], infos["bs_0"]["rho"], rtol=1e-6)
    del acts["bs_0"]
    with pytest.raises(Exception, match=r"actions\['bs_0'\] is missing"):
        e.step(acts)
    # the other rules keep their spaces
    paper = VectorUavIsacEnv("paper")
    assert paper.action_space("bs_0").low[0] == 0.0 and paper.observation_space("bs_0").shape == (3,)


@pytest.mark.parametrize(("key", "value", "allowed"), [
    ("bs.leak_min_db", -150.0, r"in \[-120, -10\] dB"), ("bs.leak_min_db", 0.0, r"in \[-120, -10\] dB"),
    ("bs.split_range_db", -1.0, r"in \[0, 60\] dB"), ("bs.oracle_points", 2, r"an integer in \[3, 1025\]"),
    ("bs.oracle_points", 1.5, "an integer"), ("bs.beam", "leaky", "one of 'sensing'.*'leak', 'oracle'")])
def test_bs_fields_are_validated(key: str, value: object, allowed: str) -> None:
    with pytest.raises(ConfigError, match=rf"{key.replace('.', '[.]')} = .*{allowed}"):
        load_scenario("paper", {key: value})


def test_the_oracle_refuses_a_randomised_beamformer() -> None:
    with pytest.raises(ConfigError, match=r"bs.beam = 'oracle' with beamformer = 'sdr'.*deterministic"):
        VectorUavIsacEnv("paper", beamformer="sdr", overrides={"bs.beam": "oracle"})


def test_bs_oracle_policy_refuses_other_rules() -> None:
    e = parallel_env("paper")
    e.reset(seed=0)
    with pytest.raises(ValueError, match=r"bs.beam = 'oracle'"):
        BsOracle().act(np.zeros(3), e.context("bs_0"))


# ------------------------------------------------------------------------------------------------ the agents
@pytest.mark.parametrize(("name", "dim"), [("paper", 1), ("two_uav_two_target", 2), ("three_uav_three_target", 3)])
def test_sac_bs_loads_on_any_scenario(tmp_path, name: str, dim: int) -> None:
    s = load_scenario(name)
    trainer = start_run(tmp_path / "run", [s], "mrt", {"uav": "straight_line", "bs": "agents/sac_bs.toml"}, 0)
    try:
        assert trainer.envs[0].scenario.bs.beam == "leak"  # the preset set the rule it acts on
        (g,) = trainer.groups
        assert g.agents == ["bs_0"] and g.learner.act_dim == dim
        assert g.learner.obs_dim == 2 + s.n_cus + 2 * s.n_uavs + (s.n_targets if s.n_targets > 1 else 0)
    finally:
        trainer.close()
    # a scenario with the rho rule keeps it (SAC then acts on rho); the oracle's preset sets its rule
    param = load_scenario(name, {"bs.beam": "param"})
    assert bs_scenario(param, "sac_bs") is param
    assert bs_scenario(s, "bs_oracle").bs.beam == "oracle" and bs_scenario(s, "bs_fixed") is s


def test_a_learning_bs_or_the_oracle_says_what_to_set() -> None:
    envs = make_envs([load_scenario("two_uav_two_target")], "mrt")
    with pytest.raises(ConfigError, match=r"^--agent bs: a learning BS .*bs.beam = 'isac'.*--set bs.beam=leak"):
        Trainer(envs, {"bs": "sac_bs"}, seed=0)
    with pytest.raises(ConfigError, match=r"^--agent bs: kind = 'bs_oracle' .*--set bs.beam=oracle"):
        Trainer(envs, {"bs": "bs_oracle"}, seed=0)
    with pytest.raises(ConfigError, match=r"bs_beam = 'oracle': must be one of 'leak', 'param'"):
        from marl_isac.agents.spec import spec_from_mapping

        spec_from_mapping({"kind": "sac", "bs_beam": "oracle"})
    assert load_agent_spec("bs_oracle").build().__class__ is BsOracle


def test_learned_bs_trains_briefly(tmp_path) -> None:
    """A real (short) run of the learned BS on paper: it starts at the fixed beam (its deterministic action maps to
    a leak of at most -40 dB before training), updates with finite losses, and moves its action."""
    trainer = start_run(tmp_path / "run", [load_scenario("paper")], None, {"uav": "straight_line", "bs": "sac_bs"},
                        0, eval_every=0, threads=1)
    try:
        (g,) = trainer.groups
        policy = trainer.policies()["bs_0"]
        env = trainer.vectors[0]
        env.reset(seed=1)
        obs = env.observation_arrays()[1][0]
        ctx = env.context("bs_0", 0)
        before = policy.act(obs, ctx)
        assert env.bs_rule.leak(before[0]) <= 1e-4  # within the fixed beam's neighbourhood
        trainer.fit(3, progress=False)
        rows = [r for r in trainer.metrics if r["episode"] > 1]
        assert rows and all(math.isfinite(r["critic_loss"]) and math.isfinite(r["actor_loss"]) for r in rows)
        assert np.max(np.abs(policy.act(obs, ctx) - before)) > 1e-4
        assert trainer.envs[0].scenario.bs.beam == "leak"
    finally:
        trainer.close()


def test_checkpoints_evaluate_under_the_oracle_and_refuse_another_action_rule(tmp_path) -> None:
    """``evaluate --checkpoint RUN --set bs.beam=oracle``: the oracle beside a run's learned UAVs (a scripted BS acts
    in any space, so its larger observation under "oracle" is no mismatch); a BS learned on the leak refuses the rho
    rule (its observation lacks the UAV positions)."""
    from marl_isac.train import checkpoint_environment

    trainer = start_run(tmp_path / "uav", [load_scenario("paper")], None, {"uav": "sac", "bs": "bs_fixed"}, 0,
                        eval_every=0, threads=1)
    with trainer:
        trainer.fit(1, progress=False)
    env, policies, notes = checkpoint_environment(tmp_path / "uav", overrides={"bs.beam": "oracle",
                                                                               "bs.oracle_points": 9})
    assert env.scenario.bs.beam == "oracle" and notes
    fixed_env, fixed_policies, _ = checkpoint_environment(tmp_path / "uav")
    oracle = rollout(env, {**policies, "bs_0": BsOracle()}, 3).crb_time_avg
    assert oracle <= rollout(fixed_env, fixed_policies, 3).crb_time_avg
    trainer = start_run(tmp_path / "bs", [load_scenario("paper")], None, {"uav": "straight_line", "bs": "sac_bs"}, 0,
                        eval_every=0, threads=1)
    with trainer:
        trainer.fit(1, progress=False)
    with pytest.raises(ConfigError, match=r"bs_0 was trained with observation shape \(5,\), the environment gives "
                                          r"\(3,\)"):
        checkpoint_environment(tmp_path / "bs", overrides={"bs.beam": "param"})
    assert checkpoint_environment(tmp_path / "bs", overrides={"bs.beam": "oracle"})[0].scenario.bs.beam == "oracle"
