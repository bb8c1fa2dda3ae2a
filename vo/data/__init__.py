"""Frame sources: KITTI odometry, KITTI raw, videos and image folders, synthetic worlds."""

from vo.data.frame import Frame, resize_frame
from vo.data.kitti import KittiOdometrySequence, KittiRawDrive, parse_kitti_calib

__all__ = ["Frame", "KittiOdometrySequence", "KittiRawDrive", "parse_kitti_calib", "resize_frame"]
