"""Run whole episodes of B parallel FMA envs under a division rule and a low-level policy."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from iamappo.env.core import FMAState
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy import comm
from iamappo.hierarchy.rules import DivisionRule, make_rule

Policy = Callable[[FMAEnv, torch.Tensor], torch.Tensor]
"""``policy(env, pattern [B, N]) -> action [B, N, 2]`` for the env's current state."""


@dataclasses.dataclass
class Episode:
    """Per-step records of one episode of B envs (T steps)."""

    reward: torch.Tensor  # [T, B, 5] R, R_f, R_a, R_e, R_at
    events: torch.Tensor  # [T, B, 4] collisions, disconnections, out_of_area, switches
    pattern: torch.Tensor  # [T, B, N] pattern each agent held in step t
    neighbour_count: torch.Tensor  # [T, B, N] |xi_i(t)| after step t
    bits: torch.Tensor  # [T, B, 2] float64 up-link, down-link bits of the division in step t
    states: list[FMAState]  # T+1 states (initial, then after each step) if recorded, else []
    neighbours: list[torch.Tensor]  # T+1 neighbour matrices [B, N, N] if recorded, else []

    REWARD_NAMES = ("R", "R_f", "R_a", "R_e", "R_at")
    EVENT_NAMES = ("collisions", "disconnections", "out_of_area", "switches")

    @property
    def returns(self) -> torch.Tensor:
        """``[B, 5]`` per-episode sums of R, R_f, R_a, R_e, R_at."""
        return self.reward.sum(0)

    @property
    def event_totals(self) -> torch.Tensor:
        """``[B, 4]`` per-episode event counts."""
        return self.events.sum(0)

    @property
    def communication(self) -> comm.Bits:
        """Per-episode bits ``[B]`` (up, down) of the division rule, summed over the T steps."""
        up, down = self.bits.sum(0).unbind(-1)
        return comm.Bits(up=up, down=down)


def rollout(
    env: FMAEnv,
    policy: Policy,
    division: DivisionRule | Callable[[FMAEnv], torch.Tensor],
    seed: int | None = None,
    record: bool = False,
) -> Episode:
    """Reset ``env`` (re-seeded if ``seed`` is given) and run one full episode in every env.

    Each step: ``pattern = division(env)`` and its cost ``division.cost(env)``, then
    ``action = policy(env, pattern)`` and step. A plain callable ``division`` is wrapped by
    :func:`~iamappo.hierarchy.rules.make_rule` (its bits are NaN). With ``record`` the states and
    neighbour sets are kept for rendering.
    """
    rule = make_rule(division)
    env.reset(seed)
    rewards, events, patterns, counts, bits = [], [], [], [], []
    states, neighbours = ([env.state], [env.obs.neighbours]) if record else ([], [])
    for _ in range(env.config.episode_length):
        pattern = rule(env)
        cost = rule.cost(env)
        bits.append(torch.stack([cost.up, cost.down], -1))
        result = env.step(policy(env, pattern), pattern)
        r = result.reward
        rewards.append(torch.stack([r.total, r.formation, r.area, r.evasion, r.alternative], -1))
        e = result.events
        events.append(torch.stack([e.collisions, e.disconnections, e.out_of_area, e.switches], -1))
        patterns.append(pattern)
        counts.append(result.neighbour_count)
        if record:
            states.append(result.final_state)
            neighbours.append(result.final_obs.neighbours)
    return Episode(
        reward=torch.stack(rewards),
        events=torch.stack(events),
        pattern=torch.stack(patterns),
        neighbour_count=torch.stack(counts),
        bits=torch.stack(bits),
        states=states,
        neighbours=neighbours,
    )


def heuristic_policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
    """The scripted controller of :mod:`iamappo.env.heuristic` as a :data:`Policy`."""
    from iamappo.env.heuristic import heuristic_action

    return heuristic_action(env.config, env.tables, env.state, pattern)


def random_policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
    """Uniform random accelerations in [-1, 1], from the env's generator."""
    shape = (*pattern.shape, 2)
    return torch.rand(shape, generator=env.generator, device=env.device) * 2 - 1
