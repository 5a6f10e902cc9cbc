"""Run whole episodes of B parallel FMA envs under a division rule and a low-level policy."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping

import torch

from iamappo.common.networks import GaussianActor
from iamappo.common.stats import mean_ci95
from iamappo.env.config import FMAConfig
from iamappo.env.core import EVENTS, GROUP_FIGURES, TERMS, FMAState, held_groups
from iamappo.env.fma import FMAEnv
from iamappo.env.heuristic import heuristic_action
from iamappo.hierarchy import comm
from iamappo.hierarchy.rules import DivisionRule, make_rule

Policy = Callable[[FMAEnv, torch.Tensor], torch.Tensor]
"""``policy(env, pattern [B, N]) -> action [B, N, 2]`` for the env's current state."""


@dataclasses.dataclass
class Episode:
    """Per-step records of one episode of B envs (T steps)."""

    reward: torch.Tensor  # [T, B, len(REWARD_NAMES)] R, then the TERMS (R_f, R_a, R_e, R_at)
    events: torch.Tensor  # [T, B, len(EVENTS)] the EVENTS (collisions, disconnections, ...)
    pattern: torch.Tensor  # [T, B, N] pattern each agent held in step t
    neighbour_count: torch.Tensor  # [T, B, N] |xi_i(t)| after step t
    bits: torch.Tensor  # [T, B, 2] float64 up-link, down-link bits of the division in step t
    groups: torch.Tensor  # [T, B, len(GROUP_NAMES)] the held groups after step t (held_groups)
    states: list[FMAState]  # T+1 states (initial, then after each step) if recorded, else []
    neighbours: list[torch.Tensor]  # T+1 neighbour matrices [B, N, N] if recorded, else []

    REWARD_NAMES = ("R", *TERMS)
    """The order of ``reward``'s last axis: R(t), then :data:`~iamappo.env.core.TERMS`."""
    EVENT_NAMES = EVENTS
    """The order of ``events``' last axis: :data:`~iamappo.env.core.EVENTS`."""
    GROUP_NAMES = GROUP_FIGURES
    """The order of ``groups``' last axis: :data:`~iamappo.env.core.GROUP_FIGURES` (how many
    groups are held, their summed spread, how many are collapsed)."""

    @property
    def returns(self) -> torch.Tensor:
        """``[B, len(REWARD_NAMES)]`` per-episode sums of R and its terms."""
        return self.reward.sum(0)

    @property
    def event_totals(self) -> torch.Tensor:
        """``[B, len(EVENT_NAMES)]`` per-episode event counts."""
        return self.events.sum(0)

    def groups_of(self, name: str) -> torch.Tensor:
        """``[T, B]`` per-step values of ``name``, one of :attr:`GROUP_NAMES`."""
        return self.groups[..., _position(self.GROUP_NAMES, name, "group figure")]

    def reward_of(self, name: str) -> torch.Tensor:
        """``[T, B]`` per-step values of ``name``, one of :attr:`REWARD_NAMES`."""
        return self.reward[..., _position(self.REWARD_NAMES, name, "reward")]

    def return_of(self, name: str) -> torch.Tensor:
        """``[B]`` per-episode sums of ``name``, one of :attr:`REWARD_NAMES`."""
        return self.returns[:, _position(self.REWARD_NAMES, name, "reward")]

    @property
    def communication(self) -> comm.Bits:
        """Per-episode bits ``[B]`` (up, down) of the division rule, summed over the T steps."""
        up, down = self.bits.sum(0).unbind(-1)
        return comm.Bits(up=up, down=down)


def _position(names: tuple[str, ...], name: str, what: str) -> int:
    if name not in names:
        raise ValueError(f"{what} {name!r}: expected one of {names}")
    return names.index(name)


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
    rewards, events, patterns, counts, bits, groups = [], [], [], [], [], []
    states, neighbours = ([env.state], [env.obs.neighbours]) if record else ([], [])
    for _ in range(env.config.episode_length):
        pattern = rule(env)
        cost = rule.cost(env)
        bits.append(torch.stack([cost.up, cost.down], -1))
        result = env.step(policy(env, pattern), pattern)
        r = result.reward
        rewards.append(torch.stack([r.total, *(r.term(name) for name in TERMS)], -1))
        events.append(result.events.stacked())
        patterns.append(pattern)
        counts.append(result.neighbour_count)
        groups.append(held_groups(env.config, env.tables, result.final_state.p, pattern))
        if record:
            states.append(result.final_state)
            neighbours.append(result.final_obs.neighbours)
    return Episode(
        reward=torch.stack(rewards),
        events=torch.stack(events),
        pattern=torch.stack(patterns),
        neighbour_count=torch.stack(counts),
        bits=torch.stack(bits),
        groups=torch.stack(groups),
        states=states,
        neighbours=neighbours,
    )


