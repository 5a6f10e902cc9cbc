"""The hierarchy over the env: division rules, their communication, episodes, PettingZoo.

- :mod:`~iamappo.hierarchy.rules`: who picks each agent's pattern c# every step (CE, LF, RAN,
  fixed, and pi_f's learned rule) and the bits each decision costs;
- :mod:`~iamappo.hierarchy.comm`: message sizes, per-step overheads, the Table III renderer;
- :mod:`~iamappo.hierarchy.rollout`: whole episodes under a rule and a low-level policy;
- :mod:`~iamappo.hierarchy.pettingzoo`: one episode as a PettingZoo ``ParallelEnv``
  (:func:`parallel_env`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

    from iamappo.env.config import FMAConfig
    from iamappo.hierarchy.pettingzoo import FMAParallelEnv
    from iamappo.hierarchy.rules import DivisionRule

__all__ = ["parallel_env"]


def parallel_env(
    config: FMAConfig | None = None,
    division: str | int | DivisionRule = "central",
    render_mode: str | None = None,
    device: str | torch.device = "cpu",
) -> FMAParallelEnv:
    """A PettingZoo ``ParallelEnv`` of one FMA episode under a division rule (see
    :class:`~iamappo.hierarchy.pettingzoo.FMAParallelEnv` for the arguments). PettingZoo is
    imported on the first call only, so the rest of the hierarchy does not pay for it."""
    from iamappo.hierarchy.pettingzoo import FMAParallelEnv

    return FMAParallelEnv(config, division, render_mode, device)
