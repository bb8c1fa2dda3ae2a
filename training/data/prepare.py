"""Prepared-triplet cache (``vo-prepare``): resized moving frames as PNG + one JSON index.

Layout of a cache folder::

    CACHE/frames/<clip key>/<frame:06d>.png   RGB, resized to (height, width)
    CACHE/frames/<clip key>/clip.json         frame names, 3x3 K at the cache size, the settings
    CACHE/index.json                          the settings, every clip's entry and the triplet count

Static frames are removed first (paper section 5, after SfMLearner): a frame is dropped when the
mean magnitude of the Farneback optical flow (``cv2.calcOpticalFlowFarneback``) from the last
kept frame is under ``min_flow_px`` pixels, measured on the resized greyscale frames the network
sees. Triplets are three consecutive kept frames, so one may straddle a removed frame.

Preparation is resumable: a clip whose ``clip.json`` matches the settings is not redone, and the
index is written last, atomically.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from training.data.clips import Clip
from vo.data.images import read_image, write_png
from vo.errors import DataError
from vo.geometry import resize_intrinsics
from vo.trajectory_io import atomic_write_text

log = logging.getLogger(__name__)

CACHE_VERSION = 1
INDEX_NAME = "index.json"


@dataclass(frozen=True)
class PreparedClip:
    """One clip in the cache: its kept frame files (in order) and intrinsics at the cache size."""

    name: str
    frame_paths: list[Path]
    K: np.ndarray


def mean_flow_magnitude(gray_a: np.ndarray, gray_b: np.ndarray) -> float:
    """Mean length (pixels) of the dense Farneback flow from ``gray_a`` to ``gray_b`` (uint8 (H, W))."""
    flow = cv2.calcOpticalFlowFarneback(gray_a, gray_b, None, pyr_scale=0.5, levels=3, winsize=15,
                                        iterations=3, poly_n=5, poly_sigma=1.2, flags=0)
    return float(np.linalg.norm(flow, axis=2).mean())


def moving_frames(grays: Sequence[np.ndarray], min_flow_px: float) -> list[int]:
    """Indices of the frames kept after static-frame removal (the first frame is always kept)."""
    kept = [0] if grays else []
    for i in range(1, len(grays)):
        if mean_flow_magnitude(grays[kept[-1]], grays[i]) >= min_flow_px:
            kept.append(i)
    return kept


def clip_key(name: str) -> str:
    """Folder name of a clip in the cache (``/`` replaced, so each clip is one folder)."""
    return name.replace("/", "__")


def _settings(size_hw: tuple[int, int], min_flow_px: float) -> dict:
    return {"version": CACHE_VERSION, "size_hw": list(size_hw), "min_flow_px": float(min_flow_px)}


def _prepare_clip(clip: Clip, folder: Path, size_hw: tuple[int, int], min_flow_px: float, bar: tqdm) -> dict:
    settings = _settings(size_hw, min_flow_px)
    manifest_path = folder / "clip.json"
    if manifest_path.is_file():
        manifest = json.loads(manifest_path.read_text())
        if manifest.get("settings") == settings and manifest.get("name") == clip.name:
            bar.update(len(clip))
            return manifest
    height, width = size_hw
    images, native_wh = [], None
    for i in range(len(clip)):
        image = clip.load(i)
        wh = (image.shape[1], image.shape[0])
        if native_wh is not None and wh != native_wh:
            raise DataError(f"clip {clip.name}: frame {i} is {wh[0]}x{wh[1]}, the first frame {native_wh[0]}x{native_wh[1]}")
        native_wh = wh
        images.append(cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA))
        bar.update(1)
    kept = moving_frames([cv2.cvtColor(im, cv2.COLOR_RGB2GRAY) for im in images], min_flow_px)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i in kept:
        names.append(f"{i:06d}.png")
        write_png(folder / names[-1], images[i])
    K = resize_intrinsics(clip.K, native_wh, (width, height)) if native_wh else clip.K
    manifest = {"name": clip.name, "settings": settings, "frames": names, "num_input_frames": len(clip),
                "K": np.asarray(K).tolist()}
    atomic_write_text(manifest_path, json.dumps(manifest))
    if len(kept) < len(clip):
        log.info("%s: %d of %d frames static (mean flow < %.2f px), removed", clip.name, len(clip) - len(kept),
                 len(clip), min_flow_px)
    return manifest


def prepare_cache(
    clips: Sequence[Clip],
    cache_dir: str | os.PathLike,
    *,
    size_hw: tuple[int, int] = (128, 416),
    min_flow_px: float = 1.0,
    progress: bool = True,
) -> Path:
    """Resize, remove static frames and write every clip into ``cache_dir``; returns the index path.

    Resumable: clips already prepared with the same settings are skipped.
    """
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    keys = [clip_key(c.name) for c in clips]
    if len(set(keys)) != len(keys):
        raise DataError(f"{cache_dir}: two clips share a name; clip names must be unique")
    entries = []
    with tqdm(total=sum(len(c) for c in clips), desc="prepare", unit="frame", disable=not progress) as bar:
        for clip, key in zip(clips, keys, strict=True):
            manifest = _prepare_clip(clip, cache_dir / "frames" / key, size_hw, min_flow_px, bar)
            entries.append({"key": key, "name": clip.name, "frames": manifest["frames"], "K": manifest["K"]})
    triplets = sum(max(0, len(e["frames"]) - 2) for e in entries)
    if triplets == 0:
        raise DataError(f"{cache_dir}: no triplets: every clip has fewer than 3 moving frames")
    index = {**_settings(size_hw, min_flow_px), "clips": entries, "num_triplets": triplets}
    index_path = cache_dir / INDEX_NAME
    atomic_write_text(index_path, json.dumps(index))
    log.info("%s: %d clips, %d triplets", cache_dir, len(entries), triplets)
    return index_path


def read_cache(cache_dir: str | os.PathLike) -> tuple[tuple[int, int], list[PreparedClip]]:
    """The cache's (height, width) and its clips, checked against the files on disk."""
    cache_dir = Path(cache_dir)
    index_path = cache_dir / INDEX_NAME
    if not index_path.is_file():
        raise DataError(f"{index_path}: no prepared-triplet index (run vo-prepare first)")
    try:
        index = json.loads(index_path.read_text())
        size_hw = (int(index["size_hw"][0]), int(index["size_hw"][1]))
        entries = index["clips"]
    except (ValueError, KeyError, TypeError, IndexError) as exc:
        raise DataError(f"{index_path}: malformed index ({exc})") from None
    if index.get("version") != CACHE_VERSION:
        raise DataError(f"{index_path}: cache version {index.get('version')}, expected {CACHE_VERSION}; prepare again")
    clips = []
    for entry in entries:
        folder = cache_dir / "frames" / entry["key"]
        paths = [folder / name for name in entry["frames"]]
        if paths and not paths[-1].is_file():
            raise DataError(f"{paths[-1]}: prepared frame missing (cache incomplete; run vo-prepare again)")
        clips.append(PreparedClip(entry["name"], paths, np.asarray(entry["K"], dtype=np.float64)))
    return size_hw, clips


def load_prepared_frame(path: Path, size_hw: tuple[int, int]) -> np.ndarray:
    """One cached frame, RGB uint8 (H, W, 3), checked to be of the cache size."""
    image = read_image(path)
    if image.shape[:2] != tuple(size_hw) or image.ndim != 3:
        raise DataError(f"{path}: expected an RGB image of {size_hw[1]}x{size_hw[0]}, got shape {image.shape}")
    return image
