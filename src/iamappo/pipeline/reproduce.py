"""``iamappo reproduce``: every stage of the paper, cached and resumable, then the report.

Stages, each in its own directory under the run root::

    teacher8  teacher4  ->  distill  ->  imitate  ->  finetune_ce  finetune_il  ->  evaluate
    ->  report

A stage is cached by its record (``artifact.json``, :mod:`iamappo.common.artifact`): it is
trusted when the record reads back with every file's sha256 intact, its ``config`` is the one
this run asks for, and its ``upstream`` identities are those of the artifacts upstream now. A
second run therefore skips every stage; a changed parameter re-runs that stage and, through the
identities, everything downstream of it. A stage that was interrupted (a directory without a
record) resumes from its last checkpoint; one started under another configuration starts again.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from tqdm import tqdm

from iamappo.common.artifact import has_artifact, read_artifact
from iamappo.common.errors import CheckpointError, ConfigMismatchError
from iamappo.evaluation.evaluate import evaluate_methods, evaluation_config, write
from iamappo.evaluation.methods import Artifacts
from iamappo.evaluation.report import report_config, write_report
from iamappo.pipeline.presets import STAGES, Preset, preset
from iamappo.stages import distill, finetune, imitate, teacher

log = logging.getLogger(__name__)


class Pipeline:
    """Runs the stages of one preset under ``root``, each cached by its record."""

    def __init__(
        self, root: str | Path, preset: Preset, progress: bool = True, device: str = "cpu"
    ) -> None:
        self.root = Path(root)
        self.preset = preset.with_device(device)
        self.progress = progress
        self.device = device
        self.ran: list[str] = []  # stages that ran (not cached) in this call
        self.root.mkdir(parents=True, exist_ok=True)

    def stage(
        self,
        name: str,
        config: Mapping[str, Any],
        upstream: list[str],
        run: Callable[[Path, bool], Any],
    ) -> Path:
        """Run stage ``name`` into ``root/name`` unless its record is current; return the dir.

        ``run(out_dir, resume)`` does the work and writes the record. ``upstream`` names the
        stage directories it reads.
        """
        out = self.root / name
        ids = {u: read_artifact(self.root / u).identity() for u in upstream}
        if has_artifact(out):
            reason = self._stale(out, dict(config), ids)
            if reason is None:
                return out
            log.info("%s: %s, running it again", name, reason)
            shutil.rmtree(out)
        if out.exists():  # interrupted: resume, unless it was started under another config
            try:
                run(out, True)
            except ConfigMismatchError as err:
                log.info("%s: started under another configuration (%s), starting again", name, err)
                shutil.rmtree(out)
                run(out, False)
        else:
            run(out, False)
        self.ran.append(name)
        return out

    @staticmethod
    def _stale(out: Path, config: dict[str, Any], ids: dict[str, Any]) -> str | None:
        """Why the record in ``out`` cannot be trusted for this run, or None."""
        try:
            record = read_artifact(out)
        except CheckpointError as err:
            return f"its record does not read back ({err})"
        if record.config != config:
            return "its configuration changed"
        if record.upstream != ids:
            return "an upstream artifact changed"
        return None

    def run(self) -> dict[str, Path]:
        """Every stage in order (the report last); returns each stage's directory."""
        p = self.preset
        steps: dict[str, Callable[[], Path]] = {
            "teacher8": lambda: self._teacher("teacher8", p.teacher8),
            "teacher4": lambda: self._teacher("teacher4", p.teacher4),
            "distill": self._distill,
            "imitate": self._imitate,
            "finetune_ce": lambda: self._finetune("finetune_ce", p.finetune_ce),
            "finetune_il": lambda: self._finetune("finetune_il", p.finetune_il),
            "evaluate": self._evaluate,
            "report": self._report,
        }
        total = sum(p.seconds.get(name, 1.0) for name in STAGES)
        dirs: dict[str, Path] = {}
        with tqdm(
            total=total,
            disable=not self.progress,
            desc=f"reproduce {p.name}",
            unit="s",
            bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]",
            position=0,
        ) as bar:
            for name in STAGES:
                bar.set_description_str(f"reproduce {p.name}, stage {name}")
                dirs[name] = steps[name]()
                bar.update(p.seconds.get(name, 1.0))
        return dirs

    def _teacher(self, name: str, config: teacher.TeacherConfig) -> Path:
        return self.stage(
            name,
            config.to_dict(),
            [],
            lambda out, resume: teacher.train(config, out, resume, self.progress),
        )

    def _distill(self) -> Path:
        config = self.preset.distill
        teachers = [self.root / "teacher8", self.root / "teacher4"]
        return self.stage(
            "distill",
            config.to_dict(),
            ["teacher8", "teacher4"],
            lambda out, resume: distill.train(config, teachers, out, resume, self.progress),
        )

    def _imitate(self) -> Path:
        config = self.preset.imitate
        return self.stage(
            "imitate",
            config.to_dict(),
            ["distill"],
            lambda out, resume: imitate.train(
                config, self.root / "distill", out, resume, self.progress
            ),
        )

    def _finetune(self, name: str, config: finetune.FinetuneConfig) -> Path:
        under = self.root / "imitate" if config.rule == "il" else None
        return self.stage(
            name,
            config.to_dict(),
            ["distill"] + (["imitate"] if under is not None else []),
            lambda out, resume: finetune.train(
                config, self.root / "distill", out, under, resume, self.progress
            ),
        )

    def _evaluate(self) -> Path:
        p = self.preset
        artifacts = Artifacts.in_run(self.root)
        names = ["RAN", "CE", "AT", "LF", "IL", "IA"]

        def run(out: Path, resume: bool) -> None:
            result = evaluate_methods(
                artifacts, names, episodes=p.episodes, seed=p.eval_seed, device=self.device
            )
            write(result, out)

        config = evaluation_config(p.episodes, p.eval_seed, names)
        return self.stage("evaluate", config, list(artifacts.given()), run)

    def _report(self) -> Path:
        config = report_config(self.preset.name, self.preset.seed)
        return self.stage(
            "report",
            config,
            ["evaluate"],
            lambda out, _: write_report(self.root, out, config, self.device),
        )


def reproduce(
    root: str | Path,
    preset_name: str = "quick",
    seed: int = 0,
    progress: bool = True,
    device: str = "cpu",
) -> Path:
    """Run (or resume) every stage of preset ``preset_name`` under ``root``; returns
    ``root/report``."""
    chosen = preset(preset_name).with_seed(seed)
    return Pipeline(root, chosen, progress=progress, device=device).run()["report"]
