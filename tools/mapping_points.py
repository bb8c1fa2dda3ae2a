"""Do the images correct the depth? The bundle adjustment's points against the true depth (issue 12).

The local bundle adjustment (``vo/mapping/``) starts every point at the depth source's depth and is
meant to let the images correct it. This tool measures whether they do: it records every keyframe's
points as they leave the window (:class:`vo.mapping.RetiredKeyframe`) and compares the depth they
came with (the prior: the network's) and the window's last estimate with the true depth at those
pixels, in three settings that separate the window from the poses it is given:

- ``pipeline``: vo-run's pipeline with ``ba.enabled=true`` and the shipped model (the front end's
  poses, as a user runs it);
- ``exact-free``: the same keyframes (the frames the pipeline made keyframes), handed to a window
  as a perfect front end would: each new keyframe at the previous keyframe's estimate times the
  exact motion between them; poses free in the adjustment;
- ``exact-held``: the same, every pose held at the ground truth (only depths, brightness and scales
  move): what the images can say about the depth when the motion is known.

In the exact settings the depth is the model's at one constant scale (the median ratio to the true
depth over the first keyframe), so its frame-to-frame unit drift is kept, as in the pipeline. True
depth: the rendered depth on vo-synth worlds; SGBM stereo (``vo.depth.stereo``, as ``--depth
stereo``) on a real KITTI sequence, camera 0.

Errors are shape errors: per keyframe, each estimate's log ratio to the true depth minus its median
over the keyframe's points (a monocular window's unit is arbitrary). A constant depth measured the
same way (the spread of the true log depth around its median) is the baseline. Figures are over the
points compared in at least one other keyframe at their last adjustment (``observed``: the only
ones the images can correct) and over all points.

Resumable: one JSON per world and setting in ``--work``; the page is rewritten after each.

    .venv/bin/python tools/mapping_points.py [--worlds 01 ... 09] [--real 06] [--frames 200]
        [--kitti ../shared/data/kitti] [--page docs/MAPPING_POINTS.md] [--work DIR] [--redo]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from bench import machine  # noqa: E402

from vo.mapping import RetiredKeyframe  # noqa: E402

SETTINGS = ("pipeline", "exact-free", "exact-held")
MIN_POINTS = 20  # a keyframe with fewer points of known true depth is left out
WITHIN = 0.05  # |log error| counted as "within 5 %"
REAL_CAMERA = 0


def shape_errors(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per-point ``log(estimate / reference)`` minus its median (the keyframe's unit removed)."""
    log_ratio = np.log(estimate / reference)
    return log_ratio - np.median(log_ratio)


def keyframe_errors(kf: RetiredKeyframe, reference: np.ndarray) -> dict[str, np.ndarray] | None:
    """Shape errors of the prior, the refined depth and a constant depth at ``kf``'s active points
    of known true depth (``reference``: the true depth image of the keyframe), with their
    ``observed`` mask; None if too few points have a true depth."""
    u, v = np.round(kf.u).astype(np.int64), np.round(kf.v).astype(np.int64)
    ref = reference[v, u].astype(np.float64)
    ok = kf.active & (ref > 0) & np.isfinite(ref) & (kf.refined_depth > 0) & np.isfinite(kf.refined_depth)
    if ok.sum() < MIN_POINTS:
        return None
    ref = ref[ok]
    dense = (reference > 0) & np.isfinite(reference) & (kf.depth > 0) & (kf.front_depth > 0)
    return {"prior": shape_errors(kf.prior_depth[ok], ref), "refined": shape_errors(kf.refined_depth[ok], ref),
            "constant": shape_errors(np.ones_like(ref), ref), "observed": kf.observed[ok] > 0,
            "dense_given": shape_errors(kf.depth[dense].astype(np.float64), reference[dense].astype(np.float64)),
            "dense_front": shape_errors(kf.front_depth[dense].astype(np.float64), reference[dense].astype(np.float64))}


