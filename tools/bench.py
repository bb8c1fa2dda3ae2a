"""One benchmark command, side by side with the tools people would use instead: ``docs/BENCHMARKS.md``.

Writes a Markdown page and a JSON file beside it (``docs/BENCHMARKS.json``), headed by the
machine (CPU model, cores, AVX2 / AVX-512 / VNNI, library versions, git revision, load). Every
figure is a median over ``--repeats`` (or the preset's) repeats; every comparison is a ratio of
figures from the same run. Sections:

1. colmap: whole trajectories against COLMAP. pycolmap incremental SfM (SIFT, sequential
   matching, the sequence's pinhole intrinsics fixed) against ``vo-run`` (shipped model, stereo
   and, where the sequence has it, ground-truth depth; bundle adjustment on and off) on the real
   KITTI clip 06 (camera 0) and on two ``vo-synth`` worlds: ATE after Sim(3) (the project's
   ``vo.eval``, on the frames each method registered; frames COLMAP leaves out are counted),
   frames registered or tracked, wall time and frames/s. ``vo-run`` runs in this process
   (``vo.cli.run.main``), as pycolmap does, so neither pays an interpreter start.
2. dvo: ``vo.dvo`` against Open3D's RGB-D odometry on the same pairs (``tools/bench_dvo.py``).
3. depth: Depth-CNN inference, onnxruntime fp32 / fp16 / int8 against torch eager, at the shipped
   model's width and the paper's, 416x128 and full KITTI size (``tools/bench_depth_inference.py``),
   and the shipped ONNX file itself at its input size.
4. run: ``vo-run`` end to end with the shipped model on a world rendered along KITTI 00's ground
   truth: frames/s per stage and peak RSS (the run's own ``peak_rss_mb``, VmHWM, from run.json)
   at each length, each run in a child process.
5. train: training steps (forward, backward, Adam) of the posecnn, ddvo and hybrid configs
   (``training/configs``): samples/s per batch size, and the split of the step's time between
   the networks (Depth-CNN, Pose-CNN) and DDVO, timed by module and autograd hooks.
6. graph: ``vo.graph.PoseGraph`` per-frame online update and final batch solve, measurements
   synthesised along KITTI 00's ground truth (``tools/bench_run.py``'s ``graph_scaling``).

The page then says, from the run's own figures, whether each target is met: end to end with
learned depth at least 20 frames/s at 416x128; on the real clip vo-run's ATE within 2x of
COLMAP's at 50x its speed or more; DVO at least 4x faster than Open3D at equal or better
accuracy; memory flat in sequence length (within 100 MB from the shortest to the longest run).
Where one is missed it shows where the time goes and what would close the gap.

Presets: the full run (the default; it takes a long while: COLMAP on every frame, 4541-frame
runs, batch-8 training steps of the paper's network), ``--quick`` (a small version of every
section, a few minutes on 2 cores: the clip's first 26 frames (COLMAP on every 5th), worlds of 20
frames, short runs, the shipped model's width for training) and ``--tiny`` (smaller still, for the test suite; its figures mean
little). Synthetic worlds are rendered into ``--cache`` once and reused.

Each section's result is written to the JSON (and the page rewritten) as soon as it is done, so
an interrupted run keeps what it has; ``--resume`` skips the sections the JSON already holds
from the same preset. An error in a section is recorded in that section, with its message, and
the run goes on; the exit status is 1 if any section failed.

    .venv/bin/python tools/bench.py [--quick | --tiny] [--out docs/BENCHMARKS.md] [--json FILE]
        [--resume] [--sections colmap dvo ...] [--cache DIR] [--threads N]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from vo.config import environment, git_revision  # noqa: E402
from vo.cpu_info import describe_cpu, read_cpu_info  # noqa: E402
from vo.trajectory_io import Trajectory, atomic_write_text, read_kitti  # noqa: E402

SHARED = REPO.parent / "shared" / "data"
KITTI_ROOT = SHARED / "kitti"
GT_POSES = SHARED / "kitti_gt_poses"
DEFAULT_CACHE = Path.home() / ".cache" / "ddvo-vo" / "bench"
#: bench_long.py's cache: its KITTI 00 world (4541 frames) is reused when complete, never written.
LONG_CACHE = Path.home() / ".cache" / "ddvo-vo" / "long"
REAL_SEQ, REAL_CAMERA = "06", 0
RUN_SEQ = "00"  # the KITTI trajectory the end-to-end world (section 4) and the pose graph (6) follow

SECTIONS = ("colmap", "dvo", "depth", "run", "train", "graph")
TITLES = {
    "colmap": "1. Whole trajectories against COLMAP",
    "dvo": "2. DVO against Open3D's RGB-D odometry",
    "depth": "3. Depth inference: onnxruntime against torch eager",
    "run": "4. vo-run end to end: frames/s per stage and peak memory",
    "train": "5. Training step",
    "graph": "6. Pose graph",
}

TARGET_FPS = 20.0
TARGET_ATE_FACTOR = 2.0
TARGET_SPEED_FACTOR = 50.0
TARGET_DVO_SPEEDUP = 4.0
TARGET_RSS_FLAT_MB = 100.0
#: Open3D setting the DVO target is judged against (tools/bench_dvo.py's names).
O3D_DEFAULT = "o3d default (20,10,5)"
#: Measured before this benchmark existed (issue 14), not by this run: for orientation only.
COLMAP_REFERENCE = {"ate_sim3_m": 0.0254, "path_m": 59.9, "registered": 51, "frames": 51, "wall_s": 89.5,
                    "extraction_s": 37.0, "matching_s": 21.0, "mapping_s": 32.0, "cores": 2}
#: Other processes using more than this many cores on average mark the figures as measured on a shared machine.
SHARED_CORES = 0.25
STAGES = ("read", "depth", "wait", "tracking", "mapping", "graph", "graph_final", "viz")
#: Stages that run in vo-run's worker thread beside the loop when a run records ``wait`` (depth.prefetch).
BESIDE_LOOP = ("read", "depth")

log = logging.getLogger("bench")


class BenchError(RuntimeError):
    """A measurement that could not be made (the message says which and why)."""


@dataclass(frozen=True)
class Settings:
    """The sizes of one preset (full, quick, tiny)."""

    name: str
    repeats: int  # repeats of every timed whole run (median reported)
    real_frames: int  # frames of the real clip vo-run and COLMAP get (0: all)
    colmap_stride: int  # COLMAP sees every n-th of those frames
    synth_frames: int  # frames of each synthetic world of section 1 (also the frames sections 3 and 5 use)
    synth_worlds: tuple[str, ...]  # vo-synth world ids (evaluation worlds, never training ones 50-99)
    synth_colmap_stride: int  # COLMAP on the synthetic worlds: every n-th frame
    dvo_frames: int  # synthetic frames of section 2 (frames - 1 pairs)
    dvo_repeats: int  # timing repeats per pair
    depth_widths: tuple[float, ...]  # Depth-CNN width multipliers (0.25: the shipped model's; 1.0: the paper's)
    depth_runs: int  # timed rounds per size
    depth_warmup: int  # untimed rounds first
    depth_calib: int  # int8 calibration frames
    depth_eval: int  # frames (others than those) on which each variant's depth is compared with fp32's
    run_lengths: tuple[int, ...]  # vo-run lengths of section 4
    train_batches: tuple[int, ...]  # batch sizes of section 5
    train_width: float | None  # Depth-CNN and Pose-CNN width (None: the config's, the paper's 1.0)
    train_size: tuple[int, int] | None  # (width, height) of the training images (None: the config's, 416x128)
    train_steps: int  # timed steps per (config, batch), after one untimed step
    graph_lengths: tuple[int, ...]  # pose-graph lengths of section 6
    graph_window: int  # frames of the early and late windows of the per-frame update time


PRESETS = {
    "full": Settings(name="full", repeats=3, real_frames=0, colmap_stride=1, synth_frames=200,
                     synth_worlds=("01", "02"), synth_colmap_stride=1, dvo_frames=21, dvo_repeats=5,
                     depth_widths=(0.25, 1.0), depth_runs=10, depth_warmup=2, depth_calib=24, depth_eval=24,
                     run_lengths=(100, 1000, 4541), train_batches=(1, 4, 8), train_width=None, train_size=None,
                     train_steps=3, graph_lengths=(1000, 4541), graph_window=100),
    "quick": Settings(name="quick", repeats=1, real_frames=26, colmap_stride=5, synth_frames=20,
                      synth_worlds=("01", "02"), synth_colmap_stride=4, dvo_frames=6, dvo_repeats=2,
                      depth_widths=(0.25, 1.0), depth_runs=1, depth_warmup=1, depth_calib=4, depth_eval=4,
                      run_lengths=(40, 120), train_batches=(1, 2), train_width=0.25, train_size=(208, 64),
                      train_steps=1, graph_lengths=(200, 400), graph_window=50),
    "tiny": Settings(name="tiny", repeats=1, real_frames=17, colmap_stride=8, synth_frames=10,
                     synth_worlds=("01",), synth_colmap_stride=3, dvo_frames=3, dvo_repeats=1,
                     depth_widths=(0.25,), depth_runs=1, depth_warmup=1, depth_calib=2, depth_eval=2,
                     run_lengths=(10, 20), train_batches=(1,), train_width=0.25, train_size=(208, 64),
                     train_steps=1, graph_lengths=(100, 200), graph_window=25),
}


@dataclass(frozen=True)
class Context:
    """What every section needs: the preset, where worlds are cached and runs written, threads."""

    settings: Settings
    cache: Path
    work: Path
    threads: int
    kitti_root: Path
    poses: Path


# ---------------------------------------------------------------- machine and load


def _busy_seconds() -> float | None:
    """CPU seconds all processes have spent busy since boot (Linux ``/proc/stat``), None elsewhere."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except (OSError, IndexError):
        return None
    ticks = [int(x) for x in fields]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)  # idle + iowait
    busy = sum(ticks[:8]) - idle  # user nice system idle iowait irq softirq steal (guest is inside user)
    return busy / os.sysconf("SC_CLK_TCK")


