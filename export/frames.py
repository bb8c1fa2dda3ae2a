"""Sample frames for the export's checks, int8 calibration and variant evaluation.

A source is either ``synthetic`` (a short sequence rendered by :func:`vo.data.synth.ensure_sequence`
into the synthetic cache, with ground-truth depth) or a folder: a KITTI sequence folder (its
``image_2`` with ``depth_2`` beside it when present, else ``image_0``), or a folder of images (and,
when the folder is an ``image_2``, the ``depth_2`` beside it). Images are resized to the model's
size with area interpolation, as :class:`vo.depth.onnx_model.OnnxDepthSource` does; grey images are
repeated over 3 channels; depth maps are resized with nearest neighbour.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vo.data.images import read_depth_png, read_image, to_rgb
from vo.errors import DataError

log = logging.getLogger(__name__)

SYNTHETIC = "synthetic"
#: The synthetic world used for calibration: a training id ("50".."99"), never an evaluation one.
SYNTHETIC_SEQ = "50"
SYNTHETIC_FRAMES = 48
#: Frames read from a folder at most (the first ones by name).
FRAME_LIMIT = 48
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True)
class SampleFrames:
    """Frames at the model's size.

    Attributes:
        images: (N, H, W, 3) uint8 RGB.
        depths: (N, H, W) float32 metres (0 = none), or None without ground truth.
        source: where they came from (for reports).
    """

    images: np.ndarray
    depths: np.ndarray | None
    source: str

    def __len__(self) -> int:
        return len(self.images)

    def split(self, first: int) -> tuple[SampleFrames, SampleFrames]:
        """The first ``first`` frames and the rest (disjoint)."""
        def part(sl: slice) -> SampleFrames:
            return SampleFrames(self.images[sl], None if self.depths is None else self.depths[sl], self.source)
        return part(slice(0, first)), part(slice(first, None))


def _image_folder(folder: Path) -> tuple[Path, Path | None]:
    """The image folder of ``folder`` and its depth folder (or None)."""
    for camera in ("image_2", "image_0"):
        if (folder / camera).is_dir():
            folder = folder / camera
            break
    depth = folder.parent / "depth_2"
    return folder, depth if folder.name == "image_2" and depth.is_dir() else None


def _resize(image: np.ndarray, size: tuple[int, int], interpolation: int) -> np.ndarray:
    if (image.shape[1], image.shape[0]) == size:
        return image
    return cv2.resize(image, size, interpolation=interpolation)


def load_folder_frames(folder: str | os.PathLike, size: tuple[int, int], limit: int) -> SampleFrames:
    """Up to ``limit`` frames (sorted by name) of ``folder`` at ``size`` (width, height)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: frame folder not found")
    images_dir, depth_dir = _image_folder(folder)
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[:limit]
    if not files:
        raise DataError(f"{images_dir}: no .png or .jpg images")
    images = []
    for path in files:
        image = to_rgb(read_image(path))
        shrink = image.shape[1] > size[0]
        images.append(_resize(image, size, cv2.INTER_AREA if shrink else cv2.INTER_LINEAR))
    depths = None
    if depth_dir is not None:
        depths = np.stack([_resize(read_depth_png(depth_dir / f"{p.stem}.png"), size, cv2.INTER_NEAREST) for p in files])
    log.info("%d frames from %s%s", len(files), images_dir, " with depth" if depths is not None else "")
    return SampleFrames(np.stack(images), depths, str(images_dir))


def load_synthetic_frames(
    size: tuple[int, int], root: str | os.PathLike | None = None, *, progress: bool = True
) -> SampleFrames:
    """Frames of synthetic sequence :data:`SYNTHETIC_SEQ` rendered at ``size`` (cached), with depth."""
    from vo.data.synth import default_cache_dir, ensure_sequence

    root = Path(root) if root is not None else default_cache_dir()
    ensure_sequence(root, SYNTHETIC_SEQ, frames=SYNTHETIC_FRAMES, width=size[0], height=size[1],
                    progress=progress)
    return load_folder_frames(root / "sequences" / SYNTHETIC_SEQ, size, SYNTHETIC_FRAMES)


def load_frames(
    spec: str, size: tuple[int, int], limit: int = FRAME_LIMIT, *, progress: bool = True
) -> SampleFrames:
    """Up to ``limit`` frames of ``spec`` (``synthetic`` or a folder, see the module doc) at ``size`` (width, height)."""
    if spec == SYNTHETIC:
        frames = load_synthetic_frames(size, progress=progress)
        return frames.split(limit)[0]
    return load_folder_frames(spec, size, limit)
