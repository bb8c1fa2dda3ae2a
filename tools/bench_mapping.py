"""The local bundle adjustment's targets (docs/mapping.md): vo-run with and without ``vo/mapping/``.

Runs vo-run's pipeline (default RunConfig) on held-out vo-synth worlds and on the real KITTI clip
06 (camera 0), once per depth source and bundle-adjustment variant, and writes
``docs/MAPPING_RESULTS.md`` and ``.json``: ATE after Sim(3) alignment, the 5-frame snippet ATE
(per-snippet scale), DVO failures, frames/s, and the adjustment's seconds per keyframe and per
iteration. The page says for every target of the issue whether it is met.

Depth sources: ``gt`` (rendered depth), ``stereo`` (SGBM on the real pair), ``model`` (the
shipped ONNX model), and two poor priors that ask how far the images alone carry the window:

- ``noisy-gt``: the rendered depth times ``exp(sigma n)`` with ``n ~ N(0, 1)`` independently per
  pixel and frame (``--noise``, default 0.3, i.e. about 30 %), handed over as relative-unit depth;
- ``relative-gt``: the rendered depth itself handed over as relative-unit depth: what a perfect
  network would give, so that the model's figures can be read against the best any network
  could do through the same relative-unit path (``noisy-gt`` with no noise);
- ``plane``: a constant-slope ground-plane depth, ``z = h fy / (v - cy)`` below the horizon and
  80 m above it (``h`` = 1.65 m, KITTI's camera height), the same for every frame.

Variants: ``off`` (``ba.enabled=false``, the front end alone) and ``ba`` (``ba.enabled=true``,
the defaults of ``vo/configs/default.yaml``); ``--variant NAME=KEY=VALUE,...`` adds more (for
example ``marg=ba.enabled=true,ba.marginalize=true``).

Resumable: results are kept in ``--work`` (one JSON per run) and the page is rewritten after each
run; ``--redo`` runs everything again. Timings are measured while whatever else runs on the
machine runs: the page gives the other processes' load for each run.

    .venv/bin/python tools/bench_mapping.py [--worlds 01 ... 09] [--frames 200] [--noise-worlds 01 02 03]
        [--perfect-worlds 01 ... 05] [--kitti ../shared/data/kitti] [--no-real] [--threads 2] [--variant NAME=OVERRIDES] [--work DIR] [--redo]
        [--page docs/MAPPING_RESULTS.md] [--json docs/MAPPING_RESULTS.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from bench import LoadMeter, machine  # noqa: E402

from vo.data.frame import Frame  # noqa: E402
from vo.depth.base import DepthMap, DepthSource  # noqa: E402

REAL_SEQ = "06"
REAL_CAMERA = 0
CAMERA_HEIGHT_M = 1.65  # KITTI's camera height above the road
PLANE_FAR_M = 80.0
DEFAULT_VARIANTS = {"off": ["ba.enabled=false"], "ba": ["ba.enabled=true"]}


class NoisyGtDepthSource:
    """Rendered depth with independent multiplicative per-pixel noise, as relative-unit depth."""

    needs_gt_depth = True
    needs_stereo = False

    def __init__(self, sigma: float) -> None:
        self.sigma = sigma
        self.name = f"noisy-gt-{sigma:g}"

    def predict(self, frame: Frame) -> DepthMap:
        g = np.asarray(frame.depth, np.float32)
        if self.sigma == 0:  # relative-gt: the rendered depth as it is, no noise to draw
            return DepthMap.from_depth(g, metric=False, valid=g > 0)
        rng = np.random.default_rng(frame.index)
        noise = np.exp(self.sigma * rng.standard_normal(g.shape)).astype(np.float32)
        return DepthMap.from_depth(g * noise, metric=False, valid=g > 0)


class PlaneDepthSource:
    """A constant-slope ground plane (inverse depth linear in the row), as relative-unit depth."""

    needs_gt_depth = False
    needs_stereo = False
    name = "plane"

    def predict(self, frame: Frame) -> DepthMap:
        H, W = frame.image.shape[:2]
        fy, cy = float(frame.K[1, 1]), float(frame.K[1, 2])
        below = np.arange(H, dtype=np.float32) - cy
        z = np.where(below > 0, CAMERA_HEIGHT_M * fy / np.maximum(below, 1e-6), PLANE_FAR_M)
        column = np.minimum(z, PLANE_FAR_M).astype(np.float32)
        return DepthMap.from_depth(np.repeat(column[:, None], W, axis=1), metric=False)


@dataclass(frozen=True)
class Case:
    """One vo-run: where, which depth, which variant."""

    dataset: str  # a world id or "real"
    depth: str
    variant: str

    @property
    def key(self) -> str:
        return f"{self.dataset}/{self.depth}/{self.variant}"


def _depth_source(name: str, noise: float, threads: int, mirror_confidence: bool) -> DepthSource:
    from vo.depth import make_depth_source

    if name == "noisy-gt":
        return NoisyGtDepthSource(noise)
    if name == "relative-gt":
        source = NoisyGtDepthSource(0.0)
        source.name = "relative-gt"
        return source
    if name == "plane":
        return PlaneDepthSource()
    return make_depth_source(name, threads=threads, mirror_confidence=mirror_confidence)


def run_case(case: Case, args: argparse.Namespace, variants: dict[str, list[str]]) -> dict[str, Any]:
    """Run one case with vo-run's pipeline and return its figures."""
    from vo.config import load_config
    from vo.data.kitti import KittiOdometrySequence
    from vo.data.synth import ensure_sequence
    from vo.eval import evaluate_trajectory
    from vo.pipeline import run_pipeline
    from vo.run_config import RunConfig

    overrides = [*variants[case.variant], f"threads={args.threads}"]
    config = load_config(RunConfig, None, overrides)
    depth = _depth_source(case.depth, args.noise, args.threads, config.depth.mirror_confidence)
    if case.dataset == "real":
        source = KittiOdometrySequence(args.kitti, REAL_SEQ, camera=REAL_CAMERA, with_right=depth.needs_stereo,
                                       with_depth=depth.needs_gt_depth)
    else:
        config = load_config(RunConfig, None, [*overrides, f"max_frames={args.frames}"])
        root = ensure_sequence(args.cache, case.dataset, frames=args.frames, width=config.width,
                               height=config.height, progress=False)
        source = KittiOdometrySequence(root, case.dataset, camera=2, with_depth=depth.needs_gt_depth)
    meter = LoadMeter()
    start = time.perf_counter()
    result = run_pipeline(source, depth, config, progress=False)
    wall = time.perf_counter() - start
    if result.interrupted:  # Ctrl-C or SIGTERM: stop the benchmark, keep no partial run as a result
        raise KeyboardInterrupt
    metrics = evaluate_trajectory(result.gt, result.est).to_dict()
    n = len(result.frames)
    mapping = result.mapping_stats or {}
    return {
        "case": case.key, "frames": n, "failed": int((~result.frames.column("dvo_ok")).sum()),
        "ate_sim3_m": float(metrics["ate_rmse_m[sim3]"]),
        "snippet_ate_m": float(metrics["snippet_ate_mean_m[5-frame,per-snippet-scale]"]),
        "path_m": float(result.gt.path_length()), "fps": float(result.fps), "wall_s": wall,
        "mapping_ms_per_frame": 1e3 * float(result.timings_s.get("mapping", 0.0)) / max(n, 1),
        "ba_seconds_per_keyframe": mapping.get("seconds_per_keyframe"),
        "ba_seconds_per_iteration": mapping.get("seconds_per_iteration"),
        "ba_keyframes": mapping.get("keyframes"), "ba_points": mapping.get("points"),
        "load": meter.result(), "overrides": overrides,
    }


