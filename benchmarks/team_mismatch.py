"""How much of the F4 formation penalty is agents gathered with the wrong team?

On the steps where every agent holds F4 under the central rule, R_f as the task counts it (the
teams {0..3} and {4..7}) beside the R_f that the same positions would have if grouped into the
best two groups of four (of the 35 ways). A large gap means the swarm splits by where each
agent stands, not by team. Rows: AT-MAPPO's pi_s (fine-tuned under CE) of a reproduce run, or
of the shipped policies, and the scripted controller, on the same seeded episodes.

    python benchmarks/team_mismatch.py --run runs/paper --episodes 100 --seed 777
"""

from __future__ import annotations

import itertools

import torch
from policies_args import policies_of, policies_parser

from iamappo.env import FMAConfig, FMAEnv
from iamappo.env.geometry import hausdorff
from iamappo.evaluation.methods import build
from iamappo.hierarchy.rollout import Policy, heuristic_policy, rollout
from iamappo.hierarchy.rules import central_rule


def f4_penalty(
    config: FMAConfig, p: torch.Tensor, group: tuple[int, ...], template: torch.Tensor
) -> torch.Tensor:
    """R_f's penalty ``[M]`` of the agents ``group`` at positions ``p [M, N, 2]`` against the F4
    template, as eq. (rform) counts one group."""
    pos = p[:, list(group)]
    error = hausdorff(pos - pos.mean(1, keepdim=True), template)
    return config.k_f * (error - config.phi_f).clamp_min(0.0)


def measure(config: FMAConfig, policy: Policy, episodes: int, seed: int) -> dict[str, float]:
    env = FMAEnv(config, num_envs=episodes, seed=seed)
    episode = rollout(env, policy, central_rule, seed=seed, record=True)
    all_f4 = (episode.pattern == 4).all(-1)  # [T, B]
    p = torch.stack([s.p for s in episode.states[1:]])[all_f4]  # [M, N, 2]
    template = env.tables.templates[config.formation_index(4)]
    n = config.num_agents
    teams = [tuple(int(i) for i in g) for g in env.tables.members[config.formation_index(4)]]
    team = sum(f4_penalty(config, p, g, template) for g in teams)
    splits = [c for c in itertools.combinations(range(n), n // 2) if 0 in c]
    best = torch.stack(
        [
            f4_penalty(config, p, c, template)
            + f4_penalty(config, p, tuple(j for j in range(n) if j not in c), template)
            for c in splits
        ]
    ).amin(0)
    return {
        "steps": int(all_f4.sum()),
        "team": float(team.mean()),
        "best": float(best.mean()),
        "team_ok": float((team == 0).float().mean()),
        "best_ok": float((best == 0).float().mean()),
    }


def main() -> None:
    parser = policies_parser(__doc__.splitlines()[0], episodes=100, seed=777)
    args = parser.parse_args()
    artifacts, config = policies_of(args)
    if config.formations != (8, 4):
        parser.error(f"formations {config.formations}: this measure is for F8 and two F4")
    rows = {"AT-MAPPO (pi_s fine-tuned under CE)": build("AT", artifacts)[1]}
    rows["scripted controller"] = heuristic_policy
    print(f"{args.episodes} episodes, seed {args.seed}, teammate_order={config.teammate_order}\n")
    print(
        "| acting | all-F4 steps | R_f/step, teams | R_f/step, best 2 x 4 | ok, teams | ok, best |"
    )
    print("|---" * 6 + "|")
    for name, policy in rows.items():
        m = measure(config, policy, args.episodes, args.seed)
        print(
            f"| {name} | {m['steps']} | {m['team']:.3f} | {m['best']:.3f} "
            f"| {m['team_ok']:.0%} | {m['best_ok']:.0%} |"
        )


if __name__ == "__main__":
    main()
