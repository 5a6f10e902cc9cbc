"""FMAEnv: seeding, autoreset, truncation, input checks, and the scripted controller."""

import math

import pytest
import torch

from iamappo.env import FMAConfig, FMAEnv
from iamappo.hierarchy.rollout import heuristic_policy, random_policy, rollout
from iamappo.hierarchy.rules import central_rule, fixed_rule


def run(env: FMAEnv, steps: int, seed: int) -> list[torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(steps):
        action = torch.rand(env.num_envs, env.config.num_agents, 2, generator=gen) * 2 - 1
        r = env.step(action)
        out += [r.obs.local, r.obs.team, r.obs.state, r.reward.total, r.final_obs.state]
    return out


def test_equal_seeds_give_bit_identical_rollouts_across_autoreset() -> None:
    config = FMAConfig(episode_length=7)
    a = run(FMAEnv(config, num_envs=3, seed=11), 20, seed=5)
    b = run(FMAEnv(config, num_envs=3, seed=11), 20, seed=5)
    assert all(torch.equal(x, y) for x, y in zip(a, b, strict=True))


def test_different_seeds_give_different_episodes() -> None:
    a = FMAEnv(num_envs=2, seed=1).obs.state
    b = FMAEnv(num_envs=2, seed=2).obs.state
    assert not torch.equal(a, b)
    env = FMAEnv(num_envs=2, seed=1)
    assert not torch.equal(env.obs.state[0], env.obs.state[1])  # envs of one batch differ too


def test_reset_with_seed_restarts_the_stream() -> None:
    env = FMAEnv(num_envs=4, seed=3)
    first = env.obs.state.clone()
    env.step(torch.zeros(4, 8, 2))
    assert torch.equal(env.reset(seed=3).state, first)


def test_initial_state_matches_the_documented_distribution() -> None:
    config = FMAConfig()
    env = FMAEnv(config, num_envs=2000, seed=0)
    s = env.state
    centre = s.p.mean(1)
    assert centre.norm(dim=-1).max() < config.init_center_radius + 0.1
    gap = (s.p_e - centre).norm(dim=-1)
    assert gap.min() > 5.0 - 0.15 and gap.max() < 7.0 + 0.15
    assert torch.equal(s.v, torch.zeros_like(s.v)) and bool((s.pattern == 8).all())
    assert bool((s.t == 0).all())


def test_truncation_after_T_steps_and_final_observation_kept() -> None:
    config = FMAConfig(episode_length=5)
    env = FMAEnv(config, num_envs=3, seed=0)
    total = torch.zeros(3)
    for t in range(5):
        r = env.step(torch.full((3, 8, 2), 0.3))
        total += r.reward.total
        assert not bool(r.terminated.any())
        assert bool(r.truncated.all()) == (t == 4)
    # the finished episode's statistics and last observation survive the autoreset
    assert torch.equal(r.final_state.t, torch.full((3,), 5))
    torch.testing.assert_close(r.final_state.episode_return, total)
    assert torch.equal(r.final_obs.state[:, :2], r.final_state.p[:, 0])
    # the returned observation is the fresh episode's
    assert torch.equal(env.state.t, torch.zeros(3, dtype=torch.long))
    assert torch.equal(r.obs.state, env.obs.state)
    assert not torch.equal(r.obs.state, r.final_obs.state)
    assert torch.equal(env.state.episode_return, torch.zeros(3))


def test_autoreset_is_masked_per_env() -> None:
    env = FMAEnv(FMAConfig(episode_length=10), num_envs=3, seed=0)
    env.step(torch.zeros(3, 8, 2))
    env.state.t[1] = 9  # env 1 is one step from its end, envs 0 and 2 are not
    r = env.step(torch.zeros(3, 8, 2))
    assert r.truncated.tolist() == [False, True, False]
    assert env.state.t.tolist() == [2, 0, 2]
    for b in (0, 2):  # untouched envs continue from their post-step state
        assert torch.equal(env.state.p[b], r.final_state.p[b])
    assert not torch.equal(env.state.p[1], r.final_state.p[1])
    assert env.state.episode_return[1] == 0


def test_no_adversary_no_action_rest_state_has_zero_velocity_change() -> None:
    env = FMAEnv(FMAConfig(adversary_policy="stationary"), num_envs=2, seed=0)
    p_e = env.state.p_e.clone()
    r = env.step(torch.zeros(2, 8, 2))
    assert torch.equal(r.final_state.p_e, p_e)
    assert torch.equal(r.final_state.v, torch.zeros(2, 8, 2))


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (torch.zeros(3, 8, 2), r"action: expected a tensor of shape \(2, 8, 2\)"),
        (torch.zeros(2, 8, 3), r"action: expected a tensor of shape"),
        (torch.zeros(2, 8, 2, dtype=torch.long), "action: expected a floating-point tensor"),
        (torch.full((2, 8, 2), math.nan), "action: contains NaN or inf"),
        (torch.full((2, 8, 2), math.inf), "action: contains NaN or inf"),
    ],
)
def test_bad_actions_raise_clear_errors(action: torch.Tensor, message: str) -> None:
    env = FMAEnv(num_envs=2)
    with pytest.raises(ValueError, match=message):
        env.step(action)


