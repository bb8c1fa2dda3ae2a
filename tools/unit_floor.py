"""How far the network's unit alone keeps a trajectory from the truth, with nothing else wrong.

A single-image network gives every frame's depth in a unit of its own. In ``vo-run``'s default
configuration every keyframe's depth keeps the network's unit (``tracking.keyframe_scale:
source``, fixed prior scales in the bundle adjustment), so the trajectory's step lengths follow
that unit. This tool measures the unit on rendered worlds and builds the trajectory that follows
it exactly while everything else is perfect: the true trajectory with each frame-to-frame step
scaled by the network's unit at that frame (relative to its mean). Its errors are what a tracker
that takes the network's unit would keep even with perfect shapes, rotations and directions. It is
an estimate, not a bound: a run can do better where the images hold the unit over the window, and
the unit a run sees is that of the pixels it tracks, not of the whole image.

Per frame (every ``--every``-th, linearly interpolated between): ``u = median(log(g / p))`` over the
pixels with rendered depth ``g`` in (0, ``--max-depth``) m and a prediction ``p``, and the shape's
abs rel at that scale, ``mean |p e^u - g| / g``. ``--window W``
also smooths ``u`` over W frames (a moving average), to show what averaging the unit over a
longer stretch would buy. Prints, per sequence, the unit's standard deviation and that of its
change between sampled frames, and for each window the KITTI t_err (segments 100..800 m) and the
ATE, both after Sim(3) alignment; ``--json`` keeps them.

    .venv/bin/python tools/unit_floor.py --root ~/.cache/ddvo-vo/long --seq 02 06 07 08 \\
        --gt-poses ../shared/data/kitti_gt_poses --every 3
    .venv/bin/python tools/unit_floor.py --root ~/.cache/ddvo-vo/bench/worlds_200 --seq 01 02 03 --every 1
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from vo.data.kitti import KittiOdometrySequence  # noqa: E402
from vo.depth import DEFAULT_MODEL_PATH  # noqa: E402
from vo.depth.onnx_model import OnnxDepthSource  # noqa: E402
from vo.errors import DataError, ModelError  # noqa: E402
from vo.eval import evaluate_trajectory  # noqa: E402
from vo.trajectory_io import Trajectory, read_kitti  # noqa: E402


def frame_unit(predicted: np.ndarray, true: np.ndarray, max_depth: float) -> tuple[float, float] | None:
    """``(u, abs_rel)``: ``u = median(log(true / predicted))`` over the pixels where both are valid
    and ``true`` is under ``max_depth``, and the mean ``|p e^u - g| / g`` there (the shape's error
    at the frame's own scale); None with no such pixel."""
    valid = (true > 0) & (true < max_depth) & (predicted > 0) & np.isfinite(predicted)
    if not np.any(valid):
        return None
    g, p = true[valid].astype(np.float64), predicted[valid].astype(np.float64)
    u = float(np.median(np.log(g) - np.log(p)))
    return u, float(np.mean(np.abs(p * np.exp(u) - g) / g))


def unit_following_trajectory(T_world_cam: np.ndarray, units: np.ndarray) -> np.ndarray:
    """The trajectory ``T_world_cam`` (N, 4, 4) with the step from frame i to i+1 scaled by
    ``exp(mean(units) - units[i])``: where the network's depth is too near (``u > 0``) the steps
    come out short, as a tracker that takes its unit makes them."""
    factors = np.exp(np.mean(units) - units)
    out = [T_world_cam[0].copy()]
    for i in range(len(T_world_cam) - 1):
        step = np.linalg.inv(T_world_cam[i]) @ T_world_cam[i + 1]
        step[:3, 3] *= factors[i]
        out.append(out[-1] @ step)
    return np.array(out)


def with_step_lengths(T_world_cam: np.ndarray, estimate: np.ndarray) -> np.ndarray:
    """The true trajectory (N, 4, 4) with each step's length taken from ``estimate`` (N, 4, 4) and
    its rotation and direction kept: how much of a run's error its step lengths alone make."""
    out = [T_world_cam[0].copy()]
    for i in range(len(T_world_cam) - 1):
        step = np.linalg.inv(T_world_cam[i]) @ T_world_cam[i + 1]
        length = np.linalg.norm(step[:3, 3])
        est = np.linalg.norm((np.linalg.inv(estimate[i]) @ estimate[i + 1])[:3, 3])
        if length > 0:
            step[:3, 3] *= est / length
        out.append(out[-1] @ step)
    return np.array(out)


def follows_unit(T_world_cam: np.ndarray, estimate: np.ndarray, units: np.ndarray,
                 block: int = 25, min_length: float = 3.0) -> tuple[float, float]:
    """Whether a run's step lengths follow the network's unit: over blocks of ``block`` frames
    (those the camera moves at least ``min_length`` in), the correlation of the log of the run's
    path length against the truth's with the log of the network's depth against the truth
    (``-u``, weighted by the true steps), and the ratio of their standard deviations."""
    true_steps = np.linalg.norm(np.diff(T_world_cam[:, :3, 3], axis=0), axis=1)
    est_steps = np.linalg.norm(np.diff(estimate[:, :3, 3], axis=0), axis=1)
    run, net = [], []
    for a in range(0, len(true_steps) - block + 1, block):
        g = true_steps[a:a + block]
        if g.sum() < min_length:
            continue
        run.append(np.log(est_steps[a:a + block].sum() / g.sum()))
        net.append(np.log(np.sum(np.exp(-units[a:a + block]) * g) / g.sum()))
    if len(run) < 3:
        return float("nan"), float("nan")
    run, net = np.array(run), np.array(net)
    return float(np.corrcoef(run, net)[0, 1]), float(run.std() / max(net.std(), 1e-12))


def smooth(units: np.ndarray, window: int) -> np.ndarray:
    """Moving average over ``window`` frames (edges padded with the end values)."""
    if window <= 1:
        return units
    padded = np.pad(units, (window // 2, window - 1 - window // 2), mode="edge")
    return np.convolve(padded, np.ones(window) / window, mode="valid")


def sequence_units(seq: KittiOdometrySequence, source: OnnxDepthSource, every: int,
                   max_depth: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame indices sampled, the network's unit at each and its abs rel there (frames without
    valid pixels left out)."""
    index, units, abs_rel = [], [], []
    for i in range(0, len(seq), every):
        frame = seq[i]
        if frame.depth is None:
            raise DataError(f"{seq.seq_dir}: frame {i} has no rendered depth (depth_2/ beside the images)")
        measured = frame_unit(source.predict(frame).depth, frame.depth, max_depth)
        if measured is not None:
            index.append(i)
            units.append(measured[0])
            abs_rel.append(measured[1])
    if len(units) < 2:
        raise DataError(f"{seq.seq_dir}: fewer than two frames with valid rendered depth")
    return np.array(index), np.array(units), np.array(abs_rel)


def _compare_run(runs: Path, name: str, truth: Trajectory, units: np.ndarray) -> dict[str, float]:
    """t_err (Sim(3)) of the run's trajectory of sequence ``name`` and of its step lengths alone,
    and how closely they follow the network's unit (:func:`follows_unit`)."""
    found = [p for p in (runs / f"{name}.txt", *sorted(runs.glob(f"{name}*/{name}.txt"))) if p.is_file()]
    if not found:
        raise DataError(f"{runs}: no {name}.txt (nor {name}*/{name}.txt) to compare")
    estimate = read_kitti(found[0]).T_world_cam
    n = min(len(estimate), len(truth.T_world_cam))
    head = Trajectory(truth.T_world_cam[:n], truth.timestamps[:n], truth.frame_ids[:n])
    out = {}
    for key, T in (("t_err_pct_sim3", estimate[:n]), ("step_lengths_t_err_pct_sim3",
                                                     with_step_lengths(head.T_world_cam, estimate[:n]))):
        m = evaluate_trajectory(head, Trajectory(T, head.timestamps, head.frame_ids), alignments=("sim3",)).to_dict()
        out[key] = m["kitti_t_err_pct[sim3]"]
    out["unit_correlation"], out["unit_std_ratio"] = follows_unit(head.T_world_cam, estimate[:n], units[:n])
    print(f"  the run ({found[0]}): t_err {out['t_err_pct_sim3']:.2f} %, its step lengths alone on the true path "
          f"{out['step_lengths_t_err_pct_sim3']:.2f} % (Sim(3)); over 25-frame blocks its step lengths correlate "
          f"with the network's depth (both against the truth) at {out['unit_correlation']:+.2f}, "
          f"{out['unit_std_ratio']:.2f}x its spread")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--root", type=Path, required=True,
                        help="KITTI-layout root with sequences/NN/image_2 and depth_2 (rendered worlds)")
    parser.add_argument("--seq", nargs="+", required=True, help="sequence ids")
    parser.add_argument("--gt-poses", type=Path, default=None,
                        help="folder of NN.txt ground-truth poses, for a root without poses/ (default: ROOT/poses)")
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL_PATH, help="ONNX depth model (default: the shipped one)")
    parser.add_argument("--every", type=int, default=3, help="measure the unit on every N-th frame (default 3)")
    parser.add_argument("--window", type=int, nargs="+", default=[1, 20, 80],
                        help="moving-average windows (frames) of the unit to report (default 1 20 80)")
    parser.add_argument("--max-depth", type=float, default=80.0, help="rendered depth counted, metres (default 80)")
    parser.add_argument("--runs", type=Path, default=None,
                        help="a folder with vo-run's trajectories (RUNS/NN.txt or RUNS/NN*/NN.txt, KITTI format) to "
                             "compare: their t_err, and that of their step lengths alone on the true path")
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime threads (0: all cores)")
    parser.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = parser.parse_args(argv)
    if args.every < 1 or any(w < 1 for w in args.window):
        parser.error("--every and --window must be at least 1")
    try:
        results = run(args)
    except (DataError, ModelError) as exc:
        print(f"unit_floor: {exc}", file=sys.stderr)
        return 2
    if args.json is not None:
        args.json.write_text(json.dumps({"model": str(args.model), "every": args.every, "max_depth_m": args.max_depth,
                                         "sequences": results}, indent=2) + "\n")
    return 0


def run(args: argparse.Namespace) -> dict[str, dict]:
    """The figures of every ``--seq``, printed as they come."""
    source = OnnxDepthSource(args.model, threads=args.threads)
    results = {}
    for name in args.seq:
        seq = KittiOdometrySequence(args.root, name, camera=2, with_depth=True)
        gt = seq.gt if args.gt_poses is None else read_kitti(args.gt_poses / f"{name}.txt")
        if gt is None:
            raise DataError(f"{args.root / 'poses' / (seq.seq + '.txt')}: no ground truth; give --gt-poses")
        n = min(len(gt.T_world_cam), len(seq))
        index, units, abs_rel = sequence_units(seq, source, args.every, args.max_depth)
        per_frame = np.interp(np.arange(n), index, units)
        truth = Trajectory(gt.T_world_cam[:n], gt.timestamps[:n], gt.frame_ids[:n])
        row = {"frames": n, "unit_std": float(units.std()), "unit_change_std": float(np.diff(units).std()),
               "abs_rel": float(abs_rel.mean()), "windows": {}}
        print(f"{name}: {n} frames, the network's log unit: std {row['unit_std']:.4f}, "
              f"change every {args.every} frames std {row['unit_change_std']:.4f}; "
              f"abs rel at each frame's own scale {row['abs_rel']:.4f}")
        for w in args.window:
            est = unit_following_trajectory(truth.T_world_cam, smooth(per_frame, w))
            m = evaluate_trajectory(truth, Trajectory(est, truth.timestamps, truth.frame_ids),
                                    alignments=("sim3",)).to_dict()
            row["windows"][str(w)] = {"t_err_pct_sim3": m["kitti_t_err_pct[sim3]"], "ate_m_sim3": m["ate_rmse_m[sim3]"]}
            print(f"  unit averaged over {w:3d} frames: t_err {m['kitti_t_err_pct[sim3]']:.2f} % (Sim(3)), "
                  f"ATE {m['ate_rmse_m[sim3]']:.3f} m (Sim(3))")
        if args.runs is not None:
            row["run"] = _compare_run(args.runs, seq.seq, truth, per_frame)
        results[name] = row
    if len(results) > 1:
        mean = lambda key: float(np.mean([r[key] for r in results.values()]))  # noqa: E731
        print(f"all {len(results)}: mean unit std {mean('unit_std'):.4f}, change std {mean('unit_change_std'):.4f}, "
              f"abs rel {mean('abs_rel'):.4f}; ATE (Sim(3)) geometric mean " + ", ".join(
                  f"{np.exp(np.mean([np.log(r['windows'][str(w)]['ate_m_sim3']) for r in results.values()])):.3f} m "
                  f"over {w}" for w in args.window))
    return results


if __name__ == "__main__":
    raise SystemExit(main())
