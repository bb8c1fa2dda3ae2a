"""The one small interface every depth source implements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from vo.data.frame import Frame


@dataclass(frozen=True)
class DepthMap:
    """A depth map for one frame.

    Attributes:
        depth: float32 (H, W) z-depth, metres when ``metric`` else relative units; 0 where invalid.
        valid: bool (H, W), True where ``depth`` is usable.
        metric: whether ``depth`` is in metres (ground truth, stereo) or up to an unknown scale
            (a monocular network).
        exact: the depth is ground truth: DVO takes it as it is, without the weighting for depth
            errors (``tracking.dvo.depth_relative_error``) that a measured or predicted depth gets.
        relative_error: float32 (H, W), the source's own estimate of each pixel's relative depth
            error (a network's disagreement with itself on the mirrored image), or None where the
            source gives none; DVO adds it to its constant ``depth_relative_error``.
    """

    depth: np.ndarray
    valid: np.ndarray
    metric: bool
    exact: bool = False
    relative_error: np.ndarray | None = None

    @classmethod
    def from_depth(cls, depth: np.ndarray, *, metric: bool, valid: np.ndarray | None = None,
                   exact: bool = False, relative_error: np.ndarray | None = None) -> DepthMap:
        """Wrap ``depth``; pixels that are non-finite, not positive, or outside ``valid`` become 0."""
        depth = np.asarray(depth, dtype=np.float32)
        ok = np.isfinite(depth) & (depth > 0)
        if valid is not None:
            ok &= valid
        if relative_error is not None:
            relative_error = np.asarray(relative_error, dtype=np.float32)
            if relative_error.shape != depth.shape:
                raise ValueError(f"relative_error has shape {relative_error.shape}, depth has {depth.shape}")
        return cls(depth=np.where(ok, depth, np.float32(0.0)), valid=ok, metric=metric, exact=exact,
                   relative_error=relative_error)

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return self.depth.shape[1], self.depth.shape[0]

    def resized(self, size: tuple[int, int]) -> DepthMap:
        """The map at ``size`` (width, height), nearest neighbour so no depth is invented across edges."""
        if size == self.size:
            return self
        depth = cv2.resize(self.depth, size, interpolation=cv2.INTER_NEAREST)
        error = (None if self.relative_error is None
                 else cv2.resize(self.relative_error, size, interpolation=cv2.INTER_LINEAR))
        return DepthMap(depth=depth, valid=depth > 0, metric=self.metric, exact=self.exact,
                        relative_error=error)


class DepthSource(Protocol):
    """Anything that gives a depth map for a frame.

    Attributes:
        name: short name for logs and ``run.json`` (``gt``, ``stereo``, a model path).
        needs_gt_depth: the frame source must load ground-truth depth (``Frame.depth``).
        needs_stereo: the frame source must load the right image (``Frame.right_image``).
    """

    name: str
    needs_gt_depth: bool
    needs_stereo: bool

    def predict(self, frame: Frame) -> DepthMap:
        """Depth at the frame's size (``frame.image.shape[:2]``)."""
        ...
