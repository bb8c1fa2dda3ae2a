"""Synthetic KITTI-format street sequences rendered on the CPU (open3d ray casting).

``ensure_sequence(root, "03")`` renders (or reuses) a sequence readable by
:class:`vo.data.kitti.KittiOdometrySequence`; ``Renderer`` renders single frames of a ``World``.
"""

from vo.data.synth.render import RenderedFrame, Renderer
from vo.data.synth.world import World, build_world, default_trajectory
from vo.data.synth.writer import (
    BASELINE_M,
    SynthParams,
    default_cache_dir,
    ensure_sequence,
    raw_drive_dir,
    sequence_trajectory,
    sequence_world,
    synth_intrinsics,
    write_sequence,
)

__all__ = [
    "BASELINE_M",
    "RenderedFrame",
    "Renderer",
    "SynthParams",
    "World",
    "build_world",
    "default_cache_dir",
    "default_trajectory",
    "ensure_sequence",
    "raw_drive_dir",
    "sequence_trajectory",
    "sequence_world",
    "synth_intrinsics",
    "write_sequence",
]
