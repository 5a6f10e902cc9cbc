"""``core.step`` against an independent, loop-based reference of one FMA environment step.

The reference below is written from the task's specification, not from the batched code: it
walks over envs and agents with explicit ``for`` loops on Python floats (``math``), without any
vectorisation, and is compared with :func:`iamappo.env.core.step` on random states (spread out,
clustered, with agents disagreeing about the pattern, with contacts and with the
``chase_nearest`` adversary). A hand-computed state pins the formation and alternative rewards
and the event counts to numbers worked out on paper.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from iamappo.env import FMAConfig, core

B, N = 5, 8
TOL = {"atol": 1e-5, "rtol": 1e-5}

# ---------------------------------------------------------------------------------------------
# The loop reference
# ---------------------------------------------------------------------------------------------


def _norm(x: float, y: float) -> float:
    return math.sqrt(x * x + y * y)


def _softplus(x: float) -> float:
    """log(1 + exp(x)) without overflow."""
    return max(x, 0.0) + math.log1p(math.exp(-abs(x)))


def _team(config: FMAConfig, i: int, c: int) -> tuple[int, ...]:
    """The team (as listed in ``config.teams``) containing agent i in formation c."""
    k = config.formations.index(c)
    for group in config.teams[k]:
        if i in group:
            return group
    raise AssertionError(f"agent {i} has no team in formation {c}")


def _template(config: FMAConfig, c: int) -> list[tuple[float, float]]:
    """F_c: regular c-gon at the origin with the formation's circumradius."""
    r = config.template_radii[config.formations.index(c)]
    return [
        (r * math.cos(2 * math.pi * m / c), r * math.sin(2 * math.pi * m / c)) for m in range(c)
    ]


def _directed_hausdorff(a: list[tuple[float, float]], b: list[tuple[float, float]]) -> float:
    worst = 0.0
    for ax, ay in a:
        nearest = math.inf
        for bx, by in b:
            nearest = min(nearest, _norm(ax - bx, ay - by))
        worst = max(worst, nearest)
    return worst


def _hausdorff(a: list[tuple[float, float]], b: list[tuple[float, float]]) -> float:
    return max(_directed_hausdorff(a, b), _directed_hausdorff(b, a))


def _agent_physics(config, p, v, action, pattern):
    """Post-step (p, v) of one env's agents (lists of [x, y])."""
    new_p, new_v = [], []
    for i in range(len(p)):
        fx = config.accel_gain * min(max(action[i][0], -1.0), 1.0)
        fy = config.accel_gain * min(max(action[i][1], -1.0), 1.0)
        if config.contacts:
            for j in range(len(p)):
                if j == i:
                    continue
                dx, dy = p[i][0] - p[j][0], p[i][1] - p[j][1]
                dist = _norm(dx, dy)
                margin = config.contact_margin
                pen = margin * _softplus(-(dist - 2 * config.agent_radius) / margin)
                fx += config.contact_force * pen * dx / dist
                fy += config.contact_force * pen * dy / dist
        vx = v[i][0] * (1 - config.damping) + fx / config.mass * config.dt
        vy = v[i][1] * (1 - config.damping) + fy / config.mass * config.dt
        vmax = config.max_speeds[config.formations.index(pattern[i])]
        speed = _norm(vx, vy)
        if speed > vmax:
            vx, vy = vx * vmax / speed, vy * vmax / speed
        new_v.append([vx, vy])
        new_p.append([p[i][0] + vx * config.dt, p[i][1] + vy * config.dt])
    return new_p, new_v


def _adversary(config, p, p_e):
    """Post-step (p_e, v_e) of one env, chasing the PRE-step agent positions ``p``."""
    if config.adversary_policy == "chase_center":
        tx = sum(q[0] for q in p) / len(p)
        ty = sum(q[1] for q in p) / len(p)
    elif config.adversary_policy == "chase_nearest":
        best, best_d = 0, math.inf
        for j, q in enumerate(p):
            d = _norm(q[0] - p_e[0], q[1] - p_e[1])
            if d < best_d:  # strict: ties keep the lowest index
                best, best_d = j, d
        tx, ty = p[best]
    else:
        raise AssertionError(config.adversary_policy)
    dx, dy = tx - p_e[0], ty - p_e[1]
    dist = _norm(dx, dy)
    move = min(config.adversary_speed * config.dt, dist)
    sx, sy = (dx / dist * move, dy / dist * move) if dist > 0 else (0.0, 0.0)
    return [p_e[0] + sx, p_e[1] + sy], [sx / config.dt, sy / config.dt]


