"""``iamappo reproduce``: every stage of the paper, cached and resumable, then the report.

Stages, each in its own directory under the run root::

    teacher8  teacher4  ->  student  ->  division  ->  at_ce  at_il  ->  evaluation  ->  report

A stage is cached by the sha256 of its configuration and of its upstream artifacts' identities
(``stage.json`` records it when the stage finishes). A second run skips every stage whose key is
unchanged; a changed parameter re-runs that stage and, through the identities, everything
downstream of it. A stage that was interrupted (a directory without ``stage.json``) resumes
from its last checkpoint; one whose configuration changed is started again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from tqdm import tqdm

from iamappo.common.artifact import artifact_id, write_atomic
from iamappo.common.checkpoint import ConfigMismatchError
from iamappo.env.config import ConfigError, FMAConfig
from iamappo.evaluation.evaluate import evaluate_methods, validate_metrics, write
from iamappo.evaluation.methods import Artifacts
from iamappo.evaluation.plots import CURVES, plot_curves, stage_of
from iamappo.evaluation.render import render_method
from iamappo.evaluation.report import (
    check_claims,
    claims_markdown,
    communication_markdown,
    methods_markdown,
    plot_events,
    plot_returns,
    r_at_trend,
)
from iamappo.mappo.config import MAPPOConfig
from iamappo.stages.distill import DistillConfig, load_student, train_student
from iamappo.stages.finetune import FinetuneConfig, finetune
from iamappo.stages.imitate import (
    DIVISION_META,
    ImitationConfig,
    division_identity,
    load_division,
    train_imitation,
)
from iamappo.stages.teacher import TeacherConfig, actor_policy, train_teacher

log = logging.getLogger(__name__)

STAGE_FILE = "stage.json"


@dataclasses.dataclass(frozen=True)
class Preset:
    """Every stage's configuration for one reproduction.

    ``seconds`` are rough per-stage wall times on 2 CPU cores, used only for the ETA.
    """

    name: str
    env: FMAConfig
    teacher8: MAPPOConfig
    teacher4: MAPPOConfig
    distill: DistillConfig
    imitation: ImitationConfig
    finetune: MAPPOConfig
    episodes: int
    seconds: dict[str, float]

    def with_seed(self, seed: int) -> Preset:
        """The preset with every stage seeded from ``seed`` (evaluation: ``EVAL_SEED + seed``)."""
        if seed < 0:
            raise ConfigError(f"seed={seed}: must be >= 0")
        return dataclasses.replace(
            self,
            teacher8=dataclasses.replace(self.teacher8, seed=seed),
            teacher4=dataclasses.replace(self.teacher4, seed=seed),
            distill=dataclasses.replace(self.distill, seed=seed),
            imitation=dataclasses.replace(self.imitation, seed=seed),
            finetune=dataclasses.replace(self.finetune, seed=seed),
        )


def _finetune_mappo(steps: int, **kw: Any) -> MAPPOConfig:
    return dataclasses.replace(FinetuneConfig().mappo, total_env_steps=steps, **kw)


_SMOKE_TEACHER = MAPPOConfig(
    total_env_steps=2_000, num_envs=16, rollout_steps=10, update_epochs=2, hidden_sizes=(16, 16)
)

PRESETS: dict[str, Preset] = {
    "paper": Preset(
        name="paper",
        env=FMAConfig(),
        teacher8=MAPPOConfig(total_env_steps=3_000_000),
        teacher4=MAPPOConfig(total_env_steps=1_000_000),
        distill=DistillConfig(),
        imitation=ImitationConfig(),
        finetune=_finetune_mappo(500_000),
        episodes=600,
        seconds={
            "teacher8": 420,
            "teacher4": 120,
            "student": 160,
            "division": 30,
            "at_ce": 70,
            "at_il": 70,
            "evaluation": 20,
            "report": 15,
        },
    ),
    "quick": Preset(
        name="quick",
        env=FMAConfig(),
        teacher8=MAPPOConfig(total_env_steps=1_000_000),
        teacher4=MAPPOConfig(total_env_steps=500_000),
        distill=DistillConfig(episodes_per_teacher=96, capacity=153_600, epochs=30),
        imitation=ImitationConfig(episodes=128, epochs=20),
        finetune=_finetune_mappo(200_000),
        episodes=600,
        seconds={
            "teacher8": 140,
            "teacher4": 60,
            "student": 30,
            "division": 15,
            "at_ce": 30,
            "at_il": 30,
            "evaluation": 20,
            "report": 15,
        },
    ),
    "smoke": Preset(
        name="smoke",
        env=FMAConfig(episode_length=20),
        teacher8=_SMOKE_TEACHER,
        teacher4=_SMOKE_TEACHER,
        distill=DistillConfig(
            episodes_per_teacher=4,
            holdout_episodes=2,
            num_envs=4,
            capacity=640,
            epochs=2,
            batch_size=256,
        ),
        imitation=ImitationConfig(
            episodes=8, heldout_episodes=4, epochs=2, batch_size=256, hidden_sizes=(16,)
        ),
        finetune=_finetune_mappo(800, num_envs=8, rollout_steps=10, update_epochs=2),
        episodes=16,
        seconds={
            "teacher8": 2,
            "teacher4": 2,
            "student": 2,
            "division": 1,
            "at_ce": 2,
            "at_il": 2,
            "evaluation": 2,
            "report": 8,
        },
    ),
}
"""``smoke`` checks the pipeline in seconds (numbers mean nothing); ``quick`` finishes in minutes
and shows what its budget allows; ``paper`` is the budget our reported results use."""


def stage_key(config: dict[str, Any], upstream: dict[str, Any]) -> str:
    """sha256 of a stage's configuration and its upstream artifacts' identities."""
    text = json.dumps({"config": config, "upstream": upstream}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _identity(run_dir: Path) -> dict[str, Any]:
    """What a downstream stage records of ``run_dir``'s output: its stage and a sha256."""
    if (run_dir / DIVISION_META).exists():
        return division_identity(load_division(run_dir)[1])
    metrics = run_dir / "metrics.json"
    if metrics.exists():
        return {"stage": "evaluation", "sha256": hashlib.sha256(metrics.read_bytes()).hexdigest()}
    return {k: v for k, v in artifact_id(run_dir).items() if k != "path"}


