"""The BS's sensing direction toward several targets: equal gain, relative phases chosen to maximise the smallest gain.

The BS beam of the paper is a(theta_bs)/sqrt(M) (one target). For T targets the sensing direction is the
equal-weight combination s(phi) = sum_t exp(j phi_t) a(theta_t) / ||.|| of the BS steering vectors, with the
relative phases phi (phi_1 = 0) chosen to maximise the smallest beam gain min_t |a^H(theta_t) s|^2:

- T = 1: s = a(theta_1)/sqrt(M), the paper's beam.
- T = 2: closed form. With rho = a_1^H a_2 = |rho| e^{j beta} and c = cos(phi_2 + beta), both gains equal
  (M^2 + |rho|^2 + 2 M |rho| c) / (2 M + 2 |rho| c), which increases with c (its derivative in c is
  2 |rho| (M^2 - |rho|^2) / (2 M + 2 |rho| c)^2 >= 0), so phi_2 = -beta: the second steering vector is rotated
  into phase with the first, and every gain is (M + |rho|) / 2. (The old (a_1 + a_2)/||.|| took c = cos(beta),
  anything between (M - |rho|)/2 and (M + |rho|)/2 depending on the geometry.)
- T >= 3: a small deterministic search (no closed form): cyclic coordinate ascent on the phases with 1-D grids
  of 33 points over shrinking spans (2 pi, 2 pi/16, 2 pi/256), at most 12 sweeps per span, from a greedy start
  (each phase aligning a_t with the sum so far) and 8 seeded random starts; the best result is kept. Each
  candidate costs O(T) in the Gram domain. For many targets the search is bounded: 2 random starts for
  9 <= T <= 16, none and 3 sweeps per span beyond (0.05 s for T = 3, 0.35 s for T = M = 64 on a loaded CPU). It is
  a local method: tested against an exhaustive grid for T = 3.

Computed once per scenario (the BS and the targets do not move); the result is independent of the echo phases.
"""

from __future__ import annotations

import numpy as np

_SPANS = (2.0 * np.pi, 2.0 * np.pi / 16.0, 2.0 * np.pi / 256.0)
_GRID = 33
_RANDOM_STARTS = 8
_MAX_SWEEPS = 12


def sensing_gains(a_bt: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """|a^H(theta_t) s|^2 of the unit beam s = sum_t exp(j phases_t) a_t / ||.||: a_bt (T, M), phases (..., T)
    rad -> (..., T), in units of the transmit power (at most M)."""
    w = np.einsum("...t,tm->...m", np.exp(1j * phases), a_bt)
    gain = np.abs(np.einsum("tm,...m->...t", np.conj(a_bt), w)) ** 2
    norm2 = np.sum(np.abs(w) ** 2, axis=-1, keepdims=True)
    return np.where(norm2 > 0, gain / np.where(norm2 > 0, norm2, 1.0), 0.0)


def _ascend(gram: np.ndarray, phases: np.ndarray, max_sweeps: int) -> tuple[np.ndarray, float]:
    """Cyclic coordinate ascent of min_t gain over phases[1:] (phases[0] fixed), shrinking 1-D grids, in the Gram
    domain: with x = exp(j phases) and G = A^H A (T x T), the gains are |(G x)_t|^2 / Re(x^H G x), and moving x_t
    by delta changes G x by G[:, t] delta and x^H G x by 2 Re(conj(delta) (G x)_t) + |delta|^2 G_tt (O(T) per
    candidate, whatever M)."""
    x = np.exp(1j * phases)
    y = np.einsum("ts,s->t", gram, x)  # einsum, not BLAS: no thread start-up per tiny product
    norm2 = float(np.real(np.sum(np.conj(x) * y)))
    best = float(np.min(np.abs(y) ** 2) / norm2)
    for span in _SPANS:
        offsets = np.linspace(-0.5, 0.5, _GRID) * span
        for _ in range(max_sweeps):
            improved = False
            for t in range(1, len(phases)):
                cand = phases[t] + offsets  # (G,)
                delta = np.exp(1j * cand) - x[t]  # (G,)
                y_c = y[None, :] + delta[:, None] * gram[None, :, t]  # (G, T)
                n_c = norm2 + 2.0 * np.real(np.conj(delta) * y[t]) + np.abs(delta) ** 2 * gram[t, t].real
                value = np.min(np.abs(y_c) ** 2, axis=-1) / n_c
                i = int(np.argmax(value))
                if value[i] > best * (1.0 + 1e-12):
                    best, phases = float(value[i]), phases.copy()
                    phases[t] = cand[i]
                    x[t] = x[t] + delta[i]
                    y, norm2 = y_c[i], float(n_c[i])  # updated, not recomputed (the result is re-evaluated)
                    improved = True
            if not improved:
                break
    return np.mod(phases, 2.0 * np.pi), float(np.min(sensing_gains_from_gram(gram, phases)))


def sensing_gains_from_gram(gram: np.ndarray, phases: np.ndarray) -> np.ndarray:
    """:func:`sensing_gains` from the Gram matrix G = A^H A (T, T) of the steering vectors: (..., T)."""
    x = np.exp(1j * np.asarray(phases, dtype=float))
    y = np.einsum("ts,...s->...t", gram, x)
    return np.abs(y) ** 2 / np.real(np.sum(np.conj(x) * y, axis=-1, keepdims=True))


def sensing_phases(a_bt: np.ndarray) -> np.ndarray:
    """The relative phases phi (T,) rad (phi_1 = 0) of the equal-gain sensing direction (module docstring) for the
    BS steering vectors a_bt (T, M) toward the targets."""
    a_bt = np.asarray(a_bt, dtype=complex)
    n_t = a_bt.shape[0]
    if n_t == 1:
        return np.zeros(1)
    if n_t == 2:
        rho = np.vdot(a_bt[0], a_bt[1])  # a_1^H a_2
        return np.array([0.0, -np.angle(rho) if abs(rho) > 0 else 0.0])
    greedy = np.zeros(n_t)
    partial = a_bt[0].copy()
    for t in range(1, n_t):
        overlap = np.vdot(a_bt[t], partial)  # a_t^H (sum so far): rotate a_t into phase with it
        greedy[t] = np.angle(overlap) if abs(overlap) > 0 else 0.0
        partial = partial + np.exp(1j * greedy[t]) * a_bt[t]
    rng = np.random.default_rng(0)
    n_random = _RANDOM_STARTS if n_t <= 8 else (2 if n_t <= 16 else 0)  # bounded cost for many targets
    starts = [greedy] + [np.concatenate([[0.0], rng.uniform(0, 2 * np.pi, n_t - 1)]) for _ in range(n_random)]
    gram = np.conj(a_bt) @ a_bt.T  # G_ts = a_t^H a_s
    sweeps = _MAX_SWEEPS if n_t <= 16 else 3
    results = [_ascend(gram, s, sweeps) for s in starts]
    return max(results, key=lambda r: r[1])[0]


def sensing_direction(a_bt: np.ndarray) -> np.ndarray:
    """The unit BS sensing direction s (M,) toward the targets with steering vectors a_bt (T, M): equal weights, the
    relative phases of :func:`sensing_phases` (max-min gain); a(theta_1)/sqrt(M) for one target."""
    a_bt = np.asarray(a_bt, dtype=complex)
    s = a_bt[0] if len(a_bt) == 1 else np.exp(1j * sensing_phases(a_bt)) @ a_bt
    return s / np.linalg.norm(s)
