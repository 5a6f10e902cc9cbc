"""``iamappo reproduce``: every stage of the paper, cached and resumable, then the report.

Stages, each in its own directory under the run root::

    teacher4  ->  teacher8  ->  distill  ->  imitate  ->  finetune_ce  finetune_il  ->  evaluate
    ->  report

(the F8 teacher learns under the central rule with the F4 teacher as its partner, so it comes
second), ``select_il`` before ``evaluate`` when IA's fine-tuning takes AT's pi_s as a
candidate, and ``finetune_ce2`` beside ``finetune_ce`` with ``select_ce`` after both when the
preset has a second AT fine-tuning (:attr:`~iamappo.pipeline.presets.Preset.graph`).

A stage is cached by its record (``artifact.json``, :mod:`iamappo.common.artifact`): it is
trusted when the record reads back with every file's sha256 intact, its ``config`` is the one
this run asks for, and its ``upstream`` identities are those of the artifacts upstream now. A
second run therefore skips every stage; a changed parameter re-runs that stage and, through the
identities, everything downstream of it. A stage that was interrupted (a directory without a
record) resumes from its last checkpoint; one started under another configuration starts again.

A run holds the lock of its root (:mod:`iamappo.common.lock`) for as long as :meth:`Pipeline.run`
runs, and each stage's lock while the stage runs, so a second writer is refused at once; it marks
the root with :data:`MARKER`, by which the stage commands refuse to write into its stages
(:func:`refuse_stage_of_run`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import queue
import signal
import traceback
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from iamappo.common import errors
from iamappo.common.artifact import RECORD, has_artifact, read_artifact
from iamappo.common.config import ConfigBase
from iamappo.common.errors import CheckpointError, ConfigError, ConfigMismatchError, TrainingError
from iamappo.common.files import write_atomic
from iamappo.common.lock import LOCK, clear, holding
from iamappo.common.run import remove_leftovers
from iamappo.env.config import task_overrides
from iamappo.evaluation.evaluate import evaluate_methods, evaluation_config, write
from iamappo.evaluation.methods import METHODS, Artifacts
from iamappo.evaluation.report import report_config, write_report
from iamappo.pipeline.presets import (
    SELECT_CE,
    SELECT_IL,
    Preset,
    preset,
    stage_threads,
    usable_cpus,
)
from iamappo.pipeline.processes import stage_context, worker_context
from iamappo.stages import distill, finetune, imitate, teacher
from iamappo.stages.finetune import PICKS

log = logging.getLogger(__name__)

MARKER = "pipeline.json"
"""The file that marks a directory as a reproduce run's root: its preset and seed (JSON)."""
MARKER_FORMAT = "iamappo-pipeline"


@dataclasses.dataclass(frozen=True)
class StagePlan:
    """What one stage of a preset does: the ``config`` its record must hold, ``run(out_dir,
    resume)`` that does the work and writes the record, the stage directories it reads
    (``upstream``: None, the stage's own in the preset's :attr:`Preset.graph`; or a map from
    each name its record keeps an upstream under to the directory read), and ``leftovers``,
    directories emptied before it, whether it runs or not (another preset's picks)."""

    config: Mapping[str, Any] | ConfigBase
    run: Callable[[Path, bool], Any]
    upstream: Sequence[str] | Mapping[str, str] | None = None
    leftovers: tuple[Path, ...] = ()