# ---------------------------------------------------------------- the page


def _get(results: dict, dataset: str, depth: str, variant: str, key: str = "ate_sim3_m") -> float | None:
    row = results.get(f"{dataset}/{depth}/{variant}")
    return None if row is None else row.get(key)


def _fmt(x: float | None, spec: str = ".3f") -> str:
    return "-" if x is None else format(x, spec)


def _verdict(ok: bool | None) -> str:
    return "not measured" if ok is None else "**met**" if ok else "**not met**"


def targets(results: dict, worlds: list[str], real: bool, variants: list[str]) -> list[str]:
    """The issue's targets, each with its figures and whether it is met (``ba`` is the default BA)."""
    lines = ["## Targets", ""]
    ratios = [(w, _get(results, w, "model", "ba"), _get(results, w, "gt", "off")) for w in worlds]
    have = [(w, m / g) for w, m, g in ratios if m is not None and g]
    ok = None if not worlds or len(have) < len(worlds) else all(r <= 3.0 for _, r in have)
    span = f"{worlds[0]}-{worlds[-1]}" if worlds else "(none run)"
    lines.append(f"- vo-synth worlds {span}, `--depth model` with BA within 3x of `--depth gt` "
                 f"without: {_verdict(ok)} (ratio per world: " + ", ".join(f"{w} {r:.1f}x" for w, r in have) + ").")
    perfect = [(w, _get(results, w, "relative-gt", "ba"), _get(results, w, "gt", "off")) for w in worlds]
    perfect = [(w, p / g) for w, p, g in perfect if p is not None and g]
    if perfect:
        lines.append("  The same ratio for a perfect network (`relative-gt` with BA: the rendered depth through the same "
                     "relative-unit path): " + ", ".join(f"{w} {r:.1f}x" for w, r in perfect) + ".")
    if real:
        m = _get(results, "real", "model", "ba")
        lines.append(f"- Real clip {REAL_SEQ}, camera {REAL_CAMERA}, `--depth model` with BA under 0.1 m: "
                     f"{_verdict(None if m is None else m < 0.1)} ({_fmt(m)} m; without BA "
                     f"{_fmt(_get(results, 'real', 'model', 'off'))} m).")
    pairs = [(w, "gt") for w in worlds] + ([("real", "stereo")] if real else [])
    worse = [(d, s, _get(results, d, s, "ba"), _get(results, d, s, "off")) for d, s in pairs]
    have = [(d, s, a / b) for d, s, a, b in worse if a is not None and b]
    ok = None if len(have) < len(pairs) else all(r <= 1.1 for *_, r in have)
    lines.append(f"- `--depth gt` and `--depth stereo` no worse with BA (ATE within 1.1x): {_verdict(ok)} "
                 "(with / without: " + ", ".join(f"{d} {s} {r:.2f}x" for d, s, r in have) + ").")
    fps = [(k, r["fps"]) for k, r in results.items() if k.endswith("/model/ba")]
    ok = None if not fps else all(f >= 20.0 for _, f in fps)
    lines.append(f"- 20 frames/s end to end with BA and the shipped model: {_verdict(ok)} (frames/s of the loop: "
                 + ", ".join(f"{k.split('/')[0]} {f:.1f}" for k, f in fps) + "; see the load column).")
    lines.append("- Long drive (`tools/bench_long.py`) t_err under 2 % with `--depth model`: not measured by this "
                 "tool; see docs/LONG_DRIVE_BA.md (with BA) and docs/LONG_DRIVE.md (front end alone).")
    lines.append("")
    return lines + findings(results, variants)


