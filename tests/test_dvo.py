"""DVO (vo/dvo.py): known motions on rendered pairs, the real TUM pairs, degenerate input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import shared_path
from dvo_scene import K_416, PlaneWorld, load_tum_pair, open3d_odometry, pose_errors

from vo.dvo import DvoConfig, DvoReference, estimate_relative_pose
from vo.geometry import depth_pyramid, image_pyramid, pyramid_intrinsics, se3_exp, se3_inverse


@pytest.fixture(scope="module")
def world() -> PlaneWorld:
    return PlaneWorld(seed=0)


@pytest.fixture(scope="module")
def reference_view(world: PlaneWorld) -> tuple[np.ndarray, np.ndarray]:
    return world.render(np.eye(4))


def _check_result_is_finite(result) -> None:
    assert np.all(np.isfinite(result.T_cur_ref))
    assert np.all(np.isfinite(result.information))
    assert np.isfinite(result.in_view_fraction)
    assert not np.isnan(result.photometric_error)


def test_recovers_known_motion(world, reference_view):
    """0.8 m forward, 1 deg yaw plus small pitch/roll/side motion, ground-truth depth."""
    T_world_cur = se3_exp([0.003, np.radians(1.0), 0.002, 0.1, -0.03, 0.8])
    cur, _ = world.render(T_world_cur)
    gt = se3_inverse(T_world_cur)  # T_cur_ref with the reference at the origin
    result = estimate_relative_pose(*reference_view, cur, K_416)
    t_err, r_err = pose_errors(result.T_cur_ref, gt)
    motion = np.linalg.norm(gt[:3, 3])
    assert result.success
    assert t_err < 0.01 * motion
    assert r_err < 0.05
    assert result.in_view_fraction > 0.7
    info = result.information
    assert np.allclose(info, info.T) and np.linalg.eigvalsh(info)[0] > 0


def test_coarse_to_fine_recovers_what_one_level_cannot(world, reference_view):
    """2 m forward and 3 deg yaw: out of reach of the finest level alone."""
    T_world_cur = se3_exp([0.0, np.radians(3.0), 0.0, 0.2, 0.0, 2.0])
    cur, _ = world.render(T_world_cur)
    gt = se3_inverse(T_world_cur)
    motion = np.linalg.norm(gt[:3, 3])
    single = estimate_relative_pose(*reference_view, cur, K_416, DvoConfig(levels=1))
    pyramid = estimate_relative_pose(*reference_view, cur, K_416, DvoConfig(levels=5))
    t_single, r_single = pose_errors(single.T_cur_ref, gt)
    assert not single.success or t_single > 0.1 * motion or r_single > 1.0
    t_err, r_err = pose_errors(pyramid.T_cur_ref, gt)
    assert pyramid.success
    assert t_err < 0.01 * motion and r_err < 0.05


def test_initial_pose_is_used(world, reference_view):
    """Started at the truth, DVO stays there (and takes few iterations)."""
    T_world_cur = se3_exp([0.0, np.radians(2.0), 0.0, 0.0, 0.0, 1.5])
    cur, _ = world.render(T_world_cur)
    gt = se3_inverse(T_world_cur)
    ref = DvoReference(*reference_view, K_416)
    from_gt = ref.track(cur, gt)
    from_identity = ref.track(cur)
    assert from_gt.success and from_identity.success
    assert pose_errors(from_gt.T_cur_ref, gt)[0] < 0.01 * 1.5
    assert from_gt.iterations < from_identity.iterations


def test_a_good_guess_survives_coarse_levels_that_prefer_another_minimum() -> None:
    """A sharp turn of an unseen vo-synth world (26, frames 419 -> 422: 1.9 m forward, 7 deg of
    yaw) with its exact depth and a car that drives with the camera: the 26x8 and 52x16 levels
    (69 and 317 pixels, the car a large part of them) prefer a 1.2 m sideways slide to the true
    motion, and the finer levels cannot climb back out of it. A level whose coarser levels moved
    the guess by more than a pixel of the coarsest level compares their pose with the guess and
    starts from the one it prefers (``recheck_guess``): from a guess 11-22 cm and 0.26-0.46 deg
    off, the truth; without it, 2.2 m off."""
    from vo.data.synth.render import Renderer
    from vo.data.synth.writer import BASELINE_M, make_params, sequence_look, sequence_world, synth_intrinsics

    params = make_params("26", frames=600, look="varied", moving_object=True)
    T, world = sequence_world(params)
    K = synth_intrinsics(416, 128)
    renderer = Renderer(world, K, 416, 128, BASELINE_M, look=sequence_look(params))
    ref, cur = (renderer.render(T[i], frame=i, T_world_mover=world.T_world_mover[i]) for i in (419, 422))
    ref_gray, cur_gray = (cv2.cvtColor(f.left, cv2.COLOR_RGB2GRAY) for f in (ref, cur))
    truth = se3_inverse(T[422]) @ T[419]
    baseline = np.linalg.norm(truth[:3, 3])
    checked = DvoReference(ref_gray, ref.depth_left, K, DvoConfig(depth_relative_error=0.0, recheck_guess=True))
    unchecked = DvoReference(ref_gray, ref.depth_left, K, DvoConfig(depth_relative_error=0.0, recheck_guess=False))
    for offset in ([0.002, 0.004, 0.0, 0.05, 0.02, 0.1], [-0.003, -0.005, 0.001, -0.05, 0.0, -0.15],
                   [0.0, 0.008, 0.0, 0.1, 0.0, 0.2]):
        guess = se3_exp(offset) @ truth
        result = checked.track(cur_gray, guess)
        t_err, r_err = pose_errors(result.T_cur_ref, truth)
        assert result.success
        assert t_err < 0.01 * baseline and r_err < 0.05
        t_off, _ = pose_errors(unchecked.track(cur_gray, guess).T_cur_ref, truth)
        assert t_off > 0.5 * baseline  # the scene does what the docstring says


@pytest.mark.shared
@pytest.mark.parametrize("case", ["case_1", "case_2"])
def test_tum_pairs_with_real_depth(case):
    """Real fr1/xyz pairs, real Kinect depth of the reference, full 640x480, default settings.

    Bound: translation error < 8 mm and rotation error < 0.35 deg, and at least 3x smaller
    than the motion itself (case_1 moves 21.6 mm / 1.38 deg, case_2 52.1 mm / 2.66 deg).
    Measured: case_1 5.9 mm / 0.22 deg, case_2 4.8 mm / 0.14 deg. Open3D's
    ``compute_rgbd_odometry`` (hybrid photometric + depth term, depth_max 4 m, its default
    20/10/5 iterations) gets 5.5 mm / 0.19 deg on case_1, using the current frame's depth too;
    it cannot run on case_2, which has no current depth. We assert DVO stays within 1.5x of
    Open3D's errors (+1 mm, +0.05 deg) on case_1. The images are not undistorted: see
    ``load_tum_pair`` (undistorting raises both methods' errors, e.g. DVO to 8.0 mm / 0.35 deg).
    """
    pair = load_tum_pair(shared_path("tum_fr1xyz", case))
    result = estimate_relative_pose(pair.ref_gray, pair.ref_depth, pair.cur_gray, pair.K)
    t_err, r_err = pose_errors(result.T_cur_ref, pair.T_cur_ref)
    t_motion, r_motion = pose_errors(np.eye(4), pair.T_cur_ref)
    assert result.success
    assert t_err < 0.008 and r_err < 0.35
    assert t_err < t_motion / 3 and r_err < r_motion / 3
    if pair.cur_depth is not None:
        ok, T_o3d = open3d_odometry(pair.ref_rgb, pair.ref_depth, pair.cur_rgb, pair.cur_depth, pair.K, 4.0)
        t_o3d, r_o3d = pose_errors(T_o3d, pair.T_cur_ref)
        assert ok
        assert t_err < 1.5 * t_o3d + 0.001 and r_err < 1.5 * r_o3d + 0.05


def _assert_failed_at(result, T_init: np.ndarray) -> None:
    _check_result_is_finite(result)
    assert not result.success
    np.testing.assert_array_equal(result.T_cur_ref, T_init)
    np.testing.assert_array_equal(result.information, np.zeros((6, 6)))


def test_flat_image_fails_cleanly():
    flat = np.full((128, 416), 100, np.uint8)
    depth = np.full((128, 416), 10.0, np.float32)
    _assert_failed_at(estimate_relative_pose(flat, depth, flat, K_416), np.eye(4))


def test_no_depth_fails_cleanly(reference_view):
    image, _ = reference_view
    for depth in (np.zeros_like(image), np.full_like(image, np.nan), np.full_like(image, -1.0)):
        _assert_failed_at(estimate_relative_pose(image, depth, image, K_416), np.eye(4))


def test_everything_out_of_view_fails_cleanly(reference_view):
    image, depth = reference_view
    T_init = se3_exp([0.0, 0.0, 0.0, 500.0, 0.0, 0.0])
    _assert_failed_at(estimate_relative_pose(image, depth, image, K_416, T_init=T_init), T_init)
    behind = se3_exp([0.0, np.pi, 0.0, 0.0, 0.0, 0.0])
    _assert_failed_at(estimate_relative_pose(image, depth, image, K_416, T_init=behind), behind)


def test_non_finite_pixels_are_ignored(world, reference_view):
    """NaN depth in part of the reference and NaN pixels in the current image: still a good pose."""
    image, depth = reference_view
    depth = depth.copy()
    depth[:, :100] = np.nan
    T_world_cur = se3_exp([0.0, np.radians(1.0), 0.0, 0.0, 0.0, 0.8])
    cur, _ = world.render(T_world_cur)
    cur[60:64, 200:210] = np.nan
    result = estimate_relative_pose(image, depth, cur, K_416)
    _check_result_is_finite(result)
    assert result.success
    assert pose_errors(result.T_cur_ref, se3_inverse(T_world_cur))[0] < 0.01 * 0.8


def test_shape_errors_are_reported(reference_view):
    image, depth = reference_view
    with pytest.raises(ValueError, match="greyscale"):
        DvoReference(np.dstack([image] * 3), depth, K_416)
    with pytest.raises(ValueError, match="shape"):
        DvoReference(image, depth[:, :-1], K_416)
    with pytest.raises(ValueError, match="current image"):
        DvoReference(image, depth, K_416).track(image[:-2])


def test_pyramid_levels_are_consistent(reference_view):
    """A point seen at full size lands at the matching pixel of every level (pixel-centre rule)."""
    _, depth = reference_view
    images = image_pyramid(np.arange(128 * 416, dtype=np.float32).reshape(128, 416), 5)
    depths = depth_pyramid(depth, 5)
    assert [im.shape for im in images] == [(128 >> i, 416 >> i) for i in range(5)]
    assert [d.shape for d in depths] == [im.shape for im in images]
    K2 = pyramid_intrinsics(K_416, 2)
    # The 4x4 block mean of a linear ramp equals the ramp at the block centre.
    u, v = 13, 7
    centre_u = (u - K2[0, 2]) / K2[0, 0] * K_416[0, 0] + K_416[0, 2]
    centre_v = (v - K2[1, 2]) / K2[1, 1] * K_416[1, 1] + K_416[1, 2]
    assert images[2][v, u] == pytest.approx(centre_v * 416 + centre_u, abs=1e-2)


def testdepth_edges_are_masked_and_planes_kept() -> None:
    from vo.dvo import depth_edges

    H, W, cy, fy = 128, 416, 64.0, 350.0
    rows = np.arange(H, dtype=np.float64)[:, None] * np.ones((1, W))
    road = np.where(rows > cy, 1.65 * fy / np.maximum(rows - cy, 1e-9), 0.0)  # z = f h / (v - cy)
    edges = depth_edges(road, 0.05)
    assert not edges[int(cy) + 21:].any()  # log z changes by 1/(v - cy) per row: under 0.05 from 20 rows down
    step = np.full((H, W), 10.0)
    step[:, W // 2:] = 30.0
    edges = depth_edges(step * 3.7, 0.05)  # unit-free: any scale of the depth gives the same mask
    assert edges[:, W // 2 - 2: W // 2].all() and edges.sum() == 2 * (H - 2)


def test_maskingdepth_edges_helps_with_blurred_depth(tmp_path) -> None:
    """A resized (blurred at its edges) ground-truth depth, as a network at half resolution gives:
    DVO along a rendered street is markedly more accurate without the depth-edge pixels."""
    import cv2

    from vo.data.images import to_gray
    from vo.data.kitti import KittiOdometrySequence
    from vo.data.synth import ensure_sequence
    from vo.eval.snippet import snippet_ate
    from vo.tracking import Tracker, TrackingConfig

    seq = KittiOdometrySequence(ensure_sequence(tmp_path, "02", frames=60, progress=False), "02", with_depth=True)
    frames = [seq[i] for i in range(len(seq))]
    gt = np.stack([f.T_world_cam_gt for f in frames])

    def blurred(depth: np.ndarray) -> np.ndarray:
        h, w = depth.shape
        return cv2.resize(cv2.resize(depth, (w // 2, h // 2), interpolation=cv2.INTER_AREA), (w, h))

    errors = {}
    for threshold in (0.0, 0.05):
        tracker = Tracker(frames[0].K, TrackingConfig(dvo=DvoConfig(max_depth_gradient=threshold)))
        for i, f in enumerate(frames):
            tracker.track(i, f.timestamp, to_gray(f.image), blurred(f.depth))
        poses = tracker.finish()
        errors[threshold] = float(np.mean(snippet_ate(gt, np.stack([poses[i] for i in range(len(frames))])).errors))
    print(f"snippet ATE with blurred depth: all pixels {errors[0.0]:.4f} m, depth edges masked {errors[0.05]:.4f} m")
    assert errors[0.05] < 0.6 * errors[0.0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_depth_error_weighting_resists_a_tilted_depth_error(seed: int) -> None:
    """A depth 25 % too deep on one side of the image and 25 % too shallow on the other (the kind
    of structured error a network makes), 1.2 m forward with 1 deg of yaw, from a motion-model
    guess 0.2 m short: with ``depth_relative_error`` the pixels whose warp the depth decides count
    less, and the rotation and translation errors fall below half of the plain solve's."""
    world = PlaneWorld(seed=seed)
    ref, depth = world.render(np.eye(4))
    x = (np.arange(depth.shape[1]) - K_416[0, 2]) / K_416[0, 0]
    wrong = (depth * (1.0 + 0.25 * x)[None, :]).astype(np.float32)
    T_world_cur = se3_exp([0.002, np.radians(1.0), 0.001, 0.05, -0.02, 1.2])
    cur, _ = world.render(T_world_cur)
    guess = se3_inverse(se3_exp([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    errors = {}
    for eps in (0.0, 0.3):
        result = estimate_relative_pose(ref, wrong, cur, K_416, DvoConfig(depth_relative_error=eps), T_init=guess)
        assert result.success
        errors[eps] = pose_errors(result.T_cur_ref, se3_inverse(T_world_cur))
    (t_plain, r_plain), (t_weighted, r_weighted) = errors[0.0], errors[0.3]
    assert r_plain > 0.15 and t_plain > 0.08  # the depth error does bend the plain solve
    assert r_weighted < 0.5 * r_plain
    assert t_weighted < 0.5 * t_plain


def test_a_depth_error_map_takes_the_wrong_pixels_pull_away() -> None:
    """The left half of the depth up to 60 % wrong, the right half exact: a per-pixel error map
    that says so (1.5 on the left, 0 on the right, as a network's self-disagreement would) leaves
    the solve to the exact half, where the constant ``depth_relative_error`` alone weighs both
    halves alike. Translation error below 0.3x on each of three scenes, rotation below 0.75x on
    their mean."""
    t_ratio, r_plain, r_mapped = [], [], []
    for seed in (0, 1, 2):
        world = PlaneWorld(seed=seed)
        ref, depth = world.render(np.eye(4))
        x = (np.arange(depth.shape[1]) - K_416[0, 2]) / K_416[0, 0]
        bad = np.broadcast_to((x < 0)[None, :], depth.shape)
        wrong = np.where(bad, depth * (1.0 - 1.2 * x)[None, :], depth).astype(np.float32)
        T_world_cur = se3_exp([0.002, np.radians(1.0), 0.001, 0.05, -0.02, 1.2])
        cur, _ = world.render(T_world_cur)
        guess = se3_inverse(se3_exp([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
        config = DvoConfig(depth_relative_error=0.3)
        errors = []
        for error_map in (None, np.where(bad, 1.5, 0.0).astype(np.float32)):
            result = DvoReference(ref, wrong, K_416, config, depth_error=error_map).track(cur, guess)
            assert result.success
            errors.append(pose_errors(result.T_cur_ref, se3_inverse(T_world_cur)))
        (t0, r0), (t1, r1) = errors
        assert t0 > 0.15  # the wrong half does bend the solve
        t_ratio.append(t1 / t0)
        r_plain.append(r0)
        r_mapped.append(r1)
    assert max(t_ratio) < 0.3
    assert np.mean(r_mapped) < 0.75 * np.mean(r_plain)


def test_a_depth_error_map_adds_to_the_constant_error(world, reference_view) -> None:
    """With a map ``m`` the factor is ``1 / (1 + (hypot(m, e) |J_t . t| / s)^2)``; a map of
    zeros is the constant weighting, and with ``e = 0`` (exact depth) the map is ignored."""
    gray, depth = reference_view
    config = DvoConfig(depth_relative_error=0.3, depth_noise_scale=5.0)
    rng = np.random.default_rng(0)
    error_map = rng.uniform(0.0, 1.0, depth.shape).astype(np.float32)
    mapped = DvoReference(gray, depth, K_416, config, depth_error=error_map)
    plain = DvoReference(gray, depth, K_416, config)
    zeros = DvoReference(gray, depth, K_416, config, depth_error=np.zeros_like(depth))
    forward = se3_inverse(se3_exp([0.0, 0.0, 0.0, 0.1, 0.0, 1.0]))
    maps = image_pyramid(error_map, mapped.num_levels)
    for level in range(mapped.num_levels):
        lvl = mapped.levels[level]
        n = lvl.count
        u = np.rint(lvl.points[0, :n] * lvl.fx + lvl.cx).astype(int)
        v = np.rint(lvl.points[1, :n] * lvl.fy + lvl.cy).astype(int)
        flow = forward[:3, 3].astype(np.float32) @ lvl.jacobian_t[3:6, :n]
        expected = 1.0 / (1.0 + (np.hypot(maps[level][v, u], 0.3) * flow / 5.0) ** 2)
        assert mapped._depth_weight(lvl, forward)[0][:n] == pytest.approx(expected, rel=1e-5)
        np.testing.assert_allclose(zeros._depth_weight(zeros.levels[level], forward)[0],
                                   plain._depth_weight(plain.levels[level], forward)[0], rtol=1e-6)
    assert mapped._depth_weight(mapped.levels[0], forward)[0][: mapped.levels[0].count].mean() < \
        plain._depth_weight(plain.levels[0], forward)[0][: plain.levels[0].count].mean()
    exact = DvoReference(gray, depth, K_416, DvoConfig(depth_relative_error=0.0), depth_error=error_map)
    assert exact.levels[0].depth_error_scale is None and exact._depth_weight(exact.levels[0], forward) is None
    with pytest.raises(ValueError, match="depth error has shape"):
        DvoReference(gray, depth, K_416, config, depth_error=error_map[:-1])


def test_depth_error_weights_follow_the_translation(world, reference_view) -> None:
    """The factor on each pixel's weight is ``1 / (1 + (e |J_t . t| / s)^2)``: 1 everywhere from a
    guess without translation, and, for a forward guess, lower where the flow is large (far from
    the image centre) than near the focus of expansion."""
    ref = DvoReference(*reference_view, K_416, DvoConfig(depth_relative_error=0.3, depth_noise_scale=5.0))
    lvl = ref.levels[0]
    assert ref._depth_weight(lvl, np.eye(4))[0] == pytest.approx(1.0)
    forward = se3_inverse(se3_exp([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    weight, root = ref._depth_weight(lvl, forward)
    weight, root = weight[: lvl.count], root[: lvl.count]
    assert root == pytest.approx(np.sqrt(weight))
    flow = forward[:3, 3].astype(np.float32) @ lvl.jacobian_t[3:6, : lvl.count]
    assert weight == pytest.approx(1.0 / (1.0 + (0.3 * flow / 5.0) ** 2), rel=1e-5)
    x = lvl.points[0, : lvl.count]
    assert np.median(weight[np.abs(x) > 0.5]) < 0.5 * np.median(weight[np.abs(x) < 0.1])
    assert DvoReference(*reference_view, K_416, DvoConfig(depth_relative_error=0.0))._depth_weight(lvl, forward) is None


def test_depth_error_settings_are_checked() -> None:
    from vo.errors import ConfigError

    with pytest.raises(ConfigError, match="depth_relative_error"):
        DvoConfig(depth_relative_error=-0.1)
    with pytest.raises(ConfigError, match="depth_noise_scale"):
        DvoConfig(depth_noise_scale=0.0)
