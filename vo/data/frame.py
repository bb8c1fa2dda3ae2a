"""The one record every frame source yields."""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from vo.geometry import resize_intrinsics


@dataclass(frozen=True)
class Frame:
    """One camera frame and what is known about it.

    Attributes:
        index: frame number in its sequence (the file stem for KITTI).
        timestamp: seconds.
        image: uint8, (H, W) greyscale or (H, W, 3) RGB.
        K: 3x3 intrinsics in pixels for ``image``.
        right_image: the rectified right image of a stereo pair, same shape, or None.
        baseline: stereo baseline in metres (right camera sits at +baseline along x), or None.
        depth: ground-truth z-depth in metres, float32 (H, W), 0 where unknown, or None.
        T_world_cam_gt: ground-truth camera-to-world pose, or None.
    """

    index: int
    timestamp: float
    image: np.ndarray
    K: np.ndarray
    right_image: np.ndarray | None = None
    baseline: float | None = None
    depth: np.ndarray | None = None
    T_world_cam_gt: np.ndarray | None = None

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.image.shape[1], self.image.shape[0]


@dataclass(frozen=True)
class UnreadableFrame:
    """A frame a source could not read (truncated or corrupt file): the pipeline skips it.

    Attributes:
        index, timestamp: as the frame would have had.
        error: one line naming the file and the problem.
        T_world_cam_gt: its ground-truth pose, or None.
    """

    index: int
    timestamp: float
    error: str
    T_world_cam_gt: np.ndarray | None = None


def resize_frame(frame: Frame, size: tuple[int, int]) -> Frame:
    """The frame resized to ``size`` (width, height), with its intrinsics rescaled to match.

    Images use area interpolation when shrinking (linear when growing); depth uses nearest
    neighbour so that no depth is invented across edges.
    """
    if size == frame.size:
        return frame
    shrink = size[0] < frame.size[0]
    interp = cv2.INTER_AREA if shrink else cv2.INTER_LINEAR

    def img(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else cv2.resize(a, size, interpolation=interp)

    depth = None if frame.depth is None else cv2.resize(frame.depth, size, interpolation=cv2.INTER_NEAREST)
    return replace(
        frame,
        image=img(frame.image),
        right_image=img(frame.right_image),
        depth=depth,
        K=resize_intrinsics(frame.K, frame.size, size),
    )
