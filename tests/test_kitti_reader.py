"""The KITTI readers on the real excerpt, and every error they promise, with its message."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from vo.data import KittiOdometrySequence, resize_frame
from vo.data.images import read_depth_png, read_image, write_depth_png, write_png
from vo.errors import DataError

FX_06 = 707.0912


def test_real_excerpt_frames_intrinsics_and_gt(kitti_root: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING):
        seq = KittiOdometrySequence(kitti_root, "06", camera=0)
    assert "no times.txt, assuming 10 Hz" in caplog.text
    assert len(seq) == 51
    assert seq.K[0, 0] == pytest.approx(FX_06)
    assert seq.K[1, 1] == pytest.approx(FX_06)
    assert seq.K[0, 2] == pytest.approx(601.8873)
    assert seq.K[1, 2] == pytest.approx(183.1104)
    assert seq.native_size == (1226, 370)
    np.testing.assert_allclose(seq.timestamps[:3], [0.0, 0.1, 0.2])
    assert seq.gt is not None and len(seq.gt) == 51
    np.testing.assert_allclose(seq.gt.T_world_cam[0], np.eye(4), atol=1e-6)
    # Row 2 of poses/06.txt: z = 1.198998 m after one frame.
    assert seq.gt.T_world_cam[1][2, 3] == pytest.approx(1.198998, abs=1e-6)
    frame = seq[10]
    assert frame.index == 10 and frame.image.shape == (370, 1226) and frame.image.dtype == np.uint8
    assert frame.timestamp == pytest.approx(1.0)
    np.testing.assert_array_equal(frame.T_world_cam_gt, seq.gt.T_world_cam[10])


def test_stereo_baseline_and_right_images(kitti_root: Path) -> None:
    seq = KittiOdometrySequence(kitti_root, 6, camera=0, with_right=True)
    assert seq.baseline == pytest.approx(379.8145 / FX_06, rel=1e-9)  # 0.537 m
    frame = seq[0]
    assert frame.right_image is not None and frame.right_image.shape == frame.image.shape


def test_resize_scales_intrinsics(kitti_root: Path) -> None:
    seq = KittiOdometrySequence(kitti_root, "06", camera=0, size=(416, 128))
    frame = seq[0]
    assert frame.size == (416, 128)
    sx, sy = 416 / 1226, 128 / 370
    np.testing.assert_allclose(frame.K[0, 0], FX_06 * sx)
    np.testing.assert_allclose(frame.K[1, 1], FX_06 * sy)
    np.testing.assert_allclose(frame.K[0, 2], (601.8873 + 0.5) * sx - 0.5)
    np.testing.assert_allclose(seq.K, frame.K)


def test_frames_stream_lazily(kitti_root: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    seq = KittiOdometrySequence(kitti_root, "06", camera=0)
    calls: list[Path] = []
    import vo.data.kitti as kitti_module

    real = kitti_module.read_image
    monkeypatch.setattr(kitti_module, "read_image", lambda p: calls.append(Path(p)) or real(p))
    it = iter(seq)
    next(it)
    next(it)
    assert [p.name for p in calls] == ["000000.png", "000001.png"]


def test_gray_to_three_channels() -> None:
    from vo.data.images import to_rgb

    gray = np.arange(12, dtype=np.uint8).reshape(3, 4)
    rgb = to_rgb(gray)
    assert rgb.shape == (3, 4, 3)
    for c in range(3):
        np.testing.assert_array_equal(rgb[..., c], gray)


def test_depth_png_round_trip(tmp_path: Path) -> None:
    depth = np.array([[0.0, 1.0, 12.34], [80.0, 0.00390625, 255.99]], dtype=np.float32)
    write_depth_png(tmp_path / "d.png", depth)
    back = read_depth_png(tmp_path / "d.png")
    np.testing.assert_allclose(back, depth, atol=0.5 / 256)
    assert back[0, 0] == 0.0


# --- a small fake sequence to break in every way -------------------------------------------------

P_LINE = "{k}: 100 0 20 {tx} 0 100 10 0 0 0 1 0"


def _make_sequence(root: Path, n: int = 3, *, times: int | None = None, poses: int | None = None) -> Path:
    seq_dir = root / "sequences" / "00"
    for cam in (0, 1):
        for i in range(n):
            write_png(seq_dir / f"image_{cam}" / f"{i:06d}.png", np.full((20, 40), 10 * i, np.uint8))
    (seq_dir / "calib.txt").write_text(
        "\n".join(P_LINE.format(k=f"P{c}", tx=-54.0 if c in (1, 3) else 0.0) for c in range(4)) + "\n"
    )
    if times is not None:
        (seq_dir / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(times)))
    if poses is not None:
        (root / "poses").mkdir(parents=True, exist_ok=True)
        row = "1 0 0 0 0 1 0 0 0 0 1 0\n"
        (root / "poses" / "00.txt").write_text(row * poses)
    return seq_dir


def test_fake_sequence_reads(tmp_path: Path) -> None:
    _make_sequence(tmp_path, times=3, poses=3)
    seq = KittiOdometrySequence(tmp_path, "00", camera=0, with_right=True)
    assert len(seq) == 3 and seq.baseline == pytest.approx(0.54)
    np.testing.assert_allclose(seq.timestamps, [0.0, 0.1, 0.2])


def test_error_missing_sequence_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError, match=r"sequences/07: sequence folder not found"):
        KittiOdometrySequence(tmp_path, "07")


def test_error_missing_image_folder(tmp_path: Path) -> None:
    _make_sequence(tmp_path)
    with pytest.raises(DataError, match=r"image_2: image folder not found"):
        KittiOdometrySequence(tmp_path, "00", camera=2)


def test_error_zero_images(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    for p in (seq_dir / "image_0").iterdir():
        p.unlink()
    with pytest.raises(DataError, match=r"image_0: no PNG images in the folder"):
        KittiOdometrySequence(tmp_path, "00", camera=0)


def test_error_image_pose_count_mismatch(tmp_path: Path) -> None:
    _make_sequence(tmp_path, poses=2)
    with pytest.raises(DataError, match=r"poses/00.txt: 2 poses but .*image_0 has 3 images"):
        KittiOdometrySequence(tmp_path, "00", camera=0)


def test_error_times_count_mismatch(tmp_path: Path) -> None:
    _make_sequence(tmp_path, times=5)
    with pytest.raises(DataError, match=r"times.txt: 5 timestamps but 3 images"):
        KittiOdometrySequence(tmp_path, "00", camera=0)


def test_error_left_right_count_mismatch(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    (seq_dir / "image_1" / "000002.png").unlink()
    with pytest.raises(DataError, match=r"image_0 has 3 images but image_1 has 2"):
        KittiOdometrySequence(tmp_path, "00", camera=0, with_right=True)


def test_error_truncated_png(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    path = seq_dir / "image_0" / "000001.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    seq = KittiOdometrySequence(tmp_path, "00", camera=0)
    with pytest.raises(DataError, match=r"000001.png: unreadable or truncated image"):
        seq[1]


def test_error_unreadable_png(tmp_path: Path) -> None:
    path = tmp_path / "x.png"
    path.write_bytes(b"not a png at all")
    with pytest.raises(DataError, match=r"x.png: unreadable or truncated image"):
        read_image(path)


def test_error_malformed_calib_line(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    (seq_dir / "calib.txt").write_text("P0: 100 0 20 zero 0 100 10 0 0 0 1 0\n")
    with pytest.raises(DataError, match=r"calib.txt:1: malformed calibration line 'P0'"):
        KittiOdometrySequence(tmp_path, "00", camera=0)


def test_error_calib_line_without_key(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    (seq_dir / "calib.txt").write_text("100 0 20 0 0 100 10 0 0 0 1 0\n")
    with pytest.raises(DataError, match=r"calib.txt:1: malformed calibration line \(no 'KEY:'\)"):
        KittiOdometrySequence(tmp_path, "00", camera=0)


def test_error_calib_wrong_count(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    (seq_dir / "calib.txt").write_text("P0: 100 0 20 0 0 100 10 0\n")
    with pytest.raises(DataError, match=r"calib.txt: P0 needs 12 numbers .* got 8"):
        KittiOdometrySequence(tmp_path, "00", camera=0)


def test_error_missing_projection_for_camera(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    shutil.copytree(seq_dir / "image_0", seq_dir / "image_2")
    (seq_dir / "calib.txt").write_text(P_LINE.format(k="P0", tx=0.0) + "\n")
    with pytest.raises(DataError, match=r"calib.txt: no P2 line; it is needed for the chosen camera"):
        KittiOdometrySequence(tmp_path, "00", camera=2)


def test_only_the_chosen_projection_is_required(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    (seq_dir / "calib.txt").write_text(P_LINE.format(k="P0", tx=0.0) + "\n")
    assert len(KittiOdometrySequence(tmp_path, "00", camera=0)) == 3


def test_error_missing_depth_folder(tmp_path: Path) -> None:
    _make_sequence(tmp_path)
    with pytest.raises(DataError, match=r"depth_0: ground-truth depth folder not found"):
        KittiOdometrySequence(tmp_path, "00", camera=0, with_depth=True)


def test_depth_is_read_beside_images(tmp_path: Path) -> None:
    seq_dir = _make_sequence(tmp_path)
    for i in range(3):
        write_depth_png(seq_dir / "depth_0" / f"{i:06d}.png", np.full((20, 40), 5.0 + i, np.float32))
    seq = KittiOdometrySequence(tmp_path, "00", camera=0, with_depth=True)
    np.testing.assert_allclose(seq[2].depth, 7.0)
    small = resize_frame(seq[2], (20, 10))
    assert small.depth.shape == (10, 20) and np.all(small.depth == 7.0)