def _own_cpu_seconds() -> float:
    """CPU seconds of this process and of its children that have been waited for."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


class LoadMeter:
    """How busy the machine was while something ran, and how much of that was other work.

    Other processes' cores = (every process's busy CPU time - this benchmark's) / wall time, from
    ``/proc/stat``; with the load average at the start and the end it tells whether the figures
    were measured on a shared machine.
    """

    def __init__(self) -> None:
        self.start_wall = time.perf_counter()
        self.start_busy = _busy_seconds()
        self.start_own = _own_cpu_seconds()
        self.start_load = os.getloadavg()[0]

    def result(self) -> dict[str, float | None]:
        wall = max(time.perf_counter() - self.start_wall, 1e-9)
        own = _own_cpu_seconds() - self.start_own
        busy = _busy_seconds()
        other = None if busy is None or self.start_busy is None else max(0.0, (busy - self.start_busy - own) / wall)
        return {"wall_s": wall, "cpu_s": own, "load_start": self.start_load, "load_end": os.getloadavg()[0],
                "other_cores": other}


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def machine() -> dict[str, Any]:
    """The header: CPU and its instruction sets, library versions, git revision, Python, platform."""
    cpu = read_cpu_info()
    env = environment()
    packages = dict(env["packages"])
    for name in ("pycolmap", "tqdm"):
        if _version(name):
            packages[name] = _version(name)
    return {"cpu": cpu.to_dict(), "cpu_line": describe_cpu(cpu), "python": env["python"], "platform": env["platform"],
            "packages": packages, "git_revision": git_revision(REPO), "env": env["env"]}


# ---------------------------------------------------------------- shared helpers


def _median(values: list[float]) -> float:
    return float(np.median(values))


def _median_run(runs: list[dict], key: str) -> dict:
    """The run whose ``key`` is the median of ``runs`` (the lower middle one for an even count)."""
    order = sorted(runs, key=lambda r: r[key])
    return order[(len(order) - 1) // 2]


@contextlib.contextmanager
def _quiet() -> Iterator[io.StringIO]:
    """Capture what reused code prints (tables the page shows in its own form)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        yield buf


def ensure_world(ctx: Context, seq: str, frames: int, *, poses: Path | None = None) -> Path:
    """A vo-synth world (416x128, KITTI odometry layout) in the cache, rendered only if missing.

    Each (frames, poses) gets its own root, since a root holds one copy of a sequence id.
    """
    from vo.data.synth import ensure_sequence

    root = ctx.cache / (f"{seq}_along_{poses.stem}_{frames}" if poses is not None else f"worlds_{frames}")
    return ensure_sequence(root, seq, frames=frames, poses=poses, progress=False)


def _run_argv(root: Path, seq: str, camera: int, depth: str, frames: int, threads: int, ba: bool) -> list[str]:
    return ["--root", str(root), "--seq", seq, "--camera", str(camera), "--depth", depth, "--max-frames", str(frames),
            "--threads", str(threads), "--no-progress", f"ba.enabled={str(ba).lower()}"]


def vo_run_in_process(argv: list[str], out: Path) -> tuple[float, dict]:
    """``vo-run ARGV --out OUT`` in this process (``vo.cli.run.main``): (wall seconds, its run.json)."""
    from vo.cli.run import main as vo_run_main

    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    with _quiet() as printed:
        code = vo_run_main([*argv, "--out", str(out)])
    wall = time.perf_counter() - start
    if code != 0:
        raise BenchError(f"vo-run {' '.join(argv)} exited {code}: {printed.getvalue().strip()[-300:]}")
    return wall, json.loads((out / "run.json").read_text())


def vo_run_child(argv: list[str], out: Path) -> tuple[float, dict]:
    """``vo-run ARGV --out OUT`` in a child process (its peak memory is then its own): (wall s, run.json)."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-c", "from vo.cli.entry_points import run; run()", *argv, "--out", str(out)]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, check=False)
    wall = time.perf_counter() - start
    if done.returncode != 0 or not (out / "run.json").is_file():
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        raise BenchError(f"vo-run {' '.join(argv)} exited {done.returncode}: {tail[:300]}")
    return wall, json.loads((out / "run.json").read_text())


def _run_figures(wall: float, info: dict) -> dict:
    """The figures of one vo-run's run.json that the page uses."""
    ev = info.get("evaluation") or {}
    n = int(info["num_frames"])
    timings = {k: float(v) for k, v in info["timings_s"].items()}
    return {"wall_s": wall, "frames": n, "tracked": n - int(info["num_failed_frames"]), "fps_loop": float(info["fps"]),
            "fps_wall": n / wall, "keyframes": info.get("num_keyframes"), "ate_sim3_m": ev.get("ate_rmse_m[sim3]"),
            "path_m": ev.get("gt_path_length_m"), "timings_s": timings, "peak_rss_mb": info.get("peak_rss_mb"),
            "working_size": info.get("working_size")}


# ---------------------------------------------------------------- 1. COLMAP


def colmap_available() -> str | None:
    """pycolmap's version, or None when it is not installed."""
    try:
        import pycolmap  # noqa: F401
    except ImportError:
        return None
    return _version("pycolmap") or "unknown"


