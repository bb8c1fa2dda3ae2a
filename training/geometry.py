"""Torch versions of the few geometry operations training needs (batched, differentiable).

Same conventions as :mod:`vo.geometry`: poses are 4x4 ``T_a_b`` (``X_a = T_a_b X_b``), twists are
``xi = (omega, v)`` with the rotation first, KITTI camera frame (x right, y down, z forward) and
pixel centres at integer coordinates. Sampling uses ``grid_sample(align_corners=True)`` with
``x_norm = 2 u / (W - 1) - 1``, which puts the centres of the first and last pixels at -1 and +1:
exactly the integer-centre convention.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

_SMALL_ANGLE2 = 1e-8


def skew(w: Tensor) -> Tensor:
    """Cross-product matrices ``[w]x`` (..., 3, 3) of vectors (..., 3)."""
    zero = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    rows = [
        torch.stack([zero, -wz, wy], dim=-1),
        torch.stack([wz, zero, -wx], dim=-1),
        torch.stack([-wy, wx, zero], dim=-1),
    ]
    return torch.stack(rows, dim=-2)


def se3_exp(xi: Tensor) -> Tensor:
    """4x4 transforms (..., 4, 4) of twists ``xi = (omega, v)`` (..., 6); exact exp of se(3).

    Rotation by Rodrigues' formula (paper eq. 9), translation ``V(omega) v``. Taylor series near
    zero rotation keep the value and its gradient finite at the identity.
    """
    omega, v = xi[..., :3], xi[..., 3:]
    theta2 = (omega * omega).sum(-1, keepdim=True)[..., None]
    small = theta2 < _SMALL_ANGLE2
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = theta2_safe.sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta2_safe)
    c = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - torch.sin(theta)) / (theta2_safe * theta))
    W = skew(omega)
    WW = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(W)
    R = eye + a * W + b * WW
    V = eye + b * W + c * WW
    t = (V @ v[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], dim=-1)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def se3_inverse(T: Tensor) -> Tensor:
    """Inverse (..., 4, 4) of rigid transforms (..., 4, 4)."""
    R_t = T[..., :3, :3].transpose(-1, -2)
    t = -(R_t @ T[..., :3, 3:])
    top = torch.cat([R_t, t], dim=-1)
    return torch.cat([top, T[..., 3:, :]], dim=-2)


def scale_intrinsics(K: Tensor, sx: float, sy: float) -> Tensor:
    """Intrinsics (..., 3, 3) of images resized by ``sx``, ``sy`` (``u' = (u + 0.5) s - 0.5``).

    Same convention as :func:`vo.geometry.scale_intrinsics`; for a 2x2 average pool (also with
    a trailing odd row or column) ``s = 0.5``.
    """
    scale = torch.tensor([sx, sy, 1.0], dtype=K.dtype, device=K.device)
    offset = torch.tensor([0.5 * (sx - 1.0), 0.5 * (sy - 1.0), 0.0], dtype=K.dtype, device=K.device)
    out = K * scale[:, None]
    return torch.cat([out[..., :, :2], out[..., :, 2:] + offset[:, None]], dim=-1)


def normalized_pixel_rays(K: Tensor, height: int, width: int) -> Tensor:
    """``K^-1 (u, v, 1)`` of every pixel centre: (B, 3, H * W) rays with z = 1."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=K.dtype, device=K.device),
        torch.arange(width, dtype=K.dtype, device=K.device),
        indexing="ij",
    )
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    cx, cy = K[:, 0, 2, None], K[:, 1, 2, None]
    x = (u.reshape(1, -1) - cx) / fx
    y = (v.reshape(1, -1) - cy) / fy
    return torch.stack([x, y, torch.ones_like(x)], dim=1)


def project_inverse_depth(inv_depth: Tensor, T_src_ref: Tensor, K: Tensor,
                          min_z: float = 1e-6) -> tuple[Tensor, Tensor, Tensor]:
    """Pixel coordinates in the source image of every reference pixel (paper eq. 9-10).

    ``x' = <R x~ + d t>`` with ``x~ = K^-1 (u, v, 1)`` and ``d`` the reference inverse depth, so
    zero inverse depth (infinity) is handled without dividing by it.

    Args:
        inv_depth: (B, 1, H, W) reference inverse depth (> 0).
        T_src_ref: (B, 4, 4) reference-to-source transforms.
        K: (B, 3, 3) intrinsics at (H, W), shared by both images.
        min_z: smallest ``z`` of ``R x~ + d t`` (``z_src * d``) counted as in front of the camera.

    Returns:
        ``u`` (B, H, W) and ``v`` (B, H, W) source pixel coordinates, and ``in_front`` (B, H, W)
        bool (the point lies in front of the source camera).
    """
    u, v, _, in_front = _project(inv_depth, T_src_ref, K, min_z)
    return u, v, in_front


