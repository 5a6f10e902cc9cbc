"""The ``iamappo`` command line: one command per stage, one config grammar, no logic of its own.

Every command that takes a configuration builds it with
:func:`iamappo.common.config.load_config`, in this order: the YAML file of ``--config``, then the
flags given (``--formation``, ``--device``, ...), then the ``section.key=value`` overrides (a bare
``key=value`` where exactly one field has that name), so a later source wins.
"""

from __future__ import annotations

import argparse
import csv
import errno
import os
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from iamappo import __version__
from iamappo.common.config import SEED_MAX, load_config, parse_overrides
from iamappo.common.errors import CheckpointError, ConfigError, LockError, TrainingError

REMOVED_IN = "0.3"
"""The release that drops the deprecated spellings."""

METHOD_NAMES = ("RAN", "CE", "AT", "LF", "IL", "IA", "Scripted-CE", "Scripted-IL", "Local")
"""The six methods and the two scripted baselines, in evaluation order
(``iamappo.evaluation.methods.METHODS``; a test keeps them equal, so that ``--help`` needs no
torch import)."""
PRESET_NAMES = ("smoke", "quick", "paper")
"""``iamappo.pipeline.presets.PRESETS``, fastest first."""
FORMATIONS = (8, 4)
"""The formation sizes of the default task (``FMAConfig.formations``)."""
REWARDS = ("R", "R+split", "R+shape", "R+split+shape", "R+R_at", "R_f", "R_a", "R_e")
"""What a teacher may maximise (``iamappo.mappo.trainer.REWARDS``)."""
RULES = ("ce", "il")
"""The frozen division rules of fine-tuning (``FinetuneConfig.rule``)."""
RENDER_EPISODES = 16
"""Seeded episodes ``render`` runs to pick the one it draws."""

EXAMPLES = """\
examples:
  iamappo reproduce --preset quick
  iamappo evaluate --pretrained
  iamappo teacher --formation 4 --out runs/t4 mappo.total_env_steps=200000
"""

R_NOTE = (
    "R per episode is a sum of penalties, so higher (closer to 0) is better; ± is the 95 % CI "
    "over the episodes. Actions are deterministic (the policy mean)."
)
SAMPLED = (
    "Actions are deterministic (the policy mean).",
    "Actions are sampled (the policy's Gaussian).",
)
SUMMARY_NOTE = (
    "R is a sum of penalties per episode, so higher (closer to 0) is better; R_ci95 is its 95 % "
    "CI half-width. Learned policies act with their mean action."
)

Handler = Callable[[argparse.Namespace], None]


# ---- configuration ----
def stage_config(cls: type, args: argparse.Namespace, flags: Mapping[str, Any]) -> Any:
    """``cls`` from ``args.config`` (YAML), then the ``flags`` given (``{key: value}``, None for
    a flag not given), then ``args.overrides`` (``section.key=value`` strings)."""
    given = {key: value for key, value in flags.items() if value is not None}
    return load_config(cls, args.config, {**given, **parse_overrides(args.overrides)})


def env_config(args: argparse.Namespace) -> Any:
    """The FMAConfig of ``demo`` and ``comm``: ``--task``, then ``key=value`` or
    ``env.key=value`` overrides."""
    from iamappo.env.config import FMAConfig

    task = {key.removeprefix("env."): value for key, value in _task(args).items()}
    overrides = parse_overrides([pair.removeprefix("env.") for pair in args.overrides])
    return load_config(FMAConfig, args.config, {**task, **overrides})


def _task(args: argparse.Namespace) -> dict[str, Any]:
    """``env.FIELD`` overrides of ``--task`` (none when it is not given)."""
    from iamappo.env.config import task_overrides

    return task_overrides(args.task) if args.task else {}


def _teacher_config(args: argparse.Namespace) -> Any:
    from iamappo.stages.teacher import TeacherConfig

    flags = {"formation": args.formation, "reward": args.reward, "mappo.device": args.device}
    return stage_config(TeacherConfig, args, {**_task(args), **flags})


def _distill_config(args: argparse.Namespace) -> Any:
    from iamappo.stages.distill import DistillConfig

    return stage_config(DistillConfig, args, {"device": args.device})


def _imitate_config(args: argparse.Namespace) -> Any:
    from iamappo.stages.imitate import ImitateConfig

    return stage_config(ImitateConfig, args, {"device": args.device})


def _finetune_config(args: argparse.Namespace) -> Any:
    from iamappo.stages.finetune import FinetuneConfig

    return stage_config(FinetuneConfig, args, {"rule": args.rule, "mappo.device": args.device})


def _outside_any_run(out: str) -> None:
    """Refuse an ``--out`` inside a reproduce run: its stages are that run's to write."""
    from iamappo.pipeline.reproduce import refuse_stage_of_run

    refuse_stage_of_run(out)


# ---- printing ----
SUMMARY_KEYS = ("R", "R_ci95", "R_f", "R_a", "R_e", "collisions", "out_of_area", "formation_ok")
"""Columns of the stage evaluations' tables (means per episode over the evaluated episodes)."""


def summary_table(rows: Mapping[str, Mapping[str, Any]], keys: Sequence[str]) -> str:
    """Rows of per-episode summaries as a fixed-width table of the ``keys`` every row has."""
    shown = {k: max(len(k), 8) for k in keys if all(k in row for row in rows.values())}
    width = max(len(name) for name in rows)
    lines = [" " * width + "".join(f"  {k:>{w}}" for k, w in shown.items())]
    for name, row in rows.items():
        cells = "".join(f"  {float(row[k]):>{w}.3f}" for k, w in shown.items())
        lines.append(f"{name:<{width}}{cells}")
    return "\n".join(lines)


