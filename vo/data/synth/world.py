"""The procedural street world: a vehicle trajectory and a street laid out around any path.

World frame: KITTI camera convention, x right, y DOWN, z forward (the first camera's axes before
re-basing), so the ground lies at larger y than the camera and the sun has negative y.

Every triangle carries a material id (:mod:`vo.data.synth.materials`), an RGB tint and an affine
map ``uv = A[:, :3] @ p + A[:, 3]`` from the 3D surface point to texture coordinates in metres,
so colour is a function of the surface point only.

A world laid along a real trajectory (KITTI 00-10, whole) meets three things a made-up drive does
not: the path comes back to places it passed at another height (ground-truth heights drift by
metres over a loop), it turns tight street corners, and its height sometimes jumps while the car
stands. The layout (roads and objects in x, z) is one for the whole path; where passes meet,
each frame sees the heights of its own pass (:class:`Relief`); corners are built up along their
outside (:func:`_frontage_scale`); and the road is never steeper than ``_MAX_GRADE``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d
from scipy.ndimage import gaussian_filter1d
from scipy.spatial import cKDTree

from vo.data.synth import materials as mat

#: KITTI's colour cameras sit 1.65 m above the road; so do ours, measured straight down to the road
#: under the camera. A plane fitted to the road a few metres ahead can be a few cm nearer or
#: farther on hills (the road's vertical curvature).
CAMERA_HEIGHT_M = 1.65
ROAD_HALF_WIDTH_M = 4.8  # asphalt (two lanes and a parking strip each side of the centre line)
KERB_END_M = 5.0
PAVEMENT_END_M = 7.5
EDGE_LINE_M = (3.3, 3.45)
_GROUND_CELL_M = 2.0
_MARGIN_M = 70.0
_LEAD_IN_M, _LEAD_OUT_M = 40.0, 150.0  # road laid before the first and after the last pose
#: Where the path comes back near itself (a loop, a street driven again), the two passes rarely
#: lie at one height (real trajectories drift by metres), and one ground cannot follow both. The
#: path is cut into pieces of ``_CHUNK_M``; pieces more than ``_SAME_PASS_CHUNKS`` apart along the
#: path whose samples come within ``_CONFLICT_M`` of each other are different passes, and only one
#: of them shapes the ground that a frame sees (see :class:`Relief`).
_CHUNK_M = 50.0
_SAME_PASS_CHUNKS = 6
_CONFLICT_M = 110.0
_CONFLICT_STEP = 20  # dense samples (5 m) between those compared when finding passes
_DOWN = np.array([0.0, 1.0, 0.0])
#: The road is never steeper than this (14 degrees; real KITTI streets stay under 0.14): where a
#: trajectory climbs or drops faster (its ground truth's height drifting while the car stands or
#: crawls, as at the start of KITTI 08), the road stays below and the camera rises above it.
_MAX_GRADE = 0.25
#: Bends tighter than this are street corners, built up along their outside (the default drive's
#: turns, 14-30 m, are not).
_CORNER_RADIUS_M = 12.0


@dataclass(frozen=True)
class Mesh:
    """Triangles with per-triangle appearance.

    Attributes:
        vertices: float32 (V, 3) metres. triangles: int32 (T, 3), outward (counter-clockwise) winding.
        normals: float32 (T, 3) unit outward normals. material: int16 (T,).
        uv_affine: float32 (T, 2, 4) texture coordinates (metres) of a surface point.
        tint: float32 (T, 3) colour multiplier.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    normals: np.ndarray
    material: np.ndarray
    uv_affine: np.ndarray
    tint: np.ndarray


@dataclass(frozen=True)
class PathMap:
    """Distance (metres) from every ground cell to the driven path, on a raster over x/z.

    ``distance[r, c]`` is at ``x = x0 + c * res``, ``z = z0 + r * res``.
    """

    distance: np.ndarray
    x0: float
    z0: float
    res: float


