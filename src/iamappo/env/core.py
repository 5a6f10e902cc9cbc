"""The FMA task as pure batched tensor functions: ``state, action, pattern -> state, outputs``.

Every function works on B parallel episodes at once; agents are a tensor axis, never a loop.
Shapes: B envs, N agents, K formations, G groups over all formations (sum of N/c), S = max(C)-1
teammate slots.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TypeVar

import torch

from iamappo.env.adversary import ADVERSARY_POLICIES
from iamappo.env.config import FMAConfig
from iamappo.env.geometry import (
    hausdorff,
    norm,
    pairwise_distance,
    regular_polygon,
    square_distance,
)

T = TypeVar("T")

PAPER_TERMS = ("R_f", "R_a", "R_e")
"""The terms of the paper's reward R(t) = R_f + R_a + R_e (eq. total rewards)."""
TERMS = (*PAPER_TERMS, "R_at")
"""Reward terms by name: the order of ``RewardTerms.agent``'s last axis, of
``RewardTerms.stacked()`` and of ``FMAState.episode_terms``. R_at (eq. vf) is kept apart from
R(t) for alternative training."""
_TERM_FIELDS = ("formation", "area", "evasion", "alternative")
"""The :class:`RewardTerms` field that holds each of :data:`TERMS`, in order."""
EVENTS = ("collisions", "disconnections", "out_of_area", "switches")
"""Event counts by name: the fields of :class:`Events`, the order of ``Events.stacked()`` and of
``FMAState.episode_events``."""

# ---- observation layout: o_i^- = [p_i, v_i, p_e] leads o_i and h'_i, then 4-float slots ----
OWN_P = slice(0, 2)
"""p_i (m) in o_i^-, o_i and h'_i; also (p_j) within a neighbour or teammate slot."""
OWN_V = slice(2, 4)
"""v_i (m/s) in o_i^-, o_i and h'_i; also (v_j) within a slot."""
OWN_PV = slice(0, 4)
"""(p_i, v_i); also a whole slot (p_j, v_j)."""
OWN_PE = slice(4, 6)
"""p_e (m), the sensed adversary position, in o_i^-, o_i and h'_i."""
OWN_DIM = 6
"""Width of o_i^-; the other agents' slots of o_i and h'_i start here."""
SLOT_DIM = 4
"""Width of one other agent's slot (p_j, v_j) in o_i and h'_i."""


def _term_index(name: str) -> int:
    """Position of reward term ``name`` in :data:`TERMS`; ValueError naming the valid ones."""
    if name not in TERMS:
        raise ValueError(f"reward term {name!r}: expected one of {TERMS}")
    return TERMS.index(name)


def _map(fn, *items: T) -> T:
    """Apply ``fn`` field-wise across dataclasses of tensors of one type."""
    first = items[0]
    return type(first)(
        **{f.name: fn(*(getattr(x, f.name) for x in items)) for f in dataclasses.fields(first)}
    )


