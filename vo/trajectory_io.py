"""Trajectory files: KITTI (12 numbers a row, optionally a leading frame index) and TUM.

All poses are camera-to-world (``T_world_cam``) 4x4 float64 matrices in the KITTI camera frame.
Readers accept what common tools write (trailing spaces, blank lines, ``#`` comments) and raise
:class:`~vo.errors.TrajectoryFileError` naming the file and line for anything else. Writers are
exact (shortest round-trip float text) and write atomically.
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vo.errors import TrajectoryFileError
from vo.geometry import orthonormality_error, orthonormalize

log = logging.getLogger(__name__)

#: Rotations whose ``|R^T R - I|`` exceeds this are rejected; smaller deviations (printed
#: precision) are re-orthonormalised with a warning.
ORTHONORMAL_REJECT = 1e-2
ORTHONORMAL_WARN = 1e-6


@dataclass(frozen=True)
class Trajectory:
    """A trajectory: ``T_world_cam`` (N, 4, 4), ``timestamps`` (N,) seconds, ``frame_ids`` (N,)."""

    T_world_cam: np.ndarray
    timestamps: np.ndarray
    frame_ids: np.ndarray

    def __len__(self) -> int:
        return len(self.T_world_cam)

    @property
    def positions_xyz(self) -> np.ndarray:
        """Camera centres in the world frame, (N, 3)."""
        return self.T_world_cam[:, :3, 3]

    def path_length(self) -> float:
        """Total distance travelled by the camera centre in metres."""
        return float(np.linalg.norm(np.diff(self.positions_xyz, axis=0), axis=1).sum())


def _rows(path: Path) -> Iterator[tuple[int, list[str]]]:
    """Yield (1-based line number, fields) for every non-blank, non-comment line."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise TrajectoryFileError(f"{path}: trajectory file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise TrajectoryFileError(f"{path}: cannot read trajectory file ({exc})") from None
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            yield number, stripped.replace(",", " ").split()


def _parse_floats(path: Path, number: int, fields: list[str]) -> np.ndarray:
    try:
        values = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        raise TrajectoryFileError(f"{path}:{number}: not a number in {' '.join(fields)!r}") from None
    if not np.all(np.isfinite(values)):
        raise TrajectoryFileError(f"{path}:{number}: NaN or Inf in the row")
    return values


def _checked_rotation(path: Path, number: int, R: np.ndarray, fixed: list[float]) -> np.ndarray:
    """R itself, or its nearest rotation when it is off by printed precision (noted in ``fixed``)."""
    err = orthonormality_error(R)
    if err > ORTHONORMAL_REJECT or np.linalg.det(R) <= 0:
        raise TrajectoryFileError(
            f"{path}:{number}: rotation is not orthonormal (|R^T R - I| = {err:.3g}); is this a pose file?"
        )
    if err > ORTHONORMAL_WARN:
        fixed.append(err)
        return orthonormalize(R)
    return R


def _warn_fixed(path: Path, fixed: list[float]) -> None:
    if fixed:
        log.warning(
            "%s: %d rotations off orthonormal by up to %.2g (printed precision), re-orthonormalised",
            path, len(fixed), max(fixed),
        )


def read_kitti(path: str | os.PathLike, *, timestamps: np.ndarray | None = None) -> Trajectory:
    """Read a KITTI pose file: 12 numbers a row (row-major 3x4), or 13 with a leading frame index.

    Without a leading index the frame id is the row number. ``timestamps`` (one per row) default
    to ``frame_id * 0.1`` (KITTI's 10 Hz).
    """
    path = Path(path)
    poses, ids = [], []
    fixed: list[float] = []
    width = None
    for number, fields in _rows(path):
        if len(fields) not in (12, 13):
            raise TrajectoryFileError(
                f"{path}:{number}: a KITTI pose row needs 12 numbers (or 13 with a frame index), got {len(fields)}"
            )
        if width is None:
            width = len(fields)
        elif len(fields) != width:
            raise TrajectoryFileError(f"{path}:{number}: {len(fields)} numbers where earlier rows have {width}")
        values = _parse_floats(path, number, fields)
        if width == 13:
            if values[0] != int(values[0]) or values[0] < 0:
                raise TrajectoryFileError(f"{path}:{number}: frame index {fields[0]!r} is not a whole number")
            ids.append(int(values[0]))
            values = values[1:]
        else:
            ids.append(len(poses))
        T = np.eye(4)
        T[:3, :4] = values.reshape(3, 4)
        T[:3, :3] = _checked_rotation(path, number, T[:3, :3], fixed)
        poses.append(T)
    if not poses:
        raise TrajectoryFileError(f"{path}: no poses in the file")
    _warn_fixed(path, fixed)
    frame_ids = np.array(ids, dtype=np.int64)
    if np.any(np.diff(frame_ids) <= 0):
        raise TrajectoryFileError(f"{path}: frame indices must increase")
    if timestamps is None:
        stamps = frame_ids * 0.1
    else:
        stamps = np.asarray(timestamps, dtype=np.float64)
        if len(stamps) != len(poses):
            raise TrajectoryFileError(f"{path}: {len(poses)} poses but {len(stamps)} timestamps")
    return Trajectory(np.stack(poses), stamps, frame_ids)


