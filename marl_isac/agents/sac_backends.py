"""The SAC learner an ``[sac]`` table describes: its backend (``"kernel"``: :class:`~marl_isac.agents.sac.BatchedSAC`,
``"autograd"``: :class:`~marl_isac.agents.sac_autograd.AutogradSAC`) and its sharing (``"independent"``:
:class:`~marl_isac.agents.sac.PerAgentSAC`).

It sits above both backends: the autograd backend is built from the kernel's losses and base class
(:mod:`marl_isac.agents.sac`), so the one place that chooses between them imports both and neither imports it.
"""

from __future__ import annotations

import torch

from marl_isac.agents.sac import BatchedSAC, PerAgentSAC, SACConfig, _SACBase, resolve_device
from marl_isac.agents.sac_autograd import AutogradSAC

__all__ = ["make_sac"]


def make_sac(
    obs_dim: int, act_dim: int, n_runs: int, config: SACConfig | None = None, seed: int = 0, n_agents: int = 1,
    device: str | torch.device | None = None,
) -> _SACBase | PerAgentSAC:
    """The SAC learner a config describes for a group of ``n_agents`` agents over ``n_runs`` runs: the
    ``backend`` (:class:`BatchedSAC` or :class:`~marl_isac.agents.sac_autograd.AutogradSAC`), shared by the
    group, or, with ``sharing = "independent"``, a :class:`PerAgentSAC` over ``n_runs * n_agents`` members; on
    ``device`` (None: the config's ``device``, :func:`~marl_isac.agents.sac.resolve_device`), all R runs on it."""
    cfg = config if config is not None else SACConfig()
    if device is None:
        device = resolve_device(cfg.device)
    members = n_runs * n_agents if cfg.sharing == "independent" else n_runs
    if cfg.backend == "autograd":
        inner: _SACBase = AutogradSAC(obs_dim, act_dim, members, cfg, seed=seed, device=device)
    else:
        inner = BatchedSAC(obs_dim, act_dim, members, cfg, seed=seed, device=device)
    return PerAgentSAC(inner, n_agents) if cfg.sharing == "independent" else inner
