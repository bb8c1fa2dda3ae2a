"""Losses and inverse-depth normalisation (training/losses.py) and the loss assembly (training/model.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dvo_scene import K_416, PlaneWorld
from torch import nn

from training.batch import TripletBatch
from training.geometry import inverse_warp, se3_exp
from training.losses import (
    edge_weight,
    masked_mean,
    normalize_inverse_depth,
    photometric_loss,
    smoothness_loss,
    ssim,
)
from training.model import (
    DdvoStrategy,
    DdvoTorchConfig,
    LossConfig,
    PoseStrategy,
    compute_losses,
)
from vo.geometry import resize_intrinsics
from vo.geometry import se3_exp as se3_exp_np
from vo.geometry import se3_inverse as se3_inverse_np

SIZE = (208, 64)
K_SMALL = resize_intrinsics(K_416, (416, 128), SIZE)
XI_12 = np.array([0.002, 0.004, 0.0, 0.02, 0.0, 0.3])  # T_src_ref of I1 and (negated) I3


@pytest.fixture(scope="module")
def triplet() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rendered RGB-like triplet (1, 3, 3, H, W) in [0, 1], true depths (1, 3, 1, H, W), T_src_ref (1, 2, 4, 4), K."""
    world = PlaneWorld(seed=5)
    T_src_ref = [se3_exp_np(XI_12), se3_exp_np(-XI_12)]
    poses = [se3_inverse_np(T_src_ref[0]), np.eye(4), se3_inverse_np(T_src_ref[1])]  # T_world_cam of I1, I2, I3
    images, depths = [], []
    for T in poses:
        img, depth = world.render(T, K_SMALL, SIZE)
        images.append(np.repeat(img[None] / 255.0, 3, axis=0))
        depths.append(depth[None])
    to = lambda a: torch.tensor(np.stack(a), dtype=torch.float32)[None]  # noqa: E731
    return to(images), to(depths), torch.tensor(np.stack(T_src_ref), dtype=torch.float32)[None], torch.tensor(K_SMALL, dtype=torch.float32)[None]


def test_masked_mean_ignores_invalid_pixels():
    values = torch.ones(2, 3, 4, 5)
    values[:, :, :, :2] = 100.0
    mask = torch.ones(2, 1, 4, 5)
    mask[:, :, :, :2] = 0.0
    assert torch.allclose(masked_mean(values, mask), torch.ones(2))
    assert masked_mean(values, torch.zeros(2, 1, 4, 5)).eq(0).all()


def test_ssim_is_one_for_identical_images_and_lower_otherwise():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(1, 3, 16, 20, generator=g)
    assert torch.allclose(ssim(x, x), torch.ones_like(x), atol=1e-5)
    other = torch.rand(x.shape, generator=g)
    assert abs(float(ssim(x, other).mean())) < 0.3
    assert float(ssim(x, 1.0 - x).mean()) < -0.5


def test_photometric_loss_is_zero_for_perfect_warp_and_grows_with_wrong_pose(triplet):
    images, depths, T_src_ref, K = triplet
    ref, src = images[:, 1], images[:, 0]
    inv_depth = 1.0 / depths[:, 1]
    losses = []
    for T in (T_src_ref[:, 0], T_src_ref[:, 0] @ se3_exp(torch.tensor([[0.0, 0.0, 0.0, 0.05, 0.0, 0.0]])),
              torch.eye(4)[None]):
        warped, mask = inverse_warp(src, inv_depth, T, K)
        losses.append(float(photometric_loss(warped, ref, mask, ssim_weight=0.85)[0]))
    same = photometric_loss(ref, ref, torch.ones_like(ref[:, :1]), ssim_weight=0.85)
    assert float(same[0]) < 1e-6
    true_pose, off_5cm, identity = losses
    assert true_pose < 0.5 * off_5cm < 0.5 * identity, losses