def _ratios(results: dict, depth: str, a: str, b: str, key: str = "ate_sim3_m") -> dict[str, float]:
    """Per dataset, ``a``'s figure over ``b``'s for ``depth``."""
    out = {}
    for k, row in results.items():
        data, d, v = k.split("/")
        other = results.get(f"{data}/{d}/{b}")
        if d == depth and v == a and other and other.get(key):
            out[data] = row[key] / other[key]
    return out


def _summary(ratios: dict[str, float]) -> str:
    if not ratios:
        return "not measured"
    geo = float(np.exp(np.mean(np.log(list(ratios.values())))))
    return f"geometric mean x{geo:.2f} (" + ", ".join(f"{d} x{r:.2f}" for d, r in sorted(ratios.items())) + ")"


def findings(results: dict, variants: list[str]) -> list[str]:
    """What the runs say beyond the targets: what the adjustment does to ATE and snippet ATE per
    depth source, how far the images carry a poor prior, and what marginalisation buys."""
    lines = ["## What the runs show", ""]
    for depth in ("model", "gt", "stereo", "relative-gt", "noisy-gt", "plane"):
        ate, snip = _ratios(results, depth, "ba", "off"), _ratios(results, depth, "ba", "off", "snippet_ate_m")
        if ate:
            lines.append(f"- `--depth {depth}`, BA against the front end alone: ATE {_summary(ate)}; snippet ATE "
                         f"{_summary(snip)}.")
    if "marg" in variants:
        for depth in ("model", "gt", "stereo", "relative-gt", "noisy-gt", "plane"):
            ate = _ratios(results, depth, "marg", "ba")
            if ate:
                lines.append(f"- Marginalisation (`marg` against `ba`), `--depth {depth}`: ATE {_summary(ate)}.")
    lines.append("")
    return lines


