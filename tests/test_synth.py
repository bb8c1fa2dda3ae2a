"""Synthetic KITTI-format sequences: layout, determinism, and that images, depth and poses agree."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from tests.conftest import REPO, shared_path
from vo.cli import synth as synth_cli
from vo.data.images import to_gray
from vo.data.kitti import KittiOdometrySequence, KittiRawDrive
from vo.data.synth import BASELINE_M, ensure_sequence, raw_drive_dir, sequence_trajectory, synth_intrinsics
from vo.data.synth import materials as mat
from vo.data.synth.world import CAMERA_HEIGHT_M, ROAD_HALF_WIDTH_M, Mesh, World, build_world
from vo.data.synth.writer import RAW_DATE, is_complete, make_params, sequence_world
from vo.errors import DataError, TrajectoryFileError
from vo.geometry import project, relative_pose, se3_exp, se3_inverse, transform_points, unproject
from vo.trajectory_io import read_kitti, write_kitti

#: Median absolute grey-level difference (0..255) allowed between frame t and frame t+1 (or the
#: right image) warped into t with the ground truth, on pixels visible in both. Seen at 416x128
#: (sequences 00, 01, 04, 09, first 4 frames, SYNTH_VERSION 4): correct 0.48-0.76 (bilinear
#: resampling, 8-bit quantisation, mip blending); pose off by 1 degree 5.6-8.3; depth x 1.1:
#: 1.49-2.01; stereo (frames 1, 2) correct 0.28-0.4, baseline x 1.1: 1.5-2.05. The bound sits
#: between the correct and the perturbed values.
PHOTOMETRIC_BOUND = 1.2


@pytest.fixture(scope="module")
def seq_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return ensure_sequence(tmp_path_factory.mktemp("synth"), "04", frames=4, progress=False)


def _warp(image_src: np.ndarray, depth_ref: np.ndarray, T_src_ref: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, ...]:
    """The source image sampled at the projections of the reference pixels; plus (u, v) and z there."""
    uv, z = project(transform_points(T_src_ref, unproject(depth_ref, K)), K)
    mx = np.nan_to_num(uv[..., 0], nan=-100.0).astype(np.float32)
    my = np.nan_to_num(uv[..., 1], nan=-100.0).astype(np.float32)
    warped = cv2.remap(image_src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    return warped, mx, my, z


def _visible(depth_ref: np.ndarray, depth_src: np.ndarray, T_src_ref: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Reference pixels seen in the source: valid depth, in view, and not occluded there.

    Not occluded: the source depth interpolated at the projection agrees with the projected depth
    within 5 %, and no sky (depth 0) lies in the 3x3 neighbourhood of the projection.
    """
    H, W = depth_ref.shape
    _, mx, my, z = _warp(depth_src, depth_ref, T_src_ref, K)
    in_view = (depth_ref > 0) & (mx >= 0) & (mx <= W - 2) & (my >= 0) & (my <= H - 2)
    d_src = cv2.remap(depth_src, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    no_sky = cv2.erode(depth_src, np.ones((3, 3), np.uint8))
    no_sky_at = no_sky[np.clip(np.round(my), 0, H - 1).astype(int), np.clip(np.round(mx), 0, W - 1).astype(int)] > 0
    return in_view & (np.abs(d_src - z) < 0.05 * z) & no_sky_at


def _photometric_error(ref: np.ndarray, src: np.ndarray, depth: np.ndarray, T_src_ref: np.ndarray, K: np.ndarray,
                       mask: np.ndarray) -> float:
    warped, *_ = _warp(src, depth, T_src_ref, K)
    ok = mask & (warped >= 0)
    assert ok.mean() > 0.3, "too few comparable pixels for a meaningful test"
    return float(np.median(np.abs(warped[ok] - ref[ok])))


def _gray(image: np.ndarray) -> np.ndarray:
    return to_gray(image).astype(np.float32)


def test_reader_reads_what_was_written(seq_root: Path) -> None:
    seq = KittiOdometrySequence(seq_root, "04", camera=2, with_right=True, with_depth=True)
    assert len(seq) == 4
    np.testing.assert_allclose(seq.K, synth_intrinsics(416, 128), atol=1e-9)
    assert seq.K[0, 0] == pytest.approx(721.5377 * 416 / 1242)
    assert seq.baseline == pytest.approx(BASELINE_M, abs=1e-9)
    expected = sequence_trajectory(make_params("04", frames=4))
    np.testing.assert_allclose(seq.gt.T_world_cam, expected, atol=1e-9)
    np.testing.assert_allclose(seq.gt.T_world_cam[0], np.eye(4), atol=1e-12)
    np.testing.assert_allclose(np.diff(seq.timestamps), 0.1)
    frame = seq[2]
    assert frame.image.shape == (128, 416, 3) and frame.right_image.shape == (128, 416, 3)
    sky = frame.depth == 0
    assert 0.05 < sky.mean() < 0.6, "sky at the top, geometry below"
    assert sky[:10].mean() > sky[-10:].mean()
    assert frame.depth[frame.depth > 0].min() > 0.5


def test_temporal_photometric_consistency(seq_root: Path) -> None:
    """Frame t+1 warped into t with ground-truth depth and pose matches; 1 degree or depth x 1.1 do not.

    The visibility mask comes from the ground truth and is reused for the perturbed warps, so the
    perturbations are judged on the same pixels.
    """
    seq = KittiOdometrySequence(seq_root, "04", camera=2, with_depth=True)
    K = seq.K
    for t in range(len(seq) - 1):
        ref, src = seq[t], seq[t + 1]
        T_src_ref = relative_pose(src.T_world_cam_gt, ref.T_world_cam_gt)
        mask = _visible(ref.depth, src.depth, T_src_ref, K)
        g_ref, g_src = _gray(ref.image), _gray(src.image)
        good = _photometric_error(g_ref, g_src, ref.depth, T_src_ref, K, mask)
        yaw = _photometric_error(g_ref, g_src, ref.depth, se3_exp([0, np.radians(1.0), 0, 0, 0, 0]) @ T_src_ref, K, mask)
        scaled = _photometric_error(g_ref, g_src, ref.depth * 1.1, T_src_ref, K, mask)
        assert good < PHOTOMETRIC_BOUND, f"frame {t}: {good:.2f} grey levels with the ground truth"
        assert yaw > PHOTOMETRIC_BOUND, f"frame {t}: a 1 degree pose error went unnoticed ({yaw:.2f})"
        assert scaled > PHOTOMETRIC_BOUND, f"frame {t}: depth x 1.1 went unnoticed ({scaled:.2f})"


def test_stereo_photometric_consistency(seq_root: Path) -> None:
    """The right image warped into the left with the 0.54 m baseline matches; a wrong baseline does not.

    Occlusion is judged with a disparity z-buffer: a left pixel is hidden in the right image when a
    nearer left pixel lands on the same right pixel.
    """
    seq = KittiOdometrySequence(seq_root, "04", camera=2, with_right=True, with_depth=True)
    K, frame = seq.K, seq[1]
    H, W = frame.depth.shape
    T_left_right = np.eye(4)
    T_left_right[0, 3] = seq.baseline  # the right camera sits at +x of the left one
    T_right_left = se3_inverse(T_left_right)
    valid = frame.depth > 0
    disparity = np.where(valid, K[0, 0] * seq.baseline / np.where(valid, frame.depth, 1.0), 0.0)
    u_right = np.arange(W)[None, :] - disparity
    rows = np.repeat(np.arange(H)[:, None], W, axis=1)
    nearest = np.zeros((H, W))
    for col in (np.floor(u_right), np.ceil(u_right)):
        c = np.clip(col, 0, W - 1).astype(int)
        np.maximum.at(nearest, (rows[valid], c[valid]), disparity[valid])
    hidden = np.zeros((H, W), bool)
    for col in (np.floor(u_right), np.ceil(u_right)):
        c = np.clip(col, 0, W - 1).astype(int)
        hidden |= disparity < nearest[rows, c] - 0.5
    mask = valid & ~hidden & (u_right >= 0) & (u_right <= W - 2)
    g_left, g_right = _gray(frame.image), _gray(frame.right_image)
    good = _photometric_error(g_left, g_right, frame.depth, T_right_left, K, mask)
    T_wrong = T_right_left.copy()
    T_wrong[0, 3] *= 1.1
    wrong = _photometric_error(g_left, g_right, frame.depth, T_wrong, K, mask)
    assert good < PHOTOMETRIC_BOUND, f"stereo: {good:.2f} grey levels with the true baseline"
    assert wrong > PHOTOMETRIC_BOUND, f"stereo: a 10 % baseline error went unnoticed ({wrong:.2f})"


def test_deterministic_and_every_sequence_differs(tmp_path: Path) -> None:
    for out in ("a", "b"):
        synth_cli.main(["--out", str(tmp_path / out), "--seq", "07", "--frames", "3", "--width", "96", "--height",
                        "32", "--no-progress"])
    ensure_sequence(tmp_path / "a", "08", frames=3, width=96, height=32, progress=False)
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    seq07 = [p for p in files_a if "08" not in p.parts and p.name != "08.txt"]
    assert seq07 == files_b and len(seq07) == 3 * 3 + 4  # 3 frames x (2 images + depth), calib, times, marker, poses
    for rel in seq07:
        assert (tmp_path / "a" / rel).read_bytes() == (tmp_path / "b" / rel).read_bytes(), rel
    image_7 = (tmp_path / "a/sequences/07/image_2/000002.png").read_bytes()
    image_8 = (tmp_path / "a/sequences/08/image_2/000002.png").read_bytes()
    assert image_7 != image_8
    T7 = read_kitti(tmp_path / "a/poses/07.txt").T_world_cam
    T8 = read_kitti(tmp_path / "a/poses/08.txt").T_world_cam
    assert not np.allclose(T7, T8)


def test_frames_do_not_change_the_world(tmp_path: Path) -> None:
    """A longer sequence of the same id starts with byte-identical frames and poses."""
    short = ensure_sequence(tmp_path / "short", "10", frames=2, width=64, height=24, progress=False)
    long = ensure_sequence(tmp_path / "long", "10", frames=6, width=64, height=24, progress=False)
    for cam in ("image_2", "image_3", "depth_2"):
        for i in range(2):
            rel = Path("sequences/10") / cam / f"{i:06d}.png"
            assert (short / rel).read_bytes() == (long / rel).read_bytes(), rel
    T_short = read_kitti(short / "poses/10.txt").T_world_cam
    np.testing.assert_array_equal(T_short, read_kitti(long / "poses/10.txt").T_world_cam[:2])


def test_poses_file_drives_the_camera(tmp_path: Path) -> None:
    gt_file = shared_path("kitti_gt_poses", "09.txt")
    synth_cli.main(["--out", str(tmp_path), "--seq", "19", "--poses", str(gt_file), "--frames", "5", "--width", "64",
                    "--height", "24", "--no-progress"])
    given = read_kitti(gt_file).T_world_cam[:5]
    expected = np.linalg.inv(given[0]) @ given
    written = read_kitti(tmp_path / "poses" / "19.txt").T_world_cam
    np.testing.assert_allclose(written, expected, atol=1e-6)
    assert len(KittiOdometrySequence(tmp_path, "19", camera=2)) == 5


def test_raw_layout_is_readable(tmp_path: Path) -> None:
    root = ensure_sequence(tmp_path, "12", frames=3, width=80, height=32, layout="raw", progress=False)
    drive = KittiRawDrive(root, RAW_DATE, 12, camera=2)
    assert drive.drive_dir == raw_drive_dir(root, "12")
    assert len(drive) == 3
    np.testing.assert_allclose(drive.K, synth_intrinsics(80, 32), atol=1e-9)
    np.testing.assert_allclose(drive.timestamps, [0.0, 0.1, 0.2], atol=1e-6)
    assert drive[0].image.shape == (32, 80, 3)
    assert len(KittiRawDrive(root, RAW_DATE, 12, camera=3)) == 3


def test_default_trajectory_speed_and_turns() -> None:
    T = sequence_trajectory(make_params("00", frames=300))
    np.testing.assert_allclose(T[0], np.eye(4), atol=1e-12)
    steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    assert steps.min() >= 0.5 and steps.max() <= 1.5
    forward = T[:, :3, 2]
    heading = np.unwrap(np.arctan2(forward[:, 0], forward[:, 2]))
    yaw_rate = np.degrees(np.diff(heading))  # + = turning right (towards +x)
    assert np.sum(yaw_rate[yaw_rate > 0.5]) > 40.0, "no right turn"
    assert np.sum(yaw_rate[yaw_rate < -0.5]) < -40.0, "no left turn"
    tilt = np.degrees(np.arccos(np.clip(T[:, 1, 1], -1.0, 1.0)))  # camera down axis vs world down
    assert 0.05 < tilt.max() < 5.0, "small pitch and roll"


def test_ensure_sequence_caches_and_rerenders(tmp_path: Path) -> None:
    ensure_sequence(tmp_path, "03", frames=2, width=64, height=24, progress=False)
    image = tmp_path / "sequences/03/image_2/000000.png"
    stamp = image.stat().st_mtime_ns
    ensure_sequence(tmp_path, "03", frames=2, width=64, height=24, progress=False)
    assert image.stat().st_mtime_ns == stamp, "a complete sequence with the same arguments is reused"
    ensure_sequence(tmp_path, "03", frames=3, width=64, height=24, progress=False)
    assert len(list((tmp_path / "sequences/03/image_2").iterdir())) == 3
    assert json.loads((tmp_path / "sequences/03/synth.json").read_text())["frames"] == 3


def test_interrupted_render_leaves_nothing_complete(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from vo.data.synth import writer

    calls = {"n": 0}
    original = writer.Renderer.render

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self, *args, **kwargs)

    monkeypatch.setattr(writer.Renderer, "render", failing)
    with pytest.raises(KeyboardInterrupt):
        ensure_sequence(tmp_path, "05", frames=3, width=64, height=24, progress=False)
    assert not (tmp_path / "sequences" / "05").exists()
    assert list((tmp_path / "sequences").iterdir()) == []
    assert not is_complete(tmp_path, make_params("05", frames=3, width=64, height=24))


def test_refuses_to_overwrite_a_real_sequence(tmp_path: Path) -> None:
    (tmp_path / "sequences" / "06" / "image_2").mkdir(parents=True)
    with pytest.raises(DataError, match="not a synthetic sequence"):
        ensure_sequence(tmp_path, "06", frames=2, width=64, height=24, progress=False)


def test_cli_bad_poses_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0 0 0 1 0\n")
    with pytest.raises(TrajectoryFileError, match="bad.txt:1"):
        synth_cli.main(["--out", str(tmp_path / "out"), "--seq", "01", "--poses", str(bad)])
    with pytest.raises(TrajectoryFileError, match="not found"):
        synth_cli.main(["--out", str(tmp_path / "out"), "--seq", "01", "--poses", str(tmp_path / "missing.txt")])
    short = tmp_path / "short.txt"
    short.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n")
    with pytest.raises(TrajectoryFileError, match="fewer than the 5 frames"):
        synth_cli.main(["--out", str(tmp_path / "out"), "--seq", "01", "--poses", str(short), "--frames", "5"])
    from vo.cli.entry_points import _launch

    assert _launch("vo.cli.synth", ["--out", str(tmp_path / "out"), "--seq", "01", "--poses", str(bad)]) == 1
    assert "bad.txt" in capsys.readouterr().err
    assert not (tmp_path / "out" / "sequences" / "01").exists()


def test_exposure_changes_and_moving_object_are_off_by_default(tmp_path: Path) -> None:
    plain = ensure_sequence(tmp_path / "plain", "02", frames=3, width=96, height=32, progress=False)
    extra = ensure_sequence(tmp_path / "extra", "02", frames=3, width=96, height=32, exposure_changes=True,
                            moving_object=True, progress=False)
    a = KittiOdometrySequence(plain, "02", camera=2, with_depth=True)
    b = KittiOdometrySequence(extra, "02", camera=2, with_depth=True)
    np.testing.assert_allclose(a.gt.T_world_cam, b.gt.T_world_cam)
    moved = [np.mean(b[i].depth != a[i].depth) for i in range(3)]
    assert min(moved) > 0.001, "the moving car shows up in the depth"
    ratios = [b[i].image.mean() / a[i].image.mean() for i in range(3)]
    assert np.ptp(ratios) > 0.005, "the exposure changes over time"


_DOWN = np.array([0.0, 1.0, 0.0])
_CAR_MATERIALS = (mat.PAINT, mat.GLASS, mat.RUBBER)


def _cast(mesh: Mesh, keep: np.ndarray, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance, triangle id of ``mesh``) of the first hit of each ray on the triangles where ``keep``."""
    scene = o3d.t.geometry.RaycastingScene()
    ids = np.flatnonzero(keep)
    scene.add_triangles(o3d.core.Tensor(mesh.vertices), o3d.core.Tensor(mesh.triangles[ids].astype(np.uint32)))
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([origins, dirs], axis=1).astype(np.float32)))
    t, prim = hit["t_hit"].numpy(), hit["primitive_ids"].numpy().astype(np.int64)
    return t, np.where(np.isfinite(t), ids[np.minimum(prim, len(ids) - 1)], -1)


def _ground_below(world: World, T: np.ndarray) -> np.ndarray:
    """Distance from every camera straight down to the ground of the view its frame sees (inf: none)."""
    gap = np.full(len(T), np.inf)
    views = np.array([world.view_index(i) for i in range(len(T))])
    for view in np.unique(views):
        mesh, frames = world.static_view(int(view)), np.flatnonzero(views == view)
        t, tri = _cast(mesh, np.ones(len(mesh.material), bool), T[frames, :3, 3], np.tile(_DOWN, (len(frames), 1)))
        gap[frames] = np.where(mesh.material[tri] == mat.GROUND, t, -np.inf)
    return gap


#: Pieces of KITTI ground truth whose height changes most relative to their first camera (the
#: world's frame: a constant slope the first camera already pitches along would not count), 80
#: frames each: 09 frames 240-319 climb 9.3 m over 95 m, 10 frames 705-784 climb 7.0 m over 73 m.
_HILLS = (("09", 240), ("10", 705))


@pytest.mark.parametrize(("seq", "start"), _HILLS)
def test_world_along_a_real_climb(tmp_path: Path, seq: str, start: int) -> None:
    """Along a climbing piece of a KITTI trajectory: ground 1.65 m below every camera, structure in
    every view, nothing within the road's half width of the path (parked cars stay off the lanes).
    """
    T_gt = read_kitti(shared_path("kitti_gt_poses", f"{seq}.txt")).T_world_cam[start : start + 80]
    poses = tmp_path / "piece.txt"
    write_kitti(poses, T_gt)
    T, world = sequence_world(make_params(f"9{seq}", frames=len(T_gt), poses=poses, width=104, height=32))
    assert np.ptp(T[:, 1, 3]) > 6.5, "the piece climbs"
    gap = _ground_below(world, T)
    np.testing.assert_allclose(gap, CAMERA_HEIGHT_M, atol=0.03, err_msg="the ground follows the camera's height")
    mesh = world.static_view(0)
    assert world.n_views == 1
    objects = mesh.material != mat.GROUND
    # Structure: a 104 x 32 view of every frame; pixels that see an object within 100 m.
    K = synth_intrinsics(104, 32)
    u, v = np.meshgrid(np.arange(104.0), np.arange(32.0))
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1).reshape(-1, 3)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    world_dirs = np.einsum("nij,pj->npi", T[:, :3, :3], dirs).reshape(-1, 3)
    origins = np.repeat(T[:, :3, 3], len(dirs), axis=0)
    t, tri = _cast(mesh, np.ones(len(objects), bool), origins, world_dirs)
    structure = ((tri >= 0) & objects[tri] & (t < 100.0)).reshape(len(T), -1).mean(axis=1)
    assert structure.min() > 0.15, f"frame {int(np.argmin(structure))} sees {structure.min():.0%} structure"
    # Clearance: rays across the road from its centre line, at heights a car fills.
    fwd = T[:, :3, 2] * [1.0, 0.0, 1.0]
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    right = np.stack([fwd[:, 2], np.zeros(len(T)), -fwd[:, 0]], axis=1)
    road = T[:, :3, 3] + CAMERA_HEIGHT_M * _DOWN
    for h in (0.3, 1.0, 2.0):
        for side in (-1.0, 1.0):
            t, tri = _cast(mesh, objects, road - h * _DOWN, side * right)
            car = np.isin(mesh.material[tri], _CAR_MATERIALS) & (tri >= 0)
            assert t[~car].min() > ROAD_HALF_WIDTH_M, f"an object {t[~car].min():.2f} m from the path"
            assert t[car].min(initial=np.inf) > 2.8, "a parked car in the lane"
    for offset in (0.0, BASELINE_M):  # straight ahead of both cameras
        t, _ = _cast(mesh, objects, T[:, :3, 3] + offset * T[:, :3, 0], T[:, :3, 2])
        assert t.min() > 5.0, f"an object {t.min():.1f} m ahead of a camera"


def test_ground_follows_each_pass_where_the_path_comes_back() -> None:
    """A lap that ends 3 m above where it started, over the same road: each pass sees its own ground.

    Real trajectories come back to a street at another height (KITTI 09 closes its loop 3.2 m off,
    08 crosses itself up to 6.5 m off); one static ground cannot follow both passes, so frames of
    each pass see a view whose ground follows that pass.

    Checked in a child process: in the whole suite (never alone, nor after any subset of the
    earlier test files tried) building this world segfaulted in scipy's cKDTree construction,
    after the tests that train torch networks in the test process had run; cause not found.
    """
    proc = subprocess.run([sys.executable, "-c", "from tests.test_synth import check_lap_world; check_lap_world()"],
                          cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def check_lap_world() -> None:
    """The body of :func:`test_ground_follows_each_pass_where_the_path_comes_back`."""
    n, radius = 480, 400.0 / (2 * np.pi)  # 1 m a frame round a 400 m circle, then 80 m of it again
    angle = np.arange(n) / radius
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3], T[:, 2, 3] = radius * (1 - np.cos(angle)), radius * np.sin(angle)
    T[:, 1, 3] = -3.0 * np.arange(n) / 400.0  # y is down: it climbs 3 m a lap
    c, s_ = np.cos(angle), np.sin(angle)
    T[:, 0, 0], T[:, 0, 2], T[:, 2, 0], T[:, 2, 2] = c, s_, -s_, c  # heading along the circle
    world = build_world(T, np.random.default_rng(3))
    assert world.n_views > 1
    gap = _ground_below(world, T)
    np.testing.assert_allclose(gap, CAMERA_HEIGHT_M, atol=0.03, err_msg="the ground follows both passes")
    last = n - 1  # on the second pass, 3 m above frame 79
    assert world.view_index(79) != world.view_index(last)
    assert world.view_index(T_world_cam=T[last]) == world.view_index(last), "a pose without its frame finds its pass"
