"""Depth sources: stereo (SGBM) on the real KITTI pair and a synthetic shift, gt, ONNX model."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vo.data import Frame, KittiOdometrySequence, resize_frame
from vo.depth import (
    DepthMap,
    GtDepthSource,
    OnnxDepthSource,
    StereoDepthSource,
    make_depth_source,
)
from vo.errors import ConfigError, DataError, ModelError
from vo.geometry import intrinsics_matrix

sys.path.insert(0, str(Path(__file__).parent))
from onnx_tiny import export_tiny_depth_model  # noqa: E402

#: KITTI's cameras sit about 1.65 m above the road (Geiger et al. 2013).
KITTI_CAMERA_HEIGHT_M = 1.65


def _texture(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    noise = rng.uniform(0, 255, (height, width)).astype(np.float32)
    return np.clip(cv2.GaussianBlur(noise, (0, 0), 1.5) * 2 - 127, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("size", [None, (416, 128)])
def test_stereo_depth_on_real_kitti_pair_matches_the_road_plane(kitti_root: Path, size: tuple[int, int] | None) -> None:
    seq = KittiOdometrySequence(kitti_root, "06", camera=0, with_right=True, size=size)
    frame = seq[0]
    depth = StereoDepthSource().predict(frame)
    H, W = depth.depth.shape
    assert depth.metric and depth.depth.dtype == np.float32 and (W, H) == frame.size
    assert 0.6 < depth.valid.mean() < 0.98
    assert np.all(depth.depth[~depth.valid] == 0) and np.all(depth.depth[depth.valid] > 0)
    assert 8.0 < np.median(depth.depth[depth.valid]) < 25.0
    # The road in front of the car (bottom rows, centre columns) is a plane ~1.65 m below the camera.
    rows, cols = slice(int(H * 0.85), H), slice(int(W * 0.4), int(W * 0.6))
    v = np.arange(H, dtype=np.float64)[:, None].repeat(W, axis=1)
    plane = KITTI_CAMERA_HEIGHT_M * frame.K[1, 1] / (v - frame.K[1, 2])
    ok = depth.valid[rows, cols]
    assert ok.mean() > 0.8
    ratio = depth.depth[rows, cols][ok] / plane[rows, cols][ok]
    assert 0.85 < np.median(ratio) < 1.15
    assert np.percentile(ratio, 90) - np.percentile(ratio, 10) < 0.1


def test_stereo_depth_of_a_shifted_texture_is_fx_baseline_over_disparity(rng: np.random.Generator) -> None:
    disparity, fx, baseline = 12, 300.0, 0.5
    wide = _texture(rng, 128, 416 + disparity)
    left, right = wide[:, :-disparity], wide[:, disparity:]  # a point at x in the left is at x - d in the right
    frame = Frame(0, 0.0, left, intrinsics_matrix(fx, fx, 208, 64), right_image=right, baseline=baseline)
    depth = StereoDepthSource().predict(frame)
    inner = depth.valid[:, 60:-10]
    assert inner.mean() > 0.9
    np.testing.assert_allclose(np.median(depth.depth[:, 60:-10][inner]), fx * baseline / disparity, rtol=0.01)


def test_stereo_without_a_right_image_is_a_data_error() -> None:
    frame = Frame(3, 0.0, np.zeros((32, 64), np.uint8), np.eye(3))
    with pytest.raises(DataError, match="right image"):
        StereoDepthSource().predict(frame)


def test_gt_source_returns_the_frame_depth() -> None:
    depth = np.zeros((8, 10), np.float32)
    depth[2:6, 3:7] = 4.5
    depth[0, 0] = np.nan
    out = GtDepthSource().predict(Frame(0, 0.0, np.zeros((8, 10), np.uint8), np.eye(3), depth=depth))
    assert out.metric
    np.testing.assert_array_equal(out.valid, depth > 0)
    np.testing.assert_array_equal(out.depth, np.where(depth > 0, depth, 0))
    with pytest.raises(DataError, match="no ground-truth depth"):
        GtDepthSource().predict(Frame(7, 0.0, np.zeros((8, 10), np.uint8), np.eye(3)))


def test_depth_map_resize_is_nearest_and_keeps_validity() -> None:
    depth = np.array([[1, 0], [3, 4]], np.float32)
    out = DepthMap.from_depth(depth, metric=False).resized((4, 4))
    np.testing.assert_array_equal(out.depth[:2, :2], 1)
    np.testing.assert_array_equal(out.valid, out.depth > 0)
    assert not out.valid[:2, 2:].any()


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    path = tmp_path_factory.mktemp("model") / "tiny.onnx"
    return export_tiny_depth_model(path, input_size=(96, 32), mean=(100, 110, 120), std=(50, 60, 70))


def test_onnx_source_reads_metadata_and_threads(tiny_model: Path) -> None:
    source = OnnxDepthSource(tiny_model, threads=1)
    assert source.input_size == (96, 32)
    assert source.metadata.pixel_mean == (100, 110, 120) and source.metadata.pixel_std == (50, 60, 70)
    assert json.loads(source.metadata.extra["ddvo.train_config"]) == {"untrained": True}
    assert source.session.get_session_options().intra_op_num_threads == 1
    assert make_depth_source(str(tiny_model), threads=2).session.get_session_options().intra_op_num_threads == 2


def test_onnx_source_normalises_as_the_metadata_says_and_resizes_back(tiny_model: Path, rng: np.random.Generator) -> None:
    source = OnnxDepthSource(tiny_model, threads=1)
    rgb = rng.integers(0, 256, (32, 96, 3), dtype=np.uint8)
    x = (rgb.transpose(2, 0, 1)[None].astype(np.float32) - np.float32([100, 110, 120]).reshape(1, 3, 1, 1)) / np.float32(
        [50, 60, 70]
    ).reshape(1, 3, 1, 1)
    (inv,) = source.session.run(["inv_depth"], {"image": x})
    out = source.predict(Frame(0, 0.0, rgb, np.eye(3)))
    assert not out.metric and out.valid.all()
    np.testing.assert_allclose(out.depth, 1.0 / inv[0, 0], rtol=1e-5)
    big = source.predict(Frame(0, 0.0, cv2.resize(rgb, (300, 100)), np.eye(3)))
    assert big.depth.shape == (100, 300) and big.valid.all()
    assert 1 / 10.01 <= big.depth.min() and big.depth.max() <= 100.0
    grey = source.predict(Frame(0, 0.0, rgb[..., 0], np.eye(3)))
    assert grey.depth.shape == (32, 96)


def test_onnx_source_mirror_confidence_is_the_disagreement_with_the_mirrored_image(
    tiny_model: Path, rng: np.random.Generator
) -> None:
    """With ``mirror_confidence`` the depth is the plain prediction's, and ``relative_error`` is
    ``|log inv - log mirror(inv of the mirrored image)|`` after a 5x5 median, at the frame's size;
    without it there is none."""
    plain = OnnxDepthSource(tiny_model, threads=1)
    mirrored = OnnxDepthSource(tiny_model, threads=1, mirror_confidence=True)
    rgb = rng.integers(0, 256, (32, 96, 3), dtype=np.uint8)
    inv = plain.inverse_depth(rgb)
    inv_of_mirror = plain.inverse_depth(np.ascontiguousarray(rgb[:, ::-1]))[:, ::-1]
    expected = cv2.medianBlur(np.abs(np.log(inv) - np.log(inv_of_mirror)).astype(np.float32), 5)
    assert expected.mean() > 0.01  # a random network is not symmetric
    out = mirrored.predict(Frame(0, 0.0, rgb, np.eye(3)))
    np.testing.assert_allclose(out.depth, plain.predict(Frame(0, 0.0, rgb, np.eye(3))).depth, rtol=1e-5)
    np.testing.assert_allclose(out.relative_error, expected, rtol=1e-4, atol=1e-6)
    assert plain.predict(Frame(0, 0.0, rgb, np.eye(3))).relative_error is None
    big = mirrored.predict(Frame(0, 0.0, cv2.resize(rgb, (300, 100)), np.eye(3)))
    assert big.relative_error.shape == (100, 300)
    half = big.resized((150, 50))
    assert half.relative_error.shape == (50, 150)
    assert make_depth_source(str(tiny_model), mirror_confidence=True).mirror_confidence


def test_depth_map_checks_its_error_map_shape() -> None:
    with pytest.raises(ValueError, match="relative_error has shape"):
        DepthMap.from_depth(np.ones((4, 4), np.float32), metric=False, relative_error=np.zeros((4, 3), np.float32))


def test_onnx_source_bad_models_are_model_errors(tiny_model: Path, tmp_path: Path) -> None:
    import onnx

    with pytest.raises(ModelError, match="not found"):
        OnnxDepthSource(tmp_path / "missing.onnx")
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not a model")
    with pytest.raises(ModelError, match="cannot load"):
        OnnxDepthSource(garbage)
    model = onnx.load(str(tiny_model))
    kept = [p for p in model.metadata_props if p.key != "ddvo.pixel_std"]
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    no_std = tmp_path / "no_std.onnx"
    onnx.save(model, str(no_std))
    with pytest.raises(ModelError, match="ddvo.pixel_std"):
        OnnxDepthSource(no_std)
    model = onnx.load(str(tiny_model))
    model.graph.input[0].name = "rgb"
    for node in model.graph.node:
        node.input[:] = ["rgb" if n == "image" else n for n in node.input]
    renamed = tmp_path / "renamed.onnx"
    onnx.save(model, str(renamed))
    with pytest.raises(ModelError, match="expected one input 'image'"):
        OnnxDepthSource(renamed)


def test_make_depth_source_names_and_missing_default_model(tmp_path: Path) -> None:
    assert isinstance(make_depth_source("gt"), GtDepthSource)
    assert isinstance(make_depth_source("stereo"), StereoDepthSource)
    with pytest.raises(ModelError, match="--depth stereo, --depth gt or --depth PATH.onnx"):
        make_depth_source("model", default_model=tmp_path / "depth.onnx")
    with pytest.raises(ModelError, match="not found"):
        make_depth_source(str(tmp_path / "nope.onnx"))
    with pytest.raises(ConfigError, match="unknown depth source"):
        make_depth_source("lidar")


def test_stereo_source_scales_its_search_range_with_the_width(kitti_root: Path) -> None:
    seq = KittiOdometrySequence(kitti_root, "06", camera=0, with_right=True)
    source = StereoDepthSource()
    full, small = seq[0], resize_frame(seq[0], (416, 128))
    near_full = np.percentile(source.predict(full).depth[source.predict(full).valid], 2)
    near_small = np.percentile(source.predict(small).depth[source.predict(small).valid], 2)
    assert source._matcher(1226).getNumDisparities() == 128 and source._matcher(416).getNumDisparities() == 48
    assert abs(near_full - near_small) / near_full < 0.2
