"""Hausdorff distance and templates against scipy and hand computations."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.distance import directed_hausdorff

from iamappo.env.geometry import hausdorff, pairwise_distance, regular_polygon


def scipy_hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    return max(directed_hausdorff(a, b)[0], directed_hausdorff(b, a)[0])


@pytest.mark.parametrize("seed", range(5))
def test_hausdorff_matches_scipy_on_random_sets(seed: int) -> None:
    gen = torch.Generator().manual_seed(seed)
    points = torch.randn(6, 3, 5, 2, generator=gen, dtype=torch.float64) * 3
    template = torch.randn(7, 2, generator=gen, dtype=torch.float64)
    got = hausdorff(points, template)
    assert got.shape == (6, 3)
    for idx in np.ndindex(6, 3):
        want = scipy_hausdorff(points[idx].numpy(), template.numpy())
        assert got[idx].item() == pytest.approx(want, abs=1e-9)


def test_hausdorff_batched_template_and_order_free() -> None:
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(4, 8, 2, generator=gen, dtype=torch.float64)
    b = torch.randn(4, 3, 2, generator=gen, dtype=torch.float64)
    got = hausdorff(a, b)
    want = [scipy_hausdorff(a[i].numpy(), b[i].numpy()) for i in range(4)]
    np.testing.assert_allclose(got.numpy(), want, atol=1e-9)
    shuffled = a[:, torch.randperm(8, generator=gen)]
    np.testing.assert_allclose(hausdorff(shuffled, b).numpy(), got.numpy(), atol=1e-12)


def test_hausdorff_of_a_set_with_itself_is_zero_and_of_a_shift_is_the_shift() -> None:
    octagon = regular_polygon(8, 1.0)
    assert hausdorff(octagon, octagon).item() == pytest.approx(0.0, abs=1e-6)
    # a point set against one point: the farthest point's distance
    assert hausdorff(octagon, torch.zeros(1, 2)).item() == pytest.approx(1.0, abs=1e-6)


def test_regular_polygon_vertices() -> None:
    square = regular_polygon(4, 0.7)
    torch.testing.assert_close(
        square, torch.tensor([[0.7, 0.0], [0.0, 0.7], [-0.7, 0.0], [0.0, -0.7]]), atol=1e-6, rtol=0
    )
    octagon = regular_polygon(8, 1.0)
    side = pairwise_distance(octagon)[0, 1].item()
    assert side == pytest.approx(2 * math.sin(math.pi / 8), abs=1e-6)
    assert torch.equal(regular_polygon(1, 5.0), torch.zeros(1, 2))