def run_colmap(image_dir: Path, names: list[str], K: np.ndarray, work: Path, threads: int) -> dict:
    """pycolmap incremental SfM on ``names`` in ``image_dir``: SIFT, sequential matching, the pinhole
    intrinsics ``K`` (the project's convention: pixel centres at integer coordinates) fixed.

    COLMAP puts the first pixel's centre at (0.5, 0.5), so the principal point is passed shifted by
    half a pixel. Its default refuses an initial pair whose motion is more than 95 % along the
    viewing direction (``init_max_forward_motion``): on a forward drive it then finds no initial
    pair at all (seen on the real clip), so that limit is lifted (1.0). Returns the stage wall
    times and ``T_world_cam`` of each frame (by file stem) registered in the largest model.
    """
    import pycolmap

    pycolmap.logging.minloglevel = 2  # errors only: its progress log is long
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db = work / "database.db"
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{v:.10g}" for v in (K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5))
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = threads
    extraction.use_gpu = False
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.use_gpu = False
    mapping = pycolmap.IncrementalPipelineOptions()
    mapping.num_threads = threads
    mapping.random_seed = 0
    mapping.ba_refine_focal_length = False
    mapping.ba_refine_principal_point = False
    mapping.ba_refine_extra_params = False
    mapping.mapper.abs_pose_refine_focal_length = False
    mapping.mapper.abs_pose_refine_extra_params = False
    mapping.mapper.init_max_forward_motion = 1.0
    t0 = time.perf_counter()
    pycolmap.extract_features(db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    pycolmap.match_sequential(db, matching_options=matching, pairing_options=pycolmap.SequentialPairingOptions(),
                              device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    models = pycolmap.incremental_mapping(db, image_dir, work / "sparse", options=mapping)
    t3 = time.perf_counter()
    poses: dict[int, np.ndarray] = {}
    if models:
        best = max(models.values(), key=lambda r: r.num_reg_images())
        for image in best.images.values():
            cam_from_world = np.vstack([image.cam_from_world().matrix(), [0.0, 0.0, 0.0, 1.0]])
            poses[int(Path(image.name).stem)] = np.linalg.inv(cam_from_world)
    return {"extraction_s": t1 - t0, "matching_s": t2 - t1, "mapping_s": t3 - t2, "wall_s": t3 - t0,
            "models": len(models), "poses": poses}


def colmap_figures(gt: Trajectory, frame_ids: list[int], runs: list[dict]) -> dict:
    """ATE after Sim(3) of COLMAP's registered frames (``vo.eval``), counts and median times over ``runs``."""
    from vo.eval import evaluate_trajectory

    run = _median_run(runs, "wall_s")
    poses = run["poses"]
    ids = np.array(sorted(poses), dtype=np.int64)
    out = {"images": len(frame_ids), "frame_ids": frame_ids, "registered": len(ids), "models": run["models"],
           "unregistered_ids": [i for i in frame_ids if i not in poses], "ate_sim3_m": None, "path_m": None,
           "repeats": len(runs), **{k: _median([r[k] for r in runs]) for k in
                                    ("extraction_s", "matching_s", "mapping_s", "wall_s")}}
    out["fps"] = len(frame_ids) / out["wall_s"]
    if len(ids) >= 3:
        rows = np.searchsorted(gt.frame_ids, ids)
        est = Trajectory(np.stack([poses[i] for i in ids]), gt.timestamps[rows], ids)
        ev = evaluate_trajectory(gt, est, alignments=("sim3",)).to_dict()
        out["ate_sim3_m"], out["path_m"] = ev["ate_rmse_m[sim3]"], ev["gt_path_length_m"]
    else:
        out["note"] = f"COLMAP registered {len(ids)} frames: no trajectory to evaluate"
    return out


def _dataset_specs(ctx: Context) -> list[dict]:
    s = ctx.settings
    specs = [{"name": f"KITTI {REAL_SEQ} (real, camera {REAL_CAMERA})", "kind": "real", "root": ctx.kitti_root,
              "seq": REAL_SEQ, "camera": REAL_CAMERA, "frames": s.real_frames, "stride": s.colmap_stride}]
    for world in s.synth_worlds:
        root = ensure_world(ctx, world, s.synth_frames)
        specs.append({"name": f"vo-synth world {world}", "kind": "synthetic", "root": root, "seq": world, "camera": 2,
                      "frames": s.synth_frames, "stride": s.synth_colmap_stride})
    return specs


def section_colmap(ctx: Context) -> dict:
    """Section 1: COLMAP against vo-run on the real clip and the synthetic worlds."""
    from vo.data.kitti import KittiOdometrySequence

    s = ctx.settings
    version = colmap_available()
    datasets = []
    for spec in _dataset_specs(ctx):
        seq = KittiOdometrySequence(spec["root"], spec["seq"], camera=spec["camera"])
        n = len(seq) if spec["frames"] <= 0 else min(spec["frames"], len(seq))
        gt = Trajectory(seq.gt.T_world_cam[:n], seq.gt.timestamps[:n], seq.gt.frame_ids[:n])
        depths = ["model", "stereo"] + (["gt"] if (seq.seq_dir / f"depth_{spec['camera']}").is_dir() else [])
        rows = []
        for depth in depths:
            for ba in (False, True):
                argv = _run_argv(spec["root"], spec["seq"], spec["camera"], depth, n, ctx.threads, ba)
                runs = [_run_figures(*vo_run_in_process(argv, ctx.work / f"colmap_{spec['seq']}_{depth}_{ba}"))
                        for _ in range(s.repeats)]
                row = _median_run(runs, "wall_s") | {"depth": depth, "ba": ba, "repeats": len(runs),
                                                     "wall_s": _median([r["wall_s"] for r in runs])}
                row["fps_wall"] = row["frames"] / row["wall_s"]
                rows.append(row)
        entry = {k: spec[k] for k in ("name", "kind", "seq", "camera", "stride")} | {
            "root": str(spec["root"]), "frames": n, "path_m": gt.path_length(), "vo_run": rows, "colmap": None}
        if version is not None:
            names = [p.name for p in seq.image_paths[:n:spec["stride"]]]
            frame_ids = [int(Path(name).stem) for name in names]
            runs = [run_colmap(seq.image_paths[0].parent, names, seq.K_full, ctx.work / f"colmap_{spec['seq']}",
                               ctx.threads) for _ in range(s.repeats)]
            entry["colmap"] = colmap_figures(gt, frame_ids, runs)
        datasets.append(entry)
    return {"pycolmap": version, "datasets": datasets, "reference": COLMAP_REFERENCE, "threads": ctx.threads}


# ---------------------------------------------------------------- 2. DVO


def section_dvo(ctx: Context) -> dict:
    """Section 2: tools/bench_dvo.py's measurement, synthetic and TUM pairs."""
    import bench_dvo
    import open3d as o3d

    from vo.data.synth import ensure_sequence
    from vo.dvo import DvoConfig

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    s = ctx.settings
    config = DvoConfig()
    sets = []
    ensure_sequence(ctx.cache / f"dvo_{s.dvo_frames}", "00", frames=s.dvo_frames, progress=False)
    with _quiet():
        synth = bench_dvo.synthetic_pairs(ctx.cache / f"dvo_{s.dvo_frames}", s.dvo_frames, "00")
        sets.append({"name": "synthetic world 00 (ground-truth depth)"} | bench_dvo.bench("synthetic", synth,
                                                                                      s.dvo_repeats, config))
        tum = bench_dvo.tum_pairs((320, 240))
        if tum:
            sets.append({"name": "TUM fr1/xyz (Kinect depth)"} | bench_dvo.bench("tum", tum, s.dvo_repeats, config))
    return {"sets": sets, "repeats": s.dvo_repeats, "config": asdict(config)}


# ---------------------------------------------------------------- 3. depth inference


def section_depth(ctx: Context) -> dict:
    """Section 3: tools/bench_depth_inference.py's width table and the shipped ONNX file's variants."""
    import bench_depth_inference as bdi
    import torch

    from export.frames import load_frames
    from export.quantize import DEFAULT_INT8_SCHEME

    s = ctx.settings
    world = ensure_world(ctx, s.synth_worlds[0], s.synth_frames) / "sequences" / s.synth_worlds[0]
    args = bdi.build_parser().parse_args(
        ["--runs", str(s.depth_runs), "--warmup", str(s.depth_warmup), "--threads", str(ctx.threads),
         "--calib-count", str(s.depth_calib), "--frames", str(world), "--int8-schemes", DEFAULT_INT8_SCHEME])
    torch.set_num_threads(ctx.threads)
    frames = load_frames(args.frames, (bdi.TRAIN_HW[1], bdi.TRAIN_HW[0]), s.depth_calib + s.depth_eval, progress=False)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-depth-") as tmp, _quiet():
        for width in s.depth_widths:
            rows += bdi.bench_width(width, args, frames, {}, Path(tmp))["rows"]
        shipped = REPO / "vo" / "models" / "depth.onnx"
        variants = bdi.bench_int8_schemes(shipped, args, Path(tmp))
    for v in variants:
        v["path"] = Path(v["path"]).name if v["name"] != "fp32" else str(shipped.relative_to(REPO))
    return {"rows": rows, "shipped": variants, "frames": frames.source, "runs": s.depth_runs, "warmup": s.depth_warmup,
            "threads": ctx.threads, "int8_scheme": DEFAULT_INT8_SCHEME}


# ---------------------------------------------------------------- 4. vo-run end to end


def run_world(ctx: Context, frames: int) -> tuple[Path, str]:
    """The world along KITTI 00's ground truth with at least ``frames`` frames: bench_long.py's
    when it has rendered all of 00 (read only), else rendered into the cache."""
    from vo.data.synth.writer import is_complete, make_params

    poses = ctx.poses / f"{RUN_SEQ}.txt"
    if not poses.is_file():
        raise BenchError(f"{poses}: KITTI ground-truth trajectory not found")
    total = len(read_kitti(poses))
    if frames > total:
        raise BenchError(f"{frames} frames asked for; {poses} has {total}")
    if is_complete(LONG_CACHE, make_params(RUN_SEQ, frames=total, poses=poses)):
        return LONG_CACHE, f"bench_long.py's world along KITTI {RUN_SEQ} ({total} frames, {LONG_CACHE})"
    if frames == total:
        root = ensure_world(ctx, RUN_SEQ, total, poses=poses)
    else:  # the first poses only: a longer rendering starts with the same frames
        trimmed = ctx.cache / f"kitti{RUN_SEQ}_first{frames}.txt"
        if not trimmed.is_file():
            trimmed.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_text(trimmed, "".join(poses.read_text().splitlines(keepends=True)[:frames]))
        root = ensure_world(ctx, RUN_SEQ, frames, poses=trimmed)
    return root, f"a vo-synth world along the first {frames} poses of KITTI {RUN_SEQ} ({root})"


def section_run(ctx: Context) -> dict:
    """Section 4: vo-run with the shipped model and the default config (the bundle adjustment as
    ``vo/configs/default.yaml`` sets it: what a user gets), each run its own process, at each length."""
    from vo.run_config import RunConfig

    s = ctx.settings
    root, world = run_world(ctx, max(s.run_lengths))
    ba = RunConfig().ba.enabled
    rows = []
    for n in s.run_lengths:
        argv = _run_argv(root, RUN_SEQ, 2, "model", n, ctx.threads, ba)
        runs = [_run_figures(*vo_run_child(argv, ctx.work / f"run_{n}")) for _ in range(s.repeats)]
        row = _median_run(runs, "fps_loop") | {"repeats": len(runs)}
        for key in ("fps_loop", "fps_wall", "wall_s", "peak_rss_mb"):
            row[key] = _median([r[key] for r in runs])
        row["ms_per_frame"] = {k: 1e3 * v / row["frames"] for k, v in row["timings_s"].items()}
        row["fps_per_stage"] = {k: row["frames"] / v for k, v in row["timings_s"].items() if k in STAGES and v > 0}
        rows.append(row)
    return {"world": world, "runs": rows, "depth": "model (vo/models/depth.onnx)", "threads": ctx.threads, "ba": ba}


# ---------------------------------------------------------------- 5. training step


class StepClock:
    """Where one training step's wall time goes, from module and autograd hooks.

    Forward: each module's call, pre- to post-hook. Backward: from the moment the gradient reaches
    a module's output (all of it) to the moment it has reached everything it flows into (the
    parameters of a network, DDVO's inverse-depth input). The autograd engine runs the nodes of
    later operations first, so these spans hold that module's own backward work (approximately:
    other work may slip in between).
    """

    def __init__(self, depth_net: Any, strategy: Any) -> None:
        self.forward: dict[str, float] = {}
        self.marks: dict[str, float] = {}
        self._open: dict[str, float] = {}
        self._time_forward(depth_net, "depth_net")
        self._time_forward(strategy, "pose_module")
        if strategy.pose_net is not None:
            self._time_forward(strategy.pose_net, "pose_cnn")
            for p in (p for p in strategy.pose_net.parameters() if p.requires_grad):
                p.register_post_accumulate_grad_hook(lambda _p: self._mark("pose_bwd_end"))
        for p in depth_net.parameters():
            p.register_post_accumulate_grad_hook(lambda _p: self._mark("depth_bwd_end"))
        depth_net.register_forward_hook(self._watch_outputs("depth_bwd_start"))
        strategy.register_forward_hook(self._watch_outputs("pose_bwd_start"))
        strategy.register_forward_pre_hook(self._watch_depth_input)

    def reset(self) -> None:
        self.forward.clear()
        self.marks.clear()

    def _mark(self, key: str) -> None:
        self.marks[key] = time.perf_counter()

    def _time_forward(self, module: Any, name: str) -> None:
        def pre(_m: Any, _args: Any) -> None:
            self._open[name] = time.perf_counter()

        def post(_m: Any, _args: Any, _out: Any) -> None:
            self.forward[name] = self.forward.get(name, 0.0) + time.perf_counter() - self._open.pop(name)

        module.register_forward_pre_hook(pre)
        module.register_forward_hook(post)

    def _watch_outputs(self, key: str) -> Callable[[Any, Any, Any], None]:
        def hook(_m: Any, _args: Any, out: Any) -> None:
            for t in out if isinstance(out, list | tuple) else [out]:
                if getattr(t, "requires_grad", False):
                    t.register_hook(lambda _g: self._mark(key))
        return hook

    def _watch_depth_input(self, _m: Any, args: tuple) -> tuple:
        """DDVO's inverse-depth input through a view of its own, whose gradient comes from DDVO only."""
        images, K, inv_depth_ref = args
        if not inv_depth_ref.requires_grad:
            return args
        view = inv_depth_ref.view_as(inv_depth_ref)
        view.register_hook(lambda _g: self._mark("pose_bwd_end"))
        return images, K, view

    def split_ms(self, pose: str) -> dict[str, float]:
        """Milliseconds of the Depth-CNN, the Pose-CNN and DDVO (forward + backward) in the last step."""
        m = self.marks

        def span(start: str, end: str) -> float:
            return max(0.0, m[end] - m[start]) if start in m and end in m else 0.0

        depth = self.forward.get("depth_net", 0.0) + span("depth_bwd_start", "depth_bwd_end")
        pose_cnn_fwd = self.forward.get("pose_cnn", 0.0)
        module = self.forward.get("pose_module", 0.0) + span("pose_bwd_start", "pose_bwd_end")
        if pose == "posecnn":
            pose_cnn, ddvo = module, 0.0
        else:
            pose_cnn, ddvo = pose_cnn_fwd, module - pose_cnn_fwd
        return {"depth_net_ms": 1e3 * depth, "pose_cnn_ms": 1e3 * pose_cnn, "ddvo_ms": 1e3 * ddvo}


def training_batch(root: Path, seq: str, batch: int, size: tuple[int, int]) -> Any:
    """``batch`` triplets of consecutive frames of a synthetic world at ``size`` (width, height)."""
    import cv2
    import torch

    from training.batch import TripletBatch
    from vo.data.kitti import KittiOdometrySequence
    from vo.geometry import resize_intrinsics

    seq_ = KittiOdometrySequence(root, seq, camera=2)
    if len(seq_) < batch + 2:
        raise BenchError(f"a batch of {batch} triplets needs {batch + 2} frames; {root} has {len(seq_)}")
    frames = [seq_[i] for i in range(batch + 2)]
    native = (frames[0].image.shape[1], frames[0].image.shape[0])
    images = np.stack([[cv2.resize(frames[i + k].image, size, interpolation=cv2.INTER_AREA) for k in range(3)]
                       for i in range(batch)]).astype(np.float32) / 255.0
    K = resize_intrinsics(frames[0].K, native, size).astype(np.float32)
    return TripletBatch(torch.from_numpy(images).permute(0, 1, 4, 2, 3).contiguous(),
                        torch.from_numpy(np.repeat(K[None], batch, axis=0)))


def train_step_figures(config: str, batch_size: int, ctx: Context) -> dict:
    """Samples/s and the time split of the training steps of ``training/configs/CONFIG.yaml``.

    The step is the trainer's: ``compute_losses``, the scale anchor, ``backward``, Adam. The
    networks start from seeded random weights (a hybrid run starts from a posecnn checkpoint; its
    Pose-CNN is frozen either way, so the cost is the same).
    """
    import torch

    from training.config import load_train_config
    from training.model import build_strategy, compute_losses
    from training.nets.depth import DepthNet
    from training.nets.pose import PoseNet

    s = ctx.settings
    overrides = [] if s.train_width is None else [f"model.width={s.train_width}", f"model.pose_width={s.train_width}"]
    if s.train_size is not None:
        overrides += [f"data.width={s.train_size[0]}", f"data.height={s.train_size[1]}"]
    cfg = load_train_config(REPO / "training" / "configs" / f"{config}.yaml", overrides)
    m = cfg.model
    torch.manual_seed(0)
    depth_net = DepthNet(width=m.width)
    pose_net = PoseNet(width=m.pose_width) if m.pose in ("posecnn", "hybrid") else None
    strategy = build_strategy(m.pose, pose_net=pose_net, ddvo=m.ddvo)
    if m.freeze_pose_net and pose_net is not None:
        pose_net.requires_grad_(False)
    depth_net.train()
    strategy.train()
    params = [p for p in depth_net.parameters() if p.requires_grad] + strategy.trainable_parameters()
    optimizer = torch.optim.Adam(params, lr=cfg.optim.lr, betas=tuple(cfg.optim.betas))
    size = (cfg.data.width, cfg.data.height)
    root = ensure_world(ctx, s.synth_worlds[0], max(s.synth_frames, batch_size + 2))
    batch = training_batch(root, s.synth_worlds[0], batch_size, size)
    clock = StepClock(depth_net, strategy)
    steps = []
    for step in range(1 + s.train_steps):  # the first step (allocations, first-call dispatch) is not timed
        clock.reset()
        start = time.perf_counter()
        out = compute_losses(batch, depth_net, strategy, cfg.loss)
        objective = out.total + cfg.optim.scale_anchor_weight * out.scale_anchor
        optimizer.zero_grad(set_to_none=True)
        objective.backward()
        optimizer.step()
        total = time.perf_counter() - start
        if step:
            steps.append({"step_ms": 1e3 * total, **clock.split_ms(m.pose)})
    row = {k: _median([st[k] for st in steps]) for k in steps[0]}
    row["other_ms"] = max(0.0, row["step_ms"] - row["depth_net_ms"] - row["pose_cnn_ms"] - row["ddvo_ms"])
    return {"config": config, "pose": m.pose, "batch": batch_size, "width": m.width, "pose_width": m.pose_width,
            "size": f"{size[0]}x{size[1]}", "ddvo_levels": m.ddvo.levels if m.pose != "posecnn" else None,
            "steps": len(steps), "samples_per_s": batch_size / (row["step_ms"] / 1e3), **row}


def section_train(ctx: Context) -> dict:
    """Section 5: training steps of the three configs at each batch size."""
    import torch

    torch.set_num_threads(ctx.threads)
    torch.set_flush_denormal(True)  # the trainer's default on CPU (schedule.flush_denormal)
    rows = [train_step_figures(config, batch, ctx) for config in ("posecnn", "ddvo", "hybrid")
            for batch in ctx.settings.train_batches]
    return {"rows": rows, "threads": ctx.threads, "images": f"vo-synth world {ctx.settings.synth_worlds[0]}"}


# ---------------------------------------------------------------- 6. pose graph


def section_graph(ctx: Context) -> dict:
    """Section 6: bench_run.graph_scaling along KITTI 00's ground truth at each length."""
    import bench_run

    gt = read_kitti(ctx.poses / f"{RUN_SEQ}.txt").T_world_cam
    rows = []
    for n in ctx.settings.graph_lengths:
        runs = [bench_run.graph_scaling(n, ctx.settings.graph_window, gt) for _ in range(ctx.settings.repeats)]
        rows.append({k: _median([r[k] for r in runs]) for k in runs[0]} | {"frames": n, "repeats": len(runs)})
    return {"rows": rows, "window": ctx.settings.graph_window, "trajectory": f"KITTI {RUN_SEQ} ground truth"}


SECTION_FUNCTIONS: dict[str, Callable[[Context], dict]] = {
    "colmap": section_colmap, "dvo": section_dvo, "depth": section_depth, "run": section_run,
    "train": section_train, "graph": section_graph,
}


# ---------------------------------------------------------------- targets


def _fmt(value: float | None, spec: str = ".3g") -> str:
    return "-" if value is None else format(value, spec)


def _stage_lines(ms_per_frame: dict[str, float]) -> str:
    parts = sorted(((k, v) for k, v in ms_per_frame.items() if k in STAGES and v > 0), key=lambda kv: -kv[1])
    return ", ".join(f"{k} {v:.1f} ms/frame" for k, v in parts)


def _section_figures(doc: dict, name: str) -> dict | None:
    sec = doc.get("sections", {}).get(name)
    return sec["figures"] if sec and sec.get("status") == "ok" else None


def _target(doc: dict, section: str, text: str) -> tuple[dict, dict | None]:
    """A target's record, not measured until its check says otherwise, and its section's figures
    (None when the section did not run or failed)."""
    return {"target": text, "status": "not measured"}, _section_figures(doc, section)


def target_fps(doc: dict) -> dict:
    """End to end with learned depth at least 20 frames/s at 416x128 (section 4, every length)."""
    t, fig = _target(doc, "run", f"vo-run end to end with the shipped model at least {TARGET_FPS:g} frames/s at 416x128 "
                   f"on {os.cpu_count()} cores")
    if not fig:
        return t
    runs = fig["runs"]
    slowest = min(runs, key=lambda r: r["fps_loop"])
    t["status"] = "met" if slowest["fps_loop"] >= TARGET_FPS else "not met"
    t["figures"] = ", ".join(f"{r['fps_loop']:.1f} frames/s at {r['frames']} frames" for r in runs)
    if t["status"] == "not met":
        budget = 1e3 / TARGET_FPS
        ms = {k: v for k, v in slowest["ms_per_frame"].items() if k in STAGES}
        beside = {k: ms.pop(k) for k in BESIDE_LOOP if "wait" in ms and k in ms}
        total = sum(ms.values())
        gap = total - budget
        top, top_ms = max(ms.items(), key=lambda kv: kv[1])
        t["where_time_goes"] = f"{slowest['frames']}-frame run: {_stage_lines(ms)} (run.json timings_s)"
        if beside:
            t["where_time_goes"] += f"; beside the loop in its worker thread: {_stage_lines(beside)}"
        if top_ms > gap:
            how = (f"{top}, the largest stage, from {top_ms:.1f} to {top_ms - gap:.1f} ms/frame "
                   f"({top_ms / (top_ms - gap):.2f}x faster) with the others as they are")
        else:
            how = (f"more than the largest stage ({top}, {top_ms:.1f} ms/frame) takes: every stage "
                   f"{total / budget:.2f}x faster")
        t["would_close"] = f"the loop needs {budget:.0f} ms/frame and takes {total:.1f}: {gap:.1f} ms/frame less, e.g. {how}"
        t["would_close"] += _shared_note(doc, "run")
    return t


def _shared_note(doc: dict, section: str) -> str:
    """A warning when other processes took a share of the cores while ``section`` was measured."""
    other = (doc["sections"][section].get("load") or {}).get("other_cores")
    if other is None or other <= SHARED_CORES:
        return ""
    return (f" (measured while other processes used {other:.2f} cores: measure again on a free machine "
            "before acting on it)")


def target_colmap(doc: dict) -> dict:
    """On the real clip, vo-run's ATE within 2x of COLMAP's at 50x its speed or more (any variant)."""
    t, fig = _target(doc, "colmap", f"real clip {REAL_SEQ}: vo-run's ATE after Sim(3) within {TARGET_ATE_FACTOR:g}x of COLMAP's, "
                   f"at {TARGET_SPEED_FACTOR:g}x COLMAP's frames/s or more")
    if not fig:
        return t
    real = next((d for d in fig["datasets"] if d["kind"] == "real"), None)
    if real is None or real["colmap"] is None:
        t["figures"] = "pycolmap is not installed: COLMAP was not run" if not fig.get("pycolmap") else "no real clip"
        return t
    col = real["colmap"]
    if col["ate_sim3_m"] is None:
        t["figures"] = col.get("note", "COLMAP gave no trajectory")
        return t
    lines, met = [], []
    for r in real["vo_run"]:
        if r["ate_sim3_m"] is None:
            continue
        ate_ratio, speed = r["ate_sim3_m"] / col["ate_sim3_m"], r["fps_wall"] / col["fps"]
        ok = ate_ratio <= TARGET_ATE_FACTOR and speed >= TARGET_SPEED_FACTOR
        label = f"{r['depth']} BA {'on' if r['ba'] else 'off'}"
        lines.append(f"{label}: ATE {ate_ratio:.2f}x COLMAP's, {speed:.1f}x its speed")
        if ok:
            met.append(label)
    t["status"] = "met" if met else "not met"
    t["figures"] = (f"COLMAP ATE {col['ate_sim3_m']:.4f} m, {col['fps']:.2f} frames/s; " + "; ".join(lines)
                    + (f" (met by {', '.join(met)})" if met else ""))
    evaluated = [r for r in real["vo_run"] if r["ate_sim3_m"] is not None]
    if not met and evaluated:
        # the variant closest to the target: the fastest of those within the ATE bound, else the most accurate
        accurate = [r for r in evaluated if r["ate_sim3_m"] <= TARGET_ATE_FACTOR * col["ate_sim3_m"]]
        best = max(accurate, key=lambda r: r["fps_wall"]) if accurate else min(evaluated, key=lambda r: r["ate_sim3_m"])
        need_wall = real["frames"] / (TARGET_SPEED_FACTOR * col["fps"])
        stages = ", ".join(f"{k} {v:.2f} s" for k, v in sorted(best["timings_s"].items(), key=lambda kv: -kv[1])
                           if k != "total" and v > 0.005)
        which = "fastest within the ATE bound" if accurate else "most accurate"
        t["where_time_goes"] = (f"{which} vo-run ({best['depth']}, BA {'on' if best['ba'] else 'off'}): "
                                f"{best['wall_s']:.2f} s wall for {best['frames']} frames; {stages}")
        gaps = []
        if not accurate:
            gaps.append(f"its ATE {best['ate_sim3_m']:.4f} m must fall to {TARGET_ATE_FACTOR * col['ate_sim3_m']:.4f} m "
                        f"(the depth source sets it: compare the depth rows of section 1)")
        if best["wall_s"] > need_wall:
            gaps.append(f"its wall time must fall to {need_wall:.2f} s ({real['frames']} frames at "
                        f"{TARGET_SPEED_FACTOR * col['fps']:.1f} frames/s), from {best['wall_s']:.2f} s")
        t["would_close"] = "; ".join(gaps) + _shared_note(doc, "colmap")
    return t


def target_dvo(doc: dict) -> dict:
    """DVO at least 4x faster than Open3D (default setting) at equal or better accuracy, on every pair set."""
    t, fig = _target(doc, "dvo", f"DVO at least {TARGET_DVO_SPEEDUP:g}x faster than Open3D ({O3D_DEFAULT}) at equal or better "
                   "translation accuracy, on the same pairs")
    if not fig:
        return t
    lines, misses = [], []
    for st in fig["sets"]:
        if O3D_DEFAULT not in st.get("ratios", {}):
            continue
        speed = st["ratios"][O3D_DEFAULT]["wall"]
        dvo_err = st["dvo_on_common_pairs"]["t_err_mean_mm"]
        o3d_err = st["methods"][O3D_DEFAULT]["t_err_mean_mm"]
        ok = speed >= TARGET_DVO_SPEEDUP and dvo_err <= o3d_err
        lines.append(f"{st['name']}: {speed:.1f}x faster, {dvo_err:.2f} vs {o3d_err:.2f} mm ({'met' if ok else 'not met'})")
        if not ok:
            misses.append((st, speed, dvo_err, o3d_err))
    if not lines:
        return t
    t["status"] = "met" if not misses else "not met"
    t["figures"] = "; ".join(lines)
    if misses:
        where, close = [], []
        for st, speed, dvo_err, o3d_err in misses:
            where.append(f"{st['name']}: DVO {st['methods']['dvo']['ms']:.2f} ms/pair, Open3D "
                         f"{st['methods'][O3D_DEFAULT]['ms']:.2f} ms/pair")
            if speed < TARGET_DVO_SPEEDUP:
                close.append(f"{st['name']}: DVO needs {st['methods'][O3D_DEFAULT]['ms'] / TARGET_DVO_SPEEDUP:.2f} ms/pair "
                             "(fewer pixels per level, tracking.dvo.pixel_fraction, or fewer levels)")
            if dvo_err > o3d_err:
                close.append(f"{st['name']}: DVO's translation error {dvo_err:.2f} mm must fall to {o3d_err:.2f} mm")
        t["where_time_goes"] = "; ".join(where)
        t["would_close"] = "; ".join(close) + (_shared_note(doc, "dvo") if any(m[1] < TARGET_DVO_SPEEDUP
                                                                              for m in misses) else "")
    return t


def target_memory(doc: dict) -> dict:
    """Peak RSS within 100 MB from the shortest to the longest run of section 4."""
    t, fig = _target(doc, "run", f"memory flat in sequence length: peak RSS within {TARGET_RSS_FLAT_MB:g} MB from the shortest "
                   "to the longest run")
    if not fig or len(fig["runs"]) < 2 or any(r["peak_rss_mb"] is None for r in fig["runs"]):
        return t
    short, long_ = fig["runs"][0], fig["runs"][-1]
    growth = long_["peak_rss_mb"] - short["peak_rss_mb"]
    t["status"] = "met" if growth <= TARGET_RSS_FLAT_MB else "not met"
    t["figures"] = (", ".join(f"{r['peak_rss_mb']:.0f} MB at {r['frames']} frames" for r in fig["runs"])
                    + f" (growth {growth:+.0f} MB)")
    if t["status"] == "not met":
        per_k = 1e3 * growth / max(1, long_["frames"] - short["frames"])
        t["where_time_goes"] = f"{per_k:.1f} MB per 1000 frames"
        t["would_close"] = ("bound what grows with the frame count (per-frame records, the map "
                            "(map.max_points), the pose graph's batch factors)")
    return t


def evaluate_targets(doc: dict) -> list[dict]:
    """Each target, met or not, from the figures in ``doc``."""
    return [target_fps(doc), target_colmap(doc), target_dvo(doc), target_memory(doc)]


# ---------------------------------------------------------------- the page


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def _load_text(load: dict | None) -> str:
    if not load:
        return ""
    other = load.get("other_cores")
    return (f"{load['wall_s']:.0f} s wall, {load['cpu_s']:.0f} s CPU; load average {load['load_start']:.1f} -> "
            f"{load['load_end']:.1f}" + ("" if other is None else f"; other processes used {other:.2f} cores"))


def page_colmap(fig: dict) -> list[str]:
    out = []
    if not fig["pycolmap"]:
        out += ["**pycolmap is not installed: COLMAP was not run.** Install the benchmark extra "
                "(`pip install -e \".[bench]\"`, pycolmap 4.2.1) and run this section again "
                "(`--resume` keeps the other sections). The vo-run rows below were measured.", ""]
    else:
        out += [f"pycolmap {fig['pycolmap']}, {fig['threads']} threads: SIFT (CPU), sequential matching (overlap 10, "
                "quadratic), incremental mapping with the pinhole intrinsics fixed and `init_max_forward_motion` 1.0 "
                "(its default 0.95 finds no initial pair on a forward drive). ATE after Sim(3) by `vo.eval` over the "
                "frames registered in COLMAP's largest model; vo-run's over all its frames. frames/s = frames given "
                "/ wall time (COLMAP: extraction + matching + mapping; vo-run: the whole command in this process, "
                "model loading and output included; `loop` = run.json's fps).", ""]
    rows = []
    for d in fig["datasets"]:
        c = d["colmap"]
        if c is not None:
            kept = f"{c['registered']}/{c['images']}" + (f" (not registered: {c['unregistered_ids']})"
                                                         if c["unregistered_ids"] else "")
            stride = f", every {d['stride']}th frame" if d["stride"] > 1 else ""
            rows.append([d["name"], f"COLMAP{stride}", _fmt(c["ate_sim3_m"], ".4f"), kept, f"{c['wall_s']:.1f}",
                         f"{c['fps']:.2f}", f"extraction {c['extraction_s']:.1f} s, matching {c['matching_s']:.1f} s, "
                         f"mapping {c['mapping_s']:.1f} s" + (f"; {c['note']}" if c.get("note") else "")])
        for r in d["vo_run"]:
            rows.append([d["name"], f"vo-run {r['depth']}, BA {'on' if r['ba'] else 'off'}", _fmt(r["ate_sim3_m"], ".4f"),
                         f"{r['tracked']}/{r['frames']} tracked", f"{r['wall_s']:.1f}",
                         f"{r['fps_wall']:.1f} (loop {r['fps_loop']:.1f})", _stage_lines(
                             {k: 1e3 * v / r["frames"] for k, v in r["timings_s"].items()})])
    out += _table(["sequence", "method", "ATE Sim(3) m", "frames registered / tracked", "wall s", "frames/s", "time"],
                  rows)
    paths = "; ".join(f"{d['name']}: {d['frames']} frames, {d['path_m']:.1f} m" for d in fig["datasets"])
    ref = fig["reference"]
    out += ["", f"Paths: {paths}.", "", f"For orientation only (measured earlier, not in this run): COLMAP on the real "
            f"clip {REAL_SEQ}, {ref['cores']} cores: ATE {ref['ate_sim3_m']} m over {ref['path_m']} m, "
            f"{ref['registered']}/{ref['frames']} frames registered, {ref['wall_s']} s (extraction "
            f"{ref['extraction_s']:g} s, matching {ref['matching_s']:g} s, mapping {ref['mapping_s']:g} s)."]
    return out


def page_dvo(fig: dict) -> list[str]:
    out = [f"`tools/bench_dvo.py`'s protocol: both methods from the identity with the reference depth (Open3D also "
           f"the current one); ms per pair the median of {fig['repeats']} repeat(s) (DVO includes its per-reference "
           "precomputation); errors against ground truth, mean over the pairs each ran (the target compares DVO's and "
           "Open3D's on the same pairs). Speed-up: Open3D's median ms over DVO's on the pairs both ran.",
           ""]
    rows = []
    for st in fig["sets"]:
        for key, m in st["methods"].items():
            ratio = st["ratios"].get(key)
            rows.append([st["name"], f"{m['pairs']} at {st['size']}", key, f"{m['ms']:.2f}", f"{m['cpu_ms']:.2f}",
                         f"{m['t_err_mean_mm']:.2f}", f"{m['r_err_mean_deg']:.4f}",
                         f"{ratio['wall']:.1f}x" if ratio else "-"])
    return out + _table(["pairs", "count", "method", "ms/pair", "CPU ms", "t_err mean mm", "r_err mean deg",
                         "DVO's speed-up"], rows)


def page_depth(fig: dict) -> list[str]:
    out = [f"Batch 1, {fig['threads']} threads, median of {fig['runs']} round(s) after {fig['warmup']} warm-up "
           "round(s) (each round runs every variant once); random weights (seed 0: speed does not depend on them, "
           "so the d% columns, abs rel of the variant's depth against fp32's after median scaling on frames of "
           f"{fig['frames']} not used for int8 calibration ({fig['int8_scheme']}), say little: an untrained "
           "network's depth hardly varies; the shipped model's change below is the one that counts).", ""]
    rows = [[f"{r['width']:.2f}", f"{r['params_m']:.2f} M", r["size"], f"{r['torch_ms']:.1f}", f"{r['fp32_ms']:.1f}",
             f"{r['fp16_ms']:.1f}", f"{r['int8_ms']:.1f}", f"{r['torch_ms'] / r['fp32_ms']:.2f}x",
             f"{1e3 / min(r['fp32_ms'], r['fp16_ms'], r['int8_ms']):.1f}",
             f"{100 * r['fp16_abs_rel_vs_fp32']:.2f} / {100 * r['int8_abs_rel_vs_fp32']:.2f}"] for r in fig["rows"]]
    out += _table(["width", "params", "size", "torch ms", "ort fp32 ms", "ort fp16 ms", "ort int8 ms",
                   "torch / fp32", "best frames/s", "fp16 / int8 d%"], rows)
    out += ["", "The shipped model (`vo/models/depth.onnx`, trained weights) at its input size, as vo-run runs it:", ""]
    out += _table(["variant", "MB", "ms/frame", "abs rel change vs fp32"],
                  [[v["name"], f"{v['size_mb']:.1f}", f"{v['ms_per_frame']:.2f}", f"{100 * v['abs_rel_vs_fp32']:.2f} %"]
                   for v in fig["shipped"]])
    return out


def page_run(fig: dict) -> list[str]:
    ba = {True: "on", False: "off"}.get(fig.get("ba"), "off, not recorded")
    out = [f"`vo-run --depth model` (default config; bundle adjustment {ba}) on {fig['world']}, {fig['threads']} "
           "threads, each run in a child process; frames/s "
           "of the loop (run.json `fps`) and of the stages (frames / the stage's seconds); peak RSS from run.json "
           "`peak_rss_mb` (VmHWM of that process).", ""]
    rows = [[str(r["frames"]), f"{r['fps_loop']:.1f}", f"{r['fps_wall']:.1f}",
             ", ".join(f"{k} {v:.0f}" for k, v in r["fps_per_stage"].items()), _stage_lines(r["ms_per_frame"]),
             _fmt(r["peak_rss_mb"], ".0f"), _fmt(r["ate_sim3_m"], ".3f")] for r in fig["runs"]]
    return out + _table(["frames", "frames/s (loop)", "frames/s (wall)", "frames/s per stage", "ms/frame per stage",
                         "peak RSS MB", "ATE Sim(3) m"], rows)


def page_train(fig: dict) -> list[str]:
    out = [f"One step = the trainer's (`compute_losses`, scale anchor, backward, Adam), {fig['threads']} threads, "
           f"images from {fig['images']}, seeded random weights; median over the timed steps after one untimed. "
           "Split by hooks (`StepClock`): Depth-CNN and Pose-CNN (the networks) and DDVO, each forward + backward; "
           "other = losses, warping, optimiser.", ""]
    rows = []
    for r in fig["rows"]:
        net = r["depth_net_ms"] + r["pose_cnn_ms"]
        rows.append([r["config"], str(r["batch"]), f"{r['width']:g}", r["size"], f"{r['step_ms']:.0f}",
                     f"{r['samples_per_s']:.2f}", f"{net:.0f} ({100 * net / r['step_ms']:.0f} %)",
                     f"{r['ddvo_ms']:.0f} ({100 * r['ddvo_ms'] / r['step_ms']:.0f} %)",
                     f"{r['other_ms']:.0f} ({100 * r['other_ms'] / r['step_ms']:.0f} %)"])
    return out + _table(["config", "batch", "width", "size", "ms/step", "samples/s", "networks ms", "DDVO ms",
                         "other ms"], rows)


def page_graph(fig: dict) -> list[str]:
    w = fig["window"]
    out = [f"`vo.graph.PoseGraph` as the tracker drives it (a keyframe every 2nd frame, two measurements per frame), "
           f"noisy measurements along {fig['trajectory']}; process CPU ms per frame (add + update + estimate), "
           "median over frames; final batch solve over every factor.", ""]
    rows = [[str(r["frames"]), f"{r['median_ms']:.2f}", f"{r['first_ms']:.2f}", f"{r['last_ms']:.2f}",
             f"{r['final_batch_ms']:.0f}"] for r in fig["rows"]]
    return out + _table(["frames", "update ms/frame", f"frames {w}-{2 * w}", f"last {w}", "final batch ms"], rows)


PAGES: dict[str, Callable[[dict], list[str]]] = {
    "colmap": page_colmap, "dvo": page_dvo, "depth": page_depth, "run": page_run, "train": page_train,
    "graph": page_graph,
}


def render_page(doc: dict) -> str:
    """The Markdown page of ``doc`` (the JSON document), whatever sections it holds so far."""
    mach, s = doc["machine"], doc["settings"]
    load = doc.get("load") or {}
    packages = ", ".join(f"{k} {v}" for k, v in sorted(mach["packages"].items()))
    lines = ["# Benchmarks", "",
             f"Written by `python tools/bench.py{'' if s['name'] == 'full' else ' --' + s['name']}` "
             "(its docstring gives the protocol of every section); the figures are also in the JSON file beside "
             "this page. Every figure is a median over repeats; every comparison a ratio from this run.", ""]
    if s["name"] != "full":
        lines += [f"**This is a --{s['name']} run**: small sizes and few repeats, a check that every section "
                  "works; its figures and target verdicts are indications only.", ""]
    lines += [f"- Machine: {mach['cpu_line']}", f"- Python {mach['python']} on {mach['platform']}",
              f"- Libraries: {packages}", f"- Git revision: {mach['git_revision']}",
              f"- Run: started {doc['started']}" + (f", {_load_text(load)}" if load else "")]
    other = [sec["load"]["other_cores"] for sec in doc["sections"].values()
             if sec.get("load") and sec["load"].get("other_cores") is not None]
    if (max(other, default=0.0) > SHARED_CORES) or (not other and load.get("load_start", 0.0) > 0.5):
        lines += [f"- **Measured on a shared machine**: other processes used up to {max(other, default=0.0):.2f} of "
                  f"{mach['cpu']['cores']} cores during a section (from /proc/stat minus this benchmark's own CPU "
                  "time; load average above). Timings are what the machine gave then; the ratios within one "
                  "section are the comparable figures. torch's multi-threaded figures (sections 3 and 5) suffer "
                  "most: its OpenMP threads wait for each other while another process holds a core (`--threads 1` "
                  "gives the single-core cost)."]
    lines += ["", "## Targets", ""]
    for t in doc.get("targets", []):
        lines.append(f"- **{t['status']}**: {t['target']}." + (f" {t['figures']}." if t.get("figures") else ""))
        if t.get("where_time_goes"):
            lines.append(f"  - where the time goes: {t['where_time_goes']}.")
        if t.get("would_close"):
            lines.append(f"  - what would close it: {t['would_close']}.")
    for name in SECTIONS:
        sec = doc["sections"].get(name)
        lines += ["", f"## {TITLES[name]}", ""]
        if sec is None:
            lines.append("Not run (not among `--sections`, or the run was interrupted before it).")
            continue
        if sec["status"] == "failed":
            lines += [f"**Failed**: `{sec['error']}`", "", "```", sec.get("traceback", "").rstrip(), "```"]
        else:
            lines += PAGES[name](sec["figures"])
        lines += ["", f"_{_load_text(sec.get('load'))}; measured at {sec['measured_at']}, revision "
                  f"{sec['git_revision']}._"]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- driver


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench.py", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    size = p.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true",
                      help="a small version of every section (under 5 minutes on 2 free cores); the page says so")
    size.add_argument("--tiny", action="store_true",
                      help="smaller than --quick (the test suite's setting): every section runs, its figures mean little")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "BENCHMARKS.md",
                   help="the Markdown page to write (default docs/BENCHMARKS.md)")
    p.add_argument("--json", type=Path, help="the JSON file of every figure (default: --out with .json)")
    p.add_argument("--resume", action="store_true",
                   help="keep the sections --json already holds (done, same preset) and run only the others "
                        "(failed or missing ones); without it every section is run again")
    p.add_argument("--sections", nargs="+", choices=SECTIONS, default=list(SECTIONS), metavar="NAME",
                   help=f"run only these sections ({', '.join(SECTIONS)}; default all); others already in --json are kept")
    p.add_argument("--repeats", type=int, help="repeats of every timed whole run (default: the preset's: full 3, quick 1)")
    p.add_argument("--cache", type=Path, default=DEFAULT_CACHE,
                   help=f"where synthetic worlds are rendered once and kept (default {DEFAULT_CACHE})")
    p.add_argument("--work", type=Path,
                   help="where the runs' output folders go (default: a temporary folder, removed at the end)")
    p.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                   else os.cpu_count(), help="threads for every library (default: the cores this process may use)")
    p.add_argument("--kitti-root", type=Path, default=KITTI_ROOT,
                   help="KITTI odometry root holding the real clip 06 (default ../shared/data/kitti)")
    p.add_argument("--poses", type=Path, default=GT_POSES,
                   help="folder of KITTI ground-truth trajectories NN.txt (default ../shared/data/kitti_gt_poses)")
    return p


