"""Training data: static-frame removal, flip, Eigen exclusion, odometry warnings, Cityscapes, the cache."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tests.conftest import shared_path
from training.data import (
    Clip,
    TripletDataset,
    cityscapes_clips,
    epoch_order,
    flip_triplet,
    kitti_odometry_clips,
    kitti_raw_clips,
    mean_flow_magnitude,
    moving_frames,
    prepare_cache,
    read_eigen_test_drives,
    shard,
    synthetic_clips,
)
from vo.data.images import write_png
from vo.data.kitti import KittiOdometrySequence
from vo.data.synth import ensure_sequence
from vo.errors import ConfigError, DataError
from vo.geometry import project, resize_intrinsics


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    ensure_sequence(root, "50", frames=12, width=208, height=64, seed=50, progress=False)
    return root


@pytest.fixture(scope="module")
def raw_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two synthetic drives in the KITTI raw layout (``vo-synth --layout raw``)."""
    root = tmp_path_factory.mktemp("raw")
    for seq in ("51", "52"):
        ensure_sequence(root, seq, frames=6, width=208, height=64, seed=int(seq), layout="raw", progress=False)
    return root


def _clip_with_duplicates(synth_root: Path) -> tuple[Clip, list[int]]:
    seq = KittiOdometrySequence(synth_root, "50", camera=2)
    source = [5, 6, 6, 7, 7, 7, 8, 9]  # frames 6 and 7 repeated: a car standing still
    frames = [seq[i].image for i in source]
    return Clip("test/dup", len(frames), lambda i: frames[i], seq.K), source


def test_static_frames_are_removed(synth_root: Path) -> None:
    clip, source = _clip_with_duplicates(synth_root)
    grays = [cv2.cvtColor(clip.load(i), cv2.COLOR_RGB2GRAY) for i in range(len(clip))]
    assert mean_flow_magnitude(grays[0], grays[1]) > 1.0  # consecutive distinct frames move
    assert mean_flow_magnitude(grays[1], grays[2]) < 0.05  # a duplicate does not
    assert moving_frames(grays, 1.0) == [0, 1, 3, 6, 7]
    assert [source[i] for i in moving_frames(grays, 1.0)] == [5, 6, 7, 8, 9]


def test_prepared_cache_round_trip_and_resume(synth_root: Path, tmp_path: Path) -> None:
    clip, source = _clip_with_duplicates(synth_root)
    index = prepare_cache([clip], tmp_path / "cache", size_hw=(32, 104), progress=False)
    dataset = TripletDataset(tmp_path / "cache")
    assert json.loads(index.read_text())["num_triplets"] == len(dataset) == 3
    images, K = dataset.load(1)
    kept = [1, 3, 6]  # the second triplet of the kept frames 0, 1, 3, 6, 7
    for got, i in zip(images, kept, strict=True):
        np.testing.assert_array_equal(got, cv2.resize(clip.load(i), (104, 32), interpolation=cv2.INTER_AREA))
    np.testing.assert_allclose(K, resize_intrinsics(clip.K, (208, 64), (104, 32)))
    manifest = tmp_path / "cache" / "frames" / "test__dup" / "clip.json"
    stamp = manifest.stat().st_mtime_ns
    prepare_cache([clip], tmp_path / "cache", size_hw=(32, 104), progress=False)
    assert manifest.stat().st_mtime_ns == stamp  # resumed: the finished clip is not redone
    batch = dataset.batch([0, 2], [False, True])
    assert tuple(batch.images.shape) == (2, 3, 3, 32, 104) and float(batch.images.max()) <= 1.0
    with pytest.raises(DataError, match="no prepared-triplet index"):
        TripletDataset(tmp_path / "missing")


def test_flip_mirrors_images_and_principal_point() -> None:
    images = np.zeros((3, 8, 20, 3), dtype=np.uint8)
    images[:, 2, 3] = 255
    K = np.array([[10.0, 0, 8.2], [0, 10.0, 4.0], [0, 0, 1]])
    flipped, K_f = flip_triplet(images, K)
    assert flipped[0, 2, 20 - 1 - 3].max() == 255 and flipped[0, 2, 3].max() == 0
    assert K_f[0, 2] == pytest.approx(20 - 1 - 8.2) and K_f[1, 2] == K[1, 2]
    X = np.array([0.7, -0.2, 5.0])
    u = project(X, K)[0][0]
    u_mirrored = project(X * np.array([-1.0, 1.0, 1.0]), K_f)[0][0]  # the mirrored world seen with the flipped K
    assert u_mirrored == pytest.approx(20 - 1 - u)


def test_epoch_order_is_seeded_and_sharded() -> None:
    a, fa = epoch_order(10, seed=3, epoch=1, flip=True)
    b, fb = epoch_order(10, seed=3, epoch=1, flip=True)
    c, _ = epoch_order(10, seed=3, epoch=2, flip=True)
    assert np.array_equal(a, b) and np.array_equal(fa, fb) and not np.array_equal(a, c)
    assert sorted(a) == list(range(10)) and not epoch_order(10, 3, 1, flip=False)[1].any()
    assert shard(4, 2, 0) == slice(4, 6) and shard(4, 2, 1) == slice(6, 8)


