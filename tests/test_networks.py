"""The networks' fixed input transforms: relative observations and the centred state, checked
against hand-computed values and the environment's own layout."""

import pytest
import torch

from iamappo.common import networks
from iamappo.common.networks import (
    Critic,
    GaussianActor,
    centred_state,
    relative_obs,
    with_own_identity,
)
from iamappo.env import FMAConfig, FMAEnv, core
from iamappo.hierarchy.rules import (
    DivisionPolicy,
    division_feature_dim,
    division_features,
    fixed_rule,
)
from iamappo.mappo import MAPPOConfig
from iamappo.mappo.trainer import MAPPO, Task, collect_rollout


def test_the_layout_is_the_environments() -> None:
    assert (networks.OWN_DIM, networks.SLOT_DIM) == (core.OWN_DIM, core.SLOT_DIM)
    assert (slice(0, 2), slice(2, 4), slice(4, 6)) == (core.OWN_P, core.OWN_V, core.OWN_PE)


def test_relative_obs_by_hand() -> None:
    own = [1.0, 2.0, 0.1, 0.2, 4.0, -1.0]  # p_i, v_i, p_e
    filled = [1.5, 2.5, -0.3, 0.4]  # p_j, v_j
    empty = [0.0, 0.0, 0.0, 0.0]
    obs = torch.tensor([own + filled + empty])
    want = [1.0, 2.0, 0.1, 0.2, 3.0, -3.0, 0.5, 0.5, -0.3, 0.4, *empty]
    assert torch.allclose(relative_obs(obs), torch.tensor([want]))


def test_relative_obs_sees_only_p_i_move_when_everything_moves() -> None:
    env = FMAEnv(FMAConfig(), num_envs=3, seed=0)
    env.reset(0)
    obs = env.observe_team(env.state.pattern)[0]
    shifted = obs.clone()
    own, slots = shifted[..., :6], shifted[..., 6:].unflatten(-1, (-1, 4))
    filled = slots.ne(0).any(-1, keepdim=True)
    own[..., 0:2] += torch.tensor([3.0, -2.0])
    own[..., 4:6] += torch.tensor([3.0, -2.0])
    slots[..., 0:2] += torch.where(filled, torch.tensor([3.0, -2.0]), 0.0)
    shifted = torch.cat([own, slots.flatten(-2)], -1)
    a, b = relative_obs(obs), relative_obs(shifted)
    assert torch.allclose(a[..., 2:], b[..., 2:], atol=1e-5)
    assert torch.allclose(b[..., 0:2] - a[..., 0:2], torch.tensor([3.0, -2.0]), atol=1e-5)
    empty = ~filled.expand_as(slots).flatten(-2)
    assert bool(filled.any()) and bool(empty.any())  # the episode start has both kinds of slot
    assert torch.equal(b[..., 6:][empty], torch.zeros(int(empty.sum())))


def test_centred_state_by_hand() -> None:
    # two agents at (1, 0) and (3, 2) with velocities, the adversary at (0, 5) moving (0.1, 0)
    state = torch.tensor([[1.0, 0.0, 0.5, 0.0, 3.0, 2.0, 0.0, -0.5, 0.0, 5.0, 0.1, 0.0]])
    want = [2.0, 1.0, -1.0, -1.0, 0.5, 0.0, 1.0, 1.0, 0.0, -0.5, -2.0, 4.0, 0.1, 0.0]
    assert torch.allclose(centred_state(state), torch.tensor([want]))


@pytest.mark.parametrize("inputs", ["raw", "relative"])
def test_networks_take_their_inputs_through_the_transform(inputs: str) -> None:
    env = FMAConfig()
    torch.manual_seed(0)
    actor = GaussianActor(env.team_obs_dim, 2, (8,), init_log_std=0.0, inputs=inputs)
    critic = Critic(env.state_dim, (8,), heads=env.num_agents, inputs=inputs)
    obs, state = torch.randn(5, env.team_obs_dim), torch.randn(5, env.state_dim)
    seen = relative_obs(obs) if inputs == "relative" else obs
    assert torch.equal(actor(obs), actor.mean(actor.obs_norm.normalize(seen)))
    state_seen = centred_state(state) if inputs == "relative" else state
    assert torch.equal(critic(state), critic.value(critic.state_norm.normalize(state_seen)))
    assert critic(state).shape == (5, env.num_agents)
    assert actor.spec()["inputs"] == inputs
    with pytest.raises(ValueError, match="inputs='polar'"):
        GaussianActor(env.team_obs_dim, 2, (8,), init_log_std=0.0, inputs="polar")