def summarise(errors: list[dict[str, np.ndarray]]) -> dict[str, float]:
    """Pooled figures over keyframes: median |error| and share within 5 % of each estimate, over the
    observed points and over all points, and the observed share."""
    if not errors:
        return {"keyframes": 0}
    pooled = {k: np.concatenate([e[k] for e in errors]) for k in ("prior", "refined", "constant", "observed")}
    seen = pooled["observed"].astype(bool)
    out: dict[str, float] = {"keyframes": len(errors), "points": int(len(seen)), "observed_share": float(seen.mean())}
    for name in ("prior", "refined", "constant"):
        a = np.abs(pooled[name])
        out[f"{name}_median_all"] = float(np.median(a))
        out[f"{name}_within_all"] = float(np.mean(a < WITHIN))
        out[f"{name}_median_observed"] = float(np.median(a[seen])) if seen.any() else float("nan")
        out[f"{name}_within_observed"] = float(np.mean(a[seen] < WITHIN)) if seen.any() else float("nan")
    for name in ("dense_given", "dense_front"):
        a = np.abs(np.concatenate([e[name] for e in errors]))
        out[f"{name}_median"] = float(np.median(a)) if len(a) else float("nan")
        out[f"{name}_within"] = float(np.mean(a < WITHIN)) if len(a) else float("nan")
    return out


class _World:
    """A world's frames at the pipeline's working size, its true depth and poses."""

    def __init__(self, dataset: str, args: argparse.Namespace) -> None:
        from vo.config import load_config
        from vo.data.kitti import KittiOdometrySequence
        from vo.data.synth import ensure_sequence
        from vo.run_config import RunConfig

        self.real = dataset.startswith("real")
        overrides = ["ba.enabled=true", f"threads={args.threads}"]
        if self.real:
            self.config = load_config(RunConfig, None, overrides)
            self.source = KittiOdometrySequence(args.kitti, dataset[4:], camera=REAL_CAMERA, with_right=True)
        else:
            self.config = load_config(RunConfig, None, [*overrides, f"max_frames={args.frames}"])
            root = ensure_sequence(args.cache, dataset, frames=args.frames, width=self.config.width,
                                   height=self.config.height, progress=False)
            self.source = KittiOdometrySequence(root, dataset, camera=2, with_depth=True)
        if self.source.gt is None:
            raise SystemExit(f"{self.source.seq_dir}: no ground-truth poses (poses/{self.source.seq}.txt)")
        self.size = self.config.working_size(self.source.native_size)
        self._stereo = None
        self._cache: dict[int, np.ndarray] = {}

    def reference(self, index: int) -> np.ndarray:
        """The true depth of frame ``index`` at the working size (rendered, or SGBM stereo)."""
        if index not in self._cache:
            from vo.data.frame import resize_frame
            from vo.depth.stereo import StereoDepthSource

            work = resize_frame(self.source[index], self.size)
            if self.real:
                self._stereo = self._stereo or StereoDepthSource(self.config.depth.stereo)
                self._cache[index] = self._stereo.predict(work).resized(self.size).depth
            else:
                self._cache[index] = np.asarray(work.depth, np.float32)
        return self._cache[index]


def run_pipeline_setting(world: _World, model: Any) -> tuple[list[RetiredKeyframe], list[int]]:
    """vo-run's pipeline with the bundle adjustment; the retired keyframes and every keyframe index."""
    from vo.pipeline import run_pipeline

    retired: list[RetiredKeyframe] = []
    result = run_pipeline(world.source, model, world.config, progress=False, on_retire=retired.append)
    if result.interrupted:
        raise KeyboardInterrupt
    keyframes = result.frames.column("index")[result.frames.column("keyframe")]
    return retired, [int(i) for i in keyframes]


