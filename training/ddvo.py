"""Differentiable direct visual odometry (DDVO, paper section 3), batched.

Inverse-compositional Gauss-Newton on a coarse-to-fine pyramid with a fixed number of
iterations per level, so the whole solve is one differentiable torch graph: the gradient of a
loss on the returned pose reaches the reference inverse depth through the Jacobian, the 6x6
normal equations and the warps (paper eq. 8). Same conventions as ``vo/dvo.py``: the estimate
is ``T_src_ref`` (reference points to source points), twists are ``(omega, v)``, pixel centres
at integer coordinates.

Per level, with the reference image ``I``, its inverse depth ``d`` and the source image ``I'``:

1. ``J`` = image gradient of ``I`` times the warp derivative ``dW(x; exp(delta), d)/d delta`` at
   ``delta = 0`` (paper eq. 12), computed once per level.
2. Warp ``I'`` by the current ``T_src_ref`` (bilinear ``grid_sample``) and mask out-of-view
   pixels: ``r = M (I'(W(x; T)) - I(x))``; the cost is the mean ``|r|`` over in-view pixels (the
   official code's acceptance cost, and the L1 term of the training loss).
3. ``delta = (J^T M J)^-1 J^T r`` (paper eq. 13, the pseudo-inverse applied through
   ``torch.linalg.solve`` of the normal equations of the in-view pixels, as ``vo/dvo.py``).
4. ``T_src_ref <- T_src_ref exp(-delta)``, i.e. ``T_ref_src <- exp(delta) T_ref_src``: the
   left-multiplicative update of eq. 14 applied to the reference-from-source pose, which is the
   exact inverse-compositional step for a Jacobian taken at the reference.
5. Accept or reject, per pair (``torch.where``, so the batch stays one graph): a step is kept only
   if it lowers the cost and leaves at least ``min_in_view`` of the pixels in view; after the
   first rejected step a pair keeps its last accepted pose for the rest of the level (as the
   official code and ``vo/dvo.py`` do). So the cost at every level never rises above the cost of
   the pose the level started from. Judging the Gauss-Newton (least-squares) step by the mean
   absolute residual also stops the drift along a nearly unobservable direction (rotation about
   x against translation along y when the inverse depth is almost constant, as from a young
   Depth-CNN) that a few large residuals would otherwise pay for.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from training.geometry import (
    intrinsics_pyramid,
    inverse_warp,
    normalized_pixel_rays,
    pyramid,
    se3_exp,
)

_MIN_SCALE = 1e-30  # floor of the damping scale: a pair with no pixel in view still has a regular 6x6 system


@dataclass(frozen=True)
class DdvoTorchConfig:
    """Settings of the differentiable DVO."""

    levels: int = 5  # pyramid levels, coarse to fine (paper: 5 from identity, 1 in the hybrid)
    iterations: int = 10  # Gauss-Newton iterations per level, at most (a pair stops at its first step that does not lower the cost)
    damping: float = 1e-6  # Tikhonov term on J^T M J relative to its mean diagonal (keeps textureless images solvable)
    min_level_size: int = 8  # coarser levels whose smaller side would fall below this are not used (as vo/dvo.py)
    min_in_view: float = 0.5  # a step that leaves fewer pixels in view is rejected (the official code stops below 0.5)
    differentiable: bool = True  # False: the same DVO, its pose detached before the loss (the supplement's non-differentiable "DVO", EM-style: no gradient reaches the depth through the pose)


def usable_levels(height: int, width: int, config: DdvoTorchConfig) -> int:
    """Pyramid levels used for an image of (height, width): at most ``config.levels``, and no level
    whose smaller side is below ``config.min_level_size`` (the finest level is always used)."""
    levels, h, w = 1, height, width
    while levels < config.levels and min((h + 1) // 2, (w + 1) // 2) >= config.min_level_size:
        h, w = (h + 1) // 2, (w + 1) // 2
        levels += 1
    return levels


@dataclass(frozen=True)
class DdvoOutput:
    """Result of :func:`ddvo_track` for a batch of pairs."""

    T_src_ref: Tensor  # (B, 4, 4) reference-to-source transforms
    in_view_fraction: Tensor  # (B,) fraction of reference pixels in view at the returned pose, finest level (no grad)
    photometric_error: Tensor  # (B,) mean |r| over in-view pixels and channels at the returned pose, finest level (no grad)


def image_gradients(image: Tensor) -> tuple[Tensor, Tensor]:
    """Central differences ``dI/du``, ``dI/dv`` (B, C, H, W) in intensity per pixel.

    Zero on the 1-pixel image border (where no central difference exists), so border pixels take
    no part in the solve, as in ``vo/dvo.py``.
    """
    gu = F.pad(0.5 * (image[..., 1:-1, 2:] - image[..., 1:-1, :-2]), (1, 1, 1, 1))
    gv = F.pad(0.5 * (image[..., 2:, 1:-1] - image[..., :-2, 1:-1]), (1, 1, 1, 1))
    return gu, gv


def warp_jacobian(image: Tensor, inv_depth: Tensor, K: Tensor) -> Tensor:
    """Steepest-descent images ``J`` (B, C * H * W, 6) of the reference (paper eq. 12).

    Row of pixel ``x = (x, y)`` (normalised coordinates), inverse depth ``rho`` and channel ``c``:
    ``fx dI/du [-xy, 1+x^2, -y, rho, 0, -rho x] + fy dI/dv [-(1+y^2), xy, x, 0, rho, -rho y]``,
    the derivative of ``I(<exp(delta) X>)`` at ``delta = 0`` with columns ``(omega, v)``.
    """
    B, C, H, W = image.shape
    rays = normalized_pixel_rays(K, H, W)
    x, y = rays[:, 0], rays[:, 1]
    rho = inv_depth.reshape(B, H * W)
    zero = torch.zeros_like(x)
    jx = torch.stack([-x * y, 1.0 + x * x, -y, rho, zero, -rho * x], dim=-1)
    jy = torch.stack([-(1.0 + y * y), x * y, x, zero, rho, -rho * y], dim=-1)
    gu, gv = image_gradients(image)
    gx = (gu * K[:, 0, 0, None, None, None]).reshape(B, C, H * W, 1)
    gy = (gv * K[:, 1, 1, None, None, None]).reshape(B, C, H * W, 1)
    return (gx * jx[:, None] + gy * jy[:, None]).reshape(B, C * H * W, 6)


def _normal_matrix(J: Tensor, mask: Tensor, damping: float) -> Tensor:
    """``J^T M J`` (B, 6, 6) of the in-view pixels, in float64 (solved in double precision whatever
    the training dtype); ``mask`` (B, C * H * W, 1) is 1 where the pixel is in view."""
    H = ((J * mask).transpose(1, 2) @ J).double()
    scale = H.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(_MIN_SCALE)
    eye = torch.eye(6, dtype=H.dtype, device=H.device)
    return H + (damping * scale)[:, None, None] * eye


@dataclass(frozen=True)
class _Evaluation:
    """Residuals of one pose at one level."""

    residual: Tensor  # (B, C * H * W, 1) masked residual I'(W(x; T)) - I(x)
    mask: Tensor  # (B, C * H * W, 1) in-view mask (no grad)
    cost: Tensor  # (B,) mean absolute residual over in-view pixels and channels (no grad)
    in_view: Tensor  # (B,) fraction of pixels in view (no grad)


def _evaluate(I_src: Tensor, I_ref: Tensor, d: Tensor, T: Tensor, K: Tensor) -> _Evaluation:
    B, C = I_ref.shape[:2]
    warped, mask = inverse_warp(I_src, d, T, K)
    mask = mask.detach()
    r = ((warped - I_ref) * mask).reshape(B, -1, 1)
    count = mask.flatten(1).sum(1)
    with torch.no_grad():
        cost = r.abs().flatten(1).sum(1) / (count * C).clamp_min(1.0)
        cost = torch.where(count > 0, cost, torch.full_like(cost, float("inf")))
    return _Evaluation(residual=r, mask=mask.expand_as(I_ref).reshape(B, -1, 1), cost=cost,
                       in_view=count / mask[0].numel())


def _select(accept: Tensor, new: Tensor, old: Tensor) -> Tensor:
    """``new`` where ``accept`` (B,) else ``old``, broadcast over the trailing dimensions."""
    return torch.where(accept.reshape(-1, *([1] * (new.dim() - 1))), new, old)


def ddvo_track(ref_image: Tensor, ref_inv_depth: Tensor, src_image: Tensor, K: Tensor,
               config: DdvoTorchConfig = DdvoTorchConfig(), T_init: Tensor | None = None) -> DdvoOutput:
    """Estimate ``T_src_ref`` for a batch of (reference, source) pairs by DDVO.

    Args:
        ref_image: (B, C, H, W) reference images (any fixed intensity scale; RGB or gray).
        ref_inv_depth: (B, 1, H, W) reference inverse depth (> 0, e.g. normalised by eq. 7);
            gradients flow back to it.
        src_image: (B, C, H, W) source images, same scale as ``ref_image``.
        K: (B, 3, 3) intrinsics in pixels at (H, W).
        config: levels (fewer for small images, see :func:`usable_levels`), iterations per
            level (at most: a pair stops at its first rejected step), damping, ``min_in_view``.
        T_init: (B, 4, 4) initial ``T_src_ref`` (e.g. from the Pose-CNN); identity if None.

    Returns:
        :class:`DdvoOutput` with ``T_src_ref`` (B, 4, 4).
    """
    B = ref_image.shape[0]
    if T_init is None:
        T = torch.eye(4, dtype=ref_image.dtype, device=ref_image.device).expand(B, 4, 4)
    else:
        T = T_init
    levels = usable_levels(ref_image.shape[-2], ref_image.shape[-1], config)
    refs = pyramid(ref_image, levels)
    depths = pyramid(ref_inv_depth, levels)
    srcs = pyramid(src_image, levels)
    Ks = intrinsics_pyramid(K, levels)
    for level in reversed(range(levels)):
        I_ref, d, I_src, K_l = refs[level], depths[level], srcs[level], Ks[level]
        J = warp_jacobian(I_ref, d, K_l)
        current = _evaluate(I_src, I_ref, d, T, K_l)
        active = current.in_view >= config.min_in_view
        for _ in range(config.iterations):
            H = _normal_matrix(J, current.mask, config.damping)
            g = (J.transpose(1, 2) @ current.residual).double()
            delta = torch.linalg.solve(H, g)[..., 0].to(T.dtype)
            delta = torch.where(active[:, None], delta, torch.zeros_like(delta))
            T_new = T @ se3_exp(-delta)
            trial = _evaluate(I_src, I_ref, d, T_new, K_l)
            accept = active & (trial.cost < current.cost) & (trial.in_view >= config.min_in_view)
            T = _select(accept, T_new, T)
            current = _Evaluation(
                residual=_select(accept, trial.residual, current.residual), mask=_select(accept, trial.mask, current.mask),
                cost=_select(accept, trial.cost, current.cost), in_view=_select(accept, trial.in_view, current.in_view),
            )
            active = accept
            if not bool(active.any()):
                break
    return DdvoOutput(T_src_ref=T, in_view_fraction=current.in_view, photometric_error=current.cost)