@pytest.mark.parametrize("inputs", ["raw", "relative"])
def test_a_prepared_batch_sliced_is_the_networks_on_the_slice_bit_for_bit(inputs: str) -> None:
    # what MAPPO.update and distillation rely on to prepare the inputs once per pass
    env = FMAEnv(FMAConfig(), num_envs=6, seed=0)
    env.reset(0)
    obs, state = env.observe_team(fixed_rule(8)(env))[0], env.obs.state  # [6, N, obs], [6, s]
    n = env.config.num_agents
    torch.manual_seed(0)
    actor = GaussianActor(env.config.team_obs_dim, 2, (8,), 0.0, inputs, own_id=n)
    critic = Critic(env.config.state_dim, (8,), heads=n, inputs=inputs)
    actor.obs_norm.update(actor.features(obs.flatten(0, 1)))
    critic.state_norm.update(critic.features(state))
    idx = torch.tensor([4, 1, 1, 3])
    assert torch.equal(actor.prepare(obs)[idx], actor.prepare(obs[idx]))
    assert torch.equal(actor.head(actor.prepare(obs)[idx]), actor(obs[idx]))
    assert torch.equal(critic.prepare(state)[idx], critic.prepare(state[idx]))
    assert torch.equal(critic.head(critic.prepare(state)[idx]), critic(state[idx]))
    assert actor.prepare(obs).shape == (6, n, env.config.team_obs_dim + n)


def test_the_critic_passes_its_extra_floats_through_the_relative_transform() -> None:
    env = FMAConfig()
    n = env.num_agents
    critic = Critic(env.state_dim + n, (8,), inputs="relative", extra_dim=n)
    state = torch.randn(5, env.state_dim)
    extra = torch.rand(5, n)
    seen = critic.features(torch.cat([state, extra], -1))
    assert torch.equal(seen, torch.cat([centred_state(state), extra], -1))
    assert critic(torch.cat([state, extra], -1)).shape == (5,)
    with pytest.raises(ValueError, match="extra_dim=-1"):
        Critic(env.state_dim, (8,), extra_dim=-1)


@pytest.mark.parametrize("features", ["o", "o+rule"])
def test_pi_f_makes_only_the_o_i_part_of_h_i_relative(features: str) -> None:
    env = FMAEnv(FMAConfig(), num_envs=2, seed=0)
    env.reset(0)
    h = division_features(env, features)
    pi_f = DivisionPolicy(division_feature_dim(8, 2, features), 2, (8,), features, "relative")
    o_dim = 6 + 4 * 7
    seen = pi_f.features_of(h)
    assert torch.equal(seen[..., :o_dim], relative_obs(h[..., :o_dim]))
    assert torch.equal(seen[..., o_dim:], h[..., o_dim:])
    copy = DivisionPolicy.from_spec(pi_f.spec(), pi_f.state_dict())
    assert copy.inputs == "relative" and torch.equal(copy(h), pi_f(h))
    old = {k: v for k, v in pi_f.spec().items() if k != "inputs"}  # a record from before
    assert DivisionPolicy.from_spec(old).inputs == "raw"


def test_the_statistics_are_fitted_on_what_the_networks_see() -> None:
    env = FMAEnv(FMAConfig(), num_envs=4, seed=0)
    config = MAPPOConfig(inputs="relative", hidden_sizes=(8,), update_epochs=1, num_minibatches=1)
    learner = MAPPO(env.config.team_obs_dim, env.config.state_dim, env.config.num_agents, config)
    rollout, _ = collect_rollout(env, learner, Task(division=fixed_rule(8)), steps=6)
    learner.update(rollout)  # the first update: the statistics are this rollout's alone
    want_obs = relative_obs(rollout.obs).flatten(0, 2).double().mean(0)
    want_state = centred_state(rollout.state).flatten(0, 1).double().mean(0)
    assert torch.allclose(learner.actor.obs_norm.mean, want_obs, atol=1e-5)
    assert torch.allclose(learner.critic.state_norm.mean, want_state, atol=1e-5)


