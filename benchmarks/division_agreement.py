"""Where pi_f disagrees with the central rule: agreement binned by beta_i.

beta_i is the distance from agent i's current group centre to the pursuer, which the central
rule compares with 2.8 m. CE-MAPPO episodes (central rule decides, pi_s acts), closed loop.

    python benchmarks/division_agreement.py --pretrained --episodes 200 --seed 777
    python benchmarks/division_agreement.py --run runs/paper
"""

from __future__ import annotations

import argparse
import itertools

import torch

from iamappo.env import FMAConfig, FMAEnv
from iamappo.evaluation.methods import Artifacts
from iamappo.evaluation.shipped import pretrained_artifacts
from iamappo.hierarchy.rollout import actor_policy
from iamappo.hierarchy.rules import (
    LearnedRule,
    aggregate_confidence,
    central_confidence,
    pattern_from_confidence,
)
from iamappo.stages import distill, imitate

EDGES = (0.0, 1.0, 2.0, 2.5, 2.7, 2.9, 3.1, 3.5, 5.0, float("inf"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--run", metavar="DIR", help="a reproduce run directory")
    which.add_argument("--pretrained", action="store_true", help="the shipped policies")
    parser.add_argument("--episodes", type=int, default=200, help="CE-MAPPO episodes (one batch)")
    parser.add_argument("--seed", type=int, default=777, help="seed of the episodes")
    args = parser.parse_args()
    art = pretrained_artifacts() if args.pretrained else Artifacts.in_run(args.run)
    if art.imitate is None:
        parser.error("the run has no imitate stage")
    student, record = distill.load(art.distill)
    pi_f, _ = imitate.load(art.imitate, art.distill)
    learned, policy = LearnedRule(pi_f), actor_policy(student)
    env = FMAEnv(FMAConfig.from_dict(record.env or {}), num_envs=args.episodes, seed=args.seed)
    beta, agree = [], []
    with torch.no_grad():
        for _ in range(env.config.episode_length):
            central = pattern_from_confidence(env.tables, central_confidence(env.tables, env.state))
            phi = aggregate_confidence(learned.confidence(env), env.obs.neighbours)
            agree.append(pattern_from_confidence(env.tables, phi) == central)
            centre = env.tables.group_centre(env.state.p, env.state.pattern)
            beta.append(torch.linalg.vector_norm(centre - env.state.p_e.unsqueeze(-2), dim=-1))
            env.step(policy(env, central), central)
    beta, agree = torch.stack(beta).flatten(), torch.stack(agree).flatten().float()
    print(f"overall agreement {agree.mean():.3f} over {agree.numel()} agent-steps")
    print("| beta_i (m) | share of agent-steps | agreement |\n|---|---:|---:|")
    for lo, hi in itertools.pairwise(EDGES):
        band = (beta >= lo) & (beta < hi)
        share, ok = band.float().mean(), agree[band].mean() if band.any() else float("nan")
        print(f"| [{lo}, {hi}) | {share:.1%} | {ok:.3f} |")


if __name__ == "__main__":
    main()
