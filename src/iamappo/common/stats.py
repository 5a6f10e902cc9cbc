"""Interval estimates shared by every summary of episodes."""

from __future__ import annotations

import math

import torch

Z_95 = 1.96
"""Two-sided 95 % normal quantile."""


def mean_ci95(values: torch.Tensor) -> tuple[float, float]:
    """(mean, 95 % CI half-width 1.96 * std / sqrt(E)) of ``values [E]``, E >= 2.

    ``std`` is the sample standard deviation (E - 1 in the denominator).
    """
    if values.numel() < 2:
        raise ValueError(f"a confidence interval needs >= 2 values, got {values.numel()}")
    x = values.to(torch.float64)
    return float(x.mean()), float(Z_95 * x.std() / math.sqrt(x.numel()))
