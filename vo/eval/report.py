"""``report.html`` (self-contained, images as data URIs) and ``report.md`` (PNGs beside it) for runs.

The report is first built as a list of blocks (headings, tables, figures, preformatted text),
then rendered twice; both files hold the same numbers. evo result files (``evo/*.zip``) are
saved beside them so that ``evo_res`` can compare runs.
"""

from __future__ import annotations

import base64
import copy
import datetime
import html
import io
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo.eval import plots
from vo.eval.evaluate import SCALE_DRIFT_WINDOW_M, TrajectoryEvaluation
from vo.eval.runs import RunData
from vo.trajectory_io import atomic_write_bytes

#: Alignment of the trajectory figures (monocular estimates have no metric scale).
PLOT_ALIGNMENT = "sim3"


@dataclass(frozen=True)
class Heading:
    level: int
    text: str


@dataclass(frozen=True)
class Paragraph:
    text: str


@dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]


@dataclass(frozen=True)
class Image:
    name: str  # file name under figures/
    png: bytes
    caption: str


@dataclass(frozen=True)
class Preformatted:
    summary: str
    text: str


Block = Heading | Paragraph | Table | Image | Preformatted


@dataclass(frozen=True)
class ReportFiles:
    html: Path
    markdown: Path
    figures: tuple[Path, ...]
    evo_results: tuple[Path, ...]


def _fmt(value: float | None, digits: int = 4) -> str:
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.{digits}f}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_") or "run"


def _entries(run: RunData) -> list[tuple[str, TrajectoryEvaluation]]:
    entries = [(run.label, run.evaluation)]
    if run.raw_evaluation is not None:
        entries.append((f"{run.label} [raw, before pose graph]", run.raw_evaluation))
    return entries


def _comparison_table(runs: Sequence[RunData]) -> Table:
    header = (
        "run",
        "t_err % [se3, devkit]",
        "r_err deg/100m [se3, devkit]",
        "t_err % [sim3, devkit]",
        "ATE rmse m [se3]",
        "ATE rmse m [sim3]",
        "ATE rmse m [scale]",
        "RPE trans rmse m [sim3, 1 frame]",
        "snippet ATE m [5-frame] mean ± std",
        "DVO failures",
        "fps",
    )
    rows = []
    for run in runs:
        for label, ev in _entries(run):
            d = ev.to_dict()
            snippet = f"{_fmt(ev.snippet.mean)} ± {_fmt(ev.snippet.std)}"
            rows.append((
                label,
                _fmt(d.get("kitti_t_err_pct[se3]")),
                _fmt(d.get("kitti_r_err_deg_per_100m[se3]")),
                _fmt(d.get("kitti_t_err_pct[sim3]")),
                _fmt(d.get("ate_rmse_m[se3]")),
                _fmt(d.get("ate_rmse_m[sim3]")),
                _fmt(d.get("ate_rmse_m[scale]")),
                _fmt(d.get("rpe_trans_rmse_m[sim3,delta=1frame]")),
                snippet,
                str(len(run.dvo_failed_rows)),
                _fmt(run.info.get("fps"), 2),
            ))
    return Table(header, tuple(rows))


def _metrics_table(ev: TrajectoryEvaluation) -> Table:
    header = (
        "alignment",
        "t_err % [devkit]",
        "r_err deg/100m [devkit]",
        "ATE rmse m",
        "ATE mean m",
        "ATE median m",
        "ATE std m",
        "ATE max m",
        "RPE trans rmse m [1 frame]",
        "RPE rot rmse deg [1 frame]",
        "RPE trans rmse m [100 m]",
        "RPE rot rmse deg [100 m]",
        "scale",
    )
    d = ev.to_dict()
    rows = []
    for name in ev.alignments:
        rows.append((
            name,
            _fmt(d.get(f"kitti_t_err_pct[{name}]")),
            _fmt(d.get(f"kitti_r_err_deg_per_100m[{name}]")),
            *(_fmt(d.get(f"ate_{s}_m[{name}]")) for s in ("rmse", "mean", "median", "std", "max")),
            _fmt(d.get(f"rpe_trans_rmse_m[{name},delta=1frame]")),
            _fmt(d.get(f"rpe_rot_rmse_deg[{name},delta=1frame]")),
            _fmt(d.get(f"rpe_trans_rmse_m[{name},delta=100m]")),
            _fmt(d.get(f"rpe_rot_rmse_deg[{name},delta=100m]")),
            _fmt(d.get(f"align_scale[{name}]")),
        ))
    return Table(header, tuple(rows))


