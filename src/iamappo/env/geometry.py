"""Point-set geometry shared by the environment, the heuristic and the division rules.

Pairwise terms are computed coordinate by coordinate (x and y as separate ``[..., n]`` tensors),
which on CPU is several times faster than broadcasting over a trailing axis of size 2.
"""

from __future__ import annotations

import math

import torch


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances ``[..., n, m]`` between points ``a [..., n, 2]`` and ``b [..., m, 2]``."""
    dx = a[..., 0].unsqueeze(-1) - b[..., 0].unsqueeze(-2)
    dy = a[..., 1].unsqueeze(-1) - b[..., 1].unsqueeze(-2)
    return dx.square_().add_(dy.square_())


def norm(x: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """Euclidean norm ``[...]`` (or ``[..., 1]`` with ``keepdim``) of vectors ``[..., 2]``."""
    out = (x[..., 0].square() + x[..., 1].square()).sqrt_()
    return out.unsqueeze(-1) if keepdim else out


def pairwise_distance(points: torch.Tensor) -> torch.Tensor:
    """Euclidean distances ``[..., n, n]`` between all points of ``[..., n, 2]``."""
    return square_distance(points, points).sqrt_()


def hausdorff(points: torch.Tensor, template: torch.Tensor) -> torch.Tensor:
    """Symmetric Hausdorff distance d_HD between point sets (paper eq. (rform)).

    d_HD(P, F) = max{h(P, F), h(F, P)} with h(P, F) = max_{x in P} min_{y in F} ||x - y||.

    Args:
        points: ``[..., n, 2]`` point sets (metres).
        template: ``[m, 2]`` or ``[..., m, 2]`` point sets, broadcastable against ``points``.

    Returns:
        ``[...]`` distances (metres). Order-free: no correspondence between points is needed.
    """
    d2 = square_distance(points, template)  # sqrt is monotone: take it after the max-min
    forward = d2.amin(dim=-1).amax(dim=-1)  # h(P, F)^2
    backward = d2.amin(dim=-2).amax(dim=-1)  # h(F, P)^2
    return torch.maximum(forward, backward).sqrt_()


def regular_polygon(num_vertices: int, circumradius: float) -> torch.Tensor:
    """Vertices ``[num_vertices, 2]`` of a regular polygon centred at the origin (metres).

    The first vertex lies on the +x axis; vertices go counter-clockwise. A 1-gon is the origin.
    """
    if num_vertices == 1:
        return torch.zeros(1, 2)
    angles = torch.arange(num_vertices, dtype=torch.float64) * (2 * math.pi / num_vertices)
    return (circumradius * torch.stack([angles.cos(), angles.sin()], dim=-1)).float()
