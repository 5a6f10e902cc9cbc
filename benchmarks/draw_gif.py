"""The cost of drawing an episode as a GIF: a figure per frame against one reused FrameDrawer.

One scripted episode under the central rule (task v2, T = 200) is drawn every second state
(101 frames, as ``iamappo render`` and the report do), once with ``render_frame`` (a new
figure per frame) and once with one :class:`~iamappo.env.draw.FrameDrawer`; then
``save_gif`` writes the frames. Reported: seconds for each, the fastest of the repeats.

    python benchmarks/draw_gif.py --repeats 3
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from iamappo.env import FMAConfig, FMAEnv
from iamappo.env.draw import FrameDrawer, render_frame, save_gif
from iamappo.hierarchy.rollout import heuristic_policy, rollout
from iamappo.hierarchy.rules import central_rule


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="report the fastest repeat")
    parser.add_argument("--frame-every", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = FMAConfig()
    env = FMAEnv(config, num_envs=1, seed=0)
    episode = rollout(env, heuristic_policy, central_rule, seed=0, record=True)
    states = list(zip(episode.states, episode.neighbours, strict=True))[:: args.frame_every]
    best = dict.fromkeys(("a figure per frame", "one FrameDrawer", "save_gif"), float("inf"))
    for _ in range(args.repeats):
        start = time.perf_counter()
        for state, neighbours in states:
            render_frame(config, env.tables, state, neighbours)
        best["a figure per frame"] = min(best["a figure per frame"], time.perf_counter() - start)
        start = time.perf_counter()
        draw = FrameDrawer(config, env.tables)
        frames = [draw(state, neighbours) for state, neighbours in states]
        best["one FrameDrawer"] = min(best["one FrameDrawer"], time.perf_counter() - start)
        with tempfile.TemporaryDirectory() as tmp:
            start = time.perf_counter()
            save_gif(frames, str(Path(tmp) / "episode.gif"))
            best["save_gif"] = min(best["save_gif"], time.perf_counter() - start)
    print(f"{len(states)} frames, best of {args.repeats} repeats\n")
    print("| step | seconds |\n|---|---:|")
    for name, seconds in best.items():
        print(f"| {name} | {seconds:.1f} |")


if __name__ == "__main__":
    main()
