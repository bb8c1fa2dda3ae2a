"""Inverse-depth predictors for evaluation: a training checkpoint (torch) or an exported ONNX model.

Both return ``predict(rgb uint8 (H, W, 3)) -> inverse depth (h, w)`` at the model's input size
(relative units); the image is resized to the model's input size first (area interpolation).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np

from training.depth_eval import InverseDepthPredictor
from vo.errors import ModelError


def _resize(image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    return cv2.resize(image, (size_hw[1], size_hw[0]), interpolation=cv2.INTER_AREA)


def checkpoint_predictor(path: str | os.PathLike, device: str = "cpu") -> InverseDepthPredictor:
    """Predictor of the Depth-CNN in a training checkpoint (width and input size read from it)."""
    import torch

    from training.checkpoint import load_checkpoint
    from training.nets import DepthNet, normalize_input

    ckpt = load_checkpoint(path, map_location=device)
    net = DepthNet(width=float(ckpt["width"]))
    net.load_state_dict(ckpt["depth_net"])
    net.to(device).eval()
    size_hw = (int(ckpt["input_size"][0]), int(ckpt["input_size"][1]))

    @torch.no_grad()
    def predict(image: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(_resize(image, size_hw)).permute(2, 0, 1)[None].float().div(255.0).to(device)
        return net(normalize_input(x))[0][0, 0].cpu().numpy()

    return predict


def onnx_predictor(path: str | os.PathLike) -> InverseDepthPredictor:
    """Predictor of an exported model (input ``image``, output ``inv_depth``, ``ddvo.*`` metadata)."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: ONNX model not found")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    meta = session.get_modelmeta().custom_metadata_map
    try:
        size_hw = (int(meta["ddvo.input_height"]), int(meta["ddvo.input_width"]))
        mean = np.array(json.loads(meta["ddvo.pixel_mean"]), dtype=np.float32)
        std = np.array(json.loads(meta["ddvo.pixel_std"]), dtype=np.float32)
    except (KeyError, ValueError) as exc:
        raise ModelError(f"{path}: missing or malformed ddvo.* metadata ({exc})") from None

    def predict(image: np.ndarray) -> np.ndarray:
        x = ((_resize(image, size_hw).astype(np.float32) - mean) / std).transpose(2, 0, 1)[None]
        return session.run(["inv_depth"], {"image": x})[0][0, 0]

    return predict


def load_predictor(path: str | os.PathLike, device: str = "cpu") -> InverseDepthPredictor:
    """``.onnx`` -> :func:`onnx_predictor`, anything else -> :func:`checkpoint_predictor`."""
    return onnx_predictor(path) if str(path).lower().endswith(".onnx") else checkpoint_predictor(path, device)