def test_inverse_warp_matches_rendering(triplet):
    """Warping I1 into I2 with the true depth and pose reproduces I2 (up to resampling)."""
    images, depths, T_src_ref, K = triplet
    warped, mask = inverse_warp(images[:, 0], 1.0 / depths[:, 1], T_src_ref[:, 0], K)
    l1 = masked_mean((warped - images[:, 1]).abs(), mask)
    unwarped = (images[:, 0] - images[:, 1]).abs().mean()
    assert 0.7 < float(mask.mean()) < 1.0
    assert float(l1[0]) < 0.3 * float(unwarped), (float(l1[0]), float(unwarped))


def test_smoothness_zero_for_planar_inverse_depth_and_positive_for_noise():
    v, u = torch.meshgrid(torch.arange(16.0), torch.arange(24.0), indexing="ij")
    plane = (0.5 + 0.01 * u + 0.02 * v)[None, None]  # the inverse depth of a plane is affine in (u, v)
    image = torch.rand(1, 3, 16, 24, generator=torch.Generator().manual_seed(0))
    assert float(smoothness_loss(plane, image)[0]) < 1e-6
    assert float(smoothness_loss(plane)[0]) < 1e-6
    bumpy = plane + 0.05 * torch.rand(plane.shape, generator=torch.Generator().manual_seed(1))
    assert float(smoothness_loss(bumpy, image)[0]) > 1e-3
    tilted = (0.5 + 0.001 * u**2)[None, None]  # curved: constant d_xx = 0.002
    assert float(smoothness_loss(tilted)[0]) == pytest.approx(0.002, rel=1e-3)


def test_edge_weight_lowers_cost_at_image_edges():
    depth = 1.0 + 0.1 * torch.rand(1, 1, 16, 24, generator=torch.Generator().manual_seed(2))
    flat = torch.full((1, 3, 16, 24), 0.5)
    edges = flat.clone()
    edges[..., :, 12:] = 1.0
    edges[..., 8:, :] -= 0.4
    w_flat, w_edges = edge_weight(flat), edge_weight(edges)
    assert torch.allclose(w_flat, torch.ones_like(w_flat))
    assert float(w_edges[0, 0, 4, 12]) < 0.7 and float(w_edges[0, 0, 4, 4]) == pytest.approx(1.0)
    assert smoothness_loss(depth, edges) < smoothness_loss(depth, flat)
    assert torch.allclose(smoothness_loss(depth, flat), smoothness_loss(depth))


def test_normalization_image_and_triplet_variants():
    g = torch.Generator().manual_seed(3)
    pyr = [torch.rand(2, 3, 1, 8, 10, generator=g) + 0.1, torch.rand(2, 3, 1, 4, 5, generator=g) + 0.1]
    per_image = normalize_inverse_depth(pyr, "image")
    assert all(torch.allclose(d.mean(dim=(2, 3, 4)), torch.ones(2, 3)) for d in per_image)  # every frame and scale
    scaled = normalize_inverse_depth([3.0 * d for d in pyr], "image")
    assert all(torch.allclose(a, b) for a, b in zip(per_image, scaled, strict=True))
    # Coarse outputs at another gain than the finest one (a fresh network's independent heads)
    # normalise to the same pyramid: every scale is in the same depth unit.
    uneven = normalize_inverse_depth([pyr[0], 2.0 * pyr[1]], "image")
    assert all(torch.allclose(a, b) for a, b in zip(per_image, uneven, strict=True))
    triplet = normalize_inverse_depth(pyr, "triplet")
    assert torch.allclose(triplet[0].mean(dim=(1, 2, 3, 4)), torch.full((2,), 10.0))
    ratio = triplet[0] / pyr[0]
    assert torch.allclose(ratio, ratio[:, :1, :1, :1, :1].expand_as(ratio))  # one scalar per triplet
    with pytest.raises(ValueError):
        normalize_inverse_depth(pyr, "median")