def methods_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """The evaluated methods (``MethodResult.metrics()`` by name) in 77 columns: R per episode
    with its 95 % CI half-width, events per episode, and kB (1000 B) per episode."""
    head = (
        f"{'method':<11}  {'R/episode ± 95% CI':>20}  {'collisions':>10}  {'out-of-area':>11}  "
        f"{'switches':>8}  {'kB/episode':>10}"
    )
    lines = [head]
    for name, m in rows.items():
        r = f"{m['R_per_episode']:.1f} ± {m['R_per_episode_ci95']:.1f}"
        lines.append(
            f"{name:<11}  {r:>20}  {m['collisions']:>10.2f}  {m['out_of_area']:>11.2f}  "
            f"{m['switches']:>8.2f}  {m['comm_overall_kB']:>10.3f}"
        )
    return "\n".join(lines)


# ---- commands ----
def _teacher(args: argparse.Namespace) -> None:
    _outside_any_run(args.out)
    from iamappo.stages import teacher

    config = _teacher_config(args)
    out = teacher.train(config, args.out, resume=args.resume, partners=args.partner)
    print(f"teacher F{config.formation} written to {out}")
    print(f"evaluate it: iamappo evaluate-teacher --run {out}")


def _evaluate_teacher(args: argparse.Namespace) -> None:
    from iamappo.stages import teacher

    rows = teacher.evaluate(args.run, episodes=args.episodes, seed=args.seed, device=args.device)
    print(f"{args.episodes} episodes (seed {args.seed}), means per episode:")
    print(summary_table(rows, SUMMARY_KEYS))
    print(SUMMARY_NOTE)


def _distill(args: argparse.Namespace) -> None:
    _outside_any_run(args.out)
    from iamappo.stages import distill

    config = _distill_config(args)
    if args.episodes and args.seed in (config.seed, config.seed + 1):  # before training
        raise ConfigError(
            f"--seed {args.seed}: the student is trained on the episodes of seeds {config.seed} "
            f"and {config.seed + 1}; evaluate it on another seed"
        )
    out = distill.train(config, args.teachers, args.out, resume=args.resume)
    print(f"student pi_s written to {out}")
    if args.episodes:
        _report_distill(out, args.teachers, args.episodes, args.seed, config.device)


def _evaluate_distill(args: argparse.Namespace) -> None:
    _report_distill(args.run, args.teachers, args.episodes, args.seed, args.device)


def _report_distill(
    run: str | Path, teachers: Sequence[str], episodes: int, seed: int, device: str
) -> None:
    from iamappo.stages import distill

    report = distill.evaluate(run, teachers, episodes=episodes, seed=seed, device=device)
    for c, r in report.items():
        print(
            f"\nF{c}: action MSE to the teacher on held-out states {r['action_mse']:.5f}; "
            f"R student / R teacher = {r['penalty_ratio']:.3f} "
            f"({'meets' if r['meets_bar'] else 'misses'} the bar <= 1/0.9); "
            f"{episodes} episodes (seed {seed}), means per episode:"
        )
        print(summary_table({"teacher": r["teacher"], "student": r["student"]}, SUMMARY_KEYS))
    print(f"\n{SUMMARY_NOTE}")


def _imitate(args: argparse.Namespace) -> None:
    _outside_any_run(args.out)
    from iamappo.stages import imitate

    config = _imitate_config(args)
    out = imitate.train(config, args.distill, args.out, resume=args.resume)
    print(f"division policy pi_f written to {out}")
    if args.episodes:
        report = imitate.evaluate(
            out, args.distill, episodes=args.episodes, seed=args.seed, device=config.device
        )
        print(f"on {args.episodes} fresh CE-MAPPO episodes (seed {args.seed}):")
        for key, value in report.items():
            print(f"  {key:>22s} {value:.4f}")


def _finetune(args: argparse.Namespace) -> None:
    _outside_any_run(args.out)
    from iamappo.stages import finetune

    config = _finetune_config(args)
    out = finetune.train(config, args.distill, args.out, args.imitate, args.resume, at_dir=args.at)
    name = "AT" if config.rule == "ce" else "IA"
    print(f"pi_s fine-tuned under rule {config.rule} ({name}-MAPPO) written to {out}")


def _reproduce(args: argparse.Namespace) -> None:
    if args.jobs > 1:  # its imports then run beside this process's own
        from iamappo.pipeline.processes import start_stage_server

        start_stage_server()
    from iamappo.pipeline.presets import ETA_CPUS, preset
    from iamappo.pipeline.reproduce import reproduce

    out = args.out or f"runs/{args.preset}" + (f"-seed{args.seed}" if args.seed else "")
    eta = preset(args.preset).eta_minutes(args.jobs)
    took = f"{eta:.0f} min" if eta >= 2 else f"{eta * 60:.0f} s"
    print(f"preset {args.preset}: about {took} on {ETA_CPUS} CPU cores, into {out}")
    report = reproduce(
        out, args.preset, seed=args.seed, device=args.device, task=args.task, jobs=args.jobs
    )
    text = (report / "report.md").read_text(encoding="utf-8")
    _, found, rest = text.partition("## The paper's claims")
    if found:
        print(f"\n{rest.split('##', 1)[0].strip()}\n")
    print(f"wrote {report / 'report.md'} (figures and GIF beside it)")


