"""FMAConfig and MAPPOConfig: paper defaults, types and values checked naming the field, YAML
round trip."""

import math
import typing

import pytest
import torch

from iamappo.common import errors
from iamappo.env import ConfigError, FMAConfig, FMAEnv
from iamappo.env.config import MAX_MAGNITUDE
from iamappo.mappo import MAPPOConfig


def test_defaults_are_the_papers() -> None:
    c = FMAConfig()
    assert (c.num_agents, c.formations, c.comm_range, c.target_radius) == (8, (8, 4), 2.0, 8.0)
    assert (c.episode_length, c.max_speeds, c.adversary_speed) == (200, (0.5, 1.2), 0.6)
    assert (c.k_f, c.k_a, c.k_e, c.phi_f, c.alpha, c.phi_m) == (1, 0.3, 20, 0.75, 0.5, 100)
    assert c.division_intervals == ((2.8, math.inf), (0.0, 2.8))
    assert c.teams == ((tuple(range(8)),), ((0, 1, 2, 3), (4, 5, 6, 7)))
    assert (c.local_obs_dim, c.team_obs_dim, c.state_dim) == (34, 34, 36)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"formations": (8, 3)}, "formations"),
        ({"formations": (8, 8)}, "formations"),
        ({"num_agents": 0}, "num_agents"),
        ({"comm_range": -1.0}, "comm_range"),
        ({"target_radius": 0.0}, "target_radius"),
        ({"evasion_radius": -0.1}, "evasion_radius"),
        ({"adversary_policy": "teleport"}, "adversary_policy"),
        ({"max_speeds": (0.5,)}, "max_speeds"),
        ({"max_speeds": (0.5, -1.0)}, "max_speeds"),
        ({"teams": ((tuple(range(8)),), ((0, 1, 2), (3, 4, 5, 6, 7)))}, "teams"),
        ({"teams": ((tuple(range(8)),), ((0, 1, 2, 3), (3, 4, 5, 6)))}, "teams"),
        ({"division_intervals": ((3.0, math.inf), (0.0, 2.8))}, "division_intervals"),
        ({"division_intervals": ((2.8, 10.0), (0.0, 2.8))}, "division_intervals"),
        ({"damping": 1.0}, "damping"),
        ({"episode_length": 0}, "episode_length"),
        ({"initial_formation": 2}, "initial_formation"),
        ({"adversary_init_distance": (7.0, 5.0)}, "adversary_init_distance"),
    ],
)
def test_impossible_values_raise_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"FMAConfig\.{field}="):
        FMAConfig(**changes)


def test_unknown_keys_are_an_error() -> None:
    with pytest.raises(ConfigError, match="num_agnets"):
        FMAConfig.from_dict({"num_agnets": 8})


def test_yaml_round_trip(tmp_path) -> None:
    config = FMAConfig(episode_length=50, max_speeds=(0.4, 1.0), adversary_policy="chase_nearest")
    path = tmp_path / "fma.yaml"
    config.to_yaml(path)
    assert FMAConfig.from_yaml(path) == config
    assert ".inf" in path.read_text()  # the open interval's infinity survives YAML


def test_yaml_unknown_key_is_an_error(tmp_path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("episode_length: 10\nspeed: 3\n")
    with pytest.raises(ConfigError, match="speed"):
        FMAConfig.from_yaml(path)


def test_other_swarm_sizes_validate() -> None:
    c = FMAConfig(
        num_agents=12,
        formations=(12, 6, 3),
        teams=(
            (tuple(range(12)),),
            (tuple(range(6)), tuple(range(6, 12))),
            tuple(tuple(range(i, i + 3)) for i in range(0, 12, 3)),
        ),
        max_speeds=(0.5, 0.9, 1.2),
        template_radii=(1.2, 0.8, 0.5),
        division_intervals=((4.0, math.inf), (2.8, 4.0), (0.0, 2.8)),
        initial_formation=12,
    )
    assert c.max_teammates == 11


def test_env_exports_the_one_config_error() -> None:
    assert ConfigError is errors.ConfigError


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"num_agents": True}, "num_agents"),
        ({"episode_length": "200"}, "episode_length"),
        ({"formations": 8}, "formations"),
        ({"division_intervals": ((2.8,), (0.0, 2.8))}, "division_intervals"),
        ({"adversary_init_distance": (5.0, 6.0, 7.0)}, "adversary_init_distance"),
        ({"contacts": 1}, "contacts"),
    ],
)
def test_wrong_types_raise_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"FMAConfig\.{field}"):
        FMAConfig(**changes)


