"""How much formation the central rule's chatter costs: the paper's rule beside a variant
that judges a re-union on the group it would make (``rules.HysteresisRule``).

The same seeded episodes for every row: the scripted controller under the paper's central rule
and under the variant at each margin; with ``--run`` also the distilled pi_s of a reproduce run
(CE-MAPPO) and its pi_s fine-tuned under CE (AT-MAPPO), mean actions. Prints a markdown table
of R, the share of steps with every group within phi_f (R_f = 0), the share of steps on which
the swarm is split, switches, collisions and out-of-area agent-steps per episode.

    python benchmarks/hysteresis.py --episodes 600 --seed 12345 --run runs/paper
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from iamappo.env import FMAConfig, FMAEnv
from iamappo.evaluation.evaluate import step_shares
from iamappo.evaluation.methods import Artifacts, build
from iamappo.hierarchy.rollout import heuristic_policy, rollout, summarise
from iamappo.hierarchy.rules import HysteresisRule, central_rule
from iamappo.stages import distill


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--margins", type=float, nargs="+", default=[0.0, 0.5, 1.0])
    parser.add_argument("--run", type=Path, help="a reproduce run directory (CE and AT rows)")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = FMAConfig()
    policies = {"scripted": heuristic_policy}
    if args.run is not None:
        artifacts = Artifacts.in_run(args.run)
        config = FMAConfig.from_dict(distill.load(artifacts.distill)[1].env)
        for name, label in (("CE", "pi_s (CE)"), ("AT", "pi_s fine-tuned under CE (AT)")):
            policies[label] = build(name, artifacts)[1]
    rules = {"central rule (paper)": central_rule}
    rules |= {f"hysteresis, margin {m:g} m": HysteresisRule(m) for m in args.margins}
    env = FMAEnv(config, num_envs=args.episodes, seed=args.seed)
    print(f"{args.episodes} episodes, seed {args.seed}\n")
    print("| acting | division | R | R_f = 0 | split | switches | collisions | out of area |")
    print("|---" * 8 + "|")
    for label, policy in policies.items():
        for name, rule in rules.items():
            episode = rollout(env, policy, rule, seed=args.seed)
            m = summarise(episode)
            split = float(step_shares(episode, config)[:, 1].mean())
            print(
                f"| {label} | {name} | {m['R']:.1f} | {m['formation_ok']:.0%} | {split:.0%} "
                f"| {m['switches']:.0f} | {m['collisions']:.2f} | {m['out_of_area']:.2f} |"
            )


if __name__ == "__main__":
    main()
