"""FMAEnv: seeding, autoreset, truncation, input checks, and the scripted controller."""

import math

import pytest
import torch

from iamappo.common.errors import ConfigError
from iamappo.env import FMAConfig, FMAEnv
from iamappo.env.config import TASK_FIELDS, TASKS, task_overrides
from iamappo.env.core import (
    EVENTS,
    OWN_DIM,
    OWN_P,
    OWN_PE,
    OWN_PV,
    OWN_V,
    SLOT_DIM,
    TERMS,
    initial_state,
    observe,
)
from iamappo.env.geometry import hausdorff
from iamappo.env.heuristic import heuristic_action
from iamappo.hierarchy.rollout import Episode, heuristic_policy, random_policy, rollout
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
    assert not bool(mask[..., 3:].any()) and bool((team[..., OWN_DIM + SLOT_DIM * 3 :] == 0).all())
    # agent 0's teammates in F4 are agents 1, 2, 3 (all within 2 m in the initial F8)
    first_slot = slice(OWN_DIM, OWN_DIM + SLOT_DIM)
    torch.testing.assert_close(team[:, 0, first_slot], env.obs.local[:, 0, first_slot])


def test_agent_id_appends_each_agents_one_hot_to_h_i_and_nothing_else() -> None:
    plain, ided = FMAEnv(num_envs=3, seed=0), FMAEnv(FMAConfig(agent_id=True), num_envs=3, seed=0)
    assert ided.config.team_obs_dim == plain.config.team_obs_dim + 8 == 42
    eye = torch.eye(8).expand(3, 8, 8)
    for pattern in (plain.state.pattern, torch.full((3, 8), 4), torch.tensor([[8, 4] * 4] * 3)):
        (h, mask), (h_id, mask_id) = plain.observe_team(pattern), ided.observe_team(pattern)
        assert torch.equal(h_id[..., :34], h) and torch.equal(mask_id, mask)
        assert torch.equal(h_id[..., 34:], eye)
    action = torch.rand(3, 8, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    a, b = plain.step(action), ided.step(action)
    assert torch.equal(b.obs.team[..., 34:], eye) and torch.equal(b.obs.local, a.obs.local)
    assert torch.equal(b.reward.total, a.reward.total)  # the task itself is unchanged


def test_agent_slot_appends_each_agents_own_template_vertex_to_h_i() -> None:
    plain = FMAEnv(num_envs=3, seed=0)
    slotted = FMAEnv(FMAConfig(agent_slot=True), num_envs=3, seed=0)
    both = FMAEnv(FMAConfig(agent_id=True, agent_slot=True), num_envs=3, seed=0)
    assert slotted.config.team_obs_dim == 36 and both.config.team_obs_dim == 44
    radius = {8: 0.9, 4: 0.7}
    for pattern in (plain.state.pattern, torch.full((3, 8), 4), torch.tensor([[8, 4] * 4] * 3)):
        h, h_slot, h_both = (env.observe_team(pattern)[0] for env in (plain, slotted, both))
        slot = h_slot[..., 34:]
        assert torch.equal(h_slot[..., :34], h) and torch.equal(h_both[..., 42:], slot)
        assert torch.equal(h_both[..., 34:42], torch.eye(8).expand(3, 8, 8))
        want = torch.tensor([radius[int(c)] for c in pattern[0]]).expand(3, 8)
        torch.testing.assert_close(torch.linalg.vector_norm(slot, dim=-1), want)
    for c, teams in ((8, [range(8)]), (4, [range(4), range(4, 8)])):
        slot = slotted.observe_team(torch.full((3, 8), c))[0][0, :, 34:]
        for team in teams:  # a team's slots are its template: distinct, centred on the group
            vertices = slot[list(team)]
            assert torch.pdist(vertices).min() > 0.5
            torch.testing.assert_close(vertices.mean(0), torch.zeros(2), atol=1e-6, rtol=0)
            template = slotted.tables.templates[slotted.config.formation_index(c)]
            assert float(hausdorff(vertices, template)) < 1e-6  # R_f's distance: on it
    action = torch.rand(3, 8, 2, generator=torch.Generator().manual_seed(1)) * 2 - 1
    a, b = plain.step(action), slotted.step(action)
    assert torch.equal(b.obs.local, a.obs.local) and torch.equal(b.reward.total, a.reward.total)


def test_heuristic_beats_random_actions_by_a_wide_margin() -> None:
    env = FMAEnv(num_envs=16, seed=0)
    scripted = rollout(env, heuristic_policy, central_rule, seed=0).return_of("R").mean()
    rand = rollout(env, random_policy, central_rule, seed=0).return_of("R").mean()
    assert rand < -1000  # random accelerations get caught and break formation
    assert scripted > 0.05 * rand  # at least 20x smaller penalty


def test_splitting_by_the_central_rule_avoids_collisions_that_F8_suffers() -> None:
    env = FMAEnv(num_envs=16, seed=0)
    collisions = EVENTS.index("collisions")
    held = rollout(env, heuristic_policy, fixed_rule(8), seed=0).event_totals[:, collisions]
    split = rollout(env, heuristic_policy, central_rule, seed=0).event_totals[:, collisions]
    held, split = held.float(), split.float()
    assert held.mean() > 20  # held in slow F8 the pursuer (0.6 m/s > 0.5 m/s) catches it
    assert split.mean() < 0.2 * held.mean()


def test_the_scripted_controller_stays_in_the_area_at_a_one_second_step() -> None:
    """At 1.2 m per step a slide along the edge's tangent alone grows the radius by l^2 / 2r
    per step and leaves the area (R -74,000 per episode on 600 episodes); the inward edge
    correction keeps every agent in, with few collisions, under both readings of the task."""
    events = {name: EVENTS.index(name) for name in ("collisions", "out_of_area")}
    for task in ("v2", "mpe-0.1s"):
        env = FMAEnv(FMAConfig.task(task), num_envs=32, seed=3)
        episode = rollout(env, heuristic_policy, central_rule, seed=3)
        totals = episode.event_totals.float().mean(0)
        assert float(totals[events["out_of_area"]]) == 0.0, task
        assert float(totals[events["collisions"]]) < 2.0, task
        tangent_only = rollout(
            env,
            lambda e, c: heuristic_action(e.config, e.tables, e.state, c, edge_gain=0.0),
            central_rule,
            seed=3,
        )
        if task == "v2":
            assert float(tangent_only.event_totals.float().mean(0)[events["out_of_area"]]) > 100


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_matches_cpu() -> None:
    cpu = FMAEnv(num_envs=4, seed=0)
    cuda = FMAEnv(num_envs=4, seed=0, device="cuda")
    cuda.state = type(cpu.state)(**{k: v.cuda() for k, v in vars(cpu.state).items()})
    action = torch.rand(4, 8, 2) * 2 - 1
    a, b = cpu.step(action), cuda.step(action.cuda())
    torch.testing.assert_close(b.obs.team.cpu(), a.obs.team)
    torch.testing.assert_close(b.reward.total.cpu(), a.reward.total)


def test_observation_slices_name_the_layout() -> None:
    config = FMAConfig()
    env = FMAEnv(config, num_envs=3, seed=4)
    state, obs = env.state, env.obs
    for view in (obs.own, obs.local, obs.team):
        assert torch.equal(view[..., OWN_P], state.p) and torch.equal(view[..., OWN_V], state.v)
        assert torch.equal(view[..., OWN_PV], torch.cat([state.p, state.v], -1))
        assert torch.equal(view[..., OWN_PE], state.p_e.unsqueeze(1).expand(3, 8, 2))
    assert obs.own.shape[-1] == OWN_DIM == config.own_obs_dim
    assert obs.local.shape[-1] == OWN_DIM + SLOT_DIM * 7 == config.local_obs_dim
    assert obs.team.shape[-1] == OWN_DIM + SLOT_DIM * config.max_teammates == config.team_obs_dim
    # slot 0 of agent 1 holds agent 0 where it is heard: (p_0, v_0) at OWN_PV within the slot
    slot = obs.local[:, 1, OWN_DIM : OWN_DIM + SLOT_DIM]
    heard = obs.local_mask[:, 1, 0].unsqueeze(-1)
    assert torch.equal(slot[..., OWN_P], state.p[:, 0] * heard)
    assert torch.equal(slot[..., OWN_V], state.v[:, 0] * heard)


def test_reward_terms_and_events_are_named_in_one_order() -> None:
    env = FMAEnv(num_envs=4, seed=2)
    gen = torch.Generator().manual_seed(0)
    r = env.step(torch.rand(4, 8, 2, generator=gen) * 2 - 1, torch.full((4, 8), 4))
    terms, events = r.reward, r.events
    fields = (terms.formation, terms.area, terms.evasion, terms.alternative)
    assert TERMS == ("R_f", "R_a", "R_e", "R_at")
    assert torch.equal(terms.stacked(), torch.stack(fields, -1))
    for k, name in enumerate(TERMS):
        assert torch.equal(terms.term(name), fields[k])
        assert torch.equal(terms.share(name), terms.agent[..., k])
    assert torch.equal(terms.paper_share(), terms.agent[..., :3].sum(-1))  # bit-identical
    torch.testing.assert_close(terms.paper_share().sum(-1), terms.total)
    assert torch.equal(events.stacked(), torch.stack([getattr(events, e) for e in EVENTS], -1))
    # a fresh state's sums are zero, so after one step they are the step's terms and events
    assert torch.equal(r.final_state.episode_terms, terms.stacked())
    assert torch.equal(r.final_state.episode_events, events.stacked().float())
    with pytest.raises(ValueError, match="R_x"):
        terms.share("R_x")


def test_episode_records_name_their_columns() -> None:
    episode = rollout(FMAEnv(FMAConfig(episode_length=5), num_envs=2), random_policy, 4, seed=1)
    assert Episode.REWARD_NAMES[0] == "R" and Episode.REWARD_NAMES[1:] == TERMS
    assert Episode.EVENT_NAMES == EVENTS
    for k, name in enumerate(Episode.REWARD_NAMES):
        assert torch.equal(episode.reward_of(name), episode.reward[..., k])
        assert torch.equal(episode.return_of(name), episode.returns[:, k])
    with pytest.raises(ValueError, match="collisions"):
        episode.reward_of("collisions")


def test_initial_state_has_one_sum_per_name() -> None:
    config = FMAConfig()
    env = FMAEnv(config, num_envs=2)
    state = initial_state(config, env.tables, 2, torch.Generator().manual_seed(0))
    assert state.episode_terms.shape == (2, len(TERMS))
    assert state.episode_events.shape == (2, len(EVENTS))
    assert torch.equal(observe(config, env.tables, state).own[..., OWN_P], state.p)


def _tensors(*records: object) -> list[torch.Tensor]:
    """Every tensor field of the given dataclass records (states, observations, rewards)."""
    return [t for r in records for t in vars(r).values() if isinstance(t, torch.Tensor)]


@pytest.mark.parametrize("episode_length", [1, 200], ids=["autoreset", "mid-episode"])
def test_an_action_on_the_autograd_graph_leaves_no_graph_in_the_env(episode_length: int) -> None:
    env = FMAEnv(FMAConfig(episode_length=episode_length), num_envs=2, seed=0)
    weights = torch.full((2, 8, 2), 0.3, requires_grad=True)
    r = env.step(weights * 2)  # a policy's output: requires grad and has a grad_fn
    held = _tensors(env.state, env.obs, r.final_state, r.final_obs, r.reward, r.events)
    assert held and not any(t.requires_grad or t.grad_fn is not None for t in held)
    r = env.step(weights * 2)  # and the next step does not hang on the first one's graph
    assert not any(t.requires_grad for t in _tensors(env.state, env.obs, r.reward))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float16])
