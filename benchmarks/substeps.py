"""The cost of task ``v2``'s physics substeps: ``FMAEnv.step`` per step under each named task.

Both tasks are timed in the same process, interleaved repeat by repeat, on the same random
actions in [-1, 1) (drawn before the timed loop) with the patterns the central rule would not
change (every agent in F8, so no formation switch is timed). Reported: the fastest repeat's
milliseconds per step for each task, and their ratio ``v2 / mpe-0.1s`` (the issue's bar: within
1.5x at B = 4096; substeps move only positions and velocities, observations and rewards are
computed once per step).

    python benchmarks/substeps.py --sizes 16 4096 --threads 1
"""

from __future__ import annotations

import argparse
import time

import torch

from iamappo.env import FMAConfig, FMAEnv


def time_steps(env: FMAEnv, actions: torch.Tensor, pattern: torch.Tensor) -> float:
    """Seconds per ``env.step`` over the rows of ``actions [S, B, N, 2]``."""
    start = time.perf_counter()
    for action in actions:
        env.step(action, pattern)
    return (time.perf_counter() - start) / len(actions)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[16, 4096])
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--repeats", type=int, default=5, help="report the fastest repeat")
    parser.add_argument("--tasks", nargs=2, default=["mpe-0.1s", "v2"])
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"threads {args.threads}, best of {args.repeats} repeats, ms per FMAEnv.step\n")
    print(f"| B | {args.tasks[0]} | {args.tasks[1]} | ratio |")
    print("|---:|---:|---:|---:|")
    for b in args.sizes:
        steps = max(10, 4096 // b * 2) if b < 4096 else 20
        generator = torch.Generator().manual_seed(0)
        envs = {name: FMAEnv(FMAConfig.task(name), num_envs=b, seed=0) for name in args.tasks}
        n = envs[args.tasks[0]].config.num_agents
        actions = torch.rand(steps, b, n, 2, generator=generator) * 2 - 1
        pattern = torch.full((b, n), max(envs[args.tasks[0]].config.formations))
        best = dict.fromkeys(args.tasks, float("inf"))
        for env in envs.values():  # warm up
            time_steps(env, actions[:3], pattern)
        for _ in range(args.repeats):
            for name, env in envs.items():
                best[name] = min(best[name], time_steps(env, actions, pattern))
        first, second = (best[name] * 1e3 for name in args.tasks)
        print(f"| {b} | {first:.3f} | {second:.3f} | {second / first:.2f}x |")


if __name__ == "__main__":
    main()
