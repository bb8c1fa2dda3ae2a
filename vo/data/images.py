"""Checked image and depth-map I/O (OpenCV), with errors that name the file."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from vo.errors import DataError

#: KITTI depth PNGs store metres x 256 in uint16; 0 means no depth.
DEPTH_PNG_SCALE = 256.0


def read_image(path: str | os.PathLike) -> np.ndarray:
    """An 8-bit image: (H, W) for greyscale files, (H, W, 3) RGB for colour ones."""
    path = Path(path)
    image = _decode(path, "image file", "image")
    if image.dtype != np.uint8:
        raise DataError(f"{path}: expected an 8-bit image, got {image.dtype}")
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
        image = cv2.cvtColor(image, code)
    return image


def _decode(path: Path, what: str, kind: str) -> np.ndarray:
    """Decode an image file as stored (any depth, any channels), or raise naming the file."""
    if not path.is_file():
        raise DataError(f"{path}: {what} not found")
    data = np.fromfile(path, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None or _is_truncated_png(path, data):
        raise DataError(f"{path}: unreadable or truncated {kind} ({data.size} bytes)")
    return image


def _is_truncated_png(path: Path, data: np.ndarray) -> bool:
    """libpng decodes a cut-off file into a partly black image; the IEND chunk tells."""
    if path.suffix.lower() != ".png":
        return False
    return bytes(data[-12:].tobytes()).find(b"IEND") < 0


def read_depth_png(path: str | os.PathLike) -> np.ndarray:
    """Depth in metres (float32, 0 = no depth) from a KITTI-format uint16 PNG."""
    path = Path(path)
    depth = _decode(path, "depth file", "depth PNG")
    if depth.dtype != np.uint16 or depth.ndim != 2:
        raise DataError(f"{path}: depth PNG must be single-channel uint16 (metres x 256), got {depth.dtype} {depth.shape}")
    return depth.astype(np.float32) / DEPTH_PNG_SCALE


def write_depth_png(path: str | os.PathLike, depth_m: np.ndarray) -> None:
    """Write metres (0 or non-finite = no depth) as a KITTI uint16 PNG, clipped to 255.99 m."""
    depth = np.nan_to_num(np.asarray(depth_m, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    encoded = np.clip(np.round(depth * DEPTH_PNG_SCALE), 0, 65535).astype(np.uint16)
    write_png(path, encoded)


def write_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write an image (grey, RGB or uint16) as PNG; RGB input is converted to OpenCV's BGR."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise DataError(f"{path}: could not encode PNG")
    buf.tofile(path)


def to_gray(image: np.ndarray) -> np.ndarray:
    """Greyscale of an (H, W) or RGB (H, W, 3) image, same dtype."""
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def to_rgb(image: np.ndarray) -> np.ndarray:
    """RGB (H, W, 3) of a grey or RGB image: grey is repeated over 3 channels (for the network)."""
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image