def test_an_action_of_another_float_dtype_is_cast_to_the_envs(dtype: torch.dtype) -> None:
    cast, native = FMAEnv(num_envs=2, seed=0), FMAEnv(num_envs=2, seed=0)
    action = (torch.rand(2, 8, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1).to(dtype)
    for _ in range(3):
        a, b = cast.step(action), native.step(action.float())
    floats = [t for t in _tensors(cast.state, cast.obs, a.reward) if t.is_floating_point()]
    assert floats and all(t.dtype == torch.float32 for t in floats)
    for x, y in zip(
        _tensors(cast.state, cast.obs, a.reward),
        _tensors(native.state, native.obs, b.reward),
        strict=True,
    ):
        assert torch.equal(x, y)  # the same step as the action cast by the caller, bit for bit
    assert cast.dtype == torch.float32


# ---- task v2: physics substeps ----
def test_substeps_hold_the_action_and_integrate_each_substep() -> None:
    """Ten substeps of 0.1 s against a hand loop of the MPE update with the action held."""
    config = FMAConfig(substeps=10, adversary_policy="stationary", init_jitter=0.0)
    env = FMAEnv(config, num_envs=2, seed=3)
    p, v = env.state.p.clone(), env.state.v.clone()
    action = torch.full((2, config.num_agents, 2), 0.3)
    env.step(action)
    for _ in range(10):
        v = v * (1 - config.damping) + action * config.accel_gain / config.mass * config.dt
        speed = v.norm(dim=-1, keepdim=True)
        v = torch.where(speed > 0.5, v / speed * 0.5, v)  # every agent is in F8: 0.5 m/s
        p = p + v * config.dt
    torch.testing.assert_close(env.state.v, v)
    torch.testing.assert_close(env.state.p, p)
    assert config.step_seconds == pytest.approx(1.0)


def test_a_collision_counts_when_an_agent_passes_the_disc_within_a_step() -> None:
    """Agents that pass within delta_safe of the pursuer mid-step collide though they are clear
    of it at both ends of the step; one 1 s substep sees only the end and misses them."""
    collisions = {}
    for substeps, dt in ((10, 0.1), (1, 1.0)):
        config = FMAConfig(
            substeps=substeps, dt=dt, damping=0.0, adversary_policy="stationary", evasion_radius=1.8
        )
        env = FMAEnv(config, num_envs=1, seed=0)
        env.state.p_e = torch.zeros(1, 2)
        env.state.p = torch.zeros_like(env.state.p) + torch.tensor([-0.25, 1.79])
        env.state.v = torch.zeros_like(env.state.v) + torch.tensor([0.5, 0.0])  # F8's top speed
        assert float(env.state.p[0, 0].norm()) > config.evasion_radius  # clear at the start
        result = env.step(torch.zeros(1, config.num_agents, 2))
        assert float(env.state.p[0, 0].norm()) > config.evasion_radius  # and at the end
        collisions[substeps] = int(result.events.collisions[0])
    assert collisions == {10: 8, 1: 0}


def test_task_v2_and_mpe_01s_are_named_configs() -> None:
    v2, first = FMAConfig.task("v2"), FMAConfig.task("mpe-0.1s")
    assert v2 == FMAConfig() and v2.task_name == "v2"  # v2 is the default
    assert (v2.substeps, v2.evasion_radius, v2.template_radii) == (10, 1.8, (0.9, 0.7))
    assert (first.substeps, first.evasion_radius, first.template_radii) == (1, 1.2, (1.0, 0.7))
    assert first.task_name == "mpe-0.1s" and FMAConfig(substeps=5).task_name is None
    assert FMAConfig.task("v2", episode_length=20).episode_length == 20
    assert task_overrides("mpe-0.1s") == {
        "env.substeps": 1,
        "env.evasion_radius": 1.2,
        "env.template_radii": (1.0, 0.7),
    }
    # a named task sets only the fields its name stands for
    assert all(set(changes) <= set(TASK_FIELDS) for changes in TASKS.values())
    with pytest.raises(ConfigError, match="task 'v3'"):
        FMAConfig.task("v3")
    with pytest.raises(ConfigError, match="substeps"):
        FMAConfig(substeps=0)


def test_the_scripted_action_reaches_its_velocity_by_the_end_of_a_held_step() -> None:
    from iamappo.env.heuristic import velocity_action

    for substeps in (1, 10):
        config = FMAConfig(substeps=substeps, dt=0.1, adversary_policy="stationary")
        v0 = torch.tensor([[0.1, -0.2]])
        desired = torch.tensor([[0.3, 0.2]])
        a = velocity_action(config, v0, desired)
        v = v0
        for _ in range(substeps):
            v = v * (1 - config.damping) + a * config.accel_gain / config.mass * config.dt
        torch.testing.assert_close(v, desired)


def test_nested_teammate_order_puts_each_agents_F4_team_first_in_F8() -> None:
    """Under ``nested`` the first three F8 slots are i's F4 team for every agent (by index
    that holds only for agents 0-3: agent 4 sees agents 0, 1, 2, 3 first); the slots hold the
    same teammates, and F4's slots do not change."""
    teams = FMAConfig().teams[1]
    envs = {o: FMAEnv(FMAConfig(teammate_order=o), num_envs=2, seed=5) for o in ("index", "nested")}
    eight, four = torch.full((2, 8), 8), torch.full((2, 8), 4)
    team = {
        o: env.observe_team(eight)[0][..., OWN_DIM:].view(2, 8, 7, SLOT_DIM)
        for o, env in envs.items()
    }
    pv = torch.cat([envs["nested"].state.p, envs["nested"].state.v], -1)  # [2, 8, SLOT_DIM]
    mask = envs["nested"].observe_team(eight)[1]
    for i in range(8):
        own = next(t for t in teams if i in t)
        first = team["nested"][:, i, :3]
        expected = pv[:, [j for j in own if j != i]]
        in_range = mask[:, i, :3].unsqueeze(-1)  # a slot beyond delta_com is zeroed
        assert torch.equal(first, expected * in_range)
        torch.testing.assert_close(team["nested"][:, i].sum(1), team["index"][:, i].sum(1))
    assert not torch.equal(team["nested"][:, 4], team["index"][:, 4])
    assert torch.equal(team["nested"][:, 0], team["index"][:, 0])
    assert torch.equal(envs["nested"].observe_team(four)[0], envs["index"].observe_team(four)[0])
    with pytest.raises(ConfigError, match="teammate_order"):
        FMAConfig(teammate_order="random")


def test_finer_is_each_agents_share_of_the_R_f_its_F4_team_would_have() -> None:
    """``RewardTerms.finer`` (the split-readiness shaping of ``reward=R+split``): agents in F8
    each get a quarter of their F4 team's R_f on the same positions; agents in F4 get 0."""
    from iamappo.env.geometry import hausdorff, regular_polygon

    config = FMAConfig()
    env = FMAEnv(config, num_envs=2, seed=1)
    square = regular_polygon(4, 0.7)
    apart = torch.cat([square - torch.tensor([0.8, 0.0]), square + torch.tensor([0.8, 0.0])])
    order = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 7], [4, 1, 2, 3, 0, 5, 6, 7]])  # 0, 4 swapped
    env.state.p = apart[order] + torch.tensor([[1.0, 0.0], [-1.0, 2.0]]).unsqueeze(1)
    eight = torch.full((2, 8), 8)
    result = env.step(torch.zeros(2, 8, 2), eight)
    p = result.final_state.p
    expected = torch.zeros(2, 8)
    for team in config.teams[1]:
        pos = p[:, list(team)]
        error = hausdorff(pos - pos.mean(1, keepdim=True), square)
        expected[:, list(team)] = (-config.k_f * (error - config.phi_f).clamp_min(0) / 4).unsqueeze(
            -1
        )
    finer = result.reward.finer
    torch.testing.assert_close(finer, expected)
    assert float(finer[0].sum()) == 0.0 and float(finer[1].sum()) < -0.3  # each team a square
    four = env.step(torch.zeros(2, 8, 2), torch.full((2, 8), 4))
    assert torch.equal(four.reward.finer, torch.zeros(2, 8))


