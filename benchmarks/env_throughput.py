"""Env-steps/s of the batched ``FMAEnv`` against VMAS ``simple_tag`` as a peer reference.

What is timed, per batch size B (env-steps/s = B x steps / second):

* ours: a full ``FMAEnv.step`` (input checks, physics, observations, rewards, events, neighbour
  sets, autoreset after T steps) with the default ``FMAConfig`` (8 agents, 1 pursuer);
* VMAS: ``simple_tag`` with 8 good agents, 1 adversary and no landmarks, continuous actions,
  ``max_steps=T``; VMAS does not autoreset, so the loop calls ``env.reset()`` when the envs end
  (all B envs end together: fixed horizon, and ``simple_tag`` never terminates).

Both loops draw fresh uniform actions in [-1, 1) with one ``torch.rand`` call per step inside the
timed region. Each measurement warms up first, then runs ``--repeats`` repeats of about
``--seconds`` each and keeps the fastest. A repeat runs whole episodes (a multiple of T steps, so
it pays its share of autoresets) when they fit in ``MAX_STRETCH x --seconds``; otherwise it runs
at least ``MIN_STEPS`` steps and ``--seconds``, and its table cell is marked ``*``. Last, the
pure functions in ``iamappo.env.core`` that make up a step are timed alone at one batch size.

Run from the repository root (VMAS is optional: ``pip install -e .[bench]``; without it only our
env is timed):

    python benchmarks/env_throughput.py
    python benchmarks/env_throughput.py --sizes 1 64 --threads 1 --seconds 1 --repeats 3
"""

from __future__ import annotations

import argparse
import datetime
import math
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from iamappo.env import FMAConfig, FMAEnv, core

try:
    import vmas
except ImportError:
    vmas = None

CONFIG = FMAConfig()
HORIZON = CONFIG.episode_length  # T, also VMAS's max_steps
WARMUP_STEPS = 5  # first calls, discarded
WARMUP_SECONDS = 0.5  # then step at least this long to estimate the step time
MIN_STEPS = 10
MAX_STRETCH = 3.0  # whole episodes may stretch a repeat up to this many times --seconds

WHOLE_STEP = "FMAEnv.step (core.step + checks, autoreset)"

Step = Callable[[], object]


@dataclass
class Rate:
    """The best repeat of one measurement."""

    seconds_per_step: float
    steps_per_repeat: int

    def env_steps_per_second(self, num_envs: int) -> float:
        return num_envs / self.seconds_per_step

    @property
    def whole_episodes(self) -> bool:
        return self.steps_per_repeat % HORIZON == 0


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_steps(step: Step, steps: int, device: torch.device) -> float:
    """Wall seconds for ``steps`` calls of ``step``."""
    synchronize(device)
    start = time.perf_counter()
    for _ in range(steps):
        step()
    synchronize(device)
    return time.perf_counter() - start


def warm_up(step: Step, device: torch.device) -> float:
    """Run ``step`` until warm; returns an estimate of its seconds per call."""
    time_steps(step, WARMUP_STEPS, device)
    steps = WARMUP_STEPS
    while (elapsed := time_steps(step, steps, device)) < WARMUP_SECONDS:
        steps *= 2
    return min(elapsed, time_steps(step, steps, device)) / steps


def steps_per_repeat(seconds_per_step: float, seconds: float) -> int:
    """Whole episodes covering ``seconds`` if they fit in ``MAX_STRETCH x seconds``."""
    steps = max(MIN_STEPS, math.ceil(seconds / seconds_per_step))
    episodes = math.ceil(steps / HORIZON) * HORIZON
    return episodes if episodes * seconds_per_step <= MAX_STRETCH * seconds else steps


def measure(
    steps: dict[str, Step], device: torch.device, seconds: float, repeats: int
) -> dict[str, Rate]:
    """Warm each up, then the fastest of ``repeats`` timed repeats of each.

    The repeats go round-robin over ``steps`` so that a burst of load on the machine hits them
    alike.
    """
    counts = {
        name: steps_per_repeat(warm_up(step, device), seconds) for name, step in steps.items()
    }
    best = dict.fromkeys(steps, math.inf)
    for _ in range(repeats):
        for name, step in steps.items():
            best[name] = min(best[name], time_steps(step, counts[name], device))
    return {name: Rate(best[name] / counts[name], counts[name]) for name in steps}


def fma_step(num_envs: int, device: torch.device) -> Step:
    """One full ``FMAEnv.step`` with fresh random accelerations."""
    env = FMAEnv(CONFIG, num_envs=num_envs, device=device, seed=0)
    shape = (num_envs, CONFIG.num_agents, 2)
    return lambda: env.step(torch.rand(shape, device=device) * 2 - 1)


