"""Depth scale: keyframe-to-keyframe alignment and metric scale from the ground plane.

Predicted (monocular) depth has an arbitrary scale per frame. ``align_depth_scale`` finds the
factor that brings a new keyframe's depth to the scale of the previous keyframe's geometry;
``ground_plane_height`` fits the road plane so that a known camera height fixes metres.
Camera frame: x right, y down, z forward (the ground is at +y).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from vo.geometry import project, strided_intrinsics, transform_points, unproject

logger = logging.getLogger(__name__)


def align_depth_scale(
    ref_depth: np.ndarray,
    T_cur_ref: np.ndarray,
    cur_depth: np.ndarray,
    K: np.ndarray,
    *,
    stride: int = 2,
    min_pixels: int = 100,
) -> float | None:
    """Factor ``s`` such that ``s * cur_depth`` agrees with the reference geometry, or None.

    The reference keyframe's points (``ref_depth``, already in trajectory units) are moved into
    the current camera with ``T_cur_ref`` (same units) and projected; where they land on a valid
    current depth pixel, ``z_projected / cur_depth`` is one sample of ``s``. A z-buffer keeps the
    nearest point per current pixel (occluded points would vote for a wrong scale); the result is
    the median of the samples after one pass of outlier rejection (ratios more than 30 % from the
    first median dropped). None when fewer than ``min_pixels`` pixels are co-visible.

    Args:
        ref_depth, cur_depth: (H, W) z-depth, 0 or non-finite = invalid.
        T_cur_ref: 4x4, reference camera to current camera.
        K: 3x3 intrinsics shared by both images.
        stride: subsampling of the reference pixels.
    """
    H, W = cur_depth.shape
    pts = unproject(ref_depth[::stride, ::stride], strided_intrinsics(K, stride)).reshape(-1, 3)
    valid = np.isfinite(pts[:, 2]) & (pts[:, 2] > 0)
    X = transform_points(T_cur_ref, pts[valid])
    uv, z = project(X, K)
    u = np.rint(uv[:, 0])
    v = np.rint(uv[:, 1])
    inside = np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0)
    pix = v[inside].astype(np.int64) * W + u[inside].astype(np.int64)
    z = z[inside]
    order = np.argsort(z, kind="stable")
    pix, first = np.unique(pix[order], return_index=True)
    z = z[order][first]
    d = cur_depth.ravel()[pix]
    ok = np.isfinite(d) & (d > 0)
    if np.count_nonzero(ok) < min_pixels:
        return None
    ratio = z[ok] / d[ok]
    s = float(np.median(ratio))
    close = np.abs(ratio / s - 1.0) < 0.3
    if np.count_nonzero(close) >= min_pixels:
        s = float(np.median(ratio[close]))
    return s


@dataclass(frozen=True)
class GroundPlane:
    """A plane ``n . X = height`` in the camera frame (``n`` unit, pointing down, ``height`` > 0)."""

    normal: np.ndarray
    height: float
    inlier_fraction: float


def ground_plane_height(
    depth: np.ndarray,
    K: np.ndarray,
    *,
    max_tilt_deg: float = 20.0,
    inlier_threshold: float = 0.01,
    min_inlier_fraction: float = 0.2,
    iterations: int = 300,
    stride: int = 2,
    seed: int = 0,
) -> GroundPlane | None:
    """RANSAC fit of the ground plane in a depth map, or None when no plausible plane is found.

    Candidates are the points of the lower half of the image that lie below the camera
    (``y > 0``). Hypotheses are planes through 3 random candidates whose normal is within
    ``max_tilt_deg`` of the camera's down axis (a plain largest-plane RANSAC, e.g. Open3D's
    ``segment_plane``, would happily return a wall); the plane with the most inliers (distance
    below ``inlier_threshold`` times the candidates' median depth, so the test is unit-free) is
    refined by a least-squares fit (SVD) to its inliers.

    Args:
        depth: (H, W) z-depth, any unit (the height comes out in that unit); 0 = invalid.
        K: 3x3 intrinsics at the depth's size.
    """
    H, _ = depth.shape
    pts = unproject(depth, K)[H // 2 :: stride, ::stride].reshape(-1, 3)
    pts = pts[np.isfinite(pts[:, 2]) & (pts[:, 2] > 0) & (pts[:, 1] > 0)]
    if len(pts) < 50:
        return None
    threshold = inlier_threshold * float(np.median(pts[:, 2]))
    rng = np.random.default_rng(seed)
    tri = pts[rng.integers(0, len(pts), size=(iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norms = np.linalg.norm(normals, axis=1)
    keep = norms > 1e-12
    normals = normals[keep] / norms[keep, None]
    normals *= np.sign(normals[:, 1:2] + 1e-300)
    offsets = np.einsum("ij,ij->i", normals, tri[keep, 0])
    plausible = (normals[:, 1] > np.cos(np.radians(max_tilt_deg))) & (offsets > 0)
    if not np.any(plausible):
        return None
    normals, offsets = normals[plausible], offsets[plausible]
    counts = (np.abs(pts @ normals.T - offsets) < threshold).sum(axis=0)
    best = int(np.argmax(counts))
    inliers = pts[np.abs(pts @ normals[best] - offsets[best]) < threshold]
    if len(inliers) < min_inlier_fraction * len(pts) or len(inliers) < 3:
        return None
    centroid = inliers.mean(axis=0)
    normal = np.linalg.svd(inliers - centroid, full_matrices=False)[2][-1]
    normal *= np.sign(normal[1] + 1e-300)
    height = float(normal @ centroid)
    if height <= 0 or normal[1] < np.cos(np.radians(max_tilt_deg)):
        return None
    return GroundPlane(normal=normal, height=height, inlier_fraction=len(inliers) / len(pts))
