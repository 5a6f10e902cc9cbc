"""Where training episodes begin: a pool of recorded states that a share of episodes start from.

A teacher trained with every agent pinned to its formation from the task's initial states never
sees the states it is handed under a division rule: an F4 teacher, the octagon the rule splits
with the pursuer 2.8 m away; an F8 teacher, two squares to re-unite. :func:`scripted_pool`
records the states the scripted controller visits under the central rule, and a
:class:`StatePool` starts a share of the training episodes from them (the rest from the task's
own initial states). Evaluation never uses a pool: every method is judged from the task's own
initial states.
"""

from __future__ import annotations

import dataclasses

import torch

from iamappo.env.config import FMAConfig
from iamappo.env.core import FMAState
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rollout import heuristic_policy, rollout
from iamappo.hierarchy.rules import make_rule

KINEMATIC = ("p", "v", "p_e", "v_e", "pattern")
"""The fields of :class:`~iamappo.env.core.FMAState` a pool records: positions, velocities and
patterns. A pooled start keeps the fresh state's clock (t = 0) and zero episode sums."""


@dataclasses.dataclass(frozen=True)
class StatePool:
    """M recorded states, and the share of episodes that start from one drawn uniformly.

    Called as a :data:`~iamappo.env.fma.Starts`: each of the B fresh task states is replaced,
    with probability ``share``, by a uniformly drawn pool state (both draws from the env's
    generator). ``share = 0`` returns the fresh states untouched and draws nothing, so the env
    plays exactly the task's own episodes.
    """

    states: dict[str, torch.Tensor]  # the KINEMATIC fields, each [M, ...]
    share: float

    def __post_init__(self) -> None:
        if not 0.0 <= self.share <= 1.0:
            raise ValueError(f"share={self.share}: must be in [0, 1]")
        if set(self.states) != set(KINEMATIC):
            raise ValueError(f"states has {sorted(self.states)}: expected {sorted(KINEMATIC)}")

    def __len__(self) -> int:
        return self.states["p"].shape[0]

    def __call__(self, fresh: FMAState, generator: torch.Generator) -> FMAState:
        if self.share == 0.0:
            return fresh
        b, dev = fresh.p.shape[0], fresh.p.device
        pooled = torch.rand(b, generator=generator, device=dev) < self.share
        index = torch.randint(len(self), (b,), generator=generator, device=dev)
        moved = {}
        for name in KINEMATIC:
            x, drawn = getattr(fresh, name), self.states[name].to(dev)[index]
            moved[name] = torch.where(pooled.view(b, *[1] * (x.dim() - 1)), drawn, x)
        return dataclasses.replace(fresh, **moved)


def scripted_pool(
    config: FMAConfig, episodes: int, seed: int, share: float, device: str = "cpu"
) -> StatePool:
    """The states after every step of ``episodes`` episodes (seed ``seed``) of the scripted
    controller under the central rule: ``episodes x T`` states, split and whole, each a start
    with probability ``share``."""
    env = FMAEnv(config, num_envs=episodes, device=device, seed=seed)
    episode = rollout(env, heuristic_policy, make_rule("ce"), seed=seed, record=True)
    after = episode.states[1:]
    states = {name: torch.cat([getattr(s, name) for s in after]) for name in KINEMATIC}
    return StatePool(states=states, share=share)