def test_lists_become_tuples_and_ints_floats() -> None:
    c = FMAConfig.from_dict(
        {
            "formations": [8, 4],
            "max_speeds": [1, 2],
            "teams": [[list(range(8))], [[0, 1, 2, 3], [4, 5, 6, 7]]],
            "division_intervals": [[2.8, math.inf], [0, 2.8]],
        }
    )
    assert c.formations == (8, 4) and c.max_speeds == (1.0, 2.0)
    assert all(isinstance(v, float) for v in c.max_speeds)
    assert c.teams == FMAConfig().teams and c.division_intervals == ((2.8, math.inf), (0.0, 2.8))
    assert hash(c) == hash(FMAConfig(max_speeds=(1.0, 2.0)))  # all tuples: hashable, equal


def test_replace_checks_again() -> None:
    assert FMAConfig().replace(episode_length=9).episode_length == 9
    with pytest.raises(ConfigError, match=r"FMAConfig\.episode_length="):
        FMAConfig().replace(episode_length=0)


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"num_envs": 0}, "num_envs"),
        ({"gamma": 0.0}, "gamma"),
        ({"credit": "shared"}, "credit"),
        ({"hidden_sizes": ()}, "hidden_sizes"),
        ({"num_envs": 3, "rollout_steps": 5, "num_minibatches": 4}, "num_minibatches"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_mappo_impossible_values_raise_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"MAPPOConfig\.{field}="):
        MAPPOConfig(**changes)


def test_mappo_round_trip(tmp_path) -> None:
    config = MAPPOConfig.from_dict({"hidden_sizes": [32, 16], "actor_lr": "3e-4"})
    assert config.hidden_sizes == (32, 16) and config.actor_lr == 3e-4
    path = tmp_path / "mappo.yaml"
    config.to_yaml(path)
    assert MAPPOConfig.from_yaml(path) == config


FLOATS = [name for name, hint in typing.get_type_hints(FMAConfig).items() if hint is float]
ONE_AGENT = {
    "num_agents": 1,
    "formations": (1,),
    "teams": (((0,),),),
    "max_speeds": (0.5,),
    "division_intervals": ((0.0, math.inf),),
    "template_radii": (0.0,),
    "initial_formation": 1,
}


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
@pytest.mark.parametrize("field", FLOATS)
def test_non_finite_numbers_are_refused_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=rf"FMAConfig\.{field}="):
        FMAConfig(**{field: value})


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"max_speeds": (0.5, math.inf)}, "max_speeds"),
        ({"template_radii": (1.0, math.nan)}, "template_radii"),
        ({"adversary_init_distance": (5.0, math.inf)}, "adversary_init_distance"),
    ],
)
def test_non_finite_entries_are_refused_naming_the_field(changes: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"FMAConfig\.{field}="):
        FMAConfig(**changes)


@pytest.mark.parametrize(
    ("changes", "named"),
    [
        ({"accel_gain": 1e21}, "accel_gain"),  # froze the agents: the speed clip overflowed
        ({"mass": 1e-20}, "mass"),  # the same per-step velocity change, 4e19 m/s
        ({"contacts": True, "contact_force": 1e13}, "contact_force"),
        ({"contacts": True, "contact_force": 1e11, "agent_radius": 10.0}, "contact_force"),
        ({"k_e": 1e13}, "k_e"),
        ({"phi_m": 1e39}, "phi_m"),  # beyond float32: the env's clamp overflowed
        ({"template_radii": (1.0, 1e20)}, "template_radii"),
        ({"episode_length": 10**12, "max_speeds": (1e3, 1e3)}, "episode_length"),
    ],
)
def test_magnitudes_that_overflow_float32_are_refused_naming_the_field(
    changes: dict, named: str
) -> None:
    with pytest.raises(ConfigError, match=rf"FMAConfig\.(.*\b)?{named}="):
        FMAConfig(**changes)


