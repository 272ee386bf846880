"""A generic multi-start local optimiser of the CRB objective over the feasible beams: the yardstick of the tests
and of ``benchmarks/multi_target.py``. Not a beamformer (slow, no fast path uses it).

Variables: the real and imaginary coordinates of every w_k in an orthonormal basis of the whole null space
range(P_k) (dimension L - 1, from an SVD of P_k), so (12c) holds by construction and nothing of the reduced basis
of ``crb_fast`` / ``sdr`` is assumed. Constraints: (12d) ||w_k||^2 <= P_um,k and (12b) sum_k |H_uc,kc w_k|^2 <= I_c
for every CU, each divided by its bound. Objective: :func:`marl_isac.beamforming.base.crb_objective` (the
Slepian-Bangs FIM of Appendix A), divided by its value at silence; its gradient through Z by the chain rule of
:func:`marl_isac.physics.crb.crb_and_gradient_reduced`. Method: scipy SLSQP from ``restarts`` random starts
(directions CN(0, I), powers uniform) plus the given starts, each result scaled into the feasible set; the best
kept. "max" is handled by its epigraph (minimise s subject to CRB_t <= s).
"""

from __future__ import annotations

import warnings

import numpy as np
from scipy.optimize import minimize

from marl_isac.beamforming.base import SlotCSI, crb_objective
from marl_isac.beamforming.nullspace import nullspace_projector
from marl_isac.physics.crb import crb_and_gradient_reduced, uav_echo_covariance


def _nullspace_bases(csi: SlotCSI) -> list[np.ndarray]:
    """Orthonormal bases (L, L - 1) of range(P_k) from the SVD of each projector."""
    out = []
    for proj in nullspace_projector(csi.a_bs):
        u, s, _ = np.linalg.svd(proj)
        out.append(u[:, s > 0.5])
    return out


def _feasible(csi: SlotCSI, w: np.ndarray) -> np.ndarray:
    """w (K, L) scaled per UAV to its power budget, then jointly to every CU's budget."""
    power = np.sum(np.abs(w) ** 2, axis=-1)
    w = w * np.sqrt(np.minimum(1.0, csi.p_max / np.maximum(power, 1e-300)))[:, None]
    interf = np.sum(np.abs(np.einsum("kcl,kl->kc", csi.h_uc, w)) ** 2, axis=0)
    budget = np.clip(csi.interference_budget(), 0.0, None)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(interf > 0, budget / interf, np.inf)
    return w * np.sqrt(min(1.0, float(np.min(ratio, initial=np.inf))))