class Pipeline:
    """Runs the stages of one preset under ``root``, each cached by its record."""

    def __init__(
        self,
        root: str | Path,
        preset: Preset,
        progress: bool = True,
        device: str = "cpu",
        jobs: int = 1,
    ) -> None:
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ConfigError(f"jobs={jobs!r}: must be an int >= 1 (stages run side by side)")
        self.root = Path(root)
        self.preset = preset.with_device(device)
        self.progress = progress
        self.device = device
        self.jobs = jobs
        self.ran: list[str] = []  # stages that ran (not cached) in this call
        self.root.mkdir(parents=True, exist_ok=True)

    def stage(
        self,
        name: str,
        config: Mapping[str, Any] | ConfigBase,
        run: Callable[[Path, bool], Any],
        upstream: Sequence[str] | Mapping[str, str] | None = None,
    ) -> Path:
        """Run stage ``name`` into ``root/name`` unless its record is current; return the dir.

        ``run(out_dir, resume)`` does the work and writes the record. ``upstream`` names the
        stage directories it reads (None: the stage's own in the preset's :attr:`Preset.graph`),
        or maps each name its record keeps an upstream under to the directory read.
        """
        out = self.root / name
        ids = self._upstream_ids(name, upstream)
        fresh = not out.exists()
        with holding(out):  # the stage's own lock too: a library call may write it directly
            if has_artifact(out):
                reason = self._stale(out, config, ids)
                if reason is None:
                    return out
                log.info("%s: %s, running it again", name, reason)
                self._restart(out)
                fresh = True
            if fresh:
                run(out, False)
            else:  # interrupted: resume, unless it was started under another config
                remove_leftovers(out)
                try:
                    run(out, True)
                except ConfigMismatchError as err:
                    log.info("%s: started under another config (%s), starting again", name, err)
                    self._restart(out)
                    run(out, False)
        self.ran.append(name)
        return out

    def current(self, name: str) -> bool:
        """True if stage ``name`` of this preset would not run: its record is current and it
        has no leftovers to empty. Reads only (no lock, no write); False where an upstream
        stage has no record yet, or where reading fails, so that the stage's own run meets the
        error and reports it. It takes no lock: a stage another process is writing reads as
        not current (its record is removed first and written last)."""
        if name not in self.preset.stages:
            raise ConfigError(f"stage {name!r}: expected one of {list(self.preset.stages)}")
        plan = self._plans()[name]()
        out = self.root / name
        try:
            if plan.leftovers or not has_artifact(out):
                return False
            ids = self._upstream_ids(name, plan.upstream)
            return self._stale(out, plan.config, ids) is None
        except (CheckpointError, OSError):
            return False

    def _upstream_ids(
        self, name: str, upstream: Sequence[str] | Mapping[str, str] | None
    ) -> dict[str, Any]:
        """The identities of the artifacts stage ``name`` reads, by the names its record keeps
        them under."""
        upstream = self.preset.graph[name] if upstream is None else upstream
        named = upstream if isinstance(upstream, Mapping) else {u: u for u in upstream}
        return {key: read_artifact(self.root / u).identity() for key, u in named.items()}

    @staticmethod
    def _restart(out: Path) -> None:
        """Empty a stage directory this run holds, its record first (a crash halfway leaves no
        record over missing files), keeping its lock."""
        (out / RECORD).unlink(missing_ok=True)
        clear(out)

    @staticmethod
    def _stale(
        out: Path, config: Mapping[str, Any] | ConfigBase, ids: dict[str, Any]
    ) -> str | None:
        """Why the record in ``out`` cannot be trusted for this run, or None.

        A stage's config object is compared as the config its record describes, read back by
        its own class, so a field added to the class since the record was written counts as
        its default (a new field's default keeps the old behaviour); a plain mapping must be
        equal as it is.
        """
        try:
            record = read_artifact(out)
        except CheckpointError as err:
            return f"its record does not read back ({err})"
        if isinstance(config, ConfigBase):
            try:
                same = type(config).from_dict(record.config) == config
            except ConfigError:
                same = False
        else:
            same = record.config == dict(config)
        if not same:
            return "its configuration changed"
        if record.upstream != ids:
            return "an upstream artifact changed"
        return None

    def run(self) -> dict[str, Path]:
        """Every stage in order (the report last); returns each stage's directory.

        Holds the root's lock throughout (LockError at once if another process holds it) and
        marks the root with :data:`MARKER` first.
        """
        with holding(self.root):
            self.mark()
            return self._run_stages()

    def mark(self) -> None:
        """Write :data:`MARKER` (preset and seed) unless it already says so."""
        document = {
            "format": MARKER_FORMAT,
            "version": 1,
            "preset": self.preset.name,
            "seed": self.preset.seed,
        }
        text = json.dumps(document, indent=2) + "\n"
        path = self.root / MARKER
        try:
            if path.read_text(encoding="utf-8") == text:
                return
        except (OSError, UnicodeDecodeError):
            pass
        write_atomic(path, text.encode("utf-8"))

    def run_stage(self, name: str) -> bool:
        """Stage ``name`` alone (its upstream stages must be finished), without the root's lock,
        so that stages of one run can run side by side in several processes (``iamappo sweep``;
        each still holds its own stage's lock). True if it ran, False if its record was
        current."""
        if name not in self.preset.stages:
            raise ConfigError(f"stage {name!r}: expected one of {list(self.preset.stages)}")
        self.mark()
        before = len(self.ran)
        self._steps()[name]()
        return len(self.ran) > before

    def _plans(self) -> dict[str, Callable[[], StagePlan]]:
        p = self.preset
        return {
            "teacher8": lambda: self._teacher("teacher8", p.teacher8),
            "teacher4": lambda: self._teacher("teacher4", p.teacher4),
            "distill": self._distill,
            "imitate": self._imitate,
            "finetune_ce": lambda: self._finetune(p.finetune_ce),
            "finetune_ce2": lambda: self._finetune(p.finetune_ce2),
            SELECT_CE: self._select_ce,
            "finetune_il": lambda: self._finetune(p.finetune_il),
            SELECT_IL: self._select_il,
            "evaluate": self._evaluate,
            "report": self._report,
        }

    def _steps(self) -> dict[str, Callable[[], Path]]:
        """Each stage carried out: its leftovers emptied, then :meth:`stage`."""

        def step(name: str, plan: Callable[[], StagePlan]) -> Callable[[], Path]:
            def carry_out() -> Path:
                chosen = plan()
                for left in chosen.leftovers:
                    with holding(left):
                        self._restart(left)
                return self.stage(name, chosen.config, chosen.run, chosen.upstream)

            return carry_out

        return {name: step(name, plan) for name, plan in self._plans().items()}

    def _run_stages(self) -> dict[str, Path]:
        p, steps = self.preset, self._steps()
        total = sum(p.stage_seconds(name) for name in p.stages)
        with tqdm(
            total=total,
            disable=not self.progress,
            desc=f"reproduce {p.name}",
            unit="s",
            bar_format="{desc}: {percentage:3.0f}%|{bar}| [{elapsed}<{remaining}]",
            position=0,
        ) as bar:
            if self.jobs > 1:
                self._run_side_by_side(bar)
            else:
                for name in p.stages:
                    bar.set_description_str(f"reproduce {p.name}, stage {name}")
                    steps[name]()
                    bar.update(p.stage_seconds(name))
        return {name: self.root / name for name in p.stages}

    def _run_side_by_side(self, bar: tqdm) -> None:
        """Every stage that would run (:meth:`current`) in its own process, up to ``jobs`` at
        once, each started as soon as its upstream stages have finished (the longest chain
        first: :attr:`~iamappo.pipeline.presets.Preset.launch_order`), with ``cpus // jobs``
        torch threads (at least one), or every CPU where nothing can run beside it
        (:func:`~iamappo.pipeline.presets.stage_threads`); a current stage is passed over
        without a process. The first failure stops the others and is raised here."""
        context = stage_context()
        cpus = usable_cpus()
        results = context.Queue()
        todo, finished, graph = list(self.preset.launch_order), set(), self.preset.graph
        running: dict[str, multiprocessing.process.BaseProcess] = {}
        stale: set[str] = set()  # found not current: so until it runs
        previous = signal.signal(signal.SIGTERM, _interrupt)  # so that `finally` stops them
        try:
            while todo or running:
                ready = [s for s in todo if finished.issuperset(graph[s])]
                cached = [s for s in ready if s not in stale and self.current(s)]
                stale.update(s for s in ready if s not in cached)
                for name in cached:
                    todo.remove(name)
                    finished.add(name)
                    bar.update(self.preset.stage_seconds(name))
                if cached:  # what they were upstream of may be ready now
                    continue
                for name in ready[: self.jobs - len(running)]:
                    threads = stage_threads(name, cpus, self.jobs, graph)
                    args = (str(self.root), self.preset, name, self.device, threads, results)
                    process = context.Process(target=_stage_process, args=args)
                    process.start()
                    running[name] = process  # only once started: `finally` stops it
                    todo.remove(name)
                bar.set_description_str(f"reproduce {self.preset.name}, {', '.join(running)}")
                name, ran, error = self._next_result(results, running)
                running.pop(name).join()
                if error is not None:
                    raise error
                finished.add(name)
                self.ran += [name] if ran else []
                bar.update(self.preset.stage_seconds(name))
        finally:
            signal.signal(signal.SIGTERM, previous)
            for process in running.values():
                process.terminate()
                process.join()

    @staticmethod
    def _next_result(
        results: Any, running: Mapping[str, multiprocessing.process.BaseProcess]
    ) -> tuple[str, bool, BaseException | None]:
        """The next (stage, ran, error) a stage process reports, the error raised from the
        process's traceback; a process that ended without reporting (killed, out of memory) is
        reported as a TrainingError."""
        while True:
            try:
                name, ran, error, trace = results.get(timeout=1.0)
            except queue.Empty:
                ended = [name for name, p in running.items() if not p.is_alive()]
                if not ended:
                    continue
                try:  # a report sent just before its process ended
                    name, ran, error, trace = results.get(timeout=1.0)
                except queue.Empty:
                    lost = TrainingError(
                        f"stage {ended[0]}'s process ended without a result (exit code "
                        f"{running[ended[0]].exitcode}); run the same command again to resume it"
                    )
                    return ended[0], False, lost
            if error is None:
                return name, ran, None
            kind, message = error  # one of the package's errors by name, else a TrainingError
            raised = getattr(errors, kind, None)
            if not (isinstance(raised, type) and issubclass(raised, Exception)):
                raised, message = TrainingError, f"stage {name}: {kind}: {message}"
            failure = raised(message)
            failure.__cause__ = TrainingError(f"in stage {name}'s process:\n{trace}")
            return name, ran, failure

    def _teacher(self, name: str, config: teacher.TeacherConfig) -> StagePlan:
        upstream = self.preset.graph[name] if config.division == "central" else ()
        partners = [self.root / up for up in upstream]  # keyed by each record's formation
        return StagePlan(
            config,
            lambda out, resume: teacher.train(config, out, resume, self.progress, partners),
            upstream,
        )

    def _distill(self) -> StagePlan:
        config = self.preset.distill
        teachers = [self.root / "teacher8", self.root / "teacher4"]
        return StagePlan(
            config,
            lambda out, resume: distill.train(config, teachers, out, resume, self.progress),
        )

    def _imitate(self) -> StagePlan:
        config = self.preset.imitate
        return StagePlan(
            config,
            lambda out, resume: imitate.train(
                config, self.root / "distill", out, resume, self.progress
            ),
        )

    def _finetune(self, config: finetune.FinetuneConfig) -> StagePlan:
        under = self.root / "imitate" if config.rule == "il" else None
        if config.from_at == "candidate":  # trained as the paper's, picked by select_il
            config = config.replace(from_at="no")
        at = self.root / "finetune_ce" if config.from_at != "no" else None
        return StagePlan(
            config,
            lambda out, resume: finetune.train(
                config, self.root / "distill", out, under, resume, self.progress, at
            ),
        )

    def _select_ce(self) -> StagePlan:
        return self._pick(self.preset.finetune_ce, self.preset.at_runs)

    def _select_il(self) -> StagePlan:
        p, r = self.preset, self.root
        if p.pick_episodes:  # IA's own pick first: a tie keeps it
            return self._pick(p.finetune_il, ("finetune_il", *p.at_runs))
        config = p.finetune_il
        return StagePlan(
            config,
            lambda out, _: finetune.select_il(
                config, r / "distill", r / "imitate", r / "finetune_il", r / "finetune_ce", out
            ),
        )

    def _pick(self, under: finetune.FinetuneConfig, runs: Sequence[str]) -> StagePlan:
        """A pick: the best of the fine-tunings ``runs`` on the preset's ``pick_episodes``
        episodes under ``under``'s rule, seed and device."""
        r = self.root
        config = finetune.PickConfig(
            rule=under.rule,
            episodes=self.preset.pick_episodes,
            seed=under.mappo.seed,
            device=under.mappo.device,
        )
        imitate_dir = r / "imitate" if under.rule == "il" else None
        return StagePlan(
            config,
            lambda out, _: finetune.pick(
                config, r / "distill", {run: r / run for run in runs}, out, imitate_dir
            ),
        )

    def _evaluate(self) -> StagePlan:
        p = self.preset
        # another preset's picks, not this one's: Artifacts.in_run would read them (emptied,
        # a directory keeps its lock file only)
        leftovers = tuple(
            self.root / pick
            for pick in PICKS.values()
            if pick not in p.graph
            and (self.root / pick).is_dir()
            and any(entry.name != LOCK for entry in (self.root / pick).iterdir())
        )
        # its record names each artifact by the field it fills: IA's pi_s is "finetune_il"
        fills = {pick: field for field, pick in PICKS.items()}
        upstream = {fills.get(u, u): u for u in p.graph["evaluate"]}
        artifacts = Artifacts(**{field: self.root / u for field, u in upstream.items()})
        names = list(METHODS)

        def run(out: Path, resume: bool) -> None:
            result = evaluate_methods(
                artifacts,
                names,
                episodes=p.episodes,
                seed=p.eval_seed,
                device=self.device,
                workers=self._helpers(),
                mp_context=worker_context(),
            )
            write(result, out)

        config = evaluation_config(p.episodes, p.eval_seed, names)
        return StagePlan(config, run, upstream, leftovers)

    def _report(self) -> StagePlan:
        config = report_config(self.preset.name, self.preset.seed)

        def run(out: Path, resume: bool) -> None:
            # with a second helper, the GIF is drawn in a process of its own beside the plots
            apart = worker_context() if self._helpers() > 1 else None
            write_report(self.root, out, config, self.device, apart)

        return StagePlan(config, run)

    def _helpers(self) -> int:
        """How many one-thread helper processes a stage running now may use (the evaluation's
        workers, the report's GIF): its torch threads on the CPU, none beside it elsewhere (a
        forked helper cannot use an accelerator). The same numbers either way, sooner."""
        import torch

        return torch.get_num_threads() if torch.device(self.device).type == "cpu" else 1


