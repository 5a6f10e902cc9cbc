"""The command-line options of the benchmarks that measure a trained pipeline's policies."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from iamappo.env import FMAConfig
from iamappo.evaluation.methods import Artifacts
from iamappo.evaluation.shipped import pretrained_artifacts
from iamappo.stages import distill


def policies_parser(description: str, episodes: int, seed: int) -> argparse.ArgumentParser:
    """A parser with ``--run DIR`` or ``--pretrained``, and ``--episodes``, ``--seed``,
    ``--threads``."""
    parser = argparse.ArgumentParser(description=description)
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--run", type=Path, help="a reproduce run directory")
    where.add_argument("--pretrained", action="store_true", help="the shipped policies")
    parser.add_argument("--episodes", type=int, default=episodes)
    parser.add_argument("--seed", type=int, default=seed)
    parser.add_argument("--threads", type=int, default=1)
    return parser


def policies_of(args: argparse.Namespace) -> tuple[Artifacts, FMAConfig]:
    """The artifacts the parsed ``args`` name and their task, with the torch threads set."""
    torch.set_num_threads(args.threads)
    artifacts = pretrained_artifacts() if args.pretrained else Artifacts.in_run(args.run)
    return artifacts, FMAConfig.from_dict(distill.load(artifacts.distill)[1].env)
