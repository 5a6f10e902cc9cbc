"""Draw one episode of any of the six methods as a GIF: groups, communication links, adversary."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from iamappo.env.config import FMAConfig
from iamappo.env.draw import FrameDrawer, save_gif
from iamappo.env.fma import FMAEnv
from iamappo.evaluation.demo import pick_episode
from iamappo.evaluation.methods import Artifacts, build, method
from iamappo.hierarchy.rollout import rollout
from iamappo.stages import distill


@dataclasses.dataclass(frozen=True)
class Rendering:
    """What :func:`render_method` drew."""

    gif: Path
    method: str  # the method's name, e.g. "IA"
    env_index: int  # which of the batch's envs was drawn
    split: bool  # whether its swarm split at least once
    reunited: bool  # whether it was re-united (all agents in the full formation) after a split
    formed: float  # share of its steps on which every group is within φ_f of its template
    frames: int  # frames in the GIF


def render_method(
    artifacts: Artifacts,
    name: str,
    out_gif: str | Path,
    seed: int = 0,
    frame_every: int = 2,
    pick: str | int = "split",
    num_envs: int = 16,
    device: str = "cpu",
) -> Rendering:
    """Run ``num_envs`` seeded episodes of method ``name`` and save one of them as a GIF.

    ``pick="split"`` draws, among the envs whose swarm splits and is re-united afterwards, the
    one well-formed (R_f = 0) on the most steps, ties broken by the most re-united steps; else
    the first env that splits; else env 0 (:func:`~iamappo.evaluation.demo.pick_episode`). An
    int draws that env. Every ``frame_every``-th state from the initial one is a frame
    (``T // frame_every + 1`` frames), played at 20 / ``frame_every`` frames per second, so
    20 env steps per second of GIF: 20 times real time under task v2's 1 s step, twice real
    time under ``mpe-0.1s``. The env configuration is the student's.
    """
    m = method(name)
    if frame_every < 1:
        raise ValueError(f"frame_every={frame_every}: must be >= 1")
    if pick != "split" and not (isinstance(pick, int) and 0 <= pick < num_envs):
        raise ValueError(f"pick={pick!r}: must be 'split' or an env index in [0, {num_envs})")
    _, record = distill.load(artifacts.distill)
    config = FMAConfig.from_dict(record.env)
    rule, policy = build(m.name, artifacts, device=device)
    env = FMAEnv(config, num_envs=num_envs, device=device, seed=seed)
    episode = rollout(env, policy, rule, seed=seed, record=True)
    full = max(config.formations)
    pattern = episode.pattern.cpu()  # [T, B, N]
    formed = (episode.reward_of("R_f") == 0).cpu()  # [T, B]
    index = pick_episode(pattern, full, formed)[0] if pick == "split" else pick
    united = (pattern[:, index] == full).all(-1)  # [T]
    split = bool((~united).any())
    reunited = split and bool(united[int((~united).float().argmax()) :].any())
    draw = FrameDrawer(config, env.tables)
    frames = []
    for state, neighbours in list(zip(episode.states, episode.neighbours, strict=True))[
        ::frame_every
    ]:
        held = "+".join(f"F{c}" for c in sorted({int(c) for c in state.pattern[index]})[::-1])
        title = f"{m.name}-MAPPO  env {index}  t={int(state.t[index])}  {held}"
        frames.append(draw(state, neighbours, index, title=title))
    gif = Path(out_gif)
    gif.parent.mkdir(parents=True, exist_ok=True)
    save_gif(frames, str(gif), fps=20 / frame_every)
    return Rendering(
        gif=gif,
        method=m.name,
        env_index=index,
        split=split,
        reunited=reunited,
        formed=float(formed[:, index].float().mean()),
        frames=len(frames),
    )
