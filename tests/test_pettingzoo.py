"""The PettingZoo ParallelEnv view."""

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from iamappo.env import FMAConfig, FMAEnv, parallel_env


@pytest.mark.parametrize("division", ["central", 8, 4, "random"])
def test_parallel_api(division) -> None:
    parallel_api_test(parallel_env(FMAConfig(episode_length=40), division=division), 60)


def test_parallel_seed() -> None:
    parallel_seed_test(lambda: parallel_env(FMAConfig(episode_length=30)), num_cycles=30)


def test_observations_are_the_batched_envs_team_layout() -> None:
    env = parallel_env(division=4)
    obs, infos = env.reset(seed=5)
    batched = FMAEnv(num_envs=1, seed=5)
    team, _ = batched.observe_team(torch.full((1, 8), 4))
    np.testing.assert_array_equal(np.stack([obs[a] for a in env.agents]), team[0].numpy())
    assert all(info["pattern"] == 4 for info in infos.values())
    actions = {a: np.full(2, 0.5, np.float32) for a in env.agents}
    _, rewards, _, _, infos = env.step(actions)
    result = batched.step(torch.full((1, 8, 2), 0.5), torch.full((1, 8), 4))
    assert list(rewards.values()) == [pytest.approx(float(result.reward.total[0]))] * 8
    assert infos["agent_0"]["reward_terms"]["R_at"] == pytest.approx(
        float(result.reward.alternative[0])
    )


def test_episode_ends_after_T_steps_and_renders() -> None:
    env = parallel_env(FMAConfig(episode_length=3), render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (480, 960, 3) and frame.dtype == np.uint8
    for t in range(3):
        _, _, terminated, truncated, _ = env.step({a: np.zeros(2) for a in env.agents})
        assert not any(terminated.values())
        assert all(truncated.values()) == (t == 2)
    assert env.agents == []
    assert env.render().shape == frame.shape  # the last state can still be drawn
    assert env.state().shape == (36,)


def test_missing_actions_are_an_error() -> None:
    env = parallel_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="no action for"):
        env.step({"agent_0": np.zeros(2)})
