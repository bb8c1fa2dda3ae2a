"""Training data: monocular clips from every source, the prepared-triplet cache, triplet batches."""

from training.data.clips import (
    Clip,
    cityscapes_clips,
    kitti_odometry_clips,
    kitti_raw_clips,
    read_eigen_test_drives,
    synthetic_clips,
)
from training.data.dataset import MixedTripletDataset, TripletDataset, epoch_order, flip_triplet, shard
from training.data.prepare import mean_flow_magnitude, moving_frames, prepare_cache, read_cache

__all__ = [
    "Clip",
    "MixedTripletDataset",
    "TripletDataset",
    "cityscapes_clips",
    "epoch_order",
    "flip_triplet",
    "kitti_odometry_clips",
    "kitti_raw_clips",
    "mean_flow_magnitude",
    "moving_frames",
    "prepare_cache",
    "read_cache",
    "read_eigen_test_drives",
    "shard",
    "synthetic_clips",
]