def _sweep(args: argparse.Namespace) -> None:
    from iamappo.pipeline.sweep import sweep

    out = args.out or f"runs/sweep-{args.preset}"
    where = f"the Ray cluster at {args.address}" if args.address else "a local Ray"
    print(f"sweep: preset {args.preset}, seeds {args.seeds}, on {where}, into {out}")
    result = sweep(
        out,
        args.preset,
        args.seeds,
        overrides={**_task(args), **parse_overrides(args.overrides)},
        grid=args.grid,
        address=args.address,
        cpus_per_trial=args.cpus_per_trial,
        device=args.device,
        reps=args.reps,
    )
    ran = len(result.ran)
    print(f"{ran} stage(s) ran, the others were cached; {result.seconds:.0f} s")
    for f in result.failures:
        print(f"failed: cell {f.cell} seed {f.seed} stage {f.stage}: {f.error}", file=sys.stderr)
    if result.aggregate is not None:
        print(f"wrote {result.aggregate / 'aggregate.md'} (aggregate.json and figures beside it)")
    elif len(args.seeds) < 2:
        print("one seed: no aggregate (it needs at least 2 seeds)")
    if result.failures:
        raise TrainingError(f"{len(result.failures)} stage(s) failed (listed above)")


def _aggregate(args: argparse.Namespace) -> None:
    from iamappo.evaluation.aggregate import aggregate

    out = aggregate(args.sweep_dir, args.out, reps=args.reps)
    print(f"wrote {out / 'aggregate.md'} (aggregate.json and figures beside it)")


def _seeds(text: str) -> list[int]:
    """argparse type of ``--seeds``: ``0-4`` or ``0,2,7``."""
    from iamappo.pipeline.sweep import parse_seeds

    try:
        return parse_seeds(text)
    except ConfigError as err:
        raise argparse.ArgumentTypeError(str(err)) from err


def _task_arg(p: argparse.ArgumentParser) -> None:
    from iamappo.env.config import TASKS

    p.add_argument(
        "--task",
        choices=list(TASKS),
        help="a named reading of the task: v2 (1 s steps; the default) or mpe-0.1s (the first "
        "reading, 0.1 s steps), see docs/assumptions.md",
    )


def _sweep_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="quick", choices=PRESET_NAMES, help="the preset per seed")
    _task_arg(p)
    p.add_argument("--seeds", type=_seeds, default=[0, 1, 2, 3, 4], help="e.g. 0-4 or 0,2,7")
    p.add_argument(
        "--out", type=_out_dir, metavar="DIR", help="sweep directory (default: runs/sweep-PRESET)"
    )
    p.add_argument(
        "--address",
        help="an existing Ray cluster (auto, HOST:PORT or ray://...); default: start a local "
        "Ray inside the command",
    )
    p.add_argument(
        "--cpus-per-trial",
        type=_at_least(1),
        default=1,
        help="CPUs (and torch threads) each stage task gets",
    )
    p.add_argument(
        "--reps", type=_at_least(100), default=5000, help="bootstrap replications of the aggregate"
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="key=v1,v2",
        help="a grid axis, e.g. mappo.actor_lr=3e-4,1e-3 (repeat for more axes)",
    )
    _device(p, what="every stage trains and evaluates on")
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="key=value",
        help="preset overrides for every cell: STAGE.FIELD=VALUE (e.g. distill.epochs=20), or a "
        "field some stages have (e.g. mappo.actor_lr=3e-4)",
    )


def _aggregate_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweep_dir", type=_path, metavar="DIR", help="a sweep directory")
    p.add_argument(
        "--out", type=_out_dir, metavar="DIR", help="output directory (default: DIR/aggregate)"
    )
    p.add_argument(
        "--reps", type=_at_least(100), default=5000, help="bootstrap replications (rliable)"
    )


def _artifacts(args: argparse.Namespace) -> Any:
    from iamappo.evaluation.methods import Artifacts
    from iamappo.evaluation.shipped import pretrained_artifacts

    return pretrained_artifacts() if args.pretrained else Artifacts.in_run(args.run)


def _evaluate(args: argparse.Namespace) -> None:
    _outside_any_run(args.out)
    from iamappo.evaluation.evaluate import evaluate_methods, write
    from iamappo.pipeline.processes import worker_context

    result = evaluate_methods(
        _artifacts(args),
        args.methods,
        episodes=args.episodes,
        seed=args.seed,
        device=args.device,
        skip_missing=True,
        actions=args.actions,
        workers=args.workers,
        mp_context=worker_context(),
    )
    paths = write(result, args.out)
    rows = {name: m.metrics() for name, m in result.methods.items()}
    print(f"{args.episodes} episodes (seed {args.seed}), the same for every method:")
    print(methods_table(rows))
    print(R_NOTE if args.actions == "mean" else R_NOTE.replace(*SAMPLED))
    for name, why in result.skipped.items():
        print(f"skipped {name}: {why}")
    where = Path(paths["json"]).parent
    names = ", ".join(Path(p).name for p in paths.values())
    print(f"wrote {names} to {where} (they hold every field: R terms, events, up/down kB, time)")


