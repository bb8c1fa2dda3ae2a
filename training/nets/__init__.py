"""The Depth-CNN and the Pose-CNN."""

from training.nets.depth import DepthNet, normalize_input
from training.nets.pose import PoseNet

__all__ = ["DepthNet", "PoseNet", "normalize_input"]
