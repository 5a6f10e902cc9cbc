"""Division control: the rules that give each agent its formation pattern c# every step.

A division rule is a callable ``rule(env) -> pattern [B, N]`` over an :class:`FMAEnv`'s current
state. This module holds the rules that need no learning: the paper's central rule pi_f*, a fixed
pattern, and random division (RAN).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch

from iamappo.env.core import FMAState, Tables

if TYPE_CHECKING:
    from iamappo.env.fma import FMAEnv

DivisionRule = Callable[["FMAEnv"], torch.Tensor]


def central_confidence(tables: Tables, state: FMAState) -> torch.Tensor:
    """One-hot instruction z_i ``[B, N, K]`` of the central rule, eq. (central control).

    z_i^c = 1 iff delta_min^c <= beta_i < delta_max^c, with beta_i the distance (m) from the
    centre of agent i's current group (under ``state.pattern``) to the adversary.
    """
    beta = torch.linalg.vector_norm(
        tables.group_centre(state.p, state.pattern) - state.p_e.unsqueeze(-2), dim=-1
    )
    beta = beta.unsqueeze(-1)
    return ((tables.interval_lo <= beta) & (beta < tables.interval_hi)).float()


def pattern_from_confidence(tables: Tables, confidence: torch.Tensor) -> torch.Tensor:
    """Formation size ``[B, N]`` of the highest confidence ``[B, N, K]`` (ties: first)."""
    return tables.formations[confidence.argmax(dim=-1)]


def central_rule(env: FMAEnv) -> torch.Tensor:
    """pi_f*: the central rule on the true state."""
    return pattern_from_confidence(env.tables, central_confidence(env.tables, env.state))


def fixed_rule(size: int) -> DivisionRule:
    """Every agent holds formation ``size`` every step."""

    def rule(env: FMAEnv) -> torch.Tensor:
        env.config.formation_index(size)  # raises a ConfigError naming C if size is not in it
        return torch.full_like(env.state.pattern, size)

    return rule


def random_rule(env: FMAEnv) -> torch.Tensor:
    """RAN: each agent draws its pattern uniformly from C every step (env's generator)."""
    k = torch.randint(
        env.config.num_formations,
        env.state.pattern.shape,
        generator=env.generator,
        device=env.device,
    )
    return env.tables.formations[k]


def make_rule(name: str | int | DivisionRule) -> DivisionRule:
    """A division rule by name: ``"central"``, ``"random"``, or a formation size (fixed)."""
    if callable(name):
        return name
    if name == "central":
        return central_rule
    if name == "random":
        return random_rule
    if isinstance(name, int) or (isinstance(name, str) and name.isdigit()):
        return fixed_rule(int(name))
    raise ValueError(
        f"division={name!r}: expected 'central', 'random', a formation size such as 8 or 4, "
        "or a callable env -> pattern [B, N]"
    )