def read_tum(path: str | os.PathLike) -> Trajectory:
    """Read a TUM file: ``t tx ty tz qx qy qz qw`` a row (quaternion scalar last)."""
    path = Path(path)
    poses, stamps = [], []
    for number, fields in _rows(path):
        if len(fields) != 8:
            hint = " (no timestamp column? that looks like a KITTI file)" if len(fields) in (7, 12) else ""
            raise TrajectoryFileError(
                f"{path}:{number}: a TUM row needs 8 numbers 't tx ty tz qx qy qz qw', got {len(fields)}{hint}"
            )
        values = _parse_floats(path, number, fields)
        q = values[4:8]
        norm = np.linalg.norm(q)
        if abs(norm - 1.0) > ORTHONORMAL_REJECT:
            raise TrajectoryFileError(f"{path}:{number}: quaternion norm {norm:.4g} is far from 1")
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
        T[:3, 3] = values[1:4]
        stamps.append(values[0])
        poses.append(T)
    if not poses:
        raise TrajectoryFileError(f"{path}: no poses in the file")
    stamps_arr = np.array(stamps)
    if np.any(np.diff(stamps_arr) <= 0):
        raise TrajectoryFileError(f"{path}: timestamps must increase")
    return Trajectory(np.stack(poses), stamps_arr, np.arange(len(poses), dtype=np.int64))


def detect_format(path: str | os.PathLike) -> str:
    """``'kitti'`` or ``'tum'`` from the number of values in the first row."""
    for number, fields in _rows(Path(path)):
        if len(fields) in (12, 13):
            return "kitti"
        if len(fields) == 8:
            return "tum"
        hint = " (a TUM row without its timestamp?)" if len(fields) == 7 else ""
        raise TrajectoryFileError(f"{path}:{number}: {len(fields)} values: neither KITTI (12) nor TUM (8){hint}")
    raise TrajectoryFileError(f"{path}: no poses in the file")


def read_trajectory(path: str | os.PathLike, fmt: str = "auto") -> Trajectory:
    """Read a KITTI or TUM file; ``fmt`` is ``'kitti'``, ``'tum'`` or ``'auto'``."""
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "kitti":
        return read_kitti(path)
    if fmt == "tum":
        return read_tum(path)
    raise TrajectoryFileError(f"{path}: unknown trajectory format {fmt!r} (kitti, tum or auto)")


def _fmt(x: float) -> str:
    """Shortest text that reads back to exactly the same float."""
    return repr(float(x))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write a file through a temporary file and a rename, so readers never see half of it.

    The file gets the umask's usual permissions (``mkstemp`` alone would leave it 0600).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode())


def write_kitti(path: str | os.PathLike, T_world_cam: np.ndarray, *, frame_ids: np.ndarray | None = None) -> None:
    """Write poses as KITTI rows (no trailing space); with ``frame_ids``, a leading index column."""
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    lines = []
    for i, T in enumerate(T_world_cam):
        row = " ".join(_fmt(x) for x in T[:3, :4].reshape(-1))
        lines.append(row if frame_ids is None else f"{int(frame_ids[i])} {row}")
    atomic_write_text(path, "\n".join(lines) + "\n")


def write_tum(path: str | os.PathLike, T_world_cam: np.ndarray, timestamps: np.ndarray) -> None:
    """Write poses as TUM rows ``t tx ty tz qx qy qz qw``."""
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    quats = Rotation.from_matrix(T_world_cam[:, :3, :3]).as_quat()
    lines = [
        " ".join(_fmt(x) for x in (t, *T[:3, 3], *q))
        for t, T, q in zip(timestamps, T_world_cam, quats, strict=True)
    ]
    atomic_write_text(path, "\n".join(lines) + "\n")


def has_frame_index(path: str | os.PathLike) -> bool:
    """True when a KITTI file's rows carry a leading frame index (13 values instead of 12)."""
    for _, fields in _rows(Path(path)):
        return len(fields) == 13
    raise TrajectoryFileError(f"{path}: no poses in the file")
