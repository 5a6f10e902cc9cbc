"""MAPPO with centralised training and decentralised execution (paper section III-A)."""

from iamappo.mappo.config import MAPPOConfig
from iamappo.mappo.gae import compute_gae

__all__ = ["MAPPOConfig", "compute_gae"]
