"""Bridges to other RL libraries. Each submodule imports its library only when imported itself (optional extras):
:mod:`marl_isac.integrations.benchmarl` needs ``pip install 'marl-isac[benchmarl]'``."""