def test_eigen_test_drives_are_excluded(raw_root: Path, tmp_path: Path) -> None:
    assert len(read_eigen_test_drives(shared_path("splits", "eigen_test_files.txt"))) == 28
    split = tmp_path / "eigen_test_files.txt"
    split.write_text("2000_01_01/2000_01_01_drive_0051_sync 0000000002 l\n")
    clips = kitti_raw_clips(raw_root, split)
    assert [c.name for c in clips] == ["kitti_raw/2000_01_01_drive_0052_sync/image_02",
                                       "kitti_raw/2000_01_01_drive_0052_sync/image_03"]
    assert len(clips[0]) == 6 and clips[0].load(0).shape == (64, 208, 3)
    with pytest.raises(DataError, match="Eigen split file not found"):
        kitti_raw_clips(raw_root, tmp_path / "nope.txt")


def test_eigen_training_drive_of_odometry_09_warns(raw_root: Path, tmp_path: Path, caplog) -> None:
    root = tmp_path / "raw"
    (root / "2011_09_30").mkdir(parents=True)
    shutil.copy(raw_root / "2000_01_01" / "calib_cam_to_cam.txt", root / "2011_09_30")
    shutil.copytree(raw_root / "2000_01_01" / "2000_01_01_drive_0052_sync", root / "2011_09_30" / "2011_09_30_drive_0033_sync")
    split = tmp_path / "split.txt"
    split.write_text("2011_09_26/2011_09_26_drive_0002_sync 0000000069 l\n")
    with caplog.at_level(logging.WARNING):
        kitti_raw_clips(root, split, cameras=(2,))
    assert "contains the raw drives of KITTI odometry 09 (2011_09_30_drive_0033_sync)" in caplog.text


def test_kitti_odometry_09_and_10_warn(tmp_path: Path, caplog) -> None:
    real = shared_path("kitti", "sequences", "06")
    (tmp_path / "sequences").mkdir()
    (tmp_path / "sequences" / "09").symlink_to(real)
    (tmp_path / "sequences" / "06").symlink_to(real)
    with caplog.at_level(logging.WARNING):
        kitti_odometry_clips(tmp_path, ["06"], cameras=(0,))
    assert "is a VO test sequence" not in caplog.text
    assert "Eigen (KITTI raw) training split contains the frames of odometry 09 and 10" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        clips = kitti_odometry_clips(tmp_path, ["09"], cameras=(0,))
    assert "training on KITTI odometry 09: it is a VO test sequence" in caplog.text
    assert len(clips[0]) == 51 and clips[0].load(0).shape == (370, 1226, 3)


def test_synthetic_training_ids_must_be_50_to_99(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="ids 50..99"):
        synthetic_clips(tmp_path, ["09"], frames=5, width=104, height=32)


def _fake_cityscapes(root: Path, with_camera: bool = True) -> None:
    rng = np.random.default_rng(0)
    for frame in range(6):
        image = rng.integers(0, 255, (40, 80, 3), dtype=np.uint8)
        write_png(root / "leftImg8bit_sequence" / "train" / "aachen" / f"aachen_000007_{frame:06d}_leftImg8bit.png", image)
    if with_camera:
        camera = root / "camera" / "train" / "aachen" / "aachen_000007_000019_camera.json"
        camera.parent.mkdir(parents=True)
        camera.write_text(json.dumps({"extrinsic": {}, "intrinsic": {"fx": 2262.5, "fy": 2265.3, "u0": 1096.9, "v0": 513.1}}))


def test_cityscapes_reader_on_a_fake_layout(tmp_path: Path) -> None:
    _fake_cityscapes(tmp_path)
    clips = cityscapes_clips(tmp_path, "train")
    assert [c.name for c in clips] == ["cityscapes/train/aachen_000007"]
    assert len(clips[0]) == 3  # every second of 6 frames (17 Hz)
    assert clips[0].load(0).shape == (30, 80, 3)  # the bottom 25 % (car bonnet) cut away
    np.testing.assert_allclose(clips[0].K, [[2262.5, 0, 1096.9], [0, 2265.3, 513.1], [0, 0, 1]])
    bare = tmp_path / "bare"
    _fake_cityscapes(bare, with_camera=False)
    with pytest.raises(DataError, match="no aachen_000007_\\*_camera.json"):
        cityscapes_clips(bare, "train")


