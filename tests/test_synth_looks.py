"""vo-synth looks: a varied look changes how a world looks, not its geometry, and stays photometrically
consistent enough to train on; the classic look is what it always was."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tests.test_synth import PHOTOMETRIC_BOUND, _gray, _photometric_error, _visible
from training.config import DataConfig
from training.data.build import settings_digest
from training.data.clips import synthetic_clips
from vo.cli import synth as synth_cli
from vo.data.kitti import KittiOdometrySequence
from vo.data.synth import ensure_sequence
from vo.data.synth.appearance import Appearance
from vo.data.synth.writer import make_params, sequence_look
from vo.errors import ConfigError, DataError
from vo.geometry import relative_pose, se3_exp

FRAMES = 3


@pytest.fixture(scope="module")
def both(tmp_path_factory: pytest.TempPathFactory) -> tuple[KittiOdometrySequence, KittiOdometrySequence]:
    base = tmp_path_factory.mktemp("looks")
    seqs = []
    for look in ("classic", "varied"):
        root = ensure_sequence(base / look, "57", frames=FRAMES, seed=57, look=look, progress=False)
        seqs.append(KittiOdometrySequence(root, "57", camera=2, with_depth=True))
    return seqs[0], seqs[1]


def test_a_varied_look_keeps_the_geometry_and_changes_the_images(both) -> None:
    classic, varied = both
    np.testing.assert_array_equal(classic.gt.T_world_cam, varied.gt.T_world_cam)
    for t in range(FRAMES):
        a, b = classic[t], varied[t]
        np.testing.assert_array_equal(a.depth, b.depth)
        diff = np.abs(a.image.astype(np.float32) - b.image.astype(np.float32))
        assert diff.mean() > 8.0, f"frame {t}: the varied look is hardly different ({diff.mean():.1f} grey levels)"


def test_a_varied_world_is_still_photometrically_consistent(both) -> None:
    """With its sensor noise, blur and vignetting, frame t+1 warped into t with the true depth and pose
    still matches far better than with a 1 degree pose error (the signal training relies on)."""
    _, seq = both
    for t in range(FRAMES - 1):
        ref, src = seq[t], seq[t + 1]
        T_src_ref = relative_pose(src.T_world_cam_gt, ref.T_world_cam_gt)
        mask = _visible(ref.depth, src.depth, T_src_ref, seq.K)
        g_ref, g_src = _gray(ref.image), _gray(src.image)
        good = _photometric_error(g_ref, g_src, ref.depth, T_src_ref, seq.K, mask)
        yaw = _photometric_error(g_ref, g_src, ref.depth, se3_exp([0, np.radians(1.0), 0, 0, 0, 0]) @ T_src_ref,
                                 seq.K, mask)
        look = sequence_look(make_params("57", frames=FRAMES, seed=57, look="varied"))
        assert good < PHOTOMETRIC_BOUND + 1.5 * look.noise, f"frame {t}: {good:.2f} grey levels with the truth"
        assert yaw > 2.0 * good, f"frame {t}: a 1 degree error ({yaw:.2f}) is not clearly worse than the truth ({good:.2f})"


def test_looks_are_drawn_per_world_and_reproducible() -> None:
    looks = [sequence_look(make_params(s, seed=int(s), look="varied")) for s in ("50", "51", "52", "53", "54")]
    assert sequence_look(make_params("50", seed=50, look="varied")) == looks[0]
    assert len({lk.textures.seed for lk in looks}) == 5
    elevations = [lk.sun_elevation_deg for lk in looks]
    assert all(25.0 <= e <= 75.0 for e in elevations) and np.ptp(elevations) > 5.0
    assert len({lk.noise for lk in looks}) == 5 and all(lk != Appearance() for lk in looks)
    assert sequence_look(make_params("50", seed=50)) == Appearance()


def test_the_classic_look_keeps_old_caches_valid_and_a_varied_one_is_recorded(tmp_path: Path) -> None:
    classic = make_params("05", frames=2).to_json()
    assert "look" not in classic and "appearance" not in classic
    varied = make_params("05", frames=2, look="varied").to_json()
    assert varied["look"] == "varied" and varied["appearance"] == json.loads(json.dumps(varied["appearance"]))
    with pytest.raises(DataError, match="unknown look 'oil'"):
        make_params("05", look="oil").to_json()


def test_training_renders_a_varied_look_beside_the_classic_one(tmp_path: Path) -> None:
    clips = synthetic_clips(tmp_path, ["58"], frames=3, width=64, height=24, cameras=[2], look="varied")
    assert (tmp_path / "look-varied" / "sequences" / "58" / "synth.json").is_file()
    assert not (tmp_path / "sequences").exists()
    assert clips[0].name.startswith("synthetic-varied/58")
    with pytest.raises(ConfigError, match="data.synth_look='oil'"):
        synthetic_clips(tmp_path, ["58"], frames=3, width=64, height=24, look="oil")
    plain = DataConfig()
    assert settings_digest(plain) != settings_digest(DataConfig(synth_look="varied"))
    assert settings_digest(plain) == settings_digest(DataConfig(synth_look="classic"))


def test_cli_look_option(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert synth_cli.main(["--out", str(tmp_path), "--seq", "06", "--frames", "1", "--width", "64", "--height", "24",
                           "--look", "varied", "--no-progress"]) == 0
    recorded = json.loads((tmp_path / "sequences" / "06" / "synth.json").read_text())
    assert recorded["look"] == "varied" and recorded["appearance"]["noise"] >= 0.0
    with pytest.raises(SystemExit):
        synth_cli.main(["--out", str(tmp_path), "--seq", "06", "--look", "oil"])
    assert "invalid choice: 'oil'" in capsys.readouterr().err
