"""Depth evaluation: LiDAR projection on real KITTI scans, the metrics, and vo-eval-depth end to end."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import shared_path
from training.depth_eval import (
    compute_depth_metrics,
    evaluate_image,
    evaluate_image_with_baseline,
    evaluate_with_baseline,
    garg_crop_mask,
    kitti_object_samples,
    lidar_depth_map,
    object_calib_projection,
    odometry_samples,
    raw_calib_projection,
    read_velodyne,
)
from vo.data.kitti import parse_kitti_calib
from vo.errors import DataError


@pytest.fixture(scope="module")
def object_frames() -> list[tuple[np.ndarray, np.ndarray]]:
    return list(kitti_object_samples(shared_path("kitti_object")))


def test_lidar_projection_on_real_scans(object_frames) -> None:
    assert len(object_frames) == 3
    for image, depth in object_frames:
        assert depth.shape == image.shape[:2]
        valid = depth[depth > 0]
        assert 18_000 <= valid.size <= 21_000, valid.size  # about 19-20k pixels per image
        assert 4.0 <= valid.min() < 5.0 and 70.0 < valid.max() <= 80.0
        rows = np.nonzero(depth.any(axis=1))[0]
        assert rows.min() > 0.2 * depth.shape[0]  # the LiDAR sees nothing in the top of the image


def test_raw_calibration_gives_the_same_projection(tmp_path: Path) -> None:
    path = shared_path("kitti_object", "calib", "000000.txt")
    c = parse_kitti_calib(path)
    Tr = c["Tr_velo_to_cam"].reshape(3, 4)
    fmt = lambda a: " ".join(f"{x:.12e}" for x in np.ravel(a))  # noqa: E731
    (tmp_path / "calib_cam_to_cam.txt").write_text(f"P_rect_02: {fmt(c['P2'])}\nR_rect_00: {fmt(c['R0_rect'])}\n")
    (tmp_path / "calib_velo_to_cam.txt").write_text(f"R: {fmt(Tr[:, :3])}\nT: {fmt(Tr[:, 3])}\n")
    np.testing.assert_allclose(raw_calib_projection(tmp_path, 2), object_calib_projection(path, 2), rtol=1e-12)
    points = read_velodyne(shared_path("kitti_object", "velodyne", "000000.bin"))
    near = lidar_depth_map(points, object_calib_projection(path, 2), (370, 1224))
    assert near.dtype == np.float32 and np.count_nonzero(near) > 0
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\0" * 6)
    with pytest.raises(DataError, match="float32 quadruples"):
        read_velodyne(bad)


def test_nearest_point_wins() -> None:
    P = np.array([[10.0, 0, 2, 0], [0, 10.0, 2, 0], [0, 0, 1, 0]])  # identity extrinsics
    points = np.array([[0.0, 0.0, 5.0, 0], [0.0, 0.0, 3.0, 0], [0.0, 0.0, -2.0, 0], [100.0, 0, 1.0, 0]])
    depth = lidar_depth_map(points, P, (5, 5))
    assert depth[2, 2] == 3.0 and np.count_nonzero(depth) == 1  # behind the camera and outside: dropped


def _gt(rng: np.random.Generator) -> np.ndarray:
    gt = rng.uniform(2.0, 60.0, size=(60, 200)).astype(np.float32)
    gt[rng.random(gt.shape) < 0.7] = 0.0  # sparse like LiDAR
    return gt


def test_perfect_and_scaled_predictions(rng: np.random.Generator) -> None:
    gt = _gt(rng)
    pred = np.where(gt > 0, gt, 10.0)
    m = evaluate_image(gt, pred)
    assert m.abs_rel == pytest.approx(0.0, abs=1e-6) and m.rmse == pytest.approx(0.0, abs=1e-4) and m.a1 == 1.0
    scaled = evaluate_image(gt, 0.137 * pred)  # median scaling removes any global scale
    assert scaled.abs_rel == pytest.approx(0.0, abs=1e-6) and scaled.a1 == 1.0
    unscaled = evaluate_image(gt, 0.137 * pred, median_scaling=False)
    assert unscaled.a1 == 0.0


def test_known_perturbation_gives_the_analytic_errors(rng: np.random.Generator) -> None:
    gt = rng.uniform(2.0, 60.0, size=5000)
    eps = 0.1
    m = compute_depth_metrics(gt, gt * (1 + eps))
    assert m.abs_rel == pytest.approx(eps)
    assert m.sq_rel == pytest.approx(eps**2 * gt.mean())
    assert m.rmse == pytest.approx(eps * np.sqrt(np.mean(gt**2)))
    assert m.rmse_log == pytest.approx(np.log(1 + eps))
    assert (m.a1, m.a2, m.a3) == (1.0, 1.0, 1.0)
    half = compute_depth_metrics(gt, np.where(np.arange(gt.size) % 2 == 0, gt * 1.3, gt))
    assert half.a1 == pytest.approx(0.5) and half.a2 == 1.0 and half.abs_rel == pytest.approx(0.15)


def test_protocol_masks() -> None:
    gt = np.zeros((100, 300), dtype=np.float32)
    mask = garg_crop_mask(100, 300)
    assert not mask[:40].any() and mask[41:99, 11:289].all()
    gt[:30] = 10.0  # only above the Garg crop
    assert evaluate_image(gt, np.ones_like(gt)) is None
    gt[60, 150] = 90.0  # beyond 80 m: ignored by Eigen, and beyond 70 m by Make3D
    gt[60, 151] = 20.0
    assert evaluate_image(gt, np.full_like(gt, 5.0)).abs_rel == pytest.approx(0.0, abs=1e-6)
    gt[:30] = 0.0  # (the Make3D central crop of a 300-wide image covers every row of these 100)
    assert evaluate_image(gt, np.full_like(gt, 5.0), protocol="make3d").abs_rel == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(DataError, match="unknown depth protocol"):
        evaluate_image(gt, gt, protocol="nyu")


def test_vo_eval_depth_on_a_checkpoint(tmp_path: Path) -> None:
    from training.cli_eval_depth import main
    from training.nets import DepthNet

    torch.manual_seed(0)
    ckpt = tmp_path / "model.pt"
    torch.save({"depth_net": DepthNet(width=0.125).state_dict(), "width": 0.125, "input_size": [32, 104]}, ckpt)
    out = tmp_path / "eval.json"
    assert main(["--model", str(ckpt), "--kitti-object", str(shared_path("kitti_object")), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["protocol"] == "eigen" and len(doc["per_image"]) == 3
    assert 0.0 < doc["mean"]["abs_rel"] < 5.0 and 0.0 <= doc["mean"]["a1"] <= 1.0


def test_odometry_samples_read_gt_depth_and_a_stereo_reference(tmp_path: Path) -> None:
    """``--odometry``: depth_2/ as read, and SGBM stereo close to it (the reference used for real clips)."""
    from training.cli_eval_depth import main
    from training.nets import DepthNet
    from vo.data.synth import ensure_sequence

    root = ensure_sequence(tmp_path / "synth", "03", frames=6, progress=False)
    gt = list(odometry_samples(root, "03", every=2))
    stereo = list(odometry_samples(root, "03", reference="stereo", every=2))
    assert len(gt) == len(stereo) == 3
    for (image, depth), (image_s, depth_s) in zip(gt, stereo, strict=True):
        np.testing.assert_array_equal(image, image_s)
        assert image.shape == (128, 416, 3) and depth.shape == (128, 416)
        assert (depth_s > 0).mean() > 0.5
        metrics = evaluate_image(depth, np.where(depth_s > 0, depth_s, np.nan), median_scaling=False)
        assert metrics.abs_rel < 0.1  # metric stereo without scaling: the calib baseline is right
    with pytest.raises(DataError, match="unknown depth reference"):
        next(odometry_samples(root, "03", reference="lidar"))

    torch.manual_seed(0)
    ckpt = tmp_path / "model.pt"
    torch.save({"depth_net": DepthNet(width=0.125).state_dict(), "width": 0.125, "input_size": [32, 104]}, ckpt)
    out = tmp_path / "eval.json"
    assert main(["--model", str(ckpt), "--odometry", str(root), "--seq", "03", "--reference", "stereo",
                 "--every", "3", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["reference"] == "stereo" and len(doc["per_image"]) == 2 and doc["mean"]["abs_rel"] > 0.0


def test_dense_protocol_keeps_the_rows_above_the_garg_crop() -> None:
    gt = np.zeros((100, 300), dtype=np.float32)
    gt[:30] = 10.0  # only above the Garg crop: nothing for eigen, everything for dense
    gt[:30, :5] = 0.5  # under 1 m: not in the dense range
    gt[:30, 5:10] = 85.0  # beyond 80 m
    assert evaluate_image(gt, np.ones_like(gt)) is None
    m = evaluate_image(gt, np.where(gt > 0, gt, 1.0), protocol="dense")
    assert m.abs_rel == pytest.approx(0.0, abs=1e-6)
    half = evaluate_image(gt, np.where(np.arange(300) < 150, 10.0, 13.0)[None].repeat(100, 0), protocol="dense",
                          median_scaling=False)
    assert half.abs_rel == pytest.approx(0.3 * 150 / 290)  # pixels 10..149 right, 150..299 30 % off


def test_constant_baseline_is_the_median_on_the_same_pixels(rng: np.random.Generator) -> None:
    gt = _gt(rng)
    pred = np.where(gt > 0, gt, 10.0) * rng.uniform(0.8, 1.2, size=gt.shape)
    pred[:, :20] = np.nan  # pixels the prediction does not cover leave the constant's mask too
    model, constant = evaluate_image_with_baseline(gt, pred)
    assert model == evaluate_image(gt, pred)
    mask = garg_crop_mask(*gt.shape) & (gt > 1e-3) & (gt < 80.0)
    mask[:, :20] = False
    g = gt[mask].astype(np.float64)
    assert constant.abs_rel == pytest.approx(np.mean(np.abs(g - np.median(g)) / g), rel=1e-9)
    assert constant == compute_depth_metrics(g, np.full_like(g, np.median(g)))
    assert constant.abs_rel > 0.3 > model.abs_rel  # wide-ranging truth: the constant is far off, the noisy truth is not
    assert evaluate_image_with_baseline(np.zeros_like(gt), pred) is None

    result = evaluate_with_baseline([(np.zeros((4, 4, 3), np.uint8), gt)] * 2, lambda image: 1.0 / pred)
    assert result.count == 2 and result.mean.abs_rel == pytest.approx(model.abs_rel)
    assert result.constant.abs_rel == pytest.approx(constant.abs_rel)
    assert "constant" in result.format_table().splitlines()[2]


@pytest.mark.slow
def test_vo_eval_depth_stereo_on_the_real_clip_reports_the_constant(tmp_path: Path) -> None:
    """The shipped model on real 06 (camera 0, every 5th frame) against SGBM: with the Garg crop
    (the old default) it seems to beat a constant by far (0.269 against 0.439); on the whole image
    (now the default for stereo) it barely does (0.542 against 0.561): the crop removes the top 40 %
    of the rows, where the model's ground-plane ramp fails (docs/evaluation.md)."""
    from training.cli_eval_depth import main
    from vo.depth import DEFAULT_MODEL_PATH

    root = shared_path("kitti")
    figures = {}
    for protocol in ("auto", "eigen"):
        out = tmp_path / f"{protocol}.json"
        assert main(["--model", str(DEFAULT_MODEL_PATH), "--odometry", str(root), "--seq", "06", "--camera", "0",
                     "--reference", "stereo", "--every", "5", "--protocol", protocol, "--out", str(out)]) == 0
        doc = json.loads(out.read_text())
        assert len(doc["per_image"]) == len(doc["per_image_constant"]) == 11
        figures[doc["protocol"]] = (doc["mean"]["abs_rel"], doc["constant"]["abs_rel"])
    assert set(figures) == {"dense", "eigen"}
    assert figures["dense"] == pytest.approx((0.542, 0.561), abs=0.01)
    assert figures["eigen"] == pytest.approx((0.269, 0.439), abs=0.01)


def test_vo_eval_depth_grey_input_on_the_lidar_frames(tmp_path: Path) -> None:
    """``--grey`` feeds the colour KITTI object frames as a grey camera gives them: the shipped model
    (trained on synthetic colour) scores 0.280 on grey against 0.376 on colour (constant 0.359)."""
    from training.cli_eval_depth import main
    from vo.depth import DEFAULT_MODEL_PATH

    figures = {}
    for grey in (False, True):
        out = tmp_path / f"{grey}.json"
        assert main(["--model", str(DEFAULT_MODEL_PATH), "--kitti-object", str(shared_path("kitti_object")),
                     "--out", str(out), *(["--grey"] if grey else [])]) == 0
        doc = json.loads(out.read_text())
        assert doc["grey"] is grey
        figures[grey] = (doc["mean"]["abs_rel"], doc["constant"]["abs_rel"])
    assert figures[False] == pytest.approx((0.376, 0.359), abs=0.005)
    assert figures[True] == pytest.approx((0.280, 0.359), abs=0.005)