class Pipeline:
    """Runs the stages of one preset under ``root``, each cached by its key."""

    def __init__(self, root: str | Path, preset: Preset, progress: bool = True) -> None:
        self.root = Path(root)
        self.preset = preset
        self.progress = progress
        self.ran: list[str] = []  # stages that ran (not cached) in this call
        self.root.mkdir(parents=True, exist_ok=True)

    def stage(
        self,
        name: str,
        config: dict[str, Any],
        upstream: list[str],
        run: Callable[[Path, bool], Any],
    ) -> Path:
        """Run stage ``name`` into ``root/name`` unless its key is unchanged; return the dir.

        ``run(out_dir, resume)`` does the work. ``upstream`` names the stages it reads.
        """
        out = self.root / name
        ids = {u: _identity(self.root / u) for u in upstream}
        key = stage_key(config, ids)
        record = out / STAGE_FILE
        if record.exists():
            if json.loads(record.read_text()).get("key") == key:
                return out
            log.info("%s: configuration or upstream changed, running it again", name)
            shutil.rmtree(out)
        start = time.perf_counter()
        if out.exists():  # interrupted: resume, unless it was started under another config
            try:
                run(out, True)
            except ConfigMismatchError as err:
                log.info("%s: started under another configuration (%s), starting again", name, err)
                shutil.rmtree(out)
                run(out, False)
        else:
            run(out, False)
        document = {
            "stage": name,
            "key": key,
            "config": config,
            "upstream": ids,
            "seconds": time.perf_counter() - start,
        }
        write_atomic(record, (json.dumps(document, indent=2) + "\n").encode())
        self.ran.append(name)
        return out

    def run(self) -> dict[str, Path]:
        """Every stage in order (the report last); returns each stage's directory."""
        p = self.preset
        steps: list[tuple[str, Callable[[], Path]]] = [
            ("teacher8", lambda: self._teacher(8, p.teacher8)),
            ("teacher4", lambda: self._teacher(4, p.teacher4)),
            ("student", self._student),
            ("division", self._division),
            ("at_ce", lambda: self._finetune("ce")),
            ("at_il", lambda: self._finetune("il")),
            ("evaluation", self._evaluation),
            ("report", self._report),
        ]
        total = sum(p.seconds.get(name, 1.0) for name, _ in steps)
        dirs: dict[str, Path] = {}
        with tqdm(
            total=total,
            disable=not self.progress,
            desc=f"reproduce {p.name}",
            unit="s",
            bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]",
            position=0,
        ) as bar:
            for name, step in steps:
                bar.set_description_str(f"reproduce {p.name}, stage {name}")
                dirs[name] = step()
                bar.update(p.seconds.get(name, 1.0))
        return dirs

    def _teacher(self, formation: int, mappo: MAPPOConfig) -> Path:
        config = TeacherConfig(formation=formation, env=self.preset.env, mappo=mappo)
        return self.stage(
            f"teacher{formation}",
            config.to_dict(),
            [],
            lambda out, resume: train_teacher(config, out, resume, progress=self.progress),
        )

    def _student(self) -> Path:
        config = self.preset.distill
        teachers = [self.root / "teacher8", self.root / "teacher4"]
        return self.stage(
            "student",
            config.to_dict(),
            ["teacher8", "teacher4"],
            lambda out, resume: train_student(config, teachers, out, resume, self.progress),
        )

    def _division(self) -> Path:
        config = self.preset.imitation
        student_dir = self.root / "student"

        def run(out: Path, resume: bool) -> Path:
            student, meta = load_student(student_dir)
            env = FMAConfig.from_dict(meta["env"])
            upstream = artifact_id(student_dir)
            return train_imitation(
                config, env, actor_policy(student), out, upstream, resume, self.progress
            )

        return self.stage("division", config.to_dict(), ["student"], run)

    def _finetune(self, division: str) -> Path:
        config = FinetuneConfig(division=division, mappo=self.preset.finetune)
        upstream = ["student"] + (["division"] if division == "il" else [])
        division_dir = self.root / "division" if division == "il" else None
        return self.stage(
            f"at_{division}",
            config.to_dict(),
            upstream,
            lambda out, resume: finetune(
                config, self.root / "student", out, division_dir, resume, self.progress
            ),
        )

    def _evaluation(self) -> Path:
        p = self.preset
        config = {"episodes": p.episodes, "seed": EVAL_SEED + p.teacher8.seed}

        def run(out: Path, resume: bool) -> None:
            result = evaluate_methods(
                Artifacts.in_run(self.root), episodes=p.episodes, seed=config["seed"]
            )
            write(result, out)

        upstream = ["student", "division", "at_ce", "at_il"]
        return self.stage("evaluation", config, upstream, run)

    def _report(self) -> Path:
        config = {"preset": self.preset.name, "gif_seed": self.preset.teacher8.seed}
        upstream = ["evaluation"]
        return self.stage("report", config, upstream, lambda out, _: self._write_report(out))

    def _write_report(self, out: Path) -> None:
        """report.md and its PNGs and GIF, from the evaluation and the stages' logs."""
        out.mkdir(parents=True, exist_ok=True)
        doc = json.loads((self.root / "evaluation" / "metrics.json").read_text())
        validate_metrics(doc)
        methods = doc["methods"]
        r_at = {
            "CE": r_at_trend(self.root / "at_ce" / "metrics.csv"),
            "IL": r_at_trend(self.root / "at_il" / "metrics.csv"),
        }
        claims = check_claims(methods, r_at)
        plot_returns(methods, out / "fig3_returns.png")
        plot_events(methods, out / "fig4a_events.png")
        tuned = {"AT (under CE)": self.root / "at_ce", "IA (under IL)": self.root / "at_il"}
        plot_curves(tuned, out / "fig4b_r_at.png", ["episode/R_at", "episode/R"])
        curves = []
        for name in ("teacher8", "teacher4", "student", "division"):
            png = out / f"curves_{name}.png"
            plot_curves({name: self.root / name}, png, CURVES[stage_of(self.root / name)])
            curves.append(f"![{name}]({png.name})")
        gif = render_method(
            Artifacts.in_run(self.root), "IA", out / "episode_IA.gif", seed=self.seed
        )
        shown = (
            "splits and re-unites" if gif.reunited else "splits" if gif.split else "stays united"
        )
        text = REPORT.format(
            preset=self.preset.name,
            episodes=doc["episodes"],
            seed=doc["seed"],
            claims=claims_markdown(claims),
            table_iii=communication_markdown(methods),
            methods=methods_markdown(methods),
            curves="\n".join(curves),
            gif=gif.gif.name,
            shown=shown,
            env_index=gif.env_index,
        )
        write_atomic(out / "report.md", text.encode())

    @property
    def seed(self) -> int:
        return self.preset.teacher8.seed


