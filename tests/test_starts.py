"""Where training episodes begin: StatePool and the scripted controller's pool."""

import dataclasses

import pytest
import torch

from iamappo.env import FMAConfig
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rollout import heuristic_policy, rollout
from iamappo.hierarchy.rules import make_rule
from iamappo.hierarchy.starts import KINEMATIC, StatePool, scripted_pool

SHORT = FMAConfig(episode_length=6)


def _pool(share: float, size: int = 5, seed: int = 3) -> StatePool:
    """``size`` distinct states far from any task start (centres 50 m + k out)."""
    n = SHORT.num_agents
    g = torch.Generator().manual_seed(seed)
    p = (
        50.0
        + torch.arange(size, dtype=torch.float32)[:, None, None]
        + torch.rand(size, n, 2, generator=g)
    )
    states = {
        "p": p,
        "v": torch.rand(size, n, 2, generator=g),
        "p_e": p[:, 0] + 3.0,
        "v_e": torch.rand(size, 2, generator=g),
        "pattern": torch.full((size, n), 4, dtype=torch.long),
    }
    return StatePool(states=states, share=share)


def _from_pool(env: FMAEnv, pool: StatePool) -> torch.Tensor:
    """``[B]`` bool: the env's state is exactly one of the pool's, field by field."""
    hit = torch.zeros(env.num_envs, len(pool), dtype=torch.bool)
    for m in range(len(pool)):
        same = torch.ones(env.num_envs, dtype=torch.bool)
        for name in KINEMATIC:
            x = getattr(env.state, name)
            same &= (x == pool.states[name][m]).flatten(1).all(-1)
        hit[:, m] = same
    return hit.any(-1)


def _play(env: FMAEnv, steps: int) -> None:
    for _ in range(steps):
        env.step(torch.zeros(env.num_envs, env.config.num_agents, 2))


def test_share_zero_plays_exactly_the_tasks_own_episodes() -> None:
    plain = FMAEnv(SHORT, num_envs=8, seed=11)
    pooled = FMAEnv(SHORT, num_envs=8, seed=11, starts=_pool(0.0))
    for env in (plain, pooled):
        _play(env, 2 * SHORT.episode_length + 1)  # through two autoresets
    for field in dataclasses.fields(plain.state):
        assert torch.equal(getattr(plain.state, field.name), getattr(pooled.state, field.name))


def test_share_one_starts_every_episode_from_the_pool_with_a_fresh_clock() -> None:
    pool = _pool(1.0)
    env = FMAEnv(SHORT, num_envs=16, seed=0, starts=pool)
    assert _from_pool(env, pool).all()
    _play(env, 1)
    assert not _from_pool(env, pool).any()  # the state moved on
    _play(env, SHORT.episode_length - 1)  # the episode ended: every env reset from the pool
    assert _from_pool(env, pool).all()
    assert (env.state.t == 0).all() and (env.state.episode_return == 0).all()
    assert (env.state.episode_terms == 0).all() and (env.state.episode_events == 0).all()
    # the observation is the pooled state's own: o_i^- starts with p_i
    assert torch.equal(env.obs.own[..., :2], env.state.p)


def test_a_share_of_episodes_start_from_the_pool() -> None:
    pool = _pool(0.3)
    env = FMAEnv(SHORT, num_envs=4000, seed=5, starts=pool)
    share = float(_from_pool(env, pool).float().mean())
    assert abs(share - 0.3) < 0.03  # 4000 draws: sd 0.007
    # every pooled row is used: the draw is uniform over the pool
    counts = torch.zeros(len(pool))
    for m in range(len(pool)):
        counts[m] = (env.state.p == pool.states["p"][m]).flatten(1).all(-1).sum()
    assert (counts > 0.5 * counts.mean()).all()


def test_bad_pools_are_refused() -> None:
    with pytest.raises(ValueError, match=r"share=1\.5"):
        _pool(1.5)
    states = dict(_pool(1.0).states)
    del states["v_e"]
    with pytest.raises(ValueError, match="expected"):
        StatePool(states=states, share=0.5)


def test_the_scripted_pool_is_the_scripted_controllers_play_under_the_central_rule() -> None:
    config = FMAConfig(episode_length=40)
    pool = scripted_pool(config, episodes=6, seed=21, share=0.5)
    assert len(pool) == 6 * 40 and pool.share == 0.5
    env = FMAEnv(config, num_envs=6, seed=21)
    episode = rollout(env, heuristic_policy, make_rule("ce"), seed=21, record=True)
    for t in (0, 17, 39):  # state after step t, env b, is pool row t * B + b
        assert torch.equal(pool.states["p"][t * 6 : (t + 1) * 6], episode.states[t + 1].p)
        assert torch.equal(pool.states["pattern"][t * 6 : (t + 1) * 6], episode.pattern[t])
