"""The policies shipped in the package: a ``reproduce --preset paper`` run's final artifacts.

``src/iamappo/policies/`` holds, for the stages the six methods use (``distill``, ``imitate``,
``finetune_ce``, ``finetune_il`` and, where the run has them, ``select_ce`` and
``select_il``), each stage's
``artifact.json`` and ``weights.safetensors``, and the run's ``evaluate`` stage
(``metrics.json`` with its record). :func:`pretrained_artifacts`
points :mod:`iamappo.evaluation.methods` at them; :func:`export_policies` makes the directory
from a run.
"""

from __future__ import annotations

import shutil
from importlib import resources
from pathlib import Path

from iamappo.common.artifact import RECORD, read_artifact
from iamappo.common.errors import CheckpointError
from iamappo.evaluation.methods import Artifacts
from iamappo.stages.finetune import PICKS

STAGES = ("distill", "imitate", "finetune_ce", "finetune_il", "evaluate")
"""The shipped stage directories (and the picks where the run has them:
:data:`~iamappo.stages.finetune.PICKS`)."""


def policies_dir() -> Path:
    """The package's ``policies/`` directory."""
    return Path(str(resources.files("iamappo") / "policies"))


def pretrained_artifacts() -> Artifacts:
    """The shipped policies, for ``methods.build`` / ``evaluate_methods`` / ``render_method``."""
    root = policies_dir()
    missing = [stage for stage in STAGES if not (root / stage / RECORD).exists()]
    if missing:
        raise CheckpointError(
            f"{root} lacks the stages {missing}: this installation ships no pretrained policies; "
            "run `iamappo reproduce --preset paper` and use --run instead"
        )
    return Artifacts.in_run(root)


def export_policies(run_dir: str | Path, dest: str | Path | None = None) -> Path:
    """Copy a reproduce run's final artifacts (each record and the files it lists) into ``dest``.

    ``dest`` defaults to the package's ``policies/`` (in a source checkout: what gets committed).
    Only recorded files are copied, never checkpoints or logs; every file is checked against its
    record first. A ``select_ce`` or ``select_il`` that ``dest`` holds and the run has not is
    removed (it would stand for the run's AT or IA).
    """
    run, out = Path(run_dir), Path(dest) if dest is not None else policies_dir()
    picked = tuple(pick for pick in PICKS.values() if (run / pick / RECORD).is_file())
    for stage in (*STAGES, *picked):
        record = read_artifact(run / stage)
        target = out / stage
        target.mkdir(parents=True, exist_ok=True)
        for name in (*record.files, RECORD):
            shutil.copyfile(run / stage / name, target / name)
    for pick in set(PICKS.values()) - set(picked):
        shutil.rmtree(out / pick, ignore_errors=True)
    return out
