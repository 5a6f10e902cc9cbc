"""Are the groups formations, or points? The spread of each group the agents hold.

R_f charges a group only beyond phi_f of its template: with phi_f = 0.75 m, a group collapsed
to a point is 0.9 - 0.75 = 0.15 m over in F8 and within phi_f in F4 (0.7 m), so R_f = 0 and
"well-formed" (every group within phi_f) count a point as an F4. This measures what R_f does not:
per method, on the same seeded episodes, each held group's spread (its members' mean distance
from the group's centre over its template's circumradius: 1 on the template, 0 for a point),
its mean by formation, the share of held group-steps collapsed (spread < 0.5), and the share of
steps that are well-formed (R_f = 0) with some held group collapsed. With ``--teachers``, also
each teacher and the scripted controller held in the teacher's formation. ``iamappo evaluate``
reports the pooled figures for every method (``group_spread``, ``collapsed_share``,
``formation_ok_collapsed``); this adds the spread by formation and the teachers.

    python benchmarks/group_spread.py --run runs/paper --episodes 200 --seed 777 --teachers
"""

from __future__ import annotations

import math

import torch
from policies_args import policies_of, policies_parser

from iamappo.env import FMAConfig, FMAEnv
from iamappo.env.core import GROUP_FIGURES, Tables, chosen_groups, group_spread
from iamappo.evaluation.methods import METHODS, build
from iamappo.hierarchy.rollout import Episode, actor_policy, heuristic_policy, rollout
from iamappo.hierarchy.rules import fixed_rule
from iamappo.stages import teacher


def spread_figures(config: FMAConfig, tables: Tables, episode: Episode) -> dict[str, float]:
    """The figures of the module's docstring for one recorded ``episode``: the spread by
    formation from its states, the rest from what every rollout records (``Episode.groups``)."""
    counts = [m.shape[0] for m in tables.members]
    sizes = torch.cat([torch.full((g,), c) for g, c in zip(counts, config.formations, strict=True)])
    by_size: dict[int, list[torch.Tensor]] = {c: [] for c in config.formations}
    for t, state in enumerate(episode.states[1:]):
        present = chosen_groups(tables, tables.pattern_index(episode.pattern[t]))[0]  # [B, G]
        spread = group_spread(config, tables, state.p)
        for c in config.formations:
            by_size[c].append(spread[present & (sizes == c)])
    held = {c: torch.cat(v) for c, v in by_size.items()}
    out = {f"F{c}": float(v.mean()) if v.numel() else math.nan for c, v in held.items()}
    total = episode.groups.sum((0, 1))
    out["collapsed"] = float(total[GROUP_FIGURES.index("collapsed")] / total[0])
    ok = episode.reward_of("R_f") == 0
    out["ok_collapsed"] = float((ok & (episode.groups_of("collapsed") > 0)).float().mean())
    out["ok"] = float(ok.float().mean())
    out["R"] = float(episode.return_of("R").mean())
    return out


def main() -> None:
    parser = policies_parser(__doc__.splitlines()[0], episodes=200, seed=777)
    parser.add_argument("--methods", nargs="+", default=list(METHODS))
    parser.add_argument(
        "--teachers", action="store_true", help="add each teacher of --run in its F_c"
    )
    args = parser.parse_args()
    if args.teachers and args.run is None:
        parser.error("--teachers reads the run's teacher stages: give --run RUN")
    artifacts, config = policies_of(args)
    rows = [(name, *build(name, artifacts)) for name in args.methods]
    if args.teachers:
        for c in config.formations:
            actor = teacher.load(args.run / f"teacher{c}")[0]
            rows.append((f"teacher F{c} in F{c}", fixed_rule(c), actor_policy(actor)))
            rows.append((f"scripted in F{c}", fixed_rule(c), heuristic_policy))
    print(f"{args.episodes} episodes, seed {args.seed}; spread 1 = on the template, 0 = a point\n")
    heads = " | ".join(f"spread in F{c}" for c in config.formations)
    print(f"| method | R | {heads} | group-steps collapsed | R_f = 0 | R_f = 0 with a point |")
    print("|---|" + "---:|" * (len(config.formations) + 4))
    for name, rule, policy in rows:
        env = FMAEnv(config, num_envs=args.episodes, seed=args.seed)
        m = spread_figures(config, env.tables, rollout(env, policy, rule, args.seed, record=True))
        cells = " | ".join(
            "—" if math.isnan(m[f"F{c}"]) else f"{m[f'F{c}']:.2f}" for c in config.formations
        )
        print(
            f"| {name} | {m['R']:,.1f} | {cells} | {m['collapsed']:.0%} | {m['ok']:.0%} | "
            f"{m['ok_collapsed']:.0%} |"
        )


if __name__ == "__main__":
    main()
