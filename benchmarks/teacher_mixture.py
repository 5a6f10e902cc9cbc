"""How do a run's teachers play together under the central rule?

pi_s is distilled to act as the teachers do, each agent by the teacher of the pattern it holds;
under the central rule the teachers are handed each other's states (an octagon split with the
pursuer near, two squares to re-unite). Per run, on the same seeded episodes under the central
rule: the teachers together, each teacher with the scripted controller for the other pattern,
the scripted controller alone, and the distilled pi_s (once the run has one); then each teacher
held in its formation.
Deterministic (each policy's mean action).

    python benchmarks/teacher_mixture.py --run runs/paper --episodes 200 --seed 12345
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from iamappo.common.artifact import RECORD
from iamappo.env import FMAConfig
from iamappo.hierarchy.rollout import Policy, actor_policy, evaluate_policy, heuristic_policy
from iamappo.hierarchy.rules import fixed_rule, make_rule
from iamappo.stages import distill
from iamappo.stages.distill import Teachers, teachers_policy

COLUMNS = ("R", "R_f", "R_a", "R_e", "collisions", "out_of_area", "formation_ok")


def with_scripted(teachers: Teachers, c: int) -> Policy:
    """Teacher c for the agents that hold pattern c, the scripted controller for the others."""
    learned = teachers_policy(teachers)

    def acting(env, pattern: torch.Tensor) -> torch.Tensor:
        own = (pattern == c).unsqueeze(-1)
        return torch.where(own, learned(env, pattern), heuristic_policy(env, pattern))

    return acting


def rows(run: Path) -> tuple[FMAConfig, list[tuple[str, str, Policy]]]:
    """The teachers' task, and (label, rule, policy) of every row measured for ``run``."""
    dirs = {int(d.name.removeprefix("teacher")): d for d in sorted(run.glob("teacher[0-9]*"))}
    teachers = distill.load_teachers(dirs)
    together = teachers_policy(teachers)
    central = [("teachers together", "ce", together)]
    central += [(f"F{c} teacher + scripted", "ce", with_scripted(teachers, c)) for c in dirs]
    central += [("scripted", "ce", heuristic_policy)]
    if (run / "distill" / RECORD).exists():  # the student, once it is distilled
        central += [("pi_s", "ce", actor_policy(distill.load(run / "distill", dirs)[0]))]
    held = [(f"F{c} teacher", str(c), together) for c in dirs]
    return teachers.env, central + held


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, nargs="+", required=True, help="reproduce run dirs")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--seed", type=int, default=12345)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"{args.episodes} episodes, seed {args.seed}, deterministic\n")
    print("| run | policy | rule | " + " | ".join(COLUMNS) + " |")
    print("|---|---|---|" + "---|" * len(COLUMNS))
    for run in args.run:
        config, measured = rows(run)
        for label, rule_name, policy in measured:
            rule = make_rule("ce") if rule_name == "ce" else fixed_rule(int(rule_name))
            s = evaluate_policy(config, policy, rule, args.episodes, args.seed)
            cells = " | ".join(
                f"{s[k]:.2f}" if k == "formation_ok" else f"{s[k]:.1f}" for k in COLUMNS
            )
            where = "central" if rule_name == "ce" else f"held in F{rule_name}"
            print(f"| {run} | {label} | {where} | {cells} |", flush=True)


if __name__ == "__main__":
    main()
