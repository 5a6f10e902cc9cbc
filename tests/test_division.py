"""Division rules on hand-built states."""

import dataclasses

import torch

from iamappo.division import central_confidence, fixed_rule, make_rule, random_rule
from iamappo.env import FMAConfig, FMAEnv
from iamappo.geometry import regular_polygon


def place(env: FMAEnv, p: torch.Tensor, p_e: torch.Tensor, pattern: torch.Tensor) -> None:
    env.state = dataclasses.replace(env.state, p=p, p_e=p_e, pattern=pattern)


def test_central_rule_on_a_united_swarm() -> None:
    env = FMAEnv(num_envs=3)
    octagon = regular_polygon(8, 1.0)
    # beta = distance from the swarm centre (origin) to the adversary: 3.0, 2.8 (edge), 2.0
    p_e = torch.tensor([[3.0, 0.0], [0.0, 2.8], [2.0, 0.0]])
    place(env, octagon.expand(3, 8, 2), p_e, torch.full((3, 8), 8))
    z = central_confidence(env.tables, env.state)
    assert torch.equal(z[0], torch.tensor([[1.0, 0.0]]).expand(8, 2))  # [2.8, inf) -> F8
    assert torch.equal(z[1], torch.tensor([[1.0, 0.0]]).expand(8, 2))  # 2.8 is in [2.8, inf)
    assert torch.equal(z[2], torch.tensor([[0.0, 1.0]]).expand(8, 2))  # [0, 2.8) -> F4
    assert make_rule("central")(env).tolist() == [[8] * 8, [8] * 8, [4] * 8]


def test_central_rule_uses_each_agents_current_group_centre() -> None:
    env = FMAEnv(num_envs=1)
    square = regular_polygon(4, 0.7)
    # group {0..3} centred 2 m from the adversary, group {4..7} 3.5 m from it
    p = torch.cat([square + torch.tensor([2.0, 0.0]), square + torch.tensor([-3.5, 0.0])])
    place(env, p[None], torch.zeros(1, 2), torch.full((1, 8), 4))
    assert make_rule("central")(env).tolist() == [[4, 4, 4, 4, 8, 8, 8, 8]]


def test_random_and_fixed_rules() -> None:
    env = FMAEnv(num_envs=64, seed=0)
    pattern = random_rule(env)
    assert set(pattern.unique().tolist()) == {4, 8}
    assert 0.4 < (pattern == 4).float().mean() < 0.6
    assert bool((fixed_rule(4)(env) == 4).all()) and bool((make_rule(8)(env) == 8).all())


def test_fixed_rule_of_an_unknown_formation_fails_naming_the_formations() -> None:
    env = FMAEnv(FMAConfig(), num_envs=1)
    try:
        fixed_rule(2)(env)
    except ValueError as err:
        assert "formations=(8, 4)" in str(err)
    else:
        raise AssertionError("expected a ValueError")