def render(doc: dict) -> str:
    """The page: targets, then every run."""
    results, settings = doc["results"], doc["settings"]
    worlds, variants = settings["worlds"], settings["variants"]
    out = ["# The local bundle adjustment against its targets", "",
           f"Written by `python tools/bench_mapping.py` at {doc['written']} (revision "
           f"{doc['machine'].get('git_revision')}); {doc['machine']['cpu_line']}. ATE in metres after Sim(3) "
           "alignment over the whole run; snippet ATE: mean over 5-frame snippets, each aligned with its own "
           f"scale. Worlds: vo-synth, {settings['frames']} frames, camera 2, 416x128, never used in training. "
           f"Real: KITTI odometry {REAL_SEQ} clip, camera {REAL_CAMERA} (grey). `noisy-gt`: rendered depth times "
           f"exp({settings['noise']} n) per pixel; `relative-gt`: the rendered depth handed over as relative-unit "
           f"depth (a perfect network); `plane`: a constant-slope ground plane (h = {CAMERA_HEIGHT_M} m). "
           "Variants: " + "; ".join(f"`{k}` = `{' '.join(v)}`" for k, v in variants.items()) + ".", ""]
    out += targets(results, worlds, settings["real"], list(variants))
    out += ["## Every run", "",
            "| data | depth | variant | ATE m | snippet ATE m | failed | frames/s | BA s/keyframe | BA s/iteration "
            "| other cores |", "|---|---|---|---|---|---|---|---|---|---|"]
    for key in sorted(results):
        r = results[key]
        data, depth, variant = key.split("/")
        out.append(f"| {data} | {depth} | {variant} | {r['ate_sim3_m']:.3f} | {r['snippet_ate_m']:.4f} | "
                   f"{r['failed']}/{r['frames']} | {r['fps']:.1f} | {_fmt(r['ba_seconds_per_keyframe'])} | "
                   f"{_fmt(r['ba_seconds_per_iteration'], '.4f')} | {_fmt(r['load'].get('other_cores'), '.2f')} |")
    out.append("")
    return "\n".join(out)


# ---------------------------------------------------------------- the command line