def _observe(config, p, v, p_e, v_e, pattern):
    """One env's observation fields as nested lists."""
    n, slots = len(p), max(config.formations) - 1
    nb = [[j != i and _norm(p[i][0] - p[j][0], p[i][1] - p[j][1]) < config.comm_range
           for j in range(n)] for i in range(n)]  # fmt: skip
    own, local, local_mask, team, team_mask, team_lost = [], [], [], [], [], []
    for i in range(n):
        o = [p[i][0], p[i][1], v[i][0], v[i][1], p_e[0], p_e[1]]
        own.append(o)
        row, mask = list(o), []
        for j in range(n):
            if j == i:
                continue
            row += [p[j][0], p[j][1], v[j][0], v[j][1]] if nb[i][j] else [0.0] * 4
            mask.append(nb[i][j])
        local.append(row)
        local_mask.append(mask)
        row, in_range, lost = list(o), [], []
        for j in _team(config, i, pattern[i]):
            if j == i:
                continue
            row += [p[j][0], p[j][1], v[j][0], v[j][1]] if nb[i][j] else [0.0] * 4
            in_range.append(nb[i][j])
            lost.append(not nb[i][j])
        pad = slots - len(in_range)
        team.append(row + [0.0] * (4 * pad))
        team_mask.append(in_range + [False] * pad)
        team_lost.append(lost + [False] * pad)
    state = []
    for i in range(n):
        state += [p[i][0], p[i][1], v[i][0], v[i][1]]
    state += [p_e[0], p_e[1], v_e[0], v_e[1]]
    return {
        "own": own,
        "local": local,
        "local_mask": local_mask,
        "team": team,
        "team_mask": team_mask,
        "team_lost": team_lost,
        "state": state,
        "neighbours": nb,
    }


def _group_error(config, p, members) -> tuple[tuple[float, float], float]:
    """(centre, Hausdorff error to F_c of the members' offsets from it) of group ``members``."""
    cx = sum(p[j][0] for j in members) / len(members)
    cy = sum(p[j][1] for j in members) / len(members)
    shape = [(p[j][0] - cx, p[j][1] - cy) for j in members]
    return (cx, cy), _hausdorff(shape, _template(config, len(members)))


def _group_penalty(config, p, members) -> tuple[tuple[float, float], float]:
    """(centre, R_f) of the group ``members``: -k_f (Hausdorff error to F_c - phi_f)+."""
    centre, err = _group_error(config, p, members)
    return centre, -config.k_f * max(err - config.phi_f, 0.0)


def _rewards(config, p, p_e, pattern, near=None):
    """One env's (R_f, R_a, R_e, R_at), (collisions, out_of_area) and per-agent shares.

    ``near``: per agent, whether it came within delta_safe at any substep (None: at the end).

    Shares: a group's R_f split evenly among the agents that chose it, R_at evenly among all.
    """
    groups, chosen = [], []
    for i in range(len(p)):
        g = frozenset(_team(config, i, pattern[i]))
        chosen.append(g)
        if g not in groups:
            groups.append(g)
    centres, group_f = [], {}
    r_f = 0.0
    for g in groups:
        centre, group_f[g] = _group_penalty(config, p, sorted(g))
        centres.append(centre)
        r_f += group_f[g]
    r_at = 0.0
    for a in range(len(centres)):
        for b in range(len(centres)):
            if a != b:
                r_at -= _norm(centres[a][0] - centres[b][0], centres[a][1] - centres[b][1])
    r_a, out, hits, shares = 0.0, 0, 0, []
    for i, q in enumerate(p):
        share_f = group_f[chosen[i]] / chosen.count(chosen[i])
        share_a = share_e = 0.0
        r = _norm(q[0], q[1])
        if r > config.target_radius:
            out += 1
            share_a = -min(config.k_a * math.exp(config.alpha * r), config.phi_m)
            r_a += share_a
        within = _norm(q[0] - p_e[0], q[1] - p_e[1]) < config.evasion_radius
        if within if near is None else near[i]:
            hits += 1
            share_e = -config.k_e
        shares.append([share_f, share_a, share_e, r_at / len(p)])
    r_e = -config.k_e * hits
    return (r_f, r_a, r_e, r_at), (hits, out), shares


