"""Depth sources behind one interface: ``model`` (ONNX network), ``gt`` (oracle), ``stereo`` (SGBM)."""

from __future__ import annotations

from pathlib import Path

from vo.depth.base import DepthMap, DepthSource
from vo.depth.gt import GtDepthSource
from vo.depth.onnx_model import OnnxDepthSource
from vo.depth.stereo import StereoConfig, StereoDepthSource
from vo.errors import ConfigError, ModelError

#: The shipped default network (installed with the package once a trained model exists).
DEFAULT_MODEL_PATH = Path(__file__).resolve().parents[1] / "models" / "depth.onnx"

DEPTH_CHOICES = ("model", "gt", "stereo")


def depth_requirements(spec: str) -> tuple[bool, bool]:
    """``(needs_gt_depth, needs_stereo)`` of the source ``spec`` names, without loading it (so a
    frame source can be checked before a model is loaded)."""
    if spec == "gt":
        return GtDepthSource.needs_gt_depth, GtDepthSource.needs_stereo
    if spec == "stereo":
        return StereoDepthSource.needs_gt_depth, StereoDepthSource.needs_stereo
    return OnnxDepthSource.needs_gt_depth, OnnxDepthSource.needs_stereo


def make_depth_source(
    spec: str,
    *,
    threads: int = 0,
    stereo: StereoConfig | None = None,
    default_model: Path | None = None,
    mirror_confidence: bool = False,
) -> DepthSource:
    """The depth source named by ``spec``: ``model``, ``gt``, ``stereo`` or a path to an ``.onnx`` file.

    ``model`` loads ``default_model`` (None: :data:`DEFAULT_MODEL_PATH`, looked up at call time).
    ``mirror_confidence`` makes a network also estimate its error (``OnnxDepthSource``); the
    other sources ignore it.

    Raises:
        ModelError: the model file is missing or unusable (for ``model``: the default one is not installed).
        ConfigError: ``spec`` is none of the above.
    """
    if spec == "gt":
        return GtDepthSource()
    if spec == "stereo":
        return StereoDepthSource(stereo or StereoConfig())
    if spec == "model":
        default_model = default_model or DEFAULT_MODEL_PATH
        if not default_model.is_file():
            raise ModelError(
                f"{default_model}: the default depth model is not installed; "
                "use --depth stereo, --depth gt or --depth PATH.onnx"
            )
        return OnnxDepthSource(default_model, threads=threads, mirror_confidence=mirror_confidence)
    if spec.lower().endswith(".onnx"):
        return OnnxDepthSource(spec, threads=threads, mirror_confidence=mirror_confidence)
    raise ConfigError(f"unknown depth source {spec!r}: use model, gt, stereo or a path to an .onnx file")


__all__ = [
    "DEFAULT_MODEL_PATH",
    "DEPTH_CHOICES",
    "DepthMap",
    "DepthSource",
    "GtDepthSource",
    "OnnxDepthSource",
    "StereoConfig",
    "StereoDepthSource",
    "depth_requirements",
    "make_depth_source",
]
