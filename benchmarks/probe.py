"""The probe before training: does the task make splitting pay, and leave no free escape?

On one named task (``FMAConfig.task``), the same seeded episodes for every row:

- the scripted controller under the central rule, held in F8, and held in F4;
- static formations: the F8 template, and two F4 squares side by side, held where they start;
- the enclosing ring: the F8 stretched to radius r_8 + phi_f - 0.05 (free under R_f) around the
  swarm's centre, standing still.

The probe passes when (1) the ring and every static formation have at least 3x the scripted
controller's penalty under the central rule, (2) that controller has at most a third of its own
penalty held in F8, and (3) it collides on at most 1 agent-step per episode.

    python benchmarks/probe.py --task v2 --episodes 600 --seed 12345
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch

from iamappo.env import FMAConfig, FMAEnv
from iamappo.env.heuristic import velocity_action
from iamappo.hierarchy.rollout import Policy, heuristic_policy, rollout, summarise
from iamappo.hierarchy.rules import central_rule, fixed_rule


def hold_policy(targets_of: Callable[[FMAEnv], torch.Tensor]) -> Policy:
    """Track ``targets_of(env) [B, N, 2]`` at up to each agent's max speed (P control)."""

    def policy(env: FMAEnv, pattern: torch.Tensor) -> torch.Tensor:
        error = targets_of(env) - env.state.p
        desired = error * min(2.0, 0.5 / env.config.step_seconds)
        v_max = env.tables.max_speed[env.tables.pattern_index(pattern)].unsqueeze(-1)
        speed = torch.linalg.vector_norm(desired, dim=-1, keepdim=True)
        desired = torch.where(speed > v_max, desired / speed.clamp_min(1e-9) * v_max, desired)
        return velocity_action(env.config, env.state.v, desired)

    return policy


def static(env: FMAEnv, size: int) -> Policy:
    """Hold the formation ``size`` template where the episode starts (groups side by side)."""
    k = env.config.formation_index(size)
    groups = env.tables.members[k]
    ring = env.config.template_radii[k] * 2.0 if len(groups) > 1 else 0.0
    offsets = torch.zeros_like(env.tables.slot[k])
    if len(groups) > 1:
        angles = torch.arange(len(groups)) * (2 * torch.pi / len(groups))
        centres = ring * torch.stack([angles.cos(), angles.sin()], -1)
        offsets[groups] = centres[:, None]
    start: dict[str, torch.Tensor] = {}

    def targets(e: FMAEnv) -> torch.Tensor:
        fresh = e.state.t == 0
        centre = e.state.p.mean(1, keepdim=True)
        anchor = start.get("centre")
        anchor = centre if anchor is None else torch.where(fresh[:, None, None], centre, anchor)
        start["centre"] = anchor
        return anchor + env.tables.slot[k] + offsets

    return hold_policy(targets)


def ring(env: FMAEnv) -> Policy:
    """The F8 stretched to r_8 + phi_f - 0.05 around the swarm's current centre."""
    k = env.config.formation_index(8)
    radius = env.config.template_radii[k] + env.config.phi_f - 0.05
    slots = env.tables.slot[k] / env.config.template_radii[k] * radius
    return hold_policy(lambda e: e.state.p.mean(1, keepdim=True) + slots)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="v2", help="a name of iamappo.env.config.TASKS")
    parser.add_argument("--episodes", type=int, default=600)
    parser.add_argument("--seed", type=int, default=12345)
    args = parser.parse_args()
    config = FMAConfig.task(args.task)
    env = FMAEnv(config, num_envs=args.episodes, seed=args.seed)
    rows = {
        "scripted, central rule": (heuristic_policy, central_rule),
        "scripted, held in F8": (heuristic_policy, fixed_rule(8)),
        "scripted, held in F4": (heuristic_policy, fixed_rule(4)),
        "static F8": (static(env, 8), fixed_rule(8)),
        "static 2 x F4": (static(env, 4), fixed_rule(4)),
        "enclosing ring": (ring(env), fixed_rule(8)),
    }
    keys = ("R", "R_f", "R_a", "R_e", "collisions", "out_of_area", "switches", "formation_ok")
    print(f"task {args.task}, {args.episodes} episodes, seed {args.seed}\n")
    print("| system | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    results = {}
    for name, (policy, rule) in rows.items():
        results[name] = m = summarise(rollout(env, policy, rule, seed=args.seed))
        print(f"| {name} | " + " | ".join(f"{m[k]:.2f}" for k in keys) + " |")
    base = -results["scripted, central rule"]["R"]
    checks = {
        "(1) ring and static formations >= 3x the penalty": all(
            -results[n]["R"] >= 3 * base for n in ("static F8", "static 2 x F4", "enclosing ring")
        ),
        "(2) central rule <= 1/3 of held in F8": base <= -results["scripted, held in F8"]["R"] / 3,
        "(3) collisions <= 1 per episode": results["scripted, central rule"]["collisions"] <= 1,
    }
    print()
    for text, ok in checks.items():
        print(f"- {text}: {'passes' if ok else 'FAILS'}")


if __name__ == "__main__":
    main()
