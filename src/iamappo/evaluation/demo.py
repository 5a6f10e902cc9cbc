"""``iamappo demo``: the scripted controller under the central division rule, drawn."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch

from iamappo.env.config import FMAConfig
from iamappo.env.draw import FrameDrawer, save_gif
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy import comm
from iamappo.hierarchy.rollout import Episode, heuristic_policy, rollout, summarise
from iamappo.hierarchy.rules import central_rule


@dataclasses.dataclass
class DemoResult:
    episode_index: int  # which of the B episodes was drawn
    split_and_reunite: bool  # whether that episode shows F8 -> F4 -> F8
    gif: Path
    rewards_png: Path
    table_iii: str  # markdown: communication per episode beside the paper's Table III
    summary: dict[str, float]  # rollout.summarise of the B episodes


def pick_episode(
    pattern: torch.Tensor, full: int, formed: torch.Tensor | None = None
) -> tuple[int, bool]:
    """The env to draw: among those whose swarm splits and is re-united (all agents in ``full``)
    afterwards, the one well-formed on the most steps (``formed``; without it every step counts
    the same), ties broken by the most re-united steps; else the first env that splits; else env
    0. Returns (env, re-united or not).

    Args:
        pattern: ``[T, B, N]`` patterns; ``full`` is the size of the united formation.
        formed: ``[T, B]`` bool, the steps on which every group is within φ_f of its template.
    """
    united = (pattern == full).all(-1)  # [T, B]
    split = ~united
    first_split = torch.where(split.any(0), split.float().argmax(0), pattern.shape[0])
    steps = torch.arange(pattern.shape[0], device=pattern.device).unsqueeze(-1)
    reunited = (united & (steps > first_split)).sum(0)  # [B]
    if bool((reunited > 0).any()):
        shown = torch.zeros_like(reunited) if formed is None else formed.to(pattern.device).sum(0)
        score = torch.where(reunited > 0, shown * (pattern.shape[0] + 1) + reunited, -1)
        return int(score.argmax()), True
    return (int(split.any(0).float().argmax()) if bool(split.any()) else 0), False


def run_demo(
    out_dir: str | Path,
    config: FMAConfig | None = None,
    num_episodes: int = 16,
    seed: int = 0,
    frame_every: int = 2,
) -> DemoResult:
    """Run ``num_episodes`` seeded episodes; draw one that splits and re-unites.

    Writes ``demo.gif`` (the episode) and ``demo_rewards.png`` (its reward terms over time, with
    the steps where the swarm is split shaded) into ``out_dir``.
    """
    config = config or FMAConfig()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = FMAEnv(config, num_envs=num_episodes, seed=seed)
    episode = rollout(env, heuristic_policy, central_rule, seed=seed, record=True)
    index, both = pick_episode(
        episode.pattern, max(config.formations), episode.reward_of("R_f") == 0
    )
    draw = FrameDrawer(config, env.tables)
    frames = [
        draw(state, neighbours, index)
        for state, neighbours in list(zip(episode.states, episode.neighbours, strict=True))[
            ::frame_every
        ]
    ]
    gif = out / "demo.gif"
    save_gif(frames, str(gif), fps=20 / frame_every)
    png = out / "demo_rewards.png"
    plot_rewards(episode, index, max(config.formations), png)
    return DemoResult(
        episode_index=index,
        split_and_reunite=both,
        gif=gif,
        rewards_png=png,
        table_iii=communication_table(config, episode),
        summary=summarise(episode),
    )


def communication_table(config: FMAConfig, episode: Episode) -> str:
    """Table III from the paper's formulas; the decentralised row uses this run's neighbour sets."""
    steps = episode.pattern.shape[0]
    n = config.num_agents
    decentral = comm.decentralized(episode.neighbour_count).down.sum(0).mean()
    return comm.table_iii(
        [
            ("centralised", "CE/RAN-MAPPO", comm.per_episode(comm.centralized(n), steps)),
            ("leader-follower", "LF-MAPPO", comm.per_episode(comm.leader_follower(n), steps)),
            ("decentralised (these episodes)", "IL-MAPPO", comm.Bits(0.0, float(decentral))),
        ]
    )


def plot_rewards(episode: Episode, index: int, full: int, path: Path) -> None:
    """Reward terms of episode ``index`` over time; grey where the swarm is split."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    split = (episode.pattern[:, index] != full).any(-1).numpy()
    fig = Figure(figsize=(8, 4.5), dpi=100)
    FigureCanvasAgg(fig)
    ax_r, ax_at = fig.subplots(2, 1, sharex=True, height_ratios=(2, 1))
    for ax in (ax_r, ax_at):
        for t in split.nonzero()[0]:
            ax.axvspan(t, t + 1, color="#dddddd", lw=0)
    for name in ("R", "R_f", "R_a", "R_e"):
        values = episode.reward_of(name)[:, index].numpy()
        ax_r.plot(values, label=name, lw=1.8 if name == "R" else 1.0)
    ax_r.set_ylabel("reward per step")
    ax_r.legend(loc="lower left", ncol=4, fontsize=8)
    ax_r.set_title(f"episode {index}: reward terms (grey: swarm split into F4 groups)")
    ax_at.plot(episode.reward_of("R_at")[:, index].numpy(), color="#9467bd", label="R_at")
    ax_at.set_ylabel("R_at")
    ax_at.set_xlabel("step t")
    fig.tight_layout()
    fig.savefig(path)
