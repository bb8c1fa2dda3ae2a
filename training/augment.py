"""Photometric augmentation of what the networks see; the loss keeps the original frames (monodepth2).

Per triplet, one draw of: colour jitter with probability ``jitter_probability`` (brightness,
contrast, saturation and hue factors drawn as torchvision's ``ColorJitter`` draws them, applied in
that order, each followed by a clamp to [0, 1]), then grey conversion with probability
``grey_probability``. All three frames of a triplet get the same transform: contrast blends with
the grey mean of the whole triplet (not of each frame), so every step is one affine colour map per
triplet and the frames stay photometrically consistent with each other.

Grey conversion is ``0.299 R + 0.587 G + 0.114 B`` repeated over three channels: what
``cv2.cvtColor(..., COLOR_RGB2GRAY)`` computes, and what a grey camera (KITTI odometry 0/1) gives
``vo-run`` (``vo.data.images.to_rgb`` repeats the grey image over three channels).

Only the networks' input is augmented (``TripletBatch.net_images``): the appearance loss, the
smoothness weights and DDVO's alignment use the un-augmented ``TripletBatch.images``, so the
network learns to give the same depth whatever the colours, while the loss still compares real
pixels. The draws come from a generator seeded by ``(seed, step, rank)``, so a resumed run
augments exactly like an uninterrupted one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from training.batch import TripletBatch

#: ITU-R BT.601 luma weights, as OpenCV's RGB2GRAY and torchvision's rgb_to_grayscale use them.
GREY_WEIGHTS = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class AugmentConfig:
    """Photometric augmentation of the networks' input (defaults: monodepth2's jitter, plus grey conversion)."""

    enabled: bool = False  # off in the paper's configurations and the shipped model's recipe; the real-data recipe turns it on
    jitter_probability: float = 0.5  # chance per triplet of colour jitter (monodepth2: 0.5)
    brightness: float = 0.2  # brightness factor drawn from [1 - b, 1 + b] (monodepth2: 0.2)
    contrast: float = 0.2  # contrast factor from [1 - c, 1 + c], blending with the triplet's mean grey (monodepth2: 0.2)
    saturation: float = 0.2  # saturation factor from [1 - s, 1 + s], blending with the grey image (monodepth2: 0.2)
    hue: float = 0.1  # hue rotation drawn from [-h, h] of a full turn (monodepth2: 0.1; at most 0.5)
    grey_probability: float = 0.25  # chance per triplet of grey conversion (three equal channels), so grey cameras work

    def __post_init__(self) -> None:
        for name in ("jitter_probability", "grey_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"augment.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("brightness", "contrast", "saturation"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"augment.{name} must be in [0, 1), got {getattr(self, name)}")
        if not 0.0 <= self.hue <= 0.5:
            raise ValueError(f"augment.hue must be in [0, 0.5], got {self.hue}")


def to_grey(images: Tensor) -> Tensor:
    """``(..., 3, H, W)`` RGB -> the same shape with the BT.601 grey value in every channel."""
    w = images.new_tensor(GREY_WEIGHTS).reshape(3, 1, 1)
    return (images * w).sum(-3, keepdim=True).expand_as(images)


def _hue_matrix(turns: float) -> Tensor:
    """3x3 RGB matrix that rotates the hue by ``turns`` of a full turn about the grey axis (YIQ rotation)."""
    to_yiq = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]], dtype=torch.float64)
    c, s = math.cos(2 * math.pi * turns), math.sin(2 * math.pi * turns)
    rotate = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float64)
    return (torch.linalg.inv(to_yiq) @ rotate @ to_yiq).float()


@dataclass(frozen=True)
class TripletAugmentation:
    """One triplet's draw: jitter factors (None: no jitter) and whether to convert to grey."""

    brightness: float | None = None
    contrast: float | None = None
    saturation: float | None = None
    hue: float | None = None
    grey: bool = False

    def apply(self, frames: Tensor) -> Tensor:
        """The transform on the triplet's frames (3, 3, H, W) RGB in [0, 1]; the same for all three."""
        x = frames
        if self.brightness is not None:
            x = (x * self.brightness).clamp(0.0, 1.0)
        if self.contrast is not None:
            mean = to_grey(x)[:, 0].mean()
            x = (self.contrast * x + (1.0 - self.contrast) * mean).clamp(0.0, 1.0)
        if self.saturation is not None:
            x = (self.saturation * x + (1.0 - self.saturation) * to_grey(x)).clamp(0.0, 1.0)
        if self.hue is not None and self.hue != 0.0:
            x = torch.einsum("ij,fjhw->fihw", _hue_matrix(self.hue).to(x), x).clamp(0.0, 1.0)
        if self.grey:
            x = to_grey(x)
        return x


def draw_augmentation(cfg: AugmentConfig, rng: np.random.Generator) -> TripletAugmentation:
    """One triplet's random transform (always the same number of draws, whatever is chosen)."""
    jitter, grey, b, c, s, h = rng.random(6)
    if jitter >= cfg.jitter_probability:
        return TripletAugmentation(grey=bool(grey < cfg.grey_probability))
    return TripletAugmentation(
        brightness=1.0 + cfg.brightness * (2.0 * b - 1.0),
        contrast=1.0 + cfg.contrast * (2.0 * c - 1.0),
        saturation=1.0 + cfg.saturation * (2.0 * s - 1.0),
        hue=cfg.hue * (2.0 * h - 1.0),
        grey=bool(grey < cfg.grey_probability),
    )


def augment_batch(batch: TripletBatch, cfg: AugmentConfig, rng: np.random.Generator) -> TripletBatch:
    """``batch`` with ``net_images`` set to its augmented frames (one draw per triplet); unchanged when disabled."""
    if not cfg.enabled:
        return batch
    frames = [draw_augmentation(cfg, rng).apply(batch.images[b]) for b in range(batch.batch_size)]
    return TripletBatch(batch.images, batch.K, net_images=torch.stack(frames))


def augmentation_rng(seed: int, step: int, rank: int = 0) -> np.random.Generator:
    """The generator of step ``step`` (0-based) on ``rank``: a pure function of the three, for exact resumes."""
    return np.random.default_rng([seed, step, rank, 0xA06])