def _finer(config, p, pattern) -> list[float]:
    """Per agent: its 1/c share of the R_f of its group in every formation c smaller than the
    one it holds (the split-readiness term ``rewards.finer``)."""
    shares = []
    for i in range(len(p)):
        share = 0.0
        for c in config.formations:
            if c < pattern[i]:
                share += _group_penalty(config, p, sorted(_team(config, i, c)))[1] / c
        shares.append(share)
    return shares


def _shape(config, p, pattern) -> list[float]:
    """Per agent: -k_f times its group's Hausdorff error to F_c, with no tolerance, split
    evenly among the agents that chose the group (the shaping term ``rewards.shape``)."""
    chosen = [frozenset(_team(config, i, pattern[i])) for i in range(len(p))]
    shares = []
    for g in chosen:
        shares.append(-config.k_f * _group_error(config, p, sorted(g))[1] / chosen.count(g))
    return shares


def _slot(config, p, pattern) -> list[float]:
    """Per agent: -k_f times its distance from its own vertex, the vertex of its rank in its
    team of F_c placed at the centre of the group it chose (the shaping term ``rewards.slot``)."""
    shares = []
    for i in range(len(p)):
        team = _team(config, i, pattern[i])
        cx = sum(p[j][0] for j in team) / len(team)
        cy = sum(p[j][1] for j in team) / len(team)
        vx, vy = _template(config, len(team))[team.index(i)]
        shares.append(-config.k_f * _norm(p[i][0] - cx - vx, p[i][1] - cy - vy))
    return shares


def reference_step(config: FMAConfig, state: core.FMAState, action, pattern) -> dict:
    """The spec's step, env by env; every entry is a nested list with the env axis first."""
    s = {f.name: getattr(state, f.name).tolist() for f in dataclasses.fields(state)}
    action, pattern = action.tolist(), pattern.tolist()
    out: dict[str, list] = {}

    def put(key, value):
        out.setdefault(key, []).append(value)

    for b in range(len(pattern)):
        p, v, p_e = s["p"][b], s["v"][b], s["p_e"][b]
        near = [False] * len(p)  # agent within delta_safe of the pursuer after any substep
        for _ in range(config.substeps):  # the action held, the pursuer chasing each substep
            p, v, (p_e, v_e) = (
                *_agent_physics(config, p, v, action[b], pattern[b]),
                _adversary(config, p, p_e),
            )
            near = [
                hit or _norm(q[0] - p_e[0], q[1] - p_e[1]) < config.evasion_radius
                for hit, q in zip(near, p, strict=True)
            ]
        obs = _observe(config, p, v, p_e, v_e, pattern[b])
        terms, (hits, out_of_area), shares = _rewards(config, p, p_e, pattern[b], near)
        total = terms[0] + terms[1] + terms[2]
        lost = sum(sum(row) for row in obs["team_lost"])
        switches = sum(int(c != c0) for c, c0 in zip(pattern[b], s["pattern"][b], strict=True))
        events = (hits, lost, out_of_area, switches)
        degree = sum(sum(row) for row in obs["neighbours"])
        for key, value in obs.items():
            put("obs." + key, value)
        for key, value in (("p", p), ("v", v), ("p_e", p_e), ("v_e", v_e)):
            put("state." + key, value)
        put("state.pattern", pattern[b])
        put("state.t", s["t"][b] + 1)
        put("state.episode_return", s["episode_return"][b] + total)
        put(
            "state.episode_terms",
            [x + d for x, d in zip(s["episode_terms"][b], terms, strict=True)],
        )
        put(
            "state.episode_events",
            [x + d for x, d in zip(s["episode_events"][b], events, strict=True)],
        )
        put("state.episode_neighbours", s["episode_neighbours"][b] + degree)
        for key, value in zip(("formation", "area", "evasion", "alternative"), terms, strict=True):
            put("rewards." + key, value)
        put("rewards.total", total)
        put("rewards.agent", shares)
        put("rewards.finer", _finer(config, p, pattern[b]))
        put("rewards.shape", _shape(config, p, pattern[b]))
        put("rewards.slot", _slot(config, p, pattern[b]))
        put("rewards.radius", [math.hypot(x, y) for x, y in p])
        for key, value in zip(
            ("collisions", "disconnections", "out_of_area", "switches"), events, strict=True
        ):
            put("events." + key, value)
    return out


