"""Pose-CNN (paper section 5): three stacked frames in, two relative poses out as twists.

Eight stride-2 convolutions (16, 32, 64, 128, 256, 256, 256 channels, kernels 7, 5, then 3; ReLU
after the first seven), the last one giving 12 values per location, a spatial mean and a 0.01
output scaling (as in Zhou et al. and the official code). The 12 values are two twists
``(omega, v)`` of ``T_src_ref`` for src = I1 and I3, reference I2: rotation in exponential
coordinates (the paper's change from Zhou et al.'s Euler angles).
"""

from __future__ import annotations

from torch import Tensor, nn

from training.nets.depth import scaled_channels

POSE_CHANNELS = (16, 32, 64, 128, 256, 256, 256)
POSE_KERNELS = (7, 5, 3, 3, 3, 3, 3, 3)
OUTPUT_SCALE = 0.01
NUM_SOURCES = 2


class PoseNet(nn.Module):
    """``forward(x)``: ``x`` (B, 9, H, W) = normalised (I1, I2, I3) stacked on channels; returns
    (B, 2, 6) twists ``(omega, v)`` of ``T_src_ref`` for src in (I1, I3).

    Args:
        width: channel multiplier of the seven hidden layers (1.0 = the paper's network).
        min_channels: lower bound on the channels of a scaled layer.
    """

    def __init__(self, width: float = 1.0, min_channels: int = 4) -> None:
        super().__init__()
        channels = [scaled_channels(c, width, min_channels) for c in POSE_CHANNELS] + [6 * NUM_SOURCES]
        layers: list[nn.Module] = []
        in_ch = 3 * (NUM_SOURCES + 1)
        for i, (out_ch, kernel) in enumerate(zip(channels, POSE_KERNELS, strict=True)):
            layers.append(nn.Conv2d(in_ch, out_ch, kernel, stride=2, padding=kernel // 2))
            if i < len(channels) - 1:
                layers.append(nn.ReLU(inplace=True))
            in_ch = out_ch
        self.layers = nn.Sequential(*layers)

    def forward(self, x: Tensor) -> Tensor:
        out = self.layers(x).mean(dim=(2, 3))
        return out.reshape(x.shape[0], NUM_SOURCES, 6) * OUTPUT_SCALE
