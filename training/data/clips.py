"""Monocular clips for training: ordered frames of one camera plus its intrinsics.

A :class:`Clip` is what the triplet preparation consumes: ``len(clip)`` frames, ``clip.load(i)``
an RGB uint8 image (H, W, 3) at the clip's native size, ``clip.K`` the 3x3 intrinsics (pixels) of
those images. Each stereo camera of a drive is its own monocular clip (paper section 5: "2
monocular sequences" per stereo sequence).

Sources: KITTI raw with the Eigen split (test drives excluded), KITTI odometry (00-08 by
default), Cityscapes ``leftImg8bit_sequence`` (bottom car bonnet cropped), and the synthetic
worlds of :mod:`vo.data.synth` (training ids 50-99 only).
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo.data.images import read_image, to_rgb
from vo.data.kitti import KittiOdometrySequence, KittiRawDrive
from vo.errors import ConfigError, DataError

log = logging.getLogger(__name__)

#: KITTI odometry sequences 09 and 10 are the raw drives below (KITTI odometry devkit mapping).
#: Both drives belong to the Eigen *training* split, so an Eigen-trained model has seen them.
ODOMETRY_TEST_RAW_DRIVES = {"09": "2011_09_30_drive_0033_sync", "10": "2011_09_30_drive_0034_sync"}
#: The VO papers' training sequences (SfMLearner, Wang et al. supplementary): test on 09 and 10.
ODOMETRY_TRAIN_SEQUENCES = ("00", "01", "02", "03", "04", "05", "06", "07", "08")
#: Synthetic ids reserved for training; evaluation and demos use 00..09 (see docs/contracts).
SYNTH_TRAIN_IDS = range(50, 100)
#: Cityscapes: the bottom 25 % shows the car bonnet and the Mercedes star; cropped as in
#: SfMLearner's cityscapes loader (common practice for self-supervised depth on Cityscapes).
CITYSCAPES_BOTTOM_CROP = 0.25
#: Cityscapes sequences run at 17 Hz; every second frame (as SfMLearner) gives KITTI-like motion.
CITYSCAPES_FRAME_STEP = 2


@dataclass(frozen=True)
class Clip:
    """One monocular frame sequence.

    Attributes:
        name: unique, stable name (``source/drive/camera``), used as the cache key.
        length: number of frames.
        load: ``load(i)`` -> RGB uint8 (H, W, 3) image of frame ``i`` at the native size.
        K: 3x3 float64 intrinsics (pixels) of the images ``load`` returns.
    """

    name: str
    length: int
    load: Callable[[int], np.ndarray]
    K: np.ndarray

    def __len__(self) -> int:
        return self.length


def _frames_of(reader: KittiOdometrySequence | KittiRawDrive) -> Callable[[int], np.ndarray]:
    return lambda i: to_rgb(reader[i].image)


def read_eigen_test_drives(split_file: str | os.PathLike) -> set[str]:
    """``DATE/DATE_drive_XXXX_sync`` of every drive in an Eigen test-file list (``date/drive frame side``)."""
    path = Path(split_file)
    if not path.is_file():
        raise DataError(f"{path}: Eigen split file not found")
    drives = set()
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        drive = line.split()[0]
        if drive.count("/") != 1:
            raise DataError(f"{path}:{number}: expected 'DATE/DATE_drive_XXXX_sync FRAME SIDE', got {line.strip()!r}")
        drives.add(drive)
    return drives


def kitti_raw_clips(
    root: str | os.PathLike,
    test_split_file: str | os.PathLike,
    *,
    cameras: Sequence[int] = (2, 3),
) -> list[Clip]:
    """Every drive of a KITTI raw root except the Eigen test drives, one clip per colour camera.

    Args:
        root: folder with ``DATE/calib_cam_to_cam.txt`` and ``DATE/DATE_drive_XXXX_sync/``.
        test_split_file: the Eigen test list; its drives are left out of training.
        cameras: KITTI camera numbers (2 = left colour, 3 = right colour).
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: KITTI raw root not found")
    excluded = read_eigen_test_drives(test_split_file)
    clips = []
    skipped = 0
    for date_dir in sorted(p for p in root.iterdir() if p.is_dir() and re.fullmatch(r"\d{4}_\d{2}_\d{2}", p.name)):
        for drive_dir in sorted(p for p in date_dir.iterdir() if p.is_dir() and p.name.endswith("_sync")):
            if f"{date_dir.name}/{drive_dir.name}" in excluded:
                skipped += 1
                continue
            for camera in cameras:
                reader = KittiRawDrive(root, date_dir.name, drive_dir.name, camera=camera)
                clips.append(Clip(f"kitti_raw/{drive_dir.name}/image_{camera:02d}", len(reader), _frames_of(reader),
                                  reader.K))
    if not clips:
        raise DataError(f"{root}: no KITTI raw training drives (DATE/DATE_drive_XXXX_sync) outside the Eigen test split")
    log.info("KITTI raw: %d clips, %d Eigen test drives left out", len(clips), skipped)
    seen = sorted(seq for seq, drive in ODOMETRY_TEST_RAW_DRIVES.items() if any(drive in c.name for c in clips))
    if seen:
        log.warning(
            "the Eigen training split contains the raw drives of KITTI odometry %s (%s): a model trained on it "
            "has seen those VO test sequences, so odometry results on them are not on unseen data",
            " and ".join(seen), ", ".join(ODOMETRY_TEST_RAW_DRIVES[s] for s in seen),
        )
    return clips


def _seq_id(seq: str | int) -> str:
    return f"{int(seq):02d}" if str(seq).isdigit() else str(seq)


