"""Training throughput of the MAPPO trainer at BenchMARL's reference batch settings.

Settings (the peer's, as measured on this machine kind: BenchMARL MAPPO on VMAS navigation at
~4,000 env-steps/s): 128 envs x 25 steps per iteration, 10 epochs x 4 minibatches, hidden 64x2.
Ours runs the F8 teacher's task (full FMA env, 8 agents). Reports env-steps/s over whole
iterations (rollout + update) and the rollout/update shares, best of ``--repeats`` blocks of
``--iterations`` iterations after a warm-up. ``--inputs relative --actor-id`` is the networks of
the ``paper`` preset's fine-tunings (relative inputs, each agent's own identity).

    python benchmarks/train_throughput.py --threads 2
    python benchmarks/train_throughput.py --threads 1 --inputs relative --actor-id
"""

from __future__ import annotations

import argparse
import datetime
import time

import torch

from iamappo.common.networks import INPUTS
from iamappo.env import FMAConfig, FMAEnv
from iamappo.hierarchy.rules import fixed_rule
from iamappo.mappo import MAPPOConfig
from iamappo.mappo.trainer import MAPPO, Task, collect_rollout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--inputs", choices=INPUTS, default="raw")
    parser.add_argument("--actor-id", action="store_true", help="each agent's own identity")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = MAPPOConfig(
        num_envs=128,
        rollout_steps=25,
        update_epochs=10,
        num_minibatches=4,
        inputs=args.inputs,
        actor_id=args.actor_id,
    )
    env_config = FMAConfig()
    env = FMAEnv(env_config, num_envs=config.num_envs, seed=0)
    learner = MAPPO(env_config.team_obs_dim, env_config.state_dim, env_config.num_agents, config)
    task = Task(division=fixed_rule(8))
    for _ in range(3):  # warm-up
        learner.update(collect_rollout(env, learner, task, config.rollout_steps)[0])
    best = None
    for _ in range(args.repeats):
        rollout_s = update_s = 0.0
        for _ in range(args.iterations):
            start = time.perf_counter()
            rollout, _ = collect_rollout(env, learner, task, config.rollout_steps)
            mid = time.perf_counter()
            learner.update(rollout)
            rollout_s += mid - start
            update_s += time.perf_counter() - mid
        if best is None or rollout_s + update_s < sum(best):
            best = (rollout_s, update_s)
    rollout_s, update_s = best
    steps = args.iterations * config.steps_per_iteration
    total = rollout_s + update_s
    print(
        f"{datetime.date.today()} | torch {torch.__version__} | threads {args.threads} | "
        f"B={config.num_envs} x {config.rollout_steps} steps, {config.update_epochs} epochs x "
        f"{config.num_minibatches} minibatches, hidden {config.hidden_sizes}, inputs "
        f"{config.inputs}, actor_id {config.actor_id}"
    )
    print(f"training env-steps/s: {steps / total:,.0f}")
    print(f"rollout {rollout_s / total:.0%} ({steps / rollout_s:,.0f} env-steps/s alone)")
    print(f"update  {update_s / total:.0%} ({update_s / args.iterations * 1e3:.0f} ms/iteration)")


if __name__ == "__main__":
    main()