class _FixedDepth(nn.Module):
    """A stand-in Depth-CNN returning a fixed (learnable) inverse-depth pyramid for each frame."""

    def __init__(self, inv_depth: torch.Tensor, scale: float = 1.0) -> None:
        super().__init__()
        self.inv_depth = nn.Parameter(inv_depth.clone())  # (3, 1, H, W)
        self.scale = scale

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        d = self.inv_depth.repeat(x.shape[0] // 3, 1, 1, 1) * self.scale
        out = [d]
        for _ in range(3):
            out.append(nn.functional.avg_pool2d(out[-1], 2, ceil_mode=True))
        return out


class _FixedPoses(PoseStrategy):
    def __init__(self, T_src_ref: torch.Tensor) -> None:
        super().__init__(None)
        self.T_src_ref = T_src_ref

    def forward(self, images, K, inv_depth_ref):
        return self.T_src_ref.expand(images.shape[0], 2, 4, 4)


def test_compute_losses_terms_and_perfect_triplet(triplet):
    images, depths, T_src_ref, K = triplet
    flat = images[:, 1:2].expand(1, 3, 3, *images.shape[-2:])  # three identical frames
    net = _FixedDepth(1.0 / depths[0])
    out = compute_losses(TripletBatch(flat.contiguous(), K), net, _FixedPoses(torch.eye(4)[None, None]), LossConfig())
    assert set(out.terms) == {"photometric/s0", "photometric/s1", "photometric/s2", "photometric/s3",
                              "smoothness/s2", "smoothness/s3"}
    assert float(out.photometric.detach()) < 1e-5
    assert out.smoothness.item() > 0
    assert torch.isclose(out.total, out.photometric + 0.01 * out.smoothness)
    assert out.mean_inv_depth.item() == pytest.approx(float((1.0 / depths[0]).mean()), rel=1e-5)


def test_compute_losses_bidirectional_and_scale_invariant_with_normalization(triplet):
    images, depths, T_src_ref, K = triplet
    batch = TripletBatch(images, K)
    # The poses' translation is in metres, so normalised depth needs the matching scale: the loss
    # is then the true-geometry loss, and every frame's depth gets a gradient (both directions).
    mean = float((1.0 / depths[0, 0]).mean())
    T = T_src_ref.clone()
    T[..., :3, 3] *= mean
    net = _FixedDepth(1.0 / depths[0])
    cfg = LossConfig()
    out = compute_losses(batch, net, _FixedPoses(T), cfg)
    out.total.backward()
    grad = net.inv_depth.grad
    assert all(float(grad[i].abs().sum()) > 0 for i in range(3))
    assert out.terms["photometric/s0"].item() < 0.3  # 1.2 at the identity pose
    wrong = compute_losses(batch, net, _FixedPoses(torch.eye(4)[None, None]), cfg)
    assert wrong.photometric.item() > 1.5 * out.photometric.item()
    # eta makes the loss blind to the network's output scale (paper section 2.1) ...
    doubled = compute_losses(batch, _FixedDepth(1.0 / depths[0], scale=2.0), _FixedPoses(T), cfg)
    assert torch.isclose(doubled.total, out.total, rtol=1e-5)
    assert doubled.mean_inv_depth.item() == pytest.approx(2.0 * out.mean_inv_depth.item(), rel=1e-5)
    # ... without it, halving the inverse depth halves the smoothness term (the collapse of Fig. 3).
    raw_cfg = LossConfig(normalize=False)
    raw = compute_losses(batch, net, _FixedPoses(T_src_ref), raw_cfg)
    halved = compute_losses(batch, _FixedDepth(1.0 / depths[0], scale=0.5), _FixedPoses(T_src_ref), raw_cfg)
    assert halved.smoothness.item() == pytest.approx(0.5 * raw.smoothness.item(), rel=1e-5)


def test_ddvo_strategy_batched_losses_finite(triplet):
    images, depths, _, K = triplet
    batch = TripletBatch(torch.cat([images, images.flip(1)]), K.expand(2, 3, 3))
    net = _FixedDepth(1.0 / depths[0])
    out = compute_losses(batch, net, DdvoStrategy(DdvoTorchConfig(levels=3, iterations=5)), LossConfig())
    assert all(torch.isfinite(v) for v in out.terms.values())
    out.total.backward()
    assert torch.isfinite(net.inv_depth.grad).all() and net.inv_depth.grad.abs().sum() > 0
    # DDVO found the motion: I1 is behind I2 (T_1_2 moves points forward... by +0.3 m in metres,
    # i.e. +0.3 * mean inverse depth after normalisation), and the flipped triplet mirrors it.
    t = out.T_src_ref[..., :3, 3]
    assert float(t[0, 0, 2]) > 0 and float(t[0, 1, 2]) < 0
    assert torch.allclose(t[1, 0], t[0, 1], atol=0.05) and torch.allclose(t[1, 1], t[0, 0], atol=0.05)


def test_non_differentiable_ddvo_same_pose_and_loss_but_no_gradient_through_the_pose(triplet):
    """The supplement's "DVO": the same poses and loss value, but the depth's gradient lacks the part
    that flows through DDVO's pseudo-inverse (so it differs from DDVO's)."""
    images, depths, _, K = triplet
    batch = TripletBatch(images, K)
    grads, outs = [], []
    for differentiable in (True, False):
        net = _FixedDepth(1.0 / depths[0])
        config = DdvoTorchConfig(levels=3, iterations=5, differentiable=differentiable)
        inv_depth_ref = (1.0 / depths[0][1:2]).requires_grad_()
        poses = DdvoStrategy(config)(images, K, inv_depth_ref)
        assert poses.requires_grad is differentiable
        out = compute_losses(batch, net, DdvoStrategy(config), LossConfig())
        out.total.backward()
        outs.append(out)
        grads.append(net.inv_depth.grad.clone())
    assert torch.allclose(outs[0].T_src_ref, outs[1].T_src_ref, atol=1e-6)
    assert outs[0].total.item() == pytest.approx(outs[1].total.item(), rel=1e-6)
    assert torch.isfinite(grads[1]).all() and grads[1].abs().sum() > 0
    difference = float((grads[0] - grads[1]).abs().sum() / grads[0].abs().sum())
    assert difference > 1e-3, "the differentiable DVO's gradient should include the path through the pose"


def test_depth_consistency_sees_a_frame_at_another_unit_and_not_one_unit_for_all(triplet):
    """The geometric consistency term (``loss.consistency_weight``) is zero for the true depths
    of a triplet at the true poses, whatever one unit all three frames share; a source predicted
    1.1x too near (inverse depth x1.1) costs ``0.1 / 2.1`` at every valid pixel, and a wrong
    pose costs too. It reaches ``total`` with its weight and gives the scaled frame a gradient."""
    images, depths, T_src_ref, K = triplet
    batch = TripletBatch(images, K)
    mean = float((1.0 / depths[0, 1]).mean())
    T = T_src_ref.clone()
    T[..., :3, 3] *= mean  # the pose in I2's normalised unit, as a pose strategy fits it
    cfg = LossConfig(consistency_weight=0.5)
    true_inv = 1.0 / depths[0]

    def consistency(inv: torch.Tensor, poses: torch.Tensor = T, scale: float = 1.0) -> tuple[float, object, nn.Module]:
        net = _FixedDepth(inv, scale=scale)
        out = compute_losses(batch, net, _FixedPoses(poses), cfg)
        return float(out.terms["consistency/s0"].detach()), out, net

    term, out, _ = consistency(true_inv)
    assert term < 1e-3
    assert torch.isclose(out.total, out.photometric + 0.01 * out.smoothness + 0.5 * out.terms["consistency/s0"])
    assert consistency(true_inv, scale=3.0)[0] == pytest.approx(term, abs=1e-6)
    off = true_inv.clone()
    off[0] *= 1.1
    term_off, out_off, net = consistency(off)
    assert term_off == pytest.approx(term + 0.1 / 2.1, abs=3e-3)
    out_off.total.backward()
    assert float(net.inv_depth.grad[0].abs().sum()) > 0
    moved = T.clone()
    moved[:, 0, 0, 3] += 0.3 * mean  # I1 30 cm further right than it is
    assert consistency(true_inv, moved)[0] > term + 0.01
    assert "consistency/s0" not in compute_losses(batch, _FixedDepth(true_inv), _FixedPoses(T), LossConfig()).terms
    with pytest.raises(ValueError, match="consistency_weight"):
        LossConfig(consistency_weight=-1.0)
