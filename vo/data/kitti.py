"""KITTI odometry and KITTI raw readers: lazy frame streams with checked calibration.

Odometry layout (the official ``dataset/`` folder)::

    ROOT/sequences/NN/image_{0,1,2,3}/000000.png ...
    ROOT/sequences/NN/calib.txt          P0: .. P3: (12 numbers each), optional Tr:
    ROOT/sequences/NN/times.txt          optional; without it 10 Hz is assumed (with a warning)
    ROOT/sequences/NN/depth_{0,2}/*.png  optional ground-truth depth, uint16 metres x 256
    ROOT/poses/NN.txt                    optional ground truth (camera 0, camera to world)

Raw layout::

    ROOT/DATE/calib_cam_to_cam.txt       P_rect_00: .. P_rect_03:
    ROOT/DATE/DATE_drive_XXXX_sync/image_0N/data/*.png (+ timestamps.txt)
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import numpy as np

from vo.data.frame import Frame, UnreadableFrame, resize_frame
from vo.data.images import read_depth_png, read_image
from vo.errors import DataError
from vo.geometry import resize_intrinsics, se3_inverse
from vo.trajectory_io import Trajectory, read_kitti

log = logging.getLogger(__name__)

#: The stereo partner of each KITTI camera (0/1 grey, 2/3 colour).
STEREO_PARTNER = {0: 1, 2: 3}
KITTI_FRAME_RATE_HZ = 10.0


def parse_kitti_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Every ``KEY: numbers`` line of a KITTI calibration file as a float64 array.

    Lines that are not numeric (``calib_time: 09-Jan-2012 13:57:47``) are skipped; a line whose
    key looks like a matrix (P*, R*, T*, K*, S*, D*) but whose values are not numbers is an error.
    """
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: calibration file not found")
    out: dict[str, np.ndarray] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataError(f"{path}:{number}: malformed calibration line (no 'KEY:'): {line.strip()!r}")
        key = key.strip()
        try:
            out[key] = np.array([float(x) for x in rest.split()], dtype=np.float64)
        except ValueError:
            if key[:1] in "PRTKSD" and key != "calib_time":
                raise DataError(f"{path}:{number}: malformed calibration line {key!r}: values are not numbers") from None
    return out


def _projection(calib: dict[str, np.ndarray], key: str, path: Path) -> np.ndarray:
    if key not in calib:
        raise DataError(f"{path}: no {key} line; it is needed for the chosen camera")
    values = calib[key]
    if values.size != 12:
        raise DataError(f"{path}: {key} needs 12 numbers (3x4 projection matrix), got {values.size}")
    P = values.reshape(3, 4)
    if P[0, 0] <= 0 or P[1, 1] <= 0:
        raise DataError(f"{path}: {key} has a non-positive focal length")
    return P


def _camera_offset(P: np.ndarray) -> np.ndarray:
    """``T_cam0_camN`` of a rectified KITTI camera: a pure translation along x (and tiny y, z)."""
    t = np.linalg.solve(P[:, :3], P[:, 3])  # X_camN = X_cam0 + t
    T = np.eye(4)
    T[:3, 3] = -t
    return T


def _list_pngs(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise DataError(f"{folder}: image folder not found")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() == ".png")
    if not files:
        raise DataError(f"{folder}: no PNG images in the folder")
    return files


class _LazyFrames:
    """Shared behaviour of the readers: length, iteration, intrinsics after the optional resize."""

    image_paths: list[Path]
    K_full: np.ndarray
    native_size: tuple[int, int]
    size: tuple[int, int] | None
    timestamps: np.ndarray
    gt: Trajectory | None = None

    @property
    def K(self) -> np.ndarray:
        """Intrinsics of the frames as yielded (after the optional resize)."""
        return self.K_full if self.size is None else resize_intrinsics(self.K_full, self.native_size, self.size)

    def __len__(self) -> int:
        return len(self.image_paths)

    def __getitem__(self, i: int) -> Frame:
        if not 0 <= i < len(self):
            raise IndexError(i)
        frame = self._read_frame(i)
        if frame.size != self.native_size:
            raise DataError(f"{self.image_paths[i]}: size {frame.size} differs from the first image's {self.native_size}")
        return frame if self.size is None else resize_frame(frame, self.size)

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def stream(self) -> Iterator[Frame | UnreadableFrame]:
        """Every frame in order; one that cannot be read comes as an :class:`UnreadableFrame`
        (so a run can skip it) instead of ending the iteration with an error."""
        for i in range(len(self)):
            try:
                yield self[i]
            except DataError as exc:
                yield self._unreadable(i, str(exc))

    def _unreadable(self, i: int, error: str) -> UnreadableFrame:
        stem = self.image_paths[i].stem
        return UnreadableFrame(
            index=int(stem) if stem.isdigit() else i, timestamp=float(self.timestamps[i]), error=error,
            T_world_cam_gt=None if self.gt is None else self.gt.T_world_cam[i],
        )

    def _read_frame(self, i: int) -> Frame:
        raise NotImplementedError