EVAL_SEED = 12345
"""Evaluation episodes use seed 12345 + the run's seed: never a training seed."""

REPORT = """# IA-MAPPO reproduction — preset `{preset}`

{episodes} evaluation episodes per method, the same seeded episodes for every method (seed
{seed}), deterministic actions. R(t) is a sum of penalties (≤ 0): higher is better.

## The paper's claims

{claims}

## Average reward (Fig. 3)

![Fig. 3](fig3_returns.png)

{methods}

## Events (Fig. 4a)

![Fig. 4a](fig4a_events.png)

## Communication per episode (Table III; 1 kB = 1000 B)

{table_iii}

## R_at during fine-tuning (Fig. 4b)

![Fig. 4b](fig4b_r_at.png)

Training episodes of the AT (under CE) and IA (under IL) runs, trailing mean over 10 iterations.

## Learning curves of the other stages

{curves}

## An IA-MAPPO episode

![IA-MAPPO episode]({gif})

Env {env_index} of the rendered batch; its swarm {shown}.
"""


def reproduce(
    root: str | Path, preset: str = "quick", seed: int = 0, progress: bool = True
) -> Path:
    """Run (or resume) every stage of ``preset`` under ``root``; returns ``root/report``."""
    if preset not in PRESETS:
        raise ConfigError(f"preset={preset!r}: expected one of {sorted(PRESETS)}")
    pipeline = Pipeline(root, PRESETS[preset].with_seed(seed), progress=progress)
    return pipeline.run()["report"]


def eta_minutes(preset: Preset) -> float:
    """The preset's rough wall time in minutes on 2 CPU cores."""
    return math.fsum(preset.seconds.values()) / 60
