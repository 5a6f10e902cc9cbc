"""Division rules on hand-built states: central, leader-follower, random, fixed, learned."""

import dataclasses
import math

import pytest
import torch

from iamappo.env import FMAConfig, FMAEnv
from iamappo.env.core import observe
from iamappo.env.geometry import regular_polygon
from iamappo.hierarchy import comm
from iamappo.hierarchy.rollout import heuristic_policy, rollout
from iamappo.hierarchy.rules import (
    DivisionPolicy,
    FunctionRule,
    HysteresisRule,
    LeaderFollowerRule,
    LearnedRule,
    LocalRule,
    aggregate_confidence,
    central_confidence,
    central_rule,
    division_feature_dim,
    division_features,
    fixed_rule,
    local_confidence,
    make_rule,
    pattern_from_confidence,
    random_rule,
)


def place(
    env: FMAEnv, p: torch.Tensor, p_e: torch.Tensor, pattern: torch.Tensor, t: int = 0
) -> None:
    """Put ``env`` in a hand-built state (zero velocities) and observe it."""
    b = p.shape[0]
    env.state = dataclasses.replace(
        env.state,
        p=p,
        v=torch.zeros_like(p),
        p_e=p_e,
        pattern=pattern,
        t=torch.full((b,), t, dtype=torch.long),
    )
    env.obs = observe(env.config, env.tables, env.state)


class FixedConfidence(DivisionPolicy):
    """pi_f stand-in that outputs a given confidence matrix ``[N, K]`` for every env."""

    def __init__(self, z: torch.Tensor) -> None:
        super().__init__(division_feature_dim(z.shape[0], z.shape[1]), z.shape[1], (4,))
        self.z = z

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.z.expand(*h.shape[:-1], self.z.shape[-1])


# agents 0-2 within 1 m of each other, 3 alone, 4-7 on a 1.5 m line far from both
CLUSTERS = torch.tensor(
    [
        [0.0, 0.0],
        [0.5, 0.0],
        [1.0, 0.0],
        [10.0, 0.0],
        [-5.0, 0.0],
        [-5.0, 0.5],
        [-5.0, 1.0],
        [-5.0, 1.5],
    ]
)
# votes (F8, F4); agent 3 ties
VOTES = torch.tensor(
    [
        [0.0, 1.0],
        [0.6, 0.4],
        [0.6, 0.4],
        [0.5, 0.5],
        [0.9, 0.1],
        [0.9, 0.1],
        [0.2, 0.8],
        [0.2, 0.8],
    ]
)


# ---- the central rule ----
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
    assert make_rule("ce")(env).tolist() == [[4, 4, 4, 4, 8, 8, 8, 8]]


def two_squares(env: FMAEnv, left: float, right: float) -> None:
    """Two F4 squares centred at (left, 0) and (right, 0), the pursuer at the origin."""
    square = regular_polygon(4, 0.7)
    p = torch.cat([square + torch.tensor([left, 0.0]), square + torch.tensor([right, 0.0])])
    place(env, p[None], torch.zeros(1, 2), torch.full((1, 8), 4))


def test_hysteresis_rule_judges_a_reunion_on_the_group_it_would_make() -> None:
    env = FMAEnv(num_envs=1)
    # groups 2 m and 3.5 m from the pursuer on opposite sides: the swarm's centre is 0.75 m
    # from it, so the far group's re-union would split again; the paper's rule takes it
    two_squares(env, 2.0, -3.5)
    assert central_rule(env).tolist() == [[4, 4, 4, 4, 8, 8, 8, 8]]
    assert HysteresisRule()(env).tolist() == [[4] * 8]
    # both groups clear, the swarm's centre 3.5 m away: re-unite unless the margin asks 3.8 m
    two_squares(env, 3.0, 4.0)
    assert central_rule(env).tolist() == [[8] * 8]
    assert HysteresisRule(margin=0.5)(env).tolist() == [[8] * 8]
    assert HysteresisRule(margin=1.0)(env).tolist() == [[4] * 8]


