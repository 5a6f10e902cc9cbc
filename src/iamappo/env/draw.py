"""Draw FMA episode states as RGB frames (matplotlib, no window)."""

from __future__ import annotations

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from iamappo.env.config import FMAConfig
from iamappo.env.core import FMAState, Tables

ZOOM_HALF_WIDTH = 3.0  # m, half the side of the zoomed panel
GROUP_COLOURS = ("#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf")


class FrameDrawer:
    """Draws states of one task into one figure that every frame reuses.

    Left: the whole target area; right: a zoom on the swarm. Both show the target area (grey
    disc), communication links between neighbours (thin grey), each existing group's template
    placed at its centre (dashed, coloured by group), agents coloured by their group, and the
    adversary (red star) with its evasion radius. Only the artists' data change between frames,
    so a GIF of many frames does not rebuild the figure each time.
    """

    def __init__(self, config: FMAConfig, tables: Tables, size_px: int = 480) -> None:
        self.config, self.tables = config, tables
        self.fig = Figure(figsize=(2 * size_px / 100, size_px / 100), dpi=100)
        FigureCanvasAgg(self.fig)
        lim = config.target_radius * 1.15
        self._panels = [
            _Panel(config, self.fig.add_axes((0, 0, 0.5, 1)), lim, follow=False),
            _Panel(config, self.fig.add_axes((0.5, 0, 0.5, 1)), ZOOM_HALF_WIDTH, follow=True),
        ]
        whole, zoom = (panel.ax for panel in self._panels)
        self._title = whole.text(-lim * 0.97, lim * 0.9, "", fontsize=10)
        zoom.text(
            0.03,
            0.94,
            f"zoom: {2 * ZOOM_HALF_WIDTH:.0f} m around the swarm",
            fontsize=9,
            transform=zoom.transAxes,
        )

    def __call__(
        self,
        state: FMAState,
        neighbours: torch.Tensor,
        env_index: int = 0,
        title: str | None = None,
    ) -> np.ndarray:
        """RGB ``[size_px, 2 * size_px, 3]`` uint8 image of env ``env_index`` of ``state``;
        ``neighbours [B, N, N]`` are the communication links to draw
        (``Observation.neighbours``)."""
        p = state.p[env_index].detach().cpu().numpy()
        p_e = state.p_e[env_index].detach().cpu().numpy()
        pattern = state.pattern[env_index : env_index + 1]
        kidx = self.tables.pattern_index(pattern)
        n = self.config.num_agents
        gid = self.tables.group_id[kidx[0], torch.arange(n, device=kidx.device)].cpu().numpy()
        i, j = np.nonzero(np.triu(neighbours[env_index].cpu().numpy()))
        links = np.stack([p[i], p[j]], axis=1)  # [L, 2, 2]
        templates, centres, colours = [], [], []
        for g in np.unique(gid):
            k, team = _group(self.config, int(g))
            centre = p[list(team)].mean(0)
            colour = _colour(g)
            if len(team) > 2:
                corners = self.tables.templates[k].cpu().numpy() + centre
                templates.append((np.concatenate([corners, corners[:1]]), colour))
            centres.append(centre)
            colours.append(colour)
        agents = [_colour(g) for g in gid]
        for panel in self._panels:
            panel.update(p, p_e, agents, links, templates, np.array(centres), colours)
        t = int(state.t[env_index])
        patterns = "+".join(f"F{c}" for c in sorted({int(c) for c in pattern[0]}, reverse=True))
        self._title.set_text(title or f"t={t}  {patterns}")
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()