def multistart_reference(
    csi: SlotCSI,
    kind: str = "mean",
    restarts: int = 20,
    seed: int = 0,
    starts: list[np.ndarray] | None = None,
    maxiter: int = 400,
) -> tuple[np.ndarray, float]:
    """Best feasible beams w (K, L) found and their objective (rad^2). ``starts``: extra start beams (K, L)."""
    if np.any(csi.interference_budget() < 0):
        return np.zeros((csi.n_uavs, csi.n_antennas), dtype=complex), crb_objective(
            csi, np.zeros((csi.n_uavs, csi.n_antennas), dtype=complex), kind
        )
    bases = _nullspace_bases(csi)
    k, t = csi.n_uavs, csi.n_targets
    dims = [b.shape[1] for b in bases]
    cuts = np.cumsum([0, *dims])
    n_c = int(cuts[-1])
    e = [csi.alpha_us[i][:, None] * (np.conj(csi.a_target[i]) @ bases[i]) for i in range(k)]  # (T, d_k)
    h = [csi.h_uc[i] @ bases[i] for i in range(k)]  # (C, d_k)
    budget = np.clip(csi.interference_budget(), 1e-300, None)
    gram, phi = csi.sensing.echo_model
    noise = csi.sensing.noise
    zero = np.zeros((k, csi.n_antennas), dtype=complex)
    scale = crb_objective(csi, zero, kind)
    epi = kind == "max"
    weights = np.full(t, 1.0 / t) if kind == "mean" else np.ones(t)

    def unpack(x: np.ndarray) -> list[np.ndarray]:
        y = x[:n_c] + 1j * x[n_c : 2 * n_c]
        return [y[cuts[i] : cuts[i + 1]] for i in range(k)]

    def pack(ys: list[np.ndarray]) -> np.ndarray:
        y = np.concatenate(ys)
        return np.concatenate([y.real, y.imag])

    def crb_grad(x: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        ys = unpack(x)
        c = np.stack([e[i] @ ys[i] for i in range(k)])  # (K, T)
        z = uav_echo_covariance(c, np.ones_like(c))
        crb, g = crb_and_gradient_reduced(gram, phi, z, noise)  # (T,), (T, T, T)
        # d CRB_t = sum_k 2 Re((E_k^H G_t c_k)^H dy_k): gradient in [Re y, Im y] = 2 [Re, Im] of E_k^H G_t c_k
        per_t = [pack([2.0 * (np.conj(e[i]).T @ (g[j] @ c[i])) for i in range(k)]) for j in range(t)]
        return crb / scale, [gt / scale for gt in per_t]

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        if epi:
            grad = np.zeros_like(x)
            grad[-1] = 1.0
            return float(x[-1]), grad
        crb, per_t = crb_grad(x)
        return float(weights @ crb), sum(w * g for w, g in zip(weights, per_t, strict=True))

    def cons(x: np.ndarray) -> np.ndarray:
        ys = unpack(x)
        power = [1.0 - float(np.vdot(y, y).real) / csi.p_max[i] for i, y in enumerate(ys)]
        interf = sum(np.abs(h[i] @ ys[i]) ** 2 for i in range(k)) / budget
        out = [np.array(power), 1.0 - interf]
        if epi:
            crb, _ = crb_grad(x)
            out.append(x[-1] - crb)
        return np.concatenate(out)

    def cons_jac(x: np.ndarray) -> np.ndarray:
        ys = unpack(x)
        rows = []
        for i, y in enumerate(ys):
            g = [np.zeros(dims[i2], complex) for i2 in range(k)]
            g[i] = -2.0 * y / csi.p_max[i]
            rows.append(pack(g))
        for c in range(len(budget)):
            rows.append(pack([-2.0 * np.conj(h[i][c]) * (h[i][c] @ ys[i]) / budget[c] for i in range(k)]))
        jac = np.array(rows)
        if epi:
            jac = np.pad(jac, ((0, 0), (0, 1)))
            _, per_t = crb_grad(x)
            jac = np.vstack([jac, np.column_stack([-np.array(per_t), np.ones(t)])])
        return jac

    rng = np.random.default_rng(seed)
    inits = [np.asarray(s, dtype=complex) for s in (starts or [])]
    for _ in range(restarts):
        w = rng.standard_normal((k, csi.n_antennas)) + 1j * rng.standard_normal((k, csi.n_antennas))
        w *= np.sqrt(csi.p_max * rng.uniform(0.05, 1.0, k))[:, None] / np.linalg.norm(w, axis=-1, keepdims=True)
        inits.append(w)
    best_w, best_v = zero, scale
    for w0 in inits:
        w0 = _feasible(csi, w0)
        x0 = pack([np.conj(bases[i]).T @ w0[i] for i in range(k)])
        if epi:
            crb0, _ = crb_grad(x0)
            x0 = np.append(x0, float(np.max(crb0)))
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                res = minimize(
                    fun, x0, jac=True, method="SLSQP", options={"ftol": 1e-14, "maxiter": maxiter},
                    constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                )  # fmt: skip
            except (ValueError, np.linalg.LinAlgError):  # SLSQP wandered to non-finite points: skip this start
                continue
        if not np.all(np.isfinite(res.x)):
            continue
        ys = unpack(res.x)
        w = _feasible(csi, np.stack([bases[i] @ ys[i] for i in range(k)]))
        v = crb_objective(csi, w, kind)
        if v < best_v:
            best_w, best_v = w, v
    return best_w, best_v