def _render(args: argparse.Namespace) -> None:
    from iamappo.evaluation.render import render_method

    shown = render_method(
        _artifacts(args),
        args.method,
        args.out,
        seed=args.seed,
        pick=args.env,
        num_envs=RENDER_EPISODES,
        device=args.device,
    )
    swarm = (
        "splits and re-unites"
        if shown.reunited
        else "splits and does not re-unite"
        if shown.split
        else "stays united"
    )
    if args.env != "split":
        why = f"as asked with --env; its swarm {swarm}"
    elif shown.reunited:
        why = f"chosen because its swarm {swarm} and, of those that do, is well-formed longest"
    elif shown.split:
        why = f"chosen because its swarm splits (none of the {RENDER_EPISODES} re-unites)"
    else:
        why = f"none of the {RENDER_EPISODES} swarms splits"
    print(
        f"wrote {shown.gif}: {shown.method}-MAPPO, episode {shown.env_index} of "
        f"{RENDER_EPISODES} seeded episodes (seed {args.seed}), {why}; every group is within "
        f"phi_f of its template (R_f = 0) on {shown.formed:.0%} of its steps; pass --env N to "
        "draw another"
    )


def _plot(args: argparse.Namespace) -> None:
    from iamappo.evaluation.plots import CURVES, plot_curves, stage_of

    labels = args.labels or [Path(d).name for d in args.run_dirs]
    if len(labels) != len(args.run_dirs):
        raise ConfigError(f"--labels: give one label per run directory ({len(args.run_dirs)})")
    headers = {d: _training_log(d) for d in args.run_dirs}
    columns = args.columns or CURVES[stage_of(args.run_dirs[0])]
    for d, header in headers.items():
        missing = [c for c in columns if c not in header]
        if missing:
            raise ConfigError(
                f"{Path(d) / 'metrics.csv'} has no column(s) {missing}; it has {sorted(header)}"
            )
    runs = dict(zip(labels, args.run_dirs, strict=True))
    print(f"wrote {plot_curves(runs, args.out, columns, window=args.window)}")


def _training_log(run_dir: str) -> list[str]:
    """The header of a training run's ``metrics.csv``; ConfigError for any other directory."""
    path = Path(run_dir) / "metrics.csv"
    fix = "plot draws the learning curves of teacher, distill, imitate and finetune run directories"
    if not path.is_file():
        raise ConfigError(f"{path} is missing: {run_dir} is not a training run; {fix}")
    with path.open(newline="", encoding="utf-8", errors="replace") as f:
        header = next(csv.reader(f), [])
    if "step" not in header:
        raise ConfigError(
            f"{run_dir} is not a training run: its metrics.csv has no 'step' column (an evaluate "
            f"directory's metrics.csv has one row per method; see its metrics.md); {fix}"
        )
    return header


def _demo(args: argparse.Namespace) -> None:
    from iamappo.evaluation.demo import run_demo

    config = env_config(args)
    print(f"running {args.episodes} episodes of the scripted controller (central division rule)")
    result = run_demo(args.out, config, num_episodes=args.episodes, seed=args.seed)
    shown = "splits and re-unites" if result.split_and_reunite else "does not re-unite"
    print(f"episode {result.episode_index} drawn; its swarm {shown}")
    print("mean per episode over all episodes:")
    for name, value in result.summary.items():
        print(f"  {name:>15s} {value:10.2f}")
    print("\ncommunication per episode (1 kB = 1000 bytes), beside the paper's Table III:")
    print(result.table_iii)
    print(f"\nwrote {result.gif} and {result.rewards_png}")


def _comm(args: argparse.Namespace) -> None:
    from iamappo.env.fma import FMAEnv
    from iamappo.evaluation.demo import communication_table
    from iamappo.hierarchy.rollout import heuristic_policy, rollout
    from iamappo.hierarchy.rules import central_rule

    config = env_config(args)
    env = FMAEnv(config, num_envs=args.episodes, seed=args.seed)
    episode = rollout(env, heuristic_policy, central_rule, seed=args.seed)
    print(communication_table(config, episode))