def _segment_table(ev: TrajectoryEvaluation) -> Table | None:
    lengths = sorted({length for r in ev.alignments.values() for length in r.segments.per_length()})
    if not lengths:
        return None
    header = ("alignment", *(f"t_err % / r_err deg/100m [L={length:g} m]" for length in lengths))
    rows = []
    for name, result in ev.alignments.items():
        per_length = result.segments.per_length()
        cells = [
            f"{_fmt(per_length[x][0], 3)} / {_fmt(per_length[x][1], 3)} (n={per_length[x][2]})" if x in per_length else "-"
            for x in lengths
        ]
        rows.append((name, *cells))
    return Table(header, tuple(rows))


def _failed_mask(run: RunData, ev: TrajectoryEvaluation) -> np.ndarray:
    return np.isin(ev.est_rows, run.dvo_failed_rows)


def _sequence_blocks(sequence: str, runs: Sequence[RunData]) -> list[Block]:
    blocks: list[Block] = [Heading(2, f"Sequence {sequence}"), Heading(3, "All runs")]
    blocks.append(_comparison_table(runs))
    seq = _slug(sequence)
    xyz_gt = runs[0].evaluation.T_gt[:, :3, 3]
    series = [
        plots.Series(run.label, run.evaluation.alignments[PLOT_ALIGNMENT].T_est_aligned[:, :3, 3], _failed_mask(run, run.evaluation))
        for run in runs
        if PLOT_ALIGNMENT in run.evaluation.alignments
    ]
    blocks.append(Image(
        f"{seq}_trajectories.png",
        plots.trajectories_png(xyz_gt, series, title=f"Sequence {sequence}: top-down (x-z), {PLOT_ALIGNMENT}-aligned"),
        f"Sequence {sequence}: trajectories seen from above (x right, z forward), each estimate "
        f"{PLOT_ALIGNMENT}-aligned to the ground truth; red crosses: frames where DVO failed.",
    ))
    segment_series = [
        (label, ev.alignments["se3"].segments, ev.alignments["sim3"].segments)
        for run in runs
        for label, ev in _entries(run)
        if {"se3", "sim3"} <= set(ev.alignments)
    ]
    blocks.append(Image(
        f"{seq}_segment_errors.png",
        plots.segment_errors_png(segment_series),
        "KITTI devkit t_err and r_err by segment length (solid: SE(3)-aligned = no alignment, dashed: Sim(3)).",
    ))
    drift = [(label, ev.scale_drift_distance_m, ev.scale_drift) for run in runs for label, ev in _entries(run)]
    blocks.append(Image(
        f"{seq}_scale_drift.png",
        plots.scale_drift_png(drift, window_m=SCALE_DRIFT_WINDOW_M),
        f"Scale drift: Sim(3) scale of windows of {SCALE_DRIFT_WINDOW_M:g} m of ground-truth path, one every 10 frames "
        "(1 = right scale; above 1 the estimate is too small there).",
    ))
    for run in runs:
        blocks.extend(_run_blocks(run))
    return blocks


