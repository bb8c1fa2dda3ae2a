"""Export the Depth-CNN of a training checkpoint to ONNX per the project's depth-model contract.

The file has one input ``image`` float32 (B, 3, H, W), RGB normalised as ``(pixel - mean) / std``
(0..255 units; the paper's network uses 127 / 127), and one output ``inv_depth`` float32
(B, 1, H, W): the finest of the network's 4 scales, inverse depth ``10 sigmoid + 0.01`` in
relative units. Batch, height and width are dynamic. It is written by the TorchScript exporter
(``dynamo=False``) into one self-contained file (no external data), opset 17 or newer, with the
``ddvo.*`` metadata that :class:`vo.depth.onnx_model.OnnxDepthSource` reads.

:func:`check_export` verifies a written file: ``onnx.checker``, the contract's names and metadata,
and onnxruntime against torch on random inputs (at the training size with batch 2, and at a
second size) and on real images, all within ``PARITY_TOLERANCE`` (or twice torch's own float32
rounding error where that is larger, :class:`ParityCheck`).
"""

from __future__ import annotations

import copy
import json
import logging
import os
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import Tensor, nn

from training.checkpoint import load_checkpoint
from training.nets.depth import PIXEL_MEAN, PIXEL_STD, DepthNet
from vo.config import git_revision
from vo.depth.onnx_model import INPUT_NAME, OUTPUT_NAME
from vo.errors import ModelError

log = logging.getLogger(__name__)

DEFAULT_OPSET = 17
MIN_OPSET = 17
#: Largest |onnxruntime - torch| of inverse depth (values in [0.01, 10.01]) accepted by the self-check.
PARITY_TOLERANCE = 1e-4
OUTPUT_MEANING = "inverse_depth_relative"
_DYNAMIC_AXES = {INPUT_NAME: {0: "batch", 2: "height", 3: "width"}, OUTPUT_NAME: {0: "batch", 2: "height", 3: "width"}}


@dataclass(frozen=True)
class LoadedDepthNet:
    """A Depth-CNN restored from a checkpoint, with what the metadata needs.

    Attributes:
        net: the network in eval mode.
        width: its channel multiplier.
        input_size: (height, width) in pixels it was trained at.
        config: the training config (plain dict).
        git_revision: the revision that trained it.
        step: the training step of the checkpoint (-1 if not recorded).
    """

    net: DepthNet
    width: float
    input_size: tuple[int, int]
    config: dict[str, Any]
    git_revision: str
    step: int


class FinestInverseDepth(nn.Module):
    """``DepthNet`` reduced to its finest-scale output: (B, 3, H, W) -> (B, 1, H, W)."""

    def __init__(self, net: DepthNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: Tensor) -> Tensor:
        return self.net(image)[0]