def project_with_inverse_depth(inv_depth: Tensor, T_src_ref: Tensor, K: Tensor,
                               min_z: float = 1e-6) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """:func:`project_inverse_depth`, and also each reference point's inverse depth in the
    source camera, ``d / z`` with ``z = <R x~ + d t>_z`` (B, H, W; 1 where not in front).

    The geometric consistency term compares it with the source's own predicted inverse depth
    at ``(u, v)``.
    """
    u, v, z, in_front = _project(inv_depth, T_src_ref, K, min_z)
    inv_src = torch.where(in_front, inv_depth.reshape(z.shape) / z, torch.ones_like(z))
    return u, v, inv_src, in_front


def _project(inv_depth: Tensor, T_src_ref: Tensor, K: Tensor, min_z: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``u``, ``v``, ``z`` of ``R x~ + d t`` (1 where not in front) and ``in_front``, all (B, H, W)."""
    B, _, H, W = inv_depth.shape
    rays = normalized_pixel_rays(K, H, W)
    R, t = T_src_ref[:, :3, :3], T_src_ref[:, :3, 3:]
    p = R @ rays + inv_depth.reshape(B, 1, H * W) * t
    z = p[:, 2]
    in_front = z > min_z
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    u = K[:, 0, 0, None] * p[:, 0] / z_safe + K[:, 0, 2, None]
    v = K[:, 1, 1, None] * p[:, 1] / z_safe + K[:, 1, 2, None]
    return u.reshape(B, H, W), v.reshape(B, H, W), z_safe.reshape(B, H, W), in_front.reshape(B, H, W)


def sample_image(image: Tensor, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """Bilinear samples (B, C, H', W') of ``image`` (B, C, H, W) at pixel coordinates (B, H', W').

    Returns the samples (zero outside) and the in-view mask (B, 1, H', W'), float, 1 where the
    sample point lies inside the image (``0 <= u <= W - 1``, ``0 <= v <= H - 1``).
    """
    H, W = image.shape[-2:]
    grid = torch.stack([2.0 * u / (W - 1) - 1.0, 2.0 * v / (H - 1) - 1.0], dim=-1)
    sampled = F.grid_sample(image, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
    return sampled, inside[:, None].to(image.dtype)


def inverse_warp(src: Tensor, inv_depth_ref: Tensor, T_src_ref: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
    """The source image seen from the reference camera: ``src(W(x; T_src_ref, d))``.

    Args:
        src: (B, C, H, W) source image.
        inv_depth_ref: (B, 1, H, W) inverse depth of the reference image.
        T_src_ref: (B, 4, 4) reference-to-source transform.
        K: (B, 3, 3) intrinsics at (H, W) (both images share the camera).

    Returns:
        The warped image (B, C, H, W) and the valid mask (B, 1, H, W): in view and in front.
    """
    u, v, in_front = project_inverse_depth(inv_depth_ref, T_src_ref, K)
    warped, inside = sample_image(src, u, v)
    return warped, inside * in_front[:, None].to(src.dtype)


def downsample2(x: Tensor) -> Tensor:
    """2x2 average pool (B, C, H, W) -> (B, C, ceil(H/2), ceil(W/2)).

    A trailing odd row or column is averaged with itself (replicate padding), which keeps the
    pixel-centre relation ``u' = (u + 0.5) / 2 - 0.5`` of :func:`scale_intrinsics` with 0.5.
    """
    return F.avg_pool2d(x, kernel_size=2, stride=2, ceil_mode=True)


def pyramid(x: Tensor, levels: int) -> list[Tensor]:
    """``levels`` images, finest (``x``) first, each a :func:`downsample2` of the previous one."""
    out = [x]
    for _ in range(levels - 1):
        out.append(downsample2(out[-1]))
    return out


def intrinsics_pyramid(K: Tensor, levels: int) -> list[Tensor]:
    """Intrinsics matching :func:`pyramid` (each level scaled by 0.5)."""
    out = [K]
    for _ in range(levels - 1):
        out.append(scale_intrinsics(out[-1], 0.5, 0.5))
    return out
