"""Is a method's mean R carried by its typical episode or by a few bad ones?

Per method, on the same seeded episodes: the mean and the median of R per episode, the share of
the summed R that the worst 5 % of episodes carry, and the worst episode; then, of each term of
R (R_f, R_a, R_e), the share of its sum that those worst episodes carry, which says what the tail
is made of. Two methods with the same mean can differ in any of these: the median says what the
typical episode pays, the shares and the worst episode what the tail does.

    python benchmarks/episode_tails.py --run runs/paper --episodes 600 --seed 12345
"""

from __future__ import annotations

import math

import torch
from policies_args import policies_of, policies_parser

from iamappo.env import FMAEnv
from iamappo.evaluation.methods import METHODS, build
from iamappo.hierarchy.rollout import rollout

WORST = 0.05
"""The tail: this share of the episodes, the lowest R first."""
PARTS = ("R_f", "R_a", "R_e")
"""The terms of R whose share in the tail is reported."""


def _share(part: torch.Tensor, whole: torch.Tensor) -> float:
    total = float(whole.sum())
    return float(part.sum()) / total if total else math.nan


def _percent(share: float) -> str:
    return "—" if math.isnan(share) else f"{share:.0%}"  # a term that is 0 on every episode


def tails(returns: torch.Tensor, terms: dict[str, torch.Tensor] | None = None) -> dict[str, float]:
    """The figures of the module's docstring for R per episode ``returns`` ``[E]`` (R <= 0),
    and for each of ``terms`` (name: that term per episode ``[E]``) the share of its sum in the
    worst episodes by R (``tail_<name>``)."""
    order = returns.argsort()  # the most negative first
    worst = order[: max(1, math.ceil(WORST * returns.numel()))]
    figures = {
        "mean": float(returns.mean()),
        "median": float(returns.median()),
        "worst_share": _share(returns[worst], returns),
        "worst": float(returns[order[0]]),
    }
    for name, term in (terms or {}).items():
        figures[f"tail_{name}"] = _share(term[worst], term)
    return figures


def main() -> None:
    parser = policies_parser(__doc__.splitlines()[0], episodes=600, seed=12345)
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    args = parser.parse_args()
    artifacts, config = policies_of(args)
    print(f"{args.episodes} episodes, seed {args.seed}, deterministic\n")
    shares = " | ".join(f"{name} in it" for name in PARTS)
    print(f"| method | mean R | median R | R in the worst {WORST:.0%} | worst episode | {shares} |")
    print("|---|---:|---:|---:|---:|" + "---:|" * len(PARTS))
    env = FMAEnv(config, num_envs=args.episodes, seed=args.seed)  # rollout reseeds it per method
    for name in args.methods:
        rule, policy = build(name, artifacts)
        episode = rollout(env, policy, rule, seed=args.seed)
        m = tails(episode.return_of("R"), {part: episode.return_of(part) for part in PARTS})
        parts = " | ".join(_percent(m[f"tail_{part}"]) for part in PARTS)
        print(
            f"| {name} | {m['mean']:.1f} | {m['median']:.1f} | {m['worst_share']:.0%} "
            f"| {m['worst']:.0f} | {parts} |"
        )


if __name__ == "__main__":
    main()
