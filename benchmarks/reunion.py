"""Does the swarm re-unite in formation after it splits?

Per method, on the same seeded episodes: the share of episodes with a re-formed F8 (a step
after the first split on which every agent holds the largest formation and every group is
within phi_f, R_f = 0), and per episode the steps re-formed and the steps all in the largest
formation after the first split (in shape or not). A clean split and re-union, what the
README's GIF is meant to show, needs the first.

    python benchmarks/reunion.py --run runs/paper --episodes 200 --seed 777
"""

from __future__ import annotations

import torch
from policies_args import policies_of, policies_parser

from iamappo.env import FMAEnv
from iamappo.evaluation.methods import METHODS, build
from iamappo.hierarchy.rollout import Episode, rollout


def reunions(episode: Episode, largest: int) -> dict[str, float]:
    """The re-union figures of ``episode`` (see the module's docstring)."""
    united = (episode.pattern == largest).all(-1)  # [T, B]
    split_before = torch.zeros_like(united)
    split_before[1:] = torch.cummax((~united).int(), 0).values.bool()[:-1]
    after = united & split_before
    formed = after & (episode.reward_of("R_f") == 0)
    return {
        "episodes": float(formed.any(0).float().mean()),
        "formed": float(formed.sum(0).float().mean()),
        "united": float(after.sum(0).float().mean()),
    }


def main() -> None:
    parser = policies_parser(__doc__.splitlines()[0], episodes=200, seed=777)
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    args = parser.parse_args()
    artifacts, config = policies_of(args)
    largest = max(config.formations)
    print(f"{args.episodes} episodes, seed {args.seed}\n")
    print("| method | episodes re-formed after a split | steps re-formed | steps united |")
    print("|---|---|---|---|")
    for name in args.methods:
        rule, policy = build(name, artifacts)
        env = FMAEnv(config, num_envs=args.episodes, seed=args.seed)
        m = reunions(rollout(env, policy, rule, seed=args.seed), largest)
        print(f"| {name} | {m['episodes']:.0%} | {m['formed']:.1f} | {m['united']:.1f} |")


if __name__ == "__main__":
    main()
