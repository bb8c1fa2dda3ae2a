"""The user's own camera: a video file (OpenCV) or a folder of images, with a one-line calibration.

Calibration file: one line ``fx fy cx cy`` in pixels at the video's native resolution (blank
lines and ``#`` comments are ignored). There is no ground truth, depth or stereo partner.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from vo.data.frame import Frame, UnreadableFrame, resize_frame
from vo.data.images import read_image
from vo.errors import DataError
from vo.geometry import intrinsics_matrix, resize_intrinsics

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm")
DEFAULT_FRAME_RATE_HZ = 10.0


def read_pinhole_calibration(path: str | os.PathLike) -> np.ndarray:
    """3x3 intrinsics from a file whose one line is ``fx fy cx cy`` (pixels)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: calibration file not found")
    lines = [ln.split("#", 1)[0].strip() for ln in path.read_text(errors="replace").splitlines()]
    lines = [ln for ln in lines if ln]
    if len(lines) != 1:
        raise DataError(f"{path}: expected one line 'fx fy cx cy', found {len(lines)} lines")
    try:
        values = [float(v) for v in lines[0].replace(",", " ").split()]
    except ValueError:
        raise DataError(f"{path}: 'fx fy cx cy' must be four numbers, got {lines[0]!r}") from None
    if len(values) != 4:
        raise DataError(f"{path}: expected four numbers 'fx fy cx cy', got {len(values)}")
    fx, fy, cx, cy = values
    if not (fx > 0 and fy > 0 and np.isfinite(values).all()):
        raise DataError(f"{path}: focal lengths must be positive finite numbers, got fx={fx} fy={fy}")
    return intrinsics_matrix(fx, fy, cx, cy)


class VideoSequence:
    """Frames of a video file or an image folder, read lazily in order.

    Args:
        path: a video file OpenCV can decode, or a folder of images (sorted by name).
        calib: the ``fx fy cx cy`` file for the native resolution.
        size: optional (width, height) every frame is resized to; intrinsics follow.
        frame_rate_hz: timestamps of image folders, and of videos whose container gives no rate.
    """

    gt = None
    baseline = None

    def __init__(
        self,
        path: str | os.PathLike,
        calib: str | os.PathLike,
        *,
        size: tuple[int, int] | None = None,
        frame_rate_hz: float = DEFAULT_FRAME_RATE_HZ,
    ) -> None:
        self.path = Path(path)
        self.size = size
        self.frame_rate_hz = frame_rate_hz
        self.image_paths: list[Path] | None = None
        if self.path.is_dir():
            self.image_paths = sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self.image_paths:
                raise DataError(f"{self.path}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
            first = read_image(self.image_paths[0])
            self._count = len(self.image_paths)
        elif self.path.is_file():
            capture = self._open()
            ok, bgr = capture.read()
            self._count = max(0, int(capture.get(cv2.CAP_PROP_FRAME_COUNT)))
            capture.release()
            if not ok or bgr is None:
                raise DataError(f"{self.path}: the video opened but no frame could be decoded")
            first = bgr
        else:
            raise DataError(f"{self.path}: video file or image folder not found")
        self.native_size = (first.shape[1], first.shape[0])
        self.K_full = read_pinhole_calibration(calib)
        cx, cy = self.K_full[0, 2], self.K_full[1, 2]
        if not (0 <= cx < self.native_size[0] and 0 <= cy < self.native_size[1]):
            raise DataError(
                f"{calib}: principal point ({cx}, {cy}) lies outside the {self.native_size[0]}x{self.native_size[1]} "
                "images; the calibration must be for the native resolution"
            )

    def _open(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise DataError(f"{self.path}: OpenCV cannot open this video (unsupported format or corrupt file)")
        return capture

    @property
    def K(self) -> np.ndarray:
        """Intrinsics of the frames as yielded (after the optional resize)."""
        return self.K_full if self.size is None else resize_intrinsics(self.K_full, self.native_size, self.size)

    def __len__(self) -> int:
        """Number of frames (for videos, the container's count, which may be approximate or 0)."""
        return self._count

    def _frame(self, index: int, timestamp: float, image: np.ndarray) -> Frame:
        if (image.shape[1], image.shape[0]) != self.native_size:
            raise DataError(f"{self.path}: frame {index} has size {image.shape[1]}x{image.shape[0]}, "
                            f"the first frame {self.native_size[0]}x{self.native_size[1]}")
        frame = Frame(index=index, timestamp=timestamp, image=image, K=self.K_full)
        return frame if self.size is None else resize_frame(frame, self.size)

    def __iter__(self) -> Iterator[Frame]:
        for frame in self.stream():
            if isinstance(frame, UnreadableFrame):
                raise DataError(frame.error)
            yield frame

    def stream(self) -> Iterator[Frame | UnreadableFrame]:
        """Every frame in order; an image of a folder that cannot be read comes as an
        :class:`UnreadableFrame` (a video file ends at its first undecodable frame)."""
        if self.image_paths is not None:
            for i, p in enumerate(self.image_paths):
                try:
                    yield self._frame(i, i / self.frame_rate_hz, read_image(p))
                except DataError as exc:
                    yield UnreadableFrame(index=i, timestamp=i / self.frame_rate_hz, error=str(exc))
            return
        capture = self._open()
        fps = capture.get(cv2.CAP_PROP_FPS) or self.frame_rate_hz
        try:
            index = 0
            while True:
                ok, bgr = capture.read()
                if not ok:
                    break
                yield self._frame(index, index / fps, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
                index += 1
        finally:
            capture.release()
