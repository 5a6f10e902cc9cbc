"""Generalised advantage estimation with truncation bootstrapping."""

from __future__ import annotations

import torch


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    next_values: torch.Tensor,
    dones: torch.Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns ``[T, ...]`` (paper: A(t) = sum_l (gamma lambda)^l delta(t + l)).

    Args:
        rewards: ``[T, ...]`` R(t).
        values: ``[T, ...]`` V(s(t)).
        next_values: ``[T, ...]`` the value to bootstrap from after step t: V(s(t+1)) inside an
            episode, V(final state) where the episode was truncated at t, and 0 where it
            terminated at t.
        dones: ``[T, ...]`` bool, the episode ended at t (terminated or truncated): the
            advantage does not flow back across it.

    Returns:
        (advantages, returns = advantages + values).
    """
    delta = rewards + gamma * next_values - values
    carry = (~dones).to(rewards.dtype) * (gamma * gae_lambda)
    advantages = torch.empty_like(delta)
    last = torch.zeros_like(delta[0])
    for t in range(delta.shape[0] - 1, -1, -1):
        last = delta[t] + carry[t] * last
        advantages[t] = last
    return advantages, advantages + values
