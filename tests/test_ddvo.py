"""Differentiable DVO (training/ddvo.py): pose recovery, batching, gradients, agreement with vo/dvo.py."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dvo_scene import K_416, PlaneWorld

from training.ddvo import DdvoTorchConfig, ddvo_track, usable_levels
from training.geometry import inverse_warp, normalized_pixel_rays, se3_exp
from training.losses import photometric_loss
from vo.dvo import DvoConfig, estimate_relative_pose
from vo.geometry import orthonormalize, resize_intrinsics, so3_log
from vo.geometry import se3_exp as se3_exp_np
from vo.geometry import se3_inverse as se3_inverse_np

SIZE = (208, 64)  # (W, H)
K_SMALL = resize_intrinsics(K_416, (416, 128), SIZE)
XI_TRUE = np.array([0.004, -0.012, 0.003, 0.03, -0.01, 0.35])  # (omega, v) of T_src_ref: 0.35 m forward, ~0.7 deg


def render_pair(xi: np.ndarray, seed: int = 3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ref gray 0..255, ref depth m, src gray, T_src_ref) of the ray-cast corridor at 208x64."""
    world = PlaneWorld(seed=seed)
    T_src_ref = se3_exp_np(xi)
    ref, depth = world.render(np.eye(4), K_SMALL, SIZE)
    src, _ = world.render(se3_inverse_np(T_src_ref), K_SMALL, SIZE)
    return ref, depth, src, T_src_ref


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation error, rotation error in degrees) of ``T_gt^-1 T_est``.

    The angle comes from the log of the orthonormalised rotation, not from ``arccos`` of the trace,
    which cannot resolve angles below ~0.03 degrees in float32-rounded matrices.
    """
    E = se3_inverse_np(T_gt) @ T_est
    angle = np.linalg.norm(so3_log(orthonormalize(E[:3, :3])))
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(angle))


def as_tensor(image: np.ndarray) -> torch.Tensor:
    return torch.tensor(image, dtype=torch.float64)[None, None]


@pytest.fixture(scope="module")
def pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    return render_pair(XI_TRUE)


def track(ref, depth, src, config=None, T_init=None, dtype=torch.float64):
    config = DdvoTorchConfig() if config is None else config
    out = ddvo_track(as_tensor(ref).to(dtype), 1.0 / as_tensor(depth).to(dtype), as_tensor(src).to(dtype),
                     torch.tensor(K_SMALL, dtype=dtype)[None], config, T_init)
    return out


def test_recovers_known_pose_from_identity(pair):
    ref, depth, src, T_gt = pair
    before = pose_error(np.eye(4), T_gt)
    out = track(ref, depth, src, DdvoTorchConfig(levels=5, iterations=10))
    t_err, r_err = pose_error(out.T_src_ref[0].numpy(), T_gt)
    assert before[0] > 0.3
    assert t_err < 0.006 and r_err < 0.05, (t_err, r_err)
    assert float(out.in_view_fraction[0]) > 0.8
    at_identity = track(ref, depth, src, DdvoTorchConfig(levels=1, iterations=0))
    assert float(out.photometric_error[0]) < 0.3 * float(at_identity.photometric_error[0])


def test_float32_matches_float64(pair):
    ref, depth, src, _ = pair
    T64 = track(ref, depth, src).T_src_ref[0].numpy()
    T32 = track(ref, depth, src, dtype=torch.float32).T_src_ref[0].double().numpy()
    t_diff, r_diff = pose_error(T32, T64)
    assert t_diff < 1e-3 and r_diff < 0.01


def test_finest_level_from_close_initial_pose(pair):
    """The hybrid mode: one level, initialised near the answer (as a Pose-CNN would)."""
    ref, depth, src, T_gt = pair
    T_init = torch.tensor(T_gt @ se3_exp_np([0.002, -0.003, 0.001, 0.02, 0.01, -0.05]))[None]
    out = track(ref, depth, src, DdvoTorchConfig(levels=1, iterations=10), T_init=T_init)
    t_err, r_err = pose_error(out.T_src_ref[0].numpy(), T_gt)
    assert t_err < 0.006 and r_err < 0.05, (t_err, r_err)


def _mean_abs_residual(src: torch.Tensor, ref: torch.Tensor, inv_depth: torch.Tensor, T: torch.Tensor,
                       K: torch.Tensor) -> torch.Tensor:
    """(B,) the cost by which DDVO accepts a step: mean absolute residual over in-view pixels."""
    warped, mask = inverse_warp(src, inv_depth, T, K)
    return ((warped - ref) * mask).abs().flatten(1).sum(1) / mask.flatten(1).sum(1)


def test_refinement_never_raises_the_cost_it_optimises(pair):
    """From a given pose, one level (the hybrid mode): every pair ends at a cost no higher than its
    initial one, including pairs where plain Gauss-Newton diverges.

    A source with 2.5x the reference's contrast (an exposure change) makes the inverse-compositional
    step, scaled by the reference gradient, about 2.5x too long, so plain iterations overshoot and
    the cost grows (by 10-20 % here before steps were accepted only when they lower it)."""
    ref, depth, src, T_gt = pair
    ref_t, d = as_tensor(ref), 1.0 / as_tensor(depth)
    src_t = as_tensor(src)
    high_contrast = src_t.mean() + 2.5 * (src_t - src_t.mean())
    near = torch.tensor(T_gt @ se3_exp_np([0.002, -0.003, 0.001, 0.02, 0.01, -0.05]))
    srcs = torch.cat([src_t, high_contrast, high_contrast])
    T_init = torch.stack([near, near, torch.tensor(T_gt)])
    refs, depths, K = ref_t.expand(3, -1, -1, -1), d.expand(3, -1, -1, -1), torch.tensor(K_SMALL)[None].expand(3, 3, 3)
    out = ddvo_track(refs, depths, srcs, K, DdvoTorchConfig(levels=1, iterations=10), T_init)
    before = _mean_abs_residual(srcs, refs, depths, T_init, K)
    after = _mean_abs_residual(srcs, refs, depths, out.T_src_ref, K)
    assert bool((after <= before).all()), (before, after)
    torch.testing.assert_close(out.photometric_error, after.to(out.photometric_error.dtype))
    assert float(after[0]) < 0.8 * float(before[0])  # a normal pair is still refined
    t_err, r_err = pose_error(out.T_src_ref[0].numpy(), T_gt)
    assert t_err < 0.006 and r_err < 0.05, (t_err, r_err)


def test_agrees_with_numpy_dvo(pair):
    """Same pair, same estimator (plain least squares on every pixel): the same pose."""
    ref, depth, src, T_gt = pair
    T_torch = track(ref, depth, src, DdvoTorchConfig(levels=5, iterations=20)).T_src_ref[0].numpy()
    result = estimate_relative_pose(ref, depth, src, K_SMALL,
                                    DvoConfig(huber_delta=0.0, pixel_fraction=1.0, convergence=1e-8, max_iterations=50,
                                              max_depth_gradient=0.0))
    assert result.success
    t_diff, r_diff = pose_error(T_torch, result.T_cur_ref)
    assert t_diff < 2e-5 and r_diff < 2e-4, (t_diff, r_diff)
    # Both are ~1 % of the motion away from the truth (rendering vs bilinear sampling).
    assert pose_error(result.T_cur_ref, T_gt)[0] < 0.006


def test_batch_equals_single_runs():
    xis = [XI_TRUE, np.array([-0.01, 0.02, 0.0, -0.05, 0.02, 0.25]), np.array([0.0, 0.005, -0.004, 0.1, 0.0, 0.3])]
    pairs = [render_pair(xi, seed=s) for s, xi in enumerate(xis)]
    refs = torch.cat([as_tensor(p[0]) for p in pairs])
    inv_depths = torch.cat([1.0 / as_tensor(p[1]) for p in pairs])
    srcs = torch.cat([as_tensor(p[2]) for p in pairs])
    K = torch.tensor(K_SMALL)[None].expand(3, 3, 3)
    config = DdvoTorchConfig(levels=4, iterations=5)
    batched = ddvo_track(refs, inv_depths, srcs, K, config).T_src_ref
    for i in range(3):
        single = ddvo_track(refs[i:i + 1], inv_depths[i:i + 1], srcs[i:i + 1], K[i:i + 1], config).T_src_ref
        torch.testing.assert_close(batched[i:i + 1], single, rtol=0, atol=1e-10)
    errors = [pose_error(batched[i].numpy(), p[3])[0] for i, p in enumerate(pairs)]
    assert max(errors) < 0.02


def test_usable_levels_stop_at_min_size():
    assert usable_levels(128, 416, DdvoTorchConfig(levels=5)) == 5  # 8 x 26 coarsest
    assert usable_levels(64, 208, DdvoTorchConfig(levels=5)) == 4
    assert usable_levels(64, 208, DdvoTorchConfig(levels=1)) == 1


def _plane_pair(K: torch.Tensor, H: int, W: int, T_src_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(ref image, ref inverse depth, src image) (1, 1, H, W) float64 of a slanted plane with a smooth texture."""
    n, c = torch.tensor([0.2, -0.3, 1.0], dtype=torch.float64), 3.0  # plane n . X = c, reference frame

    def render(T_cam_ref: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        T_ref_cam = torch.linalg.inv(T_cam_ref)[0]
        dirs = T_ref_cam[:3, :3] @ normalized_pixel_rays(K, H, W)[0]
        s = (c - n @ T_ref_cam[:3, 3]) / (n @ dirs)  # ray parameter = z-depth in the camera
        X = T_ref_cam[:3, 3, None] + dirs * s
        tex = 0.5 + 0.2 * torch.sin(2.1 * X[0] + 0.7 * X[1]) + 0.15 * torch.cos(1.3 * X[1] - 1.9 * X[0] + 0.5)
        return tex.reshape(1, 1, H, W), (1.0 / s).reshape(1, 1, H, W)

    ref, inv_depth = render(torch.eye(4, dtype=torch.float64)[None])
    src, _ = render(T_src_ref)
    return ref, inv_depth, src


def test_gradcheck_through_ddvo():
    """float64 gradcheck of the pose w.r.t. the reference inverse depth (2 levels x 3 iterations).

    ``fast_mode`` compares the analytic and numerical derivative along random directions (the
    full Jacobian check takes ~20 s here); the directional test below checks a realistic size.
    """
    H, W = 12, 16
    K = torch.tensor([[12.0, 0.0, 7.5], [0.0, 12.0, 5.5], [0.0, 0.0, 1.0]], dtype=torch.float64)[None]
    T_true = se3_exp(torch.tensor([[0.01, -0.02, 0.01, 0.03, 0.02, 0.05]], dtype=torch.float64))
    ref, inv_depth, src = _plane_pair(K, H, W, T_true)
    config = DdvoTorchConfig(levels=2, iterations=3, min_level_size=4)

    def pose_of(d: torch.Tensor) -> torch.Tensor:
        return ddvo_track(ref, d, src, K, config).T_src_ref[:, :3, :]

    assert float((pose_of(inv_depth) - T_true[:, :3]).abs().max()) < 0.05  # converged near the truth
    d = inv_depth.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(pose_of, (d,), eps=1e-6, atol=1e-7, rtol=1e-5, fast_mode=True)


def test_depth_gradient_through_pose_matches_finite_differences(pair):
    """d loss / d depth through the DDVO pose only (the warp uses detached depth): eq. 8's second term."""
    ref, depth, src, _ = pair
    ref_t, src_t = as_tensor(ref) / 255.0, as_tensor(src) / 255.0
    K = torch.tensor(K_SMALL)[None]
    config = DdvoTorchConfig(levels=2, iterations=4)
    base = 1.0 / as_tensor(depth)
    # A wrong depth (scaled, with a ramp) so the pose, and hence the loss, depends on it.
    _, v = torch.meshgrid(torch.arange(64.0, dtype=torch.float64), torch.arange(208.0, dtype=torch.float64), indexing="ij")
    inv_depth0 = base * (0.8 + 0.004 * v)[None, None]

    def loss_of(d: torch.Tensor) -> torch.Tensor:
        T = ddvo_track(ref_t, d, src_t, K, config).T_src_ref
        warped, mask = inverse_warp(src_t, inv_depth0, T, K)
        return photometric_loss(warped, ref_t, mask).sum()

    d = inv_depth0.clone().requires_grad_(True)
    loss_of(d).backward()
    grad = d.grad
    assert grad.abs().sum() > 0 and torch.isfinite(grad).all()
    direction = torch.tensor(np.random.default_rng(1).normal(size=grad.shape)) * inv_depth0
    eps = 1e-6  # float64: truncation error ~1e-7 relative here, round-off far below
    with torch.no_grad():
        fd = (loss_of(inv_depth0 + eps * direction) - loss_of(inv_depth0 - eps * direction)) / (2 * eps)
    analytic = (grad * direction).sum()
    assert abs(float(fd)) > 1e-6
    assert abs(float(analytic - fd)) < 1e-4 * abs(float(fd)) + 1e-9, (float(analytic), float(fd))


def test_identity_when_images_equal(pair):
    ref, depth, _, _ = pair
    out = track(ref, depth, ref, DdvoTorchConfig(levels=3, iterations=3))
    torch.testing.assert_close(out.T_src_ref[0], torch.eye(4, dtype=torch.float64), rtol=0, atol=1e-9)