# ---- the parser ----
class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line on stderr (exit 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        """Print ``PROG: error: MESSAGE (see 'PROG --help')`` and exit 2."""
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class _Help(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows each default (unless None, False, or already stated), keeps the epilog's lines, and
    shows as required in the usage line the options that :func:`parse` requires."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or action.default is False or "(default:" in text:
            return text
        return super()._get_help_string(action) or text

    def _format_usage(self, usage: Any, actions: Any, groups: Any, prefix: Any) -> str:
        needed = [a for a in actions if getattr(a, "needed", False)]
        for action in needed:
            action.required = True
        try:
            return super()._format_usage(usage, actions, groups, prefix)
        finally:
            for action in needed:
                action.required = False


def _method(text: str) -> str:
    """argparse type of a method name: any case, ``IA-MAPPO`` too -> its canonical name."""
    from iamappo.evaluation.methods import method

    try:
        return method(text).name
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"unknown method {text!r}; valid methods (any case): {', '.join(METHOD_NAMES)}"
        ) from err


def _at_least(minimum: int) -> Callable[[str], int]:
    """argparse type of an integer >= ``minimum``."""

    def count(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = minimum - 1
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= {minimum}")
        return value

    return count


def _pick(text: str) -> str | int:
    """argparse type of ``render --env``: ``split`` or an episode index."""
    if text == "split":
        return text
    if text.isdigit() and int(text) < RENDER_EPISODES:
        return int(text)
    raise argparse.ArgumentTypeError(
        f"{text!r}: expected 'split' or an episode index 0..{RENDER_EPISODES - 1}"
    )


def _run_dir(text: str) -> str:
    """argparse type of a directory in a list that overrides may follow (``--teachers``)."""
    if "=" in text:
        raise argparse.ArgumentTypeError(
            f"{text!r} looks like an override: put overrides before --teachers or after "
            "another option"
        )
    return _path(text)


def _seed(text: str) -> int:
    """argparse type of a seed: an integer in 0..:data:`SEED_MAX`."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer seed in 0..{SEED_MAX}")
    return value


def _path(text: str) -> str:
    """argparse type of any path: refused unless it is UTF-8.

    A name that is not UTF-8 reaches Python as a str with lone surrogates; TensorBoard, the
    records and the printed messages cannot encode it, so it is refused here, before any work,
    rather than half-way through a run.
    """
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise argparse.ArgumentTypeError(
            f"{text!a} is not UTF-8 (the logs and records need UTF-8 paths): rename it or "
            "choose another path"
        ) from None
    return text


def _under_a_file(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` if it is not a directory, else None."""
    for parent in path.parents:
        if parent.exists():
            return None if parent.is_dir() else parent
    return None


def _out_dir(text: str) -> str:
    """argparse type of an output directory: not a file, nor under one."""
    path = Path(_path(text))
    if path.exists() and not path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a file, not a directory: choose another")
    blocked = _under_a_file(path)
    if blocked is not None:
        raise argparse.ArgumentTypeError(f"{text} is under {blocked}, a file: choose another")
    return text


def _out_file(suffixes: Callable[[], Sequence[str]], what: str) -> Callable[[str], str]:
    """argparse type of an output file of one of ``suffixes()``: not a directory, nor under a
    file."""

    def out(text: str) -> str:
        path = Path(_path(text))
        if path.is_dir():
            raise argparse.ArgumentTypeError(f"{text} is a directory: give a {what} file name")
        allowed = suffixes()
        if path.suffix.lower() not in allowed:
            raise argparse.ArgumentTypeError(
                f"{text}: a {what} file name ends in {' or '.join(map(repr, allowed))}"
            )
        blocked = _under_a_file(path)
        if blocked is not None:
            raise argparse.ArgumentTypeError(f"{text} is under {blocked}, a file: choose another")
        return text

    return out


def _figure_suffixes() -> list[str]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    return [f".{kind}" for kind in FigureCanvasAgg.get_supported_filetypes()]


class _Commands:
    """Adds commands (and their deprecated aliases) to the top-level parser."""

    def __init__(self, parser: argparse.ArgumentParser) -> None:
        self.sub = parser.add_subparsers(
            dest="command", metavar="COMMAND", required=True, title="commands"
        )

    def add(
        self,
        name: str,
        help: str,
        func: Handler,
        arguments: Callable[[argparse.ArgumentParser], None],
        alias: str | None = None,
    ) -> None:
        """Command ``name`` (listed in the help) and, hidden, its deprecated ``alias``; both take
        the arguments that ``arguments`` adds."""
        for used in (name, alias):
            if used is None:
                continue
            shown = {"help": help} if used == name else {}
            p = self.sub.add_parser(used, description=help, formatter_class=_Help, **shown)
            p.set_defaults(func=func, parser=p, used=used, name=name, renamed=[], needs=[])
            _debug(p, default=argparse.SUPPRESS)  # given after the command, it still counts
            arguments(p)


def _debug(p: argparse.ArgumentParser, default: Any = False) -> None:
    p.add_argument(
        "--debug",
        action="store_true",
        default=default,
        help="on an error, raise it with its traceback instead of printing one line",
    )


def _renamed(p: argparse.ArgumentParser, old: str, new: str, dest: str, **kwargs: Any) -> None:
    """A hidden deprecated spelling ``old`` of option ``new`` (dest ``dest``); a positional
    ``old`` (no leading ``-``) is an optional run directory meaning ``new RUN``."""
    if old.startswith("-"):
        p.add_argument(old, dest=f"old_{dest}", help=argparse.SUPPRESS, **kwargs)
        spelled = (old, new)
    else:
        p.add_argument(f"old_{dest}", nargs="?", help=argparse.SUPPRESS, **kwargs)
        spelled = (old, f"{new} {old}")
    p.get_default("renamed").append((f"old_{dest}", dest, *spelled))


def _needed(p: argparse.ArgumentParser, flag: str, **kwargs: Any) -> None:
    """Option ``flag``, required by :func:`parse` rather than argparse (its old spelling may
    give it instead)."""
    action = p.add_argument(flag, **kwargs)
    action.needed = True  # type: ignore[attr-defined]
    p.get_default("needs").append((action.dest, flag))


def _overrides(
    p: argparse.ArgumentParser, what: str, example: str, metavar: str = "section.key=value"
) -> None:
    p.add_argument("--config", type=_path, metavar="FILE", help=f"YAML file of {what} fields")
    p.add_argument(
        "overrides",
        nargs="*",
        metavar=metavar,
        help=f"{what} overrides after --config and the flags, e.g. {example}; "
        "a bare key=value where only one field has that name",
    )


def _device(
    p: argparse.ArgumentParser, trains: bool = False, what: str = "the policies run on"
) -> None:
    if trains:
        p.add_argument(
            "--device",
            help="torch device to train on, e.g. cuda (default: cpu, or the --config file's)",
        )
    else:
        p.add_argument("--device", default="cpu", help=f"torch device {what}, e.g. cuda")


def _evaluation(p: argparse.ArgumentParser, minimum: int, after: bool = False) -> None:
    what = "evaluation episodes afterwards (0: none)" if after else "evaluation episodes"
    p.add_argument("--episodes", type=_at_least(minimum), default=600, metavar="N", help=what)
    p.add_argument("--seed", type=_seed, default=12345, help="seed of the evaluation episodes")


def _stage(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out", type=_out_dir, required=True, metavar="DIR", help="run directory of this stage"
    )
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")


def _teacher_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--formation", type=int, choices=FORMATIONS, required=True, help="formation size c"
    )
    _task_arg(p)
    _stage(p)
    p.add_argument(
        "--reward",
        choices=REWARDS,
        help="the paper's R; R+split, R plus the R_f each agent's F4 team would have while "
        "in F8; R+shape, R plus its group's formation error without the tolerance phi_f (a "
        "point pays); R+split+shape, both; R+R_at, R plus the pull of the groups' centres "
        "together; or one term alone "
        "to check it is learnable by itself (default: R, or the --config file's)",
    )
    p.add_argument(
        "--partner",
        type=_path,
        action="append",
        metavar="DIR",
        help="with division=central: a teacher of another formation that plays the agents "
        "the central rule puts there (once per other formation)",
    )
    _device(p, trains=True)
    _overrides(
        p,
        "TeacherConfig (sections env, mappo)",
        "mappo.total_env_steps=200000 env.episode_length=100",
    )


def _evaluate_teacher_args(p: argparse.ArgumentParser) -> None:
    _needed(p, "--run", type=_path, metavar="DIR", help="the teacher's run directory")
    _renamed(p, "RUN", "--run", "run", type=_path)
    _evaluation(p, 1)
    _device(p)


def _distill_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--teachers",
        nargs="+",
        type=_run_dir,
        required=True,
        metavar="DIR",
        help="the teachers' run directories, one per formation (e.g. runs/t8 runs/t4)",
    )
    _stage(p)
    _evaluation(p, 0, after=True)
    _device(p, trains=True)
    _overrides(p, "DistillConfig", "epochs=20")


def _evaluate_distill_args(p: argparse.ArgumentParser) -> None:
    _needed(p, "--run", type=_path, metavar="DIR", help="the distill run directory")
    _renamed(p, "RUN", "--run", "run", type=_path)
    p.add_argument(
        "--teachers",
        nargs="+",
        type=_run_dir,
        required=True,
        metavar="DIR",
        help="the teachers' run directories it was distilled from",
    )
    _evaluation(p, 1)
    _device(p)


def _imitate_args(p: argparse.ArgumentParser) -> None:
    _needed(
        p, "--distill", type=_path, metavar="DIR", help="the distill run directory (its pi_s acts)"
    )
    _renamed(p, "--student", "--distill", "distill", type=_path)
    _stage(p)
    _evaluation(p, 0, after=True)
    _device(p, trains=True)
    _overrides(p, "ImitateConfig", "epochs=20")


def _finetune_args(p: argparse.ArgumentParser) -> None:
    _needed(
        p,
        "--rule",
        choices=RULES,
        help="the frozen division rule: ce, the central rule (AT-MAPPO), or il, the imitated "
        "pi_f (IA-MAPPO)",
    )
    _renamed(p, "--division", "--rule", "rule", choices=RULES)
    _needed(
        p,
        "--distill",
        type=_path,
        metavar="DIR",
        help="the distill run directory (pi_s to fine-tune)",
    )
    _renamed(p, "--student", "--distill", "distill", type=_path)
    p.add_argument(
        "--imitate",
        type=_path,
        metavar="DIR",
        help="the imitate run directory (pi_f; needed by --rule il)",
    )
    _renamed(p, "--division-dir", "--imitate", "imitate", type=_path)
    p.add_argument(
        "--at",
        type=_path,
        metavar="DIR",
        help="an AT run directory (finetune --rule ce of the same --distill) whose pi_s "
        "--rule il takes, with from_at=start (it starts from it) or from_at=candidate (one "
        "more candidate of the selection)",
    )
    _stage(p)
    _device(p, trains=True)
    _overrides(p, "FinetuneConfig (reward, w_at, section mappo)", "mappo.total_env_steps=40000")


def _reproduce_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--preset",
        default="quick",
        choices=PRESET_NAMES,
        help="smoke (seconds; checks the plumbing, its numbers mean nothing), quick (minutes) "
        "or paper (the budgets of docs/results.md)",
    )
    p.add_argument(
        "--out",
        type=_out_dir,
        metavar="DIR",
        help="run directory (default: runs/PRESET, or runs/PRESET-seedS)",
    )
    p.add_argument("--seed", type=_seed, default=0, help="seed of every stage")
    p.add_argument(
        "--jobs",
        type=_at_least(1),
        default=1,
        help="stages run side by side, each in its own process with CPUs/JOBS torch threads "
        "(finetune_ce and finetune_ce2 with imitate and finetune_il, select_ce with "
        "finetune_il and select_il; the teachers, one after the other, distill, evaluate and "
        "report, which nothing can run beside, with every CPU, as select_il without "
        "select_ce); 2 on a 2-core machine takes about 81 %% of the time of 1 at the paper "
        "preset",
    )
    _task_arg(p)
    _device(p, what="every stage trains and evaluates on")


