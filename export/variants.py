"""Speed and depth change of an exported model variant (fp16, int8) against the fp32 model.

Depth change: per frame, the variant's depth ``1 / inv_depth`` is median-scaled to the fp32
model's depth (the paper's per-image median scaling, section 5.2) and ``abs rel = mean |d_v -
d_32| / d_32`` over all pixels; reported as the mean over frames. With ground truth, both models'
abs rel against it (valid pixels under 80 m, median-scaled) and its change are reported too.
Speed: median milliseconds per frame of ``runs`` single-frame runs after ``warmup`` runs.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from export.onnx import make_session
from training.depth_eval import EIGEN_MAX_DEPTH_M, EIGEN_MIN_DEPTH_M, compute_depth_metrics
from vo.depth.onnx_model import INPUT_NAME, OUTPUT_NAME


@dataclass(frozen=True)
class VariantReport:
    """One model file's size, speed and depth change.

    Attributes:
        name: ``fp32``, ``fp16`` or ``int8``.
        ms_per_frame: median ms per frame at the evaluated size, batch 1.
        abs_rel_vs_fp32: mean over frames of the median-scaled abs rel against the fp32 depth.
        abs_rel_gt: abs rel against ground truth (None without it).
        abs_rel_gt_fp32: the fp32 model's abs rel against ground truth on the same frames.
    """

    name: str
    path: str
    size_mb: float
    ms_per_frame: float
    abs_rel_vs_fp32: float
    abs_rel_gt: float | None
    abs_rel_gt_fp32: float | None
    frames: int

    def to_dict(self) -> dict[str, object]:
        return asdict(self)

    def describe(self) -> str:
        text = (f"{self.name:<5} {self.size_mb:8.2f} MB  {self.ms_per_frame:8.2f} ms/frame  "
                f"abs rel vs fp32 {100 * self.abs_rel_vs_fp32:.3f} % ({self.frames} frames)")
        if self.abs_rel_gt is not None and self.abs_rel_gt_fp32 is not None:
            text += (f"  abs rel vs ground truth {self.abs_rel_gt:.4f} (fp32 {self.abs_rel_gt_fp32:.4f}, "
                     f"change {self.abs_rel_gt - self.abs_rel_gt_fp32:+.4f})")
        return text


def predict_inverse_depth(session: ort.InferenceSession, inputs: np.ndarray) -> np.ndarray:
    """(N, H, W) float32 inverse depth of (N, 3, H, W) inputs, one frame per run."""
    return np.concatenate([session.run([OUTPUT_NAME], {INPUT_NAME: inputs[i : i + 1]})[0][:, 0]
                           for i in range(len(inputs))])


def median_scaled_abs_rel(ref_depth: np.ndarray, depth: np.ndarray) -> float:
    """abs rel of ``depth`` against ``ref_depth`` (both (H, W)) after median scaling, over pixels positive in both."""
    mask = np.isfinite(depth) & (depth > 0) & np.isfinite(ref_depth) & (ref_depth > 0)
    ref, d = ref_depth[mask].astype(np.float64), depth[mask].astype(np.float64)
    return float(np.mean(np.abs(d * (np.median(ref) / np.median(d)) - ref) / ref))


def gt_abs_rel(gt_depths: np.ndarray, depths: np.ndarray) -> float | None:
    """Mean over frames of the median-scaled abs rel against ground truth (0 < gt < 80 m); None if none valid."""
    values = []
    for gt, pred in zip(gt_depths, depths, strict=True):
        mask = (gt > EIGEN_MIN_DEPTH_M) & (gt < EIGEN_MAX_DEPTH_M)
        if mask.any():
            p = pred[mask].astype(np.float64)
            g = gt[mask].astype(np.float64)
            p = np.clip(p * (np.median(g) / np.median(p)), EIGEN_MIN_DEPTH_M, EIGEN_MAX_DEPTH_M)
            values.append(compute_depth_metrics(g, p).abs_rel)
    return float(np.mean(values)) if values else None


def time_session(session: ort.InferenceSession, x: np.ndarray, *, runs: int = 20, warmup: int = 3) -> float:
    """Median milliseconds of ``session.run`` on ``x`` over ``runs`` runs after ``warmup`` runs."""
    for _ in range(warmup):
        session.run([OUTPUT_NAME], {INPUT_NAME: x})
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        session.run([OUTPUT_NAME], {INPUT_NAME: x})
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def evaluate_variants(
    paths: dict[str, Path],
    inputs: np.ndarray,
    gt_depths: np.ndarray | None = None,
    *,
    threads: int = 0,
    runs: int = 20,
) -> list[VariantReport]:
    """Reports of ``paths`` (name -> file; must include ``fp32``) on ``inputs`` (N, 3, H, W) normalised.

    The frames in ``inputs`` must be disjoint from the int8 calibration frames.
    """
    sessions = {name: make_session(path, threads) for name, path in paths.items()}
    depth = {name: 1.0 / predict_inverse_depth(s, inputs) for name, s in sessions.items()}
    gt_fp32 = gt_abs_rel(gt_depths, depth["fp32"]) if gt_depths is not None else None
    reports = []
    for name, path in paths.items():
        change = float(np.mean([median_scaled_abs_rel(r, d) for r, d in zip(depth["fp32"], depth[name], strict=True)]))
        reports.append(VariantReport(
            name=name, path=str(path), size_mb=os.path.getsize(path) / 1e6,
            ms_per_frame=time_session(sessions[name], inputs[:1], runs=runs),
            abs_rel_vs_fp32=change,
            abs_rel_gt=gt_abs_rel(gt_depths, depth[name]) if gt_depths is not None else None,
            abs_rel_gt_fp32=gt_fp32, frames=len(inputs),
        ))
    return reports