def test_hysteresis_rule_splits_as_the_paper_and_costs_what_it_costs() -> None:
    env = FMAEnv(num_envs=3)
    octagon = regular_polygon(8, 1.0)
    p_e = torch.tensor([[3.0, 0.0], [0.0, 2.8], [2.0, 0.0]])
    place(env, octagon.expand(3, 8, 2), p_e, torch.full((3, 8), 8))
    rule = HysteresisRule(margin=1.0)
    assert torch.equal(rule(env), central_rule(env))  # staying in F8 or splitting: the paper's
    assert torch.equal(rule.cost(env).up, central_rule.cost(env).up)
    assert torch.equal(rule.cost(env).down, central_rule.cost(env).down)
    for bad in (-0.1, True, "1"):
        with pytest.raises(ValueError, match="margin"):
            HysteresisRule(margin=bad)


def test_random_and_fixed_rules() -> None:
    env = FMAEnv(num_envs=64, seed=0)
    pattern = random_rule(env)
    assert set(pattern.unique().tolist()) == {4, 8}
    assert 0.4 < (pattern == 4).float().mean() < 0.6
    assert bool((fixed_rule(4)(env) == 4).all()) and bool((make_rule(8)(env) == 8).all())


def test_fixed_rule_of_an_unknown_formation_fails_naming_the_formations() -> None:
    env = FMAEnv(FMAConfig(), num_envs=1)
    with pytest.raises(ValueError, match=r"formations=\(8, 4\)"):
        fixed_rule(2)(env)


# ---- confidence communication, aggregation, argmax, reshape ----
def test_aggregation_sums_own_and_neighbours_confidence() -> None:
    z = torch.tensor([[[0.9, 0.1], [0.2, 0.7], [0.4, 0.5]]] * 2)  # [B=2, N=3, K=2]
    neighbours = torch.tensor(
        [
            [[False, True, False], [True, False, False], [False, False, False]],  # 0-1, 2 alone
            [[True, True, True], [True, True, True], [True, True, True]],  # all, diagonal set
        ]
    )
    phi = aggregate_confidence(z, neighbours)
    # env 0: phi_0 = phi_1 = z_0 + z_1, phi_2 = z_2; env 1: every phi_i = z_0 + z_1 + z_2 once
    want = torch.tensor(
        [[[1.1, 0.8], [1.1, 0.8], [0.4, 0.5]], [[1.5, 1.3], [1.5, 1.3], [1.5, 1.3]]]
    )
    torch.testing.assert_close(phi, want)


def test_argmax_picks_the_largest_confidence_and_the_first_on_a_tie() -> None:
    tables = FMAEnv(num_envs=1).tables  # formations (8, 4)
    phi = torch.tensor([[[0.2, 0.9], [0.9, 0.2], [0.5, 0.5]]])
    assert pattern_from_confidence(tables, phi).tolist() == [[4, 8, 8]]


def test_learned_rule_aggregates_over_real_neighbour_sets_and_reshapes() -> None:
    env = FMAEnv(num_envs=1)
    place(env, CLUSTERS[None], torch.tensor([[5.0, 5.0]]), torch.full((1, 8), 8))
    rule = LearnedRule(FixedConfidence(VOTES))
    # {0,1,2}: phi = (1.2, 1.8) -> F4 though 1 and 2 vote F8 alone; 3 alone ties -> F8;
    # {4..7}: phi = (2.2, 1.8) -> F8 though 6 and 7 vote F4 alone
    pattern = rule(env)
    assert pattern.tolist() == [[4, 4, 4, 8, 8, 8, 8, 8]]
    # observation reshape under c#: agent 0's teammates are 1, 2, 3; 3 is beyond delta_com
    team, mask = env.observe_team(pattern)
    assert mask[0, 0].tolist() == [True, True, False] + [False] * 4
    want = torch.cat([torch.tensor([0.0, 0.0, 0.0, 0.0, 5.0, 5.0]), torch.zeros(28)])
    want[6:10] = torch.tensor([0.5, 0.0, 0.0, 0.0])  # (p_1, v_1)
    want[10:14] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # (p_2, v_2); slot of 3 stays zero
    torch.testing.assert_close(team[0, 0], want)
    # agent 4 in F8: teammates 0, 1, 2, 3, 5, 6, 7; only 5, 6, 7 are in range
    assert mask[0, 4].tolist() == [False] * 4 + [True] * 3
    assert mask[0, 3].tolist() == [False] * 7  # agent 3 hears nobody


