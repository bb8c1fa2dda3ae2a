"""Write synthetic sequences in the KITTI odometry or KITTI raw layout, atomically, with a cache.

Odometry layout (readable by :class:`vo.data.kitti.KittiOdometrySequence`)::

    ROOT/sequences/NN/image_2/000000.png ...  left colour camera (camera 2)
    ROOT/sequences/NN/image_3/                right colour camera, 0.54 m to the right
    ROOT/sequences/NN/depth_2/                z-depth of camera 2, uint16 metres x 256, 0 = sky / beyond 255 m
    ROOT/sequences/NN/calib.txt               P0..P3 (P0 = P2, P1 = P3 = P2 shifted by the baseline)
    ROOT/sequences/NN/times.txt               10 Hz
    ROOT/sequences/NN/synth.json              the arguments that made it (the cache key), and the
                                              camera height above the road (1.65 m, as KITTI's)
    ROOT/poses/NN.txt                         T_world_cam of camera 2 (= camera 0), first = identity

Raw layout (readable by :class:`vo.data.kitti.KittiRawDrive`)::

    ROOT/2000_01_01/calib_cam_to_cam.txt      P_rect_00..P_rect_03
    ROOT/2000_01_01/2000_01_01_drive_00NN_sync/image_0{2,3}/data/0000000000.png, timestamps.txt

A sequence is rendered into a hidden temporary folder that is renamed into place last, so an
interrupted run never leaves a sequence that looks complete.

The sequence id (and seed) picks the world; the number of frames does not change it, loops aside:
the default drive is generated for 4000 frames and a sequence takes its first ``frames`` poses,
and the street is laid out along them plus 100 more, so a longer sequence starts with the same
images (only content beyond the laid-out street, more than about 100 m past the last frame, can
differ), except where the longer path comes back near itself: objects are kept off every pass, so
a loop changes the street at its start too (world 25's 600-frame drive returns to its first pose
at frame 540, and its first frames differ from a 100-frame rendering's).

With ``poses`` (a real trajectory, e.g. a whole KITTI sequence), the street is laid out along the
poses; where they come back to a place at another height, every frame is rendered with the view
of the world its pass sees (see :class:`vo.data.synth.world.Relief`). :func:`sequence_world`
gives the poses and the world without rendering, for checks (``tools/synth_world_check.py``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
import tempfile
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter1d
from tqdm import tqdm

from vo.data.images import write_depth_png, write_png
from vo.data.synth import materials as mat
from vo.data.synth.appearance import LOOKS, Appearance, sample_appearance
from vo.data.synth.render import RenderedFrame, Renderer
from vo.data.synth.world import CAMERA_HEIGHT_M, World, build_world, default_trajectory, rebase
from vo.errors import DataError, TrajectoryFileError
from vo.geometry import intrinsics_matrix, resize_intrinsics
from vo.trajectory_io import atomic_write_text, read_trajectory, write_kitti

log = logging.getLogger(__name__)

#: Bump when the rendering changes, so that cached sequences are rendered again. 5: worlds along
#: trajectories that come back near themselves show each pass its own ground; tight corners are
#: built up; the road past the last pose keeps its grade.
SYNTH_VERSION = 5
BASELINE_M = 0.54
FRAME_RATE_HZ = 10.0
RAW_DATE = "2000_01_01"
#: KITTI's rectified colour camera (1242 x 375), scaled to the rendered size.
_KITTI_K = intrinsics_matrix(721.5377, 721.5377, 609.5593, 172.854)
_KITTI_SIZE = (1242, 375)
_MAX_DEPTH_M = 255.0
LAYOUTS = ("odometry", "raw")
_LOOKAHEAD_FRAMES = 100  # the street is laid out this far past the last frame
#: The default drive is generated for this many frames (or more when asked for), and a sequence
#: takes its first ones, so ``frames`` does not change the drive or the world around it.
_DRIVE_FRAMES = 4000


@dataclasses.dataclass(frozen=True)
class SynthParams:
    """Everything that determines a synthetic sequence (and its cache key)."""

    seq: str
    frames: int = 200
    width: int = 416
    height: int = 128
    seed: int = 0
    layout: str = "odometry"
    poses_file: str | None = None
    poses_sha256: str | None = None
    exposure_changes: bool = False
    moving_object: bool = False
    look: str = "classic"
    version: int = SYNTH_VERSION

    def to_json(self) -> dict:
        """The parameters plus the fixed rig geometry (camera height above the road, stereo baseline)
        and, for a varied look, the look drawn (the classic look is left out: older copies stay valid)."""
        params = dataclasses.asdict(self)
        if self.look == "classic":
            del params["look"]
        else:
            params["appearance"] = json.loads(json.dumps(sequence_look(self).to_json()))
        return {**params, "camera_height_m": CAMERA_HEIGHT_M, "baseline_m": BASELINE_M}


def normalize_seq(seq: str | int) -> str:
    """``9`` and ``"9"`` become ``"09"`` (the KITTI reader's convention); other names are kept."""
    return f"{int(seq):02d}" if str(seq).isdigit() else str(seq)


def synth_intrinsics(width: int, height: int) -> np.ndarray:
    """3x3 intrinsics of the synthetic cameras: KITTI's colour camera resized to ``width x height``."""
    return resize_intrinsics(_KITTI_K, _KITTI_SIZE, (width, height))


def default_cache_dir() -> Path:
    """``$VO_CACHE_DIR/synthetic`` if set, else ``~/.cache/ddvo-vo/synthetic``."""
    base = os.environ.get("VO_CACHE_DIR")
    return Path(base) / "synthetic" if base else Path.home() / ".cache" / "ddvo-vo" / "synthetic"


def _seed_sequence(seq: str, seed: int) -> np.random.SeedSequence:
    return np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *seq.encode()])


