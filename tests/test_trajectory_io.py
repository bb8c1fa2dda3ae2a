"""KITTI and TUM trajectory files: exact round trips and clear errors."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vo.errors import TrajectoryFileError
from vo.trajectory_io import read_kitti, read_trajectory, read_tum, write_kitti, write_tum


def _random_poses(rng: np.random.Generator, n: int = 50) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(rng.normal(scale=1.0, size=(n, 3))).as_matrix()
    T[:, :3, 3] = rng.normal(scale=300.0, size=(n, 3))
    return T


def test_kitti_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    T = _random_poses(rng)
    write_kitti(tmp_path / "a.txt", T)
    traj = read_kitti(tmp_path / "a.txt")
    np.testing.assert_allclose(traj.T_world_cam, T, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(traj.frame_ids, np.arange(len(T)))
    lines = (tmp_path / "a.txt").read_text().splitlines()
    assert all(len(line.split()) == 12 and not line.endswith(" ") for line in lines)


def test_kitti_indexed_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    T = _random_poses(rng, 10)
    ids = np.array([0, 1, 2, 5, 6, 9, 10, 20, 21, 30])
    write_kitti(tmp_path / "b.txt", T, frame_ids=ids)
    traj = read_kitti(tmp_path / "b.txt")
    np.testing.assert_array_equal(traj.frame_ids, ids)
    np.testing.assert_allclose(traj.T_world_cam, T, atol=1e-9)
    np.testing.assert_allclose(traj.timestamps, ids * 0.1)


def test_tum_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    T = _random_poses(rng)
    stamps = 1305031102.175304 + np.cumsum(rng.uniform(0.01, 0.1, len(T)))
    write_tum(tmp_path / "a.tum", T, stamps)
    traj = read_tum(tmp_path / "a.tum")
    np.testing.assert_allclose(traj.T_world_cam, T, atol=1e-9)
    np.testing.assert_allclose(traj.timestamps, stamps, rtol=0, atol=1e-6)
    assert read_trajectory(tmp_path / "a.tum").T_world_cam.shape == T.shape


def test_trailing_spaces_and_blank_lines(tmp_path: Path) -> None:
    row = "1 0 0 0 0 1 0 0 0 0 1 0"
    (tmp_path / "t.txt").write_text(f"{row} \n{row}\t\n\n\n")
    assert len(read_kitti(tmp_path / "t.txt")) == 2


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1\n", r"t.txt:1: a KITTI pose row needs 12 numbers .* got 11"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 nan 0 1 0 0 0 0 1 0\n", r"t.txt:2: NaN or Inf in the row"),
        ("1 0 0 0 0 1 0 x 0 0 1 0\n", r"t.txt:1: not a number"),
        ("2 0 0 0 0 1 0 0 0 0 1 0\n", r"t.txt:1: rotation is not orthonormal"),
        ("", r"t.txt: no poses in the file"),
    ],
)
def test_kitti_errors(tmp_path: Path, text: str, message: str) -> None:
    (tmp_path / "t.txt").write_text(text)
    with pytest.raises(TrajectoryFileError, match=message):
        read_kitti(tmp_path / "t.txt")


def test_printed_precision_is_reorthonormalised_with_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    R = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    row = " ".join(f"{x:.5f}" for x in np.hstack([R, [[1.0], [2.0], [3.0]]]).ravel())
    (tmp_path / "p.txt").write_text(row + "\n")
    with caplog.at_level(logging.WARNING):
        traj = read_kitti(tmp_path / "p.txt")
    assert "re-orthonormalised" in caplog.text
    R_back = traj.T_world_cam[0, :3, :3]
    np.testing.assert_allclose(R_back.T @ R_back, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R_back, R, atol=1e-5)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(TrajectoryFileError, match=r"nope.txt: trajectory file not found"):
        read_kitti(tmp_path / "nope.txt")


def test_tum_without_timestamps(tmp_path: Path) -> None:
    (tmp_path / "n.tum").write_text("0 0 0 0 0 0 1\n")
    with pytest.raises(TrajectoryFileError, match=r"n.tum:1: a TUM row needs 8 numbers .*no timestamp column"):
        read_tum(tmp_path / "n.tum")


def test_real_ground_truth_reads_cleanly(kitti_root: Path) -> None:
    traj = read_kitti(kitti_root / "poses" / "06.txt")
    assert len(traj) == 51
    assert 55.0 < traj.path_length() < 65.0