# ---------------------------------------------------------------------------------------------
# Comparison and random states
# ---------------------------------------------------------------------------------------------


def batched_step(config: FMAConfig, state, action, pattern) -> dict:
    """``core.step``'s outputs flattened to the same keys as :func:`reference_step`."""
    new_state, obs, rewards, events = core.step(config, core.Tables(config), state, action, pattern)
    out = {}
    for prefix, item in (
        ("state", new_state),
        ("obs", obs),
        ("rewards", rewards),
        ("events", events),
    ):
        for f in dataclasses.fields(item):
            out[f"{prefix}.{f.name}"] = getattr(item, f.name)
    return out


def assert_matches(config: FMAConfig, state, action, pattern) -> dict:
    expected = reference_step(config, state, action, pattern)
    actual = batched_step(config, state, action, pattern)
    assert sorted(actual) == sorted(expected)
    for key, want in expected.items():
        got = actual[key]
        if isinstance(want[0], list) and want[0] and isinstance(_leaf(want), bool):
            assert got.dtype == torch.bool, key
            assert got.tolist() == want, key
        else:
            want_t = torch.tensor(want, dtype=torch.float64)
            assert tuple(got.shape) == tuple(want_t.shape), key
            torch.testing.assert_close(
                got.double(), want_t, **TOL, msg=lambda m, k=key: f"{k}: {m}"
            )
    return expected


def _leaf(x):
    while isinstance(x, list):
        x = x[0]
    return x