def run_exact_setting(world: _World, model: Any, keyframes: list[int], *, hold_poses: bool) -> list[RetiredKeyframe]:
    """The pipeline's keyframes handed to a window, each entering at the exact motion from the
    previous keyframe's estimate (``hold_poses``: every pose stays at the ground truth); the model's
    depth at one constant scale (module docstring)."""
    from vo.data.frame import resize_frame
    from vo.data.images import to_gray
    from vo.geometry import se3_inverse
    from vo.mapping import LocalMapper

    retired: list[RetiredKeyframe] = []
    mapper: LocalMapper | None = None
    unit = None
    gt = world.source.gt.T_world_cam
    for index in keyframes:
        work = resize_frame(world.source[index], world.size)
        p = model.predict(work).resized(world.size).depth
        if unit is None:
            ref = world.reference(index)
            ok = (p > 0) & (ref > 0)
            unit = float(np.median(ref[ok] / p[ok]))
            mapper = LocalMapper(work.K, world.config.ba, metric=False, on_retire=retired.append)
        T = gt[index]
        if mapper.keyframes:  # the exact motion from the previous keyframe's estimate: a perfect front end
            prev = mapper.keyframes[-1]
            T = prev.T_world_cam @ se3_inverse(gt[prev.index]) @ gt[index]
        mapper.add_keyframe(index, to_gray(work.image), (p * unit).astype(np.float32), T, hold_poses=hold_poses)
    return retired


def measure(world: _World, retired: list[RetiredKeyframe]) -> dict[str, float]:
    """:func:`summarise` of the retired keyframes against the world's true depth."""
    errors = [e for kf in retired if (e := keyframe_errors(kf, world.reference(kf.index))) is not None]
    return summarise(errors)


# ---------------------------------------------------------------- the page


def _f(x: float | None, spec: str = ".3f") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, spec)


