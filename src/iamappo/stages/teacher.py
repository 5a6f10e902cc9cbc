"""Stage 1: one MAPPO teacher per formation, trained with every agent pinned to it."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from iamappo.common.artifact import POLICY_FILE as POLICY_FILE
from iamappo.common.artifact import POLICY_META as POLICY_META
from iamappo.common.artifact import actor_spec, load_actor, save_actor
from iamappo.common.checkpoint import CheckpointError
from iamappo.common.networks import GaussianActor
from iamappo.env.config import ConfigError, FMAConfig
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rollout import Episode, Policy, heuristic_policy, random_policy, rollout
from iamappo.hierarchy.rules import DivisionRule, fixed_rule
from iamappo.mappo.config import MAPPOConfig
from iamappo.mappo.trainer import REWARDS, Task, train

STAGE = "teacher"


@dataclasses.dataclass(frozen=True)
class TeacherConfig:
    """A teacher run: its formation, the task and the trainer's hyperparameters."""

    formation: int = 8
    """Formation size c every agent holds (a size in ``env.formations``)."""
    reward: str = "R"
    """What the teacher maximises: the paper's ``R``, or one term alone (``R_f``, ``R_a``,
    ``R_e``) to check that each part of the task is learnable by itself."""
    env: FMAConfig = dataclasses.field(default_factory=FMAConfig)
    mappo: MAPPOConfig = dataclasses.field(default_factory=MAPPOConfig)

    def __post_init__(self) -> None:
        if self.reward not in REWARDS:
            raise ConfigError(
                f"TeacherConfig.reward={self.reward!r}: must be one of {sorted(REWARDS)}"
            )
        if self.formation not in self.env.formations:
            raise ConfigError(
                f"TeacherConfig.formation={self.formation}: must be one of "
                f"env.formations={self.env.formations}"
            )

    def to_dict(self) -> dict[str, Any]:
        return {
            "formation": self.formation,
            "reward": self.reward,
            "env": self.env.to_dict(),
            "mappo": self.mappo.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TeacherConfig:
        unknown = sorted(set(data) - {"formation", "reward", "env", "mappo"})
        if unknown:
            raise ConfigError(
                f"unknown TeacherConfig field(s) {unknown}; valid: formation, reward, env, mappo"
            )
        return cls(
            formation=int(data.get("formation", 8)),
            reward=str(data.get("reward", "R")),
            env=FMAConfig.from_dict(data.get("env", {})),
            mappo=MAPPOConfig.from_dict(data.get("mappo", {})),
        )


def train_teacher(
    config: TeacherConfig, out_dir: str | Path, resume: bool = False, progress: bool = True
) -> Path:
    """Train teacher pi^c and write ``out_dir/policy.safetensors`` + ``policy.json``.

    ``out_dir`` also holds ``checkpoints/``, ``metrics.csv`` and ``tensorboard/``.
    """
    out = Path(out_dir)
    meta = {"stage": STAGE, **config.to_dict()}
    learner = train(
        config.env,
        config.mappo,
        Task(division=fixed_rule(config.formation), reward=REWARDS[config.reward]),
        out,
        run_meta=meta,
        resume=resume,
        progress=progress,
    )
    save_policy(out, learner.actor, meta)
    return out


def save_policy(out_dir: str | Path, actor: GaussianActor, meta: dict[str, Any]) -> None:
    """The stage's artifact, ``policy.safetensors`` + ``policy.json`` (:mod:`iamappo.common.artifact`).

    ``meta`` is ``{"stage": "teacher", **TeacherConfig.to_dict()}``.
    """
    save_actor(out_dir, actor, meta)


def load_policy(run_dir: str | Path, device: str = "cpu") -> tuple[GaussianActor, dict[str, Any]]:
    """(actor, its description ``{"stage", **TeacherConfig.to_dict()}``); never executes code.

    Raises CheckpointError as :func:`iamappo.common.artifact.load_actor`, and if the network
    contradicts the recorded TeacherConfig (observation size or hidden sizes).
    """
    actor, meta = load_actor(run_dir, stage=STAGE, device=device)
    config = TeacherConfig.from_dict({k: v for k, v in meta.items() if k != "stage"})
    spec = actor_spec(actor)
    expected = {"obs_dim": config.env.team_obs_dim, "hidden_sizes": list(config.mappo.hidden_sizes)}
    if {k: spec[k] for k in expected} != expected:
        raise CheckpointError(
            f"{Path(run_dir) / POLICY_META} contradicts itself: its TeacherConfig implies the "
            f"network {expected}, its network is {spec}; train the stage again"
        )
    return actor, meta


def actor_policy(actor: GaussianActor) -> Policy:
    """The deterministic (mean) action of ``actor`` on h'_i under the chosen pattern."""

    def policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return actor(env.observe_team(pattern)[0])

    return policy


def summarise(episode: Episode) -> dict[str, float]:
    """Per-episode means with 95 % CI half-widths of R, plus the teacher's bars.

    ``formation_ok`` is the fraction of steps with R_f = 0, i.e. every group's Hausdorff error
    within phi_f.
    """
    returns = episode.returns
    e = returns.shape[0]
    out = {name: float(returns[:, k].mean()) for k, name in enumerate(Episode.REWARD_NAMES)}
    out["R_ci95"] = float(1.96 * returns[:, 0].std() / math.sqrt(e)) if e > 1 else math.nan
    events = episode.event_totals.float()
    out |= {name: float(events[:, k].mean()) for k, name in enumerate(Episode.EVENT_NAMES)}
    out["formation_ok"] = float((episode.reward[..., 1] == 0).float().mean())
    out["episodes"] = e
    return out


def evaluate(
    env_config: FMAConfig, policy: Policy, division: DivisionRule, episodes: int, seed: int
) -> dict[str, float]:
    """Run ``episodes`` seeded episodes in one batch and summarise them."""
    env = FMAEnv(env_config, num_envs=episodes, seed=seed)
    return summarise(rollout(env, policy, division, seed=seed))


def evaluate_teacher(run_dir: str | Path, episodes: int = 600, seed: int = 12345) -> dict:
    """The teacher, the scripted controller and random actions on the same seeded episodes."""
    actor, meta = load_policy(run_dir)
    config = TeacherConfig.from_dict({k: v for k, v in meta.items() if k != "stage"})
    rule = fixed_rule(config.formation)
    return {
        "teacher": evaluate(config.env, actor_policy(actor), rule, episodes, seed),
        "scripted": evaluate(config.env, heuristic_policy, rule, episodes, seed),
        "random": evaluate(config.env, random_policy, rule, episodes, seed),
    }