@dataclass(frozen=True)
class Relief:
    """The heights of a world whose path comes back near itself, as seen from every frame.

    The layout (roads, objects, in x and z) is the same for every frame; the heights are not. Each
    frame sees a *view*: the pieces of the path (chunks of ``_CHUNK_M``) that shape the ground, chosen
    outward from the frame's own piece along the path, leaving out any piece of another pass that
    comes within ``_CONFLICT_M`` of one already chosen. Ground vertices take the height of the
    nearest chosen path sample; every object is moved up or down by the difference between that
    ground and the ground of its own street (the view of the piece it was laid along) at its anchor,
    so it stands on the ground seen. Frames of one piece share a view, and a view changes only
    where the path is far (half a pass's distance along it) from the pieces whose heights change.

    Attributes:
        base: the world with every path sample shaping the ground (what a path that never comes
            back near itself gives); views differ from it in heights only.
        frame_view: (N,) the view of every pose of the layout trajectory.
        cameras: (N, 3) camera centres, to find the view of a pose given without its frame.
        hidden: per view, the chunks that do not shape its ground.
        sample_xz, sample_y, sample_chunk: the dense path samples (M, 2), (M,), (M,).
        lattice: indices (G,) of the ground vertices used (the ground's vertices come first in
            ``base``), and lattice_xz (G, 2) their x, z in float64.
        n_ground_triangles: the first triangles of ``base`` are the ground's.
        vertex_object, triangle_object: object of every non-ground vertex and triangle.
        anchor_xz, anchor_y: every object's anchor and the height of its own street's ground there.
    """

    base: Mesh
    frame_view: np.ndarray
    cameras: np.ndarray
    hidden: tuple[np.ndarray, ...]
    sample_xz: np.ndarray
    sample_y: np.ndarray
    sample_chunk: np.ndarray
    lattice: np.ndarray
    lattice_xz: np.ndarray
    n_ground_triangles: int
    vertex_object: np.ndarray
    triangle_object: np.ndarray
    anchor_xz: np.ndarray
    anchor_y: np.ndarray

    def mesh(self, view: int) -> Mesh:
        """The static geometry of one view: ``base`` with the ground and the objects moved in height."""
        visible = ~np.isin(self.sample_chunk, self.hidden[view])
        xz, y = self.sample_xz[visible], self.sample_y[visible]
        tree = cKDTree(xz)
        ground_y = y[self._nearest(tree, self.lattice_xz)]
        offset = y[self._nearest(tree, self.anchor_xz)] - self.anchor_y
        n_ground, tg = len(self.base.vertices) - len(self.vertex_object), self.n_ground_triangles
        ground = self.base.vertices[:n_ground].astype(np.float64)
        ground[self.lattice, 1] = ground_y
        t = self.base.triangles[:tg]
        n = np.cross(ground[t[:, 1]] - ground[t[:, 0]], ground[t[:, 2]] - ground[t[:, 0]])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        vertices = self.base.vertices.copy()
        vertices[self.lattice, 1] = ground_y
        vertices[n_ground:, 1] += offset[self.vertex_object].astype(np.float32)
        normals = self.base.normals.copy()
        normals[:tg] = n
        uv = self.base.uv_affine.copy()  # texture coordinates move with the objects
        uv[tg:, :, 3] -= uv[tg:, :, 1] * offset[self.triangle_object, None].astype(np.float32)
        return Mesh(vertices, self.base.triangles, normals, self.base.material, uv, self.base.tint)

    @staticmethod
    def _nearest(tree: cKDTree, points: np.ndarray) -> np.ndarray:
        """Index of the nearest tree point to every point (a bounded query first: mostly near ones)."""
        dist, idx = _nearest_sample(tree, points, 2 * _CONFLICT_M + _MARGIN_M)
        far = np.flatnonzero(~np.isfinite(dist))
        if len(far):
            idx[far] = tree.query(points[far])[1]
        return idx


@dataclass(frozen=True)
class World:
    """Static geometry, the path map for road markings, and an optional moving object.

    ``T_world_mover`` (N, 4, 4) places ``mover`` (a mesh in its own frame) at every frame. Where
    the path comes back near itself, ``relief`` gives the heights every frame sees (its view);
    ``static`` is then the first frame's view, and :meth:`static_view` gives the others.
    """

    static: Mesh
    path_map: PathMap
    mover: Mesh | None = None
    T_world_mover: np.ndarray | None = None
    relief: Relief | None = None

    @property
    def n_views(self) -> int:
        """How many different views of the static geometry the frames see (1: one static world)."""
        return 1 if self.relief is None else len(self.relief.hidden)

    def view_index(self, frame: int | None = None, T_world_cam: np.ndarray | None = None) -> int:
        """The view of a frame of the layout trajectory, else of the camera nearest to a pose."""
        if self.relief is None:
            return 0
        if frame is not None:
            return int(self.relief.frame_view[min(int(frame), len(self.relief.frame_view) - 1)])
        if T_world_cam is None:
            return 0
        nearest = np.argmin(np.linalg.norm(self.relief.cameras - T_world_cam[:3, 3], axis=1))
        return int(self.relief.frame_view[nearest])

    def static_view(self, view: int) -> Mesh:
        """The static geometry of a view (:meth:`view_index`); view 0 is ``static``."""
        return self.static if view == 0 else self.relief.mesh(view)


class _MeshBuilder:
    """Collects triangles part by part; parts added after :meth:`begin_object` belong to that object."""

    def __init__(self) -> None:
        self.parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self.part_object: list[int] = []
        self.anchors: list[np.ndarray] = []
        self.anchor_samples: list[int] = []
        self.n_vertices = 0

    def begin_object(self, anchor: np.ndarray, sample: int) -> None:
        """Start an object standing on the ground at ``anchor``, laid along path sample ``sample``."""
        self.anchors.append(np.asarray(anchor, np.float64))
        self.anchor_samples.append(int(sample))

    def add(self, vertices: np.ndarray, triangles: np.ndarray, material: int, tint: np.ndarray,
            u_shift: float, v_base: float, *, centre: np.ndarray | None = None, planar: bool = False) -> None:
        """Add triangles; flips those facing ``centre`` (convex parts) or facing down (ground)."""
        v = np.asarray(vertices, np.float64)
        t = np.asarray(triangles, np.int64).copy()
        n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        if planar:
            flip = n[:, 1] > 0
        else:
            flip = np.einsum("ij,ij->i", n, v[t].mean(axis=1) - centre) < 0
        t[flip] = t[flip][:, ::-1]
        n[flip] = -n[flip]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        uv = _uv_affine(n, u_shift, v_base, planar)
        m = np.full(len(t), material, np.int16)
        tints = np.broadcast_to(np.asarray(tint, np.float32), (len(t), 3))
        self.parts.append((v, t + self.n_vertices, n, m, uv, tints))
        self.part_object.append(len(self.anchors) - 1)
        self.n_vertices += len(v)

    def box(self, centre: np.ndarray, R: np.ndarray, half: np.ndarray, material: int, tint: np.ndarray,
            u_shift: float = 0.0, v_base: float | None = None) -> None:
        """An oriented box; ``R`` columns are its axes in the world, ``half`` its half sizes."""
        corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], np.float64)
        vertices = centre + (corners * half) @ R.T
        base = centre[1] + abs(R[1] @ half) if v_base is None else v_base
        self.add(vertices, _BOX_TRIANGLES, material, tint, u_shift, base, centre=centre)

    def blob(self, centre: np.ndarray, radius: np.ndarray, rng: np.random.Generator, material: int,
             tint: np.ndarray) -> None:
        """A lumpy ellipsoid (tree crown, hedge top)."""
        vertices, triangles = _unit_sphere()
        bumps = 1.0 + 0.18 * rng.uniform(-1.0, 1.0, len(vertices))
        self.add(centre + vertices * bumps[:, None] * radius, triangles, material, tint,
                 rng.uniform(0, 10), centre[1] + radius[1], centre=centre)

    def build(self) -> Mesh:
        v, t, n, m, uv, tint = (np.concatenate(a) for a in zip(*self.parts, strict=True))
        return Mesh(v.astype(np.float32), t.astype(np.int32), n.astype(np.float32), m, uv.astype(np.float32),
                    tint.astype(np.float32))

    def objects_of(self, column: int) -> np.ndarray:
        """The object (-1: none) of every vertex (``column`` 0) or triangle (1) of the built mesh."""
        sizes = [len(part[column]) for part in self.parts]
        return np.repeat(np.asarray(self.part_object, np.int32), sizes)


