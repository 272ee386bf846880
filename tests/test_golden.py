"""Golden rollouts (tests/golden): today's behaviour, frozen before the batched redesign, must keep holding.

Tolerances: 1e-10 relative on every float64 quantity (CRB, SINR, powers, rewards, positions), one float32 ulp on
observations (they are float32 by the space declaration), eight float32 ulps (~1e-6) relative on the 20-episode
SAC curves (same seeds, one thread: the run is deterministic on one machine, but torch's float32 kernels are chosen by
the CPU's instruction set, so the networks' last bits move between machines and the float64 rewards follow them:
seen 7.7e-8 on an actor loss and 4.3e-9 on a reward on an AMD EPYC against the machine that froze the record; a
wrong update or formula moves these curves by percent). The SDR cases
get 1e-9: an interior-point solver's answer moves with the last bits of its input at about its own tolerance (the
CRB still agrees to ~1e-11; the SINR of the active constraint (12b) to ~2e-10). "Relative" is
to the scale of each recorded array (its largest magnitude): an entry that is zero up to rounding (an SINR margin
of an active constraint, a coordinate on an axis) is compared at that scale, not at its own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from golden.cases import ROLLOUT_CASES, oracle_record, rollout_record, sac_record

GOLDEN = np.load(Path(__file__).parent / "golden" / "golden.npz")
FLOAT32_ULP = 2.0**-23


def _compare(prefix: str, got: dict[str, np.ndarray], rtol: float = 1e-10) -> None:
    expected_keys = sorted(k[len(prefix):] for k in GOLDEN.files if k.startswith(prefix))
    assert sorted(got) == expected_keys
    for key in expected_keys:
        want = GOLDEN[prefix + key]
        tol = FLOAT32_ULP if key.startswith("obs/") else rtol
        scale = float(np.nanmax(np.abs(want), initial=0.0))
        np.testing.assert_allclose(got[key], want, rtol=tol, atol=tol * scale, err_msg=f"{prefix}{key}")


@pytest.mark.parametrize(
    ("name", "scenario", "beamformer", "rule", "seed"),
    [(n, s, b, r, seed) for n, s, b, r, seeds in ROLLOUT_CASES for seed in seeds],
)
def test_rollout_matches_golden(name: str, scenario: str, beamformer: str, rule: str, seed: int) -> None:
    rtol = 1e-9 if beamformer == "sdr" else 1e-10
    _compare(f"{name}/seed{seed}/", rollout_record(scenario, beamformer, rule, seed), rtol=rtol)


def test_oracle_matches_golden() -> None:
    _compare("oracle/", oracle_record())


def test_sac_run_matches_golden() -> None:
    _compare("sac/", sac_record(), rtol=8 * FLOAT32_ULP)


def test_golden_cases_are_not_degenerate() -> None:
    # the records would catch a wrong formula: UAV AN is on in the exact cases, and the CRB moves along the path
    crb = GOLDEN["paper_exact_straight/seed0/crb"]
    assert np.ptp(crb) > 0.05 * np.mean(crb)
    assert np.mean(GOLDEN["paper_exact_straight/seed0/uav_power_w"] > 0) > 0.9
    assert np.all(GOLDEN["paper_off_random/seed7/uav_power_w"] == 0)
    assert GOLDEN["two_uav_two_target_mrt_straight/seed0/crb"].shape[1] == 2
