"""A scripted FMA controller: the reference any learned policy must beat.

Each group flees where the adversary will be half a step ahead at its max speed, turns along the
target area's edge once its centre is past ``edge_radius`` (and back inside it, in proportion to the
overshoot), every agent is pulled to its template slot around the group centre, and an agent within
``margin`` of the evasion disc is pushed straight away from the adversary.
"""

from __future__ import annotations

import torch

from iamappo.env.config import FMAConfig
from iamappo.env.core import FMAState, Tables


def heuristic_action(
    config: FMAConfig,
    tables: Tables,
    state: FMAState,
    pattern: torch.Tensor,
    edge_radius: float = 5.5,
    slot_gain: float | None = None,
    edge_gain: float = 0.5,
    margin: float = 1.0,
    evade_gain: float = 1.0,
    lookahead: float = 0.5,
) -> torch.Tensor:
    """Accelerations ``[B, N, 2]`` in [-1, 1] for agents holding ``pattern [B, N]``.

    The action is the one that reaches the desired velocity by the end of the step, held for
    the step's ``substeps`` (the velocity settles within about a second, so with a one-second
    step it is the steady state).

    Args:
        edge_radius: (m) beyond it a group stops moving outward and slides along the edge.
        slot_gain: (1/s) proportional gain pulling an agent to its slot; None: 2/s, at most
            0.5 per step (a larger share of the error per step overshoots once a step lasts
            longer than the velocity takes to settle).
        edge_gain: (1/s) past ``edge_radius``, the slide turns inward by this times the
            overshoot (a tangent alone grows the radius by l^2 / 2r per step of length l).
        margin: (m) an agent closer than ``evasion_radius + margin`` to the adversary is pushed
            away from it, in proportion to how deep it is in that band.
        evade_gain: the push at the disc's edge, in units of the agent's max speed.
        lookahead: (steps) flee from the adversary's position this far ahead at its velocity.
    """
    if slot_gain is None:
        slot_gain = min(2.0, 0.5 / config.step_seconds)
    kidx = tables.pattern_index(pattern)
    n = pattern.shape[-1]
    centre = tables.group_centre(state.p, pattern)  # [B, N, 2]
    adversary = (state.p_e + lookahead * config.step_seconds * state.v_e).unsqueeze(-2)
    flee = _unit(centre - adversary)
    radius = torch.linalg.vector_norm(centre, dim=-1, keepdim=True)
    normal = centre / radius.clamp_min(1e-9)
    outward = (flee * normal).sum(-1, keepdim=True).clamp_min(0.0)
    tangent = torch.stack([-normal[..., 1], normal[..., 0]], dim=-1)
    tangent = tangent * torch.where((flee * tangent).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    slide = _unit(flee - outward * normal + 1e-3 * tangent)
    along_edge = _unit(slide - edge_gain * (radius - edge_radius).clamp_min(0.0) * normal)
    heading = torch.where(radius > edge_radius, along_edge, flee)
    v_max = tables.max_speed[kidx].unsqueeze(-1)
    slot = tables.slot[kidx, torch.arange(n, device=pattern.device)]
    away = state.p - adversary
    depth = config.evasion_radius + margin - torch.linalg.vector_norm(away, dim=-1, keepdim=True)
    evade = evade_gain * v_max * (depth / margin).clamp(0.0, 1.0) * _unit(away)
    desired = v_max * heading + slot_gain * (centre + slot - state.p) + evade
    speed = torch.linalg.vector_norm(desired, dim=-1, keepdim=True)
    desired = torch.where(speed > v_max, desired / speed.clamp_min(1e-9) * v_max, desired)
    return velocity_action(config, state.v, desired)


def velocity_action(config: FMAConfig, v: torch.Tensor, desired: torch.Tensor) -> torch.Tensor:
    """The action ``[..., 2]`` in [-1, 1] that takes velocities ``v`` to ``desired`` (m/s) by
    the end of one step, held for its ``substeps`` (before the speed clip).

    Inverts K substeps of the MPE update v' = q v + a gain / m dt (q = 1 - damping):
    v_K = q^K v + a gain / m dt (1 - q^K) / (1 - q); K = 1 is one MPE step.
    """
    q, k = 1 - config.damping, config.substeps
    held = 1.0 if k == 1 else (1 - q**k) / (1 - q)
    accel = (desired - v * q**k) * config.mass / (config.accel_gain * config.dt * held)
    return accel.clamp(-1.0, 1.0)


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(1e-9)
