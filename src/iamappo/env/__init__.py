"""The FMA environment: config, batched tensor env, PettingZoo view, adversaries, heuristic."""

from iamappo.env.adversary import ADVERSARY_POLICIES, register_adversary
from iamappo.env.config import ConfigError, FMAConfig
from iamappo.env.core import Events, FMAState, Observation, RewardTerms, Tables
from iamappo.env.fma import FMAEnv, StepResult
from iamappo.env.heuristic import heuristic_action

__all__ = [
    "ADVERSARY_POLICIES",
    "ConfigError",
    "Events",
    "FMAConfig",
    "FMAEnv",
    "FMAState",
    "Observation",
    "RewardTerms",
    "StepResult",
    "Tables",
    "heuristic_action",
    "parallel_env",
    "register_adversary",
]


def parallel_env(*args, **kwargs):
    """A PettingZoo ``ParallelEnv`` of one FMA episode (see ``FMAParallelEnv``'s arguments)."""
    from iamappo.hierarchy.pettingzoo import FMAParallelEnv

    return FMAParallelEnv(*args, **kwargs)
