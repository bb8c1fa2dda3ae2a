"""The scale anchor: zero at the middle of the Depth-CNN's output range, log-quadratic in each map's mean."""

from __future__ import annotations

import math

import torch

from training.losses import SCALE_ANCHOR_TARGET, normalize_inverse_depth, scale_anchor_loss
from training.nets.depth import INV_DEPTH_MIN, INV_DEPTH_SCALE


def test_target_is_the_sigmoid_midpoint() -> None:
    assert SCALE_ANCHOR_TARGET == INV_DEPTH_SCALE * 0.5 + INV_DEPTH_MIN


def test_anchor_is_log_quadratic_per_map_summed_over_scales(rng) -> None:
    base = torch.from_numpy(rng.uniform(0.5, 1.5, size=(2, 3, 1, 8, 12))).double()
    base = base / base.mean(dim=(2, 3, 4), keepdim=True)  # every map has mean 1
    means = torch.tensor([[2.0, 5.01, 9.0], [5.01, 5.01, 5.01]], dtype=torch.float64)
    fine = base * means[:, :, None, None, None]
    coarse = fine[..., ::2, ::2] * 0 + SCALE_ANCHOR_TARGET  # a second scale sitting exactly at the target
    value = scale_anchor_loss([fine, coarse])
    expected = torch.tensor([(math.log(2.0 / 5.01) ** 2 + math.log(9.0 / 5.01) ** 2) / 3, 0.0], dtype=torch.float64)
    torch.testing.assert_close(value, expected, rtol=1e-12, atol=1e-12)


def test_anchor_pulls_the_scale_and_leaves_the_normalised_maps_alone(rng) -> None:
    d = torch.from_numpy(rng.uniform(0.5, 1.5, size=(1, 3, 1, 8, 12))).double()
    low = (d * 2.0).requires_grad_(True)
    scale_anchor_loss([low]).sum().backward()
    # Gradient descent raises a map whose mean is under the target (and vice versa).
    assert bool((low.grad < 0).all())
    high = (d * 8.0).requires_grad_(True)
    scale_anchor_loss([high]).sum().backward()
    assert bool((high.grad > 0).all())
    # Rescaling a map changes the anchor but not what the losses see (eq. 7).
    torch.testing.assert_close(normalize_inverse_depth([d * 2.0])[0], normalize_inverse_depth([d * 8.0])[0])