def test_division_features_are_o_i_its_mask_and_the_current_pattern() -> None:
    env = FMAEnv(num_envs=1)
    place(env, CLUSTERS[None], torch.tensor([[5.0, 5.0]]), torch.tensor([[8] * 4 + [4] * 4]))
    h = division_features(env, "o")
    assert h.shape == (1, 8, division_feature_dim(8, 2, "o")) == (1, 8, 43)
    torch.testing.assert_close(h[..., :34], env.obs.local)
    # agent 0 hears 1 and 2 (slots 0 and 1 of the 7 others)
    assert h[0, 0, 34:41].tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # one-hot of each agent's current pattern over C = (8, 4)
    assert h[0, :, 41:].tolist() == [[1.0, 0.0]] * 4 + [[0.0, 1.0]] * 4


def test_o_rule_features_apply_the_central_rule_to_what_each_agent_hears() -> None:
    env = FMAEnv(num_envs=1)
    # agents 0-3 hold F8 (group: all 8), 4-7 hold F4 (group {4, 5, 6, 7}); pursuer near 4-7
    p_e = torch.tensor([[-5.0, 2.5]])
    place(env, CLUSTERS[None], p_e, torch.tensor([[8] * 4 + [4] * 4]))
    h = division_features(env, "o+rule")
    assert h.shape == (1, 8, division_feature_dim(8, 2, "o+rule")) == (1, 8, 47)
    torch.testing.assert_close(h[..., :43], division_features(env, "o"))
    extra = h[0, :, 43:]  # (beta estimate, share of the group heard, instruction F8, F4)
    # agent 0 hears 1 and 2 of its 8: centre (0.5, 0), 6.04 m from the pursuer -> F8
    torch.testing.assert_close(extra[0], torch.tensor([math.sqrt(5.5**2 + 2.5**2), 3 / 8, 1, 0]))
    # agent 3 hears nobody: its own position (10, 0) stands for the centre
    torch.testing.assert_close(extra[3], torch.tensor([math.hypot(15.0, 2.5), 1 / 8, 1, 0]))
    # agents 4-7 hear their whole group: centre (-5, 0.75), 1.75 m away -> F4, as the rule says
    for i in range(4, 8):
        torch.testing.assert_close(extra[i], torch.tensor([1.75, 1.0, 0.0, 1.0]))
    torch.testing.assert_close(extra[4:, 2:], central_confidence(env.tables, env.state)[0, 4:])
    with pytest.raises(ValueError, match=r"features must be one of \('o', 'o\+rule'\)"):
        division_features(env, "beta")