def random_state(seed: int, contacts: bool = False):
    """B envs of different kinds, plus an action (partly outside [-1, 1]) and a new pattern.

    env 0: agents spread over [-9, 9]^2 (some out of the target area, agent 0 far enough out
        for its penalty to hit the cap phi_m), mixed patterns;
    env 1: all agents within a 3 m box around the adversary (collisions, dense neighbours);
    env 2: a cluster straddling the target boundary, the adversary close by;
    env 3: two loose clusters of four, all holding 4 (disconnections across clusters);
    env 4: a 4 m cluster, every agent choosing its pattern at random (overlapping groups), the
        adversary within 0.05 m of the swarm centre (``chase_center`` must not overshoot).
    With ``contacts`` envs 1-4 are packed within a 0.16 m box so that pairs overlap.
    """
    g = torch.Generator().manual_seed(seed)

    def u(lo, hi, *shape):
        return lo + (hi - lo) * torch.rand(*shape, generator=g, dtype=torch.float64)

    def directions(*shape):
        angle = u(0.0, 2 * math.pi, *shape)
        return torch.stack([angle.cos(), angle.sin()], dim=-1)

    centres = torch.tensor([[0.0, 0.0], [1.0, -2.0], [7.6, 1.5], [-3.0, 2.0], [0.5, 0.5]])
    spread = torch.tensor([9.0, 1.5, 1.5, 1.4, 2.0])
    if contacts:
        spread[1:] = 0.08
    p = centres[:, None] + spread[:, None, None] * u(-1.0, 1.0, B, N, 2)
    p[3, 4:] += torch.tensor([2.6, 0.3])  # env 3: second cluster a bit apart
    p[0, 0] = directions(1)[0] * u(11.7, 14.0, 1)  # beyond 2 ln(phi_m / k_a) / alpha = 11.6: capped
    p_e = u(-9.0, 9.0, B, 2)
    p_e[1:3] = centres[1:3] + u(-1.0, 1.0, 2, 2)
    p_e[4] = p[4].mean(0) + u(-0.03, 0.03, 2)  # closer to the swarm centre than one move
    v = directions(B, N) * u(0.0, 1.5, B, N, 1)
    v_e = directions(B) * u(0.0, 0.6, B, 1)
    choice = torch.tensor([8, 4])
    prev = choice[(u(0.0, 1.0, B, N) < 0.5).long()]
    pattern = choice[(u(0.0, 1.0, B, N) < 0.5).long()]
    pattern[1] = torch.tensor([8, 4, 4, 4, 4, 4, 4, 4])  # agent 0 disagrees with the rest
    pattern[2] = 8
    pattern[3] = 4
    state = core.FMAState(
        p=p.float(),
        v=v.float(),
        p_e=p_e.float(),
        v_e=v_e.float(),
        pattern=prev,
        t=torch.randint(0, 150, (B,), generator=g),
        episode_return=u(-300.0, 0.0, B).float(),
        episode_terms=u(-100.0, 0.0, B, 4).float(),
        episode_events=torch.randint(0, 50, (B, 4), generator=g).float(),
        episode_neighbours=torch.randint(0, 500, (B,), generator=g).float(),
    )
    action = u(-2.5, 2.5, B, N, 2).float()
    return state, action, pattern


CONFIGS = {
    "default": FMAConfig(),
    "mpe-0.1s": FMAConfig.task("mpe-0.1s"),
    "contacts": FMAConfig.task("mpe-0.1s", contacts=True),
    "chase_nearest": FMAConfig(adversary_policy="chase_nearest"),
    "contacts_chase_nearest": FMAConfig.task(
        "mpe-0.1s", contacts=True, adversary_policy="chase_nearest"
    ),
}


# ---------------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CONFIGS))
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_step_matches_loop_reference(name: str, seed: int) -> None:
    config = CONFIGS[name]
    state, action, pattern = random_state(seed, contacts=config.contacts)
    expected = assert_matches(config, state, action, pattern)
    # The random states must actually exercise the branches being compared.
    assert sum(expected["events.out_of_area"]) > 0
    assert sum(expected["events.collisions"]) > 0
    assert sum(expected["events.disconnections"]) > 0
    assert sum(expected["events.switches"]) > 0
    assert any(r < 0 for r in expected["rewards.formation"])
    assert any(r < 0 for r in expected["rewards.alternative"])
    assert expected["rewards.area"][0] <= -config.phi_m
    if config.adversary_policy == "chase_center" and config.substeps == 1:  # lands on the centre
        # instead of passing it
        assert expected["state.p_e"][4] == pytest.approx(state.p[4].double().mean(0).tolist())


def test_reference_sees_contacts() -> None:
    """Sanity check of the test itself: contacts change the overlapping envs' velocities."""
    state, action, pattern = random_state(0, contacts=True)
    with_contacts = reference_step(CONFIGS["contacts"], state, action, pattern)
    without = reference_step(CONFIGS["mpe-0.1s"], state, action, pattern)
    for b in range(1, B):
        assert with_contacts["state.v"][b] != without["state.v"][b]


def test_chase_nearest_tie_takes_lowest_index() -> None:
    config = FMAConfig.task("mpe-0.1s", adversary_policy="chase_nearest")  # one substep
    state, action, pattern = random_state(7)
    p = state.p.clone()
    p[0] = 50.0  # every agent far away ...
    p[0, 5] = torch.tensor([-0.3, 0.4])  # ... except agents 5 and 2, both exactly 0.5 m from p_e
    p[0, 2] = torch.tensor([0.4, -0.3])
    state.p = p
    state.p_e[0] = 0.0
    expected = assert_matches(config, state, action, pattern)
    step = config.adversary_speed * config.dt
    assert expected["state.p_e"][0] == pytest.approx([0.4 / 0.5 * step, -0.3 / 0.5 * step])