def _parser() -> argparse.ArgumentParser:
    from vo.data.synth import default_cache_dir

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", nargs="*", default=[f"{i:02d}" for i in range(1, 10)],
                    help="held-out vo-synth worlds for gt and model (rendered into --cache on first use; default 01-09)")
    ap.add_argument("--noise-worlds", nargs="*", default=["01", "02", "03"],
                    help="worlds for the noisy-gt poor prior (default 01 02 03; none: skip it)")
    ap.add_argument("--perfect-worlds", nargs="*", default=["01", "02", "03", "04", "05"],
                    help="worlds for relative-gt, the rendered depth as relative-unit depth (a perfect network; "
                         "default 01-05; none: skip it)")
    ap.add_argument("--frames", type=int, default=200, help="frames per world (default 200)")
    ap.add_argument("--noise", type=float, default=0.3, help="sigma of noisy-gt's log-normal per-pixel noise (default 0.3)")
    ap.add_argument("--kitti", type=Path, default=REPO.parent / "shared" / "data" / "kitti",
                    help="KITTI odometry root holding the real clip 06 (default ../shared/data/kitti)")
    ap.add_argument("--no-real", action="store_true", help="skip the real clip")
    ap.add_argument("--threads", type=int, default=2, help="threads for OpenCV and onnxruntime (default 2)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME=KEY=VALUE,...",
                    help="an extra bundle-adjustment variant: overrides joined by commas (repeatable)")
    ap.add_argument("--cache", type=Path, default=default_cache_dir().parent / "bench" / "worlds_200",
                    help="where the worlds are rendered (default: the benchmark's cache)")
    ap.add_argument("--work", type=Path, default=REPO / "outputs" / "bench_mapping", help="one JSON per finished run")
    ap.add_argument("--redo", action="store_true", help="run every case again, ignoring --work")
    ap.add_argument("--page", type=Path, default=REPO / "docs" / "MAPPING_RESULTS.md", help="the page to write")
    ap.add_argument("--json", type=Path, default=REPO / "docs" / "MAPPING_RESULTS.json", help="its figures")
    return ap


def _variants(extra: list[str], ap: argparse.ArgumentParser) -> dict[str, list[str]]:
    variants = dict(DEFAULT_VARIANTS)
    for spec in extra:
        name, _, overrides = spec.partition("=")
        if not name or not overrides or "=" not in overrides:
            ap.error(f"--variant {spec!r}: expected NAME=KEY=VALUE[,KEY=VALUE...]")
        variants[name] = overrides.split(",")
    return variants


def cases(args: argparse.Namespace, variants: dict[str, list[str]]) -> list[Case]:
    """Every run, worlds first (model, gt), then the poor priors, then the real clip."""
    out = [Case(w, d, v) for w in args.worlds for d in ("model", "gt") for v in variants]
    out += [Case(w, "relative-gt", v) for w in args.perfect_worlds for v in variants]
    out += [Case(w, "noisy-gt", v) for w in args.noise_worlds for v in variants]
    if not args.no_real:
        out += [Case("real", d, v) for d in ("model", "stereo", "plane") for v in variants]
    return out


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    from vo.errors import VoError

    ap = _parser()
    args = ap.parse_args(argv)
    variants = _variants(args.variant, ap)
    if not args.no_real and not (args.kitti / "sequences" / REAL_SEQ).is_dir():
        ap.error(f"--kitti {args.kitti}: no sequences/{REAL_SEQ} (pass --kitti DIR or --no-real)")
    args.work.mkdir(parents=True, exist_ok=True)
    todo = cases(args, variants)
    doc = {"settings": {"worlds": args.worlds, "frames": args.frames, "noise": args.noise, "real": not args.no_real,
                        "variants": variants}, "machine": machine(), "results": {}}
    bar = tqdm(todo, unit="run", dynamic_ncols=True)
    for case in bar:
        bar.set_description(case.key)
        path = args.work / (case.key.replace("/", "__") + ".json")
        if path.is_file() and not args.redo:
            doc["results"][case.key] = json.loads(path.read_text())
            continue
        try:
            row = run_case(case, args, variants)
        except KeyboardInterrupt:
            print(f"stopped during {case.key}; the finished runs are kept in {args.work} (run again to resume)",
                  file=sys.stderr)
            return 130
        except (VoError, OSError) as exc:
            print(f"{case.key}: {exc}", file=sys.stderr)
            continue
        path.write_text(json.dumps(row, indent=2))
        doc["results"][case.key] = row
        doc["written"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
        args.json.write_text(json.dumps(doc, indent=2))
        args.page.write_text(render(doc))
    doc["written"] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    args.json.write_text(json.dumps(doc, indent=2))
    args.page.write_text(render(doc))
    print(f"wrote {args.page} and {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
