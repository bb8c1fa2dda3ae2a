"""vo-export: contract metadata, parity with torch, the run-time source, int8 / fp16 variants, bad checkpoints.

The network is an UNTRAINED narrow DepthNet (width 0.125, every layer 4-64 channels) at a small
training size, so the whole file runs in seconds; its depth is meaningless but its arithmetic is
the real network's. The int8 checks hold on every CPU kind (AVX2 only, AVX-512, VNNI): the default
scheme's integer arithmetic does not depend on it, so nothing here is skipped by CPU type.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest

torch = pytest.importorskip("torch")

from export.cli import main as vo_export  # noqa: E402
from export.cli_export import INT8_SCHEME_CHOICES  # noqa: E402
from export.frames import FRAME_LIMIT, load_folder_frames  # noqa: E402
from export.onnx import (  # noqa: E402
    PARITY_TOLERANCE,
    check_export,
    export_depth_onnx,
    load_depth_net,
    make_session,
    normalize_images,
)
from export.quantize import DEFAULT_INT8_SCHEME, INT8_SCHEMES, quantize_int8  # noqa: E402
from export.variants import predict_inverse_depth  # noqa: E402
from training.nets.depth import DepthNet, normalize_input  # noqa: E402
from vo.data import Frame  # noqa: E402
from vo.depth import OnnxDepthSource  # noqa: E402
from vo.errors import ModelError  # noqa: E402
from vo.geometry import intrinsics_matrix  # noqa: E402

WIDTH_MULT = 0.125
TRAIN_HW = (48, 160)
CALIB_COUNT = 8
CONFIG = {"model": {"width": WIDTH_MULT, "pose": "posecnn"}, "data": {"height": TRAIN_HW[0], "width": TRAIN_HW[1]}}


def _checkpoint(path: Path, net: DepthNet, **changes: object) -> Path:
    payload = {"depth_net": net.state_dict(), "pose_net": None, "optimizer": {}, "step": 7, "config": CONFIG,
               "git_revision": "0123abc", "width": WIDTH_MULT, "input_size": list(TRAIN_HW)}
    payload.update(changes)
    torch.save({k: v for k, v in payload.items() if v is not None or k == "pose_net"}, path)
    return path


@pytest.fixture(scope="module")
def net() -> DepthNet:
    torch.manual_seed(0)
    return DepthNet(width=WIDTH_MULT).eval()


@pytest.fixture(scope="module")
def kitti_seq() -> Path:
    from conftest import shared_path

    return shared_path("kitti", "sequences", "06")


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory, net: DepthNet, kitti_seq: Path) -> dict[str, Path]:
    """vo-export with --int8 --fp16 on the real KITTI frames (calibration: the first CALIB_COUNT)."""
    folder = tmp_path_factory.mktemp("export")
    ckpt = _checkpoint(folder / "ckpt.pt", net)
    out, report = folder / "model.onnx", folder / "report.json"
    with pytest.raises(SystemExit) as exit_info:
        vo_export([str(ckpt), "--out", str(out), "--int8", "--fp16", "--calib-frames", str(kitti_seq),
                   "--calib-count", str(CALIB_COUNT), "--runs", "2", "--no-progress", "--json", str(report)])
    assert exit_info.value.code == 0
    return {"folder": folder, "ckpt": ckpt, "model": out, "report": report}


def _torch_inv(net: DepthNet, x: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return net(torch.from_numpy(x))[0].numpy()


def _kitti_inputs(kitti_seq: Path) -> tuple[np.ndarray, np.ndarray]:
    """The calibration frames (the first CALIB_COUNT) and the held-out ones, normalised, at the training size."""
    calib, held_out = load_folder_frames(kitti_seq, (160, 48), FRAME_LIMIT).split(CALIB_COUNT)
    props = {"ddvo.pixel_mean": "[127, 127, 127]", "ddvo.pixel_std": "[127, 127, 127]"}
    return normalize_images(calib.images, props), normalize_images(held_out.images, props)


def _int8_against_fp32(fp32: Path, int8: Path, x: np.ndarray) -> dict[str, float]:
    """How int8's inverse depth follows fp32's on ``x``: std ratio, correlation, RMS error over fp32's std."""
    ref = predict_inverse_depth(make_session(fp32, threads=1), x)
    got = predict_inverse_depth(make_session(int8, threads=1), x)
    return {"std_ratio": float(np.std(got) / np.std(ref)), "corr": float(np.corrcoef(got.ravel(), ref.ravel())[0, 1]),
            "rms_over_std": float(np.sqrt(np.mean((got - ref) ** 2)) / np.std(ref))}


