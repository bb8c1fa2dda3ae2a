"""Metric depth from a rectified stereo pair with OpenCV's semi-global matcher (SGBM)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vo.data.frame import Frame
from vo.data.images import to_gray
from vo.depth.base import DepthMap
from vo.errors import DataError

#: StereoSGBM returns disparities as fixed point with 4 fractional bits.
_SGBM_DISPARITY_SCALE = 16.0


@dataclass(frozen=True)
class StereoConfig:
    """SGBM settings; sizes are derived from the image width so one config serves every resolution.

    Attributes:
        max_disparity_fraction: disparity search range as a fraction of the image width
            (rounded up to a multiple of 16); 0.1 reaches about 2.7 m at KITTI's 0.54 m baseline.
        block_size: matching window (odd); 0 picks ``max(3, width / 250)`` rounded to odd.
        uniqueness_ratio: percent by which the best match must beat the second best.
        lr_max_diff: largest left-right disparity disagreement in pixels; pixels beyond it are invalid.
        speckle_window: largest blob (pixels) of disparity outliers removed; 0 disables the filter.
        speckle_range: disparity variation (pixels) allowed inside a connected blob.
        min_disparity_px: disparities below this (far points, unreliable depth) are invalid.
    """

    max_disparity_fraction: float = 0.1
    block_size: int = 0
    uniqueness_ratio: int = 10
    lr_max_diff: int = 1
    speckle_window: int = 100
    speckle_range: int = 2
    min_disparity_px: float = 1.0


class StereoDepthSource:
    """Depth ``z = fx * baseline / disparity`` of the left image of a rectified pair.

    Invalid (0) where SGBM finds no disparity, the disparity is under ``min_disparity_px``, or
    the left-right consistency check (``disp12MaxDiff``) fails.
    """

    name = "stereo"
    needs_gt_depth = False
    needs_stereo = True

    def __init__(self, config: StereoConfig = StereoConfig()) -> None:
        self.config = config
        self._matchers: dict[int, cv2.StereoSGBM] = {}

    def _matcher(self, width: int) -> cv2.StereoSGBM:
        if width not in self._matchers:
            c = self.config
            num_disp = max(16, 16 * math.ceil(c.max_disparity_fraction * width / 16))
            block = c.block_size or max(3, round(width / 250))
            block += 1 - block % 2
            self._matchers[width] = cv2.StereoSGBM.create(
                minDisparity=0,
                numDisparities=num_disp,
                blockSize=block,
                P1=8 * block * block,
                P2=32 * block * block,
                disp12MaxDiff=c.lr_max_diff,
                uniquenessRatio=c.uniqueness_ratio,
                speckleWindowSize=c.speckle_window,
                speckleRange=c.speckle_range,
                mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
            )
        return self._matchers[width]

    def predict(self, frame: Frame) -> DepthMap:
        if frame.right_image is None or frame.baseline is None:
            raise DataError(
                f"frame {frame.index} has no right image; --depth stereo needs a stereo pair "
                "(KITTI camera 0 with image_1, or camera 2 with image_3)"
            )
        if frame.baseline <= 0:
            raise DataError(f"frame {frame.index}: stereo baseline {frame.baseline} m must be positive")
        left, right = to_gray(frame.image), to_gray(frame.right_image)
        disparity = self._matcher(left.shape[1]).compute(left, right).astype(np.float32) / _SGBM_DISPARITY_SCALE
        valid = disparity >= self.config.min_disparity_px
        depth = np.zeros_like(disparity)
        depth[valid] = frame.K[0, 0] * frame.baseline / disparity[valid]
        return DepthMap.from_depth(depth, metric=True, valid=valid)