def _pretrained_or_run(p: argparse.ArgumentParser) -> None:
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument(
        "--run",
        type=_path,
        metavar="DIR",
        help="a reproduce run directory (one directory per stage)",
    )
    source.add_argument(
        "--pretrained", action="store_true", help="the policies shipped in the package"
    )


def _evaluate_args(p: argparse.ArgumentParser) -> None:
    _pretrained_or_run(p)
    p.add_argument(
        "--methods",
        nargs="+",
        type=_method,
        default=list(METHOD_NAMES),
        metavar="METHOD",
        help=f"methods, any case (default: all, {' '.join(METHOD_NAMES)})",
    )
    _evaluation(p, 2)  # a 95 % CI needs two episodes
    p.add_argument(
        "--out",
        type=_out_dir,
        default="runs/evaluate",
        metavar="DIR",
        help="directory for metrics.json/.csv/.md",
    )
    p.add_argument(
        "--actions",
        choices=("mean", "sampled"),
        default="mean",
        help="how each learned pi_s acts: its mean action, or a sample of its Gaussian",
    )
    p.add_argument(
        "--workers",
        type=_at_least(1),
        default=1,
        metavar="N",
        help="measure the methods in N processes of one torch thread each, e.g. one per CPU: "
        "the same numbers, sooner (default: 1, in this process)",
    )
    _device(p)