def sequence_look(params: SynthParams) -> Appearance:
    """The sequence's appearance: the classic look, or one drawn from its id and seed (``varied``)."""
    if params.look not in LOOKS:
        raise DataError(f"unknown look {params.look!r}: use one of {', '.join(LOOKS)}")
    if params.look == "classic":
        return Appearance()
    rng = np.random.default_rng(_seed_sequence(params.seq, params.seed).spawn(5)[3])
    return sample_appearance(rng, materials=mat.CLOUDS + 1)


def sequence_trajectory(params: SynthParams) -> np.ndarray:
    """Left-camera poses T_world_cam (N, 4, 4) of a sequence, first = identity, without rendering."""
    return _trajectories(params)[0]


def _trajectories(params: SynthParams) -> tuple[np.ndarray, np.ndarray]:
    """(camera poses, the longer path the street is laid out along: the drive continues past the end)."""
    if params.poses_file is None:
        traj_seed = _seed_sequence(params.seq, params.seed).spawn(3)[0]
        drive = default_trajectory(max(_DRIVE_FRAMES, params.frames + _LOOKAHEAD_FRAMES),
                                   np.random.default_rng(traj_seed))
        return drive[: params.frames], drive[: params.frames + _LOOKAHEAD_FRAMES]
    trajectory = read_trajectory(params.poses_file)
    if len(trajectory) < params.frames:
        raise TrajectoryFileError(
            f"{params.poses_file}: {len(trajectory)} poses, fewer than the {params.frames} frames asked for"
        )
    T = rebase(trajectory.T_world_cam[: params.frames])
    return T, T


def exposure_gains(params: SynthParams) -> np.ndarray:
    """Per-frame exposure gain: 1 unless ``exposure_changes`` (then a smooth 0.6-1.5 wander)."""
    if not params.exposure_changes:
        return np.ones(params.frames)
    rng = np.random.default_rng(_seed_sequence(params.seq, params.seed).spawn(3)[2])
    walk = gaussian_filter1d(rng.standard_normal(max(_DRIVE_FRAMES, params.frames) + 40), 6.0)[20:-20]
    walk = walk / max(float(np.abs(walk).max()), 1e-9)
    return np.exp(0.4 * walk[: params.frames])


def _matrix_text(values: np.ndarray) -> str:
    return " ".join(f"{x:.12e}" for x in np.asarray(values, np.float64).reshape(-1))