_BOX_TRIANGLES = np.array(
    [[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
     [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]]
)


def _unit_sphere(resolution: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (V, 3) and triangles (T, 3) of a unit sphere (open3d's UV sphere)."""
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=resolution)
    return np.asarray(sphere.vertices), np.asarray(sphere.triangles)


def _uv_affine(normals: np.ndarray, u_shift: float, v_base: float, planar: bool) -> np.ndarray:
    """Per-triangle (T, 2, 4) texture maps: walls use (horizontal tangent, height above v_base)."""
    A = np.zeros((len(normals), 2, 4))
    vertical = (np.abs(normals[:, 1]) < 0.7) & (not planar)
    tangent = np.stack([normals[:, 2], np.zeros(len(normals)), -normals[:, 0]], axis=1)
    tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    A[vertical, 0, :3] = tangent[vertical]
    A[vertical, 1, 1] = -1.0
    A[vertical, 1, 3] = v_base
    A[~vertical, 0, 0] = 1.0
    A[~vertical, 1, 2] = 1.0
    A[:, 0, 3] += u_shift
    return A


def _yaw_matrix(heading: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about the down axis taking z (forward) to (sin h, 0, cos h)."""
    c, s = np.cos(heading), np.sin(heading)
    R = np.zeros(np.shape(heading) + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1.0, -s, c
    return R


def default_trajectory(frames: int, rng: np.random.Generator) -> np.ndarray:
    """A drive of ``frames`` camera poses T_world_cam (N, 4, 4), the first one the identity.

    Straights and smoothed turns of both directions (the first two turns have opposite signs),
    speed 0.55-1.45 m per frame, gentle hills (slope below 3 degrees), small pitch and roll.
    """
    speed = np.clip(1.0 + 0.35 * np.sin(np.arange(frames) * 2 * np.pi / rng.uniform(80, 160) + rng.uniform(0, 6.3))
                    + 0.08 * gaussian_filter1d(rng.standard_normal(frames), 5.0) * 4, 0.55, 1.45)
    s_frames = np.concatenate([[0.0], np.cumsum(speed[:-1])])
    ds = 0.1
    length = s_frames[-1] + 1.0
    curvature = []
    first_sign = rng.choice([-1.0, 1.0])
    turn = 0
    straight = rng.uniform(15.0, 30.0)
    while len(curvature) * ds < length + 50.0:
        curvature += [0.0] * int(straight / ds)
        sign = first_sign * (-1.0 if turn == 1 else 1.0) if turn < 2 else rng.choice([-1.0, 1.0])
        radius = rng.uniform(14.0, 30.0)
        angle = np.radians(rng.uniform(50.0, 100.0))
        curvature += [sign / radius] * int(radius * angle / ds)
        turn += 1
        straight = rng.uniform(30.0, 90.0)
    kappa = gaussian_filter1d(np.array(curvature), 4.0 / ds)
    heading = np.concatenate([[0.0], np.cumsum(kappa[:-1]) * ds])
    s_grid = np.arange(len(kappa)) * ds
    # Hills start at a crest or a dip, so the first camera (the world frame) is nearly level.
    hill_amp, hill_len, hill_sign = rng.uniform(0.3, 1.2), rng.uniform(150.0, 300.0), rng.choice([-1.0, 1.0])
    height = hill_sign * hill_amp * (np.cos(2 * np.pi * s_grid / hill_len) - 1.0)
    x = np.concatenate([[0.0], np.cumsum(np.sin(heading[:-1])) * ds])
    z = np.concatenate([[0.0], np.cumsum(np.cos(heading[:-1])) * ds])
    slope = np.gradient(height, ds)

    def at(a: np.ndarray) -> np.ndarray:
        return np.interp(s_frames, s_grid, a)

    t = np.arange(frames)
    pitch = np.arctan(at(slope)) + np.radians(0.4) * np.sin(t / rng.uniform(6, 12) + rng.uniform(0, 6.3))
    roll = np.radians(0.3) * np.sin(t / rng.uniform(5, 10) + rng.uniform(0, 6.3)) - 0.02 * at(kappa) * speed**2 * 10
    T = np.tile(np.eye(4), (frames, 1, 1))
    T[:, :3, :3] = _yaw_matrix(at(heading)) @ _rot_x(pitch) @ _rot_z(roll)
    T[:, :3, 3] = np.stack([at(x), -at(height), at(z)], axis=1)
    return rebase(T)


def _rot_x(a: np.ndarray) -> np.ndarray:
    R = np.zeros(np.shape(a) + (3, 3))
    c, s = np.cos(a), np.sin(a)
    R[..., 0, 0], R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = 1.0, c, -s, s, c
    return R


def _rot_z(a: np.ndarray) -> np.ndarray:
    R = np.zeros(np.shape(a) + (3, 3))
    c, s = np.cos(a), np.sin(a)
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def rebase(T_world_cam: np.ndarray) -> np.ndarray:
    """Re-express poses so that the first one is the identity (``T_0^-1 @ T_i``)."""
    T0_inv = np.linalg.inv(T_world_cam[0])
    return T0_inv @ T_world_cam


@dataclass(frozen=True)
class _Path:
    """The driven path on the ground, densely sampled: points (M, 3), unit tangents and right normals.

    ``s`` (M,) is the arclength of every sample, ``s_cameras`` (N,) that of every camera;
    ``curvature`` (M,) is the heading's rate (radians per metre, > 0 turning right).
    """

    ground: np.ndarray
    tangent: np.ndarray
    right: np.ndarray
    s: np.ndarray
    s_cameras: np.ndarray
    curvature: np.ndarray

    def at(self, s: float) -> int:
        return int(np.clip(np.searchsorted(self.s, s), 0, len(self.s) - 1))


def _end_grade(centres: np.ndarray, span: float = 10.0) -> float:
    """Height change (y, down) per horizontal metre over the last ``span`` metres of points (N, 3)."""
    h = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres[::-1, [0, 2]], axis=0), axis=1))])
    k = min(int(np.searchsorted(h, span)), len(h) - 1)
    if h[k] < 1.0:
        return 0.0
    return float(np.clip((centres[-1, 1] - centres[-1 - k, 1]) / h[k], -_MAX_GRADE, _MAX_GRADE))


def _dense_path(T_world_cam: np.ndarray, step: float = 0.25) -> _Path:
    """The path under the cameras, extended straight 40 m behind the first and 150 m past the last.

    The extensions keep the heading of the path's ends, and the one past the last pose its grade,
    so a road that climbs to the last pose goes on climbing rather than folding flat under the
    last camera. The one behind stays level: it fixes the arclength of every sample of the path,
    and the first camera (the world frame) is nearly level on real and default drives.
    """
    centres = T_world_cam[:, :3, 3] + CAMERA_HEIGHT_M * _DOWN
    forward = T_world_cam[:, :3, 2]
    ahead = np.array([0.0, _end_grade(centres), 0.0])
    ahead[[0, 2]] = forward[-1, [0, 2]] / max(float(np.linalg.norm(forward[-1, [0, 2]])), 1e-9)
    behind = np.array([0.0, 0.0, 0.0])
    behind[[0, 2]] = forward[0, [0, 2]] / max(float(np.linalg.norm(forward[0, [0, 2]])), 1e-9)
    centres = np.concatenate([centres[:1] - _LEAD_IN_M * behind, centres, centres[-1:] + _LEAD_OUT_M * ahead])
    forward = np.concatenate([forward[:1], forward, forward[-1:]])
    seg = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_dense = np.arange(max(int(s[-1] / step), 1) + 1) * step  # fixed spacing: a longer path keeps the prefix
    ground = np.stack([np.interp(s_dense, s, centres[:, k]) for k in range(3)], axis=1)
    ground[:, 1] = limit_grade(ground)
    fwd = np.stack([np.interp(s_dense, s, forward[:, k]) for k in range(3)], axis=1)
    fwd[:, 1] = 0.0
    fwd /= np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-9)
    right = np.stack([fwd[:, 2], np.zeros(len(s_dense)), -fwd[:, 0]], axis=1)
    heading = np.unwrap(np.arctan2(fwd[:, 0], fwd[:, 2]))
    curvature = gaussian_filter1d(np.gradient(heading, step), 2.0 / step)  # s_dense has 2 samples or more
    return _Path(ground, fwd, right, s_dense, s[1:-1], curvature)


def limit_grade(ground: np.ndarray) -> np.ndarray:
    """Heights (y, down) of a road under points (M, 3) that is never steeper than ``_MAX_GRADE``.

    The lowest such road that is nowhere above the points: y_road(i) = max_j (y_j - g |h_i - h_j|)
    over the horizontal arclength h, computed as a running maximum in each direction. Heights it
    does not change are returned exactly.
    """
    h = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ground[:, [0, 2]], axis=0), axis=1))])
    y, g = ground[:, 1], _MAX_GRADE
    ahead = np.maximum.accumulate(y + g * h) - g * h
    behind = (np.maximum.accumulate((y - g * h)[::-1]) + g * h[::-1])[::-1]
    road = np.maximum(ahead, behind)
    return np.where(road > y + 1e-9, road, y)


def _path_map(path: _Path) -> PathMap:
    xz = path.ground[:, [0, 2]]
    lo = xz.min(axis=0) - _MARGIN_M
    hi = xz.max(axis=0) + _MARGIN_M
    res = max(0.1, float(np.sqrt(np.prod(hi - lo) / 30e6)))
    lo = np.floor(lo / res) * res  # on a fixed lattice, so a longer path keeps the raster's values
    shape = (int((hi[1] - lo[1]) / res) + 1, int((hi[0] - lo[0]) / res) + 1)
    img = np.full(shape, 255, np.uint8)
    pts = np.round((xz - lo) / res * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [pts], False, 0, thickness=1, lineType=cv2.LINE_8, shift=4)
    dist = cv2.distanceTransform(img, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) * res
    return PathMap(dist.astype(np.float32), float(lo[0]), float(lo[1]), res)


def lookup_distance(path_map: PathMap, x: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Bilinear distance to the path (metres) at world x, z; far outside the raster: 1e3."""
    cols = ((x - path_map.x0) / path_map.res).astype(np.float32)
    rows = ((z - path_map.z0) / path_map.res).astype(np.float32)
    n = len(cols)
    if n == 0:
        return np.zeros(0, np.float32)
    width = 512
    pad = (-n) % width
    out = cv2.remap(path_map.distance, np.pad(cols, (0, pad)).reshape(-1, width),
                    np.pad(rows, (0, pad)).reshape(-1, width), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=1e3)
    return out.reshape(-1)[:n]


def _nearest_sample(tree: cKDTree, points: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """(distance, index) of the nearest tree point to every point; inf and len(tree) beyond ``bound``.

    The bound keeps queries fast where most points are far from a thin path (a long diagonal road).
    """
    return tree.query(points, distance_upper_bound=bound)


def _ground_mesh(path: _Path, b: _MeshBuilder) -> np.ndarray:
    """A height field following the path's height, within the margin of the path.

    Every vertex used takes the height of the nearest path sample. Returns the indices of the
    vertices used (the ground's are the first ones of the builder), for :class:`Relief` to give
    them other heights.
    """
    xz = path.ground[:, [0, 2]]
    lo = xz.min(axis=0) - _MARGIN_M
    hi = xz.max(axis=0) + _MARGIN_M
    lo = np.floor(lo / _GROUND_CELL_M) * _GROUND_CELL_M  # vertices on a fixed lattice
    gx = np.arange(lo[0], hi[0] + _GROUND_CELL_M, _GROUND_CELL_M)
    gz = np.arange(lo[1], hi[1] + _GROUND_CELL_M, _GROUND_CELL_M)
    X, Z = np.meshgrid(gx, gz)
    dist, nearest = _nearest_sample(cKDTree(xz), np.stack([X.ravel(), Z.ravel()], axis=1),
                                    _MARGIN_M + 2 * _GROUND_CELL_M)
    Y = path.ground[np.minimum(nearest, len(xz) - 1), 1].reshape(X.shape)  # beyond the bound: vertices unused
    near = (dist < _MARGIN_M).reshape(X.shape)
    idx = np.arange(X.size).reshape(X.shape)
    a, bb, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    keep = (near[:-1, :-1] | near[:-1, 1:] | near[1:, :-1] | near[1:, 1:]).ravel()
    tris = np.concatenate([np.stack([a, c, bb], -1).reshape(-1, 3)[keep], np.stack([bb, c, d], -1).reshape(-1, 3)[keep]])
    vertices = np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)
    b.add(vertices, tris, mat.GROUND, np.ones(3), 0.0, 0.0, planar=True)
    return np.unique(tris)


class _Placer:
    """Keeps objects off the road and off each other, using the path map's raster.

    Every object it lets in starts a new object in the mesh builder, anchored at the ground point
    it was placed at and the path sample it was laid along (see :class:`Relief`).
    """

    def __init__(self, path: _Path, path_map: PathMap, builder: _MeshBuilder) -> None:
        self.path = path
        self.map = path_map
        self.builder = builder
        self.occupied = np.zeros(path_map.distance.shape, np.uint8)

    def try_place(self, i: int, centre: np.ndarray, half_u: float, half_w: float, min_road: float) -> bool:
        """Reserve a rectangle (centre, half sizes along and across path sample ``i``) if it is free."""
        axis_u = self.path.tangent[i]
        axis_w = np.array([axis_u[2], 0.0, -axis_u[0]])
        corners = [centre + su * half_u * axis_u + sw * half_w * axis_w for su in (-1, 1) for sw in (-1, 1)]
        ring = np.array([corners[0], corners[1], corners[3], corners[2]])[:, [0, 2]]
        px = np.round((ring - [self.map.x0, self.map.z0]) / self.map.res).astype(np.int32)
        h, w = self.occupied.shape
        if px.min() < 0 or px[:, 0].max() >= w or px[:, 1].max() >= h:
            return False
        mask = np.zeros((px[:, 1].max() - px[:, 1].min() + 3, px[:, 0].max() - px[:, 0].min() + 3), np.uint8)
        off = px.min(axis=0) - 1
        cv2.fillConvexPoly(mask, (px - off).reshape(-1, 1, 2), 1)
        r0, c0 = off[1], off[0]
        window = (slice(max(r0, 0), r0 + mask.shape[0]), slice(max(c0, 0), c0 + mask.shape[1]))
        mask = mask[: self.occupied[window].shape[0], : self.occupied[window].shape[1]].astype(bool)
        if self.occupied[window][mask].any() or (self.map.distance[window][mask] < min_road).any():
            return False
        self.occupied[window][mask] = 1
        self.builder.begin_object(centre, i)
        return True


def _car(b: _MeshBuilder, ground: np.ndarray, R: np.ndarray, rng: np.random.Generator, tint: np.ndarray) -> None:
    """A parked or moving car: body, cabin and wheels (ground = point under its centre)."""
    length, width = rng.uniform(3.8, 4.8), rng.uniform(1.65, 1.9)
    body_h, cabin_h = rng.uniform(0.55, 0.75), rng.uniform(0.45, 0.6)
    up = -_DOWN
    u_shift = rng.uniform(0, 4)
    b.box(ground + up * (0.3 + body_h / 2), R, np.array([width / 2, body_h / 2, length / 2]), mat.PAINT, tint, u_shift)
    cabin_c = ground + up * (0.3 + body_h + cabin_h / 2) - R[:, 2] * rng.uniform(0.0, 0.4)
    b.box(cabin_c, R, np.array([width / 2 - 0.1, cabin_h / 2, length * 0.28]), mat.GLASS, np.ones(3), u_shift)
    for sx in (-1, 1):
        for sz in (-1, 1):
            wc = ground + up * 0.32 + R[:, 0] * sx * (width / 2 - 0.18) + R[:, 2] * sz * (length / 2 - 0.75)
            b.box(wc, R, np.array([0.12, 0.32, 0.32]), mat.RUBBER, np.ones(3))


_CAR_COLOURS = np.array([[0.8, 0.1, 0.08], [0.1, 0.2, 0.6], [0.9, 0.9, 0.9], [0.15, 0.15, 0.15],
                         [0.5, 0.5, 0.52], [0.1, 0.4, 0.2], [0.85, 0.7, 0.2], [0.35, 0.2, 0.1]])


def _frontage_scale(path: _Path, i: int, side: float, offset: float) -> float:
    """Length of a line ``offset`` metres to one side of the path per metre of path, near sample i.

    Above 1 on the outside of a bend, below on the inside: buildings laid along a street corner
    advance along the path by their frontage divided by it, so the outside of a corner is built up
    as densely as a straight street instead of fanning out into a gap that fills the view while
    the car turns. Only corners tighter than ``_CORNER_RADIUS_M`` (real streets' junctions; the
    default drive's turns are wider and laid out as before) count.
    """
    if abs(path.curvature[i]) * _CORNER_RADIUS_M <= 1.0:
        return 1.0
    return float(np.clip(1.0 - side * path.curvature[i] * offset, 0.3, 3.0))


def _frame_at(path: _Path, i: int) -> np.ndarray:
    """World rotation whose columns are (right, down, forward) of the path at sample i."""
    return np.stack([path.right[i], _DOWN, path.tangent[i]], axis=1)


def _street(path: _Path, placer: _Placer, b: _MeshBuilder, rng: np.random.Generator) -> None:
    """Buildings, background blocks, walls, hedges, kiosks, poles, trees and parked cars.

    Every side and kind of object draws from its own random stream, in order along the path, so
    a longer path adds objects at its end and keeps the others (the world does not depend on how
    many frames are rendered).
    """
    up = -_DOWN
    length = path.s[-1]
    for side, side_rng in zip((-1.0, 1.0), rng.spawn(2), strict=True):
        rng, furniture_rng = side_rng.spawn(2)
        s = rng.uniform(-10.0, 5.0)
        while s < length + 20.0:
            if rng.random() < 0.25:  # an open area: grass, trees, a wall or hedge, a distant block
                gap = rng.uniform(12.0, 35.0) / _frontage_scale(path, path.at(s), side, PAVEMENT_END_M)
                _open_area(path, placer, b, rng, side, s, gap)
                s += gap
                continue
            width, depth = rng.uniform(8.0, 24.0), rng.uniform(8.0, 16.0)
            setback = rng.uniform(PAVEMENT_END_M + 0.2, 11.0)
            scale = _frontage_scale(path, path.at(s), side, setback)
            i = path.at(s + width / 2 / scale)
            R = _frame_at(path, i)
            height = rng.uniform(5.0, 22.0)
            base = path.ground[i] + side * path.right[i] * (setback + depth / 2)
            centre = base + up * (height / 2 - 1.0)
            if placer.try_place(i, base, width / 2, depth / 2, PAVEMENT_END_M):
                material = int(rng.choice(mat.FACADES))
                tint = rng.uniform(0.8, 1.15, 3) * rng.uniform(0.85, 1.1)
                b.box(centre, R, np.array([depth / 2, height / 2, width / 2]), material, tint,
                      rng.uniform(0, 12), v_base=float(path.ground[i][1]))
            s += (width + rng.uniform(0.0, 3.0)) / scale
        _street_furniture(path, placer, b, furniture_rng, side)


def _tree(b: _MeshBuilder, ground: np.ndarray, rng: np.random.Generator) -> None:
    up = -_DOWN
    trunk_h = rng.uniform(2.2, 3.5)
    b.box(ground + up * (trunk_h / 2 - 0.2), np.eye(3), np.array([0.15, trunk_h / 2 + 0.2, 0.15]), mat.BARK,
          rng.uniform(0.8, 1.2, 3), rng.uniform(0, 2))
    radius = rng.uniform(1.3, 2.4)
    r = np.array([radius * rng.uniform(0.85, 1.15), radius * rng.uniform(0.8, 1.1), radius * rng.uniform(0.85, 1.15)])
    b.blob(ground + up * (trunk_h + r[1] * 0.7), r, rng, mat.FOLIAGE, rng.uniform(0.8, 1.2, 3))


def _open_area(path: _Path, placer: _Placer, b: _MeshBuilder, rng: np.random.Generator, side: float,
               s0: float, gap: float) -> None:
    up = -_DOWN
    for _ in range(int(rng.integers(1, 5))):
        i = path.at(s0 + rng.uniform(0, gap))
        pos = path.ground[i] + side * path.right[i] * rng.uniform(PAVEMENT_END_M + 1.5, 25.0)
        if placer.try_place(i, pos, 1.0, 1.0, PAVEMENT_END_M + 0.5):
            _tree(b, pos, rng)
    i = path.at(s0 + gap / 2)
    R = _frame_at(path, i)
    if rng.random() < 0.5:  # a wall or a hedge along the back of the pavement
        length, height = rng.uniform(4.0, gap * 0.8 + 4.0), rng.uniform(0.8, 2.0)
        hedge = rng.random() < 0.4
        pos = path.ground[i] + side * path.right[i] * (PAVEMENT_END_M + 0.6)
        if placer.try_place(i, pos, length / 2, 0.35, PAVEMENT_END_M):
            b.box(pos + up * (height / 2 - 0.2), R, np.array([0.3, height / 2 + 0.2, length / 2]),
                  mat.FOLIAGE if hedge else mat.CONCRETE, rng.uniform(0.8, 1.15, 3), rng.uniform(0, 8),
                  v_base=float(pos[1]))
    if rng.random() < 0.7:  # a block further back: depth variety in the open area
        width, depth, height = rng.uniform(10, 30), rng.uniform(8, 20), rng.uniform(6, 30)
        pos = path.ground[i] + side * path.right[i] * rng.uniform(22.0, 45.0)
        if placer.try_place(i, pos, width / 2, depth / 2, PAVEMENT_END_M + 8.0):
            b.box(pos + up * (height / 2 - 1.0), R, np.array([depth / 2, height / 2, width / 2]),
                  int(rng.choice(mat.FACADES)), rng.uniform(0.75, 1.15, 3), rng.uniform(0, 12), v_base=float(pos[1]))


def _street_furniture(path: _Path, placer: _Placer, b: _MeshBuilder, rng: np.random.Generator, side: float) -> None:
    up = -_DOWN
    length = path.s[-1] + 20.0
    pole_rng, tree_rng, car_rng, kiosk_rng = rng.spawn(4)
    rng = pole_rng
    s = rng.uniform(0.0, 20.0)
    while s < length:  # poles (street lights, signs)
        i = path.at(s)
        pos = path.ground[i] + side * path.right[i] * 5.6
        if placer.try_place(i, pos, 0.2, 0.2, 5.2):
            height = rng.uniform(3.5, 7.5)
            b.box(pos + up * (height / 2 - 0.2), _frame_at(path, i), np.array([0.08, height / 2 + 0.2, 0.08]),
                  mat.METAL, rng.uniform(0.7, 1.2) * np.ones(3), rng.uniform(0, 2))
            b.box(pos + up * (height - 0.2) - side * path.right[i] * 0.6, _frame_at(path, i),
                  np.array([0.7, 0.08, 0.12]), mat.METAL, np.ones(3))
        s += rng.uniform(18.0, 40.0)
    rng = tree_rng
    s = rng.uniform(0.0, 15.0)
    while s < length:  # pavement trees
        i = path.at(s)
        pos = path.ground[i] + side * path.right[i] * 6.6
        if placer.try_place(i, pos, 0.3, 0.3, 6.0):
            _tree(b, pos, rng)
        s += rng.uniform(8.0, 30.0)
    rng = car_rng
    s = rng.uniform(0.0, 10.0)
    while s < length:  # parked cars, in rows with gaps
        i = path.at(s)
        pos = path.ground[i] + side * path.right[i] * rng.uniform(3.9, 4.1)
        if rng.random() < 0.55 and placer.try_place(i, pos, 2.5, 1.0, 2.9):
            colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))] * rng.uniform(0.85, 1.1)
            _car(b, pos, _yaw_jitter(_frame_at(path, i), rng), rng, colour)
        s += rng.uniform(5.2, 9.0)
    rng = kiosk_rng
    s = rng.uniform(0.0, 40.0)
    while s < length:  # kiosks, bus shelters, bins: occluders on the pavement
        i = path.at(s)
        pos = path.ground[i] + side * path.right[i] * rng.uniform(6.4, 7.0)
        half = np.array([rng.uniform(0.3, 0.8), rng.uniform(0.5, 1.3), rng.uniform(0.3, 2.0)])
        if placer.try_place(i, pos, half[2], half[0], 5.5):
            b.box(pos + up * (half[1] - 0.1), _frame_at(path, i), half + [0, 0.1, 0],
                  int(rng.choice([mat.PANELS, mat.METAL, mat.CONCRETE])), rng.uniform(0.6, 1.2, 3), rng.uniform(0, 8),
                  v_base=float(pos[1]))
        s += rng.uniform(20.0, 60.0)


