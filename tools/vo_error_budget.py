"""Where does vo-run's error with learned depth come from? Oracle depth maps on synthetic worlds.

``vo-run --depth model`` and ``--depth gt`` differ in two ways: the shape of each depth map (its
error after the map's own scale is fixed) and the consistency of that scale from frame to frame
(a monocular network's unit drifts a little). This tool runs vo-run's front end (default
RunConfig with the bundle adjustment off: the same tracker and pose graph) on one or more
synthetic worlds with depth maps that isolate each one, built per frame from the model's
prediction ``p`` and the rendered depth ``g`` with ``s = median(g / p)`` (the frame's own scale):

- ``gt``: ``g`` (what ``--depth gt`` gives);
- ``model``: ``p`` (what ``--depth model`` gives);
- ``model-shape``: ``s p``, the model's shape at the exact scale of every frame;
- ``model-scale``: ``g / s``, exact shapes with the model's frame-to-frame scale;
- ``model-within-5%``: ``s p`` only where it is within 5 % of ``g`` (0 elsewhere): what an
  oracle confidence mask on the model's depth would leave DVO.

Prints, per world and variant, ATE after Sim(3) alignment and the 5-frame snippet ATE (per-snippet
scale), each one's ratio to ``gt``, and how much ``s`` varies over the frames (the model's unit:
relative standard deviation, and that of its change from one frame to the next); ``--json``
keeps them.

``--real 06`` adds a real KITTI odometry sequence (``--kitti``, camera 0) with SGBM stereo depth
(``vo.depth.stereo``, as ``vo-run --depth stereo`` computes it) in the place of ``g``: ``gt`` is then ``--depth stereo``,
and the variants split the real clip's error the same way (a reference with stereo's own errors).

    .venv/bin/python tools/vo_error_budget.py [--seq 01 03 05] [--real 06] [--model vo/models/depth.onnx]
        [--frames 200] [--threads 2] [--cache DIR] [--kitti ../shared/data/kitti] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vo.data.frame import Frame  # noqa: E402
from vo.depth import DEFAULT_MODEL_PATH  # noqa: E402
from vo.depth.base import DepthMap  # noqa: E402
from vo.depth.onnx_model import OnnxDepthSource  # noqa: E402

Combine = Callable[[np.ndarray, np.ndarray, float], np.ndarray]


def frame_scale(p: np.ndarray, g: np.ndarray) -> float:
    """``s = median(g / p)`` over the pixels where both are known: the frame's own scale."""
    both = (p > 0) & (g > 0)
    return float(np.median(g[both] / p[both]))


def _within(p: np.ndarray, g: np.ndarray, s: float, tolerance: float) -> np.ndarray:
    ok = (g > 0) & (np.abs(s * p - g) <= tolerance * g)
    return np.where(ok, s * p, 0.0)


#: variant name -> depth from (prediction p, rendered depth g, the frame's scale s)
VARIANTS: dict[str, Combine] = {
    "gt": lambda p, g, s: g,
    "model": lambda p, g, s: p,
    "model-shape": lambda p, g, s: s * p,
    "model-scale": lambda p, g, s: g / s,
    "model-within-5%": lambda p, g, s: _within(p, g, s, 0.05),
}


class OracleDepthSource:
    """A depth source that mixes the model's prediction with the frame's reference depth: the rendered
    depth (``frame.depth``), or that of a ``reference`` depth source (stereo on a real sequence)."""

    def __init__(self, model: OnnxDepthSource, variant: str, reference: object | None = None) -> None:
        self.model = model
        self.name = variant
        self.combine = VARIANTS[variant]
        self.reference = reference
        self.needs_gt_depth = reference is None
        self.needs_stereo = reference is not None
        self.scales: list[float] = []  # s of every frame so far

    def predict(self, frame: Frame) -> DepthMap:
        p = self.model.predict(frame).depth
        g = np.asarray(frame.depth if self.reference is None else self.reference.predict(frame).depth, np.float32)
        g = np.where(np.isfinite(g), g, 0.0)
        s = frame_scale(p, g)
        self.scales.append(s)
        # ``gt`` is handed over as ``--depth gt`` / ``--depth stereo`` hand it (metric; rendered depth
        # exact): the tracker and the mapper treat metric depth differently from a network's.
        gt = self.name == "gt"
        return DepthMap.from_depth(self.combine(p, g, s), metric=gt, exact=gt and self.reference is None)