def _native_size(path: Path) -> tuple[int, int]:
    first = read_image(path)
    return first.shape[1], first.shape[0]


class KittiOdometrySequence(_LazyFrames):
    """One KITTI odometry sequence for one camera; frames are read lazily on access.

    Args:
        root: the dataset root holding ``sequences/`` and ``poses/``.
        seq: sequence id, e.g. ``"09"`` or ``9``.
        camera: 0..3 (0/1 grey, 2/3 colour). Ground truth is re-expressed for this camera.
        size: optional (width, height) every frame is resized to; intrinsics follow.
        with_right: also read the stereo partner's image (camera 1 for 0, 3 for 2).
        with_depth: also read ``depth_N/`` ground-truth depth (an error if it is missing).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        seq: str | int,
        *,
        camera: int = 2,
        size: tuple[int, int] | None = None,
        with_right: bool = False,
        with_depth: bool = False,
    ) -> None:
        self.root = Path(root)
        self.seq = f"{int(seq):02d}" if str(seq).isdigit() else str(seq)
        if camera not in (0, 1, 2, 3):
            raise DataError(f"camera must be 0, 1, 2 or 3, got {camera}")
        self.camera = camera
        self.size = size
        self.seq_dir = self.root / "sequences" / self.seq
        if not self.seq_dir.is_dir():
            raise DataError(f"{self.seq_dir}: sequence folder not found (is --root the KITTI 'dataset' folder?)")
        self.image_paths = _list_pngs(self.seq_dir / f"image_{camera}")
        n = len(self.image_paths)

        calib_path = self.seq_dir / "calib.txt"
        calib = parse_kitti_calib(calib_path)
        P = _projection(calib, f"P{camera}", calib_path)
        self.K_full = P[:, :3].copy()
        self.T_cam0_cam = _camera_offset(P)
        self.T_cam_velo = calib["Tr"].reshape(3, 4) if "Tr" in calib and calib["Tr"].size == 12 else None

        self.right_paths: list[Path] | None = None
        self.baseline: float | None = None
        if with_right:
            partner = STEREO_PARTNER.get(camera)
            if partner is None:
                raise DataError(f"camera {camera} is a right camera; stereo needs camera 0 or 2 as the left one")
            P_right = _projection(calib, f"P{partner}", calib_path)
            self.baseline = float(_camera_offset(P_right)[0, 3] - self.T_cam0_cam[0, 3])
            self.right_paths = _list_pngs(self.seq_dir / f"image_{partner}")
            if len(self.right_paths) != n:
                raise DataError(
                    f"{self.seq_dir}: image_{camera} has {n} images but image_{partner} has {len(self.right_paths)}"
                )

        self.depth_paths: list[Path] | None = None
        if with_depth:
            depth_dir = self.seq_dir / f"depth_{camera}"
            if not depth_dir.is_dir():
                raise DataError(f"{depth_dir}: ground-truth depth folder not found (needed for --depth gt)")
            self.depth_paths = [depth_dir / p.name for p in self.image_paths]
            missing = [p for p in self.depth_paths if not p.is_file()]
            if missing:
                raise DataError(f"{depth_dir}: {len(missing)} of {n} depth maps missing, first {missing[0].name}")

        times_path = self.seq_dir / "times.txt"
        if times_path.is_file():
            self.timestamps = self._read_times(times_path, n)
        else:
            log.warning("%s: no times.txt, assuming %.0f Hz", self.seq_dir, KITTI_FRAME_RATE_HZ)
            self.timestamps = np.arange(n) / KITTI_FRAME_RATE_HZ

        poses_path = self.root / "poses" / f"{self.seq}.txt"
        self.gt: Trajectory | None = None
        if poses_path.is_file():
            gt0 = read_kitti(poses_path)
            if len(gt0) != n:
                raise DataError(f"{poses_path}: {len(gt0)} poses but {self.seq_dir / f'image_{camera}'} has {n} images")
            # Ground truth is for camera 0; express it for this camera, world = this camera at frame 0.
            T = se3_inverse(self.T_cam0_cam) @ gt0.T_world_cam @ self.T_cam0_cam
            self.gt = Trajectory(T, self.timestamps.copy(), gt0.frame_ids)

        self.native_size = _native_size(self.image_paths[0])

    @staticmethod
    def _read_times(path: Path, n: int) -> np.ndarray:
        rows = [line.strip() for line in path.read_text().splitlines() if line.strip()]
        try:
            times = np.array([float(r) for r in rows])
        except ValueError:
            raise DataError(f"{path}: every line must be one number (seconds)") from None
        if len(times) != n:
            raise DataError(f"{path}: {len(times)} timestamps but {n} images")
        return times

    def _read_frame(self, i: int) -> Frame:
        frame = Frame(
            index=int(self.image_paths[i].stem) if self.image_paths[i].stem.isdigit() else i,
            timestamp=float(self.timestamps[i]),
            image=read_image(self.image_paths[i]),
            K=self.K_full,
            right_image=None if self.right_paths is None else read_image(self.right_paths[i]),
            baseline=self.baseline,
            depth=None if self.depth_paths is None else read_depth_png(self.depth_paths[i]),
            T_world_cam_gt=None if self.gt is None else self.gt.T_world_cam[i],
        )
        if frame.depth is not None and frame.depth.shape != frame.image.shape[:2]:
            raise DataError(f"{self.depth_paths[i]}: depth size differs from its image")
        return frame


class KittiRawDrive(_LazyFrames):
    """One KITTI raw drive (``DATE_drive_XXXX_sync``) for one camera, read lazily."""

    def __init__(
        self,
        root: str | os.PathLike,
        date: str,
        drive: str | int,
        *,
        camera: int = 2,
        size: tuple[int, int] | None = None,
    ) -> None:
        self.root = Path(root)
        drive_name = f"{date}_drive_{int(drive):04d}_sync" if str(drive).isdigit() else str(drive)
        self.drive_dir = self.root / date / drive_name
        if not self.drive_dir.is_dir():
            raise DataError(f"{self.drive_dir}: drive folder not found")
        image_dir = self.drive_dir / f"image_{camera:02d}"
        self.image_paths = _list_pngs(image_dir / "data")
        calib_path = self.root / date / "calib_cam_to_cam.txt"
        calib = parse_kitti_calib(calib_path)
        self.K_full = _projection(calib, f"P_rect_{camera:02d}", calib_path)[:, :3].copy()
        self.size = size
        stamps_path = image_dir / "timestamps.txt"
        n = len(self.image_paths)
        if stamps_path.is_file():
            self.timestamps = self._read_raw_times(stamps_path, n)
        else:
            log.warning("%s: no timestamps.txt, assuming %.0f Hz", image_dir, KITTI_FRAME_RATE_HZ)
            self.timestamps = np.arange(n) / KITTI_FRAME_RATE_HZ
        self.native_size = _native_size(self.image_paths[0])

    @staticmethod
    def _read_raw_times(path: Path, n: int) -> np.ndarray:
        rows = [line.strip() for line in path.read_text().splitlines() if line.strip()]
        if len(rows) != n:
            raise DataError(f"{path}: {len(rows)} timestamps but {n} images")
        try:
            stamps = [datetime.fromisoformat(r[:26]) for r in rows]
        except ValueError:
            raise DataError(f"{path}: timestamps must look like '2011-09-26 13:02:25.964389' ") from None
        return np.array([(s - stamps[0]).total_seconds() for s in stamps])

    def _read_frame(self, i: int) -> Frame:
        return Frame(index=i, timestamp=float(self.timestamps[i]), image=read_image(self.image_paths[i]), K=self.K_full)
