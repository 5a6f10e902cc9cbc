"""The PettingZoo ParallelEnv view."""

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test

from iamappo.env import EVENTS, TERMS, FMAConfig, FMAEnv
from iamappo.hierarchy import parallel_env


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
    assert tuple(infos["agent_0"]["reward_terms"]) == ("R", *TERMS)
    assert tuple(infos["agent_0"]["events"]) == EVENTS
    assert infos["agent_0"]["events"]["switches"] == int(result.events.switches[0])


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


def _zeros(env) -> dict[str, np.ndarray]:
    return {a: np.zeros(2, np.float32) for a in env.possible_agents}


def test_step_and_state_before_reset_are_clear_errors() -> None:
    env = parallel_env()
    with pytest.raises(RuntimeError, match=r"no episode yet: call reset\(\) first"):
        env.step(_zeros(env))
    with pytest.raises(RuntimeError, match=r"no episode yet: call reset\(\) first"):
        env.state()


@pytest.mark.parametrize("actions", ["none", "all"])
def test_step_after_the_episode_ends_is_a_clear_error(actions: str) -> None:
    env = parallel_env(FMAConfig(episode_length=2))
    env.reset(seed=0)
    env.step(_zeros(env))
    env.step(_zeros(env))
    assert env.agents == []
    with pytest.raises(RuntimeError, match=r"the episode ended .*call reset\(\)"):
        env.step({} if actions == "none" else _zeros(env))
    obs, _ = env.reset(seed=0)  # reset starts the next episode as usual
    assert env.agents == env.possible_agents and set(obs) == set(env.agents)
    env.step(_zeros(env))


def test_state_after_the_episode_ends_is_its_final_state() -> None:
    env = parallel_env(FMAConfig(episode_length=2))
    env.reset(seed=0)
    env.step(_zeros(env))
    obs, *_ = env.step(_zeros(env))
    state = env.state()
    n = env.config.num_agents
    for i, agent in enumerate(env.possible_agents):  # the state the last observations came from
        np.testing.assert_array_equal(obs[agent][:4], state[4 * i : 4 * i + 4])
        np.testing.assert_array_equal(obs[agent][4:6], state[4 * n : 4 * n + 2])
    with pytest.raises(RuntimeError):
        env.step(_zeros(env))
    np.testing.assert_array_equal(env.state(), state)  # a refused step moves nothing