def test_the_local_rule_is_the_central_rule_at_each_agents_estimate_then_aggregated() -> None:
    env = FMAEnv(num_envs=1)
    p_e = torch.tensor([[-5.0, 2.5]])
    place(env, CLUSTERS[None], p_e, torch.tensor([[8] * 4 + [4] * 4]))
    rule = make_rule("local")
    assert isinstance(rule, LocalRule)
    # its confidence is the "o+rule" features' instruction: agents 0-3 say F8, 4-7 say F4
    confidence = rule.confidence(env)
    torch.testing.assert_close(confidence, division_features(env, "o+rule")[..., 45:])
    assert confidence[0].argmax(-1).tolist() == [0] * 4 + [1] * 4
    # then the confidence communication of pi_f: sum over {i} and its neighbours, argmax
    phi = aggregate_confidence(confidence, env.obs.neighbours)
    assert torch.equal(rule(env), pattern_from_confidence(env.tables, phi))
    bits = rule.cost(env)
    assert float(bits.up[0]) == 0.0
    assert float(bits.down[0]) == float(env.obs.neighbours.sum()) * (3 + 1)
    # with every agent hearing its whole group it gives what the central rule gives
    place(env, CLUSTERS[None] * 0.1, p_e, torch.full((1, 8), 8))
    assert bool(env.obs.neighbours[0].sum(-1).eq(7).all())
    assert torch.equal(rule(env), central_rule(env))


def test_local_confidence_from_stored_features_is_the_local_rules() -> None:
    # mixed patterns, random moves: the rule recomputed from h_i alone, as imitate's report does
    env = FMAEnv(FMAConfig(adversary_init_distance=(1.0, 4.0)), num_envs=16, seed=5)
    rule, frames, expected = LocalRule(), {"o": [], "o+rule": []}, []
    for _ in range(12):
        pattern = torch.where(torch.rand(16, 8, generator=env.generator) < 0.5, 8, 4)
        env.step(heuristic_policy(env, pattern), pattern)
        expected.append(rule.confidence(env))
        for features, stored in frames.items():
            stored.append(division_features(env, features))
    expected = torch.stack(expected)  # [T, B, N, K]
    assert 0 < float(expected[..., 1].mean()) < 1  # both instructions occur
    for stored in frames.values():
        assert torch.equal(local_confidence(env.tables, torch.stack(stored)), expected)


def test_o_rule_features_leave_out_heard_agents_of_another_group() -> None:
    env = FMAEnv(num_envs=1)
    far = [[-10.0, 10.0], [-10.0, 0.0], [-10.0, -10.0]]
    # agent 4 (F4, group {4..7}) hears 3 (group {0..3}), 5 and 6; 7 is out of range
    p = torch.tensor([*far, [-0.5, 0.0], [0.0, 0.0], [0.5, 0.0], [0.0, 0.6], [10.0, 10.0]])
    place(env, p[None], torch.tensor([[2.0, 0.0]]), torch.full((1, 8), 4))
    assert env.obs.neighbours[0, 4].tolist() == [False] * 3 + [True, False, True, True, False]
    extra = division_features(env, "o+rule")[0, 4, 43:]
    # centre of {4, 5, 6}: (1/6, 0.2); agent 3 is heard but is not a teammate
    beta = math.hypot(2.0 - 1.0 / 6.0, 0.2)
    torch.testing.assert_close(extra, torch.tensor([beta, 3 / 4, 0.0, 1.0]))


def test_learned_rule_refuses_non_finite_or_misshapen_input() -> None:
    env = FMAEnv(num_envs=1)
    p = CLUSTERS.clone()
    p[2, 0] = math.nan
    place(env, p[None], torch.tensor([[5.0, 5.0]]), torch.full((1, 8), 8))
    with pytest.raises(ValueError, match=r"env\.obs\.local .*NaN or inf"):
        LearnedRule(FixedConfidence(VOTES))(env)
    four = FMAConfig(
        num_agents=4,
        formations=(4,),
        max_speeds=(0.5,),
        division_intervals=((0.0, math.inf),),
        template_radii=(0.7,),
        teams=(((0, 1, 2, 3),),),
        initial_formation=4,
    )
    small = FMAEnv(four, num_envs=1)
    with pytest.raises(ValueError, match=r"43 features but this env gives 22 \(N=4, K=1, feat"):
        LearnedRule(DivisionPolicy(43, 2, (8,), "o"))(small)
    with pytest.raises(ValueError, match=r"47 features but this env gives 43 .*features='o'"):
        LearnedRule(DivisionPolicy(47, 2, (8,), "o"))(env)