ACTIONS = ("mean", "sampled")
"""How a learned pi_s acts in evaluation: its deterministic mean action, or a sample from its
Gaussian (noise from the env's generator, so episodes stay reproducible)."""


def actor_policy(actor: GaussianActor, actions: str = "mean") -> Policy:
    """``actor`` on h'_i under the chosen pattern: its mean action, or (``actions="sampled"``)
    a sample of pi(a | h'_i) drawn with the env's generator."""
    if actions not in ACTIONS:
        raise ValueError(f"actions={actions!r}: expected one of {ACTIONS}")

    def policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            h = env.observe_team(pattern)[0]
            return actor(h) if actions == "mean" else actor.sample(h, env.generator)[0]

    return policy


def actions_by_pattern(
    actors: Mapping[int, GaussianActor], h: torch.Tensor, pattern: torch.Tensor
) -> torch.Tensor:
    """``[B, N, 2]``: each agent's mean action by the actor of the pattern it holds,
    ``actors[c_i](h'_i)`` for ``h [B, N, obs_dim]`` (h'_i under ``pattern [B, N]``); zero for an
    agent whose pattern has no actor."""
    action = torch.zeros((*h.shape[:-1], 2), device=h.device)
    with torch.no_grad():
        for c, actor in actors.items():
            action = torch.where((pattern == c).unsqueeze(-1), actor(h), action)
    return action


def summarise(episode: Episode) -> dict[str, float]:
    """Per-episode means of R and its terms, R's 95 % CI half-width, the events, and
    ``formation_ok``: the fraction of steps with R_f = 0 (every group within phi_f)."""
    returns = episode.returns
    out = {name: float(returns[:, k].mean()) for k, name in enumerate(Episode.REWARD_NAMES)}
    e = returns.shape[0]
    out["R_ci95"] = mean_ci95(episode.return_of("R"))[1] if e > 1 else math.nan
    events = episode.event_totals.float()
    out |= {name: float(events[:, k].mean()) for k, name in enumerate(Episode.EVENT_NAMES)}
    out["formation_ok"] = float((episode.reward_of("R_f") == 0).float().mean())
    out["episodes"] = e
    return out


def evaluate_policy(
    env_config: FMAConfig,
    policy: Policy,
    division: DivisionRule | Callable[[FMAEnv], torch.Tensor],
    episodes: int,
    seed: int,
    device: str = "cpu",
) -> dict[str, float]:
    """Run ``episodes`` seeded episodes in one batch and :func:`summarise` them."""
    env = FMAEnv(env_config, num_envs=episodes, device=device, seed=seed)
    return summarise(rollout(env, policy, division, seed=seed))


SELECT_SEED = 777_000
"""Selection episodes (:func:`selection_score`, the ``select_every`` of the teacher and
finetune stages) use seed ``SELECT_SEED + mappo.seed``: neither a training env's seed nor an
evaluation's (``12345 + seed``)."""

RESCORE_SEED = SELECT_SEED + 500_000
"""The finetune stage's second look at its best candidates (``rescore_top``) uses seed
``RESCORE_SEED + mappo.seed``: other episodes than the selection's, a training's or an
evaluation's."""


def selection_score(
    env_config: FMAConfig,
    rule: DivisionRule | Callable[[FMAEnv], torch.Tensor],
    episodes: int,
    seed: int,
    device: str = "cpu",
    partners: Mapping[int, GaussianActor] | None = None,
    formation: int | None = None,
) -> Callable[[GaussianActor], float]:
    """``score(actor)``: the mean R(t) per episode of ``actor``'s mean actions under ``rule``
    on ``episodes`` episodes of seed ``seed``, the same episodes at every call. With
    ``partners`` (mean-acting actors by formation size), ``actor`` plays only the agent-steps
    in pattern ``formation`` and the partners play the rest, as a teacher trained beside them
    does. It draws on no RNG but its own env's."""
    if partners and formation is None:
        raise ValueError("partners play the other formations: pass the actor's formation")

    def score(actor: GaussianActor) -> float:
        if partners:
            actors = {**partners, formation: actor}

            def policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
                return actions_by_pattern(actors, env.observe_team(pattern)[0], pattern)
        else:
            policy = actor_policy(actor, "mean")
        return evaluate_policy(env_config, policy, rule, episodes, seed, device)["R"]

    return score


def heuristic_policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
    """The scripted controller of :mod:`iamappo.env.heuristic` as a :data:`Policy`."""
    return heuristic_action(env.config, env.tables, env.state, pattern)


def random_policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
    """Uniform random accelerations in [-1, 1], from the env's generator."""
    shape = (*pattern.shape, 2)
    return torch.rand(shape, generator=env.generator, device=env.device) * 2 - 1
