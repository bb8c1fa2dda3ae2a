"""Ground-truth depth as a depth source: an oracle that separates tracking errors from depth errors."""

from __future__ import annotations

from vo.data.frame import Frame
from vo.depth.base import DepthMap
from vo.errors import DataError


class GtDepthSource:
    """Returns ``Frame.depth`` (metres, 0 = unknown), e.g. KITTI ``depth_N/`` or a synthetic render."""

    name = "gt"
    needs_gt_depth = True
    needs_stereo = False

    def predict(self, frame: Frame) -> DepthMap:
        if frame.depth is None:
            raise DataError(
                f"frame {frame.index} has no ground-truth depth; --depth gt needs a sequence with a depth_N/ folder"
            )
        if frame.depth.shape != frame.image.shape[:2]:
            raise DataError(f"frame {frame.index}: depth shape {frame.depth.shape} differs from the image's")
        return DepthMap.from_depth(frame.depth, metric=True, exact=True)
