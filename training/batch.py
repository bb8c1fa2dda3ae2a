"""The unit of training data: a batch of image triplets with their intrinsics."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class TripletBatch:
    """A batch of three consecutive frames (I1, I2, I3); I2 is the reference.

    Attributes:
        images: (B, 3, 3, H, W) float32 RGB in [0, 1], frames on dim 1, channels on dim 2: what the
            loss compares (and DDVO aligns).
        K: (B, 3, 3) float32 intrinsics in pixels at (H, W), shared by the three frames.
        net_images: the networks' input when it differs from ``images`` (photometric augmentation,
            :mod:`training.augment`), same shape; None: the networks see ``images``.
    """

    images: Tensor
    K: Tensor
    net_images: Tensor | None = None

    def __post_init__(self) -> None:
        if self.images.ndim != 5 or self.images.shape[1:3] != (3, 3):
            raise ValueError(f"TripletBatch.images must be (B, 3, 3, H, W), got {tuple(self.images.shape)}")
        if self.K.shape != (self.images.shape[0], 3, 3):
            raise ValueError(f"TripletBatch.K must be (B, 3, 3) with B = {self.images.shape[0]}, got {tuple(self.K.shape)}")
        if self.net_images is not None and self.net_images.shape != self.images.shape:
            raise ValueError(f"TripletBatch.net_images must have the shape of images {tuple(self.images.shape)}, "
                             f"got {tuple(self.net_images.shape)}")

    @property
    def batch_size(self) -> int:
        return self.images.shape[0]

    @property
    def image_size(self) -> tuple[int, int]:
        """(H, W)."""
        return self.images.shape[-2], self.images.shape[-1]

    @property
    def network_images(self) -> Tensor:
        """What the Depth-CNN and the Pose-CNN see: ``net_images`` if set, else ``images``."""
        return self.images if self.net_images is None else self.net_images

    def to(self, device: torch.device | str) -> TripletBatch:
        net = None if self.net_images is None else self.net_images.to(device, non_blocking=True)
        return TripletBatch(self.images.to(device, non_blocking=True), self.K.to(device, non_blocking=True), net)
