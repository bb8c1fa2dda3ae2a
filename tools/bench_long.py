"""Long-drive benchmark: ``vo-run`` along every KITTI odometry trajectory, like the KITTI leaderboard.

For each ground-truth trajectory 00-10 (``../shared/data/kitti_gt_poses``, every frame: 23,201 in
all) a synthetic street is rendered along it once (``vo-synth --poses``, cached in ``--cache``),
then ``vo-run`` tracks it with each depth source (``gt``, ``stereo``, ``model``), each run in its
own process so that its peak memory is its own. Per sequence and depth source the table gives the
KITTI devkit's t_err % and r_err deg/100 m (segments 100..800 m, every 10 frames; Sim(3)-aligned
as the monocular leaderboards report them, and unaligned), ATE after SE(3) and Sim(3), frames/s,
peak RSS (vo-run's own ``VmHWM``, in run.json), frames DVO could not track, dropped frames,
pose-graph fallbacks, the cores other processes kept busy meanwhile (frames/s means little unless
that is near 0), and whether the run failed.

Resumable: a (sequence, depth) whose result is in ``--out`` is not run again (``--redo`` runs it
anyway); the table is rewritten after every run, so an interrupted benchmark keeps what it did.
One sequence at a time: ``--seq 09``. Several processes can share one ``--out`` (e.g. one per
core): each claims a sequence before it starts on it (``OUT/claims/NN``, taken over when the
process that claimed it is gone).

    .venv/bin/python tools/bench_long.py [--seq 00 ... 10] [--depth gt stereo model]
        [--cache DIR] [--out DIR] [--table docs/LONG_DRIVE.md] [--redo]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from bench import LoadMeter  # noqa: E402

from vo.cpu_info import describe_cpu  # noqa: E402
from vo.data.synth.writer import ensure_sequence  # noqa: E402
from vo.trajectory_io import read_kitti  # noqa: E402

SEQUENCES = [f"{i:02d}" for i in range(11)]
DEPTHS = ("gt", "stereo", "model")
GT_POSES = REPO.parent / "shared" / "data" / "kitti_gt_poses"
#: Targets of the benchmark (issue 11): no crash; with ground-truth depth t_err under 1 %; peak
#: memory at 4541 frames of 00 within 100 MB of that at 271 frames of 04.
T_ERR_GT_TARGET = 1.0
RSS_FLAT_MB = 100.0


@dataclass
class LongRun:
    """One (sequence, depth source) run of the benchmark."""

    seq: str
    depth: str
    frames: int
    path_m: float
    exit_code: int
    wall_s: float
    peak_rss_mb: float
    fps: float | None = None
    t_err_sim3: float | None = None
    r_err_sim3: float | None = None
    t_err_none: float | None = None
    r_err_none: float | None = None
    ate_se3_m: float | None = None
    ate_sim3_m: float | None = None
    failed_frames: int | None = None
    dropped_frames: int | None = None
    graph_fallbacks: int | None = None
    failure: str | None = None
    rss_source: str = "wait4"  # "VmHWM" when vo-run recorded its own peak
    overrides: str = ""  # the key=value overrides the run was given (empty: the default config)
    other_cores: float | None = None  # cores other processes kept busy during the run (frames/s is comparable only near 0)


def _sequence_id(value: str) -> str:
    """A ``--seq`` value; a ``key=value`` there is a config override that ``--seq`` swallowed."""
    if "=" in value:
        raise argparse.ArgumentTypeError(f"{value!r} is a config override, not a sequence: put key=value "
                                         "overrides before --seq, or after --")
    return value


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bench_long.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seq", nargs="+", type=_sequence_id, default=SEQUENCES,
                   help="sequences 00-10 to run (default: all eleven); overrides go before it or after --")
    p.add_argument("--depth", nargs="+", default=list(DEPTHS), choices=DEPTHS,
                   help="depth sources (default: gt stereo model)")
    p.add_argument("--poses", type=Path, default=GT_POSES,
                   help="folder of KITTI ground-truth trajectories NN.txt (default ../shared/data/kitti_gt_poses)")
    p.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "ddvo-vo" / "long",
                   help="where the rendered worlds are kept (KITTI odometry layout; default ~/.cache/ddvo-vo/long)")
    p.add_argument("--out", type=Path, default=REPO / "outputs" / "bench_long",
                   help="run folders and results.json (default outputs/bench_long)")
    p.add_argument("--table", type=Path, default=REPO / "docs" / "LONG_DRIVE.md",
                   help="the markdown table written after every run (default docs/LONG_DRIVE.md; JSON beside it)")
    p.add_argument("--redo", action="store_true", help="run again what already has a result")
    p.add_argument("--threads", type=int, default=0, help="vo-run --threads (default: library choice)")
    p.add_argument("extra", nargs="*", metavar="key=value", help="config overrides passed to every vo-run")
    return p


def render(seq: str, poses_dir: Path, cache: Path) -> Path:
    """The world along ``poses_dir/seq.txt``, rendered into ``cache`` unless already there."""
    poses = poses_dir / f"{seq}.txt"
    if not poses.is_file():
        raise SystemExit(f"error: {poses}: ground-truth trajectory not found (see ../shared/README.md)")
    frames = len(read_kitti(poses))
    return ensure_sequence(cache, seq, frames=frames, poses=poses, progress=True)


def run_one(seq: str, depth: str, root: Path, out: Path, threads: int, extra: list[str]) -> LongRun:
    """``vo-run`` in a child process; its figures from run.json and its peak RSS from wait4."""
    run_dir = out / f"{seq}_{depth}"
    cmd = [sys.executable, "-c", "from vo.cli.entry_points import run; run()", "--root", str(root), "--seq", seq,
           "--depth", depth, "--out", str(run_dir), "--no-progress", "--threads", str(threads), *extra]
    start = time.perf_counter()
    meter = LoadMeter()
    log_path = out / f"{seq}_{depth}.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=REPO)
        _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    code = os.waitstatus_to_exitcode(status)
    gt = read_kitti(root / "poses" / f"{seq}.txt")
    result = LongRun(seq=seq, depth=depth, frames=len(gt), path_m=gt.path_length(), exit_code=code, wall_s=wall,
                     peak_rss_mb=usage.ru_maxrss / 1024, overrides=" ".join(extra),
                     other_cores=meter.result()["other_cores"])
    info_path = run_dir / "run.json"
    if not info_path.is_file():
        tail = log_path.read_text(errors="replace").strip().splitlines()[-1:] or ["no output"]
        result.failure = f"exit {code}, nothing written: {tail[0][:200]}"
        return result
    info = json.loads(info_path.read_text())
    if info.get("peak_rss_mb") is not None:  # vo-run's own VmHWM: wait4's includes our size at fork
        result.peak_rss_mb = float(info["peak_rss_mb"])
        result.rss_source = "VmHWM"
    ev = info.get("evaluation") or {}
    result.fps = info.get("fps")
    result.t_err_sim3, result.r_err_sim3 = ev.get("kitti_t_err_pct[sim3]"), ev.get("kitti_r_err_deg_per_100m[sim3]")
    result.t_err_none, result.r_err_none = ev.get("kitti_t_err_pct[none]"), ev.get("kitti_r_err_deg_per_100m[none]")
    result.ate_se3_m, result.ate_sim3_m = ev.get("ate_rmse_m[se3]"), ev.get("ate_rmse_m[sim3]")
    result.failed_frames = info.get("num_failed_frames")
    result.dropped_frames = len(info.get("dropped_frames") or [])
    result.graph_fallbacks = (info.get("graph") or {}).get("fallbacks")
    failure = info.get("failure")
    if failure:
        result.failure = f"{failure['stage']} at frame {failure['frame']}: {failure['error'][:200]}"
    return result


def claim(out: Path, seq: str) -> bool:
    """Take ``seq`` for this process, so that several processes can share the sequences of one
    benchmark (one per core): an exclusive claim file ``OUT/claims/NN`` holding the pid. A claim
    whose process is gone (killed, interrupted) is stale and taken over."""
    folder = out / "claims"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / seq
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            if _alive(path):
                return False
            path.unlink(missing_ok=True)
            continue
        os.write(fd, f"{os.getpid()}\n".encode())
        os.close(fd)
        return True
    return False


def _alive(claim_file: Path) -> bool:
    """Whether the process named in a claim file still runs."""
    try:
        pid = int(claim_file.read_text().strip() or 0)
    except (ValueError, FileNotFoundError):
        return False
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def release(out: Path, seq: str) -> None:
    (out / "claims" / seq).unlink(missing_ok=True)


def load_results(path: Path) -> dict[str, LongRun]:
    """Every result saved so far (by any process)."""
    if not path.is_file():
        return {}
    return {k: LongRun(**v) for k, v in json.loads(path.read_text()).items()}


def save_result(path: Path, result: LongRun) -> dict[str, LongRun]:
    """Add one result to ``path`` (re-read first: other processes may have added theirs), atomically."""
    results = load_results(path)
    results[f"{result.seq}_{result.depth}"] = result
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps({k: asdict(v) for k, v in results.items()}, indent=1) + "\n")
    os.replace(tmp, path)
    return results


def _fmt(value: float | int | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def write_table(results: dict[str, LongRun], path: Path, elapsed_note: str) -> None:
    """The markdown table (and ``path`` with ``.json``) of every result so far."""
    rows = sorted(results.values(), key=lambda r: (r.seq, DEPTHS.index(r.depth)))
    lines = [
        "# Long-drive benchmark: vo-run along KITTI odometry trajectories 00-10",
        "",
        "Written by `python tools/bench_long.py` (the command, its protocol and its targets are in its",
        "docstring). Each world is a synthetic street rendered by `vo-synth --poses` along the official",
        "ground-truth trajectory (all frames, 416x128, colour camera 2); `vo-run` with its default",
        "config (and a run's `key=value` overrides, last column) tracks it with each depth source.",
        "t_err / r_err: KITTI devkit (segments 100..800 m,",
        "every 10 frames) after Sim(3) alignment and without alignment; ATE: evo APE RMSE after SE(3)",
        "and Sim(3). Peak RSS: the vo-run process's (`peak_rss_mb` in its run.json, VmHWM). Failed frames: DVO did not converge, the",
        "pose is the motion model's. Graph fallbacks: online smoother steps re-seeded after a gtsam error.",
        "Other cores: how many cores other processes kept busy during the run (`/proc/stat`, the benchmark's",
        "own CPU time taken out; - where it was not recorded): frames/s is comparable between runs only near 0.",
        "",
        f"Machine: {describe_cpu()}. {elapsed_note}",
        "",
        "Peak RSS marked * came from wait4 before vo-run recorded its own (VmHWM): on Linux a child's",
        "ru_maxrss starts at the parent's size at fork, so it includes the benchmark process's (which",
        "renders the worlds); those figures are not the run's own. `--redo` measures them again.",
        "",
        "| seq | depth | frames | path m | t_err % sim3 | r_err °/100m sim3 | t_err % none | ATE SE(3) m "
        "| ATE Sim(3) m | frames/s | other cores | peak RSS MB | failed frames | graph fallbacks | exit | failure "
        "| overrides |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r.seq} | {r.depth} | {r.frames} | {r.path_m:.0f} | {_fmt(r.t_err_sim3, '.2f')} | "
            f"{_fmt(r.r_err_sim3, '.3f')} | {_fmt(r.t_err_none, '.2f')} | {_fmt(r.ate_se3_m, '.2f')} | "
            f"{_fmt(r.ate_sim3_m, '.2f')} | {_fmt(r.fps, '.1f')} | {_fmt(r.other_cores, '.2f')} | {r.peak_rss_mb:.0f}{'' if r.rss_source == 'VmHWM' else '*'} | "
            f"{_fmt(r.failed_frames, 'd')} | {_fmt(r.graph_fallbacks, 'd')} | {r.exit_code} | {r.failure or ''} | "
            f"{r.overrides} |"
        )
    lines += ["", "## Targets", ""] + [f"- {t}" for t in targets(results)] + [""]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, path)
    doc = {"machine": describe_cpu(), "runs": [asdict(r) for r in rows], "targets": targets(results)}
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(doc, indent=1) + "\n")
    os.replace(tmp, path.with_suffix(".json"))


def targets(results: dict[str, LongRun]) -> list[str]:
    """Each target of the benchmark, met or not, on the runs so far."""
    runs = list(results.values())
    crashed = [f"{r.seq}/{r.depth}" for r in runs if r.exit_code != 0]
    out = [f"No crash on any run: {'met' if not crashed else 'NOT met (' + ', '.join(crashed) + ')'} "
           f"({len(runs)} runs so far)."]
    gt = [r for r in runs if r.depth == "gt" and r.t_err_sim3 is not None]
    over = [f"{r.seq} ({r.t_err_sim3:.2f} %)" for r in gt if r.t_err_sim3 >= T_ERR_GT_TARGET]
    out.append(f"--depth gt t_err (Sim(3)) under {T_ERR_GT_TARGET:g} % on every sequence: "
               f"{'met' if gt and not over else 'NOT met: ' + ', '.join(over) if over else 'no run yet'}.")
    own = [r for r in runs if r.rss_source == "VmHWM"]
    rss = {r.seq: r.peak_rss_mb for r in own if r.depth == "model"} or {r.seq: r.peak_rss_mb for r in own}
    if "00" in rss and "04" in rss:
        diff = rss["00"] - rss["04"]
        out.append(f"Memory flat in sequence length (peak RSS of 00, 4541 frames, within {RSS_FLAT_MB:g} MB of 04, "
                   f"271 frames): {'met' if diff <= RSS_FLAT_MB else 'NOT met'} ({rss['00']:.0f} vs {rss['04']:.0f} MB).")
    return out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    print(describe_cpu(), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    results_path = args.out / "results.json"
    results = load_results(results_path)
    overrides = " ".join(args.extra)
    todo = [(s, d) for s in args.seq for d in args.depth
            if args.redo or f"{s}_{d}" not in results or results[f"{s}_{d}"].overrides != overrides]
    for s, d in todo:
        if f"{s}_{d}" in results and not args.redo:
            print(f"{s} {d}: done before with the overrides {results[f'{s}_{d}'].overrides!r}, "
                  f"not {overrides!r}: run again", flush=True)
    print(f"{len(todo)} runs to do, {len(results)} done before", flush=True)
    start = time.perf_counter()
    done = 0
    before = dict(results)
    for seq in tqdm(list(dict.fromkeys(s for s, _ in todo)), desc="sequences", unit="seq"):
        if not claim(args.out, seq):
            tqdm.write(f"{seq}: another bench_long process has it; skipped")
            continue
        # Another process sharing --out may have run this sequence meanwhile (and released it).
        now = load_results(results_path)
        depths = [d for s, d in todo if s == seq and now.get(f"{s}_{d}") == before.get(f"{s}_{d}")]
        if not depths:
            release(args.out, seq)
            tqdm.write(f"{seq}: done meanwhile by another bench_long process; skipped")
            continue
        root = render(seq, args.poses, args.cache)
        for depth in depths:
            result = run_one(seq, depth, root, args.out, args.threads, args.extra)
            results = save_result(results_path, result)
            done += 1
            write_table(results, args.table, f"The last invocation ran {done} of its {len(todo)} runs in "
                        f"{(time.perf_counter() - start) / 60:.0f} min (rendering included).")
            tqdm.write(f"{seq} {depth}: exit {result.exit_code}, t_err {_fmt(result.t_err_sim3, '.2f')} % (Sim(3)), "
                       f"ATE {_fmt(result.ate_sim3_m, '.2f')} m, {_fmt(result.fps, '.1f')} frames/s, "
                       f"{result.peak_rss_mb:.0f} MB, {result.failure or 'ok'}")
        release(args.out, seq)
    if not todo and results:
        missing = [f"{q}/{d}" for q in SEQUENCES for d in DEPTHS if f"{q}_{d}" not in results]
        write_table(results, args.table, f"Rewritten from results.json: {len(results)} runs done"
                    + (f"; not yet: {', '.join(missing)} (run `python tools/bench_long.py`)." if missing else "."))
    for line in targets(results):
        print(line)
    print(f"wrote {args.table} and {args.table.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