def _stage_process(
    root: str, chosen: Preset, name: str, device: str, threads: int, results: Any
) -> None:
    """A stage process of :meth:`Pipeline._run_side_by_side`: stage ``name`` with ``threads``
    torch threads; reports ``(name, ran, error, traceback)`` on ``results``, the error as
    ``(class name, message)`` text, not a pickled object."""
    import torch

    torch.set_num_threads(threads)
    try:
        ran = Pipeline(root, chosen, progress=False, device=device).run_stage(name)
        results.put((name, ran, None, ""))
    except Exception as err:  # sent as text: the parent raises it, with this traceback
        results.put((name, False, (type(err).__name__, str(err)), traceback.format_exc()))


def _interrupt(signum: int, frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def reproduce(
    root: str | Path,
    preset_name: str = "quick",
    seed: int = 0,
    progress: bool = True,
    device: str = "cpu",
    task: str | None = None,
    jobs: int = 1,
) -> Path:
    """Run (or resume) every stage of preset ``preset_name`` under ``root``, on the named
    ``task`` of ``iamappo.env.TASKS`` (None: the preset's), with up to ``jobs`` stages side by
    side (each in its own process; see :class:`Pipeline`); returns ``root/report``."""
    chosen = preset(preset_name).with_seed(seed)
    if task is not None:
        chosen = chosen.override(task_overrides(task))
    return Pipeline(root, chosen, progress=progress, device=device, jobs=jobs).run()["report"]


def refuse_stage_of_run(out: str | Path, option: str = "--out") -> None:
    """Raise ConfigError if ``out`` is the root of a reproduce run or a directory in it (its
    parent holds :data:`MARKER`): those are the pipeline's to write. A stage written there by
    another command would replace a finished stage behind the run's cache. ``option`` names
    the command-line option in the message.
    """
    given = Path(out)
    here = given.resolve()
    for root, shown, what in (
        (here.parent, given.parent, f"the {here.name} stage"),
        (here, given, "the root"),
    ):
        marker = root / MARKER
        if marker.is_file():
            preset_name, seed = _marked(marker)
            again = f"iamappo reproduce --preset {preset_name} --out {shown}"
            again += f" --seed {seed}" if seed else ""
            raise ConfigError(
                f"{option} {out} is {what} of the reproduce run {shown} (preset {preset_name}), "
                f"which only that run writes: use `{again}` to build or resume its stages, or "
                f"another {option}"
            )


def _marked(marker: Path) -> tuple[str, int]:
    """(preset, seed) of a :data:`MARKER` file; ('PRESET', 0) where it cannot be read."""
    try:
        document = json.loads(marker.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        document = None
    if not isinstance(document, dict):
        return "PRESET", 0
    name, seed = document.get("preset"), document.get("seed")
    return (
        name if isinstance(name, str) and name.isidentifier() else "PRESET",
        seed if isinstance(seed, int) and not isinstance(seed, bool) else 0,
    )
