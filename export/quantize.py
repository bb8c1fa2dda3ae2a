"""Smaller variants of an exported depth model: int8 (static quantisation) and fp16.

int8: onnxruntime's static quantisation in QDQ format (onnxruntime fuses it into integer
convolutions): the model is pre-processed (shape inference, graph optimisation), then
activation ranges are calibrated on real or synthetic frames fed through a
:class:`onnxruntime.quantization.CalibrationDataReader`; weights are signed int8 per output
channel, activations unsigned 8 bit. fp16: every weight and activation in float16 with float32
input and output (``keep_io_types``), converted by onnxruntime's bundled copy of
onnxconverter-common's ``float16`` tool (so no extra dependency).

Both keep the contract's names and metadata (``ddvo.precision`` says which variant it is).
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)
from onnxruntime.quantization.shape_inference import quant_pre_process
from onnxruntime.transformers.float16 import convert_float_to_float16
from onnxruntime.transformers.onnx_model import OnnxModel
from tqdm import tqdm

from export.onnx import save_model, set_metadata, temporary_beside
from vo.depth.onnx_model import INPUT_NAME
from vo.errors import ModelError

log = logging.getLogger(__name__)

CALIBRATION_METHODS = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
                       "entropy": CalibrationMethod.Entropy}


class FrameCalibrationReader(CalibrationDataReader):
    """Feeds normalised frames (N, 3, H, W) float32 one at a time to the calibrator (with a progress bar)."""

    def __init__(self, inputs: np.ndarray, *, progress: bool = True) -> None:
        if inputs.ndim != 4 or inputs.shape[1] != 3 or len(inputs) == 0:
            raise ModelError(f"calibration needs (N, 3, H, W) frames with N > 0, got shape {inputs.shape}")
        self._inputs = np.ascontiguousarray(inputs, dtype=np.float32)
        self._next = 0
        self._bar = tqdm(total=len(inputs), desc="int8 calibration", unit="frame", disable=not progress, leave=False)

    def get_next(self) -> dict[str, np.ndarray] | None:
        if self._next >= len(self._inputs):
            self._bar.close()
            return None
        batch = self._inputs[self._next : self._next + 1]
        self._next += 1
        self._bar.update(1)
        return {INPUT_NAME: batch}

    def rewind(self) -> None:
        self._next = 0
        self._bar.reset()


@contextmanager
def _quiet_root_logger() -> Iterator[None]:
    """onnxruntime's quantiser logs one INFO line per bias through the root logger: hold them back."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        root.setLevel(level)


def _finish(model: onnx.ModelProto, source: onnx.ModelProto, dst: Path, props: dict[str, str]) -> Path:
    """Copy ``source``'s metadata plus ``props`` into ``model``, write it to ``dst`` via a temporary file."""
    set_metadata(model, {p.key: p.value for p in source.metadata_props} | props)
    tmp = temporary_beside(dst)
    try:
        save_model(model, tmp)
        onnx.checker.check_model(str(tmp))
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return dst


def quantize_int8(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    calibration: np.ndarray,
    *,
    method: str = "percentile",
    calibration_source: str = "",
    progress: bool = True,
) -> Path:
    """Write the int8 variant of the fp32 model ``src`` to ``dst``.

    Args:
        calibration: (N, 3, H, W) float32 frames normalised like the model's input.
        method: activation range calibration: ``percentile`` (99.999 %, robust to rare extremes),
            ``minmax`` or ``entropy``.
        calibration_source: recorded in the metadata (``ddvo.int8_calibration``).
        progress: show a progress bar over the calibration frames.
    """
    src, dst = Path(src), Path(dst)
    if method not in CALIBRATION_METHODS:
        raise ModelError(f"unknown calibration method {method!r}; use one of {sorted(CALIBRATION_METHODS)}")
    source = onnx.load(str(src))
    with tempfile.TemporaryDirectory(prefix="vo-quant-") as tmp:
        prepared, quantized = Path(tmp) / "prepared.onnx", Path(tmp) / "int8.onnx"
        # Symbolic shape inference cannot prove the crops' sizes of dynamic H, W; ONNX's own suffices.
        with _quiet_root_logger():
            quant_pre_process(str(src), str(prepared), skip_symbolic_shape=True)
            quantize_static(
                str(prepared), str(quantized), FrameCalibrationReader(calibration, progress=progress),
                quant_format=QuantFormat.QDQ,
                per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                calibrate_method=CALIBRATION_METHODS[method],
            )
        model = onnx.load(str(quantized))
    props = {"ddvo.precision": "int8",
             "ddvo.int8_calibration": json.dumps({"frames": int(len(calibration)), "method": method,
                                                  "source": calibration_source})}
    log.info("int8 variant of %s calibrated on %d frames (%s)", src, len(calibration), method)
    return _finish(model, source, dst, props)


def convert_fp16(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Write the fp16 variant of the fp32 model ``src`` to ``dst`` (float32 input and output kept)."""
    src, dst = Path(src), Path(dst)
    source = onnx.load(str(src))
    model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True)
    OnnxModel(model).topological_sort()  # the converter appends the input casts after their users
    return _finish(model, source, dst, {"ddvo.precision": "fp16"})