def page(results: dict[str, dict[str, Any]], datasets: list[str], info: dict[str, Any]) -> str:
    """The Markdown page of every measured world and setting (``info``: :func:`bench.machine` of the
    last measurement)."""
    lines = ["# Do the images correct the depth? The window's points against the true depth", "",
             f"Written by `python tools/mapping_points.py` (last measured at revision {info['git_revision']}; {info['cpu_line']}). Each keyframe's points as they leave "
             "the bundle adjustment's window (7 keyframes, defaults of `vo/configs/default.yaml` with "
             "`ba.enabled=true`, the shipped model's depth as the prior), against the true depth (vo-synth: "
             "rendered; real KITTI: SGBM stereo, camera 0). Error: per keyframe, the log ratio to the true depth "
             "minus its median over the keyframe's points (shape only); `const` is a constant depth measured the "
             "same way. Settings: `pipeline` = vo-run's front-end poses; `exact-free` = the same keyframes, each entering at "
             "the exact motion from the previous keyframe's estimate (a perfect front end), poses free; `exact-held` = poses held at the ground truth. See the tool's "
             "docstring.", "",
             "| data | setting | keyframes | points | observed | median abs error, observed: const / prior / refined "
             "| within 5 %, observed: prior / refined | median abs error, all: prior / refined "
             "| dense depth, median abs error: given / front end | within 5 %: given / front end |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for d in datasets:
        for s in SETTINGS:
            r = results.get(f"{d}/{s}")
            if not r or not r.get("keyframes"):
                continue
            lines.append(
                f"| {d} | {s} | {r['keyframes']} | {r['points']} | {r['observed_share']:.2f} | "
                f"{_f(r['constant_median_observed'])} / {_f(r['prior_median_observed'])} / "
                f"**{_f(r['refined_median_observed'])}** | {_f(r['prior_within_observed'], '.2f')} / "
                f"{_f(r['refined_within_observed'], '.2f')} | {_f(r['prior_median_all'])} / "
                f"{_f(r['refined_median_all'])} | {_f(r['dense_given_median'])} / **{_f(r['dense_front_median'])}** | "
                f"{_f(r['dense_given_within'], '.2f')} / {_f(r['dense_front_within'], '.2f')} |")
    lines += ["", "## In short", ""] + findings(results, datasets) + [""]
    return "\n".join(lines)


def findings(results: dict[str, dict[str, Any]], datasets: list[str]) -> list[str]:
    """Refined over prior error (observed points) and front-end over given dense error, geometric
    mean per setting."""
    out = []
    for s in SETTINGS:
        for what, num, den in (("the observed points' refined / prior", "refined_median_observed",
                                "prior_median_observed"),
                               ("the dense depth's front-end / given", "dense_front_median", "dense_given_median")):
            ratios = [(d, r[num] / r[den]) for d in datasets
                      if (r := results.get(f"{d}/{s}")) and r.get("keyframes") and r.get(den, 0) > 0]
            if ratios:
                gm = float(np.exp(np.mean(np.log([x for _, x in ratios]))))
                out.append(f"- `{s}`: {what} median error, geometric mean x{gm:.2f} ("
                           + ", ".join(f"{d} x{x:.2f}" for d, x in ratios) + ").")
    return out


def main() -> None:
    from vo.data.synth import default_cache_dir

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", nargs="*", default=[f"{i:02d}" for i in range(1, 10)],
                    help="vo-synth worlds (default 01-09, never used in training)")
    ap.add_argument("--real", nargs="*", default=["06"],
                    help="real KITTI odometry sequences of --kitti, camera 0, SGBM stereo as the true depth "
                         "(default 06; none: --real with nothing after it)")
    ap.add_argument("--frames", type=int, default=200, help="frames per vo-synth world (default 200)")
    ap.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti",
                    help="KITTI odometry root for --real (default ../shared/data/kitti)")
    ap.add_argument("--cache", type=Path, default=default_cache_dir(),
                    help="vo-synth cache, rendered on first use (default: vo-run's, %(default)s)")
    ap.add_argument("--model", type=Path, default=None, help="ONNX depth model (default: the shipped one)")
    ap.add_argument("--threads", type=int, default=2, help="CPU threads for OpenCV and onnxruntime (default 2)")
    ap.add_argument("--work", type=Path, default=REPO / "runs" / "mapping_points",
                    help="one JSON per world and setting (resumable; default runs/mapping_points)")
    ap.add_argument("--redo", action="store_true", help="measure everything again")
    ap.add_argument("--page", type=Path, default=REPO / "docs" / "MAPPING_POINTS.md", help="the Markdown page")
    ap.add_argument("--json", type=Path, default=None, help="all figures as JSON (default: the page with .json)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args()
    if args.frames < 10:
        ap.error(f"--frames must be at least 10, got {args.frames}")
    for seq in args.real:
        if not (args.kitti / "sequences" / seq / "image_1").is_dir():
            ap.error(f"--real {seq}: {args.kitti / 'sequences' / seq / 'image_1'} not found (the stereo pair is needed)")
    from vo.depth import make_depth_source

    model = make_depth_source(str(args.model) if args.model else "model", threads=args.threads)
    datasets = list(args.worlds) + [f"real{s}" for s in args.real]
    args.work.mkdir(parents=True, exist_ok=True)
    results: dict[str, dict[str, Any]] = {}
    for f in sorted(args.work.glob("*.json")):
        results.update(json.loads(f.read_text()))
    json_path = args.json or args.page.with_suffix(".json")
    info = json.loads(json_path.read_text()).get("machine") if json_path.is_file() else None

    def save(key: str, value: dict[str, Any]) -> None:
        nonlocal info
        results[key] = value
        tmp = args.work / f".{key.replace('/', '_')}.tmp"
        tmp.write_text(json.dumps({key: value}, indent=1))
        tmp.replace(args.work / f"{key.replace('/', '_')}.json")
        info = machine()
        args.page.write_text(page(results, datasets, info))
        json_path.write_text(json.dumps({"machine": info, "results": results}, indent=1))

    bar = tqdm(total=len(datasets) * len(SETTINGS), disable=args.no_progress, unit="run")
    for d in datasets:
        keys = [f"{d}/{s}" for s in SETTINGS]
        if not args.redo and all(k in results for k in keys):
            bar.update(len(keys))
            continue
        world = _World(d, args)
        bar.set_description(f"{d} pipeline")
        retired, keyframes = run_pipeline_setting(world, model)
        save(keys[0], {**measure(world, retired), "keyframe_indices": keyframes})
        bar.update()
        for s, hold in (("exact-free", False), ("exact-held", True)):
            bar.set_description(f"{d} {s}")
            save(f"{d}/{s}", measure(world, run_exact_setting(world, model, keyframes, hold_poses=hold)))
            bar.update()
    bar.close()
    args.page.write_text(page(results, datasets, info or machine()))  # also when nothing was left to measure
    print(f"wrote {args.page} and {json_path}")


if __name__ == "__main__":
    main()
