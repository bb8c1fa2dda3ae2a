"""CPU renderer of the synthetic world: one open3d RaycastingScene cast per frame for both cameras.

Rays are generated in the rectified KITTI camera frame with direction ``((u - cx) / fx,
(v - cy) / fy, 1)``, so the ray parameter of a hit is the z-depth. Colour = texture albedo x tint x
Lambertian shading (sun with cast shadows, ambient, sky light); rays that hit nothing see the sky.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from vo.data.synth import materials as mat
from vo.data.synth.world import (
    EDGE_LINE_M,
    KERB_END_M,
    PAVEMENT_END_M,
    ROAD_HALF_WIDTH_M,
    Mesh,
    World,
    lookup_distance,
)

_SHADOW_OFFSET_M = 0.02
_MIN_COS = 0.1
_LOD_BIAS = 0.5  # half a mip level of extra blur: a little optical blur, less aliasing


@dataclass(frozen=True)
class RenderedFrame:
    """A rendered stereo pair: RGB uint8 (H, W, 3) images and float32 (H, W) z-depth in metres (0 = sky)."""

    left: np.ndarray
    right: np.ndarray
    depth_left: np.ndarray
    depth_right: np.ndarray


def _scene(mesh: Mesh) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles.astype(np.uint32)))
    return scene


class Renderer:
    """Renders stereo frames of a :class:`World` for pinhole intrinsics ``K`` at ``width x height``.

    The right camera sits ``baseline`` metres along the left camera's +x axis (KITTI).
    """

    def __init__(self, world: World, K: np.ndarray, width: int, height: int, baseline: float = 0.54) -> None:
        self.world = world
        self.K = np.asarray(K, np.float64)
        self.width, self.height, self.baseline = width, height, baseline
        self.static_scene = _scene(world.static)
        self.mover_scene = None if world.mover is None else _scene(world.mover)
        self._static_table = _pack(world.static)
        self._mover_table = None if world.mover is None else _pack(world.mover)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        self.dirs_cam = np.stack(
            [(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones_like(u)], axis=-1
        ).reshape(-1, 3)
        self.dir_norm = np.tile(np.linalg.norm(self.dirs_cam, axis=1), 2).astype(np.float32)
        self.focal = float(np.sqrt(self.K[0, 0] * self.K[1, 1]))
        self.textures = mat.texture_library()

    def render(self, T_world_cam: np.ndarray, *, T_world_mover: np.ndarray | None = None, gain: float = 1.0) -> RenderedFrame:
        """Render the left (camera 2) and right (camera 3) views of a left-camera pose.

        ``T_world_mover`` places the world's moving object (if any); ``gain`` scales the exposure.
        """
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
        n = len(self.dirs_cam)
        dirs_one = self.dirs_cam @ R.T
        rays = np.empty((2 * n, 6), np.float32)
        rays[:n, :3] = c
        rays[n:, :3] = c + self.baseline * R[:, 0]
        rays[:n, 3:] = dirs_one
        rays[n:, 3:] = dirs_one
        hit = self.static_scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        on_mover = np.zeros(2 * n, bool)
        if self.mover_scene is not None and T_world_mover is not None:
            on_mover, t_mover, prim_mover = self._cast_mover(rays, T_world_mover)
            on_mover &= t_mover < t
            t = np.where(on_mover, t_mover, t)
            prim = np.where(on_mover, prim_mover, prim)
        valid = np.isfinite(t)
        colour = np.empty((2 * n, 3), np.float32)
        sky_dirs = np.flatnonzero(~valid[:n] | ~valid[n:])
        sky = mat.sky_colour(dirs_one[sky_dirs].astype(np.float32))
        colour[sky_dirs], colour[sky_dirs + n] = sky, sky
        idx = np.flatnonzero(valid)
        hit_rays, t_hit, prim_hit, norm_hit = rays[idx], t[idx], prim[idx], self.dir_norm[idx]
        points = hit_rays[:, :3] + hit_rays[:, 3:] * t_hit[:, None]
        mover_hits = np.flatnonzero(on_mover[idx])
        if len(mover_hits) == 0:
            normals, albedo = self._surface(self._static_table, self.world.static.material, points, hit_rays[:, 3:],
                                            t_hit, prim_hit, norm_hit)
        else:
            normals = np.empty((len(idx), 3), np.float32)
            albedo = np.empty((len(idx), 3), np.float32)
            sel = np.flatnonzero(~on_mover[idx])
            normals[sel], albedo[sel] = self._surface(self._static_table, self.world.static.material, points[sel],
                                                      hit_rays[sel, 3:], t_hit[sel], prim_hit[sel], norm_hit[sel])
            sel = mover_hits
            T_mover_world = np.linalg.inv(T_world_mover).astype(np.float32)
            local = points[sel] @ T_mover_world[:3, :3].T + T_mover_world[:3, 3]
            local_dirs = hit_rays[sel, 3:] @ T_mover_world[:3, :3].T
            n_local, albedo[sel] = self._surface(self._mover_table, self.world.mover.material, local, local_dirs,
                                                 t_hit[sel], prim_hit[sel], norm_hit[sel])
            normals[sel] = n_local @ T_world_mover[:3, :3].T.astype(np.float32)
        lit = self._lit(points, normals)
        colour[idx] = albedo * mat.shading(normals, lit)[:, None]
        image = np.clip(colour * np.float32(255.0 * gain) + np.float32(0.5), 0, 255).astype(np.uint8)
        image = image.reshape(2, self.height, self.width, 3)
        depth = np.where(valid, t, np.float32(0.0)).reshape(2, self.height, self.width)
        return RenderedFrame(image[0], image[1], depth[0], depth[1])

    def _cast_mover(self, rays: np.ndarray, T_world_mover: np.ndarray) -> tuple[np.ndarray, ...]:
        T_mover_world = np.linalg.inv(T_world_mover)
        R, c = T_mover_world[:3, :3].astype(np.float32), T_mover_world[:3, 3].astype(np.float32)
        local = np.concatenate([rays[:, :3] @ R.T + c, rays[:, 3:] @ R.T], axis=1)
        hit = self.mover_scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(local)))
        t = hit["t_hit"].numpy()
        return np.isfinite(t), t, hit["primitive_ids"].numpy().astype(np.int64)

    def _lit(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """False where the sun is blocked by static geometry (one occlusion query for all points)."""
        light = mat.LIGHT_DIR.astype(np.float32)
        lit = np.zeros(len(points), bool)
        idx = np.flatnonzero(normals @ light > 0)
        if len(idx):
            rays = np.empty((len(idx), 6), np.float32)
            rays[:, :3] = points[idx] + np.float32(_SHADOW_OFFSET_M) * normals[idx]
            rays[:, 3:] = light
            lit[idx] = ~self.static_scene.test_occlusions(o3d.core.Tensor.from_numpy(rays)).numpy()
        return lit

    def _surface(self, table: np.ndarray, materials: np.ndarray, points: np.ndarray, dirs: np.ndarray, t: np.ndarray,
                 prim: np.ndarray, dir_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normals (N, 3) and albedo x tint (N, 3) of hits (points, dirs in the mesh's frame).

        ``table`` is the mesh's per-triangle (normal, uv map, tint) packed by :func:`_pack`.
        """
        rows = table[prim]
        normals = rows[:, 0:3]
        u = np.einsum("ij,ij->i", rows[:, 3:6], points) + rows[:, 6]
        v = np.einsum("ij,ij->i", rows[:, 7:10], points) + rows[:, 10]
        cos = np.abs(np.einsum("ij,ij->i", normals, dirs)) / dir_norm
        # Pixel footprint on the surface (metres): the ellipse's geometric-mean axis (a compromise
        # between blurring grazing surfaces and aliasing them; mip maps are isotropic).
        footprint = t * dir_norm / np.float32(self.focal) / np.sqrt(np.maximum(cos, np.float32(_MIN_COS)))
        log_fp = np.log2(footprint) + np.float32(_LOD_BIAS)
        material = materials[prim]
        order = np.argsort(material, kind="stable")
        counts = np.bincount(material, minlength=1)
        ends = np.cumsum(counts)
        albedo = np.empty((len(points), 3), np.float32)
        for m in np.flatnonzero(counts):
            idx = order[ends[m] - counts[m] : ends[m]]
            if m == mat.GROUND:
                albedo[idx] = self._ground(points[idx], u[idx], v[idx], footprint[idx], log_fp[idx])
            else:
                tex = self.textures[int(m)]
                albedo[idx] = tex.sample(u[idx], v[idx], log_fp[idx] - np.float32(np.log2(tex.texel_m)))
        return normals, albedo * rows[:, 11:14]

    def _ground(self, points: np.ndarray, u: np.ndarray, v: np.ndarray, footprint: np.ndarray,
                log_fp: np.ndarray) -> np.ndarray:
        """Road, edge lines, kerb, pavement and grass, chosen by the distance to the driven path."""
        d = lookup_distance(self.world.path_map, points[:, 0], points[:, 2])
        width = 2.0 * np.maximum(footprint, np.float32(0.02))

        def step(edge: float) -> np.ndarray:
            return np.clip(0.5 + (d - np.float32(edge)) / width, 0.0, 1.0)[:, None]

        road = self.textures[mat.ASPHALT]
        out = road.sample(u, v, log_fp - np.float32(np.log2(road.texel_m)))
        line = step(EDGE_LINE_M[0]) * (1.0 - step(EDGE_LINE_M[1]))
        out += line * (np.float32(0.85) * (0.9 + 0.3 * out) - out)
        for edge, m in ((ROAD_HALF_WIDTH_M, mat.KERB), (KERB_END_M, mat.PAVEMENT), (PAVEMENT_END_M, mat.GRASS)):
            w = step(edge)
            sel = np.flatnonzero(w[:, 0] > 0)
            if len(sel):
                t = self.textures[m]
                other = t.sample(u[sel], v[sel], log_fp[sel] - np.float32(np.log2(t.texel_m)))
                out[sel] += w[sel] * (other - out[sel])
        return out


def _pack(mesh: Mesh) -> np.ndarray:
    """Per-triangle float32 (T, 14) table: normal (3), u map (4), v map (4), tint (3)."""
    return np.ascontiguousarray(
        np.concatenate([mesh.normals, mesh.uv_affine.reshape(-1, 8), mesh.tint], axis=1), dtype=np.float32
    )
