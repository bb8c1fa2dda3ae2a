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
from vo.data.synth.appearance import Appearance, apply_camera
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


def _scene(mesh: Mesh, keep: np.ndarray | None = None) -> o3d.t.geometry.RaycastingScene:
    """A ray-casting scene of the mesh's triangles (those where ``keep`` is True, if given)."""
    triangles = mesh.triangles if keep is None else mesh.triangles[keep]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


class Renderer:
    """Renders stereo frames of a :class:`World` for pinhole intrinsics ``K`` at ``width x height``.

    The right camera sits ``baseline`` metres along the left camera's +x axis (KITTI). Where the
    world's path comes back near itself, frames see different views of its static geometry
    (:class:`vo.data.synth.world.Relief`): :meth:`render` takes the frame's index to pick its view
    and keeps the scenes of the last view it used.
    """

    def __init__(self, world: World, K: np.ndarray, width: int, height: int, baseline: float = 0.54,
                 look: Appearance | None = None) -> None:
        self.world = world
        self.look = Appearance() if look is None else look
        self.K = np.asarray(K, np.float64)
        self.width, self.height, self.baseline = width, height, baseline
        self.view = -1
        self._use_view(0)
        self.mover_scene = None if world.mover is None else _scene(world.mover)
        self._mover_table = None if world.mover is None else _pack(world.mover)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        self.dirs_cam = np.stack(
            [(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1], np.ones_like(u)], axis=-1
        ).reshape(-1, 3)
        self.dir_norm = np.tile(np.linalg.norm(self.dirs_cam, axis=1), 2).astype(np.float32)
        self.focal = float(np.sqrt(self.K[0, 0] * self.K[1, 1]))
        self.atlas = mat.texture_atlas(self.look.textures)
        self.textures = self.atlas.textures
        self._classic_light = look is None or self.look == Appearance()
        self._light = (mat.LIGHT_DIR if look is None else self.look.sun_direction).astype(np.float32)

    def _use_view(self, view: int) -> None:
        """Build the ray-casting scenes of one view of the static geometry (unless it is the current one)."""
        if view == self.view:
            return
        mesh = self.world.static_view(view)
        self.static_mesh = mesh
        self.static_scene = _scene(mesh)
        # Sun rays rise at 25-75 degrees (classic: ~53): a ray leaving the ground or an object can only
        # be blocked by ground that climbs faster than it, so ground triangles flatter than the sun
        # (and than 45 degrees: all but the rare step where a path passes over itself) are left out
        # of the shadow scene: same answers, cheaper.
        steepest = min(45.0, self.look.sun_elevation_deg - 1.0)
        casters = (mesh.material != mat.GROUND) | (np.abs(mesh.normals[:, 1]) < np.cos(np.radians(steepest)))
        self.shadow_scene = _scene(mesh, casters) if casters.any() else None
        self._static_table = _pack(mesh)
        self.view = view

    def render(self, T_world_cam: np.ndarray, *, frame: int | None = None, T_world_mover: np.ndarray | None = None,
               gain: float = 1.0, noise_rng: np.random.Generator | None = None) -> RenderedFrame:
        """Render the left (camera 2) and right (camera 3) views of a left-camera pose.

        ``frame`` (the pose's index in the trajectory the world was laid along) picks the view of
        the static geometry; without it, the view of the nearest camera of that trajectory is used.
        ``T_world_mover`` places the world's moving object (if any); ``gain`` scales the exposure.
        ``noise_rng`` draws the look's sensor noise (none without it).
        """
        self._use_view(self.world.view_index(frame, T_world_cam))
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
        n = len(self.dirs_cam)
        dirs_one = self.dirs_cam @ R.T
        rays = np.empty((2 * n, 6), np.float32)
        rays[:n, :3] = c
        rays[n:, :3] = c + self.baseline * R[:, 0]
        rays[:n, 3:] = dirs_one
        rays[n:, 3:] = rays[:n, 3:]
        hit = self.static_scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy()
        on_mover = None
        if self.mover_scene is not None and T_world_mover is not None:
            on_mover, t_mover, prim_mover = self._cast_mover(rays, T_world_mover)
            on_mover &= t_mover < t
            t = np.where(on_mover, t_mover, t)
            prim = np.where(on_mover, prim_mover, prim)
        valid = np.isfinite(t)
        # Shade every ray (sky rays with a dummy hit, replaced by the sky below): cheaper than
        # gathering the hits out and scattering them back.
        t_hit = np.where(valid, t, np.float32(1.0))
        prim_hit = np.where(valid, prim, 0).astype(np.int64)
        dirs = rays[:, 3:]
        points = rays[:, :3] + dirs * t_hit[:, None]
        mover_hits = None if on_mover is None else np.flatnonzero(on_mover)
        if mover_hits is None or len(mover_hits) == 0:
            normals, albedo = self._surface(self._static_table, self.static_mesh.material, points, dirs, t_hit,
                                            prim_hit, self.dir_norm)
        else:
            normals = np.empty((2 * n, 3), np.float32)
            albedo = np.empty((2 * n, 3), np.float32)
            sel = np.flatnonzero(~on_mover)
            normals[sel], albedo[sel] = self._surface(self._static_table, self.static_mesh.material, points[sel],
                                                      dirs[sel], t_hit[sel], prim_hit[sel], self.dir_norm[sel])
            sel = mover_hits
            T_mover_world = np.linalg.inv(T_world_mover).astype(np.float32)
            local = points[sel] @ T_mover_world[:3, :3].T + T_mover_world[:3, 3]
            local_dirs = dirs[sel] @ T_mover_world[:3, :3].T
            n_local, albedo[sel] = self._surface(self._mover_table, self.world.mover.material, local, local_dirs,
                                                 t_hit[sel], prim_hit[sel], self.dir_norm[sel])
            normals[sel] = n_local @ T_world_mover[:3, :3].T.astype(np.float32)
        n_dot_l = normals @ self._light
        lit = self._lit(points, normals, np.where(valid, n_dot_l, np.float32(0.0)))
        irradiance = mat.shading(normals, lit, n_dot_l, None if self._classic_light else self.look) * np.float32(255.0 * gain)
        colour = albedo
        colour *= irradiance[:, None]
        sky_dirs = np.flatnonzero(~valid[:n] | ~valid[n:])
        if len(sky_dirs):
            sky = mat.sky_colour(dirs[sky_dirs], self.look) * np.float32(255.0 * gain)
            for half in (sky_dirs, sky_dirs + n):
                keep = ~valid[half]
                colour[half[keep]] = sky[keep]
        if not self.look.camera_is_ideal:
            colour = apply_camera(colour.reshape(2, self.height, self.width, 3), self.look, noise_rng).reshape(-1, 3)
        colour += np.float32(0.5)
        np.clip(colour, 0, 255, out=colour)
        image = colour.astype(np.uint8).reshape(2, self.height, self.width, 3)
        depth = np.where(valid, t, np.float32(0.0)).reshape(2, self.height, self.width)
        return RenderedFrame(image[0], image[1], depth[0], depth[1])

    def _cast_mover(self, rays: np.ndarray, T_world_mover: np.ndarray) -> tuple[np.ndarray, ...]:
        T_mover_world = np.linalg.inv(T_world_mover)
        R, c = T_mover_world[:3, :3].astype(np.float32), T_mover_world[:3, 3].astype(np.float32)
        local = np.concatenate([rays[:, :3] @ R.T + c, rays[:, 3:] @ R.T], axis=1)
        hit = self.mover_scene.cast_rays(o3d.core.Tensor.from_numpy(np.ascontiguousarray(local)))
        t = hit["t_hit"].numpy()
        return np.isfinite(t), t, hit["primitive_ids"].numpy()

    def _lit(self, points: np.ndarray, normals: np.ndarray, n_dot_l: np.ndarray) -> np.ndarray:
        """False where the sun is blocked by static geometry (one occlusion ray per sunward point)."""
        lit = np.zeros(len(points), bool)
        idx = np.flatnonzero(n_dot_l > 0)
        if self.shadow_scene is None:
            lit[idx] = True
        elif len(idx):
            rays = np.empty((len(idx), 6), np.float32)
            rays[:, :3] = points.take(idx, axis=0)
            rays[:, :3] += np.float32(_SHADOW_OFFSET_M) * normals.take(idx, axis=0)
            rays[:, 3:] = self._light
            lit[idx] = ~self.shadow_scene.test_occlusions(o3d.core.Tensor.from_numpy(rays)).numpy()
        return lit

    def _surface(self, table: np.ndarray, materials: np.ndarray, points: np.ndarray, dirs: np.ndarray, t: np.ndarray,
                 prim: np.ndarray, dir_norm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Normals (N, 3) and albedo x tint (N, 3) of hits (points, dirs in the mesh's frame).

        ``table`` is the mesh's per-triangle (normal, uv map, tint) packed by :func:`_pack`. All
        texture lookups of the frame (every material, and the ground's layers) go through one
        atlas lookup.
        """
        rows = table.take(prim, axis=0)
        normals = rows[:, 0:3]
        u = np.einsum("ij,ij->i", rows[:, 3:6], points) + rows[:, 6]
        v = np.einsum("ij,ij->i", rows[:, 7:10], points) + rows[:, 10]
        cos = np.abs(np.einsum("ij,ij->i", normals, dirs)) / dir_norm
        # Pixel footprint on the surface (metres): the ellipse's geometric-mean axis (a compromise
        # between blurring grazing surfaces and aliasing them; mip maps are isotropic).
        footprint = t * dir_norm / np.float32(self.focal) / np.sqrt(np.maximum(cos, np.float32(_MIN_COS)))
        log_fp = np.log2(footprint) + np.float32(_LOD_BIAS)
        material = materials[prim]
        ground = np.flatnonzero(material == mat.GROUND)
        if len(ground) == 0:
            return normals, self.atlas.sample(material, u, v, log_fp) * rows[:, 11:14]
        # One lookup per point (on the ground: its heaviest layer), then extra lookups for the few
        # ground points that blend layers (near the road's edges and lines).
        layers, offset = self._ground_layers(points.take(ground, axis=0), footprint[ground])
        weights = np.stack([w for w, _ in layers])
        layer_ids = np.array([m for _, m in layers], material.dtype)
        heaviest = np.argmax(weights, axis=0)
        textures = material.copy()
        textures[ground] = layer_ids[heaviest]
        albedo = self.atlas.sample(textures, u, v, log_fp)
        blend = np.flatnonzero((weights.max(axis=0) < 1.0) | (offset > 0.0))
        if len(blend):
            pts = ground[blend]
            mixed = albedo[pts] * weights[heaviest[blend], blend][:, None] + offset[blend, None]
            for k, m in enumerate(layer_ids):
                extra = np.flatnonzero((weights[k, blend] > 0.0) & (heaviest[blend] != k))
                if len(extra):
                    at = pts[extra]
                    taps = self.atlas.sample(np.full(len(at), m, material.dtype), u[at], v[at], log_fp[at])
                    mixed[extra] += weights[k, blend[extra], None] * taps
            albedo[pts] = mixed
        return normals, albedo * rows[:, 11:14]

    def _ground_layers(self, points: np.ndarray, footprint: np.ndarray) -> tuple[list[tuple[np.ndarray, int]], np.ndarray]:
        """Road, edge lines, kerb, pavement and grass, chosen by the distance to the driven path.

        Returns the per-point weights of the ground's texture layers ``[(weight (N,), material)]``
        and a constant (N,) added to their sum: asphalt with a painted edge line, blended in turn
        towards kerb, pavement and grass across each boundary (a ramp two footprints wide).
        """
        d = lookup_distance(self.world.path_map, points[:, 0], points[:, 2])
        width = 2.0 * np.maximum(footprint, np.float32(0.02))

        def step(edge: float) -> np.ndarray:
            return np.clip(0.5 + (d - np.float32(edge)) / width, 0.0, 1.0)

        line = step(EDGE_LINE_M[0]) * (1.0 - step(EDGE_LINE_M[1]))
        w_kerb, w_pavement, w_grass = step(ROAD_HALF_WIDTH_M), step(KERB_END_M), step(PAVEMENT_END_M)
        # Nested blends out = lerp(lerp(lerp(road, kerb, wk), pavement, wp), grass, wg), expanded;
        # the line paints road -> 0.765 + 0.255 road (0.85 x (0.9 + 0.3 x road)).
        road = (1.0 - w_kerb) * (1.0 - w_pavement) * (1.0 - w_grass)
        weights = [
            (road * (1.0 - np.float32(0.745) * line), mat.ASPHALT),
            (w_kerb * (1.0 - w_pavement) * (1.0 - w_grass), mat.KERB),
            (w_pavement * (1.0 - w_grass), mat.PAVEMENT),
            (w_grass, mat.GRASS),
        ]
        return weights, (road * np.float32(0.765) * line).astype(np.float32)


def _pack(mesh: Mesh) -> np.ndarray:
    """Per-triangle float32 (T, 14) table: normal (3), u map (4), v map (4), tint (3)."""
    return np.ascontiguousarray(
        np.concatenate([mesh.normals, mesh.uv_affine.reshape(-1, 8), mesh.tint], axis=1), dtype=np.float32
    )
