"""FMAConfig: paper defaults, validation naming the field, YAML round trip."""

import math

import pytest

from iamappo.env import ConfigError, FMAConfig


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
