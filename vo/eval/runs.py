"""Reading ``vo-run`` output folders (``NN.txt``, ``NN_gt.txt``, optional ``NN_raw.txt``, ``run.json``)."""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo.errors import DataError, TrajectoryFileError
from vo.eval.evaluate import TrajectoryEvaluation, evaluate_trajectory
from vo.eval.inputs import read_pair

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunData:
    """One evaluated run folder."""

    folder: Path
    label: str  # folder name plus the depth source, e.g. "run_a (depth=gt)"
    sequence: str
    info: dict  # run.json
    evaluation: TrajectoryEvaluation  # of NN.txt
    raw_evaluation: TrajectoryEvaluation | None  # of NN_raw.txt (before pose-graph smoothing)
    dvo_failed_rows: np.ndarray  # rows of NN.txt whose frame had dvo_ok false


def _read_info(folder: Path) -> dict:
    path = folder / "run.json"
    try:
        info = json.loads(path.read_text())
    except FileNotFoundError:
        raise DataError(f"{folder}: no run.json; is this a vo-run output folder?") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: cannot read run.json ({exc})") from None
    if not isinstance(info, dict):
        raise DataError(f"{path}: run.json must hold a JSON object")
    return info


def _sequence(folder: Path, info: dict) -> str:
    sequence = info.get("sequence")
    if sequence is not None:
        return str(sequence)
    candidates = sorted(p.name[: -len("_gt.txt")] for p in folder.glob("*_gt.txt"))
    if len(candidates) != 1:
        raise DataError(f"{folder}: run.json names no sequence and there is not exactly one NN_gt.txt")
    return candidates[0]


def _dvo_failed_rows(info: dict, frame_ids: np.ndarray, path: Path) -> np.ndarray:
    """Rows of the estimate whose run.json frame record says ``dvo_ok: false``.

    Records correspond to rows one to one when the counts agree; otherwise they are matched by
    their ``index`` against the estimate's frame ids (index-prefixed files).
    """
    frames = info.get("frames") or []
    if len(frames) == len(frame_ids):
        return np.array([row for row, f in enumerate(frames) if not f.get("dvo_ok", True)], dtype=np.int64)
    row_of_id = {int(i): row for row, i in enumerate(frame_ids)}
    failed = [row_of_id.get(int(f.get("index", -1))) for f in frames if not f.get("dvo_ok", True)]
    if frames and any(row is None for row in failed):
        log.warning("%s: %d frame records for %d poses; some DVO failures cannot be placed", path, len(frames), len(frame_ids))
    return np.array(sorted(row for row in failed if row is not None), dtype=np.int64)


def load_run(folder: str | os.PathLike) -> RunData:
    """Read and evaluate one run folder (its estimate must have ground truth, ``NN_gt.txt``)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder")
    info = _read_info(folder)
    sequence = _sequence(folder, info)
    gt_path, est_path, raw_path = (folder / f"{sequence}{suffix}.txt" for suffix in ("_gt", "", "_raw"))
    if not gt_path.exists():
        raise TrajectoryFileError(f"{gt_path}: no ground truth for this run; vo-report needs it")
    gt, est, match = read_pair(gt_path, est_path)
    evaluation = evaluate_trajectory(gt, est, match=match)
    raw_evaluation = None
    if raw_path.exists():
        gt_raw, raw, raw_match = read_pair(gt_path, raw_path)
        raw_evaluation = evaluate_trajectory(gt_raw, raw, match=raw_match)
    depth = info.get("depth")
    label = folder.resolve().name + (f" (depth={Path(str(depth)).name})" if depth else "")
    failed = _dvo_failed_rows(info, est.frame_ids, folder / "run.json")
    return RunData(folder, label, sequence, info, evaluation, raw_evaluation, failed)
