"""IA-MAPPO: hierarchical multi-agent RL for formation, monitoring and pursuit avoidance."""

__version__ = "0.1.0"
