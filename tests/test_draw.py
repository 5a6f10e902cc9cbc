"""Frames and GIFs of episodes (``iamappo.env.draw``)."""

from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageSequence

from iamappo.env.config import FMAConfig
from iamappo.env.draw import FrameDrawer, render_frame, save_gif
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rollout import heuristic_policy, rollout
from iamappo.hierarchy.rules import make_rule


def _episode():
    config = FMAConfig(episode_length=20)
    env = FMAEnv(config, num_envs=2, seed=4)
    return config, env, rollout(env, heuristic_policy, make_rule("ce"), seed=4, record=True)


def test_a_reused_drawer_draws_each_state_as_a_fresh_one_would() -> None:
    config, env, episode = _episode()
    pattern = episode.pattern[:, 1]
    assert (pattern == 4).any() and (pattern == 8).all(-1).any()  # both formations drawn
    draw = FrameDrawer(config, env.tables)
    for state, neighbours in zip(episode.states, episode.neighbours, strict=True):
        reused = draw(state, neighbours, 1, title="t")
        fresh = render_frame(config, env.tables, state, neighbours, 1, title="t")
        assert np.array_equal(reused, fresh)
    assert reused.shape == (480, 960, 3)
    first = render_frame(config, env.tables, episode.states[0], episode.neighbours[0], 1)
    assert not np.array_equal(first, reused)  # the frames do change


def test_save_gif_keeps_every_frame_close_to_its_colours(tmp_path: Path) -> None:
    config, env, episode = _episode()
    draw = FrameDrawer(config, env.tables)
    frames = [draw(s, n, 0) for s, n in zip(episode.states, episode.neighbours, strict=True)]
    gif = tmp_path / "e.gif"
    save_gif(frames, str(gif), fps=5.0)
    read = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(gif))]
    assert len(read) == len(frames)
    for written, frame in zip(read, frames, strict=True):
        error = np.abs(written.astype(int) - frame.astype(int))
        assert np.quantile(error, 0.999) <= 24 and error.mean() < 0.2
    assert Image.open(gif).info["duration"] == 200


def test_render_frame_draws_the_state_it_is_given() -> None:
    config, env, episode = _episode()
    state = episode.states[-1]
    moved = state.__class__(**{**vars(state), "p_e": state.p_e + torch.tensor([3.0, 0.0])})
    a = render_frame(config, env.tables, state, episode.neighbours[-1], 0)
    b = render_frame(config, env.tables, moved, episode.neighbours[-1], 0)
    assert not np.array_equal(a, b)


def test_save_gif_keeps_a_colour_that_shows_in_one_frame_only(tmp_path: Path) -> None:
    """A split drawn for a few steps must keep its groups' colours in the GIF."""
    frames = [np.full((60, 80, 3), 238, dtype=np.uint8) for _ in range(40)]
    for k, frame in enumerate(frames):  # a dot moves, so that no two frames are alike
        frame[50:53, k : k + 3] = 0
    frames[17][10:16, 10:16] = (0x2C, 0xA0, 0x2C)  # a drawn colour (GROUP_COLOURS[1])
    frames[29][30:36, 40:46] = (0x12, 0x80, 0xF0)  # a colour of no artist
    gif = tmp_path / "one.gif"
    save_gif(frames, str(gif))
    read = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(Image.open(gif))]
    assert read[17][12, 12].tolist() == [0x2C, 0xA0, 0x2C]
    assert np.abs(read[29][32, 42].astype(int) - [0x12, 0x80, 0xF0]).max() <= 8
    assert read[5][12, 12].tolist() == [238, 238, 238]
