"""Benchmark: vo.dvo against Open3D's RGB-D odometry on the same pairs and depth.

Pairs: consecutive frames of a synthetic sequence (``vo.data.synth.ensure_sequence``, 416x128,
ground-truth depth) and the two real TUM fr1/xyz pairs (``../shared/data/tum_fr1xyz``, run at
320x240, half their size, intrinsics rescaled; 416x128 would distort them). Both methods get the
reference frame's depth (Open3D also needs, and gets, the current frame's depth; TUM case_2 has
none, so Open3D is skipped there) with ``depth_max`` set (4 m TUM, 80 m synthetic). Both start
from the identity. Open3D runs with its default iterations (20, 10, 5 over 3 levels) and with 5
levels of 30 (our pyramid and iteration limit).

Open3D's ``depth_diff_max`` (its correspondence gate: a warped reference point must land within
it of the current frame's depth) must exceed the depth change between the two frames at the
initial pose, or Open3D finds no correspondences and returns (nearly) the identity: metre-scale
errors. Indoors (TUM) its default 0.03 m is right; the synthetic street sequence moves about 1 m
per frame, so there the default is 1.0 m and a sweep over 0.5, 1, 2 and 4 m is printed too
(``--o3d-sweep``), so that Open3D is compared at its best gate.

Prints ms per pair (median over repeats, wall clock and process CPU time, DVO including its
per-reference precomputation), the speed ratio, translation / rotation errors against ground
truth, and a profile of DVO.

    .venv/bin/python tools/bench_dvo.py [--frames 21] [--repeats 5] [--cache DIR] [--seq 00] [--o3d-sweep]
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

from vo.cpu_info import describe_cpu  # noqa: E402
from vo.data.images import to_gray  # noqa: E402
from vo.data.kitti import KittiOdometrySequence  # noqa: E402
from vo.data.synth import default_cache_dir, ensure_sequence  # noqa: E402
from vo.dvo import DvoConfig, DvoReference  # noqa: E402
from vo.geometry import resize_intrinsics, se3_inverse  # noqa: E402

O3D_SETTINGS = {"o3d default (20,10,5)": (20, 10, 5), "o3d 5x30": (30, 30, 30, 30, 30)}
#: Open3D's correspondence gate on the synthetic pairs (metres): above the ~1 m depth change per frame.
SYNTHETIC_DEPTH_DIFF_MAX = 1.0
O3D_SWEEP = (0.5, 1.0, 2.0, 4.0)


def synthetic_pairs(cache: Path, frames: int, seq_id: str = "00") -> list[dict]:
    root = ensure_sequence(cache, seq_id, frames=frames, width=416, height=128)
    seq = KittiOdometrySequence(root, seq_id, camera=2, with_depth=True)
    items = [seq[i] for i in range(len(seq))]
    pairs = []
    for a, b in zip(items[:-1], items[1:], strict=True):
        pairs.append({
            "ref_rgb": a.image, "cur_rgb": b.image, "ref_depth": a.depth, "cur_depth": b.depth, "K": a.K,
            "gt": se3_inverse(b.T_world_cam_gt) @ a.T_world_cam_gt, "depth_max": 80.0,
            "depth_diff_max": SYNTHETIC_DEPTH_DIFF_MAX,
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


def _time(fn, repeats: int) -> tuple[float, float, object]:
    """(median wall ms, median process CPU ms, last output) over ``repeats`` calls."""
    wall, cpu, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)) * 1e3, float(np.median(cpu)) * 1e3, out


def run_dvo(pair: dict, config: DvoConfig) -> np.ndarray:
    ref = DvoReference(to_gray(pair["ref_rgb"]), pair["ref_depth"], pair["K"], config)
    return ref.track(to_gray(pair["cur_rgb"])).T_cur_ref


def measure(pairs: list[dict], repeats: int, config: DvoConfig,
            sweep: tuple[float, ...] = ()) -> dict[str, list[tuple[float, float, float, float]]]:
    """Per method, one ``(wall ms, cpu ms, t_err m, r_err deg)`` per pair it ran on (Open3D skips
    pairs without the current depth). Interleaved per pair: DVO, then each Open3D setting (so load
    changes hit all alike)."""
    settings = {key: (iters, None) for key, iters in O3D_SETTINGS.items()}
    for ddm in sweep:
        settings[f"o3d (20,10,5) gate {ddm:g} m"] = ((20, 10, 5), ddm)
    rows: dict[str, list[tuple[float, float, float, float]]] = {"dvo": [], **{key: [] for key in settings}}
    for pair in pairs:
        ms, cpu, T = _time(lambda pair=pair: run_dvo(pair, config), repeats)
        rows["dvo"].append((ms, cpu, *pose_errors(T, pair["gt"])))
        if pair["cur_depth"] is None:
            continue
        for key, (iters, ddm) in settings.items():
            ms, cpu, (_, T) = _time(lambda pair=pair, iters=iters, ddm=ddm: open3d_odometry(
                pair["ref_rgb"], pair["ref_depth"], pair["cur_rgb"], pair["cur_depth"], pair["K"],
                pair["depth_max"], iters, depth_diff_max=pair["depth_diff_max"] if ddm is None else ddm), repeats)
            rows[key].append((ms, cpu, *pose_errors(T, pair["gt"])))
    return rows


def summarize(pairs: list[dict], rows: dict[str, list[tuple[float, float, float, float]]]) -> dict:
    """Figures of :func:`measure`'s rows: per method the median ms per pair (wall, CPU) and the mean /
    max translation (mm) and rotation (deg) errors; and, on the pairs every method ran on, each
    Open3D setting's speed ratio to DVO (its median ms over DVO's) with DVO's errors on those pairs."""
    methods = {}
    for key, vals in rows.items():
        if not vals:
            continue
        a = np.array(vals)
        methods[key] = {"pairs": len(vals), "ms": float(np.median(a[:, 0])), "cpu_ms": float(np.median(a[:, 1])),
                        "t_err_mean_mm": 1e3 * float(a[:, 2].mean()), "t_err_max_mm": 1e3 * float(a[:, 2].max()),
                        "r_err_mean_deg": float(a[:, 3].mean()), "r_err_max_deg": float(a[:, 3].max())}
    h, w = pairs[0]["ref_depth"].shape
    out: dict = {"pairs": len(pairs), "size": f"{w}x{h}", "methods": methods, "ratios": {}}
    with_o3d = [i for i, p in enumerate(pairs) if p["cur_depth"] is not None]
    if not with_o3d:
        return out
    dvo = np.array([rows["dvo"][i] for i in with_o3d])
    out["dvo_on_common_pairs"] = {"pairs": len(with_o3d), "t_err_mean_mm": 1e3 * float(dvo[:, 2].mean()),
                                  "r_err_mean_deg": float(dvo[:, 3].mean())}
    for key in methods:
        if key == "dvo":
            continue
        o3d = np.array([r[:2] for r in rows[key]])
        out["ratios"][key] = {"wall": float(np.median(o3d[:, 0]) / np.median(dvo[:, 0])),
                              "cpu": float(np.median(o3d[:, 1]) / np.median(dvo[:, 1]))}
    return out