def test_relative_obs_passes_the_identity_through() -> None:
    own = [1.0, 2.0, 0.1, 0.2, 4.0, -1.0]
    filled = [1.5, 2.5, -0.3, 0.4]
    ident = [0.0, 1.0, 0.0, 0.0]  # agent 1 of 4: four floats, the width of a slot
    obs = torch.tensor([own + filled + ident])
    want = [1.0, 2.0, 0.1, 0.2, 3.0, -3.0, 0.5, 0.5, -0.3, 0.4, *ident]
    assert torch.allclose(relative_obs(obs, id_dim=4), torch.tensor([want]))


def test_agent_identity_or_slot_lets_a_shared_actor_split_a_point() -> None:
    # a group gathered into one point: without identity every member sees the same h'_i, so a
    # shared deterministic actor moves them as one; with it, they can part
    for config, parts in (
        (FMAConfig(), False),
        (FMAConfig(agent_id=True), True),
        (FMAConfig(agent_slot=True), True),
    ):
        env = FMAEnv(config, num_envs=2, seed=0)
        env.reset(0)
        env.state.p[:] = torch.tensor([0.5, -0.3])
        env.state.v.zero_()
        env.obs = core.observe(config, env.tables, env.state)
        torch.manual_seed(0)
        actor = GaussianActor(config.team_obs_dim, 2, (8,), 0.0, "relative", id_dim=config.id_dim)
        torch.nn.init.normal_(actor.mean.net[-1].weight)  # a head far from its 0.01 init
        with torch.no_grad():
            action = actor(env.observe_team(env.state.pattern)[0])  # [B, N, 2]
        spread = (action - action[:, :1]).abs().amax()
        assert (spread > 1e-2) == parts, config


def test_an_actor_with_its_own_identity_starts_as_the_actor_and_can_split_a_point() -> None:
    config = FMAConfig()
    env = FMAEnv(config, num_envs=3, seed=1)
    torch.manual_seed(0)
    actor = GaussianActor(config.team_obs_dim, 2, (8, 8), -1.0, "relative")
    torch.nn.init.normal_(actor.mean.net[-1].weight)
    actor.obs_norm.update(torch.randn(64, config.team_obs_dim) * 3.0 + 1.0)
    wide = with_own_identity(actor, config.num_agents)
    obs = env.observe_team(env.state.pattern)[0]  # [B, N, D]
    with torch.no_grad():
        torch.testing.assert_close(wide(obs), actor(obs))  # zero weights on the one-hot
        assert wide.spec() == actor.spec() | {"own_id": 8}
        # a group gathered into one point: every member sees the same h'_i
        point = obs[:, :1].expand_as(obs)
        same = actor(point)
        assert (same - same[:, :1]).abs().amax() < 1e-6
        wide.mean.net[0].weight[:, -8:].normal_()  # what fine-tuning may learn
        parted = wide(point)
        assert (parted - parted[:, :1]).abs().amax() > 1e-2
        copy = GaussianActor.from_spec(wide.spec(), wide.state_dict())
        assert copy.own_id == 8 and torch.equal(copy(obs), wide(obs))
    with pytest.raises(ValueError, match="own_id=8 needs the agent axis"):
        wide(obs[:, :4])
    with pytest.raises(ValueError, match="already has own_id"):
        with_own_identity(wide, 8)
    for bad in (-1, 2.0, True):
        with pytest.raises(ValueError, match="own_id"):
            GaussianActor.from_spec({**wide.spec(), "own_id": bad})
    assert "own_id" not in actor.spec()  # the records of actors without it read as before
    assert GaussianActor.from_spec(actor.spec()).own_id == 0


def test_an_actor_spec_records_its_identity_width() -> None:
    config = FMAConfig(agent_id=True)
    actor = GaussianActor(config.team_obs_dim, 2, (8,), 0.0, "relative", id_dim=config.id_dim)
    spec = actor.spec()
    assert spec["id_dim"] == 8 and spec["obs_dim"] == 42
    copy = GaussianActor.from_spec(spec, actor.state_dict())
    obs = torch.randn(3, 42)
    assert copy.id_dim == 8 and torch.equal(copy(obs), actor(obs))
    old = {k: v for k, v in GaussianActor(34, 2, (8,), 0.0).spec().items() if k != "id_dim"}
    assert GaussianActor.from_spec(old).id_dim == 0  # a record from before the field
    for bad in (-1, 42, 2.0, True):
        with pytest.raises(ValueError, match="id_dim"):
            GaussianActor.from_spec({**spec, "id_dim": bad})
