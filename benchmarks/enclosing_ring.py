"""The phi_f slack: an F8 stretched to a ring wider than delta_safe, standing still.

Each agent is pulled to its F8 template vertex scaled to ``--radius`` around the swarm's
current centre; the pursuer chases that centre. Prints R and its terms per episode.

    python benchmarks/enclosing_ring.py --radius 1.0 1.6 1.7 --episodes 200 --seed 12345
"""

from __future__ import annotations

import argparse

import torch

from iamappo.env import FMAConfig, FMAEnv
from iamappo.hierarchy.rollout import Policy, rollout, summarise
from iamappo.hierarchy.rules import fixed_rule


def ring_policy(radius: float) -> Policy:
    """PD pull to the F8 vertices scaled to ``radius`` around the swarm's centre."""

    def policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
        k = env.config.formation_index(8)
        slots = env.tables.slot[k] / env.config.template_radii[k] * radius
        target = env.state.p.mean(1, keepdim=True) + slots
        return (2.0 * (target - env.state.p) - env.state.v).clamp(-1, 1)

    return policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--radius", type=float, nargs="+", default=[1.0, 1.6, 1.7])
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=12345)
    args = parser.parse_args()
    keys = ("R", "R_f", "R_a", "R_e", "collisions", "out_of_area")
    print("| ring radius (m) | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for radius in args.radius:
        env = FMAEnv(FMAConfig(), num_envs=args.episodes, seed=args.seed)
        m = summarise(rollout(env, ring_policy(radius), fixed_rule(8), seed=args.seed))
        print(f"| {radius} | " + " | ".join(f"{m[k]:.1f}" for k in keys) + " |")


if __name__ == "__main__":
    main()