def bench(name: str, pairs: list[dict], repeats: int, config: DvoConfig, sweep: tuple[float, ...] = ()) -> dict:
    """Measure, print the table and the speed ratios, return :func:`summarize`'s figures."""
    result = summarize(pairs, measure(pairs, repeats, config, sweep))
    print(f"\n== {name}: {len(pairs)} pairs at {result['size']} ==")
    print(f"{'method':28s} {'ms/pair':>8s} {'cpu ms':>7s} {'t_err mean (mm)':>16s} {'t_err max':>10s} "
          f"{'r_err mean (deg)':>17s} {'r_err max':>10s}")
    for key, m in result["methods"].items():
        print(f"{key:28s} {m['ms']:8.2f} {m['cpu_ms']:7.2f} {m['t_err_mean_mm']:16.2f} "
              f"{m['t_err_max_mm']:10.2f} {m['r_err_mean_deg']:17.4f} {m['r_err_max_deg']:10.4f}")
    for key, ratio in result["ratios"].items():
        print(f"speed ratio {key} / dvo (same pairs): wall {ratio['wall']:.1f}x, cpu {ratio['cpu']:.1f}x")
    return result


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
    parser.add_argument("--o3d-sweep", action="store_true",
                        help="also run Open3D on the synthetic pairs with depth_diff_max 0.5, 1, 2 and 4 m")
    parser.add_argument("--seq", default="00", help="synthetic sequence id (default 00)")
    args = parser.parse_args(argv)
    print(describe_cpu())
    import open3d as o3d

    o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    config = DvoConfig(pixel_fraction=args.pixel_fraction)
    print(f"DvoConfig: {config}")
    synth = synthetic_pairs(args.cache, args.frames, args.seq)
    bench(f"synthetic {args.seq} (ground-truth depth)", synth, args.repeats, config,
          O3D_SWEEP if args.o3d_sweep else ())
    tum = tum_pairs((320, 240))
    if tum:
        bench("TUM fr1/xyz (Kinect depth)", tum, args.repeats, config)
    profile(synth[0], config, 20)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
