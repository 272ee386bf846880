"""marl-isac: UAV-assisted ISAC with multi-agent reinforcement learning."""

__version__ = "0.1.0"
