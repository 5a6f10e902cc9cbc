"""Communication overheads of division control, paper section II-B, in bits.

Per step, with Omega = (Omega_pi, Omega_pe, Omega_z, Omega_s):
    centralised      up N*Omega_pi + Omega_pe,  down N*Omega_z
    leader-follower  up (N-1)*Omega_pi,         down (N-1)*Omega_z
    decentralised    up 0,                      down sum_i |xi_i(t)| * (Omega_s + Omega_z)
Per episode the per-step figures are summed over the episode's steps. Reports use kB with
1 kB = 1000 bytes = 8000 bits.
"""

from __future__ import annotations

import dataclasses

import torch

BITS_PER_KB = 8000


@dataclasses.dataclass(frozen=True)
class MessageSizes:
    """Message sizes in bits; paper: [Omega_pi, Omega_pe, Omega_z, Omega_s] = [64, 64, 1, 3]."""

    position: int = 64
    """Omega_pi: an agent's position (two float32)."""
    adversary: int = 64
    """Omega_pe: the adversary's position (two float32)."""
    instruction: int = 1
    """Omega_z: a division instruction or confidence (1 bit for C = 2)."""
    sequence: int = 3
    """Omega_s: a sequence number (3 bits for N = 8)."""


@dataclasses.dataclass(frozen=True)
class Bits:
    """Up-link and down-link bits (tensors or floats of any shape)."""

    up: torch.Tensor | float
    down: torch.Tensor | float

    @property
    def total(self) -> torch.Tensor | float:
        return self.up + self.down

    def kilobytes(self) -> Bits:
        return Bits(self.up / BITS_PER_KB, self.down / BITS_PER_KB)


def centralized(num_agents: int, sizes: MessageSizes = MessageSizes()) -> Bits:
    """Bits per step of the central controller pi_f*: all positions up, N instructions down."""
    return Bits(
        up=float(num_agents * sizes.position + sizes.adversary),
        down=float(num_agents * sizes.instruction),
    )


def leader_follower(num_agents: int, sizes: MessageSizes = MessageSizes()) -> Bits:
    """Bits per step of pi_f*': followers' positions to the leader, N-1 instructions back."""
    return Bits(
        up=float((num_agents - 1) * sizes.position),
        down=float((num_agents - 1) * sizes.instruction),
    )


def decentralized(neighbour_count: torch.Tensor, sizes: MessageSizes = MessageSizes()) -> Bits:
    """Bits of confidence broadcasts: ``neighbour_count [..., N]`` holds |xi_i(t)|; sums over N."""
    down = neighbour_count.sum(-1).to(torch.float64) * (sizes.sequence + sizes.instruction)
    return Bits(up=torch.zeros_like(down), down=down)


def per_episode(per_step: Bits, steps: int) -> Bits:
    """Scale a constant per-step cost to an episode of ``steps`` steps."""
    return Bits(per_step.up * steps, per_step.down * steps)


# Paper, Table III: average per-episode overheads in KB, (up, down, overall).
PAPER_TABLE_III: dict[str, tuple[float | None, float, float]] = {
    "CE/RAN-MAPPO": (11.7, 1.44, 13.14),
    "AT-MAPPO": (12.47, 1.53, 14.0),
    "LF-MAPPO": (10.02, 0.15, 10.18),
    "IL-MAPPO": (None, 4.48, 4.48),
    "IA-MAPPO": (None, 5.15, 5.15),
}


def table_iii(ours: list[tuple[str, str | None, Bits]]) -> str:
    """Markdown table of per-episode overheads (kB) beside the paper's Table III.

    Args:
        ours: rows of (our label, the paper's row in :data:`PAPER_TABLE_III` or None,
            per-episode bits).
    """

    def fmt(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    rows = [
        "| method | up (kB) | down (kB) | overall (kB) | paper row | paper up | paper down "
        "| paper overall |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, paper_row, bits in ours:
        kb = bits.kilobytes()
        up, down, total = (float(x) for x in (kb.up, kb.down, kb.total))
        paper = PAPER_TABLE_III.get(paper_row, (None, None, None)) if paper_row else (None,) * 3
        cells = [label, fmt(up) if up else "-", fmt(down), fmt(total), paper_row or "-"]
        rows.append("| " + " | ".join(cells + [fmt(x) for x in paper]) + " |")
    return "\n".join(rows)
