"""Radar reflection coefficients alpha_bs, alpha_us of the echo model eq. (5); the magnitude is that of Sec. IV."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

#: models of the echo phase arg(alpha) (``radio.reflection_phase``):
#: "random": a target scattering phase psi_t ~ U[0, 2 pi), i.i.d. per slot and target (Swerling-I-like), common to
#: every path through target t; "geometric": the propagation phase -2 pi (d_T + d_R) / lambda of each path;
#: "zero": real coefficients (the paper's tacit choice).
REFLECTION_PHASES: tuple[str, ...] = ("random", "geometric", "zero")
#: (4 pi)^3 of the radar equation
_FOUR_PI_CUBED = (4 * np.pi) ** 3


def reflection_coefficient(
    d_tx: ArrayLike,
    d_rx: ArrayLike,
    wavelength: float,
    rcs: ArrayLike,
    gain_tx: float,
    gain_rx: float,
    phase: str | None = None,
    scatter_phase: ArrayLike | None = None,
) -> np.ndarray:
    """The reflection coefficient alpha of a transmitter-target-receiver path (alpha_bs,t and alpha_us,kt of eq. (5)).

    |alpha| = sqrt(G_T G_R lambda^2 eps_rcs / ((4 pi)^3 d_T^2 d_R^2)) (bistatic radar equation). alpha_bs,t uses
    d_T = d_R = |BS - target t|; alpha_us,kt uses d_T = |UAV k - target t| and d_R = |target t - BS| (the echo is
    always received at the BS). The phase, the one place where it enters alpha (``phase``, see
    :data:`REFLECTION_PHASES`):

    - None: the real magnitude only (float array; what ``"zero"`` gives, as a complex array);
    - ``"random"``: alpha = |alpha| exp(j psi) with ``scatter_phase`` = psi (rad, broadcast against the distances;
      the target's scattering phase, the same for every path through the target);
    - ``"geometric"``: alpha = |alpha| exp(-j 2 pi (d_T + d_R) / lambda), the carrier phase of the path length;
    - ``"zero"``: alpha = |alpha| + 0j.

    Distances in m (any broadcastable shapes), wavelength in m, rcs in m^2, gains linear. Returns the broadcast shape.
    """
    dt = np.asarray(d_tx, dtype=float)
    dr = np.asarray(d_rx, dtype=float)
    power = gain_tx * gain_rx * wavelength**2 * np.asarray(rcs, dtype=float)
    size = np.sqrt(power / (_FOUR_PI_CUBED * dt**2 * dr**2))
    if phase is None:
        return size
    if phase == "random":
        if scatter_phase is None:
            raise ValueError("reflection_coefficient(phase='random'): scatter_phase (rad) is required")
        return size * np.exp(1j * np.asarray(scatter_phase, dtype=float))
    if phase == "geometric":
        # (d_T + d_R) / lambda reduced modulo one cycle first: exp(-j 2 pi x) keeps full precision for long paths
        cycles = np.mod((dt + dr) / wavelength, 1.0)
        return size * np.exp(-2j * np.pi * cycles)
    if phase == "zero":
        return size.astype(complex)
    raise ValueError(f"reflection_phase = {phase!r}: unknown, must be one of {', '.join(REFLECTION_PHASES)}")


def scatter_phase_slots(rngs: Sequence[np.random.Generator], n_slots: int, n_targets: int) -> np.ndarray:
    """The targets' scattering phases psi (rad, U[0, 2 pi)) of ``n_slots`` consecutive slots for each generator:
    (B, n_slots, T); row [i, n] is what the n-th of successive ``rngs[i].uniform(0, 2 pi, T)`` calls gives."""
    out = np.empty((len(rngs), n_slots, n_targets))
    for g, row in zip(rngs, out, strict=True):
        row[...] = g.uniform(0.0, 2.0 * np.pi, (n_slots, n_targets))
    return out