def test_thresholds_are_strict() -> None:
    """Agents exactly comm_range apart are not neighbours; |p| = r_T exactly is not outside."""
    config = CONFIGS["default"]
    state, action, pattern = random_state(5)
    state.p[0] = torch.tensor([[x, 0.0] for x in (-6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0)])
    state.v[0] = 0.0
    action[0] = 0.0
    expected = assert_matches(config, state, action, pattern)
    assert sum(map(sum, expected["obs.neighbours"][0])) == 0
    assert expected["events.out_of_area"][0] == 0
    assert expected["events.disconnections"][0] == sum(c - 1 for c in pattern[0].tolist())


def _polygon(c: int, radius: float, cx: float, cy: float) -> list[list[float]]:
    return [
        [cx + radius * math.cos(2 * math.pi * m / c), cy + radius * math.sin(2 * math.pi * m / c)]
        for m in range(c)
    ]


def test_hand_computed_step() -> None:
    """Three envs at rest (v = 0, action = 0, so agents do not move) with known rewards.

    env 0: octagon of radius 0.95 centred at (8, 0), all pattern 8 (and 8 before).
        d_HD to the radius-1 template = 0.05 < phi_f, so R_f = 0; one group, R_at = 0.
        Chords 2*0.95*sin(k*pi/8) = 0.73, 1.34, 1.76, 1.90 < 2: all 8*7 = 56 neighbours,
        no disconnections. |p_m| for m = 0, 1, 2, 6, 7 is 8.95, 8.698, 8.056, 8.056, 8.698
        > 8 (m = 3, 4, 5: 7.36, 7.05, 7.36): 5 out of area, R_a = -0.3 * (e^4.475 + 2 e^4.349
        + 2 e^4.028). The adversary at (-20, 0) collides with no one.
    env 1: squares of circumradius 0.7 (vertices at 0, 90, 180, 270 deg) centred at (-1.5, 0)
        (agents 0-3) and (1.5, 0) (agents 4-7), all pattern 4 (8 before: 8 switches).
        Each square is its template: R_f = 0. Two groups 3 m apart: R_at = -(3 + 3) = -6.
        Neighbours: 3 per agent inside each square (side 0.99, diagonal 1.4) plus the pair
        (0, 6) at (-0.8, 0) and (0.8, 0), 1.6 m apart: 24 + 2 = 26; no teammate is lost.
        The adversary starts at (-1.5, 0) and moves 0.06 m towards the swarm centre (0, 0):
        p_e = (-1.44, 0), v_e = (0.6, 0). Agents 0-3 are at most 0.76 m from it, agents 4-7
        at least 2.24 m: 4 collisions, R_e = -80, R = -80.
    env 2: the same two squares, agent 0 holds 8, agents 1-7 hold 4 (4 before: 1 switch).
        Groups: all 8, {0..3}, {4..7}: all three exist. The squares cost nothing; the
        all-8 group is centred at (0, 0): the points farthest from the unit octagon are
        (+-2.2, 0), 1.2 m from (+-1, 0), and the octagon vertices (0, +-1) are sqrt(0.8^2 + 1)
        = sqrt(1.64) = 1.2806 m from (+-0.8, 0), so d_HD = sqrt(1.64) and
        R_f = -(sqrt(1.64) - 0.75) = -0.5306. Centres (0, 0), (-1.5, 0), (1.5, 0): unordered
        distances 1.5 + 1.5 + 3 = 6, R_at = -12. Agent 0's team slots hold agents 1..7, of
        which 4, 5, 7 are beyond 2 m of (-0.8, 0): 3 disconnections. Adversary at (0, 20):
        no collisions, nothing out of area.
    Per-agent shares: env 2's all-8 group is chosen by agent 0 alone, so agent 0 carries its
    whole R_f; R_at is split evenly (-1.5 each); each colliding agent carries -20 of R_e.
    (Task mpe-0.1s: one substep, delta_safe 1.2 m, F8 of radius 1 m.)
    """
    config = FMAConfig.task("mpe-0.1s")
    octagon = _polygon(8, 0.95, 8.0, 0.0)
    squares = _polygon(4, 0.7, -1.5, 0.0) + _polygon(4, 0.7, 1.5, 0.0)
    state = core.FMAState(
        p=torch.tensor([octagon, squares, squares]),
        v=torch.zeros(3, N, 2),
        p_e=torch.tensor([[-20.0, 0.0], [-1.5, 0.0], [0.0, 20.0]]),
        v_e=torch.zeros(3, 2),
        pattern=torch.tensor([[8] * 8, [8] * 8, [4] * 8]),
        t=torch.zeros(3, dtype=torch.long),
        episode_return=torch.zeros(3),
        episode_terms=torch.zeros(3, 4),
        episode_events=torch.zeros(3, 4),
        episode_neighbours=torch.zeros(3),
    )
    pattern = torch.tensor([[8] * 8, [4] * 8, [8] + [4] * 7])
    action = torch.zeros(3, N, 2)
    new_state, obs, rewards, events = core.step(config, core.Tables(config), state, action, pattern)
    r_a0 = -0.3 * sum(math.exp(0.5 * math.hypot(x, y)) for x, y in octagon if math.hypot(x, y) > 8)
    assert r_a0 == pytest.approx(
        -0.3 * (math.exp(4.475) + 2 * math.exp(4.3489) + 2 * math.exp(4.0281)), abs=0.05
    )

    def check(value: torch.Tensor, want: list[float]) -> None:
        torch.testing.assert_close(value.double(), torch.tensor(want, dtype=torch.float64), **TOL)

    check(new_state.p, state.p.double().tolist())
    check(new_state.v, [[[0.0, 0.0]] * N] * 3)
    check(new_state.p_e[1], [-1.44, 0.0])
    check(new_state.v_e[1], [0.6, 0.0])
    check(rewards.formation, [0.0, 0.0, -(math.sqrt(1.64) - 0.75)])
    check(rewards.alternative, [0.0, -6.0, -12.0])
    check(rewards.area, [r_a0, 0.0, 0.0])
    check(rewards.evasion, [0.0, -80.0, 0.0])
    check(rewards.total, [r_a0, -80.0, -(math.sqrt(1.64) - 0.75)])
    check(events.collisions, [0, 4, 0])
    check(events.disconnections, [0, 0, 3])
    check(events.out_of_area, [5, 0, 0])
    check(events.switches, [0, 8, 1])
    check(obs.neighbours.sum((-1, -2)), [56, 26, 26])
    share = rewards.agent
    check(share[2, :, 0], [-(math.sqrt(1.64) - 0.75)] + [0.0] * 7)
    check(share[:, :, 3], [[0.0] * 8, [-0.75] * 8, [-1.5] * 8])
    check(share[1, :, 2], [-20.0] * 4 + [0.0] * 4)
    outside = [math.hypot(x, y) > 8 for x, y in octagon]
    check(
        share[0, :, 1],
        [
            -0.3 * math.exp(0.5 * math.hypot(x, y)) * o
            for (x, y), o in zip(octagon, outside, strict=True)
        ],
    )
    for k, total in enumerate(
        (rewards.formation, rewards.area, rewards.evasion, rewards.alternative)
    ):
        check(share[..., k].sum(-1), total.double().tolist())
    assert obs.team_lost[2, 0].tolist() == [False, False, False, True, True, False, True]
    assert obs.team_mask[2, 0].tolist() == [True, True, True, False, False, True, False]
    assert not obs.team_mask[2, 1:, 3:].any()  # pattern-4 agents: only 3 real slots
    check(new_state.episode_terms[2], [-(math.sqrt(1.64) - 0.75), 0.0, 0.0, -12.0])
    check(new_state.episode_events[1], [4, 0, 0, 8])
    check(new_state.t, [1, 1, 1])
    # The loop reference agrees with the hand arithmetic too.
    assert_matches(config, state, action, pattern)