def _where(mask: torch.Tensor, a: T, b: T) -> T:
    """Field-wise ``where(mask, a, b)`` with ``mask [B]`` broadcast over trailing dims."""

    def pick(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        return torch.where(mask.view(-1, *([1] * (x.dim() - 1))), x, y)

    return _map(pick, a, b)


@dataclasses.dataclass
class FMAState:
    """Everything that evolves in B parallel episodes."""

    p: torch.Tensor  # [B, N, 2] agent positions (m)
    v: torch.Tensor  # [B, N, 2] agent velocities (m/s)
    p_e: torch.Tensor  # [B, 2] adversary position (m)
    v_e: torch.Tensor  # [B, 2] adversary velocity (m/s)
    pattern: torch.Tensor  # [B, N] long, formation size each agent held in the last step
    t: torch.Tensor  # [B] long, steps taken in the current episode
    episode_return: torch.Tensor  # [B] sum of R(t) so far this episode
    episode_terms: torch.Tensor  # [B, len(TERMS)] sums of the TERMS so far
    episode_events: torch.Tensor  # [B, len(EVENTS)] sums of the EVENTS so far
    episode_neighbours: torch.Tensor  # [B] sum over steps and agents of |xi_i(t)|


@dataclasses.dataclass
class Observation:
    """What the agents and the critic see of a state."""

    own: torch.Tensor  # [B, N, OWN_DIM] o_i^- = [p_i, v_i, p_e] (OWN_P, OWN_V, OWN_PE)
    local: torch.Tensor  # [B, N, OWN_DIM + SLOT_DIM (N-1)] o_i: own + (p_j, v_j) of all j != i,
    #                      zero if j not in xi_i
    local_mask: torch.Tensor  # [B, N, N-1] bool, slot j of o_i holds a neighbour
    team: torch.Tensor  # [B, N, OWN_DIM + SLOT_DIM S] h'_i: own + (p_j, v_j) of teammates, zero
    #                     if out of range
    team_mask: torch.Tensor  # [B, N, S] bool, teammate slot holds a teammate within delta_com
    team_lost: torch.Tensor  # [B, N, S] bool, teammate exists but is beyond delta_com (zeroed)
    state: torch.Tensor  # [B, 4N + 4] global state s = [(p_i, v_i)_i, p_e, v_e]
    neighbours: torch.Tensor  # [B, N, N] bool, xi: ||p_i - p_j|| < delta_com, j != i


@dataclasses.dataclass
class RewardTerms:
    """Per-step reward terms; ``total`` = R(t) = R_f + R_a + R_e (R_at is kept apart for AT)."""

    total: torch.Tensor  # [B]
    formation: torch.Tensor  # [B] R_f
    area: torch.Tensor  # [B] R_a
    evasion: torch.Tensor  # [B] R_e
    alternative: torch.Tensor  # [B] R_at, eq. (vf)
    agent: torch.Tensor  # [B, N, len(TERMS)] each agent's share of the TERMS; sums to them
    finer: torch.Tensor  # [B, N] sum over formations c smaller than i's: 1/c of the R_f of
    #                      i's group of c on these positions (split readiness, reward R+split)
    shape: torch.Tensor  # [B, N] i's share of -k_f d_HD of its group: R_f without the
    #                      tolerance phi_f, which a point meets in F4 (reward R+shape)
    slot: torch.Tensor  # [B, N] -k_f x i's distance from its own vertex: the vertex of its
    #                     rank in its team, of its chosen group's template at the group's centre
    radius: torch.Tensor  # [B, N] ||p_i||, i's distance from the target area's centre (m)

    def term(self, name: str) -> torch.Tensor:
        """The term ``name`` of :data:`TERMS` for the whole swarm, ``[B]``."""
        return getattr(self, _TERM_FIELDS[_term_index(name)])

    def stacked(self) -> torch.Tensor:
        """``[B, len(TERMS)]``: the swarm's terms in :data:`TERMS` order."""
        return torch.stack([getattr(self, f) for f in _TERM_FIELDS], dim=-1)

    def share(self, name: str) -> torch.Tensor:
        """Each agent's share ``[B, N]`` of the term ``name`` of :data:`TERMS`."""
        return self.agent[..., _term_index(name)]

    def paper_share(self) -> torch.Tensor:
        """Each agent's share ``[B, N]`` of R(t) = R_f + R_a + R_e (:data:`PAPER_TERMS`)."""
        return self.agent[..., : len(PAPER_TERMS)].sum(-1)


@dataclasses.dataclass
class Events:
    """Per-step event counts."""

    collisions: torch.Tensor  # [B] agents within evasion_radius of the adversary
    disconnections: torch.Tensor  # [B] (agent, teammate) slots with the teammate out of delta_com
    out_of_area: torch.Tensor  # [B] agents with ||p_i|| > r_T
    switches: torch.Tensor  # [B] agents whose pattern differs from the previous step's

    def stacked(self) -> torch.Tensor:
        """``[B, len(EVENTS)]``: the counts in :data:`EVENTS` order."""
        return torch.stack([getattr(self, name) for name in EVENTS], dim=-1)


def _shared_group_sizes(config: FMAConfig) -> list[list[float]]:
    """``[N][N]``: the size of the smallest group of any formation holding both i and j."""
    n = config.num_agents
    shared = [[math.inf] * n for _ in range(n)]
    for groups in config.teams:
        for team in groups:
            for i in team:
                for j in team:
                    shared[i][j] = min(shared[i][j], len(team))
    return shared


class Tables:
    """Config-derived index tensors on one device (built once per env)."""

    def __init__(self, config: FMAConfig, device: torch.device | str = "cpu") -> None:
        n, s = config.num_agents, config.max_teammates
        self.formations = torch.tensor(config.formations, device=device)  # [K]
        self.max_speed = torch.tensor(config.max_speeds, device=device)  # [K]
        size_to_index = torch.full((max(config.formations) + 1,), -1, dtype=torch.long)
        for k, c in enumerate(config.formations):
            size_to_index[c] = k
        self.size_to_index = size_to_index.to(device)  # [max(C)+1], -1 where not a formation
        teammates = torch.full((config.num_formations, n, s), n, dtype=torch.long)
        group_id = torch.empty((config.num_formations, n), dtype=torch.long)
        team_weights = torch.zeros(config.num_formations, n, n)
        slot = torch.empty(config.num_formations, n, 2)
        members, templates, offset = [], [], 0
        shared = _shared_group_sizes(config) if config.teammate_order == "nested" else None
        for k, groups in enumerate(config.teams):
            template = regular_polygon(config.formations[k], config.template_radii[k])
            for g, team in enumerate(groups):
                for rank, i in enumerate(team):
                    others = [j for j in team if j != i]
                    if shared is not None:  # stable: ties keep the team's order
                        others.sort(key=lambda j, i=i: shared[i][j])
                    teammates[k, i, : len(others)] = torch.tensor(others, dtype=torch.long)
                    group_id[k, i] = offset + g
                    team_weights[k, i, list(team)] = 1.0 / len(team)
                    slot[k, i] = template[rank]
            offset += len(groups)
            members.append(torch.tensor(groups, dtype=torch.long, device=device))  # [G_k, c_k]
            templates.append(template.to(device))  # [c_k, 2]
        self.teammates = teammates.to(device)  # [K, N, S], padded with N
        self.group_id = group_id.to(device)  # [K, N]
        self.team_weights = team_weights.to(device)  # [K, N, N], row i averages i's group
        self.slot = slot.to(device)  # [K, N, 2], template vertex of agent i (rank in its team)
        self.identity = torch.eye(n, device=device)[:, : n * config.agent_id]  # [N, N or 0]
        self.slot_in_obs = config.agent_slot
        lo, hi = zip(*config.division_intervals, strict=True)
        self.interval_lo = torch.tensor(lo, device=device)  # [K]
        self.interval_hi = torch.tensor(hi, device=device)  # [K]
        self.members = members
        self.members_in_order = [bool((m.view(-1).cpu() == torch.arange(n)).all()) for m in members]
        self.templates = templates
        self.num_groups = offset

    def pattern_index(self, pattern: torch.Tensor) -> torch.Tensor:
        """Formation index k ``[B, N]`` of formation sizes ``pattern [B, N]``."""
        return self.size_to_index[pattern]

    def group_centre(self, p: torch.Tensor, pattern: torch.Tensor) -> torch.Tensor:
        """Centre ``[B, N, 2]`` of each agent's group {i} U m_i^c under ``pattern [B, N]``."""
        n = p.shape[-2]
        weights = self.team_weights[self.pattern_index(pattern), torch.arange(n, device=p.device)]
        return weights @ p


def initial_state(
    config: FMAConfig, tables: Tables, num_envs: int, generator: torch.Generator
) -> FMAState:
    """Sample B initial states: a jittered initial formation near the origin, a distant pursuer."""
    dev = tables.formations.device

    def rand(*shape: int) -> torch.Tensor:
        return torch.rand(*shape, generator=generator, device=dev)

    def polar(radius: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
        return torch.stack([radius * angle.cos(), radius * angle.sin()], dim=-1)

    b, n = num_envs, config.num_agents
    center = polar(config.init_center_radius * rand(b).sqrt(), 2 * math.pi * rand(b))  # [B, 2]
    k0 = config.formation_index(config.initial_formation)
    groups = tables.members[k0]  # [G, c]
    ring = config.template_radii[k0] * 2.0 if len(groups) > 1 else 0.0
    group_offsets = regular_polygon(len(groups), ring).to(dev)  # [G, 2], groups side by side
    slots = tables.slot[k0].clone()
    slots[groups] += group_offsets[:, None]
    noise = torch.randn(b, n, 2, generator=generator, device=dev) * config.init_jitter
    p = center[:, None] + slots[None] + noise
    lo, hi = config.adversary_init_distance
    p_e = center + polar(lo + (hi - lo) * rand(b), 2 * math.pi * rand(b))
    zeros = torch.zeros(b, device=dev)
    return FMAState(
        p=p,
        v=torch.zeros_like(p),
        p_e=p_e,
        v_e=torch.zeros_like(p_e),
        pattern=torch.full((b, n), config.initial_formation, dtype=torch.long, device=dev),
        t=torch.zeros(b, dtype=torch.long, device=dev),
        episode_return=zeros,
        episode_terms=zeros[:, None].repeat(1, len(TERMS)),
        episode_events=zeros[:, None].repeat(1, len(EVENTS)),
        episode_neighbours=zeros.clone(),
    )


def contact_forces(config: FMAConfig, p: torch.Tensor) -> torch.Tensor:
    """MPE soft contact force ``[B, N, 2]`` on each agent from all others (N)."""
    delta = p.unsqueeze(-2) - p.unsqueeze(-3)  # [B, N, N, 2], p_i - p_j
    dist = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
    k = config.contact_margin
    penetration = k * torch.nn.functional.softplus(-(dist - 2 * config.agent_radius) / k)
    force = config.contact_force * penetration * delta / dist.clamp_min(1e-12)
    return force.sum(dim=-2)


def physics_step(
    config: FMAConfig, tables: Tables, state: FMAState, action: torch.Tensor, kidx: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """Move agents (MPE integration) and the adversary for one env step of ``config.substeps``
    substeps, the action held; returns (p, v, p_e, v_e, closest_sq), ``closest_sq [B, N]`` each
    agent's smallest squared distance to the adversary at the end of any substep."""
    force = action.clamp(-1.0, 1.0) * config.accel_gain  # [B, N, 2]
    v_max = tables.max_speed[kidx].unsqueeze(-1)  # [B, N, 1], each agent's own pattern
    return integrate(config, state.p, state.v, state.p_e, force, v_max)


def integrate(
    config: FMAConfig,
    p: torch.Tensor,
    v: torch.Tensor,
    p_e: torch.Tensor,
    force: torch.Tensor,
    v_max: torch.Tensor,
) -> tuple[torch.Tensor, ...]:
    """``config.substeps`` substeps of dt of MPE integration under the held ``force [B, N, 2]``
    (N) and speed limits ``v_max [B, N, 1]`` (m/s), and of the adversary; returns (p, v, p_e,
    v_e, closest_sq). The inputs are not modified.

    Each substep: v <- v (1 - damping) + force / m dt (plus contact forces), the speed clipped
    to v_max, p <- p + v dt; the adversary moves simultaneously (from the pre-substep positions)
    toward the point its policy picks, at most adversary_speed dt, without overshoot. Only
    positions and velocities move between substeps; the work is done in place on copies.
    """
    keep, dt = 1.0 - config.damping, config.dt
    held = force / config.mass * dt
    reach = config.adversary_speed * dt
    target = ADVERSARY_POLICIES[config.adversary_policy]
    p, v = p.clone(), v.clone()
    v_e = torch.zeros_like(p_e)
    closest = None
    for _ in range(config.substeps):
        heading = target(p, p_e) - p_e  # from the pre-substep positions
        if config.contacts:
            v.mul_(keep).add_((force + contact_forces(config, p)) / config.mass * dt)
        else:
            v.mul_(keep).add_(held)
        speed = norm(v, keepdim=True)
        v = torch.where(speed > v_max, v / speed.clamp_min(1e-12) * v_max, v)
        p.add_(v * dt)
        gap = norm(heading, keepdim=True)
        v_e = heading / gap.clamp_min(1e-12) * gap.clamp(max=reach) / dt
        p_e = p_e + v_e * dt
        distance = square_distance(p, p_e.unsqueeze(1)).squeeze(-1)
        closest = distance if closest is None else torch.minimum(closest, distance, out=closest)
    return p, v, p_e, v_e, closest


def off_diagonal(x: torch.Tensor) -> torch.Tensor:
    """``[B, N, N, ...] -> [B, N, N-1, ...]``: row i keeps the entries j != i in index order."""
    b, n = x.shape[:2]
    rest = x.shape[3:]
    flat = x.reshape(b, n * n, *rest)[:, 1:].reshape(b, n - 1, n + 1, *rest)
    return flat[:, :, :n].reshape(b, n, n - 1, *rest)


def observe(
    config: FMAConfig, tables: Tables, state: FMAState, kidx: torch.Tensor | None = None
) -> Observation:
    """Observations of ``state`` with teammates taken from ``state.pattern``.

    ``kidx [B, N]``, the formation index of ``state.pattern``, is recomputed when not given.
    """
    # layouts are assembled with cat of contiguous parts: writes into strided slices of a
    # [B, N, 34] buffer are several times slower on CPU
    b, n = state.p.shape[:2]
    kidx = tables.pattern_index(state.pattern) if kidx is None else kidx
    pv = torch.cat([state.p, state.v], dim=-1)  # [B, N, SLOT_DIM]
    own = torch.cat([pv, state.p_e.unsqueeze(1).expand(b, n, 2)], dim=-1)  # [B, N, OWN_DIM]
    neighbours = square_distance(state.p, state.p) < config.comm_range**2
    neighbours.diagonal(dim1=1, dim2=2).fill_(False)
    local_mask = off_diagonal(neighbours)
    others = off_diagonal(pv.unsqueeze(1).expand(b, n, n, SLOT_DIM))  # [B, N, N-1, 4], j != i
    heard = others * local_mask.unsqueeze(-1)
    team, team_mask, team_lost = team_slots(tables, kidx, pv, neighbours)
    return Observation(
        own=own,
        local=torch.cat([own, heard.view(b, n, -1)], dim=-1),
        local_mask=local_mask,
        team=team_obs(tables, own, team, kidx),
        team_mask=team_mask,
        team_lost=team_lost,
        state=torch.cat([pv.view(b, -1), state.p_e, state.v_e], dim=-1),
        neighbours=neighbours,
    )


def team_obs(
    tables: Tables, own: torch.Tensor, slots: torch.Tensor, kidx: torch.Tensor
) -> torch.Tensor:
    """h'_i ``[B, N, team_obs_dim]``: ``own [B, N, OWN_DIM]``, the teammate ``slots
    [B, N, S, SLOT_DIM]`` flattened, then the agent's one-hot index if the task has
    ``agent_id`` and its template slot under formation indices ``kidx [B, N]`` if it has
    ``agent_slot``."""
    b, n = own.shape[:2]
    parts = [own, slots.flatten(2)]
    if tables.identity.shape[-1]:
        parts.append(tables.identity.expand(b, n, -1))
    if tables.slot_in_obs:
        parts.append(tables.slot[kidx, torch.arange(n, device=kidx.device)])
    return torch.cat(parts, dim=-1)


def team_slots(
    tables: Tables, kidx: torch.Tensor, pv: torch.Tensor, neighbours: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Teammates' (p, v) ``[B, N, S, SLOT_DIM]`` under formation indices ``kidx [B, N]``, from
    every agent's ``pv [B, N, SLOT_DIM]`` and the neighbour matrix ``[B, N, N]``.

    Returns (slots, in-range mask, lost mask), the masks ``[B, N, S]``. A slot is *lost* when the
    teammate exists but is beyond delta_com: it is zeroed and counts as a disconnection.
    """
    b, n = kidx.shape
    s = tables.teammates.shape[-1]
    row = kidx * n + torch.arange(n, device=pv.device)
    tidx = tables.teammates.view(-1, s).index_select(0, row.view(-1)).view(b, n, s)
    exists = tidx < n  # padded slots point at the extra column/row N
    in_range = torch.nn.functional.pad(neighbours, (0, 1)).gather(2, tidx)
    mask = exists & in_range
    rows = (tidx + (torch.arange(b, device=pv.device) * (n + 1)).view(b, 1, 1)).view(-1)
    pv_pad = torch.nn.functional.pad(pv, (0, 0, 0, 1)).view(-1, SLOT_DIM)  # row N of env: zero
    slots = pv_pad.index_select(0, rows).view(b, n, s, SLOT_DIM) * mask.unsqueeze(-1)
    return slots, mask, exists & ~in_range


def group_geometry(
    tables: Tables, p: torch.Tensor, kidx: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Groups of the teammate matrix under per-agent formation indices ``kidx [B, N]``.

    Returns (present [B, G] bool, centre [B, G, 2], Hausdorff error [B, G], each agent's chosen
    group [B, N] long). A group exists iff at least one agent chose it: agent i with pattern c
    belongs to {i} U m_i^c, so agents that disagree give overlapping groups, and each existing
    group counts once.
    """
    b = kidx.shape[0]
    centres, errors = [], []
    formations = zip(tables.members, tables.members_in_order, tables.templates, strict=True)
    for members, in_order, template in formations:
        if in_order:  # teams are 0..c-1, c..2c-1, ...: a view, no copy
            pos = p.view(b, *members.shape, 2)  # [B, G_k, c_k, 2]
        else:
            pos = p.index_select(1, members.view(-1)).view(b, *members.shape, 2)
        centre = pos.mean(dim=-2)
        centres.append(centre)
        errors.append(hausdorff(pos - centre.unsqueeze(-2), template))
    present, gid = chosen_groups(tables, kidx)
    return present, torch.cat(centres, dim=1), torch.cat(errors, dim=1), gid


def chosen_groups(tables: Tables, kidx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(present [B, G] bool, each agent's chosen group [B, N] long) under per-agent formation
    indices ``kidx [B, N]``: the groups of :func:`group_geometry` that exist, without their
    geometry."""
    b, n = kidx.shape
    gid = tables.group_id.view(-1).index_select(
        0, (kidx * n + torch.arange(n, device=kidx.device)).view(-1)
    )
    gid = gid.view(b, n)
    present = torch.zeros(b, tables.num_groups, dtype=torch.bool, device=kidx.device)
    present.scatter_(1, gid, True)
    return present, gid


def group_spread(config: FMAConfig, tables: Tables, p: torch.Tensor) -> torch.Tensor:
    """``[B, G]`` spread of every group at positions ``p [B, N, 2]``, in the group order of
    :func:`group_geometry`: its members' mean distance from the group's centre over its
    template's circumradius, 1 on the template and 0 for a point.

    R_f does not see it: a point is within phi_f of a template no larger than phi_f.
    """
    out = []
    for members, radius in zip(tables.members, config.template_radii, strict=True):
        pos = p[:, members]  # [B, G_k, c_k, 2]
        offset = pos - pos.mean(dim=-2, keepdim=True)
        out.append(torch.linalg.vector_norm(offset, dim=-1).mean(-1) / radius)
    return torch.cat(out, dim=1)


COLLAPSED = 0.5
"""A group whose spread (:func:`group_spread`) is under this is *collapsed*: its members are
nearer their centre than half the template's circumradius."""

GROUP_FIGURES = ("held", "spread", "collapsed")
"""The order of :func:`held_groups`' last axis."""


def held_groups(
    config: FMAConfig, tables: Tables, p: torch.Tensor, pattern: torch.Tensor
) -> torch.Tensor:
    """``[B, 3]`` per env, of the groups held under ``pattern [B, N]`` at ``p [B, N, 2]``
    (those R_f charges): how many, their summed :func:`group_spread`, how many are collapsed
    (:data:`GROUP_FIGURES`)."""
    present = chosen_groups(tables, tables.pattern_index(pattern))[0]  # [B, G]
    spread = group_spread(config, tables, p)
    held = present.to(p.dtype)
    collapsed = (present & (spread < COLLAPSED)).to(p.dtype)
    return torch.stack([held.sum(-1), (spread * held).sum(-1), collapsed.sum(-1)], -1)


def area_penalty(config: FMAConfig, radius: torch.Tensor, edge: float) -> torch.Tensor:
    """Each agent's R_a-style penalty ``[...]`` at ``radius [...]`` (m from the area's centre):
    -k_a exp(alpha ||p_i||), capped at phi_m, where ``radius > edge``, else 0. R_a is this at
    ``edge = r_T``."""
    return -(config.k_a * torch.exp(config.alpha * radius)).clamp(max=config.phi_m) * (
        radius > edge
    )


def rewards_and_events(
    config: FMAConfig,
    tables: Tables,
    state: FMAState,
    obs: Observation,
    prev_pattern: torch.Tensor,
    kidx: torch.Tensor | None = None,
    closest_sq: torch.Tensor | None = None,
) -> tuple[RewardTerms, Events]:
    """R(t) and its terms, and the event counts, of the post-step ``state``.

    ``kidx [B, N]``, the formation index of ``state.pattern``, is recomputed when not given.
    ``closest_sq [B, N]``: each agent's smallest squared distance to the pursuer over the
    step's substeps (a collision is an agent within delta_safe at any substep); None: the
    post-step distance (one substep).
    """
    kidx = tables.pattern_index(state.pattern) if kidx is None else kidx
    present, centre, error, gid = group_geometry(tables, state.p, kidx)
    # eq. (rform), per existing group, summed
    every_f = -config.k_f * (error - config.phi_f).clamp_min(0.0)  # [B, G], chosen or not
    group_f = every_f * present
    r_f = group_f.sum(-1)
    # target area: -k_a exp(alpha ||p_i||) outside r_T, each capped at phi_m
    radius = norm(state.p)
    outside = radius > config.target_radius
    agent_a = area_penalty(config, radius, config.target_radius)
    # eq. (reward sum): agents within delta_safe of the adversary
    if closest_sq is None:
        closest_sq = square_distance(state.p, state.p_e.unsqueeze(1)).squeeze(-1)
    hit = closest_sq < config.evasion_radius**2  # [B, N], at any substep
    collisions = hit.sum(-1)
    # eq. (vf): - sum over ordered pairs of distinct existing groups of centre distances
    pair = present.unsqueeze(-1) & present.unsqueeze(-2)
    r_at = -(pairwise_distance(centre) * pair).sum((-1, -2))
    # shares: a group's R_f split equally among the agents that chose it, R_at equally
    choosers = torch.zeros_like(group_f).scatter_add_(1, gid, torch.ones_like(radius))
    choosers = choosers.clamp_min(1.0)
    agent_f = (group_f / choosers).gather(1, gid)
    agent_shape = (-config.k_f * error * present / choosers).gather(1, gid)
    # i's own vertex (the one the scripted controller pulls it to), at its chosen group's centre
    b, n = gid.shape
    rows = torch.arange(b, device=gid.device).unsqueeze(-1)
    own_centre = centre.reshape(-1, 2).index_select(0, (gid + rows * centre.shape[1]).view(-1))
    slots = (kidx * n + torch.arange(n, device=kidx.device)).view(-1)
    vertex = tables.slot.view(-1, 2).index_select(0, slots)
    agent_slot = -config.k_f * norm(state.p - own_centre.view(b, n, 2) - vertex.view(b, n, 2))
    agent_e = -config.k_e * hit.to(radius.dtype)
    agent_at = (r_at / radius.shape[-1]).unsqueeze(-1).expand_as(radius)
    # split readiness: R_f of i's groups in the formations smaller than the one it holds
    finer = torch.zeros_like(radius)
    for k, size in enumerate(config.formations):
        own = every_f.index_select(1, tables.group_id[k])  # [B, N] i's group of formation k
        finer = finer + own / size * (state.pattern > size)
    r_a, r_e = agent_a.sum(-1), -config.k_e * collisions
    rewards = RewardTerms(
        total=r_f + r_a + r_e,
        formation=r_f,
        area=r_a,
        evasion=r_e,
        alternative=r_at,
        agent=torch.stack([agent_f, agent_a, agent_e, agent_at], dim=-1),  # TERMS order
        finer=finer,
        shape=agent_shape,
        slot=agent_slot,
        radius=radius,
    )
    events = Events(
        collisions=collisions,
        disconnections=obs.team_lost.sum((-1, -2)),
        out_of_area=outside.sum(-1),
        switches=(state.pattern != prev_pattern).sum(-1),
    )
    return rewards, events


def step(
    config: FMAConfig,
    tables: Tables,
    state: FMAState,
    action: torch.Tensor,
    pattern: torch.Tensor,
) -> tuple[FMAState, Observation, RewardTerms, Events]:
    """One step of B episodes: agents act under ``pattern`` (speed limit, groups) for
    ``config.substeps`` physics substeps with the action held, then reward (once, on the
    post-step state; collisions count any substep).

    Args:
        action: ``[B, N, 2]`` accelerations in [-1, 1] (clipped) times ``accel_gain``.
        pattern: ``[B, N]`` formation size each agent holds for this step.

    Returns:
        The post-step state (with ``pattern`` and the episode sums updated), its observation,
        the reward terms and the event counts of the step.
    """
    pattern = pattern.long()
    kidx = tables.pattern_index(pattern)
    p, v, p_e, v_e, closest = physics_step(config, tables, state, action, kidx)
    moved = dataclasses.replace(state, p=p, v=v, p_e=p_e, v_e=v_e, pattern=pattern, t=state.t + 1)
    obs = observe(config, tables, moved, kidx)
    rewards, events = rewards_and_events(
        config, tables, moved, obs, state.pattern, kidx, closest_sq=closest
    )
    moved.episode_return = state.episode_return + rewards.total
    moved.episode_terms = state.episode_terms + rewards.stacked()
    moved.episode_events = state.episode_events + events.stacked()
    moved.episode_neighbours = state.episode_neighbours + obs.neighbours.sum((-1, -2))
    return moved, obs, rewards, events