def load_depth_net(path: str | os.PathLike, width: float | None = None) -> LoadedDepthNet:
    """The Depth-CNN of the training checkpoint ``path``.

    Args:
        width: channel multiplier; None takes the checkpoint's ``width``.

    Raises:
        ModelError: the file is missing, not a checkpoint, lacks ``depth_net``, ``input_size``,
            ``config`` or ``git_revision``, or its weights do not fit ``DepthNet(width)``.
    """
    path = Path(path)
    ckpt = load_checkpoint(path)
    missing = [key for key in ("input_size", "config", "git_revision") if key not in ckpt]
    if missing:
        raise ModelError(f"{path}: checkpoint lacks {', '.join(missing)} (was it written by vo-train?)")
    if not isinstance(ckpt["depth_net"], dict):
        raise ModelError(f"{path}: depth_net is a {type(ckpt['depth_net']).__name__}, not a state dict")
    if width is None:
        if not isinstance(ckpt.get("width"), (int, float)):
            raise ModelError(f"{path}: checkpoint records no width multiplier; pass --width-mult")
        width = float(ckpt["width"])
    size = ckpt["input_size"]
    if not (isinstance(size, (list, tuple)) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
        raise ModelError(f"{path}: input_size must be [height, width] in pixels, got {size!r}")
    net = DepthNet(width=width)
    try:
        net.load_state_dict(ckpt["depth_net"], strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ModelError(f"{path}: depth_net weights do not fit DepthNet(width={width}): {first}") from None
    return LoadedDepthNet(
        net=net.eval(),
        width=width,
        input_size=(int(size[0]), int(size[1])),
        config=dict(ckpt["config"]),
        git_revision=str(ckpt["git_revision"]),
        step=int(ckpt.get("step", -1)),
    )


#: Prefix of the Depth-CNN's weights among the initialisers of a file written by :func:`build_depth_onnx`.
_ONNX_WEIGHT_PREFIX = "net."


def load_depth_net_from_onnx(path: str | os.PathLike) -> LoadedDepthNet:
    """The Depth-CNN inside an ONNX file written by ``vo-export`` (e.g. the shipped ``vo/models/depth.onnx``).

    The exporter keeps every weight as an initialiser named ``net.<state-dict key>`` (or an Identity
    node of an identical one), so the torch network is rebuilt from them at the ``ddvo.width_multiplier`` of the metadata, then checked
    against onnxruntime on a random input (:class:`ParityCheck`): a file whose graph is not
    this network fails here rather than fine-tuning something else.

    Raises:
        ModelError: missing file or metadata, weights that do not fit ``DepthNet``, or a parity failure.
    """
    from onnx import numpy_helper

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: ONNX model not found")
    try:
        model = onnx.load(str(path))
    except Exception as exc:  # onnx raises DecodeError and others for a damaged file
        raise ModelError(f"{path}: not a readable ONNX file ({exc})") from None
    props = {p.key: p.value for p in model.metadata_props}
    try:
        width = float(props["ddvo.width_multiplier"])
        size = (int(props["ddvo.input_height"]), int(props["ddvo.input_width"]))
        config = json.loads(props.get("ddvo.train_config", "{}"))
    except (KeyError, ValueError) as exc:
        raise ModelError(f"{path}: metadata lacks or garbles ddvo.width_multiplier / input size / train_config ({exc}); "
                         "only files written by vo-export can be fine-tuned") from None
    arrays = {init.name: numpy_helper.to_array(init) for init in model.graph.initializer}
    # The exporter stores identical tensors once (e.g. the zero biases of an untrained network) and
    # gives the other names as Identity nodes of the one it kept.
    for node in model.graph.node:
        if node.op_type == "Identity" and node.input and node.input[0] in arrays:
            arrays.setdefault(node.output[0], arrays[node.input[0]])
    state = {name[len(_ONNX_WEIGHT_PREFIX):]: torch.from_numpy(array.copy())
             for name, array in arrays.items() if name.startswith(_ONNX_WEIGHT_PREFIX)}
    net = DepthNet(width=width)
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ModelError(f"{path}: its weights do not fit DepthNet(width={width}) (not written by vo-export?): {first}") from None
    net.eval()
    x = np.random.default_rng(0).standard_normal((1, 3, *size), dtype=np.float32)
    check = parity(make_session(path), net, x, "rebuilt from ONNX")
    if not check.ok:
        raise ModelError(f"{path}: the Depth-CNN rebuilt from its weights differs from the file: {check.describe()}")
    return LoadedDepthNet(net=net, width=width, input_size=size, config=config,
                          git_revision=props.get("ddvo.git_revision", "unknown"), step=int(props.get("ddvo.train_step", -1)))


def contract_metadata(loaded: LoadedDepthNet) -> dict[str, str]:
    """The ``ddvo.*`` metadata of the contract, plus the width, step and exporting revision."""
    height, width = loaded.input_size
    return {
        "ddvo.input_height": str(height),
        "ddvo.input_width": str(width),
        "ddvo.pixel_mean": json.dumps([PIXEL_MEAN] * 3),
        "ddvo.pixel_std": json.dumps([PIXEL_STD] * 3),
        "ddvo.output": OUTPUT_MEANING,
        "ddvo.train_config": json.dumps(loaded.config, sort_keys=True),
        "ddvo.git_revision": loaded.git_revision,
        "ddvo.width_multiplier": repr(loaded.width),
        "ddvo.train_step": str(loaded.step),
        "ddvo.export_git_revision": git_revision(),
        "ddvo.precision": "fp32",
    }


def set_metadata(model: onnx.ModelProto, props: dict[str, str]) -> None:
    """Replace ``model``'s entries for the keys of ``props`` (others are kept)."""
    kept = [(p.key, p.value) for p in model.metadata_props if p.key not in props]
    del model.metadata_props[:]
    for key, value in [*kept, *props.items()]:
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value


def read_metadata(path: str | os.PathLike) -> dict[str, str]:
    """``metadata_props`` of an ONNX file (weights not loaded)."""
    model = onnx.load(str(path), load_external_data=False)
    return {p.key: p.value for p in model.metadata_props}


def save_model(model: onnx.ModelProto, path: str | os.PathLike) -> Path:
    """Write ``model`` as one self-contained file (weights inside, no external data)."""
    path = Path(path)
    onnx.save_model(model, str(path), save_as_external_data=False)
    return path


def temporary_beside(path: str | os.PathLike) -> Path:
    """A fresh temporary file in ``path``'s folder (for writing, checking, then ``os.replace``).

    Its permissions are those of a newly created file (``0o666`` less the umask), not mkstemp's 0o600.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.onnx", dir=path.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)
    os.close(fd)
    return Path(tmp)


def build_depth_onnx(loaded: LoadedDepthNet, *, opset: int = DEFAULT_OPSET) -> onnx.ModelProto:
    """The finest-scale network of ``loaded`` as an ONNX model with the contract's metadata."""
    if opset < MIN_OPSET:
        raise ModelError(f"opset {opset} is older than the contract's minimum {MIN_OPSET}")
    height, width = loaded.input_size
    dummy = torch.zeros(1, 3, height, width)
    with tempfile.TemporaryDirectory(prefix="vo-export-") as tmp:
        raw = Path(tmp) / "raw.onnx"
        with warnings.catch_warnings():
            # The legacy exporter is deprecated; it is the one that keeps every axis dynamic here.
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.filterwarnings("ignore", message="Constant folding - Only steps=1")
            torch.onnx.export(
                FinestInverseDepth(loaded.net).eval(), (dummy,), str(raw), input_names=[INPUT_NAME],
                output_names=[OUTPUT_NAME], dynamic_axes=_DYNAMIC_AXES, opset_version=opset, dynamo=False,
            )
        model = onnx.load(str(raw))
    model.doc_string = (f"Depth-CNN (Wang et al. 2018), width {loaded.width}, trained at {width}x{height}: "
                        "finest-scale relative inverse depth")
    set_metadata(model, contract_metadata(loaded))
    return model


def export_depth_onnx(
    loaded: LoadedDepthNet,
    path: str | os.PathLike,
    *,
    opset: int = DEFAULT_OPSET,
    real_images: np.ndarray | None = None,
) -> list[ParityCheck]:
    """Export ``loaded`` to ``path`` and check it (:func:`check_export`) before it replaces ``path``.

    A failed check raises :class:`ModelError` and leaves any earlier file at ``path`` untouched.
    Returns the parity checks.
    """
    path = Path(path)
    tmp = temporary_beside(path)
    try:
        save_model(build_depth_onnx(loaded, opset=opset), tmp)
        checks = check_export(tmp, loaded.net, real_images=real_images, label=f"{path} (not written)")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return checks


def make_session(path: str | os.PathLike, threads: int = 0) -> ort.InferenceSession:
    """A CPU onnxruntime session with ``threads`` intra-op threads (0: onnxruntime chooses)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.log_severity_level = 3
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types for unreadable models
        raise ModelError(f"{path}: onnxruntime cannot load the model ({exc})") from None


def normalize_images(images: np.ndarray, props: dict[str, str]) -> np.ndarray:
    """(N, H, W, 3) uint8 RGB -> (N, 3, H, W) float32 ``(pixel - mean) / std`` from the metadata."""
    mean = np.asarray(json.loads(props["ddvo.pixel_mean"]), np.float32).reshape(1, 3, 1, 1)
    std = np.asarray(json.loads(props["ddvo.pixel_std"]), np.float32).reshape(1, 3, 1, 1)
    return (images.transpose(0, 3, 1, 2).astype(np.float32) - mean) / std


@dataclass(frozen=True)
class ParityCheck:
    """onnxruntime against torch on one input batch.

    ``tolerance`` is :data:`PARITY_TOLERANCE`, or twice torch's own float32 rounding error on the
    batch (``float32_error``: max |torch float32 - torch float64|) where that is larger: a trained
    network can amplify rounding to more than 1e-4 on some inputs (the shipped model: 1.8e-3 on one
    N(0, 1) image at 208x64, where onnxruntime was 7.6e-4 from float64), and the check must not fail
    a correct export for that. A wrong graph or wrong weights differ by orders of magnitude more.
    """

    name: str
    shape: tuple[int, int, int, int]
    max_abs_diff: float
    float32_error: float = 0.0

    @property
    def tolerance(self) -> float:
        return max(PARITY_TOLERANCE, 2.0 * self.float32_error)

    @property
    def ok(self) -> bool:
        return self.max_abs_diff < self.tolerance

    def describe(self) -> str:
        b, c, h, w = self.shape
        verdict = "ok" if self.ok else "FAILED"
        why = f", twice torch's float32 error {self.float32_error:.1e}" if self.tolerance > PARITY_TOLERANCE else ""
        return (f"{self.name:<24} batch {b} at {w}x{h}: max |onnxruntime - torch| = {self.max_abs_diff:.2e} "
                f"(< {self.tolerance:.0e}{why}) {verdict}")


def parity(session: ort.InferenceSession, net: nn.Module, x: np.ndarray, name: str) -> ParityCheck:
    """Max abs difference of the ONNX output and ``net(x)[0]`` (finest scale) on ``x`` (B, 3, H, W),
    and torch's own float32 error on ``x`` (against a float64 copy of ``net``)."""
    (out,) = session.run([OUTPUT_NAME], {INPUT_NAME: x})
    with torch.inference_mode():
        ref = net(torch.from_numpy(x))[0].numpy()
        ref64 = copy.deepcopy(net).double()(torch.from_numpy(x).double())[0].numpy()
    if out.shape != ref.shape:
        raise ModelError(f"{name}: ONNX output shape {out.shape} differs from torch's {ref.shape}")
    return ParityCheck(name, tuple(x.shape), float(np.abs(out - ref).max()),  # type: ignore[arg-type]
                       float(np.abs(ref.astype(np.float64) - ref64).max()))


def second_size(input_size: tuple[int, int]) -> tuple[int, int]:
    """(height, width) about 3/4 of the training size, odd so every block rounds up (ceil(n / 2))."""
    return (input_size[0] * 3 // 4) | 1, (input_size[1] * 3 // 4) | 1


def check_export(
    path: str | os.PathLike,
    net: nn.Module,
    *,
    real_images: np.ndarray | None = None,
    seed: int = 0,
    label: str | None = None,
) -> list[ParityCheck]:
    """Check the exported file against ``net``; raise if anything is off.

    Runs ``onnx.checker.check_model``, checks the contract's input/output names and metadata, then
    compares onnxruntime with torch on: random inputs at the training size (batch 2), random inputs
    at :func:`second_size` (batch 1), and ``real_images`` ((N, H, W, 3) uint8 RGB at the training
    size) normalised by the metadata.

    ``label`` names the model in error messages (default: ``path``).

    Raises:
        ModelError: the checker, the names, the metadata or a parity check failed.
    """
    path = Path(path)
    label = label or str(path)
    try:
        onnx.checker.check_model(str(path), full_check=True)
    except (onnx.checker.ValidationError, onnx.shape_inference.InferenceError) as exc:
        raise ModelError(f"{label}: onnx.checker rejects the model: {exc}") from None
    props = read_metadata(path)
    missing = [k for k in ("ddvo.input_height", "ddvo.input_width", "ddvo.pixel_mean", "ddvo.pixel_std",
                           "ddvo.output", "ddvo.train_config", "ddvo.git_revision") if k not in props]
    if missing:
        raise ModelError(f"{label}: metadata lacks {', '.join(missing)}")
    session = make_session(path)
    inputs = [i.name for i in session.get_inputs()]
    outputs = [o.name for o in session.get_outputs()]
    if inputs != [INPUT_NAME] or outputs != [OUTPUT_NAME]:
        raise ModelError(f"{label}: inputs {inputs} / outputs {outputs}, expected [{INPUT_NAME}] / [{OUTPUT_NAME}]")
    height, width = int(props["ddvo.input_height"]), int(props["ddvo.input_width"])
    rng = np.random.default_rng(seed)
    h2, w2 = second_size((height, width))
    batches = [
        ("random, training size", rng.standard_normal((2, 3, height, width), dtype=np.float32)),
        ("random, second size", rng.standard_normal((1, 3, h2, w2), dtype=np.float32)),
    ]
    if real_images is not None and len(real_images):
        batches.append(("real images", normalize_images(real_images, props)))
    checks = [parity(session, net, x, name) for name, x in batches]
    for check in checks:
        log.debug("%s", check.describe())
    failed = [c for c in checks if not c.ok]
    if failed:
        raise ModelError(f"{label}: onnxruntime differs from torch: " + "; ".join(c.describe() for c in failed))
    return checks
