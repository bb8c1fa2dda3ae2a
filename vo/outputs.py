"""The files of a run folder (``vo-run --out DIR``), staged so a failed run leaves nothing behind.

Files (see the "Run outputs" contract): ``NN.txt`` (KITTI, smoothed), ``NN_tum.txt`` (TUM),
``NN_raw.txt`` (KITTI, before smoothing), ``NN_gt.txt`` (ground truth of the same frames, when
known), ``run.json``, ``eval.json`` (when ground truth is known), optional ``map.ply`` and ``.rrd``.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import open3d as o3d

from vo.errors import DataError
from vo.trajectory_io import Trajectory, atomic_write_text, write_kitti, write_tum

log = logging.getLogger(__name__)


class StagedOutputDir:
    """A hidden sibling folder that files are written into, moved into ``out`` on :meth:`commit`.

    Used as a context manager: leaving it with an exception (or without a commit) deletes the
    staging folder, so ``out`` never holds a partial run. On commit, a missing ``out`` is created
    by one rename; an existing one gets each file replaced atomically (other files are kept).
    """

    def __init__(self, out: str | os.PathLike) -> None:
        self.out = Path(out)
        if self.out.exists() and not self.out.is_dir():
            raise DataError(f"{self.out}: --out exists and is not a folder")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-", dir=self.out.parent))
        self.committed = False

    def __enter__(self) -> StagedOutputDir:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if not self.committed:
            self.discard()

    def file(self, name: str) -> Path:
        """Path of ``name`` inside the staging folder."""
        return self.path / name

    def commit(self) -> Path:
        """Move the staged files into ``out``; returns ``out``."""
        if not self.out.exists():
            os.replace(self.path, self.out)
        else:
            for item in sorted(self.path.iterdir()):
                os.replace(item, self.out / item.name)
            self.path.rmdir()
        self.committed = True
        return self.out

    def discard(self) -> None:
        """Delete the staging folder and everything in it."""
        shutil.rmtree(self.path, ignore_errors=True)


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def write_json(path: Path, doc: dict[str, Any]) -> None:
    """Write ``doc`` as indented JSON, atomically (NaN/Inf become null)."""
    def clean(v: Any) -> Any:
        if isinstance(v, float | np.floating) and not np.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, list | tuple):
            return [clean(x) for x in v]
        return v

    atomic_write_text(path, json.dumps(clean(doc), indent=1, default=_json_default, allow_nan=False) + "\n")


def write_trajectories(folder: Path, name: str, est: Trajectory, raw: Trajectory, gt: Trajectory | None) -> None:
    """``NN.txt``, ``NN_tum.txt``, ``NN_raw.txt`` and (with ground truth) ``NN_gt.txt``.

    KITTI files have one row per processed frame, row ``i`` = frame id ``i`` (frames are
    processed from the first one without gaps), first pose the identity.
    """
    write_kitti(folder / f"{name}.txt", est.T_world_cam)
    write_tum(folder / f"{name}_tum.txt", est.T_world_cam, est.timestamps)
    write_kitti(folder / f"{name}_raw.txt", raw.T_world_cam)
    if gt is not None:
        write_kitti(folder / f"{name}_gt.txt", gt.T_world_cam)


def write_map_ply(path: Path, cloud: o3d.geometry.PointCloud) -> None:
    """The keyframe map as a binary PLY, through a temporary file and a rename."""
    tmp = path.with_name(f".{path.name}.tmp.ply")
    if not o3d.io.write_point_cloud(str(tmp), cloud, write_ascii=False):
        tmp.unlink(missing_ok=True)
        raise DataError(f"{path}: open3d could not write the point cloud")
    os.replace(tmp, path)
