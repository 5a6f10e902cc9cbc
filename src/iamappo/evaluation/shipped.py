"""The policies shipped in the package: a ``reproduce --preset paper`` run's final artifacts.

``src/iamappo/policies/`` holds, for the stages the six methods use (``student``, ``division``,
``at_ce``, ``at_il``), each artifact's weights (safetensors) and JSON, each stage's
``stage.json`` (its configuration and upstream identities), and the run's
``evaluation/metrics.json``. :func:`pretrained_artifacts` points :mod:`iamappo.evaluation.methods` at them;
:func:`export_policies` makes the directory from a run.
"""

from __future__ import annotations

import shutil
from importlib import resources
from pathlib import Path

from iamappo.common.checkpoint import CheckpointError
from iamappo.evaluation.methods import Artifacts

STAGES = {
    "student": ("policy.safetensors", "policy.json"),
    "division": ("division.safetensors", "division.json"),
    "at_ce": ("policy.safetensors", "policy.json"),
    "at_il": ("policy.safetensors", "policy.json"),
}
"""Each shipped stage and its artifact files."""


def policies_dir() -> Path:
    """The package's ``policies/`` directory."""
    return Path(str(resources.files("iamappo") / "policies"))


def pretrained_artifacts() -> Artifacts:
    """The shipped policies, for ``methods.build`` / ``evaluate_methods`` / ``render_method``."""
    root = policies_dir()
    missing = [
        f"{stage}/{name}"
        for stage, files in STAGES.items()
        for name in files
        if not (root / stage / name).exists()
    ]
    if missing:
        raise CheckpointError(
            f"{root} lacks {missing}: this installation ships no pretrained policies; "
            "run `iamappo reproduce --preset paper` and use --run instead"
        )
    return Artifacts.in_run(root)


def export_policies(run_dir: str | Path, dest: str | Path | None = None) -> Path:
    """Copy a reproduce run's final artifacts (and their records) into ``dest``.

    ``dest`` defaults to the package's ``policies/`` (in a source checkout: what gets committed).
    Only weights and JSON are copied, never checkpoints or logs.
    """
    run, out = Path(run_dir), Path(dest) if dest is not None else policies_dir()
    for stage, files in STAGES.items():
        target = out / stage
        target.mkdir(parents=True, exist_ok=True)
        for name in (*files, "stage.json"):
            source = run / stage / name
            if not source.exists():
                raise CheckpointError(f"{source} is missing: finish the run first")
            shutil.copyfile(source, target / name)
    (out / "evaluation").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run / "evaluation" / "metrics.json", out / "evaluation" / "metrics.json")
    return out