def run_world(root: Path, seq: str, model: OnnxDepthSource, frames: int, *, real: bool = False) -> dict[str, dict[str, float]]:
    """ATE (Sim(3)) and snippet ATE of every variant on one world (rendered on first use), or on a real
    KITTI sequence (``real``: camera 0, SGBM stereo as the reference)."""
    from vo.config import load_config
    from vo.data.kitti import KittiOdometrySequence
    from vo.data.synth import ensure_sequence
    from vo.depth.stereo import StereoDepthSource
    from vo.eval import evaluate_trajectory
    from vo.pipeline import run_pipeline
    from vo.run_config import RunConfig

    config = load_config(RunConfig, None, [f"max_frames={frames}", "ba.enabled=false"])  # the front end's budget
    if not real:
        ensure_sequence(root, seq, frames=frames, width=config.width, height=config.height)
    out: dict[str, dict[str, float]] = {}
    for variant in VARIANTS:
        if real:
            source = KittiOdometrySequence(root, seq, camera=0, with_right=True)
            depth = OracleDepthSource(model, variant, StereoDepthSource(config.depth.stereo))
        else:
            source = KittiOdometrySequence(root, seq, camera=2, with_depth=True)
            depth = OracleDepthSource(model, variant)
        result = run_pipeline(source, depth, config, progress=False)
        metrics = evaluate_trajectory(result.gt, result.est).to_dict()
        out[variant] = {
            "ate_sim3_m": float(metrics["ate_rmse_m[sim3]"]),
            "snippet_ate_m": float(metrics["snippet_ate_mean_m[5-frame,per-snippet-scale]"]),
            "path_m": float(result.gt.path_length()),
        }
        row = out[variant]
        base = out["gt"]
        print(f"{seq:>4} {variant:>16} {row['ate_sim3_m']:9.3f} {row['ate_sim3_m'] / base['ate_sim3_m']:7.1f}x"
              f" {row['snippet_ate_m']:10.4f} {row['snippet_ate_m'] / base['snippet_ate_m']:7.1f}x", flush=True)
    unit = np.asarray(depth.scales) / np.median(depth.scales)
    out["model_unit"] = {"relative_std": float(unit.std()), "frame_to_frame_std": float(np.diff(unit).std())}
    print(f"{seq:>4} the model's unit s, frame to frame: relative std {unit.std():.4f}, std of the change "
          f"{np.diff(unit).std():.4f}", flush=True)
    return out


def main() -> None:
    from vo.data.synth import default_cache_dir

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    ap.add_argument("--seq", nargs="*", default=["01", "03", "05"],
                    help="synthetic worlds (rendered into --cache on first use; default: 01 03 05)")
    ap.add_argument("--model", type=Path, default=DEFAULT_MODEL_PATH, help="ONNX depth model (default: the shipped one)")
    ap.add_argument("--frames", type=int, default=200, help="frames per world (default 200)")
    ap.add_argument("--threads", type=int, default=2, help="onnxruntime threads (default 2)")
    ap.add_argument("--cache", type=Path, default=None, help="synthetic cache (default: vo.data.synth's)")
    ap.add_argument("--real", nargs="*", default=[], metavar="NN",
                    help="real KITTI odometry sequences of --kitti (camera 0, SGBM stereo as the reference; default none)")
    ap.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti",
                    help="KITTI odometry root of --real (default ../shared/data/kitti)")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = ap.parse_args()
    if not args.model.is_file():
        ap.error(f"--model {args.model}: no such file")
    for seq in args.real:
        if not (args.kitti / "sequences" / seq / "image_1").is_dir():
            ap.error(f"--real {seq}: {args.kitti / 'sequences' / seq / 'image_1'} not found (the stereo pair is needed)")
    model = OnnxDepthSource(args.model, threads=args.threads)
    root = args.cache or default_cache_dir()
    print(f"{'seq':>4} {'depth':>16} {'ATE sim3 m':>9} {'/gt':>8} {'snippet m':>10} {'/gt':>8}")
    results = {seq: run_world(root, seq, model, args.frames) for seq in args.seq}
    results.update({f"real {seq}": run_world(args.kitti, seq, model, args.frames, real=True) for seq in args.real})
    if args.json is not None:
        args.json.write_text(json.dumps({"model": str(args.model), "frames": args.frames, "results": results}, indent=2))


if __name__ == "__main__":
    main()
