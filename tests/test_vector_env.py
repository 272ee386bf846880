"""The vector environment: B copies in one call behave exactly as B single environments with the same seeds."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from gymnasium.vector import AutoresetMode

from marl_isac.envs.uav_isac import parallel_env
from marl_isac.envs.vector import VectorUavIsacEnv, copy_seeds

CASES = [("paper", "exact"), ("paper", "mrt_power"), ("paper", "sdr"), ("three_uav", "exact"),
         ("two_uav_two_target", "mrt"), ("two_uav", "mrt")]


def _random_actions(env: VectorUavIsacEnv, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {a: rng.uniform(env.action_space(a).low, env.action_space(a).high,
                           size=(env.num_envs, *env.action_space(a).shape)) for a in env.possible_agents}


@pytest.mark.parametrize(("scenario", "beamformer"), CASES)
def test_copy_i_equals_single_env_with_seed_i(scenario: str, beamformer: str) -> None:
    seeds = [3, 11, 3]  # a repeated seed gives two identical copies
    steps = 6 if beamformer == "sdr" else 25
    vec = VectorUavIsacEnv(scenario, len(seeds), beamformer=beamformer)
    singles = [parallel_env(scenario, beamformer=beamformer) for _ in seeds]
    obs, infos = vec.reset(seed=seeds)
    single_out = [e.reset(seed=s) for e, s in zip(singles, seeds, strict=True)]
    rng = np.random.default_rng(0)
    for step in range(steps + 1):
        for i, (o1, i1) in enumerate(single_out):
            for a in vec.possible_agents:
                np.testing.assert_array_equal(obs[a][i], o1[a], err_msg=f"step {step} copy {i} obs {a}")
                for key, value in i1[a].items():
                    np.testing.assert_array_equal(infos[a][key][i], value, err_msg=f"step {step} {a} {key}")
        if step == steps:
            break
        acts = _random_actions(vec, rng)
        obs, rewards, terms, truncs, infos = vec.step(acts)
        single_out = []
        for i, e in enumerate(singles):
            o1, r1, _, tr1, i1 = e.step({a: acts[a][i] for a in vec.possible_agents})
            for a in vec.possible_agents:
                assert rewards[a][i] == r1[a]
                assert truncs[a][i] == tr1[a] and not terms[a][i]
            single_out.append((o1, i1))


def test_int_seed_spawns_documented_per_copy_seeds() -> None:
    vec = VectorUavIsacEnv("paper", 3, beamformer="exact")
    obs, _ = vec.reset(seed=7)
    seeds = copy_seeds(7, 3)
    assert len(set(seeds)) == 3
    for i, s in enumerate(seeds):
        single, _ = parallel_env("paper", beamformer="exact").reset(seed=s)
        np.testing.assert_array_equal(obs["bs_0"][i], single["bs_0"])  # the reset slot's fading differs per copy
    assert not np.array_equal(obs["bs_0"][0], obs["bs_0"][1])


def test_batched_shapes_and_next_step_autoreset() -> None:
    b = 4
    vec = VectorUavIsacEnv("three_uav", b, beamformer="mrt")
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    obs, infos = vec.reset(seed=list(range(b)))
    k, c, t = vec.n_uavs, vec.scenario.n_cus, vec.scenario.n_targets
    assert all(obs[a].shape == (b, *vec.observation_space(a).shape) and obs[a].dtype == np.float32 for a in obs)
    assert infos["uav_0"]["position_m"].shape == (b, 3) and infos["bs_0"]["crb"].shape == (b, t)
    assert infos["bs_0"]["sinr_db"].shape == (b, c) and infos["bs_0"]["uav_power_w"].shape == (b, k)
    assert vec.state().shape == (b, *vec.state_space.shape)
    rng = np.random.default_rng(1)
    for n in range(vec.n_slots):
        obs, rewards, terms, truncs, infos = vec.step(_random_actions(vec, rng))
        assert all(r.shape == (b,) for r in rewards.values())
        assert bool(truncs["bs_0"].all()) == (n == vec.n_slots - 1)
    final_pos = infos["uav_0"]["position_m"]
    np.testing.assert_allclose(final_pos, np.broadcast_to(vec.goal[0], (b, 3)), atol=1e-9)  # (7e) in every copy
    history = vec.crb_history
    np.testing.assert_array_equal(infos["bs_0"]["crb_time_avg"], history.mean(axis=1))
    # next-step autoreset: the step after the horizon starts new episodes (rewards 0, nothing truncated)
    obs, rewards, terms, truncs, infos = vec.step(_random_actions(vec, rng))
    assert vec.t == 0 and not truncs["bs_0"].any() and all(np.all(r == 0) for r in rewards.values())
    np.testing.assert_allclose(infos["uav_0"]["position_m"], np.broadcast_to(vec.start[0], (b, 3)))


def test_bad_batched_actions_raise_one_clear_error() -> None:
    from marl_isac.errors import ActionError

    vec = VectorUavIsacEnv("paper", 2, beamformer="exact")
    vec.reset(seed=0)
    good = {"uav_0": np.zeros((2, 2)), "bs_0": np.ones((2, 1))}
    for bad, match in (({**good, "uav_0": np.zeros(2)}, r"shape \(2,\)\): must be an array of shape \(2, 2\)"),
                       ({**good, "uav_0": np.full((2, 2), np.nan)}, "finite"),
                       ({**good, "uav_9": np.zeros((2, 2))}, "unknown agent names 'uav_9'"),
                       ({"bs_0": np.ones((2, 1))}, "missing")):
        with pytest.raises(ActionError, match=match):
            vec.step(bad)


@pytest.mark.parametrize("seed", [[-1, 2], -5, [1.5, 2], [True, False], "ab", [None, 3], [1, 2, 3], 2.0, np.bool_(1)])
def test_bad_seeds_raise_one_clear_error_and_leave_the_env_as_it_was(seed: Any) -> None:
    vec = VectorUavIsacEnv("paper", 2, beamformer="exact")
    vec.reset(seed=[4, 5])
    before = vec.state().copy()
    with pytest.raises(ValueError, match=r"seed = .*: must be None, an integer >= 0, or a list of 2 integers >= 0"):
        vec.reset(seed=seed)
    np.testing.assert_array_equal(vec.state(), before)


def test_good_seed_forms_are_accepted_and_mean_the_same() -> None:
    vec = VectorUavIsacEnv("paper", 2, beamformer="exact")
    a = vec.reset(seed=[np.int64(3), 7])[0]["uav_0"]
    b = vec.reset(seed=np.array([3, 7]))[0]["uav_0"]
    c = vec.reset(seed=(3, 7))[0]["uav_0"]
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(a, c)
    d = vec.reset(seed=np.uint32(11))[0]["uav_0"]
    e = vec.reset(seed=copy_seeds(11, 2))[0]["uav_0"]
    np.testing.assert_array_equal(d, e)


@pytest.mark.parametrize("seed", [-1, 1.5, True, "3"])
def test_parallel_env_refuses_a_seed_that_is_not_a_nonnegative_integer(seed: Any) -> None:
    env = parallel_env("paper", beamformer="exact")
    with pytest.raises(ValueError, match=r"seed = .*: must be None or an integer >= 0"):
        env.reset(seed=seed)


@pytest.mark.parametrize("n", [0, -3, 2**20 + 1, 10**9, 2.0, True])
def test_num_envs_outside_its_range_is_refused_before_any_allocation(n: Any) -> None:
    from marl_isac.envs.vector import MAX_COPIES

    with pytest.raises(ValueError, match=rf"num_envs = .*: must be an integer in \[1, {MAX_COPIES}\]"):
        VectorUavIsacEnv("paper", n, beamformer="exact")


def test_beamformer_limits_are_checked_at_construction() -> None:
    from marl_isac.errors import ConfigError

    with pytest.raises(ConfigError, match="at most 1 targets"):
        VectorUavIsacEnv("two_uav_two_target", 2, beamformer="exact")


def test_gymnasium_vector_env_matches_single_uav_views() -> None:
    import gymnasium

    from marl_isac.envs import ENV_ID, JointUavEnv, SingleUavEnv

    b = 3
    venv = gymnasium.make_vec(ENV_ID, num_envs=b, vectorization_mode="vector_entry_point", scenario="two_uav",
                              beamformer="mrt")
    assert venv.metadata["autoreset_mode"] == gymnasium.vector.AutoresetMode.NEXT_STEP
    singles = [SingleUavEnv("two_uav", beamformer="mrt") for _ in range(b)]
    obs, info = venv.reset(seed=[5, 6, 7])
    single_obs = [e.reset(seed=s)[0] for e, s in zip(singles, [5, 6, 7], strict=True)]
    rng = np.random.default_rng(2)
    for _ in range(venv.unwrapped.vector.n_slots):
        np.testing.assert_array_equal(obs, np.stack(single_obs))
        act = rng.uniform(-1, 1, size=(b, 2)).astype(np.float32)
        obs, reward, term, trunc, info = venv.step(act)
        outs = [e.step(act[i]) for i, e in enumerate(singles)]
        single_obs = [o[0] for o in outs]
        np.testing.assert_array_equal(reward, [o[1] for o in outs])
        np.testing.assert_array_equal(trunc, [o[3] for o in outs])
    assert trunc.all() and info["_crb_time_avg"].all()
    joint = gymnasium.make_vec(
        ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", scenario="two_uav", learners=["uav_0", "uav_1"])
    obs, _ = joint.reset(seed=[1, 2])
    ref = JointUavEnv("two_uav").reset(seed=2)[0]
    np.testing.assert_array_equal(obs[1], ref)
    assert joint.single_action_space.shape == (4,)


def test_single_and_vector_views_check_the_scripted_agents_alike() -> None:
    """One rule (wrappers.scripted_others) for both views: a learner or unknown name is a ValueError, a policy
    without act() a TypeError, and a given policy replaces the default one."""
    from marl_isac.agents.scripted import HoverAt
    from marl_isac.envs import SingleUavEnv
    from marl_isac.envs.gym_vector import UavIsacVectorEnv

    def single(others: dict) -> object:
        return SingleUavEnv("two_uav", beamformer="mrt", others=others)

    def vector(others: dict) -> object:
        return UavIsacVectorEnv(2, "two_uav", beamformer="mrt", others=others)

    for make in (single, vector):
        for name in ("uav_0", "uav_9"):
            with pytest.raises(ValueError, match=rf"others\['{name}'\]: not a scripted agent.*learning: \['uav_0'\]"):
                make({name: HoverAt([0.0, 0.0])})
        with pytest.raises(TypeError, match=r"others\['bs_0'\] = 1: must have an act"):
            make({"bs_0": 1})
        hover = HoverAt([0.0, 0.0])
        assert make({"uav_1": hover}).others["uav_1"] is hover


def _closest_along(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """Smallest distance of any UAV pair along the straight moves prev -> cur ((B, K, 2) each), per copy (B,)."""
    k = prev.shape[1]
    best = np.full(len(prev), np.inf)
    for i in range(k):
        for j in range(i + 1, k):
            r0 = prev[:, i] - prev[:, j]
            dr = cur[:, i] - cur[:, j] - r0
            den = np.sum(dr * dr, axis=-1)
            s = np.clip(-np.sum(r0 * dr, axis=-1) / np.where(den > 0, den, 1.0), 0.0, 1.0)
            best = np.minimum(best, np.linalg.norm(r0 + s[:, None] * dr, axis=-1))
    return best


@pytest.mark.parametrize("scenario", ["three_uav", "two_uav"])
def test_batched_safety_keeps_every_copy_safe(scenario: str) -> None:
    """Soak-style: random, bang-bang and converging commands in 24 copies for two episodes; every copy keeps the
    speed bound, the area and the separation along every move, and lands exactly on q_F."""
    b = 24
    vec = VectorUavIsacEnv(scenario, b, beamformer="mrt")
    s = vec.scenario
    lo, hi = np.array([s.area_x_m[0], s.area_y_m[0]]), np.array([s.area_x_m[1], s.area_y_m[1]])
    rng = np.random.default_rng(3)
    statuses: set[int] = set()
    for episode in range(2):
        vec.reset(seed=episode)
        for _ in range(vec.n_slots):
            prev = vec.current.pos[..., :2].copy()
            centre = prev.mean(axis=1, keepdims=True)
            move = np.concatenate([rng.uniform(-1.0, 1.0, (b // 3, vec.n_uavs, 2)),  # random
                                   rng.choice([-1.0, 1.0], (b // 3, vec.n_uavs, 2)),  # bang-bang
                                   np.sign(centre - prev)[2 * (b // 3):]])  # towards each other
            vec.step({a: move[:, i] for i, a in enumerate(vec.uav_agents)} | {"bs_0": np.ones((b, 1))})
            cur = vec.current.pos[..., :2]
            assert np.all(np.abs(cur - prev) <= s.v_max_mps * s.dt_s * (1 + 1e-12))
            assert np.all(cur >= lo) and np.all(cur <= hi)
            assert np.all(_closest_along(prev, cur) >= s.min_separation_m - 1e-9)
            statuses.update(vec.current.safety.tolist())
        np.testing.assert_array_equal(vec.current.pos, np.broadcast_to(vec.goal, vec.current.pos.shape))
    assert 1 in statuses  # the converging copies were projected


@pytest.mark.parametrize(("scenario", "beamformer"), [("paper", "exact"), ("two_uav_two_target", "mrt")])
def test_slot_records_are_whole_frozen_dataclasses(scenario: str, beamformer: str) -> None:
    """The per-slot records (SlotOutcome, SlotCSI) carry every field, stay frozen and
    rebuild through their own ``__init__`` (dataclasses.replace) with the same field values."""
    import dataclasses

    vec = VectorUavIsacEnv(scenario, 2, beamformer=beamformer)
    vec.reset(seed=1)
    out = vec.current.outcome
    for record in (out, out.csi):
        names = [f.name for f in dataclasses.fields(record)]
        assert set(names) <= set(vars(record))
        again = dataclasses.replace(record)
        for name in names:
            assert getattr(again, name) is getattr(record, name)
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(record, names[0], None)


# ---------------------------------------------------------------------------------------------------- Gymnasium's
# vector conventions: seeds, autoreset mode, close
def _vector_episode(venv: Any, seed: int, actions: np.ndarray) -> list[tuple[np.ndarray, ...]]:
    """Every output of ``reset(seed=seed)`` and of one step per row of ``actions`` (B, action_dim)."""
    obs, _ = venv.reset(seed=seed)
    out = [(obs.copy(),)]
    for a in actions:
        obs, reward, term, trunc, _ = venv.step(a)
        out.append((obs.copy(), np.asarray(reward, dtype=float), np.asarray(term), np.asarray(trunc)))
    return out


def test_the_three_vectorization_modes_give_the_same_episodes_for_an_int_seed() -> None:
    """``make_vec(..., vectorization_mode=m).reset(seed=s)`` seeds copy i with s + i whatever m (Gymnasium's rule in
    SyncVectorEnv / AsyncVectorEnv, which the batched view follows): the same first observations, then the same
    episode (rewards, truncation at N_u - 1 steps, the NEXT_STEP reset) in every mode."""
    import gymnasium

    from marl_isac.envs import ENV_ID

    b, seed = 3, 5
    kwargs = {"scenario": "paper", "beamformer": "exact"}
    probe = VectorUavIsacEnv("paper", 1, beamformer="exact")
    n = probe.n_slots
    actions = np.random.default_rng(4).uniform(-1.0, 1.0, (n + 2, b, 2)).astype(np.float32)
    runs = {}
    for mode in ("sync", "async", "vector_entry_point"):
        venv = gymnasium.make_vec(ENV_ID, num_envs=b, vectorization_mode=mode, **kwargs)
        try:
            runs[mode] = _vector_episode(venv, seed, actions)
        finally:
            venv.close()
    ref = runs["sync"]
    paths = np.stack([x[0] for x in ref], axis=1)  # (B, steps + 1, obs_dim)
    assert len({path.tobytes() for path in paths}) == b  # copies seeded 5, 6, 7: different fading, other episodes
    for mode in ("async", "vector_entry_point"):
        for t, (got, want) in enumerate(zip(runs[mode], ref, strict=True)):
            for g, w in zip(got, want, strict=True):
                np.testing.assert_array_equal(g, w, err_msg=f"{mode}, step {t}")
    assert [bool(x[3].all()) for x in ref[1:]].index(True) == n - 1  # truncated after N_u - 1 steps, in every copy


def test_the_gymnasium_vector_view_maps_an_int_seed_to_consecutive_seeds() -> None:
    """The batched Gymnasium view: ``seed=s`` is ``seed=[s, s + 1, ..., s + B - 1]`` (numpy integers too); the
    native VectorUavIsacEnv keeps its documented SeedSequence rule (golden runs and training results use it)."""
    from marl_isac.envs.gym_vector import UavIsacVectorEnv

    venv = UavIsacVectorEnv(3, "paper", beamformer="exact")
    by_int = venv.reset(seed=np.int64(9))[1]["sinr_db"]  # the reset slot's fading, per copy
    by_list = venv.reset(seed=[9, 10, 11])[1]["sinr_db"]
    np.testing.assert_array_equal(by_int, by_list)
    native = VectorUavIsacEnv("paper", 3, beamformer="exact")
    spawned = native.reset(seed=9)[1]["bs_0"]["sinr_db"]
    np.testing.assert_array_equal(spawned, native.reset(seed=copy_seeds(9, 3))[1]["bs_0"]["sinr_db"])
    assert not np.array_equal(spawned, by_int)
    with pytest.raises(ValueError, match=r"seed = -1: must be None, an integer >= 0, or a list of 3 integers >= 0"):
        venv.reset(seed=-1)


def test_autoreset_mode_is_gymnasiums_enum() -> None:
    from gymnasium.vector import AutoresetMode

    assert VectorUavIsacEnv.metadata["autoreset_mode"] is AutoresetMode.NEXT_STEP


def test_close_releases_the_batch_and_is_idempotent() -> None:
    """close() frees the per-copy buffers (state, path, CRB history, fading block, per-copy beamformers): the memory
    the batch held comes back; a second close is a no-op; reset / step afterwards are one clear error."""
    import gc
    import tracemalloc

    from gymnasium.error import ClosedEnvironmentError

    from marl_isac.envs.gym_vector import UavIsacVectorEnv

    b = 256
    gc.collect()
    tracemalloc.start()
    try:
        vec = VectorUavIsacEnv("paper", b, beamformer="exact")
        vec.reset(seed=0)
        vec.step({"uav_0": np.zeros((b, 2))})
        held = tracemalloc.get_traced_memory()[0]
        vec.close()
        gc.collect()
        freed = held - tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    # the fading block alone is B x 64 x C x M complex numbers (2 MiB for the paper's C = 1, M = 8)
    assert freed >= b * 64 * vec.scene.n_cus * vec.scene.n_bs * 16
    vec.close()
    for call in (lambda: vec.reset(seed=0), lambda: vec.step({"uav_0": np.zeros((b, 2))}), lambda: vec.state()):
        with pytest.raises(ClosedEnvironmentError, match="closed"):
            call()
    venv = UavIsacVectorEnv(2, "paper", beamformer="exact")
    venv.reset(seed=0)
    venv.close()
    venv.close()
    assert venv.closed
    with pytest.raises(ClosedEnvironmentError, match="closed"):
        venv.reset(seed=0)