def _assert_int8_follows_fp32(stats: dict[str, float]) -> None:
    """Tolerances that a right int8 meets on any CPU and the known broken ones fail.

    Measured on the untrained net (CPU with AVX2, without VNNI), u8u8 and u8s8-reduce-range with
    the float head: std ratio 0.99-1.00, correlation 0.999, RMS error 0.04-0.06 of fp32's std.
    Broken: u8s8 without VNNI (16-bit saturation) std ratio 0.87, RMS error 0.34 std, and with the
    head quantised as well (the former default) std ratio 0.47, correlation 0.88, RMS error 1.66 std
    (a shifted, flattened map); u8u8 with the head quantised: correlation 0.975, RMS error 0.23 std
    (8-bit steps of the output); calibrated on unnormalised frames: a constant output.
    """
    assert 0.85 < stats["std_ratio"] < 1.15, stats
    assert stats["corr"] > 0.99, stats
    assert stats["rms_over_std"] < 0.15, stats


def test_model_follows_the_contract(exported: dict[str, Path]) -> None:
    model = onnx.load(str(exported["model"]))
    props = {p.key: p.value for p in model.metadata_props}
    assert props["ddvo.input_height"] == "48" and props["ddvo.input_width"] == "160"
    assert json.loads(props["ddvo.pixel_mean"]) == [127.0] * 3 and json.loads(props["ddvo.pixel_std"]) == [127.0] * 3
    assert props["ddvo.output"] == "inverse_depth_relative"
    assert json.loads(props["ddvo.train_config"]) == CONFIG
    assert props["ddvo.git_revision"] == "0123abc"
    assert max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) >= 17
    (inp,), (out,) = model.graph.input, model.graph.output
    assert (inp.name, out.name) == ("image", "inv_depth")
    for value in (inp, out):
        dims = value.type.tensor_type.shape.dim
        assert len(dims) == 4 and all(dims[i].dim_param for i in (0, 2, 3))  # batch, height, width dynamic
    # One self-contained file: no external data, and nothing but the models and the report beside it.
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    assert sorted(p.name for p in exported["folder"].iterdir()) == [
        "ckpt.pt", "model.fp16.onnx", "model.int8.onnx", "model.onnx", "report.json"]


def test_report_has_the_parity_checks(exported: dict[str, Path]) -> None:
    report = json.loads(exported["report"].read_text())
    names = [c["name"] for c in report["parity"]]
    assert names == ["random, training size", "random, second size", "real images"]
    shapes = [tuple(c["shape"]) for c in report["parity"]]
    assert shapes[0] == (2, 3, 48, 160) and shapes[1][2:] != (48, 160) and shapes[2][0] > 1
    assert all(c["max_abs_diff"] < PARITY_TOLERANCE for c in report["parity"])


@pytest.mark.parametrize("hw", [TRAIN_HW, (75, 203)])
def test_onnxruntime_matches_torch_at_two_sizes_batch_2(exported: dict[str, Path], net: DepthNet,
                                                         rng: np.random.Generator, hw: tuple[int, int]) -> None:
    x = rng.standard_normal((2, 3, *hw), dtype=np.float32)
    (onnx_inv,) = make_session(exported["model"], threads=1).run(["inv_depth"], {"image": x})
    ref = _torch_inv(net, x)
    assert onnx_inv.shape == ref.shape == (2, 1, *hw)
    assert np.abs(onnx_inv - ref).max() < PARITY_TOLERANCE
    assert np.ptp(ref) > 1e-3  # the outputs differ across pixels, so the comparison is not trivial


def test_runtime_source_gives_torch_depth(exported: dict[str, Path], net: DepthNet, kitti_seq: Path) -> None:
    source = OnnxDepthSource(exported["model"], threads=1)
    assert source.input_size == (160, 48)
    K = intrinsics_matrix(100.0, 100.0, 80.0, 24.0)
    # At the training size: no resize, so the depth is exactly 1 / torch's inverse depth.
    rgb = load_folder_frames(kitti_seq, (160, 48), 1).images[0]
    depth = source.predict(Frame(0, 0.0, rgb[..., 0], K)).depth
    x01 = torch.from_numpy(rgb.transpose(2, 0, 1)[None].astype(np.float32) / 255.0)
    with torch.inference_mode():
        ref = 1.0 / net(normalize_input(x01))[0][0, 0].numpy()
    np.testing.assert_allclose(depth, ref, rtol=1e-4)
    # At another size: the source resizes in and out; torch on the same resized image, resized back.
    big = cv2.resize(rgb, (320, 96), interpolation=cv2.INTER_LINEAR)
    depth_big = source.predict(Frame(0, 0.0, big, K)).depth
    small = cv2.resize(big, (160, 48), interpolation=cv2.INTER_AREA)
    x = normalize_images(small[None], {"ddvo.pixel_mean": "[127, 127, 127]", "ddvo.pixel_std": "[127, 127, 127]"})
    ref_big = 1.0 / cv2.resize(_torch_inv(net, x)[0, 0], (320, 96), interpolation=cv2.INTER_LINEAR)
    assert depth_big.shape == (96, 320)
    np.testing.assert_allclose(depth_big, ref_big, rtol=1e-4)