# ---- the leader-follower rule ----
def test_leader_follower_equals_central_when_the_leader_hears_everyone() -> None:
    # delta_com = 100 m: every follower is always in range of the leader; splits happen
    config = FMAConfig(comm_range=100.0, episode_length=60, adversary_init_distance=(2.0, 4.0))
    env = FMAEnv(config, num_envs=8, seed=3)
    leader = LeaderFollowerRule()
    seen = []

    def both(env: FMAEnv) -> torch.Tensor:
        pattern = central_rule(env)
        assert torch.equal(leader(env), pattern)
        seen.append(pattern)
        return pattern

    rollout(env, heuristic_policy, both, seed=3)
    patterns = torch.stack(seen)
    assert bool((patterns == 4).any()) and bool((patterns == 8).any())  # both were exercised


def test_leader_follower_equals_central_on_a_compact_swarm() -> None:
    env = FMAEnv(num_envs=2)
    octagon = regular_polygon(8, 0.5)  # everyone within 1 m of the leader
    p_e = torch.tensor([[2.0, 0.0], [3.5, 0.0]])
    place(env, octagon.expand(2, 8, 2), p_e, torch.full((2, 8), 8), t=5)
    assert LeaderFollowerRule()(env).tolist() == central_rule(env).tolist() == [[4] * 8, [8] * 8]


def test_leader_follower_uses_last_heard_positions_and_unreached_followers_keep_pattern() -> None:
    env = FMAEnv(num_envs=1)
    rule = LeaderFollowerRule()
    octagon = regular_polygon(8, 0.5)
    p_e = torch.tensor([[3.0, 0.0]])
    # t = 0: the leader learns every position; the swarm centre is 3 m from the pursuer -> F8
    place(env, octagon[None], p_e, torch.full((1, 8), 8), t=0)
    assert rule(env).tolist() == central_rule(env).tolist() == [[8] * 8]
    # t = 1: agents 4..7 jump to (4.0-4.2, 0-0.2), beyond 2 m of the leader at (0.5, 0)
    moved = octagon.clone()
    moved[4:] = torch.tensor([[4.0, 0.0], [4.0, 0.2], [4.2, 0.0], [4.2, 0.2]])
    place(env, moved[None], p_e, torch.full((1, 8), 8), t=1)
    assert env.obs.neighbours[0, 0].tolist() == [False] * 1 + [True] * 3 + [False] * 4
    # true centre: x = (sum of octagon x_0..3 + 16.4) / 8, 0.91 m from p_e -> central says F4
    true_centre = moved.mean(0)
    assert float(torch.linalg.vector_norm(true_centre - p_e[0])) == pytest.approx(0.910, abs=1e-3)
    assert central_rule(env).tolist() == [[4] * 8]
    # the leader still places 4..7 on the octagon: centre (0, 0), 3 m away -> F8 for 0..3;
    # 4..7 hear no instruction and keep F8
    assert rule(env).tolist() == [[8] * 8]
    # t = 2: agent 4 comes back within range of the leader and is heard again
    moved[4] = torch.tensor([1.5, 0.0])
    place(env, moved[None], p_e, torch.full((1, 8), 8), t=2)
    assert env.obs.neighbours[0, 0, 4]
    centre = torch.cat([moved[:5], octagon[5:]]).mean(0)  # 5..7 as last heard
    assert float(torch.linalg.vector_norm(centre - p_e[0])) < 2.8
    assert rule(env).tolist() == [[4] * 5 + [8] * 3]
    # a fresh episode (t = 0) refreshes every position, but 5..7 still hear no instruction
    moved[5:] = torch.tensor([[6.0, 0.0], [6.0, 0.2], [6.2, 0.0]])
    place(env, moved[None], p_e, torch.full((1, 8), 8), t=0)
    assert rule(env).tolist() == [[4] * 5 + [8] * 3]
    assert torch.equal(rule.known_p, moved[None])


