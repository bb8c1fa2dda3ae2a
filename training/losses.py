"""Training losses of paper section 4 and the inverse-depth normalisation of section 2.1.

All functions are batched and return one value per image (B,), so callers decide how to reduce.
Images are in [0, 1]; inverse depths are (B, 1, H, W).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

SSIM_C1 = 0.01**2  # Godard et al.'s constants for images in [0, 1]
SSIM_C2 = 0.03**2
NORMALIZATIONS = ("image", "triplet")
TRIPLET_TARGET_MEAN = 10.0  # the official code rescales a triplet's mean inverse depth to 10
SCALE_ANCHOR_TARGET = 5.01  # the Depth-CNN's 10 sigmoid(0) + 0.01: the middle of its output range, steepest slope


def normalize_inverse_depth(inv_depths: list[Tensor], variant: str = "image") -> list[Tensor]:
    """Scale-normalised inverse depths ``eta(d)`` (paper eq. 7).

    Args:
        inv_depths: pyramid of (B, F, 1, h, w) inverse depths (F frames of a sample), finest first.
        variant: ``"image"``: ``eta(d) = N d / sum(d)`` applied to every depth map the loss uses,
            i.e. per frame and per scale (paper eq. 7 on each ``D_i^(k)`` of eq. 15; each mean
            becomes 1), so all scales of a frame share one depth unit and one translation fits
            them all; ``"triplet"``: the official code's variant, one scalar per sample from the
            finest scale (the mean over its F frames becomes 10), applied to every scale.

    Returns:
        The pyramid divided by the (not detached) means.

    With ``"image"`` a network whose coarse outputs are a different multiple of its finest output
    (as at initialisation: the scales' sigmoid heads are independent) gets the same normalised
    pyramid as one whose scales agree. With one scalar for all scales the coarse scales would be
    in another unit than the finest one, and a pose fitted to the finest scale (DDVO's, for
    instance) would be wrong for them by that ratio.
    """
    if variant not in NORMALIZATIONS:
        raise ValueError(f"unknown inverse-depth normalisation {variant!r}; expected one of {NORMALIZATIONS}")
    if variant == "image":
        return [d / d.mean(dim=(2, 3, 4), keepdim=True) for d in inv_depths]
    scale = inv_depths[0].mean(dim=(1, 2, 3, 4), keepdim=True) / TRIPLET_TARGET_MEAN
    return [d / scale for d in inv_depths]


def scale_anchor_loss(inv_depths: list[Tensor], target: float = SCALE_ANCHOR_TARGET) -> Tensor:
    """Scale anchor (B,): ``sum_k mean_F log(mean(D) / target)^2`` over the scales of a sample.

    Args:
        inv_depths: pyramid of raw (un-normalised) (B, F, 1, h, w) inverse depths, finest first.
        target: the mean raw inverse depth each depth map is pulled towards.

    The per-image normalisation (eq. 7) makes the appearance and smoothness losses blind to each
    map's raw scale; this term (not in the paper) fixes that free direction at the middle of the
    sigmoid's range, so that it cannot wander into saturation (docs/training.md). It is zero for
    a map whose mean is ``target`` and does not change the normalised maps the losses see.
    """
    parts = [torch.log(d.mean(dim=(2, 3, 4)) / target).square().mean(1) for d in inv_depths]
    return torch.stack(parts).sum(0)


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Per-image mean (B,) of ``values`` (B, C, H, W) over the pixels where ``mask`` (B, 1, H, W) is 1.

    Images with no valid pixel give 0 (their sum is 0 and the count is clamped to 1).
    """
    channels = values.shape[1]
    total = (values * mask).flatten(1).sum(1)
    count = mask.flatten(1).sum(1) * channels
    return total / count.clamp_min(1.0)


def depth_consistency_loss(projected: Tensor, sampled: Tensor, mask: Tensor) -> Tensor:
    """Geometric consistency (B,): masked mean of ``|a - b| / (a + b)`` (Bian et al. 2019, SC-SfMLearner).

    ``projected`` (B, 1, H, W): the reference's inverse depth moved into the source camera;
    ``sampled``: the source's own inverse depth at the same pixels, in the same unit. Both
    positive. 0 where they agree; a source predicted ``c`` times too near gives
    ``|c - 1| / (c + 1)`` everywhere, so the term sees the frames' units, which the per-image
    normalisation (eq. 7) hides from the appearance loss.
    """
    return masked_mean((projected - sampled).abs() / (projected + sampled).clamp_min(1e-12), mask)


def ssim(x: Tensor, y: Tensor) -> Tensor:
    """Single-scale SSIM map (B, C, H, W) with a 3x3 uniform window (Godard et al.), reflect border."""
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def erode_mask(mask: Tensor) -> Tensor:
    """Mask (B, 1, H, W) that is 1 only where the whole 3x3 neighbourhood is valid (image border excluded)."""
    return 1.0 - F.max_pool2d(F.pad(1.0 - mask, (1, 1, 1, 1), value=1.0), 3, 1)


def photometric_loss(warped: Tensor, target: Tensor, mask: Tensor, ssim_weight: float = 0.0) -> Tensor:
    """Appearance dissimilarity (B,) between a warped image and its target (paper section 4).

    ``ssim_weight = 0``: L1 (mean absolute difference over valid pixels and channels). Otherwise
    ``ssim_weight * (1 - SSIM) / 2 + (1 - ssim_weight) * L1``, the SSIM term averaged over pixels
    whose 3x3 window is entirely valid (the paper's finest scale uses 0.85, as Godard et al.).
    """
    l1 = masked_mean((warped - target).abs(), mask)
    if ssim_weight == 0.0:
        return l1
    dssim = ((1.0 - ssim(warped, target)) / 2.0).clamp(0.0, 1.0)
    return ssim_weight * masked_mean(dssim, erode_mask(mask)) + (1.0 - ssim_weight) * l1


def edge_weight(image: Tensor) -> Tensor:
    """``exp(-|laplacian(I)|)`` (B, 1, H, W), the Laplacian (5-point, replicate border) averaged
    over channels in absolute value (paper eq. 16)."""
    kernel = torch.tensor([[0.0, 1.0, 0.0], [1.0, -4.0, 1.0], [0.0, 1.0, 0.0]], dtype=image.dtype, device=image.device)
    channels = image.shape[1]
    padded = F.pad(image, (1, 1, 1, 1), mode="replicate")
    lap = F.conv2d(padded, kernel.expand(channels, 1, 3, 3), groups=channels)
    return torch.exp(-lap.abs().mean(dim=1, keepdim=True))


def smoothness_loss(inv_depth: Tensor, image: Tensor | None = None) -> Tensor:
    """Second-order smoothness (B,) of inverse depth (paper eq. 16).

    ``mean(w |d_xx|) + mean(w |d_xy|) + mean(w |d_yy|)`` with ``w = exp(-|laplacian(I)|)`` taken at
    the centre of each finite-difference stencil (for ``d_xy`` the mean over its 2x2 cell); without
    an image the weight is 1. Affine inverse depth (a plane) costs exactly zero.

    Args:
        inv_depth: (B, 1, H, W) (normalised) inverse depth, H, W >= 3.
        image: (B, C, H, W) image at the same size, or None.
    """
    d = inv_depth
    d_xx = d[..., :, 2:] - 2.0 * d[..., :, 1:-1] + d[..., :, :-2]
    d_yy = d[..., 2:, :] - 2.0 * d[..., 1:-1, :] + d[..., :-2, :]
    d_xy = d[..., 1:, 1:] - d[..., 1:, :-1] - d[..., :-1, 1:] + d[..., :-1, :-1]
    if image is None:
        return d_xx.abs().flatten(1).mean(1) + d_xy.abs().flatten(1).mean(1) + d_yy.abs().flatten(1).mean(1)
    w = edge_weight(image)
    w_xy = F.avg_pool2d(w, 2, 1)
    return (
        (w[..., :, 1:-1] * d_xx.abs()).flatten(1).mean(1)
        + (w_xy * d_xy.abs()).flatten(1).mean(1)
        + (w[..., 1:-1, :] * d_yy.abs()).flatten(1).mean(1)
    )
