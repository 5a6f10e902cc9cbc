"""The ``iamappo`` command line: composes the package's stages, holds no logic of its own."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from iamappo.checkpoint import CheckpointError
from iamappo.env.config import ConfigError, FMAConfig
from iamappo.mappo.trainer import TrainingError
from iamappo.teachers import TeacherConfig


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


def _train_teacher(args: argparse.Namespace) -> None:
    from iamappo.teachers import train_teacher

    config = load_teacher_config(args.config, args.formation, args.overrides, args.reward)
    out = train_teacher(config, args.out, resume=args.resume)
    print(f"teacher F{config.formation} written to {out}")


def _evaluate_teacher(args: argparse.Namespace) -> None:
    from iamappo.teachers import evaluate_teacher

    results = evaluate_teacher(args.run_dir, episodes=args.episodes, seed=args.seed)
    keys = ["R", "R_ci95", "R_f", "R_a", "R_e", "collisions", "out_of_area", "formation_ok"]
    print("| policy | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for name, m in results.items():
        print(f"| {name} | " + " | ".join(f"{m[k]:.3f}" for k in keys) + " |")


def _demo(args: argparse.Namespace) -> None:
    from iamappo.demo import run_demo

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
    from iamappo.demo import communication_table
    from iamappo.division import central_rule
    from iamappo.env.fma import FMAEnv
    from iamappo.rollout import heuristic_policy, rollout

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