def vmas_step(num_envs: int, device: torch.device) -> Step:
    """One ``simple_tag`` step with fresh random actions, resetting when the episodes end."""
    env = vmas.make_env(
        scenario="simple_tag",
        num_envs=num_envs,
        device=device,
        continuous_actions=True,
        seed=0,
        max_steps=HORIZON,
        num_good_agents=CONFIG.num_agents,
        num_adversaries=1,
        num_landmarks=0,
    )
    # every agent's u_range is 1, so [-1, 1) is in range (VMAS asserts it)
    sizes = [env.get_agent_action_size(agent) for agent in env.agents]

    def step() -> None:
        actions = (torch.rand(num_envs, sum(sizes), device=device) * 2 - 1).split(sizes, dim=1)
        _, _, done, _ = env.step(list(actions))
        if bool(done.any()):
            env.reset()

    return step


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def print_header(device: torch.device) -> None:
    vmas_version = vmas.__version__ if vmas is not None else "not installed (skipped)"
    print(
        f"{datetime.datetime.now().isoformat(timespec='seconds')} | torch {torch.__version__}"
        f" | vmas {vmas_version} | {cpu_model()} ({os.cpu_count()} logical CPUs)"
        f" | threads {torch.get_num_threads()} | device {device}"
    )
    print(f"command: {shlex.join(['python', *sys.argv])}")
    print()


def cell(rate: Rate, num_envs: int) -> str:
    mark = "" if rate.whole_episodes else "*"
    return f"{rate.env_steps_per_second(num_envs):,.0f}{mark}"


def print_throughput(sizes: list[int], device: torch.device, seconds: float, repeats: int) -> None:
    print(
        "| B | ours env-steps/s | ours ms/step | VMAS env-steps/s | VMAS ms/step"
        " | ratio ours/VMAS | steps/repeat (ours, VMAS) |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for b in sizes:
        steps = {"ours": fma_step(b, device)}
        if vmas is not None:
            steps["vmas"] = vmas_step(b, device)
        rates = measure(steps, device, seconds, repeats)
        ours = rates["ours"]
        row = [str(b), cell(ours, b), f"{ours.seconds_per_step * 1e3:.3f}"]
        if vmas is None:
            row += ["skipped", "skipped", "-", f"{ours.steps_per_repeat}, -"]
        else:
            peer = rates["vmas"]
            row += [
                cell(peer, b),
                f"{peer.seconds_per_step * 1e3:.3f}",
                f"{peer.seconds_per_step / ours.seconds_per_step:.1f}x",
                f"{ours.steps_per_repeat}, {peer.steps_per_repeat}",
            ]
        print("| " + " | ".join(row) + " |", flush=True)
    print()
    print(
        f"Best of {repeats} repeats. Without *: each repeat runs whole episodes (T={HORIZON}),"
        " autoresets included; *: too slow for that, a repeat runs part of one episode and may"
        " include no reset."
    )
    if vmas is None:
        print("VMAS is not importable: skipped (pip install -e .[bench]).")
    print()


def step_parts(num_envs: int, device: torch.device) -> dict[str, Step]:
    """The pure functions of one step at a fixed state and action, and the whole step."""
    env = FMAEnv(CONFIG, num_envs=num_envs, device=device, seed=0)
    tables, state = env.tables, env.state
    shape = (num_envs, CONFIG.num_agents, 2)
    action = torch.rand(shape, device=device) * 2 - 1
    kidx = tables.pattern_index(state.pattern)
    moved, obs, _, _ = core.step(CONFIG, tables, state, action, state.pattern)
    return {
        "core.physics_step": lambda: core.physics_step(CONFIG, tables, state, action, kidx),
        "core.observe": lambda: core.observe(CONFIG, tables, moved),
        "core.rewards_and_events": lambda: core.rewards_and_events(
            CONFIG, tables, moved, obs, state.pattern
        ),
        "core.step (the three + episode sums)": lambda: core.step(
            CONFIG, tables, state, action, state.pattern
        ),
        "torch.rand actions (in both loops)": lambda: torch.rand(shape, device=device),
        WHOLE_STEP: lambda: env.step(action),
    }


def print_breakdown(num_envs: int, device: torch.device, seconds: float, repeats: int) -> None:
    print(f"Breakdown of our step at B={num_envs} (each part timed alone, best of {repeats}):")
    print()
    rates = measure(step_parts(num_envs, device), device, seconds, repeats)
    total = rates[WHOLE_STEP].seconds_per_step
    print("| part | ms/call | share of FMAEnv.step |")
    print("|---|---:|---:|")
    for name, rate in rates.items():
        t = rate.seconds_per_step
        print(f"| {name} | {t * 1e3:.3f} | {t / total:.0%} |")


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--seconds", type=float, default=2.0, help="target time per repeat")
    parser.add_argument("--repeats", type=int, default=5, help="report the fastest repeat")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--breakdown-size", type=int, default=4096, help="B of the per-part breakdown; 0: none"
    )
    return parser.parse_args()


def main() -> None:
    args = parse_args()
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    print_header(device)
    print_throughput(args.sizes, device, args.seconds, args.repeats)
    if args.breakdown_size > 0:
        print_breakdown(args.breakdown_size, device, args.seconds, args.repeats)


if __name__ == "__main__":
    main()
