"""The FMA environment: config, batched tensor env, adversaries, heuristic, drawing.

Reward terms, events and observation slices have names in :mod:`iamappo.env.core` (``TERMS``,
``EVENTS``, ``OWN_P`` ...). The PettingZoo view of one episode under a division rule is
``iamappo.hierarchy.parallel_env``.
"""

from iamappo.common.errors import ConfigError
from iamappo.env.adversary import ADVERSARY_POLICIES, register_adversary
from iamappo.env.config import TASKS, FMAConfig, task_overrides
from iamappo.env.core import EVENTS, TERMS, Events, FMAState, Observation, RewardTerms, Tables
from iamappo.env.fma import FMAEnv, StepResult
from iamappo.env.heuristic import heuristic_action

__all__ = [
    "ADVERSARY_POLICIES",
    "EVENTS",
    "TASKS",
    "TERMS",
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
    "register_adversary",
    "task_overrides",
]