@pytest.mark.parametrize(
    ("pattern", "message"),
    [
        (torch.full((2, 8), 5), r"pattern: values \[5\] are not formation sizes"),
        (torch.full((2, 7), 8), r"pattern: expected a tensor of shape \(2, 8\)"),
        (torch.full((2, 8), 8.0), "pattern: expected an integer tensor"),
    ],
)
def test_bad_patterns_raise_clear_errors(pattern: torch.Tensor, message: str) -> None:
    env = FMAEnv(num_envs=2)
    with pytest.raises(ValueError, match=message):
        env.step(torch.zeros(2, 8, 2), pattern)


def test_observe_team_checks_the_pattern() -> None:
    env = FMAEnv(num_envs=2)
    with pytest.raises(ValueError, match=r"pattern: values \[3\]"):
        env.observe_team(torch.full((2, 8), 3))


def test_a_bad_step_does_not_change_the_state() -> None:
    env = FMAEnv(num_envs=2)
    before = env.state.p.clone()
    with pytest.raises(ValueError):
        env.step(torch.full((2, 8, 2), math.nan))
    assert torch.equal(env.state.p, before)


def test_observe_team_reshapes_for_a_chosen_pattern() -> None:
    env = FMAEnv(num_envs=3, seed=0)
    team, mask = env.observe_team(env.state.pattern)
    assert torch.equal(team, env.obs.team) and torch.equal(mask, env.obs.team_mask)
    four = torch.full((3, 8), 4)
    team, mask = env.observe_team(four)
    assert not bool(mask[..., 3:].any()) and bool((team[..., 6 + 4 * 3 :] == 0).all())
    # agent 0's teammates in F4 are agents 1, 2, 3 (all within 2 m in the initial F8)
    torch.testing.assert_close(team[:, 0, 6:10], env.obs.local[:, 0, 6:10])


def test_heuristic_beats_random_actions_by_a_wide_margin() -> None:
    env = FMAEnv(num_envs=16, seed=0)
    scripted = rollout(env, heuristic_policy, central_rule, seed=0).returns[:, 0].mean()
    rand = rollout(env, random_policy, central_rule, seed=0).returns[:, 0].mean()
    assert rand < -1000  # random accelerations get caught and break formation
    assert scripted > 0.05 * rand  # at least 20x smaller penalty


def test_splitting_by_the_central_rule_avoids_collisions_that_F8_suffers() -> None:
    env = FMAEnv(num_envs=16, seed=0)
    held = rollout(env, heuristic_policy, fixed_rule(8), seed=0).event_totals[:, 0].float()
    split = rollout(env, heuristic_policy, central_rule, seed=0).event_totals[:, 0].float()
    assert held.mean() > 20  # held in slow F8 the pursuer (0.6 m/s > 0.5 m/s) catches it
    assert split.mean() < 0.2 * held.mean()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    cpu = FMAEnv(num_envs=4, seed=0)
    cuda = FMAEnv(num_envs=4, seed=0, device="cuda")
    cuda.state = type(cpu.state)(**{k: v.cuda() for k, v in vars(cpu.state).items()})
    action = torch.rand(4, 8, 2) * 2 - 1
    a, b = cpu.step(action), cuda.step(action.cuda())
    torch.testing.assert_close(b.obs.team.cpu(), a.obs.team)
    torch.testing.assert_close(b.reward.total.cpu(), a.reward.total)
