"""A monocular depth network exported to ONNX, run with onnxruntime on the CPU.

The model follows the project's export contract: one input ``image`` float32 (B, 3, H, W) RGB
normalised as ``(pixel - mean[c]) / std[c]``, one output ``inv_depth`` float32 (B, 1, H, W) of
inverse depth in relative units, and ``metadata_props`` giving the training size
(``ddvo.input_height``, ``ddvo.input_width``) and normalisation (``ddvo.pixel_mean``,
``ddvo.pixel_std``, JSON lists of 3 numbers in 0..255 units).
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort

from vo.data.frame import Frame
from vo.data.images import to_rgb
from vo.depth.base import DepthMap
from vo.errors import ModelError

log = logging.getLogger(__name__)

INPUT_NAME = "image"
OUTPUT_NAME = "inv_depth"


@dataclass(frozen=True)
class ModelMetadata:
    """What the run time needs from the model's ``metadata_props``."""

    input_width: int
    input_height: int
    pixel_mean: tuple[float, float, float]
    pixel_std: tuple[float, float, float]
    output: str
    extra: dict[str, str]


def _parse_metadata(path: Path, props: dict[str, str]) -> ModelMetadata:
    def need(key: str) -> str:
        if key not in props:
            raise ModelError(f"{path}: model metadata has no {key!r} (was it written by vo-export?)")
        return props[key]

    def triple(key: str) -> tuple[float, float, float]:
        try:
            values = [float(v) for v in json.loads(need(key))]
        except (ValueError, TypeError):
            raise ModelError(f"{path}: metadata {key} must be a JSON list of 3 numbers, got {props[key]!r}") from None
        if len(values) != 3:
            raise ModelError(f"{path}: metadata {key} must hold 3 numbers, got {len(values)}")
        return values[0], values[1], values[2]

    try:
        width, height = int(need("ddvo.input_width")), int(need("ddvo.input_height"))
    except ValueError:
        raise ModelError(f"{path}: metadata ddvo.input_width/height must be whole numbers") from None
    if width <= 0 or height <= 0:
        raise ModelError(f"{path}: metadata input size {width}x{height} must be positive")
    std = triple("ddvo.pixel_std")
    if min(std) <= 0:
        raise ModelError(f"{path}: metadata ddvo.pixel_std must be positive, got {std}")
    output = props.get("ddvo.output", "inverse_depth_relative")
    if output != "inverse_depth_relative":
        raise ModelError(f"{path}: metadata ddvo.output is {output!r}; only 'inverse_depth_relative' is supported")
    return ModelMetadata(width, height, triple("ddvo.pixel_mean"), std, output, dict(props))


class OnnxDepthSource:
    """Relative depth ``1 / inv_depth`` predicted at the model's input size, resized to the frame's.

    Args:
        path: the ``.onnx`` file.
        threads: onnxruntime intra-op threads; 0 lets onnxruntime choose (all cores).
        mirror_confidence: also run the network on the left-right mirrored image (one batch of
            two) and give, as :attr:`DepthMap.relative_error`, how far the two predictions
            disagree: ``|log d - log mirror(d_mirrored)|``, 5x5 median. A network that is sure of a
            scene predicts it the same either way round; where it guesses (a wall filling the
            view, a texture it never saw) the two differ.
    """

    needs_gt_depth = False
    needs_stereo = False

    def __init__(self, path: str | os.PathLike, *, threads: int = 0, mirror_confidence: bool = False) -> None:
        self.path = Path(path)
        self.mirror_confidence = mirror_confidence
        self.name = str(self.path)
        if not self.path.is_file():
            raise ModelError(f"{self.path}: depth model file not found")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        # Subnormal activations take the CPU's slow path; flushing them is ~10 % faster at 416x128.
        options.add_session_config_entry("session.set_denormal_as_zero", "1")
        # Idle intra-op threads would otherwise spin after every frame's prediction, on the cores
        # the tracking and the bundle adjustment need next.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
            raise ModelError(f"{self.path}: onnxruntime cannot load the model ({exc})") from None
        inputs = [i.name for i in self.session.get_inputs()]
        outputs = [o.name for o in self.session.get_outputs()]
        if inputs != [INPUT_NAME] or OUTPUT_NAME not in outputs:
            raise ModelError(
                f"{self.path}: expected one input {INPUT_NAME!r} and an output {OUTPUT_NAME!r}, "
                f"got inputs {inputs} and outputs {outputs}"
            )
        self.metadata = _parse_metadata(self.path, self.session.get_modelmeta().custom_metadata_map)
        self.threads = threads
        self._mean = np.array(self.metadata.pixel_mean, dtype=np.float32).reshape(3, 1, 1)
        self._inv_std = 1.0 / np.array(self.metadata.pixel_std, dtype=np.float32).reshape(3, 1, 1)
        log.info("%s: input %dx%d, %d threads", self.path, self.metadata.input_width, self.metadata.input_height, threads)

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) the network runs at."""
        return self.metadata.input_width, self.metadata.input_height

    def inverse_depth(self, rgb: np.ndarray, *, mirrored: bool = False) -> np.ndarray:
        """Raw network output (H_in, W_in) float32 for an RGB uint8 image already at ``input_size``;
        with ``mirrored`` (2, H_in, W_in): of the image and of its mirror image, mirrored back."""
        chw = (rgb.transpose(2, 0, 1).astype(np.float32) - self._mean) * self._inv_std
        x = np.stack([chw, chw[:, :, ::-1]]) if mirrored else chw[None]
        (inv,) = self.session.run([OUTPUT_NAME], {INPUT_NAME: x})
        if inv.ndim != 4 or inv.shape[:2] != (len(x), 1) or inv.shape[2:] != rgb.shape[:2]:
            raise ModelError(f"{self.path}: output {OUTPUT_NAME} has shape {inv.shape}, expected "
                             f"({len(x)}, 1, {rgb.shape[0]}, {rgb.shape[1]})")
        if mirrored:
            return np.stack([inv[0, 0], inv[1, 0, :, ::-1]])
        return inv[0, 0]

    def predict(self, frame: Frame) -> DepthMap:
        rgb = to_rgb(frame.image)
        size = self.input_size
        if frame.size != size:
            shrink = size[0] < frame.size[0]
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        error = None
        if self.mirror_confidence:
            inv, inv_mirror = self.inverse_depth(rgb, mirrored=True)
            error = _disagreement(inv, inv_mirror)
        else:
            inv = self.inverse_depth(rgb)
        if frame.size != size:
            inv = cv2.resize(inv, frame.size, interpolation=cv2.INTER_LINEAR)
            if error is not None:
                error = cv2.resize(error, frame.size, interpolation=cv2.INTER_LINEAR)
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = np.where(inv > 0, 1.0 / inv, 0.0).astype(np.float32)
        return DepthMap.from_depth(depth, metric=False, relative_error=error)


def _disagreement(inv: np.ndarray, inv_mirror: np.ndarray) -> np.ndarray:
    """``|log inv - log inv_mirror|`` (0 where either is not positive), 5x5 median: one pixel's
    disagreement is noise, a region's is the network not knowing its depth."""
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.abs(np.log(inv) - np.log(inv_mirror)).astype(np.float32)
    u[~np.isfinite(u)] = 0.0
    return cv2.medianBlur(u, 5)
