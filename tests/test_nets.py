"""Depth-CNN and Pose-CNN (training/nets): sizes, ranges, parameter counts, ONNX export."""

from __future__ import annotations

import warnings

import numpy as np
import onnxruntime as ort
import pytest
import torch

from training.nets import DepthNet, PoseNet, normalize_input
from training.nets.depth import scaled_channels


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_parameter_counts_at_width_one():
    # Godard et al.'s VGG network with one-channel heads (the paper's [13]: "31 million").
    assert _count(DepthNet()) == 31_596_900
    assert _count(PoseNet()) == 1_615_244


def test_width_multiplier_and_minimum():
    assert scaled_channels(512, 0.25) == 128 and scaled_channels(32, 0.05) == 4
    assert _count(DepthNet(width=0.25)) < _count(DepthNet(width=0.5)) < _count(DepthNet())


@pytest.mark.parametrize("size", [(64, 208), (37, 53)])
def test_depth_outputs_four_scales_in_range(size):
    torch.manual_seed(0)
    H, W = size
    net = DepthNet(width=0.125)
    x = normalize_input(torch.rand(2, 3, H, W))
    with torch.no_grad():
        outputs = net(x)
    assert len(outputs) == 4
    h, w = H, W
    for out in outputs:
        assert out.shape == (2, 1, h, w)
        assert float(out.min()) > 0.01 and float(out.max()) < 10.01
        h, w = (h + 1) // 2, (w + 1) // 2
    assert not torch.allclose(outputs[0][0], outputs[0][1])  # depends on the input


def test_depth_net_gradients_reach_every_parameter():
    torch.manual_seed(0)
    net = DepthNet(width=0.125)
    outputs = net(normalize_input(torch.rand(1, 3, 32, 48)))
    sum(o.mean() for o in outputs).backward()
    assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in net.parameters())


def test_normalize_input():
    x = torch.tensor([0.0, 127.0 / 255.0, 1.0])
    torch.testing.assert_close(normalize_input(x), torch.tensor([-1.0, 0.0, 128.0 / 127.0]))


def test_pose_net_outputs_two_small_twists():
    torch.manual_seed(0)
    net = PoseNet(width=0.25)
    with torch.no_grad():
        out = net(torch.randn(3, 9, 64, 208))
    assert out.shape == (3, 2, 6)
    assert float(out.abs().max()) < 0.05  # the 0.01 output scaling
    assert not torch.allclose(out[0], out[1])


def test_onnx_export_roundtrip_with_dynamic_size(tmp_path):
    torch.manual_seed(0)
    net = DepthNet(width=0.0625).eval()
    path = tmp_path / "depth.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            net, (torch.zeros(1, 3, 64, 208),), str(path), dynamo=False, opset_version=17,
            input_names=["image"], output_names=["inv_depth", "inv_depth_1", "inv_depth_2", "inv_depth_3"],
            dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"}, "inv_depth": {0: "batch", 2: "height", 3: "width"}},
        )
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for shape in [(1, 3, 64, 208), (2, 3, 45, 61)]:
        x = normalize_input(torch.rand(*shape))
        with torch.no_grad():
            expected = [o.numpy() for o in net(x)]
        got = session.run(None, {"image": x.numpy()})
        assert [g.shape for g in got] == [e.shape for e in expected]
        for g, e in zip(got, expected, strict=True):
            np.testing.assert_allclose(g, e, rtol=1e-4, atol=1e-5)