def test_int8_and_fp16_variants_are_written_and_reported(exported: dict[str, Path]) -> None:
    full = json.loads(exported["report"].read_text())
    assert {"model", "cores", "avx2", "avx512f", "vnni", "fma"} <= set(full["cpu"])  # figures depend on the CPU
    report = {v["name"]: v for v in full["variants"]}
    assert set(report) == {"fp32", "fp16", "int8"}
    assert report["fp32"]["abs_rel_vs_fp32"] == 0.0
    assert all(v["frames"] == min(51, FRAME_LIMIT) - CALIB_COUNT for v in report.values())  # disjoint from calibration
    int8 = onnx.load(str(exported["folder"] / "model.int8.onnx"))
    ops = {n.op_type for n in int8.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops
    assert {p.key: p.value for p in int8.metadata_props}["ddvo.precision"] == "int8"
    fp16 = onnx.load(str(exported["folder"] / "model.fp16.onnx"))
    conv_weights = {n.input[1] for n in fp16.graph.node if n.op_type == "Conv"}
    assert {t.data_type for t in fp16.graph.initializer if t.name in conv_weights} == {onnx.TensorProto.FLOAT16}
    # An untrained net's depth varies little (pixel std about 0.5 % of its mean), so a median-scaled
    # abs rel is small whatever int8 does: measured 0.017 % (u8u8, float head); u8s8 saturating on
    # a CPU without VNNI gave 0.07-0.24 %, u8u8 with the head quantised 0.11 %. fp16 (11-bit
    # mantissa) changes depth by ~1e-5 (bound 5e-3).
    assert 0.0 < report["int8"]["abs_rel_vs_fp32"] < 0.0006
    assert 0.0 < report["fp16"]["abs_rel_vs_fp32"] < 0.005
    assert report["int8"]["size_mb"] < 0.5 * report["fp32"]["size_mb"]


def test_int8_keeps_the_spatial_pattern_of_the_depth(exported: dict[str, Path], kitti_seq: Path) -> None:
    """The meaningful int8 check: does vo-export's int8 inverse depth still follow fp32's across pixels?

    On held-out real frames; see :func:`_assert_int8_follows_fp32` for what broken variants give.
    """
    x = _kitti_inputs(kitti_seq)[1]
    _assert_int8_follows_fp32(_int8_against_fp32(exported["model"], exported["folder"] / "model.int8.onnx", x))


@pytest.mark.parametrize("scheme", ["u8u8", "u8s8-reduce-range"])
def test_saturation_free_int8_schemes_follow_fp32(tmp_path: Path, exported: dict[str, Path], kitti_seq: Path,
                                                  scheme: str) -> None:
    """Both schemes without 16-bit saturation on x86 (with or without VNNI) meet the same tolerances."""
    calibration, x = _kitti_inputs(kitti_seq)
    int8 = quantize_int8(exported["model"], tmp_path / f"{scheme}.onnx", calibration, scheme=scheme, progress=False)
    _assert_int8_follows_fp32(_int8_against_fp32(exported["model"], int8, x))


def test_int8_runs_integer_convolutions_in_the_recorded_scheme(tmp_path: Path, exported: dict[str, Path]) -> None:
    """The default scheme is recorded; onnxruntime runs every convolution but the head's in integers.

    Without the fusion into QLinearConv, the int8 file would compute in float from dequantised
    weights and its accuracy tests would say nothing about integer arithmetic.
    """
    path = exported["folder"] / "model.int8.onnx"
    model = onnx.load(str(path))
    scheme = json.loads({p.key: p.value for p in model.metadata_props}["ddvo.int8_scheme"])
    assert scheme["name"] == DEFAULT_INT8_SCHEME == "u8u8"
    assert (scheme["activations"], scheme["weights"], scheme["weight_bits"]) == ("uint8", "uint8", 8)
    assert scheme["note"] == INT8_SCHEMES["u8u8"].note
    float_ops = {n.name: n.op_type for n in model.graph.node if n.name in scheme["float_nodes"]}
    assert sorted(float_ops.values()) == ["Add", "Conv", "Mul", "Sigmoid"]
    stored = {t.name: t.data_type for t in model.graph.initializer}
    dequantized = {n.output[0]: n.input[0] for n in model.graph.node if n.op_type == "DequantizeLinear"}
    conv_weights = [stored.get(dequantized.get(n.input[1], n.input[1])) for n in model.graph.node if n.op_type == "Conv"]
    assert conv_weights.count(onnx.TensorProto.UINT8) == len(conv_weights) - 1  # all but the float head
    assert conv_weights.count(onnx.TensorProto.FLOAT) == 1
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    optimized = [n.op_type for n in onnx.load(options.optimized_model_filepath).graph.node]
    assert optimized.count("QLinearConv") == len(conv_weights) - 1


def test_int8_integer_kernels_compute_what_the_quantised_graph_means(exported: dict[str, Path], kitti_seq: Path) -> None:
    """onnxruntime's fused integer convolutions against the same QDQ graph run unfused, in float.

    Unfused, every DequantizeLinear -> Conv runs in float32: the quantised model as defined, which
    exact integer arithmetic reproduces up to rounding, whatever the CPU. Measured: RMS difference
    0.011 of fp32's std (u8u8); u8s8's kernels on a CPU without VNNI: 0.35 (16-bit saturation).
    """
    x = _kitti_inputs(kitti_seq)[1]
    path = exported["folder"] / "model.int8.onnx"
    runs = {}
    for level in (ort.GraphOptimizationLevel.ORT_ENABLE_ALL, ort.GraphOptimizationLevel.ORT_DISABLE_ALL):
        options = ort.SessionOptions()
        options.graph_optimization_level = level
        options.intra_op_num_threads = 1
        runs[level] = predict_inverse_depth(ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"]), x)
    fused, unfused = runs.values()
    ref = predict_inverse_depth(make_session(exported["model"], threads=1), x)
    assert np.sqrt(np.mean((fused - unfused) ** 2)) < 0.03 * np.std(ref)


def test_int8_schemes_are_the_cli_choices_and_unknown_ones_fail(tmp_path: Path, exported: dict[str, Path]) -> None:
    assert INT8_SCHEME_CHOICES == tuple(INT8_SCHEMES) and INT8_SCHEME_CHOICES[0] == DEFAULT_INT8_SCHEME
    calibration = np.zeros((1, 3, *TRAIN_HW), np.float32)
    with pytest.raises(ModelError, match=f"{exported['model']}: unknown int8 scheme 'u4u4'"):
        quantize_int8(exported["model"], tmp_path / "m.onnx", calibration, scheme="u4u4", progress=False)
    assert not (tmp_path / "m.onnx").exists()


def test_self_check_fails_against_other_weights(exported: dict[str, Path]) -> None:
    torch.manual_seed(1)
    with pytest.raises(ModelError, match="differs from torch"):
        check_export(exported["model"], DepthNet(width=WIDTH_MULT).eval())


def test_a_failed_check_keeps_the_earlier_file(tmp_path: Path, exported: dict[str, Path],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "model.onnx"
    out.write_bytes(b"earlier model")

    def failing_check(*args: object, **kwargs: object) -> None:
        raise ModelError("check failed")

    monkeypatch.setattr("export.onnx.check_export", failing_check)
    with pytest.raises(ModelError, match="check failed"):
        export_depth_onnx(load_depth_net(exported["ckpt"]), out)
    assert out.read_bytes() == b"earlier model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


def test_bad_checkpoints_are_model_errors_naming_the_file(tmp_path: Path, net: DepthNet) -> None:
    missing = tmp_path / "missing.pt"
    with pytest.raises(ModelError, match=f"{missing}.*not found"):
        load_depth_net(missing)
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    with pytest.raises(ModelError, match=f"{text}.*not a readable checkpoint"):
        load_depth_net(text)
    no_weights = tmp_path / "no_weights.pt"
    torch.save({"pose_net": None, "step": 1}, no_weights)
    with pytest.raises(ModelError, match=f"{no_weights}.*no depth_net"):
        load_depth_net(no_weights)
    no_size = _checkpoint(tmp_path / "no_size.pt", net, input_size=None)
    with pytest.raises(ModelError, match=f"{no_size}.*lacks input_size"):
        load_depth_net(no_size)
    ckpt = _checkpoint(tmp_path / "ok.pt", net)
    with pytest.raises(ModelError, match=f"{ckpt}.*do not fit DepthNet\\(width=0.25\\)"):
        load_depth_net(ckpt, width=0.25)


def test_cli_reports_a_bad_checkpoint_without_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 10)
    with pytest.raises(SystemExit) as exit_info:
        vo_export([str(bad), "--out", str(tmp_path / "m.onnx")])
    assert exit_info.value.code == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: {bad}: not a readable checkpoint") and "Traceback" not in err
    assert not (tmp_path / "m.onnx").exists()