# ---- bits per step ----
def test_bits_per_step_of_every_rule() -> None:
    env = FMAEnv(num_envs=2)
    p = torch.stack([CLUSTERS, regular_polygon(8, 0.5)])
    place(env, p, torch.tensor([[5.0, 5.0], [5.0, 5.0]]), torch.full((2, 8), 8))

    def bits(rule) -> tuple[list[float], list[float]]:
        cost = rule.cost(env)
        assert cost.up.dtype == cost.down.dtype == torch.float64
        return cost.up.tolist(), cost.down.tolist()

    # centralised: 8 positions of 64 bits + the adversary's 64 up, 8 one-bit instructions down
    assert bits(central_rule) == ([576.0] * 2, [8.0] * 2)
    assert bits(random_rule) == ([576.0] * 2, [8.0] * 2)  # the paper books RAN as CE
    # leader-follower: 7 positions up, 7 instructions down
    assert bits(LeaderFollowerRule()) == ([448.0] * 2, [7.0] * 2)
    small = comm.MessageSizes(position=32, instruction=2)
    assert bits(LeaderFollowerRule(sizes=small)) == ([224.0] * 2, [14.0] * 2)
    assert bits(fixed_rule(8)) == ([0.0] * 2, [0.0] * 2)
    # decentralised: env 0 has |xi| = 2, 2, 2, 0, 3, 3, 3, 3 (18 broadcasts); env 1 is a 1 m
    # octagon where everyone hears the 7 others (56); each broadcast is 3 + 1 bits
    assert env.obs.neighbours.sum(-1).tolist() == [[2, 2, 2, 0, 3, 3, 3, 3], [7] * 8]
    learned = LearnedRule(FixedConfidence(VOTES))
    assert bits(learned) == ([0.0] * 2, [72.0, 224.0])
    up, down = bits(FunctionRule(central_rule))
    assert all(math.isnan(x) for x in up + down)  # a bare callable does not say what it sent


def test_rollout_records_the_bits_of_each_decision() -> None:
    config = FMAConfig(episode_length=12)
    env = FMAEnv(config, num_envs=3)
    ce = rollout(env, heuristic_policy, central_rule, seed=1)
    assert ce.bits.shape == (12, 3, 2)
    assert ce.communication.up.tolist() == [12 * 576.0] * 3
    assert ce.communication.down.tolist() == [12 * 8.0] * 3
    torch.manual_seed(0)
    il = rollout(
        env,
        heuristic_policy,
        LearnedRule(DivisionPolicy(division_feature_dim(8, 2), 2, (8,))),
        seed=1,
    )
    # the decision of step t hears the neighbour sets left by step t - 1 (at t = 0: the reset's)
    env.reset(1)
    first = env.obs.neighbours.sum((-1, -2))
    counts = torch.cat([first[None], il.neighbour_count[:-1].sum(-1)])
    torch.testing.assert_close(il.bits[..., 1], 4.0 * counts.double())
    assert float(il.bits[..., 0].abs().sum()) == 0.0
    torch.testing.assert_close(il.communication.down, 4.0 * counts.double().sum(0))


# ---- by name ----
def test_make_rule_names() -> None:
    assert make_rule("ce") is make_rule("central") is central_rule
    assert make_rule("ran") is make_rule("Random") is random_rule
    lf = make_rule("lf")
    assert isinstance(lf, LeaderFollowerRule) and lf is not make_rule("leader")
    assert isinstance(make_rule(DivisionPolicy(division_feature_dim(8, 2), 2, (8,))), LearnedRule)
    assert isinstance(make_rule(lambda env: env.state.pattern), FunctionRule)
    assert make_rule(lf) is lf
    env = FMAEnv(num_envs=1)
    assert make_rule("4")(env).tolist() == [[4] * 8]
    with pytest.raises(
        ValueError, match="'ce', 'central', 'lf', 'leader', 'local', 'ran', 'random'"
    ):
        make_rule("centre")