RAW_DRIVE = "2011_09_26_drive_0095_sync"
#: P_rect_02 of ../shared/data/kitti_raw's calibration, already rescaled to the stored 621x187 frames.
RAW_K = np.array([[360.7688, 0.0, 304.5297], [0.0, 360.7688, 86.177], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def shared_raw_clip() -> Clip:
    clips = kitti_raw_clips(shared_path("kitti_raw"), shared_path("splits", "eigen_test_files.txt"), cameras=(2,))
    assert [c.name for c in clips] == [f"kitti_raw/{RAW_DRIVE}/image_02"]  # not an Eigen test drive
    return clips[0]


def test_the_shared_raw_drive_is_read_with_its_intrinsics(shared_raw_clip: Clip, tmp_path: Path) -> None:
    """The real KITTI raw drive: 268 colour frames at 621x187, K = P_rect_02 at that size, and at the
    training size u' = (u + 0.5) s - 0.5 with s = 208/621 across, 64/187 down; its triplets feed a step."""
    from training.model import LossConfig, build_strategy, compute_losses
    from training.nets import DepthNet, PoseNet

    clip = shared_raw_clip
    assert len(clip) == 268
    first, last = clip.load(0), clip.load(267)
    assert first.shape == last.shape == (187, 621, 3) and first.dtype == np.uint8
    assert np.ptp(first.reshape(-1, 3).mean(0)) > 1.0  # colour, not three equal channels
    np.testing.assert_allclose(clip.K, RAW_K, atol=1e-9)

    prepare_cache([clip], tmp_path / "cache", size_hw=(64, 208), progress=False)
    dataset = TripletDataset(tmp_path / "cache")
    sx, sy = 208 / 621, 64 / 187
    expected = np.array([[360.7688 * sx, 0.0, (304.5297 + 0.5) * sx - 0.5],
                         [0.0, 360.7688 * sy, (86.177 + 0.5) * sy - 0.5], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(dataset.clips[0].K, expected, rtol=1e-12)
    assert dataset.clips[0].K[0, 0] == pytest.approx(120.84, abs=0.01)
    kept = len(dataset.clips[0].frame_paths)
    assert 200 <= kept <= 268 and len(dataset) == kept - 2  # the car drives: few frames are static

    torch.manual_seed(0)
    depth_net, pose_net = DepthNet(width=0.125), PoseNet(width=0.25)
    strategy = build_strategy("posecnn", pose_net=pose_net)
    optimizer = torch.optim.Adam([*depth_net.parameters(), *pose_net.parameters()], lr=1e-3)
    batch = dataset.batch([0, len(dataset) // 2], [False, True])
    before = [p.detach().clone() for p in depth_net.parameters()]
    out = compute_losses(batch, depth_net, strategy, LossConfig())
    optimizer.zero_grad()
    out.total.backward()
    optimizer.step()
    assert torch.isfinite(out.total) and 0.05 < float(out.photometric.detach()) < 5.0
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in depth_net.parameters())
    assert sum(float((p.detach() - b).abs().sum()) for p, b in zip(depth_net.parameters(), before, strict=True)) > 0


def test_mixed_triplets_repeat_the_smaller_source(synth_root: Path, tmp_path: Path) -> None:
    from training.data import MixedTripletDataset

    clip, _ = _clip_with_duplicates(synth_root)
    seq = KittiOdometrySequence(synth_root, "50", camera=2)
    frames = [seq[i].image for i in range(12)]
    prepare_cache([Clip("test/all", 12, lambda i: frames[i], seq.K)], tmp_path / "a", size_hw=(32, 104), progress=False)
    prepare_cache([clip], tmp_path / "b", size_hw=(32, 104), progress=False)
    primary, secondary = TripletDataset(tmp_path / "a"), TripletDataset(tmp_path / "b")
    assert (len(primary), len(secondary)) == (10, 3)
    mixed = MixedTripletDataset(primary, secondary, share=0.5)
    assert mixed.repeats == 3 and len(mixed) == 19 and mixed.share == pytest.approx(9 / 19)
    for virtual, real in ((10, 0), (12, 2), (13, 0), (18, 2)):
        np.testing.assert_array_equal(mixed.load(virtual)[0], secondary.load(real)[0])
    np.testing.assert_array_equal(mixed.load(9)[0], primary.load(9)[0])
    assert tuple(mixed.batch([0, 15], [False, True]).images.shape) == (2, 3, 3, 32, 104)
    assert MixedTripletDataset(primary, secondary, share=0.05).repeats == 1  # at least once
    with pytest.raises(IndexError):
        mixed.load(19)


def test_mix_config_names_its_own_keys(tmp_path: Path) -> None:
    from training.config import load_train_config
    from training.data.build import mix_data_config

    cfg = load_train_config(None, ["data.height=64", "data.width=208", "mix.source=kitti_raw", "mix.root=/raw",
                                   "mix.eigen_test_split=/split.txt", "mix.share=0.3"])
    mixed = mix_data_config(cfg.data, cfg.mix)
    assert (mixed.source, mixed.root, mixed.cameras, mixed.height, mixed.width) == ("kitti_raw", "/raw", (2,), 64, 208)
    assert mix_data_config(cfg.data, load_train_config(None, []).mix) is None
    with pytest.raises(ConfigError, match=r"mix.source=kitti_raw needs mix.eigen_test_split"):
        mix_data_config(cfg.data, load_train_config(None, ["mix.source=kitti_raw", "mix.root=/raw", "mix.share=0.3"]).mix)
    with pytest.raises(ConfigError, match="mix.share must be in"):
        load_train_config(None, ["mix.source=kitti_raw", "mix.share=0"])