def _render_args(p: argparse.ArgumentParser) -> None:
    _pretrained_or_run(p)
    p.add_argument(
        "--method",
        type=_method,
        required=True,
        help=f"the method to draw, any case: {', '.join(METHOD_NAMES)}",
    )
    p.add_argument(
        "--out",
        type=_out_file(lambda: [".gif"], "GIF"),
        required=True,
        metavar="FILE",
        help="GIF file",
    )
    p.add_argument("--seed", type=_seed, default=0, help="seed of the episodes")
    p.add_argument(
        "--env",
        type=_pick,
        default="split",
        metavar="split|INDEX",
        help=f"which of the {RENDER_EPISODES} seeded episodes to draw: split (one whose swarm "
        "splits and re-unites) or its index",
    )
    _device(p)


def _plot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dirs", nargs="+", type=_path, help="run directories of one stage")
    p.add_argument(
        "--out",
        type=_out_file(_figure_suffixes, "figure"),
        required=True,
        metavar="FILE",
        help="PNG file (or another format matplotlib writes: .pdf, .svg, ...)",
    )
    p.add_argument("--columns", nargs="+", help="metrics.csv columns (default: by stage)")
    p.add_argument("--labels", nargs="+", help="legend label per run (default: dir names)")
    p.add_argument("--window", type=_at_least(1), default=10, help="trailing-mean window (rows)")


def _env_args(episodes: int, out: bool) -> Callable[[argparse.ArgumentParser], None]:
    def arguments(p: argparse.ArgumentParser) -> None:
        if out:
            p.add_argument(
                "--out", type=_out_dir, default="runs/demo", metavar="DIR", help="output directory"
            )
        p.add_argument(
            "--episodes",
            type=_at_least(1),
            default=episodes,
            metavar="N",
            help="episodes run in parallel",
        )
        p.add_argument("--seed", type=_seed, default=0, help="seed of the episodes")
        _task_arg(p)
        _overrides(p, "FMAConfig", "episode_length=100 (or env.episode_length=100)", "key=value")

    return arguments


def build_parser() -> argparse.ArgumentParser:
    """The ``iamappo`` parser: one sub-command per stage and tool, plus deprecated aliases."""
    parser = _Parser(
        prog="iamappo",
        description=__doc__.split("\n\n", 1)[0].replace("``", "'"),
        formatter_class=_Help,
        epilog=EXAMPLES,
    )
    parser.add_argument("--version", action="version", version=f"iamappo {__version__}")
    _debug(parser)
    commands = _Commands(parser)
    add = commands.add
    add(
        "reproduce",
        "every stage, cached and resumable, then report.md",
        _reproduce,
        _reproduce_args,
    )
    add(
        "sweep",
        "one reproduce pipeline per seed (and grid cell) on Ray, then the aggregate",
        _sweep,
        _sweep_args,
    )
    add(
        "aggregate",
        "results over the seeds of a sweep: IQM, bootstrap CIs, P(X > Y), verdicts",
        _aggregate,
        _aggregate_args,
    )
    add(
        "teacher",
        "stage 1: a MAPPO teacher for one formation",
        _teacher,
        _teacher_args,
        alias="train-teacher",
    )
    add(
        "evaluate-teacher",
        "a teacher vs the scripted controller vs random actions",
        _evaluate_teacher,
        _evaluate_teacher_args,
    )
    add("distill", "stage 2: distil the teachers into one student pi_s", _distill, _distill_args)
    add(
        "evaluate-distill",
        "the student vs each teacher on the same episodes",
        _evaluate_distill,
        _evaluate_distill_args,
        alias="evaluate-student",
    )
    add("imitate", "stage 3: pi_f imitates the central division rule", _imitate, _imitate_args)
    add(
        "finetune",
        "stage 4: fine-tune pi_s under a frozen division rule (AT- / IA-MAPPO)",
        _finetune,
        _finetune_args,
    )
    add(
        "evaluate",
        "methods on the same seeded episodes: a table and metrics.json/.csv/.md",
        _evaluate,
        _evaluate_args,
    )
    add("render", "one episode of a method as a GIF", _render, _render_args)
    add("plot", "learning curves of run directories (metrics.csv) as PNG", _plot, _plot_args)
    add(
        "demo",
        "the scripted swarm under the central division rule: GIF + reward plot",
        _demo,
        _env_args(16, out=True),
    )
    add(
        "comm",
        "communication per episode beside the paper's Table III",
        _comm,
        _env_args(100, out=False),
    )
    return parser