def test_group_spread_is_one_on_the_template_and_zero_for_a_point() -> None:
    """A point is within phi_f of the F4 template (R_f = 0) but has spread 0; the templates
    themselves have spread 1, and a group doubled in size has spread 2."""
    from iamappo.env.core import COLLAPSED, GROUP_FIGURES, group_spread, held_groups
    from iamappo.env.geometry import regular_polygon

    config = FMAConfig()
    env = FMAEnv(config, num_envs=3, seed=1)
    octagon, square = regular_polygon(8, 0.9), regular_polygon(4, 0.7)
    apart = torch.cat([square - torch.tensor([3.0, 0.0]), 2 * square + torch.tensor([3.0, 0.0])])
    env.state.p = torch.stack([octagon, apart, torch.zeros(8, 2) + torch.tensor([1.0, -2.0])])
    spread = group_spread(config, env.tables, env.state.p)  # groups: F8, then the F4 teams
    torch.testing.assert_close(spread[0, 0], torch.tensor(1.0))
    torch.testing.assert_close(spread[1, 1:], torch.tensor([1.0, 2.0]))
    torch.testing.assert_close(spread[2], torch.zeros(3))
    four = env.step(torch.zeros(3, 8, 2), torch.full((3, 8), 4))
    assert float(four.reward.term("R_f")[2]) == 0.0  # the point: a formed F4 by R_f
    # held_groups counts only the groups R_f charges: F8 on env 0, both F4 on env 1, and on
    # env 2 agent 0 in F8 (the F8 group) beside agents 1..7 in F4 (both F4 teams)
    pattern = torch.tensor([[8] * 8, [4] * 8, [8] + [4] * 7])
    held = held_groups(config, env.tables, env.state.p, pattern)  # held, spread sum, collapsed
    torch.testing.assert_close(held, torch.tensor([[1.0, 1.0, 0.0], [2.0, 3.0, 0.0], [3, 0, 3]]))
    assert GROUP_FIGURES == ("held", "spread", "collapsed") and COLLAPSED == 0.5


