"""Benchmark: ``vo-run``'s pipeline end to end at 416x128 on a synthetic sequence.

Measures, each in a fresh child process (so peak memory is per run):

- frames/s and seconds per stage (read, depth, tracking, graph = the online iSAM2 steps,
  graph_final = the final batch optimisation) with ``--depth gt`` (everything
  but the network; goal: at least 30 frames/s), with and without pose-graph smoothing;
- the same with an ONNX depth model (``--model PATH``; by default an UNTRAINED tiny network
  exported with torch, so its depth is meaningless and only its cost counts);
- peak memory for a short and a long run (default 100 vs 1000 frames, ``--depth gt``): peak
  resident set size (``resource.getrusage``) and the Python heap peak (``tracemalloc``, in a
  separate run because it slows allocation down) and the heap still held when the run returns
  (what the per-frame records cost). They must not grow with the sequence length, and neither
  may the per-frame ``graph`` time.

The sequence is rendered once into the cache (``--cache``, default vo.data.synth.default_cache_dir());
1000 frames take a few minutes on two cores. Results go to stdout and ``--json``.

    .venv/bin/python tools/bench_run.py [--short 100] [--long 1000] [--model PATH] [--threads N] [--repeats 3]
        [--cache DIR] [--json FILE]

Each row also gives the process CPU time per frame (less sensitive to other processes' load than
frames/s).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

SEQ = "00"


def child(args: argparse.Namespace) -> None:
    """One measured run; prints a JSON line."""
    import tracemalloc

    if args.tracemalloc:
        tracemalloc.start()
    import numpy as np

    from vo.config import load_config
    from vo.data.kitti import KittiOdometrySequence
    from vo.depth import make_depth_source
    from vo.pipeline import run_pipeline
    from vo.run_config import RunConfig

    overrides = [f"max_frames={args.frames}", f"threads={args.threads}", f"graph.enabled={args.graph}"]
    config = load_config(RunConfig, None, overrides)
    depth = make_depth_source(args.depth, threads=args.threads, mirror_confidence=config.depth.mirror_confidence)
    source = KittiOdometrySequence(args.cache, SEQ, camera=2, with_depth=depth.needs_gt_depth)
    start, cpu_start = time.perf_counter(), time.process_time()
    result = run_pipeline(source, depth, config, progress=False)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    out = {
        "depth": args.depth, "graph": args.graph, "frames": len(result.frames), "fps": result.fps, "wall_s": wall,
        "cpu_ms_per_frame": 1000 * cpu / len(result.frames),
        "ms_per_frame": {k: 1000 * v / len(result.frames) for k, v in result.timings_s.items()},
        "keyframes": result.frames.num_keyframes,
        "dvo_failures": int(np.count_nonzero(~result.frames.column("dvo_ok"))),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if args.tracemalloc:
        current, peak = tracemalloc.get_traced_memory()
        out["python_heap_peak_mb"] = peak / 2**20
        out["python_heap_end_mb"] = current / 2**20
    if result.gt is not None and args.depth == "gt":
        from vo.eval import evaluate_trajectory

        out["ate_sim3_m"] = evaluate_trajectory(result.gt, result.est).to_dict()["ate_rmse_m[sim3]"]
        out["path_m"] = result.gt.path_length()
    print(json.dumps(out))


def graph_scaling(frames: int, window: int, T_world_cam: np.ndarray | None = None) -> dict:
    """Online cost of :class:`vo.graph.PoseGraph` per frame, early vs late in one long run.

    The graph has the tracker's shape (a keyframe every 2nd frame, each frame measured against
    its keyframe and the keyframe before it, noisy measurements, DVO-like information). The true
    poses are ``T_world_cam`` (its first ``frames``, e.g. a KITTI ground truth) or, without it, a
    gentle constant-speed curve of 1 m per frame. Returns the median process CPU ms per frame
    (``add_pose`` + ``add_between`` + ``update`` + reading the newest estimate back) over frames
    ``window..2 window`` (the smoother's default window of 100 is full by then), over the last
    ``window`` frames and over all frames, and the CPU ms of the final batch solve.
    """
    import numpy as np

    from vo.geometry import se3_exp, se3_inverse
    from vo.graph import PoseGraph

    if T_world_cam is not None and len(T_world_cam) < frames:
        raise ValueError(f"graph_scaling: {frames} frames asked for, the trajectory has {len(T_world_cam)}")
    rng = np.random.default_rng(0)
    graph = PoseGraph()
    gt = [np.eye(4)] if T_world_cam is None else list(se3_inverse(T_world_cam[0]) @ T_world_cam[:frames])
    info = np.diag([4e7, 4e7, 4e7, 1e7, 1e7, 1e7])
    keyframes = [0]
    cost = []
    for i in range(frames):
        if i and T_world_cam is None:
            gt.append(gt[-1] @ se3_exp([0.0, 0.01, 0.0, 0.0, 0.0, 1.0]))
        c0 = time.process_time()
        graph.add_pose(i, gt[i] @ se3_exp(rng.normal(0, 1e-3, 6)) if i else gt[i])
        for k in keyframes[-2:] if i else []:
            graph.add_between(i, k, se3_inverse(gt[i]) @ gt[k] @ se3_exp(rng.normal(0, 1e-4, 6)), info)
        graph.update()
        graph.estimate(i)
        cost.append(time.process_time() - c0)
        if i and i % 2 == 0:
            keyframes.append(i)
    c0 = time.process_time()
    graph.optimize()
    final = time.process_time() - c0
    return {"frames": frames, "first_ms": 1e3 * float(np.median(cost[window:2 * window])),
            "last_ms": 1e3 * float(np.median(cost[-window:])), "median_ms": 1e3 * float(np.median(cost)),
            "final_batch_ms": 1e3 * final}


def measure(cache: Path, depth: str, frames: int, threads: int, graph: bool = True, tracemalloc: bool = False) -> dict:
    cmd = [sys.executable, __file__, "--child", "--cache", str(cache), "--depth", depth, "--frames", str(frames),
           "--threads", str(threads), "--graph", str(graph).lower()]
    if tracemalloc:
        cmd.append("--tracemalloc")
    env = dict(os.environ, ATEN_CPU_CAPABILITY=os.environ.get("ATEN_CPU_CAPABILITY", "avx2"))
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        return {"depth": depth, "frames": frames, "error": done.stderr.strip().splitlines()[-1:]}
    return json.loads(done.stdout.strip().splitlines()[-1])


def _row(r: dict) -> str:
    if "error" in r:
        return f"{r['depth']:>12} {r['frames']:>6}  failed: {r['error']}"
    ms = r["ms_per_frame"]
    stages = "  ".join(f"{k} {ms.get(k, 0):6.2f}" for k in ("read", "depth", "tracking", "graph", "graph_final"))
    extra = f"  ATE[sim3] {r['ate_sim3_m']:.3f} m / {r['path_m']:.0f} m" if "ate_sim3_m" in r else ""
    heap = f"  py-heap {r['python_heap_peak_mb']:.0f} MB" if "python_heap_peak_mb" in r else ""
    return (f"{Path(r['depth']).name:>12} graph={r['graph']!s:5} {r['frames']:>5} fr  {r['fps']:6.1f} fr/s  "
            f"cpu {r['cpu_ms_per_frame']:5.1f} ms/fr  ms/frame: {stages}  peak RSS {r['peak_rss_mb']:.0f} MB{heap}{extra}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--short", type=int, default=100, help="frames of the short run (default 100)")
    parser.add_argument("--long", type=int, default=1000, help="frames of the long run and the render (default 1000)")
    parser.add_argument("--model", type=Path, help="ONNX depth model (default: an untrained tiny one, needs torch)")
    parser.add_argument("--threads", type=int, default=0, help="threads for OpenCV/onnxruntime (0: library default)")
    parser.add_argument("--cache", type=Path, help="synthetic cache root (default vo.data.synth.default_cache_dir())")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs of each short --depth gt configuration (graph on / off), interleaved (default 3)")
    parser.add_argument("--graph-only", action="store_true",
                        help="only the pose-graph scaling check (online CPU ms per frame, first vs last "
                        "--short frames of a --long frame graph); no rendering, no pipeline runs")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--depth", default="gt", help=argparse.SUPPRESS)
    parser.add_argument("--frames", type=int, default=100, help=argparse.SUPPRESS)
    parser.add_argument("--graph", default="true", help=argparse.SUPPRESS)
    parser.add_argument("--tracemalloc", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args)
        return
    from vo.cpu_info import describe_cpu, read_cpu_info

    cpu = read_cpu_info()
    print(describe_cpu(cpu))
    scaling = graph_scaling(args.long, args.short)
    print(f"pose graph online, CPU ms per frame: frames {args.short}-{2 * args.short} {scaling['first_ms']:.3f}, last {args.short} of "
          f"{args.long} {scaling['last_ms']:.3f} (ratio {scaling['last_ms'] / scaling['first_ms']:.2f}); final batch "
          f"{scaling['final_batch_ms']:.0f} ms")
    if args.graph_only:
        return
    from vo.data.synth import default_cache_dir, ensure_sequence

    cache = args.cache or default_cache_dir() / "bench_run"
    ensure_sequence(cache, SEQ, frames=args.long)
    model = args.model
    if model is None:
        from onnx_tiny import export_tiny_depth_model

        model = export_tiny_depth_model(Path(tempfile.mkdtemp(prefix="bench-run-")) / "tiny_untrained.onnx")
    runs = []
    for _ in range(args.repeats):  # interleaved, so that load from other processes hits both alike
        runs.append(measure(cache, "gt", args.short, args.threads))
        runs.append(measure(cache, "gt", args.short, args.threads, graph=False))
    runs += [
        measure(cache, str(model), args.short, args.threads),
        measure(cache, "gt", args.long, args.threads),
        measure(cache, "gt", args.short, args.threads, tracemalloc=True),
        measure(cache, "gt", args.long, args.threads, tracemalloc=True),
    ]
    print(f"vo-run pipeline at 416x128, synthetic sequence {SEQ}, threads={args.threads or 'default'}, "
          f"{os.cpu_count()} CPUs")
    for r in runs:
        print(_row(r))
    short, long_ = runs[-2], runs[-1]
    if "error" not in short and "error" not in long_:
        print(f"memory {args.short} -> {args.long} frames: peak RSS {short['peak_rss_mb']:.0f} -> "
              f"{long_['peak_rss_mb']:.0f} MB, Python heap peak {short['python_heap_peak_mb']:.1f} -> "
              f"{long_['python_heap_peak_mb']:.1f} MB, held at the end {short['python_heap_end_mb']:.1f} -> "
              f"{long_['python_heap_end_mb']:.1f} MB")
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu.to_dict(), "runs": runs, "model": str(model),
                                         "graph_scaling": scaling}, indent=1) + "\n")


if __name__ == "__main__":
    main()
