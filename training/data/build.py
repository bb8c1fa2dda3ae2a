"""From a ``DataConfig`` to a prepared-triplet cache: which clips, where the cache lives."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

from training.data.clips import (
    ODOMETRY_TRAIN_SEQUENCES,
    Clip,
    cityscapes_clips,
    kitti_odometry_clips,
    kitti_raw_clips,
    synthetic_clips,
)
from training.data.prepare import prepare_cache
from vo.errors import ConfigError

_PREPARE_KEYS = ("source", "root", "sequences", "cameras", "eigen_test_split", "cityscapes_split", "synth_frames",
                 "height", "width", "min_flow_px")


def synthetic_root(data) -> Path:
    """Where synthetic worlds are rendered: ``data.root`` or ``vo.data.synth.default_cache_dir()``."""
    if data.root:
        return Path(data.root)
    from vo.data.synth import default_cache_dir

    return default_cache_dir()


def clips_from_config(data) -> list[Clip]:
    """The clips a ``DataConfig`` names (see ``training/config.py`` for the keys)."""
    if data.source == "synthetic":
        return synthetic_clips(synthetic_root(data), data.sequences, frames=data.synth_frames, width=data.width,
                               height=data.height, cameras=data.cameras)
    if not data.root:
        raise ConfigError(f"data.root is required for data.source={data.source}")
    if data.source == "kitti_raw":
        if not data.eigen_test_split:
            raise ConfigError("data.eigen_test_split is required for kitti_raw (the Eigen test list, e.g. "
                              "../shared/data/splits/eigen_test_files.txt), so that test drives stay out of training")
        return kitti_raw_clips(data.root, data.eigen_test_split, cameras=data.cameras)
    if data.source == "kitti_odometry":
        return kitti_odometry_clips(data.root, data.sequences or ODOMETRY_TRAIN_SEQUENCES, cameras=data.cameras)
    if data.source == "cityscapes":
        return cityscapes_clips(data.root, data.cityscapes_split)
    raise ConfigError(f"data.source={data.source!r} has no clips; expected synthetic, kitti_raw, kitti_odometry or "
                      "cityscapes")


def settings_digest(data) -> str:
    """Short hash of the settings that change the prepared triplets."""
    settings = {k: getattr(data, k) for k in _PREPARE_KEYS}
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=list).encode()).hexdigest()[:12]


def cache_dir_for(data) -> Path:
    """``data.cache_dir``, or ``$VO_CACHE_DIR/prepared/<source>-<hash>`` (default ``~/.cache/ddvo-vo``)."""
    if data.cache_dir:
        return Path(data.cache_dir)
    base = Path(os.environ.get("VO_CACHE_DIR", Path.home() / ".cache" / "ddvo-vo"))
    return base / "prepared" / f"{data.source}-{settings_digest(data)}"


def prepare_from_config(data, *, progress: bool = True) -> Path:
    """Prepare (or finish preparing) the cache of ``data``; returns the cache folder."""
    cache = cache_dir_for(data)
    if data.source == "prepared":
        if not data.cache_dir:
            raise ConfigError("data.source=prepared needs data.cache_dir (a folder written by vo-prepare)")
        return cache
    prepare_cache(clips_from_config(data), cache, size_hw=(data.height, data.width), min_flow_px=data.min_flow_px,
                  progress=progress)
    return cache
