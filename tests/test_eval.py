"""Trajectory evaluation against the numbers of evo and kitti-odom-eval, snippet ATE, bad input, vo-eval."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_path

from vo.cli import eval as eval_cli
from vo.errors import TrajectoryFileError
from vo.eval import evaluate_trajectory, read_pair
from vo.eval.kitti_devkit import segment_errors
from vo.eval.snippet import read_snippet_folder, snippet_ate, snippet_ate_of_snippets
from vo.geometry import make_pose, se3_exp
from vo.trajectory_io import Trajectory, read_kitti, read_trajectory, write_kitti, write_tum

# evo's stored APE results (translation part, SE(3) Umeyama) for KITTI 00, ../shared/README.md.
EVO_KITTI00 = {
    "ORB": {"rmse": 1.3034497, "mean": 1.1569971, "median": 1.0656248, "std": 0.6002823, "max": 3.5879491},
    "SPTAM": {"rmse": 3.7384879, "mean": 3.4909766, "median": 3.6425846, "std": 1.3376748, "max": 7.7689774},
}

# kitti-odom-eval on result/example_1: (t_err %, r_err deg/100 m, ATE m), ../shared/README.md.
KITTI_ODOM_EVAL_EXAMPLE_1 = {
    "09": {
        "none": (2.6068429, 0.2877072, 17.9190548),
        "se3": (2.6068429, 0.2877072, 10.8802785),
        "sim3": (2.5275351, 0.2877072, 10.7294995),
        "scale": (2.6664417, 0.2877072, 17.8832280),
    },
    "10": {
        "none": (2.2931741, 0.3693347, 9.0351334),
        "se3": (2.2931741, 0.3693347, 3.7206682),
        "sim3": (2.2211922, 0.3693347, 3.3562346),
        "scale": (2.2838985, 0.3693347, 9.0322811),
    },
}


def _trajectory(T: np.ndarray) -> Trajectory:
    return Trajectory(np.asarray(T), np.arange(len(T)) * 0.1, np.arange(len(T), dtype=np.int64))


def _random_walk(rng: np.random.Generator, frames: int, step: float = 1.0) -> np.ndarray:
    """Forward motion along z with random turns, ``step`` metres a frame."""
    T = [np.eye(4)]
    for _ in range(frames - 1):
        twist = np.concatenate([rng.normal(0.0, 0.03, 3), [0.0, 0.0, step] + rng.normal(0.0, 0.05, 3)])
        T.append(T[-1] @ se3_exp(twist))
    return np.stack(T)


def _similarity(T: np.ndarray, R: np.ndarray, t: np.ndarray, s: float) -> np.ndarray:
    """Express poses in another world frame with another scale: p -> s R p + t."""
    out = np.einsum("ij,njk->nik", make_pose(R, t), T)
    out[:, :3, 3] = s * (R @ T[:, :3, 3].T).T + t
    return out


# --- agreement with the tools people cite ---------------------------------------------------


@pytest.mark.parametrize("name", sorted(EVO_KITTI00))
def test_ape_se3_matches_evo_stored_results(name):
    folder = shared_path("reference", "evo_kitti00")
    gt, est, match = read_pair(folder / "KITTI_00_gt.txt", folder / f"KITTI_00_{name}.txt")
    ev = evaluate_trajectory(gt, est, alignments=("se3",), match=match)
    for statistic, expected in EVO_KITTI00[name].items():
        assert ev.alignments["se3"].ate[statistic] == pytest.approx(expected, abs=1e-6), statistic
        assert ev.to_dict()[f"ate_{statistic}_m[se3]"] == ev.alignments["se3"].ate[statistic]


@pytest.mark.parametrize("seq", sorted(KITTI_ODOM_EVAL_EXAMPLE_1))
def test_kitti_odom_eval_table(seq):
    gt, est, match = read_pair(
        shared_path("kitti_gt_poses", f"{seq}.txt"), shared_path("reference", "kitti_odom_eval_example_1", f"{seq}.txt")
    )
    values = evaluate_trajectory(gt, est, match=match).to_dict()
    for alignment, (t_err, r_err, ate) in KITTI_ODOM_EVAL_EXAMPLE_1[seq].items():
        assert values[f"kitti_t_err_pct[{alignment}]"] == pytest.approx(t_err, rel=1e-6), alignment
        assert values[f"kitti_r_err_deg_per_100m[{alignment}]"] == pytest.approx(r_err, rel=1e-6), alignment
        assert values[f"ate_rmse_m[{alignment}]"] == pytest.approx(ate, rel=1e-6), alignment
    # Scale-only is kitti-odom-eval's uncentred least squares, not evo's correct_only_scale.
    assert values["align_scale[scale]"] != pytest.approx(values["align_scale[sim3]"], rel=1e-3)


# --- alignment invariants on synthetic data ---------------------------------------------------


def test_similarity_transformed_estimate_is_exact_under_sim3_and_scale(rng):
    T_gt = _random_walk(rng, 400)
    R = se3_exp([0.3, -0.2, 0.5, 0, 0, 0])[:3, :3]
    T_est = _similarity(T_gt, R, np.array([5.0, -2.0, 40.0]), 0.37)
    values = evaluate_trajectory(_trajectory(T_gt), _trajectory(T_est)).to_dict()
    for alignment in ("sim3", "scale"):
        assert values[f"ate_max_m[{alignment}]"] < 1e-9
        assert values[f"kitti_t_err_pct[{alignment}]"] < 1e-9
        assert values[f"rpe_trans_rmse_m[{alignment},delta=1frame]"] < 1e-9
        assert values[f"align_scale[{alignment}]"] == pytest.approx(1 / 0.37, rel=1e-12)
    assert values["kitti_r_err_deg_per_100m[none]"] < 1e-6
    # Without scale every relative translation is 63 % short.
    assert values["rpe_trans_mean_m[se3,delta=1frame]"] == pytest.approx(0.63 * 1.0, rel=0.01)
    assert values["kitti_segments[none]"] > 50
    assert values["snippet_ate_mean_m[5-frame,per-snippet-scale]"] < 1e-12


def test_skipped_frames_use_only_segments_with_both_ends(rng, tmp_path):
    T_gt = _random_walk(rng, 500)
    T_est = T_gt @ np.stack([se3_exp(rng.normal(0.0, 0.01, 6)) for _ in T_gt])
    keep = np.sort(rng.choice(500, size=350, replace=False))
    keep[0] = 0
    write_kitti(tmp_path / "gt.txt", T_gt)
    write_kitti(tmp_path / "est.txt", T_est[keep], frame_ids=keep)
    gt, est, match = read_pair(tmp_path / "gt.txt", tmp_path / "est.txt")
    assert match == "frame_id" and list(est.frame_ids) == list(keep)
    ev = evaluate_trajectory(gt, est, alignments=("none",))
    full = segment_errors(T_gt, T_est)
    present = np.isin(full.first_row, keep) & np.isin(_last_rows(T_gt, full), keep)
    assert len(ev.alignments["none"].segments) == present.sum() > 0
    assert ev.to_dict()["kitti_t_err_pct[none]"] == pytest.approx(100 * full.t_err_per_m[present].mean(), rel=1e-9)
    assert ev.to_dict()["num_matched_poses"] == 350


def _last_rows(T_gt: np.ndarray, segments) -> np.ndarray:
    xyz = T_gt[:, :3, 3]
    distance = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])
    return np.array([np.flatnonzero(distance > distance[f] + L)[0] for f, L in zip(segments.first_row, segments.length_m, strict=True)])


def test_tum_files_are_matched_by_timestamp(rng, tmp_path):
    T_gt = _random_walk(rng, 300)
    T_est = _similarity(T_gt @ np.stack([se3_exp(rng.normal(0.0, 0.01, 6)) for _ in T_gt]), np.eye(3), np.zeros(3), 0.5)
    stamps = 1000.0 + 0.1 * np.arange(300)
    keep = np.arange(0, 300, 2)
    write_tum(tmp_path / "gt.tum", T_gt, stamps)
    write_tum(tmp_path / "est.tum", T_est[keep], stamps[keep] + rng.uniform(-0.004, 0.004, keep.size))
    gt, est, match = read_pair(tmp_path / "gt.tum", tmp_path / "est.tum")
    assert match == "timestamp"
    by_time = evaluate_trajectory(gt, est, match=match).to_dict()
    reference = evaluate_trajectory(
        _trajectory(T_gt), Trajectory(T_est[keep], stamps[keep], keep.astype(np.int64))
    ).to_dict()
    assert by_time["num_matched_poses"] == 150
    for key in ("ate_rmse_m[sim3]", "ate_rmse_m[scale]", "kitti_t_err_pct[sim3]", "rpe_rot_rmse_deg[sim3,delta=1frame]"):
        assert by_time[key] == pytest.approx(reference[key], rel=1e-6), key


# --- snippet ATE --------------------------------------------------------------------------------


def test_snippet_ate_zero_for_ground_truth_and_per_snippet_scale(rng):
    T_gt = _random_walk(rng, 60)
    assert snippet_ate(T_gt, T_gt).errors.max() < 1e-12
    result = snippet_ate(T_gt, _similarity(T_gt, se3_exp([0.1, 0.2, 0.3, 0, 0, 0])[:3, :3], np.ones(3), 3.0))
    assert len(result.errors) == 56 and result.mean < 1e-12
    # A pose network's snippets: each in its own frame and with its own scale.
    snippets = []
    for first in range(0, 56, 3):
        R = se3_exp(np.concatenate([rng.normal(0.0, 1.0, 3), [0, 0, 0]]))[:3, :3]
        snippets.append((first, _similarity(T_gt[first : first + 5], R, rng.normal(0.0, 9.0, 3), rng.uniform(0.1, 10))))
    result = snippet_ate_of_snippets(_trajectory(T_gt), snippets)
    assert len(result.errors) == len(snippets) and result.errors.max() < 1e-10


def test_snippet_ate_analytic_value():
    """Straight line, v metres a frame; every odd frame displaced sideways by d.

    Relative to any snippet's first frame the estimate has 2 frames off by d sideways, so with
    g = v^2 * (0+1+4+9+16) = 30 v^2 and e = g + 2 d^2: s = g / e, the residual is g - g^2/e =
    2 d^2 g / e, and the error is sqrt(2 d^2 g / e) / 5 (divided by 5 OUTSIDE the root).
    """
    v, d = 1.3, 0.2
    T_gt = np.stack([make_pose(np.eye(3), [0.0, 0.0, v * k]) for k in range(40)])
    T_est = T_gt.copy()
    T_est[1::2, 0, 3] += d
    g, e = 30 * v**2, 30 * v**2 + 2 * d**2
    expected = np.sqrt(2 * d**2 * g / e) / 5
    result = snippet_ate(T_gt, T_est)
    assert result.errors == pytest.approx(np.full(36, expected), rel=1e-12)
    assert result.mean == pytest.approx(expected, rel=1e-12) and result.std < 1e-12
    # A straight line has no Umeyama alignment (evo refuses the rank-1 covariance): left out.
    ev = evaluate_trajectory(_trajectory(T_gt), _trajectory(T_est))
    assert set(ev.alignments) == {"none", "scale"}
    values = ev.to_dict()
    assert "ate_rmse_m[sim3]" not in values
    assert values["snippet_ate_mean_m[5-frame,per-snippet-scale]"] == pytest.approx(expected, rel=1e-12)
    assert values["snippet_count[5-frame,per-snippet-scale]"] == 36


def test_snippet_folder_as_sfmlearner_writes_it(rng, tmp_path):
    T_gt = _random_walk(rng, 30)
    noisy = T_gt @ np.stack([se3_exp(rng.normal(0.0, 0.02, 6)) for _ in T_gt])
    expected = snippet_ate(T_gt, noisy)
    for first in range(26):
        relative = np.linalg.inv(noisy[first]) @ noisy[first : first + 5]
        write_tum(tmp_path / f"{first:06d}.txt", relative, 0.1 * np.arange(first, first + 5))
    result = snippet_ate_of_snippets(_trajectory(T_gt), read_snippet_folder(tmp_path))
    assert result.errors == pytest.approx(expected.errors, rel=1e-9)
    assert result.mean > 1e-3
    with pytest.raises(TrajectoryFileError, match="not all in the ground truth"):
        snippet_ate_of_snippets(_trajectory(T_gt[:20]), read_snippet_folder(tmp_path))


# --- bad input ------------------------------------------------------------------------------------

_ROW = "1 0 0 0 0 1 0 0 0 0 1 {z}"


def _write(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def test_different_pose_counts_name_both_files(tmp_path):
    gt = _write(tmp_path / "gt.txt", [_ROW.format(z=k) for k in range(10)])
    est = _write(tmp_path / "est.txt", [_ROW.format(z=k) for k in range(8)])
    with pytest.raises(TrajectoryFileError, match=r"est\.txt: 8 poses but the ground truth .*gt\.txt has 10"):
        read_pair(gt, est)


def test_estimate_frames_missing_from_ground_truth(tmp_path):
    gt = _write(tmp_path / "gt.txt", [_ROW.format(z=k) for k in range(10)])
    est = _write(tmp_path / "est.txt", [f"{k} " + _ROW.format(z=k) for k in (0, 5, 12)])
    with pytest.raises(TrajectoryFileError, match=r"est\.txt: frame ids 12\.\.12 .* not in the ground truth"):
        read_pair(gt, est)


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1 nan", r"bad\.txt:3: NaN or Inf"),
        ("1 0 0 0 0 1 0 0 0 0 1", r"bad\.txt:3: a KITTI pose row needs 12 numbers .* got 11"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0", r"bad\.txt:3: a KITTI pose row needs 12 numbers .* got 14"),
        ("1 0.2 0 0 0 1 0 0 0 0 1 0", r"bad\.txt:3: rotation is not orthonormal"),
        ("2 0 0 0 0 2 0 0 0 0 2 0", r"bad\.txt:3: rotation is not orthonormal"),
    ],
)
def test_bad_kitti_rows_name_file_and_line(tmp_path, row, message):
    path = _write(tmp_path / "bad.txt", [_ROW.format(z=0), _ROW.format(z=1), row])
    with pytest.raises(TrajectoryFileError, match=message):
        read_trajectory(path)


def test_small_rotation_deviation_is_reorthonormalised_with_warning(tmp_path, caplog):
    c, s = np.cos(0.1), np.sin(0.1)
    printed = f"{c:.4f} {-s:.4f} 0 0 {s:.4f} {c:.4f} 0 0 0 0 1 2"  # 4 digits: |R^T R - I| ~ 5e-5
    path = _write(tmp_path / "printed.txt", [_ROW.format(z=0), printed])
    with caplog.at_level(logging.WARNING, logger="vo.trajectory_io"):
        trajectory = read_trajectory(path)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("printed.txt: 1 rotations" in m and "re-orthonormalised" in m for m in warnings), warnings
    R = trajectory.T_world_cam[1, :3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12
    assert np.allclose(R, [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-4)


def test_tum_file_without_timestamps(tmp_path):
    path = _write(tmp_path / "no_time.tum", ["0 0 0 0 0 0 1", "0 0 1 0 0 0 1"])
    with pytest.raises(TrajectoryFileError, match=r"no_time\.tum:1: a TUM row needs 8 numbers.*got 7.*timestamp"):
        read_trajectory(path, "tum")
    with pytest.raises(TrajectoryFileError, match=r"no_time\.tum:1: 7 values.*without its timestamp"):
        read_trajectory(path)


def test_trailing_spaces_and_blank_lines_read_fine(tmp_path):
    path = tmp_path / "loose.txt"
    path.write_text("".join(_ROW.format(z=k) + "  \t\n" for k in range(5)) + "\n\n   \n")
    trajectory = read_trajectory(path)
    assert len(trajectory) == 5 and trajectory.T_world_cam[4, 2, 3] == 4.0


# --- vo-eval --------------------------------------------------------------------------------------


def test_vo_eval_cli_end_to_end(rng, tmp_path, capsys):
    T_gt = _random_walk(rng, 300)
    T_est = _similarity(T_gt @ np.stack([se3_exp(rng.normal(0.0, 0.005, 6)) for _ in T_gt]), np.eye(3), np.zeros(3), 2.0)
    write_kitti(tmp_path / "gt.txt", T_gt)
    write_kitti(tmp_path / "est.txt", T_est)
    out = tmp_path / "sub" / "eval.json"
    assert eval_cli.main(["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"), "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert all(name in printed for name in ("none", "se3", "sim3", "scale", "snippet ATE"))
    values = json.loads(out.read_text())
    expected = evaluate_trajectory(read_kitti(tmp_path / "gt.txt"), read_kitti(tmp_path / "est.txt")).to_dict()
    for key in ("ate_rmse_m[sim3]", "kitti_t_err_pct[se3]", "kitti_t_err_pct[sim3,L=100m]", "align_scale[sim3]"):
        assert values[key] == pytest.approx(expected[key], rel=1e-12)
    assert values["align_scale[sim3]"] == pytest.approx(0.5, rel=0.02)
    assert f"{values['ate_rmse_m[sim3]']:.4f}" in printed
    assert eval_cli.main(["--gt", str(tmp_path / "gt.txt"), "--est", str(tmp_path / "est.txt"), "--align", "sim3",
                          "--json", str(out)]) == 0
    values = json.loads(out.read_text())
    assert "ate_rmse_m[sim3]" in values and "ate_rmse_m[se3]" not in values


def test_vo_eval_cli_reports_bad_input_in_one_line(tmp_path, capsys):
    from vo.cli.entry_points import _launch

    gt = _write(tmp_path / "gt.txt", [_ROW.format(z=k) for k in range(10)])
    est = _write(tmp_path / "est.txt", [_ROW.format(z=k) for k in range(9)])
    assert _launch("vo.cli.eval", ["--gt", str(gt), "--est", str(est)]) == 1
    assert "error:" in capsys.readouterr().err
