"""Smaller variants of an exported depth model: int8 (static quantisation) and fp16.

int8: onnxruntime's static quantisation in QDQ format (onnxruntime fuses it into integer
convolutions): the model is pre-processed (shape inference, graph optimisation), then
activation ranges are calibrated on real or synthetic frames fed through a
:class:`onnxruntime.quantization.CalibrationDataReader`. Activations are unsigned 8 bit; weights,
per output channel, are unsigned 8 bit too by default (scheme ``u8u8``, see :data:`INT8_SCHEMES`):
onnxruntime's x86 kernels for uint8 x int8 (``u8s8``) sum pairs of products into 16 bits on CPUs
without VNNI (``vpmaddubsw``), which saturates (255 x 127 x 2 > 32767) and, on the test suite's
network, halved the depth's variation; uint8 x uint8 has no such step, so its integer arithmetic
is exact and the same on CPUs with and without VNNI. The output head (the last convolution and
the element-wise ``10 sigmoid + 0.01`` after it) stays in float: 8 bits over the whole inverse
depth range (0.01-10) would leave far pixels a few steps.

fp16: every weight and activation in float16 with float32 input and output (``keep_io_types``),
converted by onnxruntime's bundled copy of onnxconverter-common's ``float16`` tool (so no extra
dependency).

Both keep the contract's names and metadata (``ddvo.precision`` says which variant it is).
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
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


@dataclass(frozen=True)
class Int8Scheme:
    """How the int8 variant stores its convolution weights (activations are always uint8).

    Attributes:
        weight_type: onnxruntime's type for the weights.
        reduce_range: weights in 7 bits instead of 8.
        note: what it costs and where it is right (recorded in the model's metadata).
    """

    weight_type: QuantType
    reduce_range: bool
    note: str

    @property
    def weights(self) -> str:
        return "uint8" if self.weight_type == QuantType.QUInt8 else "int8"


#: Weight schemes, compared by ``tools/bench_depth_inference.py --onnx MODEL``; the default is right on every x86 CPU.
INT8_SCHEMES = {
    "u8u8": Int8Scheme(QuantType.QUInt8, False,
                       "uint8 x uint8: no 16-bit pair sums in onnxruntime's x86 kernels, so the integer "
                       "arithmetic is exact and the same with and without VNNI"),
    "u8s8-reduce-range": Int8Scheme(QuantType.QInt8, True,
                                    "uint8 x 7-bit int8: pair sums fit 16 bits, so no saturation without VNNI; "
                                    "one bit of weight precision lost on every CPU"),
    "u8s8": Int8Scheme(QuantType.QInt8, False,
                       "uint8 x int8: pair sums saturate 16 bits on x86 CPUs without VNNI (AVX2 only); "
                       "right only where VNNI (or ARM) computes it"),
}
DEFAULT_INT8_SCHEME = "u8u8"
#: Element-wise operators between the output head's convolution and the graph output (``10 sigmoid + 0.01``).
HEAD_OPS = frozenset({"Add", "Mul", "Sigmoid"})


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


def output_head_nodes(model: onnx.ModelProto, path: str | os.PathLike) -> list[str]:
    """Names of the nodes from the graph's output back through :data:`HEAD_OPS` to the convolution before them.

    These stay in float in the int8 variant. Each step follows the one input computed by the graph
    (the other is a constant). Empty, with a warning, when the output is not made that way.
    """
    producer = {out: node for node in model.graph.node for out in node.output}
    chain: list[onnx.NodeProto] = []
    node = producer.get(model.graph.output[0].name)
    while node is not None and node.op_type in HEAD_OPS:
        chain.append(node)
        computed = [i for i in node.input if i in producer and producer[i].op_type != "Constant"]
        node = producer[computed[0]] if len(computed) == 1 else None
    if node is None or node.op_type != "Conv":
        log.warning("%s: the output is not a convolution followed by %s; all of it is quantised",
                    path, "/".join(sorted(HEAD_OPS)))
        return []
    chain.append(node)
    unnamed = [n.op_type for n in chain if not n.name]
    if unnamed:
        raise ModelError(f"{path}: output head nodes without names ({', '.join(unnamed)}); "
                         "the quantiser can keep only named nodes in float")
    return [n.name for n in chain]


def quantize_int8(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    calibration: np.ndarray,
    *,
    method: str = "percentile",
    scheme: str = DEFAULT_INT8_SCHEME,
    float_head: bool = True,
    calibration_source: str = "",
    progress: bool = True,
) -> Path:
    """Write the int8 variant of the fp32 model ``src`` to ``dst``.

    Args:
        calibration: (N, 3, H, W) float32 frames normalised like the model's input.
        method: activation range calibration: ``percentile`` (99.999 %, robust to rare extremes),
            ``minmax`` or ``entropy``.
        scheme: weight storage, a key of :data:`INT8_SCHEMES` (default ``u8u8``: right on CPUs
            with and without VNNI).
        float_head: keep the output head (:func:`output_head_nodes`) in float.
        calibration_source: recorded in the metadata (``ddvo.int8_calibration``).
        progress: show a progress bar over the calibration frames.

    The metadata records the scheme, its note and the nodes kept in float (``ddvo.int8_scheme``).
    """
    src, dst = Path(src), Path(dst)
    if method not in CALIBRATION_METHODS:
        raise ModelError(f"{src}: unknown calibration method {method!r}; use one of {sorted(CALIBRATION_METHODS)}")
    if scheme not in INT8_SCHEMES:
        raise ModelError(f"{src}: unknown int8 scheme {scheme!r}; use one of {sorted(INT8_SCHEMES)}")
    chosen = INT8_SCHEMES[scheme]
    source = onnx.load(str(src))
    with tempfile.TemporaryDirectory(prefix="vo-quant-") as tmp:
        prepared, quantized = Path(tmp) / "prepared.onnx", Path(tmp) / "int8.onnx"
        # Symbolic shape inference cannot prove the crops' sizes of dynamic H, W; ONNX's own suffices.
        with _quiet_root_logger():
            quant_pre_process(str(src), str(prepared), skip_symbolic_shape=True)
            float_nodes = output_head_nodes(onnx.load(str(prepared)), src) if float_head else []
            quantize_static(
                str(prepared), str(quantized), FrameCalibrationReader(calibration, progress=progress),
                quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=chosen.reduce_range,
                activation_type=QuantType.QUInt8, weight_type=chosen.weight_type,
                calibrate_method=CALIBRATION_METHODS[method], nodes_to_exclude=float_nodes,
            )
        model = onnx.load(str(quantized))
    props = {"ddvo.precision": "int8",
             "ddvo.int8_calibration": json.dumps({"frames": int(len(calibration)), "method": method,
                                                  "source": calibration_source}),
             "ddvo.int8_scheme": json.dumps({"name": scheme, "activations": "uint8", "weights": chosen.weights,
                                             "weight_bits": 7 if chosen.reduce_range else 8, "per_channel": True,
                                             "float_nodes": float_nodes, "note": chosen.note})}
    log.info("int8 variant (%s) of %s calibrated on %d frames (%s), %d head nodes in float",
             scheme, src, len(calibration), method, len(float_nodes))
    return _finish(model, source, dst, props)


def convert_fp16(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Write the fp16 variant of the fp32 model ``src`` to ``dst`` (float32 input and output kept)."""
    src, dst = Path(src), Path(dst)
    source = onnx.load(str(src))
    model = convert_float_to_float16(onnx.load(str(src)), keep_io_types=True)
    OnnxModel(model).topological_sort()  # the converter appends the input casts after their users
    return _finish(model, source, dst, {"ddvo.precision": "fp16"})
