"""Draw one FMA episode state as an RGB frame (matplotlib, no window)."""

from __future__ import annotations

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Polygon

from iamappo.env.config import FMAConfig
from iamappo.env.core import FMAState, Tables

ZOOM_HALF_WIDTH = 3.0  # m, half the side of the zoomed panel
GROUP_COLOURS = ("#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def render_frame(
    config: FMAConfig,
    tables: Tables,
    state: FMAState,
    neighbours: torch.Tensor,
    env_index: int = 0,
    title: str | None = None,
    size_px: int = 480,
) -> np.ndarray:
    """RGB ``[size_px, 2 * size_px, 3]`` uint8 image of env ``env_index``.

    ``neighbours [B, N, N]`` are the communication links to draw (``Observation.neighbours``).

    Left: the whole target area; right: a zoom on the swarm. Both show the target area (grey
    disc), communication links between neighbours (thin grey), each existing group's template
    placed at its centre (dashed, coloured by group), agents coloured by their group, and the
    adversary (red star) with its evasion radius.
    """
    p = state.p[env_index].detach().cpu().numpy()
    p_e = state.p_e[env_index].detach().cpu().numpy()
    pattern = state.pattern[env_index : env_index + 1]
    kidx = tables.pattern_index(pattern)
    n = config.num_agents
    gid = tables.group_id[kidx[0], torch.arange(n, device=kidx.device)].cpu().numpy()
    links = neighbours[env_index].cpu().numpy()

    t = int(state.t[env_index])
    patterns = "+".join(f"F{c}" for c in sorted({int(c) for c in pattern[0]}, reverse=True))
    fig = Figure(figsize=(2 * size_px / 100, size_px / 100), dpi=100)
    FigureCanvasAgg(fig)
    whole = fig.add_axes((0, 0, 0.5, 1))
    zoom = fig.add_axes((0.5, 0, 0.5, 1))
    lim = config.target_radius * 1.15
    _draw(config, tables, whole, p, p_e, gid, links, np.zeros(2), lim)
    _draw(config, tables, zoom, p, p_e, gid, links, p.mean(0), ZOOM_HALF_WIDTH)
    whole.text(-lim * 0.97, lim * 0.9, title or f"t={t}  {patterns}", fontsize=10)
    zoom.text(
        0.03,
        0.94,
        f"zoom: {2 * ZOOM_HALF_WIDTH:.0f} m around the swarm",
        fontsize=9,
        transform=zoom.transAxes,
    )
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _draw(
    config: FMAConfig,
    tables: Tables,
    ax,
    p: np.ndarray,
    p_e: np.ndarray,
    gid: np.ndarray,
    links: np.ndarray,
    centre: np.ndarray,
    half_width: float,
) -> None:
    ax.set_xlim(centre[0] - half_width, centre[0] + half_width)
    ax.set_ylim(centre[1] - half_width, centre[1] + half_width)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.add_patch(Circle((0, 0), config.target_radius, color="#eeeeee", zorder=0))
    ax.add_patch(Circle((0, 0), config.target_radius, fill=False, color="#999999", lw=1))
    i, j = np.nonzero(np.triu(links))
    for a, b in zip(i, j, strict=True):
        ax.plot(*p[[a, b]].T, color="#bbbbbb", lw=0.6, zorder=1)
    for g in np.unique(gid):
        k, team = _group(config, int(g))
        group_centre = p[list(team)].mean(0)
        template = tables.templates[k].cpu().numpy() + group_centre
        colour = GROUP_COLOURS[int(g) % len(GROUP_COLOURS)]
        if len(team) > 2:
            ax.add_patch(Polygon(template, closed=True, fill=False, ls="--", color=colour, lw=1))
        ax.plot(*group_centre, marker="+", color=colour, ms=8)
    colours = [GROUP_COLOURS[int(g) % len(GROUP_COLOURS)] for g in gid]
    ax.scatter(p[:, 0], p[:, 1], c=colours, s=28, zorder=3, edgecolors="black", linewidths=0.4)
    ax.add_patch(Circle(p_e, config.evasion_radius, color="#d62728", alpha=0.15, zorder=2))
    ax.plot(*p_e, marker="*", color="#d62728", ms=14, zorder=4)


def _group(config: FMAConfig, gid: int) -> tuple[int, tuple[int, ...]]:
    """(formation index, members) of global group id ``gid``."""
    for k, groups in enumerate(config.teams):
        if gid < len(groups):
            return k, groups[gid]
        gid -= len(groups)
    raise IndexError(f"group id out of range: {gid}")


def save_gif(frames: list[np.ndarray], path: str, fps: float = 10.0) -> None:
    """Write RGB frames ``[H, W, 3]`` as a looping GIF."""
    from PIL import Image

    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