def _run_blocks(run: RunData) -> list[Block]:
    blocks: list[Block] = [Heading(3, run.label), Paragraph(f"Folder: {run.folder}")]
    for label, ev in _entries(run):
        if label != run.label:
            blocks.append(Heading(4, label))
        blocks.append(Paragraph(
            f"{ev.num_est_poses} estimated poses, {len(ev.gt_rows)} matched by {ev.matched_by}; "
            f"ground-truth path {ev.gt_path_length_m:.1f} m. Snippet ATE (5-frame, per-snippet scale, "
            f"{len(ev.snippet.errors)} snippets): {_fmt(ev.snippet.mean)} ± {_fmt(ev.snippet.std)} m."
        ))
        blocks.append(_metrics_table(ev))
        segment_table = _segment_table(ev)
        if segment_table is not None:
            blocks.append(segment_table)
    ev = run.evaluation
    if PLOT_ALIGNMENT in ev.alignments:
        aligned = ev.alignments[PLOT_ALIGNMENT]
        blocks.append(Image(
            f"{_slug(run.sequence)}_{_slug(run.label)}_error.png",
            plots.error_along_png(
                ev.T_gt[:, :3, 3], aligned.T_est_aligned[:, :3, 3], aligned.ate_errors, _failed_mask(run, ev),
                title=f"{run.label}: position error along the trajectory [{PLOT_ALIGNMENT}]",
            ),
            f"{run.label}: the estimate ({PLOT_ALIGNMENT}-aligned) coloured by its position error; red crosses: DVO failed.",
        ))
    frames = run.info.get("frames") or []
    failed_ids = [int(f.get("index", i)) for i, f in enumerate(frames) if not f.get("dvo_ok", True)]
    shown = ", ".join(str(i) for i in failed_ids[:30]) + (" ..." if len(failed_ids) > 30 else "")
    blocks.append(Paragraph(f"DVO failures: {len(failed_ids)} of {len(frames)} frames" + (f" (frames {shown})." if failed_ids else ".")))
    timings = run.info.get("timings_s") or {}
    if timings:
        total = timings.get("total")
        rows = tuple(
            (stage, _fmt(float(seconds), 3), _fmt(100.0 * float(seconds) / total, 1) if total else "-")
            for stage, seconds in timings.items()
        )
        blocks.append(Table(("stage", "time s", "% of total"), rows))
    facts = {key: run.info.get(key) for key in ("dataset", "sequence", "camera", "depth", "num_frames", "fps", "interrupted", "git_revision")}
    blocks.append(Table(("run", "value"), tuple((k, str(v)) for k, v in facts.items() if v is not None)))
    blocks.append(Preformatted("configuration (merged)", json.dumps(run.info.get("config", {}), indent=2, sort_keys=True)))
    return blocks


def _html_table(table: Table) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in table.header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in table.rows)
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


_CSS = """
body { font-family: sans-serif; margin: 2em; max-width: 1400px; color: #222; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.85em; }
th, td { border: 1px solid #bbb; padding: 0.25em 0.5em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #eee; }
figure { margin: 1em 0; }
figcaption { font-size: 0.85em; color: #555; max-width: 60em; }
img { max-width: 100%; }
pre { background: #f6f6f6; padding: 0.8em; font-size: 0.8em; overflow-x: auto; }
"""


def render_html(title: str, blocks: Sequence[Block]) -> str:
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>",
             f"<style>{_CSS}</style></head><body>", f"<h1>{html.escape(title)}</h1>"]
    for block in blocks:
        if isinstance(block, Heading):
            parts.append(f"<h{block.level}>{html.escape(block.text)}</h{block.level}>")
        elif isinstance(block, Paragraph):
            parts.append(f"<p>{html.escape(block.text)}</p>")
        elif isinstance(block, Table):
            parts.append(_html_table(block))
        elif isinstance(block, Image):
            data = base64.b64encode(block.png).decode("ascii")
            alt = html.escape(block.caption, quote=True)
            parts.append(f"<figure><img src='data:image/png;base64,{data}' alt='{alt}'>"
                         f"<figcaption>{html.escape(block.caption)}</figcaption></figure>")
        elif isinstance(block, Preformatted):
            parts.append(f"<details><summary>{html.escape(block.summary)}</summary><pre>{html.escape(block.text)}</pre></details>")
    parts.append("</body></html>")
    return "\n".join(parts)


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|")


