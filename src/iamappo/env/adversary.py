"""Pluggable adversary (pursuer) policies.

A policy maps the agents' positions ``p [B, N, 2]`` and the adversary position ``p_e [B, 2]`` to
the point ``[B, 2]`` it heads for; the environment moves it there at ``adversary_speed`` without
overshooting. Register new ones with :func:`register_adversary` and select them by name in
``FMAConfig.adversary_policy``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

AdversaryPolicy = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

ADVERSARY_POLICIES: dict[str, AdversaryPolicy] = {}


def register_adversary(name: str, policy: AdversaryPolicy) -> None:
    """Make ``policy`` selectable as ``FMAConfig(adversary_policy=name)``."""
    if name in ADVERSARY_POLICIES:
        raise ValueError(f"adversary policy {name!r} is already registered")
    ADVERSARY_POLICIES[name] = policy


def chase_center(p: torch.Tensor, p_e: torch.Tensor) -> torch.Tensor:
    """The paper's pursuer: head for the centre of the whole swarm."""
    return p.mean(dim=-2)


def chase_nearest(p: torch.Tensor, p_e: torch.Tensor) -> torch.Tensor:
    """Head for the agent nearest to the adversary (ties: lowest index)."""
    nearest = torch.linalg.vector_norm(p - p_e.unsqueeze(-2), dim=-1).argmin(dim=-1)
    return p.gather(-2, nearest[..., None, None].expand(*nearest.shape, 1, 2)).squeeze(-2)


def stationary(p: torch.Tensor, p_e: torch.Tensor) -> torch.Tensor:
    """Stay put (an ablation: the task without pursuit)."""
    return p_e


register_adversary("chase_center", chase_center)
register_adversary("chase_nearest", chase_nearest)
register_adversary("stationary", stationary)
