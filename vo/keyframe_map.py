"""A bounded point map built from keyframe depth: the source of ``map.ply`` and the viewer's map."""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d

log = logging.getLogger(__name__)

_MAX_VOXELS_PER_AXIS = 2**31 - 1


class KeyframeMap:
    """World points and colours of keyframes, voxel-downsampled (open3d) and capped in size.

    Memory is bounded by ``max_points``: whenever the map passes it after downsampling, the voxel
    edge doubles and the map is downsampled again, so long sequences keep a coarser map rather
    than a bigger one. The edge also doubles when the map spans more voxels than open3d can index
    (int32 per axis), so that a few points far out cannot stop a run.

    Args:
        voxel_size: voxel edge in world units (> 0).
        max_points: the cap.
    """

    def __init__(self, *, voxel_size: float, max_points: int = 200_000) -> None:
        if voxel_size <= 0:
            raise ValueError(f"voxel_size must be positive, got {voxel_size}")
        self.voxel_size = voxel_size
        self.max_points = max_points
        self._points = np.zeros((0, 3))
        self._colors = np.zeros((0, 3))
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_count = 0

    def __len__(self) -> int:
        return len(self._points) + self._pending_count

    def add(self, points_xyz: np.ndarray, colors: np.ndarray) -> None:
        """Add world points (N, 3) with uint8 RGB colours (N, 3); non-finite points are dropped.

        Large batches are taken in chunks, downsampling between them, so the working memory
        stays proportional to ``max_points`` and not to N.
        """
        points_xyz = np.asarray(points_xyz).reshape(-1, 3)
        colors = np.asarray(colors).reshape(-1, 3)
        chunk = max(1, self.max_points // 4)
        for start in range(0, len(points_xyz), chunk):
            p = points_xyz[start:start + chunk].astype(np.float64)
            keep = np.isfinite(p).all(axis=1)
            if not keep.any():
                continue
            self._pending.append((p[keep], colors[start:start + chunk][keep].astype(np.float64) / 255.0))
            self._pending_count += int(keep.sum())
            if self._pending_count >= chunk:
                self._compact()

    def _compact(self) -> None:
        if not self._pending:
            return
        points = np.concatenate([self._points, *(p for p, _ in self._pending)])
        colors = np.concatenate([self._colors, *(c for _, c in self._pending)])
        self._pending, self._pending_count = [], 0
        extent = float(np.max(points.max(axis=0) - points.min(axis=0)))
        while extent / self.voxel_size >= _MAX_VOXELS_PER_AXIS:  # open3d indexes voxels with int32
            self.voxel_size *= 2.0
            log.warning("map spans %.4g units (a point far out?): voxel size doubled to %.4g", extent, self.voxel_size)
        cloud = self._cloud(points, colors).voxel_down_sample(self.voxel_size)
        while len(cloud.points) > self.max_points:
            self.voxel_size *= 2.0
            log.info("map over %d points, voxel size doubled to %.4g", self.max_points, self.voxel_size)
            cloud = cloud.voxel_down_sample(self.voxel_size)
        self._points, self._colors = np.asarray(cloud.points), np.asarray(cloud.colors)

    @staticmethod
    def _cloud(points: np.ndarray, colors: np.ndarray) -> o3d.geometry.PointCloud:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        cloud.colors = o3d.utility.Vector3dVector(colors)
        return cloud

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """The downsampled map: world points (M, 3) float64 and uint8 RGB colours (M, 3)."""
        self._compact()
        return self._points.copy(), np.clip(np.round(self._colors * 255), 0, 255).astype(np.uint8)

    def point_cloud(self) -> o3d.geometry.PointCloud:
        """The downsampled map as an open3d point cloud (for writing ``map.ply``)."""
        self._compact()
        return self._cloud(self._points, self._colors)