@pytest.mark.parametrize(
    "changes",
    [
        {"phi_m": 1e9},  # docs/benchmarks.md trains "without the cap" this way
        {"accel_gain": 1e4, "dt": 1e-3, "mass": 1e-3},  # 1e4 m/s per step: bang-bang, not broken
        {"contacts": True, "contact_force": 1e5, "agent_radius": 0.2},
        {"episode_length": 10**6, "dt": 1.0, "max_speeds": (10.0, 20.0)},
        {"comm_range": 1e6, "target_radius": 1e6, "evasion_radius": 0.0, "k_a": 0.0},
    ],
)
def test_large_but_sane_values_are_accepted(changes: dict) -> None:
    FMAConfig(**changes)


def test_a_single_agent_is_refused_naming_num_agents() -> None:
    with pytest.raises(ConfigError, match=r"FMAConfig\.num_agents=1: .*swarm of 2\.\.4096"):
        FMAConfig(**ONE_AGENT)


def test_formations_without_teammates_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"FMAConfig\.formations=\(1,\)"):
        FMAConfig(**{**ONE_AGENT, "num_agents": 2, "teams": (((0,), (1,)),)})


def test_the_smallest_task_builds_and_steps() -> None:
    config = FMAConfig(
        num_agents=2,
        formations=(2, 1),
        teams=(((0, 1),), ((0,), (1,))),
        initial_formation=2,
        template_radii=(0.5, 0.0),
    )
    env = FMAEnv(config, num_envs=2, seed=0)
    r = env.step(torch.ones(2, 2, 2), torch.tensor([[2, 2], [1, 1]]))
    assert r.obs.team.shape == (2, 2, config.team_obs_dim) and bool(r.reward.total.isfinite().all())


def test_the_largest_velocity_change_still_moves_the_agents() -> None:
    """At the bound (accel_gain dt / mass = MAX_MAGNITUDE) the speed clip stays finite: full
    thrust moves every agent at its max speed; 1e21 froze them (0/inf in the clip)."""
    config = FMAConfig(accel_gain=MAX_MAGNITUDE, dt=1.0, adversary_policy="stationary")
    env = FMAEnv(config, num_envs=2, seed=0)
    r = env.step(torch.ones(2, 8, 2))
    speed = r.final_state.v.norm(dim=-1)
    torch.testing.assert_close(speed, torch.full_like(speed, config.max_speeds[0]))


MAPPO_FLOATS = [name for name, hint in typing.get_type_hints(MAPPOConfig).items() if hint is float]


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
@pytest.mark.parametrize("field", MAPPO_FLOATS)
def test_mappo_non_finite_numbers_are_refused_naming_the_field(field: str, value: float) -> None:
    with pytest.raises(ConfigError, match=rf"MAPPOConfig\.{field}="):
        MAPPOConfig(**{field: value})


@pytest.mark.parametrize("value", [-60.0, 100.0])
def test_mappo_init_log_std_far_outside_float32_is_refused(value: float) -> None:
    with pytest.raises(ConfigError, match=r"MAPPOConfig\.init_log_std="):
        MAPPOConfig(init_log_std=value)


@pytest.mark.parametrize("seed", [-1, 2**32, 99999999999999999999])
def test_a_seed_out_of_range_is_refused_by_every_seeded_config(seed: int) -> None:
    from iamappo.stages.distill import DistillConfig
    from iamappo.stages.imitate import ImitateConfig

    for cls in (MAPPOConfig, DistillConfig, ImitateConfig):
        with pytest.raises(ConfigError, match=rf"{cls.__name__}\.seed"):
            cls(seed=seed)
    assert MAPPOConfig(seed=2**32 - 1).seed == 2**32 - 1


def test_an_absurd_swarm_size_is_refused_without_overflow() -> None:
    with pytest.raises(ConfigError, match=r"FMAConfig\.num_agents=10+: .*MAX_AGENTS"):
        FMAConfig(num_agents=10**30)
