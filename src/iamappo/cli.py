"""The ``iamappo`` command line: composes the package's stages, holds no logic of its own."""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from iamappo.common.checkpoint import CheckpointError
from iamappo.env.config import ConfigError, FMAConfig
from iamappo.mappo.trainer import TrainingError
from iamappo.stages.teacher import TeacherConfig


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """``["key=value", ...]`` -> dict, each value parsed as YAML (numbers, lists, ``.inf``)."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {pair!r}: expected key=value, e.g. episode_length=100")
        out[key] = yaml.safe_load(value)
    return out


def load_config(path: str | None, overrides: Sequence[str]) -> FMAConfig:
    """FMAConfig from an optional YAML file, then ``key=value`` overrides."""
    config = FMAConfig.from_yaml(path) if path else FMAConfig()
    return config.replace(**parse_overrides(overrides)) if overrides else config


def load_teacher_config(
    path: str | None, formation: int, overrides: Sequence[str], reward: str = "R"
) -> TeacherConfig:
    """TeacherConfig from an optional YAML file, ``--formation``, then ``env.k=v``/``mappo.k=v``."""
    data = yaml.safe_load(Path(path).read_text()) if path else {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping with optional keys env, mappo")
    data = {**data, "formation": formation, "reward": reward}
    for key, value in parse_overrides(overrides).items():
        section, _, field = key.partition(".")
        if section not in ("env", "mappo") or not field:
            raise ConfigError(
                f"override {key!r}: write env.FIELD=VALUE or mappo.FIELD=VALUE, "
                "e.g. mappo.total_env_steps=200000"
            )
        data[section] = {**data.get(section, {}), field: value}
    return TeacherConfig.from_dict(data)


def load_stage_config(cls: Any, path: str | None, overrides: Sequence[str]) -> Any:
    """A stage's config (``cls.from_dict``) from an optional YAML file, then ``key=value``
    overrides; ``section.key=value`` sets a field of a nested section (e.g. ``mappo.*``)."""
    data = yaml.safe_load(Path(path).read_text()) if path else {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of {cls.__name__} fields")
    for key, value in parse_overrides(overrides).items():
        section, _, field = key.partition(".")
        if field:
            data[section] = {**data.get(section, {}), field: value}
        else:
            data[key] = value
    return cls.from_dict(data)


def _print_table(rows: dict[str, dict[str, float]], keys: Sequence[str]) -> None:
    print("| | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, m in rows.items():
        print(f"| {name} | " + " | ".join(f"{m[k]:.3f}" for k in keys) + " |")


def _distill(args: argparse.Namespace) -> None:
    from iamappo.stages.distill import DistillConfig, train_student

    config = load_stage_config(DistillConfig, args.config, args.overrides)
    out = train_student(config, args.teachers, args.out, resume=args.resume)
    print(f"student written to {out}")
    if args.episodes:
        _report_student(out, args.teachers, args.episodes, args.seed)


def _report_student(student: str, teachers: Sequence[str], episodes: int, seed: int) -> None:
    from iamappo.stages.distill import evaluate_student

    for c, r in evaluate_student(student, teachers, episodes=episodes, seed=seed).items():
        print(
            f"\nF{c}: action MSE to the teacher on held-out states {r['action_mse']:.5f}; "
            f"R student / R teacher = {r['penalty_ratio']:.3f} "
            f"({'meets' if r['meets_bar'] else 'misses'} the bar <= 1/0.9)"
        )
        _print_table({"teacher": r["teacher"], "student": r["student"]}, EVAL_KEYS)


def _evaluate_student(args: argparse.Namespace) -> None:
    _report_student(args.run_dir, args.teachers, args.episodes, args.seed)


def _imitate(args: argparse.Namespace) -> None:
    from iamappo.common.artifact import artifact_id
    from iamappo.stages.distill import load_student
    from iamappo.stages.imitate import (
        ImitationConfig,
        evaluate_division,
        load_division,
        train_imitation,
    )
    from iamappo.stages.teacher import actor_policy

    config = load_stage_config(ImitationConfig, args.config, args.overrides)
    student, meta = load_student(args.student, device=config.device)
    env = FMAConfig.from_dict(meta["env"])
    policy = actor_policy(student)
    upstream = artifact_id(args.student)
    out = train_imitation(config, env, policy, args.out, upstream, resume=args.resume)
    print(f"division policy pi_f written to {out}")
    if args.episodes:
        pi_f, _ = load_division(out, device=config.device)
        report = evaluate_division(pi_f, env, policy, args.episodes, args.seed, config.device)
        print(f"on {args.episodes} fresh CE-MAPPO episodes (seed {args.seed}):")
        for key, value in report.items():
            print(f"  {key:>22s} {value:.4f}")


def _finetune(args: argparse.Namespace) -> None:
    from iamappo.stages.finetune import FinetuneConfig, finetune

    config = load_stage_config(FinetuneConfig, args.config, args.overrides)
    config = dataclasses.replace(config, division=args.division)
    out = finetune(config, args.student, args.out, args.division_dir, resume=args.resume)
    print(f"fine-tuned pi_s ({'AT' if args.division == 'ce' else 'IA'}-MAPPO) written to {out}")


def _plot(args: argparse.Namespace) -> None:
    from iamappo.evaluation.plots import CURVES, plot_curves, stage_of

    labels = args.labels or [Path(d).name for d in args.run_dirs]
    if len(labels) != len(args.run_dirs):
        raise ConfigError(f"--labels: give one label per run directory ({len(args.run_dirs)})")
    columns = args.columns or CURVES[stage_of(args.run_dirs[0])]
    runs = dict(zip(labels, args.run_dirs, strict=True))
    print(f"wrote {plot_curves(runs, args.out, columns, window=args.window)}")


def _artifacts(args: argparse.Namespace) -> Any:
    from iamappo.evaluation.methods import Artifacts
    from iamappo.evaluation.shipped import pretrained_artifacts

    if args.pretrained == bool(args.run):
        raise ConfigError("give either --run DIR (a reproduce run) or --pretrained")
    return pretrained_artifacts() if args.pretrained else Artifacts.in_run(args.run)


def _reproduce(args: argparse.Namespace) -> None:
    from iamappo.pipeline.reproduce import PRESETS, eta_minutes, reproduce

    out = args.out or f"runs/{args.preset}" + (f"-seed{args.seed}" if args.seed else "")
    if args.preset in PRESETS:
        print(f"preset {args.preset}: about {eta_minutes(PRESETS[args.preset]):.0f} min on 2 cores")
    report = reproduce(out, args.preset, seed=args.seed)
    text = (report / "report.md").read_text()
    claims = text.split("## The paper's claims", 1)[1].split("##", 1)[0].strip()
    print(f"\n{claims}\n\nwrote {report / 'report.md'} (figures and GIF beside it)")


def _evaluate(args: argparse.Namespace) -> None:
    from iamappo.evaluation.evaluate import communication_table, evaluate_methods, write

    result = evaluate_methods(
        _artifacts(args), args.methods, episodes=args.episodes, seed=args.seed, skip_missing=True
    )
    paths = write(result, args.out)
    print(paths["md"].read_text())
    print(communication_table(result))
    for name, why in result.skipped.items():
        print(f"skipped {name}: {why}")
    print(f"wrote {', '.join(str(p) for p in paths.values())}")


def _render(args: argparse.Namespace) -> None:
    from iamappo.evaluation.render import render_method

    shown = render_method(_artifacts(args), args.method, args.out, seed=args.seed)
    state = (
        "splits and re-unites" if shown.reunited else "splits" if shown.split else "stays united"
    )
    print(f"wrote {shown.gif}: {shown.method}, env {shown.env_index}, its swarm {state}")


EVAL_KEYS = ("R", "R_ci95", "R_f", "R_a", "R_e", "collisions", "out_of_area", "formation_ok")


def _train_teacher(args: argparse.Namespace) -> None:
    from iamappo.stages.teacher import train_teacher

    config = load_teacher_config(args.config, args.formation, args.overrides, args.reward)
    out = train_teacher(config, args.out, resume=args.resume)
    print(f"teacher F{config.formation} written to {out}")


def _evaluate_teacher(args: argparse.Namespace) -> None:
    from iamappo.stages.teacher import evaluate_teacher

    results = evaluate_teacher(args.run_dir, episodes=args.episodes, seed=args.seed)
    _print_table(results, EVAL_KEYS)


def _demo(args: argparse.Namespace) -> None:
    from iamappo.evaluation.demo import run_demo

    config = load_config(args.config, args.overrides)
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

    config = load_config(args.config, args.overrides)
    env = FMAEnv(config, num_envs=args.episodes, seed=args.seed)
    episode = rollout(env, heuristic_policy, central_rule, seed=args.seed)
    print(communication_table(config, episode))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="iamappo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    def with_config(p: argparse.ArgumentParser) -> None:
        p.add_argument("--config", help="YAML file of FMAConfig fields")
        p.add_argument("--seed", type=int, default=0, help="seed of the episodes")
        p.add_argument(
            "overrides", nargs="*", metavar="key=value", help="FMAConfig field overrides"
        )

    demo = sub.add_parser(
        "demo", help="scripted swarm under the central division rule: GIF + reward plot"
    )
    demo.add_argument("--out", default="runs/demo", help="output directory")
    demo.add_argument("--episodes", type=int, default=16, help="episodes run in parallel")
    with_config(demo)
    demo.set_defaults(func=_demo)

    teacher = sub.add_parser("train-teacher", help="stage 1: MAPPO teacher for one formation")
    teacher.add_argument("--formation", type=int, required=True, help="formation size, e.g. 8 or 4")
    teacher.add_argument("--out", required=True, help="run directory")
    teacher.add_argument("--config", help="YAML with optional sections env: and mappo:")
    teacher.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    teacher.add_argument(
        "--reward",
        default="R",
        choices=["R", "R_f", "R_a", "R_e"],
        help="the paper's R (default), or one term alone to check it is learnable by itself",
    )
    teacher.add_argument(
        "overrides", nargs="*", metavar="section.key=value", help="env.* or mappo.* overrides"
    )
    teacher.set_defaults(func=_train_teacher)

    evaluate = sub.add_parser("evaluate-teacher", help="teacher vs scripted vs random actions")
    evaluate.add_argument("run_dir")
    evaluate.add_argument("--episodes", type=int, default=600)
    evaluate.add_argument("--seed", type=int, default=12345)
    evaluate.set_defaults(func=_evaluate_teacher)

    def stage(name: str, help: str, upstream: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, help=help)
        p.add_argument("--out", required=True, help="run directory of this stage")
        p.add_argument("--config", help="YAML of the stage's config fields")
        p.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
        p.add_argument("overrides", nargs="*", metavar="key=value", help=f"{upstream} overrides")
        return p

    distill = stage(
        "distill", "stage 2: distil the teachers into one student pi_s", "DistillConfig"
    )
    distill.add_argument("--teachers", nargs="+", required=True, help="teacher run directories")
    distill.add_argument(
        "--episodes", type=int, default=600, help="evaluation episodes afterwards (0: none)"
    )
    distill.add_argument("--seed", type=int, default=12345, help="seed of the evaluation")
    distill.set_defaults(func=_distill)

    student = sub.add_parser("evaluate-student", help="student vs each teacher, same episodes")
    student.add_argument("run_dir")
    student.add_argument("--teachers", nargs="+", required=True, help="teacher run directories")
    student.add_argument("--episodes", type=int, default=600)
    student.add_argument("--seed", type=int, default=12345)
    student.set_defaults(func=_evaluate_student)

    imitate = stage("imitate", "stage 3: imitate the central rule with pi_f", "ImitationConfig")
    imitate.add_argument("--student", required=True, help="the distillation run directory")
    imitate.add_argument(
        "--episodes", type=int, default=600, help="evaluation episodes afterwards (0: none)"
    )
    imitate.add_argument("--seed", type=int, default=12345, help="seed of the evaluation")
    imitate.set_defaults(func=_imitate)

    tune = stage(
        "finetune",
        "stage 4: alternative training of pi_s under a frozen division rule (AT / IA)",
        "FinetuneConfig (reward, w_at, mappo.*)",
    )
    tune.add_argument("--division", choices=["ce", "il"], required=True, help="frozen rule")
    tune.add_argument("--student", required=True, help="the distillation run directory")
    tune.add_argument("--division-dir", help="the imitation run directory (--division il)")
    tune.set_defaults(func=_finetune)

    repro = sub.add_parser("reproduce", help="every stage, cached and resumable, then report.md")
    repro.add_argument("--preset", default="quick", help="quick (minutes), paper, or smoke")
    repro.add_argument("--out", help="run directory (default runs/PRESET, runs/PRESET-seedS)")
    repro.add_argument("--seed", type=int, default=0, help="seed of every stage")
    repro.set_defaults(func=_reproduce)

    methods = ["RAN", "CE", "AT", "LF", "IL", "IA"]
    ev = sub.add_parser("evaluate", help="methods on the same seeded episodes: metrics + tables")
    ev.add_argument("--run", help="a reproduce run directory (its stage dirs)")
    ev.add_argument("--pretrained", action="store_true", help="the policies shipped in the package")
    ev.add_argument("--methods", nargs="+", default=methods, help="default: all six")
    ev.add_argument("--episodes", type=int, default=600)
    ev.add_argument("--seed", type=int, default=12345)
    ev.add_argument("--out", default="runs/evaluate", help="directory for metrics.json/.csv/.md")
    ev.set_defaults(func=_evaluate)

    render = sub.add_parser("render", help="one episode of a method as a GIF")
    render.add_argument("--run", help="a reproduce run directory")
    render.add_argument("--pretrained", action="store_true", help="the shipped policies")
    render.add_argument("--method", required=True, choices=methods)
    render.add_argument("--out", required=True, help="GIF file")
    render.add_argument("--seed", type=int, default=0)
    render.set_defaults(func=_render)

    plot = sub.add_parser("plot", help="learning curves of run directories (metrics.csv) as PNG")
    plot.add_argument("run_dirs", nargs="+", help="run directories of one stage")
    plot.add_argument("--out", required=True, help="PNG file")
    plot.add_argument("--columns", nargs="+", help="metrics.csv columns (default: by stage)")
    plot.add_argument("--labels", nargs="+", help="legend label per run (default: dir names)")
    plot.add_argument("--window", type=int, default=10, help="trailing-mean window (rows)")
    plot.set_defaults(func=_plot)

    comm = sub.add_parser("comm", help="communication per episode beside the paper's Table III")
    comm.add_argument("--episodes", type=int, default=100, help="episodes run in parallel")
    with_config(comm)
    comm.set_defaults(func=_comm)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except ConfigError as err:
        print(f"iamappo: configuration error: {err}", file=sys.stderr)
        return 2
    except CheckpointError as err:
        print(f"iamappo: checkpoint error: {err}", file=sys.stderr)
        return 2
    except TrainingError as err:
        print(f"iamappo: training stopped: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