def _read_doc(path: Path) -> dict | None:
    """The JSON document of an earlier run, or None (no file, or not this benchmark's)."""
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError:
        return None
    return doc if isinstance(doc, dict) and doc.get("benchmark") == "tools/bench.py" else None


def save(doc: dict, json_path: Path, page_path: Path) -> None:
    """The JSON and the page as they are now (atomically: an interrupted write leaves the previous ones)."""
    doc["targets"] = evaluate_targets(doc)
    atomic_write_text(json_path, json.dumps(doc, indent=1, default=float) + "\n")
    atomic_write_text(page_path, render_page(doc))


def run_section(name: str, ctx: Context) -> dict:
    """One section's record: its figures, or the error that stopped it; its time and the machine's load."""
    meter = LoadMeter()
    record: dict[str, Any] = {"measured_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                              "git_revision": git_revision(REPO)}
    try:
        record["figures"] = SECTION_FUNCTIONS[name](ctx)
        record["status"] = "ok"
    except Exception as exc:  # recorded in the section; the run goes on
        record["status"] = "failed"
        record["error"] = f"{type(exc).__name__}: {exc}"
        record["traceback"] = "".join(traceback.format_exception(exc)[-8:])
    record["load"] = meter.result()
    return record


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    preset = "quick" if args.quick else "tiny" if args.tiny else "full"
    settings = PRESETS[preset]
    if args.repeats is not None:
        if args.repeats < 1:
            raise SystemExit("error: --repeats must be at least 1")
        settings = Settings(**(asdict(settings) | {"repeats": args.repeats}))
    page_path = args.out
    json_path = args.json or page_path.with_suffix(".json")
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    vo_logger = logging.getLogger("vo")
    vo_level = vo_logger.level
    vo_logger.setLevel(logging.ERROR)  # e.g. the real clip's missing times.txt, once per run
    try:
        return _run(args, preset, settings, page_path, json_path)
    finally:  # main() also runs inside other programs (the tests): leave their logging as it was
        vo_logger.setLevel(vo_level)


def _run(args: argparse.Namespace, preset: str, settings: Settings, page_path: Path, json_path: Path) -> int:
    """The benchmark itself (see :func:`main`)."""
    meter = LoadMeter()
    doc = _read_doc(json_path)
    if doc is not None and doc.get("settings", {}).get("name") != preset:
        if args.resume:
            raise SystemExit(f"error: {json_path} holds a {doc.get('settings', {}).get('name')!r} run, not "
                             f"{preset!r}: --resume continues a run of the same preset (or give another --json)")
        doc = None
    doc = doc or {"sections": {}}
    if not args.resume:  # the sections asked for are measured again; the others are kept
        for name in args.sections:
            doc["sections"].pop(name, None)
    doc |= {"benchmark": "tools/bench.py", "settings": asdict(settings), "machine": machine(),
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    page_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    print(doc["machine"]["cpu_line"], flush=True)
    todo = [n for n in SECTIONS if n in args.sections and doc["sections"].get(n, {}).get("status") != "ok"]
    if args.resume:
        kept = [n for n, sec in doc["sections"].items() if sec.get("status") == "ok"]
        print(f"resuming: {len(kept)} sections kept ({', '.join(kept) or 'none'}), {len(todo)} to run", flush=True)
    work = args.work or Path(tempfile.mkdtemp(prefix="bench-"))
    ctx = Context(settings=settings, cache=args.cache, work=work, threads=args.threads, kitti_root=args.kitti_root,
                  poses=args.poses)
    try:
        for name in tqdm(todo, desc="sections", unit="section"):
            tqdm.write(f"{TITLES[name]} ...")
            record = run_section(name, ctx)
            doc["sections"][name] = record
            doc["load"] = meter.result()
            save(doc, json_path, page_path)
            tqdm.write(f"  {record['status']} in {record['load']['wall_s']:.0f} s"
                       + (f": {record['error']}" if record["status"] == "failed" else ""))
    finally:
        if args.work is None:
            shutil.rmtree(work, ignore_errors=True)
    doc["load"] = meter.result()
    save(doc, json_path, page_path)
    for t in doc["targets"]:
        print(f"{t['status']:>12}: {t['target']}" + (f" -- {t['figures']}" if t.get("figures") else ""))
    failed = [n for n, sec in doc["sections"].items() if sec.get("status") == "failed"]
    print(f"wrote {page_path} and {json_path}" + (f"; failed sections: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
