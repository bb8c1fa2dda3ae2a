"""An UNTRAINED tiny depth network exported to ONNX per the export contract (tests and benchmarks).

It has the contract's interface (input ``image`` (B, 3, H, W), output ``inv_depth`` (B, 1, H, W) =
``10 * sigmoid + 0.01``, ``ddvo.*`` metadata) but no training: its depth is meaningless.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path


def export_tiny_depth_model(
    path: Path,
    *,
    input_size: tuple[int, int] = (416, 128),
    mean: tuple[float, float, float] = (127.0, 127.0, 127.0),
    std: tuple[float, float, float] = (127.0, 127.0, 127.0),
    channels: int = 8,
    seed: int = 0,
) -> Path:
    """Write the model to ``path``; ``input_size`` is (width, height). Needs torch and onnx."""
    import onnx
    import torch

    torch.manual_seed(seed)

    class TinyDepth(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = torch.nn.Sequential(
                torch.nn.Conv2d(3, channels, 3, padding=1), torch.nn.ELU(),
                torch.nn.Conv2d(channels, channels, 3, padding=1), torch.nn.ELU(),
                torch.nn.Conv2d(channels, 1, 3, padding=1),
            )

        def forward(self, image: torch.Tensor) -> torch.Tensor:
            return 10.0 * torch.sigmoid(self.body(image)) + 0.01

    width, height = input_size
    net = TinyDepth().eval()
    dummy = torch.zeros(1, 3, height, width)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter is the contract's
        torch.onnx.export(
            net, (dummy,), str(path), input_names=["image"], output_names=["inv_depth"], dynamo=False,
            opset_version=17, dynamic_axes={"image": {0: "B", 2: "H", 3: "W"}, "inv_depth": {0: "B", 2: "H", 3: "W"}},
        )
    model = onnx.load(str(path))
    props = {
        "ddvo.input_height": str(height),
        "ddvo.input_width": str(width),
        "ddvo.pixel_mean": json.dumps(list(mean)),
        "ddvo.pixel_std": json.dumps(list(std)),
        "ddvo.output": "inverse_depth_relative",
        "ddvo.train_config": json.dumps({"untrained": True}),
        "ddvo.git_revision": "test",
    }
    for key, value in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    return path