def render_markdown(title: str, blocks: Sequence[Block], figures_dir: str) -> str:
    lines = [f"# {title}", ""]
    for block in blocks:
        if isinstance(block, Heading):
            lines += ["#" * block.level + " " + block.text, ""]
        elif isinstance(block, Paragraph):
            lines += [block.text, ""]
        elif isinstance(block, Table):
            lines.append("| " + " | ".join(_md_cell(h) for h in block.header) + " |")
            lines.append("|" + "---|" * len(block.header))
            lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
            lines.append("")
        elif isinstance(block, Image):
            lines += [f"![{block.caption}]({figures_dir}/{block.name})", "", f"*{block.caption}*", ""]
        elif isinstance(block, Preformatted):
            lines += [f"**{block.summary}**", "", "```", block.text, "```", ""]
    return "\n".join(lines)


def _save_evo_results(runs: Sequence[RunData], out_dir: Path) -> list[Path]:
    from evo.tools.file_interface import save_res_file  # evo.tools pulls in rosbags: only here

    paths = []
    for run in runs:
        for label, ev in _entries(run):
            for name, result in ev.alignments.items():
                evo_result = copy.deepcopy(result.ape_result)
                evo_result.info["est_name"] = f"{label} [{name}]"
                buffer = io.BytesIO()
                save_res_file(buffer, evo_result)
                path = out_dir / "evo" / f"{_slug(run.sequence)}_{_slug(label)}_ape_{name}.zip"
                atomic_write_bytes(path, buffer.getvalue())
                paths.append(path)
    return paths


def write_report(runs: Sequence[RunData], out_dir: str | os.PathLike) -> ReportFiles:
    """Write ``report.html``, ``report.md``, ``figures/*.png`` and ``evo/*.zip`` into ``out_dir``."""
    out_dir = Path(out_dir)
    by_sequence: dict[str, list[RunData]] = {}
    for run in runs:
        by_sequence.setdefault(run.sequence, []).append(run)
    now = datetime.datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z")
    blocks: list[Block] = [
        Paragraph(f"{len(runs)} run(s), generated {now}."),
        Paragraph(
            "Protocols: t_err/r_err are the KITTI devkit's (segments of 100..800 m starting every 10 frames, "
            "mean over segments) after the named alignment; ATE and RPE are evo's APE/RPE after both "
            "trajectories start at the same pose and the named alignment (se3/sim3: Umeyama; scale: "
            "least-squares scale about the first pose, as kitti-odom-eval); snippet ATE is the 5-frame "
            "SfMLearner metric (own origin and scale per snippet, error divided by 5 outside the root). "
            "See docs/evaluation.md."
        ),
    ]
    for sequence, seq_runs in by_sequence.items():
        blocks.extend(_sequence_blocks(sequence, seq_runs))
    title = "Trajectory report"
    figures = []
    for block in blocks:
        if isinstance(block, Image):
            path = out_dir / "figures" / block.name
            atomic_write_bytes(path, block.png)
            figures.append(path)
    evo_paths = _save_evo_results(runs, out_dir)
    blocks.append(Paragraph(
        "evo result files (compare with: evo_res evo/*_ape_se3.zip): " + ", ".join(f"evo/{p.name}" for p in evo_paths)
    ))
    html_path, md_path = out_dir / "report.html", out_dir / "report.md"
    atomic_write_bytes(html_path, render_html(title, blocks).encode("utf-8"))
    atomic_write_bytes(md_path, render_markdown(title, blocks, "figures").encode("utf-8"))
    return ReportFiles(html_path, md_path, tuple(figures), tuple(evo_paths))
