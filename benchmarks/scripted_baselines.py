"""Task sanity figures: the scripted controller under each division rule, and random actions.

Prints a markdown table of per-episode means over E seeded episodes (same seeds for every row):
return R and its terms, event counts, and neighbours per agent.

    python benchmarks/scripted_baselines.py --episodes 40 --seed 0
"""

from __future__ import annotations

import argparse

from iamappo.env import FMAConfig, FMAEnv
from iamappo.hierarchy.rollout import heuristic_policy, random_policy, rollout
from iamappo.hierarchy.rules import central_rule, fixed_rule, random_rule

ROWS = {
    "scripted, held in F8": (heuristic_policy, fixed_rule(8)),
    "scripted, central rule": (heuristic_policy, central_rule),
    "scripted, held in F4": (heuristic_policy, fixed_rule(4)),
    "scripted, random division (RAN)": (heuristic_policy, random_rule),
    "random actions, central rule": (random_policy, central_rule),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = FMAEnv(FMAConfig(), num_envs=args.episodes, seed=args.seed)
    print(
        "| controller | R | R_f | R_a | R_e | R_at | collisions | disconnections | out of area "
        "| switches | neighbours/agent |"
    )
    print("|---" * 11 + "|")
    for name, (policy, division) in ROWS.items():
        episode = rollout(env, policy, division, seed=args.seed)
        r = episode.returns.mean(0).tolist()
        e = episode.event_totals.float().mean(0).tolist()
        neighbours = episode.neighbour_count.float().mean().item()
        cells = [f"{x:.1f}" for x in r + e] + [f"{neighbours:.2f}"]
        print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
