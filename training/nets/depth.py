"""Depth-CNN: the VGG-style encoder-decoder of Godard et al. used by the paper (section 5).

Encoder: 7 blocks (32, 64, 128, 256, 512, 512, 512 channels; kernels 7, 5, 3, 3, 3, 3, 3), each
``conv-ELU-conv(stride 2)-ELU`` with replicate padding and no batch norm. Decoder: 7 stages
``2x nearest upsampling-3x3 conv-ELU``, crop to the skip size, concatenate the encoder skip (and,
at the three finest stages, the upsampled coarser prediction), ``3x3 conv-ELU``; channels 512,
512, 256, 128, 64, 32, 16. Heads: ``3x3 conv-sigmoid``, output ``10 sigmoid + 0.01`` (inverse
depth, paper section 5) at the 4 finest scales. This is Godard et al.'s network (the paper's
[13]; 31.6 M parameters at width 1) with one-channel heads; the official code instead pools
with 2x2 averages and upsamples with 2x2 transposed convolutions (28.1 M parameters).

The graph has no data-dependent Python control flow: sizes are ``ceil(n / 2)`` per block and
every upsampled map is cropped to its skip's shape, so it traces and exports to ONNX with
dynamic height and width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

ENCODER_CHANNELS = (32, 64, 128, 256, 512, 512, 512)
ENCODER_KERNELS = (7, 5, 3, 3, 3, 3, 3)
DECODER_CHANNELS = (512, 512, 256, 128, 64, 32, 16)
NUM_SCALES = 4
INV_DEPTH_SCALE = 10.0
INV_DEPTH_MIN = 0.01
PIXEL_MEAN = 127.0
PIXEL_STD = 127.0


def normalize_input(images01: Tensor) -> Tensor:
    """Network input ``(255 x - 127) / 127`` of images in [0, 1] (any shape)."""
    return (images01 * 255.0 - PIXEL_MEAN) / PIXEL_STD


def scaled_channels(channels: int, width: float, minimum: int = 4) -> int:
    """``channels * width`` rounded, at least ``minimum``."""
    return max(minimum, int(round(channels * width)))


def _conv(in_ch: int, out_ch: int, kernel: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.ReplicationPad2d(kernel // 2), nn.Conv2d(in_ch, out_ch, kernel, stride=stride))


class _EncoderBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int, kernel: int) -> None:
        super().__init__()
        self.conv1 = _conv(in_ch, out_ch, kernel)
        self.conv2 = _conv(out_ch, out_ch, kernel, stride=2)

    def forward(self, x: Tensor) -> Tensor:
        return F.elu(self.conv2(F.elu(self.conv1(x))))


class _UpConv(nn.Module):
    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.conv = _conv(in_ch, out_ch, 3)

    def forward(self, x: Tensor) -> Tensor:
        return F.elu(self.conv(_upsample2(x)))


def _crop_to(x: Tensor, like: Tensor) -> Tensor:
    return x[:, :, : like.shape[2], : like.shape[3]]


def _upsample2(x: Tensor) -> Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="nearest")


class DepthNet(nn.Module):
    """Inverse depth at 4 scales from one image.

    Args:
        width: channel multiplier (1.0 = the paper's network, about 31.6 M parameters);
            every layer keeps at least ``min_channels`` channels.
        min_channels: lower bound on the channels of a scaled layer.

    ``forward(x)``: ``x`` (B, 3, H, W) normalised by :func:`normalize_input`; returns a list of
    4 tensors, finest first, each (B, 1, ceil(H / 2^s), ceil(W / 2^s)): inverse depth
    ``10 sigmoid + 0.01`` in relative units.
    """

    def __init__(self, width: float = 1.0, min_channels: int = 4) -> None:
        super().__init__()
        enc = [scaled_channels(c, width, min_channels) for c in ENCODER_CHANNELS]
        dec = [scaled_channels(c, width, min_channels) for c in DECODER_CHANNELS]
        self.width = width
        self.encoder = nn.ModuleList()
        in_ch = 3
        for out_ch, kernel in zip(enc, ENCODER_KERNELS, strict=True):
            self.encoder.append(_EncoderBlock(in_ch, out_ch, kernel))
            in_ch = out_ch
        self.upconvs = nn.ModuleList()
        self.iconvs = nn.ModuleList()
        self.heads = nn.ModuleList()
        skips = enc[-2::-1]  # skip of decoder stage i is encoder output 5 - i; the last stage has none
        for i, out_ch in enumerate(dec):
            self.upconvs.append(_UpConv(in_ch, out_ch))
            cat_ch = out_ch + (skips[i] if i < len(skips) else 0) + (1 if self._takes_prediction(i) else 0)
            self.iconvs.append(_conv(cat_ch, out_ch, 3))
            if i >= len(dec) - NUM_SCALES:
                self.heads.append(_conv(out_ch, 1, 3))
            in_ch = out_ch
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.zeros_(module.bias)

    @staticmethod
    def _takes_prediction(stage: int) -> bool:
        return stage >= len(DECODER_CHANNELS) - (NUM_SCALES - 1)

    def forward(self, x: Tensor) -> list[Tensor]:
        image = x
        feats = []
        for block in self.encoder:
            x = block(x)
            feats.append(x)
        skips = feats[-2::-1]
        n_stages = len(self.upconvs)
        first_head = n_stages - NUM_SCALES
        sigmoids: list[Tensor] = []
        for i in range(n_stages):
            # Stage i has the size of encoder output 5 - i; the last stage that of the input.
            target = skips[i] if i < len(skips) else image
            parts = [_crop_to(self.upconvs[i](x), target)]
            if i < len(skips):
                parts.append(target)
            if self._takes_prediction(i):
                parts.append(_crop_to(_upsample2(sigmoids[-1]), parts[0]))
            x = F.elu(self.iconvs[i](torch.cat(parts, dim=1)))
            if i >= first_head:
                sigmoids.append(torch.sigmoid(self.heads[i - first_head](x)))
        return [s * INV_DEPTH_SCALE + INV_DEPTH_MIN for s in reversed(sigmoids)]
