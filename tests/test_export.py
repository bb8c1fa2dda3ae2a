"""vo-export: contract metadata, parity with torch, the run-time source, int8 / fp16 variants, bad checkpoints.

The network is an UNTRAINED narrow DepthNet (width 0.125, every layer 4-64 channels) at a small
training size, so the whole file runs in seconds; its depth is meaningless but its arithmetic is
the real network's.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import onnx
import pytest

torch = pytest.importorskip("torch")

from export.cli import main as vo_export  # noqa: E402
from export.frames import FRAME_LIMIT, load_folder_frames  # noqa: E402
from export.onnx import (  # noqa: E402
    PARITY_TOLERANCE,
    check_export,
    export_depth_onnx,
    load_depth_net,
    make_session,
    normalize_images,
)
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
    report = {v["name"]: v for v in json.loads(exported["report"].read_text())["variants"]}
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
    # abs rel cannot be large, whatever int8 does: the report's figure (measured about 0.1 %) is
    # only bounded loosely here; fp16 (11-bit mantissa) changes depth by ~1e-5 (bound 5e-3).
    assert 0.0 < report["int8"]["abs_rel_vs_fp32"] < 0.02
    assert 0.0 < report["fp16"]["abs_rel_vs_fp32"] < 0.005
    assert report["int8"]["size_mb"] < 0.5 * report["fp32"]["size_mb"]


def test_int8_keeps_the_spatial_pattern_of_the_depth(exported: dict[str, Path], kitti_seq: Path) -> None:
    """The meaningful int8 check: does its inverse depth still follow fp32's across pixels?

    Measured: correlation 0.975 over the held-out frames. A calibration on unnormalised frames
    (0..255, about 100x the true input range) makes the first layer's quantisation step wider than
    the input's whole range, and the output becomes constant (correlation undefined / 0).
    """
    held_out = load_folder_frames(kitti_seq, (160, 48), FRAME_LIMIT).split(CALIB_COUNT)[1]
    x = normalize_images(held_out.images, {"ddvo.pixel_mean": "[127, 127, 127]", "ddvo.pixel_std": "[127, 127, 127]"})
    ref = predict_inverse_depth(make_session(exported["model"], threads=1), x)
    int8 = predict_inverse_depth(make_session(exported["folder"] / "model.int8.onnx", threads=1), x)
    assert np.std(int8) > 0.5 * np.std(ref)
    assert np.corrcoef(int8.ravel(), ref.ravel())[0, 1] > 0.9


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