class _Panel:
    """One axes of a :class:`FrameDrawer`: its fixed background and the artists each frame
    moves."""

    def __init__(self, config: FMAConfig, ax, half_width: float, follow: bool) -> None:
        self.ax, self.half_width, self.follow = ax, half_width, follow
        ax.set_xlim(-half_width, half_width)
        ax.set_ylim(-half_width, half_width)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.add_patch(Circle((0, 0), config.target_radius, color="#eeeeee", zorder=0))
        ax.add_patch(Circle((0, 0), config.target_radius, fill=False, color="#999999", lw=1))
        self.links = ax.add_collection(LineCollection([], colors="#bbbbbb", lw=0.6, zorder=1))
        self.templates = ax.add_collection(LineCollection([], linestyles="--", lw=1, zorder=1))
        self.centres = ax.scatter(np.empty(0), np.empty(0), marker="+", s=64, zorder=2)
        self.agents = ax.scatter(
            np.empty(0), np.empty(0), s=28, zorder=3, edgecolors="black", linewidths=0.4
        )
        self.evasion = ax.add_patch(
            Circle((0, 0), config.evasion_radius, color="#d62728", alpha=0.15, zorder=2)
        )
        (self.adversary,) = ax.plot([], [], marker="*", color="#d62728", ms=14, zorder=4)

    def update(
        self,
        p: np.ndarray,
        p_e: np.ndarray,
        agents: list[str],
        links: np.ndarray,
        templates: list[tuple[np.ndarray, str]],
        centres: np.ndarray,
        colours: list[str],
    ) -> None:
        if self.follow:
            x, y = p.mean(0)
            self.ax.set_xlim(x - self.half_width, x + self.half_width)
            self.ax.set_ylim(y - self.half_width, y + self.half_width)
        self.links.set_segments(list(links))
        self.templates.set_segments([corners for corners, _ in templates])
        self.templates.set_color([colour for _, colour in templates])
        self.centres.set_offsets(centres)
        self.centres.set_color(colours)
        self.agents.set_offsets(p)
        self.agents.set_facecolor(agents)
        self.evasion.set_center(tuple(p_e))
        self.adversary.set_data([p_e[0]], [p_e[1]])


def render_frame(
    config: FMAConfig,
    tables: Tables,
    state: FMAState,
    neighbours: torch.Tensor,
    env_index: int = 0,
    title: str | None = None,
    size_px: int = 480,
) -> np.ndarray:
    """RGB ``[size_px, 2 * size_px, 3]`` uint8 image of env ``env_index``: one frame of a
    :class:`FrameDrawer` (use one drawer for many frames)."""
    return FrameDrawer(config, tables, size_px)(state, neighbours, env_index, title)


def _colour(gid: int) -> str:
    """The colour of global group id ``gid``."""
    return GROUP_COLOURS[int(gid) % len(GROUP_COLOURS)]


def _group(config: FMAConfig, gid: int) -> tuple[int, tuple[int, ...]]:
    """(formation index, members) of global group id ``gid``."""
    for k, groups in enumerate(config.teams):
        if gid < len(groups):
            return k, groups[gid]
        gid -= len(groups)
    raise IndexError(f"group id out of range: {gid}")


DRAWN_COLOURS = (*GROUP_COLOURS, "#d62728", "#000000", "#bbbbbb", "#999999", "#eeeeee", "#ffffff")
"""The colours :class:`FrameDrawer` paints with: a GIF's palette holds each of them exactly."""


def save_gif(
    frames: list[np.ndarray], path: str, fps: float = 10.0, colours: tuple[str, ...] = DRAWN_COLOURS
) -> None:
    """Write RGB frames ``[H, W, 3]`` as a looping GIF.

    Every frame maps to one palette of 256 colours: ``colours`` (matplotlib colours) exactly,
    then a median cut of every frame (each third pixel of each third row) for the rest; each
    pixel takes its nearest palette entry. A palette per frame (PIL's default) took 0.14 s a
    frame, most of a report's GIF; PIL's own mapping onto a given palette rounds the colours
    (227 became 224).
    """
    from PIL import Image

    exact = [round(255 * x) for c in colours for x in to_rgb(c)]
    sample = np.concatenate([f[::3, ::3] for f in frames], axis=0)
    rest = Image.fromarray(sample).quantize(colors=256 - len(colours)).getpalette()
    palette = (exact + rest)[: 3 * 256]
    nearest = _NearestColour(np.asarray(palette, dtype=np.int32).reshape(-1, 3))
    images = []
    for frame in frames:
        image = Image.fromarray(nearest(frame))  # mode L; its palette makes it P
        image.putpalette(palette)
        images.append(image)
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)


class _NearestColour:
    """Maps RGB frames onto a palette ``[P, 3]``, remembering each 24-bit colour's entry."""

    def __init__(self, palette: np.ndarray) -> None:
        self.palette = palette
        self.entry = np.full(1 << 24, -1, dtype=np.int16)

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        rgb = frame.astype(np.int32)
        code = (rgb[..., 0] << 16) | (rgb[..., 1] << 8) | rgb[..., 2]
        index = self.entry[code]
        missing = index < 0
        if missing.any():
            new = np.unique(code[missing])
            colours = np.stack([new >> 16, (new >> 8) & 255, new & 255], axis=-1)
            distance = ((colours[:, None] - self.palette[None]) ** 2).sum(-1)
            self.entry[new] = distance.argmin(1)
            index = self.entry[code]
        return index.astype(np.uint8)
