"""Stage artifacts written as the stages' ``train`` record them, for tests of what reads them."""

from __future__ import annotations

from pathlib import Path

import torch

from iamappo.common.artifact import WEIGHTS, state_bytes, write_artifact
from iamappo.common.networks import GaussianActor
from iamappo.env.config import FMAConfig
from iamappo.evaluation.methods import Artifacts
from iamappo.hierarchy.rules import DivisionPolicy
from iamappo.stages.distill import DistillConfig
from iamappo.stages.finetune import FinetuneConfig
from iamappo.stages.imitate import ImitateConfig


def record(
    path: Path, env: FMAConfig, stage: str, kind: str, module: torch.nn.Module, config, upstream
) -> dict:
    """``module`` written as the artifact of ``stage`` in ``path``; returns its identity."""
    return write_artifact(
        path,
        stage=stage,
        kind=kind,
        files={WEIGHTS: state_bytes(module)},
        config=config,
        upstream=upstream,
        env=env.to_dict(),
        network=module.spec(),
    ).identity()


def write_stages(
    root: Path, env: FMAConfig, actor: GaussianActor, pi_f: DivisionPolicy
) -> Artifacts:
    """``actor`` as the distilled student and as both fine-tuned policies, ``pi_f`` as imitated
    under it, in a reproduce run's layout under ``root``, each with its upstream identities."""
    student = record(
        root / "distill", env, "distill", "actor", actor, DistillConfig().to_dict(), {}
    )
    imitated = record(
        root / "imitate",
        env,
        "imitate",
        "division_policy",
        pi_f,
        ImitateConfig().to_dict(),
        {"distill": student},
    )
    hidden = tuple(actor.spec()["hidden_sizes"])
    for rule in ("ce", "il"):
        # as finetune.train records it: the trainer's hidden sizes are the student's
        config = FinetuneConfig(rule=rule).replace(mappo={"hidden_sizes": hidden})
        upstream = {"distill": student} | ({"imitate": imitated} if rule == "il" else {})
        path = root / f"finetune_{rule}"
        record(path, env, "finetune", "actor", actor, config.to_dict(), upstream)
    return Artifacts.in_run(root)
