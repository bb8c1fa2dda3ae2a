"""Benchmark: vo.dvo against Open3D's RGB-D odometry on the same pairs and depth.

Pairs: consecutive frames of a synthetic sequence (``vo.data.synth.ensure_sequence``, 416x128,
ground-truth depth) and the two real TUM fr1/xyz pairs (``../shared/data/tum_fr1xyz``, run at
320x240, half their size, intrinsics rescaled; 416x128 would distort them). Both methods get the
reference frame's depth (Open3D also needs, and gets, the current frame's depth; TUM case_2 has
none, so Open3D is skipped there) with ``depth_max`` set (4 m TUM, 80 m synthetic) and ``depth_diff_max`` 0.03 m (TUM, Open3D's default)
or 0.5 m (synthetic street scale: at 0.03 m Open3D finds no correspondences there). Open3D runs with its default iterations
(20, 10, 5 over 3 levels) and with 5 levels of 30 (our pyramid and iteration limit).

Prints ms per pair (median over repeats, DVO including its per-reference precomputation),
the speed ratio, translation / rotation errors against ground truth, and a profile of DVO.

    .venv/bin/python tools/bench_dvo.py [--frames 21] [--repeats 5] [--cache DIR]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from dvo_scene import load_tum_pair, open3d_odometry, pose_errors  # noqa: E402

from vo.data.images import to_gray  # noqa: E402
from vo.data.kitti import KittiOdometrySequence  # noqa: E402
from vo.data.synth import default_cache_dir, ensure_sequence  # noqa: E402
from vo.dvo import DvoConfig, DvoReference  # noqa: E402
from vo.geometry import resize_intrinsics, se3_inverse  # noqa: E402

O3D_SETTINGS = {"o3d default (20,10,5)": (20, 10, 5), "o3d 5x30": (30, 30, 30, 30, 30)}


def synthetic_pairs(cache: Path, frames: int) -> list[dict]:
    root = ensure_sequence(cache, "00", frames=frames, width=416, height=128)
    seq = KittiOdometrySequence(root, "00", camera=2, with_depth=True)
    items = [seq[i] for i in range(len(seq))]
    pairs = []
    for a, b in zip(items[:-1], items[1:], strict=True):
        pairs.append({
            "ref_rgb": a.image, "cur_rgb": b.image, "ref_depth": a.depth, "cur_depth": b.depth, "K": a.K,
            "gt": se3_inverse(b.T_world_cam_gt) @ a.T_world_cam_gt, "depth_max": 80.0,
            "depth_diff_max": 0.5,
        })
    return pairs


def tum_pairs(size: tuple[int, int]) -> list[dict]:
    base = REPO.parent / "shared" / "data" / "tum_fr1xyz"
    pairs = []
    for case in ("case_1", "case_2"):
        if not (base / case).exists():
            print(f"skipping {base / case}: not found")
            continue
        p = load_tum_pair(base / case)

        def rs(img: np.ndarray, nearest: bool = False) -> np.ndarray:
            return cv2.resize(img, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)

        pairs.append({
            "ref_rgb": rs(p.ref_rgb), "cur_rgb": rs(p.cur_rgb), "ref_depth": rs(p.ref_depth, True),
            "cur_depth": None if p.cur_depth is None else rs(p.cur_depth, True),
            "K": resize_intrinsics(p.K, (640, 480), size), "gt": p.T_cur_ref, "depth_max": 4.0,
            "depth_diff_max": 0.03,
        })
    return pairs


def _time(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3, out


def run_dvo(pair: dict, config: DvoConfig) -> np.ndarray:
    ref = DvoReference(to_gray(pair["ref_rgb"]), pair["ref_depth"], pair["K"], config)
    return ref.track(to_gray(pair["cur_rgb"])).T_cur_ref


def bench(name: str, pairs: list[dict], repeats: int, config: DvoConfig) -> None:
    rows: dict[str, list[tuple[float, float, float]]] = {"dvo": []}
    for key in O3D_SETTINGS:
        rows[key] = []
    for pair in pairs:
        ms, T = _time(lambda pair=pair: run_dvo(pair, config), repeats)
        rows["dvo"].append((ms, *pose_errors(T, pair["gt"])))
        if pair["cur_depth"] is None:
            continue
        for key, iters in O3D_SETTINGS.items():
            ms, (_, T) = _time(lambda pair=pair, iters=iters: open3d_odometry(
                pair["ref_rgb"], pair["ref_depth"], pair["cur_rgb"], pair["cur_depth"], pair["K"],
                pair["depth_max"], iters, depth_diff_max=pair["depth_diff_max"]), repeats)
            rows[key].append((ms, *pose_errors(T, pair["gt"])))
    h, w = pairs[0]["ref_depth"].shape
    print(f"\n== {name}: {len(pairs)} pairs at {w}x{h} ==")
    print(f"{'method':24s} {'ms/pair':>9s} {'t_err mean (mm)':>16s} {'t_err max':>10s} {'r_err mean (deg)':>17s}")
    for key, vals in rows.items():
        if not vals:
            continue
        a = np.array(vals)
        print(f"{key:24s} {np.median(a[:, 0]):9.2f} {1e3 * a[:, 1].mean():16.2f} {1e3 * a[:, 1].max():10.2f} "
              f"{a[:, 2].mean():17.4f}")
    with_o3d = [i for i, p in enumerate(pairs) if p["cur_depth"] is not None]
    dvo_ms = np.median([rows["dvo"][i][0] for i in with_o3d]) if with_o3d else float("nan")
    for key in O3D_SETTINGS:
        if rows[key]:
            print(f"speed ratio {key} / dvo (same pairs): {np.median([r[0] for r in rows[key]]) / dvo_ms:.1f}x")


def profile(pair: dict, config: DvoConfig, repeats: int) -> None:
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(repeats):
        run_dvo(pair, config)
    prof.disable()
    print(f"\n== DVO profile ({repeats} pairs, by internal time) ==")
    pstats.Stats(prof).sort_stats("tottime").print_stats(12)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=21, help="synthetic frames (frames - 1 pairs)")
    parser.add_argument("--repeats", type=int, default=5, help="timing repeats per pair (median taken)")
    parser.add_argument("--cache", type=Path, default=default_cache_dir(), help="synthetic sequence cache root")
    parser.add_argument("--pixel-fraction", type=float, default=DvoConfig().pixel_fraction,
                        help="DvoConfig.pixel_fraction to benchmark")
    args = parser.parse_args(argv)
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    config = DvoConfig(pixel_fraction=args.pixel_fraction)
    print(f"DvoConfig: {config}")
    synth = synthetic_pairs(args.cache, args.frames)
    bench("synthetic 00 (ground-truth depth)", synth, args.repeats, config)
    tum = tum_pairs((320, 240))
    if tum:
        bench("TUM fr1/xyz (Kinect depth)", tum, args.repeats, config)
    profile(synth[0], config, 20)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