def _projections(K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(P_left, P_right) 3x4: P_right has -fx * baseline in its fourth column (KITTI)."""
    P_left = np.hstack([K, np.zeros((3, 1))])
    P_right = P_left.copy()
    P_right[0, 3] = -K[0, 0] * BASELINE_M
    return P_left, P_right


def _odometry_calib(K: np.ndarray) -> str:
    P_left, P_right = _projections(K)
    rows = [("P0", P_left), ("P1", P_right), ("P2", P_left), ("P3", P_right)]
    return "".join(f"{name}: {_matrix_text(P)}\n" for name, P in rows)


def _raw_calib(K: np.ndarray, width: int, height: int) -> str:
    P_left, P_right = _projections(K)
    lines = ["calib_time: 01-Jan-2000 00:00:00", "corner_dist: 9.950000e-02"]
    for cam, P in enumerate((P_left, P_right, P_left, P_right)):
        lines += [f"S_rect_{cam:02d}: {float(width):.6e} {float(height):.6e}",
                  f"R_rect_{cam:02d}: {_matrix_text(np.eye(3))}",
                  f"P_rect_{cam:02d}: {_matrix_text(P)}"]
    return "\n".join(lines) + "\n"


def raw_drive_dir(root: str | os.PathLike, seq: str | int) -> Path:
    """The KITTI raw drive folder that ``layout="raw"`` writes for ``seq`` (a number)."""
    seq = normalize_seq(seq)
    if not seq.isdigit():
        raise DataError(f"the raw layout needs a numeric sequence id (drive number), got {seq!r}")
    return Path(root) / RAW_DATE / f"{RAW_DATE}_drive_{int(seq):04d}_sync"


def _target_dir(root: Path, params: SynthParams) -> Path:
    return root / "sequences" / params.seq if params.layout == "odometry" else raw_drive_dir(root, params.seq)


def is_complete(root: str | os.PathLike, params: SynthParams) -> bool:
    """Whether ``root`` holds a complete sequence made with exactly ``params``."""
    root = Path(root)
    marker = _target_dir(root, params) / "synth.json"
    if not marker.is_file():
        return False
    try:
        recorded = json.loads(marker.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if params.layout == "odometry" and not (root / "poses" / f"{params.seq}.txt").is_file():
        return False
    return recorded == params.to_json()


def write_sequence(root: str | os.PathLike, params: SynthParams, *, progress: bool = True) -> Path:
    """Render ``params`` into ``root`` (replacing an older synthetic copy); returns the sequence folder."""
    if params.layout not in LAYOUTS:
        raise DataError(f"unknown layout {params.layout!r}: use one of {', '.join(LAYOUTS)}")
    if params.frames < 1 or params.width < 8 or params.height < 8:
        raise DataError(f"need at least 1 frame and 8x8 pixels, got {params.frames} frames at {params.width}x{params.height}")
    root = Path(root)
    target = _target_dir(root, params)
    T_world_cam, T_layout = _trajectories(params)
    if target.exists():
        if not (target / "synth.json").is_file():
            raise DataError(f"{target}: exists and is not a synthetic sequence (no synth.json); refusing to overwrite it")
        shutil.rmtree(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    K = synth_intrinsics(params.width, params.height)
    if params.layout == "raw":
        _write_raw_calib(target.parent / "calib_cam_to_cam.txt", _raw_calib(K, params.width, params.height))
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.partial-", dir=target.parent))
    try:
        _render_into(tmp, params, T_world_cam, T_layout, K, progress)
        if params.layout == "odometry":
            write_kitti(root / "poses" / f"{params.seq}.txt", T_world_cam)
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("wrote synthetic sequence %s (%d frames, %dx%d) to %s", params.seq, params.frames, params.width,
             params.height, target)
    return target


def _write_raw_calib(path: Path, text: str) -> None:
    if path.is_file() and path.read_text() != text:
        raise DataError(f"{path}: holds a different calibration (another image size?); use another --out for this size")
    if not path.is_file():
        atomic_write_text(path, text)


def sequence_world(params: SynthParams) -> tuple[np.ndarray, World]:
    """The camera poses (N, 4, 4) and the world of a sequence, exactly as they are rendered.

    For checks and benchmarks that need the geometry without rendering every frame.
    """
    T_world_cam, T_layout = _trajectories(params)
    return T_world_cam, _world(params, T_layout)


def _world(params: SynthParams, T_layout: np.ndarray) -> World:
    world_seed = _seed_sequence(params.seq, params.seed).spawn(3)[1]
    return build_world(T_layout, np.random.default_rng(world_seed), moving_object=params.moving_object)


def _render_into(folder: Path, params: SynthParams, T_world_cam: np.ndarray, T_layout: np.ndarray, K: np.ndarray,
                 progress: bool) -> None:
    world = _world(params, T_layout)
    look = sequence_look(params)
    renderer = Renderer(world, K, params.width, params.height, BASELINE_M, look=None if params.look == "classic" else look)
    gains = exposure_gains(params)
    noise_seed = _seed_sequence(params.seq, params.seed).spawn(5)[4]
    if params.layout == "odometry":
        dirs = {k: folder / k for k in ("image_2", "image_3", "depth_2")}
        names = [f"{i:06d}.png" for i in range(params.frames)]
    else:
        dirs = {"image_2": folder / "image_02" / "data", "image_3": folder / "image_03" / "data"}
        names = [f"{i:010d}.png" for i in range(params.frames)]
    for d in dirs.values():
        d.mkdir(parents=True)
    # One thread renders (open3d's ray casting is multi-threaded itself and holds the GIL; more
    # rendering threads only contend for it); PNG encoding, which releases the GIL, overlaps in a
    # second one. Every frame is a pure function of its index: the files do not depend on timing.
    with ThreadPoolExecutor(max_workers=1) as pool:
        pending: deque[Future] = deque()
        for i in tqdm(range(params.frames), desc=f"vo-synth {params.seq}", unit="frame", disable=not progress):
            mover = None if world.T_world_mover is None else world.T_world_mover[i]
            noise = None if look.noise == 0.0 else np.random.default_rng([*noise_seed.generate_state(2), i])
            frame = renderer.render(T_world_cam[i], frame=i, T_world_mover=mover, gain=float(gains[i]), noise_rng=noise)
            pending.append(pool.submit(_write_frame, dirs, names[i], frame))
            while len(pending) > 4:
                pending.popleft().result()
        for future in pending:
            future.result()
    times = np.arange(params.frames) / FRAME_RATE_HZ
    if params.layout == "odometry":
        (folder / "calib.txt").write_text(_odometry_calib(K))
        (folder / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    else:
        start = datetime(2000, 1, 1)
        stamps = "".join(f"{(start + timedelta(seconds=float(t))).strftime('%Y-%m-%d %H:%M:%S.%f')}000\n" for t in times)
        for cam in ("image_02", "image_03"):
            (folder / cam / "timestamps.txt").write_text(stamps)
    (folder / "synth.json").write_text(json.dumps(params.to_json(), indent=2, sort_keys=True) + "\n")


def _write_frame(dirs: dict[str, Path], name: str, frame: RenderedFrame) -> None:
    write_png(dirs["image_2"] / name, frame.left)
    write_png(dirs["image_3"] / name, frame.right)
    if "depth_2" in dirs:
        write_depth_png(dirs["depth_2"] / name, _storable(frame.depth_left))


def _storable(depth: np.ndarray) -> np.ndarray:
    """Depth beyond what a uint16 PNG holds (255.99 m) becomes 0 (unknown), not a clipped value."""
    return np.where(depth <= _MAX_DEPTH_M, depth, 0.0)


def ensure_sequence(
    root: str | os.PathLike,
    seq: str | int,
    *,
    frames: int = 200,
    width: int = 416,
    height: int = 128,
    seed: int = 0,
    layout: str = "odometry",
    poses: str | os.PathLike | None = None,
    exposure_changes: bool = False,
    moving_object: bool = False,
    look: str = "classic",
    progress: bool = True,
) -> Path:
    """Render the synthetic sequence into ``root`` unless a complete copy with these arguments exists.

    Returns ``root`` (a KITTI odometry root, or the raw root holding ``2000_01_01/``). With
    ``poses`` (a KITTI or TUM file), the camera follows its first ``frames`` poses; ``look`` is
    ``classic`` or ``varied`` (:mod:`vo.data.synth.appearance`).
    """
    root = Path(root)
    params = make_params(seq, frames=frames, width=width, height=height, seed=seed, layout=layout, poses=poses,
                         exposure_changes=exposure_changes, moving_object=moving_object, look=look)
    if is_complete(root, params):
        log.debug("synthetic sequence %s already in %s", params.seq, root)
        return root
    write_sequence(root, params, progress=progress)
    return root


def make_params(
    seq: str | int,
    *,
    frames: int = 200,
    width: int = 416,
    height: int = 128,
    seed: int = 0,
    layout: str = "odometry",
    poses: str | os.PathLike | None = None,
    exposure_changes: bool = False,
    moving_object: bool = False,
    look: str = "classic",
) -> SynthParams:
    """The :class:`SynthParams` of these arguments (a poses file is recorded by path and content hash)."""
    return SynthParams(
        seq=normalize_seq(seq), frames=int(frames), width=int(width), height=int(height), seed=int(seed),
        layout=layout, poses_file=None if poses is None else str(Path(poses).resolve()),
        poses_sha256=None if poses is None else _poses_digest(Path(poses)),
        exposure_changes=bool(exposure_changes), moving_object=bool(moving_object), look=str(look),
    )


def _poses_digest(path: Path) -> str:
    if not path.is_file():
        raise TrajectoryFileError(f"{path}: trajectory file not found")
    return hashlib.sha256(path.read_bytes()).hexdigest()
