"""A scripted FMA controller: the reference any learned policy must beat.

Each group flees the adversary at its max speed, turns along the target area's edge once its centre
is past ``edge_radius``, and every agent is pulled to its template slot around the group centre.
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
    slot_gain: float = 2.0,
) -> torch.Tensor:
    """Accelerations ``[B, N, 2]`` in [-1, 1] for agents holding ``pattern [B, N]``.

    Args:
        edge_radius: (m) beyond it a group stops moving outward and slides along the edge.
        slot_gain: (1/s) proportional gain pulling an agent to its slot.
    """
    kidx = tables.pattern_index(pattern)
    n = pattern.shape[-1]
    centre = tables.group_centre(state.p, pattern)  # [B, N, 2]
    flee = _unit(centre - state.p_e.unsqueeze(-2))
    radius = torch.linalg.vector_norm(centre, dim=-1, keepdim=True)
    normal = centre / radius.clamp_min(1e-9)
    outward = (flee * normal).sum(-1, keepdim=True).clamp_min(0.0)
    tangent = torch.stack([-normal[..., 1], normal[..., 0]], dim=-1)
    tangent = tangent * torch.where((flee * tangent).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    along_edge = _unit(flee - outward * normal + 1e-3 * tangent)
    heading = torch.where(radius > edge_radius, along_edge, flee)
    v_max = tables.max_speed[kidx].unsqueeze(-1)
    slot = tables.slot[kidx, torch.arange(n, device=pattern.device)]
    desired = v_max * heading + slot_gain * (centre + slot - state.p)
    speed = torch.linalg.vector_norm(desired, dim=-1, keepdim=True)
    desired = torch.where(speed > v_max, desired / speed.clamp_min(1e-9) * v_max, desired)
    # invert the MPE update v' = v (1 - damping) + a * gain / mass * dt
    accel = (
        (desired - state.v * (1 - config.damping)) * config.mass / (config.accel_gain * config.dt)
    )
    return accel.clamp(-1.0, 1.0)


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / torch.linalg.vector_norm(x, dim=-1, keepdim=True).clamp_min(1e-9)