def deprecated(old: str, new: str) -> None:
    """One line on stderr: ``old`` still works until :data:`REMOVED_IN`; use ``new``."""
    print(
        f"iamappo: '{old}' is deprecated and will be removed in {REMOVED_IN}; use 'iamappo {new}'",
        file=sys.stderr,
    )


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """Parse the command line; warn about each deprecated spelling and apply it (usage errors
    exit 2 with one line)."""
    args = build_parser().parse_args(argv)
    if args.used != args.name:
        deprecated(args.used, args.name)
    for old_dest, dest, old, new in args.renamed:
        value = getattr(args, old_dest)
        if value is None:
            continue
        deprecated(f"{args.used} {old}", f"{args.name} {new}")
        if getattr(args, dest) is not None:
            args.parser.error(f"give {new.split()[0]} only, not also its old spelling {old}")
        setattr(args, dest, value)
    missing = [flag for dest, flag in args.needs if getattr(args, dest) is None]
    if missing:
        args.parser.error(f"the following arguments are required: {', '.join(missing)}")
    return args


def _fail(kind: str, err: Exception | str) -> None:
    print(f"iamappo: {kind}: {' '.join(str(err).split())}", file=sys.stderr)


def mount_point(path: str | Path) -> Path:
    """The mount point of the file system that holds ``path`` (or would hold it)."""
    at = Path(os.path.abspath(path))
    while not at.exists() and at != at.parent:
        at = at.parent
    while not os.path.ismount(at) and at != at.parent:
        at = at.parent
    return at


def device_of(mount: Path) -> str:
    """The device mounted at ``mount`` (``/dev/sda1``, ``overlay``, ...) from /proc/self/mounts
    where there is one, else its device number ``major:minor``."""
    try:
        with open("/proc/self/mounts", encoding="utf-8", errors="replace") as f:
            entries = [line.split() for line in f]
    except OSError:
        entries = []
    found = None
    for entry in entries:  # spaces and the like in a mount point are octal escapes there
        if len(entry) >= 2 and _unescape_mount(entry[1]) == str(mount):
            found = entry[0]  # the last entry mounted there is the one in use
    if found is not None:
        return found
    st_dev = os.stat(mount).st_dev
    return f"device {os.major(st_dev)}:{os.minor(st_dev)}"


def _unescape_mount(text: str) -> str:
    for code, char in (("\\040", " "), ("\\011", "\t"), ("\\012", "\n"), ("\\134", "\\")):
        text = text.replace(code, char)
    return text


def disk_error(err: OSError, args: argparse.Namespace) -> str:
    """One line for an OSError: the path (the error's, else ``--out``), the problem and the fix;
    a full or read-only disk is named by its device and mount point."""
    path = str(err.filename or getattr(args, "out", None) or os.getcwd())
    if err.errno in (errno.ENOSPC, errno.EDQUOT):
        mount = mount_point(path)
        return (
            f"no space left on {device_of(mount)} (mounted at {mount}) writing {path}: free "
            "space there (or choose --out on another disk) and run the same command again, "
            "with --resume for a stage command (reproduce resumes by itself); the stages that "
            "finished are intact (every file is written whole or not at all, its record last)"
        )
    if err.errno == errno.EROFS:
        mount = mount_point(path)
        return (
            f"cannot write {path}: {device_of(mount)} (mounted at {mount}) is a read-only file "
            "system; choose --out on a writable disk"
        )
    if err.errno in (errno.EACCES, errno.EPERM):
        return (
            f"permission denied on {path}: choose paths (--out) you may read and write, or "
            "change their permissions"
        )
    return f"{path}: {err.strerror or err}"


USER_ERRORS: tuple[tuple[type[Exception], str, int], ...] = (
    (ConfigError, "configuration error", 2),
    (CheckpointError, "checkpoint error", 2),
    (LockError, "run directory in use", 2),
    (TrainingError, "training stopped", 1),
    (OSError, "file error", 2),  # a disk problem: full, read-only, not permitted, ...
)
"""The errors :func:`main` prints as one line: (type, what the line calls it, exit status)."""


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns the exit status (0: done or help shown; 2: a usage error, a bad
    configuration or artifact, a directory in use, a file that cannot be read or written; 1:
    training stopped), each error as one line on stderr, or raised with its traceback under
    ``--debug``."""
    try:
        args = parse(argv)
    except SystemExit as stop:  # argparse exits after --help, --version and usage errors
        return stop.code if isinstance(stop.code, int) else 0
    try:
        args.func(args)
    except tuple(kind for kind, _, _ in USER_ERRORS) as err:
        if args.debug:
            raise
        what, status = next((w, s) for kind, w, s in USER_ERRORS if isinstance(err, kind))
        _fail(what, disk_error(err, args) if isinstance(err, OSError) else err)
        return status
    return 0


if __name__ == "__main__":
    sys.exit(main())
