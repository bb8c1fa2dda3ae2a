"""Check synthetic worlds laid along whole KITTI trajectories, without rendering every frame.

For each sequence, builds the world exactly as ``vo-synth --poses`` does (in a fresh process, so
its peak memory is its own) and measures along the whole trajectory, every frame in the view of
the world it is rendered with (``World.view_index``; loops give several):

- cost: build time, peak RSS (world plus renderer), triangles, path-map raster size, views;
- ground: the ground straight below every camera must be ``CAMERA_HEIGHT_M`` (1.65 m) away
  (5 cm tolerance), also where the path crosses itself or comes back near itself at another
  height; frames where the trajectory climbs or drops faster than any road (its height drifting
  while the car stands) are counted apart, with how high the camera gets above the road there;
  nothing may hang above the camera (headroom);
- clearance: rays across the road from its centre line at 0.3, 1 and 2 m (what a car fills) must
  meet nothing but parked cars within ``ROAD_HALF_WIDTH_M`` and no car within 2.8 m (the lanes);
  rays straight ahead of both cameras must meet no object within 5 m; no camera may sit inside
  an object; the overhang (tree crowns, street-light arms) at 3 m is reported;
- structure: a low-resolution view (104 x 32 by default) every ``--step`` frames; the fraction of
  its pixels that see an object (building, tree, car, pole, wall) within 100 m. Frames under
  ``--min-structure`` are "empty", and runs of them are listed as stretches; "holes" is the
  fraction of pixels below the horizon that see nothing (past the end of the ground);
- optionally the renderer's speed (frames/s at 416 x 128) over ``--render-frames`` frames.

Usage::

    .venv/bin/python tools/synth_world_check.py --seq 00 05 [--poses-dir DIR] [--json out.json]

Prints one JSON object per sequence (and a summary line); ``--json`` writes them all to a file.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import open3d as o3d

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vo.data.synth import materials as mat  # noqa: E402
from vo.data.synth.render import Renderer  # noqa: E402
from vo.data.synth.world import CAMERA_HEIGHT_M, ROAD_HALF_WIDTH_M, Mesh, World, limit_grade  # noqa: E402
from vo.data.synth.writer import BASELINE_M, make_params, sequence_world, synth_intrinsics  # noqa: E402

DEFAULT_POSES = REPO.parent / "shared" / "data" / "kitti_gt_poses"
_CAR_MATERIALS = (mat.PAINT, mat.GLASS, mat.RUBBER)
_STRUCTURE_RANGE_M = 100.0
_LATERAL_HEIGHTS_M = (0.3, 1.0, 2.0)  # the corridor a car drives through
_OVERHANG_M = 3.0  # tree crowns and street-light arms may reach over the parking strip up here
_PROBE_M = 12.0
_DOWN = np.array([0.0, 1.0, 0.0])
_STEEP_PAD = 10


def _peak_rss_mb() -> float:
    """Peak resident memory of this process so far (Linux reports kilobytes)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _scene(mesh: Mesh, keep: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """A ray-casting scene of the triangles where ``keep`` (primitive ids index those)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles[keep].astype(np.uint32)))
    return scene


def _cast(scene: o3d.t.geometry.RaycastingScene, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance along the unit directions, primitive id) of the first hits; inf where none."""
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    return hit["t_hit"].numpy(), hit["primitive_ids"].numpy().astype(np.int64)


def _horizontal_frame(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit horizontal forward and right axes (N, 3) of camera poses."""
    fwd = T[:, :3, 2].copy()
    fwd[:, 1] = 0.0
    fwd /= np.maximum(np.linalg.norm(fwd, axis=1, keepdims=True), 1e-9)
    right = np.stack([fwd[:, 2], np.zeros(len(fwd)), -fwd[:, 0]], axis=1)
    return fwd, right


@dataclass
class _Probes:
    """Per-frame figures of a trajectory, filled view by view."""

    ground_gap: np.ndarray
    on_ground: np.ndarray
    headroom: np.ndarray
    lateral: np.ndarray
    lateral_not_cars: np.ndarray
    overhang: np.ndarray
    ahead: np.ndarray
    inside: np.ndarray
    structure: np.ndarray
    sky: np.ndarray
    holes: np.ndarray

    @classmethod
    def empty(cls, n: int, n_views: int) -> _Probes:
        nan = np.full(n, np.nan)
        return cls(nan.copy(), np.zeros(n, bool), nan.copy(), nan.copy(), nan.copy(), nan.copy(), nan.copy(),
                   np.zeros(n, bool), np.full(n_views, np.nan), np.full(n_views, np.nan), np.full(n_views, np.nan))


def _probe_ground(mesh: Mesh, full: o3d.t.geometry.RaycastingScene, T: np.ndarray, frames: np.ndarray,
                  out: _Probes) -> None:
    """Distance to the ground straight below the cameras, and the headroom above them."""
    centres = T[frames, :3, 3]
    t_down, prim = _cast(full, centres, np.tile(_DOWN, (len(frames), 1)))
    hit = np.isfinite(t_down)
    out.ground_gap[frames] = t_down - CAMERA_HEIGHT_M
    out.on_ground[frames] = hit & (mesh.material[np.where(hit, prim, 0)] == mat.GROUND)
    out.headroom[frames] = _cast(full, centres, np.tile(-_DOWN, (len(frames), 1)))[0]


def _probe_clearance(mesh: Mesh, objects: o3d.t.geometry.RaycastingScene, T: np.ndarray, frames: np.ndarray,
                     out: _Probes) -> None:
    """Nearest objects beside the road's centre line, straight ahead of the cameras, and around them."""
    Tf = T[frames]
    _, right = _horizontal_frame(Tf)
    ground = Tf[:, :3, 3] + CAMERA_HEIGHT_M * _DOWN
    object_material = mesh.material[mesh.material != mat.GROUND]
    lateral, lateral_other = np.full(len(frames), _PROBE_M), np.full(len(frames), _PROBE_M)
    for h in _LATERAL_HEIGHTS_M:
        for side in (-1.0, 1.0):
            t, prim = _cast(objects, ground - h * _DOWN, side * right)
            hit = t < _PROBE_M
            is_car = np.zeros(len(t), bool)
            is_car[hit] = np.isin(object_material[prim[hit]], _CAR_MATERIALS)
            lateral = np.minimum(lateral, t)
            lateral_other = np.minimum(lateral_other, np.where(is_car, _PROBE_M, t))
    out.lateral[frames], out.lateral_not_cars[frames] = lateral, lateral_other
    out.overhang[frames] = np.minimum(*(_cast(objects, ground - _OVERHANG_M * _DOWN, side * right)[0]
                                        for side in (-1.0, 1.0)))
    ahead = np.full(len(frames), _PROBE_M)
    for offset in (0.0, BASELINE_M):
        ahead = np.minimum(ahead, _cast(objects, Tf[:, :3, 3] + offset * Tf[:, :3, 0], Tf[:, :3, 2])[0])
    out.ahead[frames] = ahead
    rays = np.concatenate([Tf[:, :3, 3], np.tile(-_DOWN, (len(frames), 1))], axis=1).astype(np.float32)
    out.inside[frames] = objects.count_intersections(o3d.core.Tensor(rays)).numpy() % 2 == 1


def _probe_structure(mesh: Mesh, full: o3d.t.geometry.RaycastingScene, T: np.ndarray, frames: np.ndarray,
                     dirs_cam: np.ndarray, out: _Probes, sampled: np.ndarray) -> None:
    """Fractions of the low-resolution view's pixels that see an object within 100 m, the sky, and
    nothing below the horizon (holes: beyond the end of the ground)."""
    for i in frames:
        dirs = dirs_cam @ T[i, :3, :3].T
        t, prim = _cast(full, np.tile(T[i, :3, 3], (len(dirs_cam), 1)), dirs)
        hit = np.isfinite(t)
        obj = hit & (mesh.material[np.where(hit, prim, 0)] != mat.GROUND) & (t < _STRUCTURE_RANGE_M)
        k = int(np.searchsorted(sampled, i))
        out.structure[k], out.sky[k], out.holes[k] = obj.mean(), (~hit).mean(), (~hit & (dirs[:, 1] > 0)).mean()


def _view_dirs(width: int, height: int) -> np.ndarray:
    """Unit ray directions (H * W, 3) in the camera frame of the synthetic camera at this size."""
    K = synth_intrinsics(width, height)
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def _stretches(frames: np.ndarray, empty: np.ndarray) -> list[list[int]]:
    """[first, last] sampled frames of every run of empty views."""
    runs, start = [], None
    for k, e in enumerate(np.append(empty, False)):
        if e and start is None:
            start = k
        elif not e and start is not None:
            runs.append([int(frames[start]), int(frames[k - 1])])
            start = None
    return runs


def _summary(p: _Probes, T: np.ndarray, sampled: np.ndarray, step: int, min_structure: float) -> dict:
    gap = np.abs(np.where(np.isfinite(p.ground_gap), p.ground_gap, 1e3))
    nominal = T[:, :3, 3] + CAMERA_HEIGHT_M * _DOWN
    # Where the trajectory is steeper than any road (its height drifting while the car stands),
    # the road stays below it: those frames, and a second either side, are counted apart.
    steep = limit_grade(nominal) - nominal[:, 1] > 0.01
    steep = np.convolve(steep, np.ones(2 * _STEEP_PAD + 1), mode="same") > 0
    bad_ground = ((gap > 0.05) & ~steep) | ~p.on_ground
    empty = p.structure < min_structure
    runs = _stretches(sampled, empty)
    return {
        "ground_error_max_m": float(gap[~steep].max()),
        "ground_error_p99_m": float(np.percentile(gap[~steep], 99)),
        "frames_ground_off_5cm": int(bad_ground.sum()),
        "frames_steeper_than_roads": int(steep.sum()),
        "camera_above_road_max_m": float(CAMERA_HEIGHT_M + gap[steep].max()) if steep.any() else CAMERA_HEIGHT_M,
        "first_frames_ground_off": [int(i) for i in np.flatnonzero(bad_ground)[:10]],
        "headroom_min_m": float(p.headroom.min()),
        "clearance_min_m": float(p.lateral.min()),
        "clearance_min_not_cars_m": float(p.lateral_not_cars.min()),
        "frames_object_within_road_half_width": int((p.lateral_not_cars < ROAD_HALF_WIDTH_M).sum()),
        "frames_car_within_2p8m": int((p.lateral < 2.8).sum()),
        "overhang_min_m": float(p.overhang.min()),
        "ahead_min_m": float(p.ahead.min()),
        "frames_object_ahead_within_5m": int((p.ahead < 5.0).sum()),
        "first_frames_object_ahead": [int(i) for i in np.flatnonzero(p.ahead < 5.0)[:10]],
        "frames_camera_inside_object": int(p.inside.sum()),
        "structure_median": float(np.median(p.structure)),
        "structure_p05": float(np.percentile(p.structure, 5)),
        "structure_min": float(p.structure.min()),
        "sky_median": float(np.median(p.sky)),
        "holes_median": float(np.median(p.holes)),
        "holes_p95": float(np.percentile(p.holes, 95)),
        "holes_max": float(p.holes.max()),
        "fraction_frames_little_structure": float(empty.mean()),
        "fraction_frames_structure_below_0p15": float((p.structure < 0.15).mean()),
        "fraction_frames_structure_below_0p25": float((p.structure < 0.25).mean()),
        "longest_empty_stretch_frames": int(max((b - a + step for a, b in runs), default=0)),
        "empty_stretches": runs[:20],
    }


def _render_speed(world: World, T: np.ndarray, start: int, frames: int) -> dict:
    renderer = Renderer(world, synth_intrinsics(416, 128), 416, 128, BASELINE_M)
    renderer.render(T[start], frame=start)
    stop = min(start + frames, len(T))
    t0 = time.perf_counter()
    for i in range(start, stop):
        renderer.render(T[i], frame=i)
    wall = time.perf_counter() - t0
    return {"render_frames": stop - start, "render_fps_416x128": (stop - start) / wall}


def check_sequence(seq: str, poses_dir: str, step: int, width: int, height: int, min_structure: float,
                   render_frames: int, render_start: int) -> dict:
    """All figures of one sequence (run in a fresh process: the peak RSS is this world's)."""
    poses = Path(poses_dir) / f"{seq}.txt"
    n = sum(1 for line in poses.read_text().splitlines() if line.strip())
    params = make_params(seq, frames=n, poses=poses, width=416, height=128)
    t0 = time.perf_counter()
    T, world = sequence_world(params)
    build_s = time.perf_counter() - t0
    rss_build = _peak_rss_mb()
    centres = T[:, :3, 3]
    result = {
        "seq": seq,
        "frames": n,
        "path_length_m": float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()),
        "height_range_m": float(np.ptp(centres[:, 1])),
        "build_s": build_s,
        "peak_rss_build_mb": rss_build,
        "triangles": int(len(world.static.triangles)),
        "object_triangles": int((world.static.material != mat.GROUND).sum()),
        "path_map_shape": list(world.path_map.distance.shape),
        "path_map_mb": world.path_map.distance.nbytes / 2**20,
        "views": world.n_views,
    }
    views = np.array([world.view_index(i) for i in range(n)])
    sampled = np.arange(0, n, step)
    probes = _Probes.empty(n, len(sampled))
    dirs_cam = _view_dirs(width, height)
    t0 = time.perf_counter()
    for view in np.unique(views):
        mesh = world.static_view(int(view))
        full = _scene(mesh, np.ones(len(mesh.material), bool))
        objects = _scene(mesh, mesh.material != mat.GROUND)
        frames = np.flatnonzero(views == view)
        _probe_ground(mesh, full, T, frames, probes)
        _probe_clearance(mesh, objects, T, frames, probes)
        _probe_structure(mesh, full, T, np.intersect1d(frames, sampled), dirs_cam, probes, sampled)
    result["check_s"] = time.perf_counter() - t0
    result.update(_summary(probes, T, sampled, step, min_structure))
    if render_frames > 0:
        result.update(_render_speed(world, T, render_start, render_frames))
    else:
        Renderer(world, synth_intrinsics(416, 128), 416, 128, BASELINE_M)
    result["peak_rss_mb"] = _peak_rss_mb()
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seq", nargs="+", default=[f"{i:02d}" for i in range(11)], help="sequences (default 00-10)")
    p.add_argument("--poses-dir", default=str(DEFAULT_POSES), help=f"folder of NN.txt trajectories (default {DEFAULT_POSES})")
    p.add_argument("--step", type=int, default=10, help="render the structure view every STEP frames (default 10)")
    p.add_argument("--view", type=int, nargs=2, default=(104, 32), metavar=("W", "H"), help="structure view size (default 104 32)")
    p.add_argument("--min-structure", type=float, default=0.05,
                   help="a view with fewer object pixels than this fraction is empty (default 0.05)")
    p.add_argument("--render-frames", type=int, default=0, help="also time the renderer over this many frames")
    p.add_argument("--render-start", type=int, default=0, help="first frame of the timed render (default 0)")
    p.add_argument("--json", type=Path, default=None, help="write the figures of all sequences to this file")
    args = p.parse_args()
    results = []
    for seq in args.seq:
        with ProcessPoolExecutor(max_workers=1, mp_context=get_context("spawn")) as pool:
            result = pool.submit(check_sequence, f"{int(seq):02d}" if seq.isdigit() else seq, args.poses_dir,
                                 args.step, args.view[0], args.view[1], args.min_structure, args.render_frames,
                                 args.render_start).result()
        print(json.dumps(result), flush=True)
        results.append(result)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1) + "\n")
    bad = [r["seq"] for r in results if r["frames_ground_off_5cm"] or r["headroom_min_m"] < 3.0
           or r["frames_object_within_road_half_width"] or r["frames_car_within_2p8m"]
           or r["frames_object_ahead_within_5m"] or r["frames_camera_inside_object"]
           or r["fraction_frames_little_structure"] > 0.0]
    print(f"checked {len(results)} sequences; with findings: {', '.join(bad) if bad else 'none'}")


if __name__ == "__main__":
    main()