def kitti_odometry_clips(
    root: str | os.PathLike,
    sequences: Sequence[str] = ODOMETRY_TRAIN_SEQUENCES,
    *,
    cameras: Sequence[int] = (2, 3),
    name: str = "kitti_odometry",
) -> list[Clip]:
    """One clip per sequence and camera of a KITTI odometry root (train on 00-08, test 09/10)."""
    clips = []
    for seq in (_seq_id(s) for s in sequences):
        if name == "kitti_odometry" and seq in ODOMETRY_TEST_RAW_DRIVES:
            log.warning("training on KITTI odometry %s: it is a VO test sequence (VO papers train on 00-08)", seq)
        for camera in cameras:
            reader = KittiOdometrySequence(root, seq, camera=camera)
            clips.append(Clip(f"{name}/{seq}/image_{camera}", len(reader), _frames_of(reader), reader.K))
    if name == "kitti_odometry":
        log.warning(
            "note: the Eigen (KITTI raw) training split contains the frames of odometry 09 and 10 (%s); do not "
            "combine it with odometry 09/10 evaluation", ", ".join(ODOMETRY_TEST_RAW_DRIVES.values()),
        )
    return clips


def synthetic_clips(
    root: str | os.PathLike,
    sequences: Sequence[str],
    *,
    frames: int,
    width: int,
    height: int,
    cameras: Sequence[int] = (2, 3),
    look: str = "classic",
) -> list[Clip]:
    """Render (once, cached) and read synthetic training worlds; ids must be in 50..99.

    A look other than ``classic`` is rendered into ``root/look-<look>`` (the same ids, the same
    geometry, another appearance), so both looks can be cached side by side.
    """
    from vo.data.synth import ensure_sequence
    from vo.data.synth.appearance import LOOKS

    if look not in LOOKS:
        raise ConfigError(f"data.synth_look={look!r} is not one of {', '.join(LOOKS)}")
    root = Path(root) if look == "classic" else Path(root) / f"look-{look}"

    ids = [_seq_id(s) for s in sequences]
    bad = [s for s in ids if not (s.isdigit() and int(s) in SYNTH_TRAIN_IDS)]
    if bad:
        raise ConfigError(
            f"synthetic training sequences must have ids 50..99 (00..09 are evaluation and demo worlds), got {bad}"
        )
    for seq in ids:
        ensure_sequence(root, seq, frames=frames, width=width, height=height, seed=int(seq), look=look)
    return kitti_odometry_clips(root, ids, cameras=cameras, name="synthetic" if look == "classic" else f"synthetic-{look}")


def _cityscapes_intrinsics(path: Path) -> np.ndarray:
    try:
        intrinsic = json.loads(path.read_text())["intrinsic"]
        fx, fy, u0, v0 = (float(intrinsic[k]) for k in ("fx", "fy", "u0", "v0"))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path}: camera JSON needs intrinsic.fx, fy, u0, v0 ({exc})") from None
    if fx <= 0 or fy <= 0:
        raise DataError(f"{path}: non-positive focal length")
    return np.array([[fx, 0.0, u0], [0.0, fy, v0], [0.0, 0.0, 1.0]])


def cityscapes_clips(
    root: str | os.PathLike,
    split: str = "train",
    *,
    bottom_crop: float = CITYSCAPES_BOTTOM_CROP,
    frame_step: int = CITYSCAPES_FRAME_STEP,
) -> list[Clip]:
    """Cityscapes sequences: ``leftImg8bit_sequence/SPLIT/CITY/CITY_SEQ_FRAME_leftImg8bit.png``.

    Intrinsics come from ``camera/SPLIT/CITY/CITY_SEQ_*_camera.json`` (``intrinsic`` fx, fy, u0,
    v0). The bottom ``bottom_crop`` of every image (the car bonnet) is cut away, which leaves the
    intrinsics unchanged; every ``frame_step``-th frame is used.
    """
    root = Path(root)
    image_root = root / "leftImg8bit_sequence" / split
    camera_root = root / "camera" / split
    if not image_root.is_dir():
        raise DataError(f"{image_root}: Cityscapes leftImg8bit_sequence split folder not found")
    if not 0.0 <= bottom_crop < 1.0:
        raise ConfigError(f"cityscapes bottom crop must be in [0, 1), got {bottom_crop}")
    pattern = re.compile(r"(.+)_(\d+)_(\d+)_leftImg8bit\.png")
    clips = []
    for city_dir in sorted(p for p in image_root.iterdir() if p.is_dir()):
        groups: dict[str, list[tuple[int, Path]]] = {}
        for path in city_dir.iterdir():
            match = pattern.fullmatch(path.name)
            if match:
                groups.setdefault(f"{match[1]}_{match[2]}", []).append((int(match[3]), path))
        for key in sorted(groups):
            frames = [p for _, p in sorted(groups[key])][::frame_step]
            cameras = sorted((camera_root / city_dir.name).glob(f"{key}_*_camera.json"))
            if not cameras:
                raise DataError(f"{camera_root / city_dir.name}: no {key}_*_camera.json for the sequence {key}")
            K = _cityscapes_intrinsics(cameras[0])

            def load(i: int, frames: list[Path] = frames) -> np.ndarray:
                image = to_rgb(read_image(frames[i]))
                return image[: int(round(image.shape[0] * (1.0 - bottom_crop)))]

            clips.append(Clip(f"cityscapes/{split}/{key}", len(frames), load, K))
    if not clips:
        raise DataError(f"{image_root}: no CITY_SEQ_FRAME_leftImg8bit.png sequences found")
    log.info("Cityscapes %s: %d sequences (bottom %.0f %% cropped, one frame in %d)", split, len(clips),
             100 * bottom_crop, frame_step)
    return clips
