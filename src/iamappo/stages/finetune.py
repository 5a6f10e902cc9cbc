"""Stage 4: alternative training (AT), paper section III-D.

The distilled student pi_s is fine-tuned by MAPPO (the stage-1 trainer, not a second PPO) while a
frozen division rule picks every agent's pattern: the central rule pi_f* (CE, giving AT-MAPPO) or
the imitated pi_f (IL, giving IA-MAPPO). The reward adds R_at (eq. vf), which pulls the groups'
centres together, to the paper's R(t): R + w_at * R_at, or R_at alone.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from iamappo.common.artifact import POLICY_META, actor_spec, artifact_id, load_actor, save_actor
from iamappo.common.checkpoint import CheckpointError
from iamappo.common.networks import GaussianActor
from iamappo.env.config import ConfigError, FMAConfig
from iamappo.env.core import RewardTerms
from iamappo.hierarchy.rules import CentralRule, DivisionRule, LearnedRule
from iamappo.mappo.config import MAPPOConfig
from iamappo.mappo.trainer import RewardFn, Task, total_reward, train
from iamappo.stages.distill import load_student
from iamappo.stages.imitate import DIVISION_FILE, division_identity, load_division

STAGE = "finetune"
DIVISIONS = ("ce", "il")
AT_REWARDS = ("R+R_at", "R_at")


def _default_mappo() -> MAPPOConfig:
    # pi_s's input statistics stay as distilled, and the std is held small: see
    # docs/assumptions.md, "Alternative training"
    return MAPPOConfig(
        total_env_steps=500_000,
        update_obs_norm=False,
        learn_std=False,
        init_log_std=math.log(0.3),
    )


@dataclasses.dataclass(frozen=True)
class FinetuneConfig:
    """An AT run: which frozen division rule, which reward, and the trainer's hyperparameters.

    ``mappo.hidden_sizes`` is taken from the student (the actor is the student's network).
    """

    division: str = "ce"
    """``ce``: the central rule pi_f* (AT-MAPPO); ``il``: the imitated pi_f (IA-MAPPO)."""
    reward: str = "R+R_at"
    """``R+R_at``: R(t) + w_at R_at (SPEC's default); ``R_at``: the paper's literal AT reward."""
    w_at: float = 1.0
    """Weight of R_at in ``R+R_at``."""
    mappo: MAPPOConfig = dataclasses.field(default_factory=_default_mappo)

    def __post_init__(self) -> None:
        if self.division not in DIVISIONS:
            raise ConfigError(f"FinetuneConfig.division={self.division!r}: must be 'ce' or 'il'")
        if self.reward not in AT_REWARDS:
            raise ConfigError(
                f"FinetuneConfig.reward={self.reward!r}: must be one of {list(AT_REWARDS)}"
            )
        if not self.w_at >= 0:
            raise ConfigError(f"FinetuneConfig.w_at={self.w_at}: must be >= 0")

    def to_dict(self) -> dict[str, Any]:
        return {
            "division": self.division,
            "reward": self.reward,
            "w_at": self.w_at,
            "mappo": self.mappo.to_dict(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> FinetuneConfig:
        fields = ("division", "reward", "w_at", "mappo")
        unknown = sorted(set(data) - set(fields))
        if unknown:
            raise ConfigError(f"unknown FinetuneConfig field(s) {unknown}; valid: {list(fields)}")
        base = cls()
        return cls(
            division=str(data.get("division", base.division)),
            reward=str(data.get("reward", base.reward)),
            w_at=float(data.get("w_at", base.w_at)),
            # a partial mappo section overrides the fine-tuning defaults, not MAPPOConfig's
            mappo=MAPPOConfig.from_dict({**base.mappo.to_dict(), **data.get("mappo", {})}),
        )


def at_reward(reward: str, w_at: float = 1.0) -> RewardFn:
    """Each agent's share of the AT reward: R + w_at R_at, or R_at alone."""
    if reward == "R_at":
        return lambda terms: terms.agent[..., 3]

    def combined(terms: RewardTerms) -> torch.Tensor:
        return total_reward(terms) + w_at * terms.agent[..., 3]

    return combined


def frozen_division(
    division: str, student_dir: str | Path, division_dir: str | Path | None
) -> tuple[DivisionRule, dict[str, Any] | None]:
    """(rule, identity of pi_f or None): the central rule, or pi_f imitated under the student."""
    if division == "ce":
        return CentralRule(), None
    if division_dir is None:
        raise ConfigError("division='il' needs the imitation stage's directory (division_dir)")
    pi_f, meta = load_division(division_dir, expected_upstream=artifact_id(student_dir))
    for p in pi_f.parameters():
        p.requires_grad_(False)
    pi_f.eval()
    return LearnedRule(pi_f), {"path": str(Path(division_dir).resolve()), **division_identity(meta)}


def finetune(
    config: FinetuneConfig,
    student_dir: str | Path,
    out_dir: str | Path,
    division_dir: str | Path | None = None,
    resume: bool = False,
    progress: bool = True,
) -> Path:
    """Fine-tune pi_s under the frozen rule; write ``out_dir/policy.safetensors`` + json.

    ``out_dir`` also holds ``checkpoints/``, ``metrics.csv`` (``episode/R_at`` is the paper's
    Fig. 4b) and ``tensorboard/``. The critic starts from scratch; the actor from pi_s.
    """
    student, student_meta = load_student(student_dir)
    env_config = FMAConfig.from_dict(student_meta["env"])
    rule, division_id = frozen_division(config.division, student_dir, division_dir)
    hidden = tuple(actor_spec(student)["hidden_sizes"])
    config = dataclasses.replace(
        config, mappo=dataclasses.replace(config.mappo, hidden_sizes=hidden)
    )
    meta = {
        "stage": STAGE,
        "env": env_config.to_dict(),
        "finetune": config.to_dict(),
        "student": _without_path(artifact_id(student_dir)),
        "division_policy": None if division_id is None else _without_path(division_id),
    }
    learner = train(
        env_config,
        config.mappo,
        Task(division=rule, reward=at_reward(config.reward, config.w_at)),
        out_dir,
        run_meta=meta,
        resume=resume,
        progress=progress,
        init_actor=student.state_dict(),
    )
    save_actor(out_dir, learner.actor, meta)
    return Path(out_dir)


def _without_path(identity: Mapping[str, Any]) -> dict[str, Any]:
    """An artifact identity without its (informational, movable) path, for run comparison."""
    return {k: v for k, v in identity.items() if k != "path"}


def load_finetuned(
    run_dir: str | Path,
    student_dir: str | Path | None = None,
    division_dir: str | Path | None = None,
    device: str = "cpu",
    division: str | None = None,
) -> tuple[GaussianActor, dict[str, Any]]:
    """(fine-tuned pi_s, its description); refuses it if it was fine-tuned from another student,
    under another pi_f than the ones given, or under another rule than ``division``
    (``"ce"``/``"il"``)."""
    actor, meta = load_actor(run_dir, stage=STAGE, device=device)
    if division is not None and meta["finetune"]["division"] != division:
        raise CheckpointError(
            f"{Path(run_dir) / POLICY_META} was fine-tuned under division "
            f"{meta['finetune']['division']!r}, not {division!r}: pass the run fine-tuned under "
            f"{division!r}"
        )
    if student_dir is not None and meta["student"] != _without_path(artifact_id(student_dir)):
        raise CheckpointError(
            f"{Path(run_dir) / POLICY_META} was fine-tuned from student {meta['student']}, not "
            f"the one in {student_dir}: pass the recorded student, or fine-tune again"
        )
    if division_dir is not None:
        _, division_meta = load_division(division_dir)
        if meta["division_policy"] != division_identity(division_meta):
            raise CheckpointError(
                f"{Path(run_dir) / POLICY_META} was fine-tuned under pi_f "
                f"{meta['division_policy']}, not the one in {Path(division_dir) / DIVISION_FILE}:"
                " pass the recorded pi_f, or fine-tune again"
            )
    return actor, meta