def _yaw_jitter(R: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return R @ _yaw_matrix(np.radians(rng.uniform(-4.0, 4.0)))


def _mover(path: _Path, T_world_cam: np.ndarray, rng: np.random.Generator) -> tuple[Mesh, np.ndarray]:
    """A car driving in the left lane, 8-25 m ahead of the camera, with varying relative speed."""
    b = _MeshBuilder()
    _car(b, np.zeros(3), np.eye(3), rng, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))])
    centres = T_world_cam[:, :3, 3]
    s_cam = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    t = np.arange(len(T_world_cam))
    ahead = 16.0 + 8.0 * np.sin(t / rng.uniform(25.0, 40.0) + rng.uniform(0, 6.3))
    T = np.tile(np.eye(4), (len(t), 1, 1))
    for k, s in enumerate(s_cam + ahead + _LEAD_IN_M):  # the path starts _LEAD_IN_M behind the first camera
        i = path.at(s)
        T[k, :3, :3] = _frame_at(path, i)
        T[k, :3, 3] = path.ground[i] - 1.7 * path.right[i]
    return b.build(), T


def _conflicts(path: _Path, chunk: np.ndarray, n_chunks: int) -> np.ndarray:
    """(C, C) bool: pieces of the path far apart along it whose samples come within ``_CONFLICT_M``."""
    idx = np.arange(0, len(path.s), _CONFLICT_STEP)
    pairs = cKDTree(path.ground[idx][:, [0, 2]]).query_pairs(_CONFLICT_M, output_type="ndarray")
    a, b = chunk[idx][pairs[:, 0]], chunk[idx][pairs[:, 1]]
    far = np.abs(a - b) > _SAME_PASS_CHUNKS
    conflict = np.zeros((n_chunks, n_chunks), bool)
    conflict[a[far], b[far]] = True
    conflict[b[far], a[far]] = True
    return conflict