def test_shape_is_each_agents_share_of_its_groups_untolerated_formation_error() -> None:
    """``RewardTerms.shape`` (reward ``R+shape``): -k_f d_HD of i's group over its choosers,
    so a point group pays its template's circumradius where R_f charges nothing in F4."""
    from iamappo.env.geometry import regular_polygon

    config = FMAConfig()
    env = FMAEnv(config, num_envs=2, seed=1)
    square = regular_polygon(4, 0.7)
    point = torch.zeros(4, 2) + torch.tensor([-3.0, 0.0])
    env.state.p = torch.stack(
        [
            torch.cat([square + torch.tensor([3.0, 0.0]), point]),
            regular_polygon(8, 0.9),
        ]
    )
    result = env.step(torch.zeros(2, 8, 2), torch.tensor([[4] * 8, [8] * 8]))
    shape = result.reward.shape
    assert float(result.reward.term("R_f")[0]) == 0.0  # the square and the point: both "formed"
    torch.testing.assert_close(shape[0, :4], torch.zeros(4), atol=1e-6, rtol=0)
    torch.testing.assert_close(shape[0, 4:], torch.full((4,), -config.k_f * 0.7 / 4))
    torch.testing.assert_close(shape[1], torch.zeros(8), atol=1e-6, rtol=0)


