"""IA-MAPPO: hierarchical multi-agent RL for formation, monitoring and pursuit avoidance."""

__version__ = "0.2.0"