def _hidden_chunks(conflict: np.ndarray, k: int) -> np.ndarray:
    """The chunks left out of the ground seen from chunk ``k``.

    Chunks are taken outward from ``k`` along the path (the earlier one first at equal distance),
    each unless it conflicts with one already taken: the nearer pass along the path wins.
    """
    n = len(conflict)
    visible = np.zeros(n, bool)
    for j in sorted(range(n), key=lambda j: (abs(j - k), j)):
        if not (conflict[j] & visible).any():
            visible[j] = True
    return np.flatnonzero(~visible)


def _frame_views(path: _Path, hidden_of: list[np.ndarray]) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    """The view of every camera (numbered in order of first use: the first camera's is 0) and the
    hidden chunks of every view."""
    keys: dict[tuple[int, ...], int] = {}
    hidden: list[np.ndarray] = []
    frame_view = np.empty(len(path.s_cameras), np.int32)
    for i, k in enumerate(np.minimum((path.s_cameras // _CHUNK_M).astype(np.int64), len(hidden_of) - 1)):
        key = tuple(hidden_of[k])
        if key not in keys:
            keys[key] = len(hidden)
            hidden.append(hidden_of[k])
        frame_view[i] = keys[key]
    return frame_view, tuple(hidden)


def _own_ground(path: _Path, chunk: np.ndarray, hidden_of: list[np.ndarray], b: _MeshBuilder) -> np.ndarray:
    """Height of the ground under every object's anchor as seen from the chunk it was laid along."""
    anchors = np.array(b.anchors).reshape(-1, 3)[:, [0, 2]]
    anchor_chunk = chunk[np.array(b.anchor_samples, np.int64)]
    ids: dict[tuple[int, ...], int] = {}
    anchor_view = np.array([ids.setdefault(tuple(h), len(ids)) for h in hidden_of], np.int64)[anchor_chunk]
    heights = np.empty(len(anchors))
    for view in np.unique(anchor_view):
        mine = np.flatnonzero(anchor_view == view)
        visible = ~np.isin(chunk, hidden_of[anchor_chunk[mine[0]]])
        heights[mine] = path.ground[visible, 1][cKDTree(path.ground[visible][:, [0, 2]]).query(anchors[mine])[1]]
    return heights


def _relief(path: _Path, lattice: np.ndarray, b: _MeshBuilder, base: Mesh, cameras: np.ndarray) -> Relief | None:
    """The views of a world whose path comes back near itself; None if it never does."""
    chunk = (path.s // _CHUNK_M).astype(np.int32)
    conflict = _conflicts(path, chunk, int(chunk[-1]) + 1)
    if not conflict.any():
        return None
    hidden_of = [_hidden_chunks(conflict, k) for k in range(len(conflict))]
    frame_view, hidden = _frame_views(path, hidden_of)
    vertex_object, triangle_object = b.objects_of(0), b.objects_of(1)
    n_ground_vertices, n_ground_triangles = int(np.sum(vertex_object < 0)), int(np.sum(triangle_object < 0))
    return Relief(base, frame_view, np.asarray(cameras, np.float64), hidden, path.ground[:, [0, 2]],
                  path.ground[:, 1], chunk, lattice, b.parts[0][0][lattice][:, [0, 2]], n_ground_triangles,
                  vertex_object[n_ground_vertices:], triangle_object[n_ground_triangles:],
                  np.array(b.anchors).reshape(-1, 3)[:, [0, 2]], _own_ground(path, chunk, hidden_of, b))


def build_world(T_world_cam: np.ndarray, rng: np.random.Generator, *, moving_object: bool = False) -> World:
    """Lay a street out around the camera path ``T_world_cam`` (N, 4, 4).

    The road follows the path (continued straight before its start and after its end); the
    camera drives on its centre line, ``CAMERA_HEIGHT_M`` (1.65 m, KITTI) above the road (higher
    only where the path climbs or drops faster than any road, see ``_MAX_GRADE``). Objects are
    placed with ``rng`` and kept off every part of the path (loops included). Where the path comes
    back near itself, every frame sees the ground of its own pass, with every object standing on
    it (``World.relief``; render with the frame's index). Objects, the ground mesh and the path
    raster depend on a prefix of the path only, so a longer path extends the world without
    changing it (except where the path loops back onto itself).
    """
    path = _dense_path(T_world_cam)
    path_map = _path_map(path)
    b = _MeshBuilder()
    lattice = _ground_mesh(path, b)
    placer = _Placer(path, path_map, b)
    street_rng, mover_rng = rng.spawn(2)
    _street(path, placer, b, street_rng)
    mover, T_world_mover = _mover(path, T_world_cam, mover_rng) if moving_object else (None, None)
    base = b.build()
    relief = _relief(path, lattice, b, base, T_world_cam[:, :3, 3])
    static = base if relief is None else relief.mesh(0)
    return World(static, path_map, mover, T_world_mover, relief)