def test_slot_is_each_agents_own_distance_from_its_vertex_of_its_groups_template() -> None:
    """``RewardTerms.slot``: -k_f x agent i's distance from the vertex of its rank in its team,
    of its chosen group's template placed at the group's centre. Unlike d_HD it sees which agent
    stands where: a square with two agents swapped is formed for R_f and the shape term, and a
    point charges every agent its template's circumradius, not a share of it."""
    from iamappo.env.geometry import regular_polygon

    config = FMAConfig()
    env = FMAEnv(config, num_envs=3, seed=1)
    square = regular_polygon(4, 0.7)
    point = torch.zeros(4, 2) + torch.tensor([-3.0, 0.0])
    swapped = square[[2, 1, 0, 3]] + torch.tensor([3.0, 0.0])
    env.state.p = torch.stack(
        [
            torch.cat([square + torch.tensor([3.0, 0.0]), point]),
            regular_polygon(8, 0.9) + torch.tensor([1.0, -2.0]),
            torch.cat([swapped, point]),
        ]
    )
    result = env.step(torch.zeros(3, 8, 2), torch.tensor([[4] * 8, [8] * 8, [4] * 8]))
    slot, shape = result.reward.slot, result.reward.shape
    torch.testing.assert_close(slot[0, :4], torch.zeros(4), atol=1e-6, rtol=0)
    torch.testing.assert_close(slot[0, 4:], torch.full((4,), -config.k_f * 0.7))
    torch.testing.assert_close(slot[1], torch.zeros(8), atol=1e-6, rtol=0)
    torch.testing.assert_close(shape[2, :4], torch.zeros(4), atol=1e-6, rtol=0)
    expected = torch.tensor([1.4, 0.0, 1.4, 0.0]) * -config.k_f
    torch.testing.assert_close(slot[2, :4], expected, atol=1e-6, rtol=0)
