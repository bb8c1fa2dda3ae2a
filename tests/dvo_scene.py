"""Test scenes for DVO / tracking: a ray-cast world with exact depth, and the real TUM pairs.

World = a road-like corridor in the KITTI camera convention (x right, y down, z forward): a ground
plane ``ground_height`` below the origin, two side walls and a far wall, each coloured by a
multi-scale sum of sines of the 3D point (so the texture is fixed to the world and images of it
from different poses are consistent). Rendering is supersampled 2x and box-filtered.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from vo.geometry import intrinsics_matrix, make_pose, rotation_angle_deg, se3_exp, se3_inverse

K_416 = intrinsics_matrix(240.0, 245.0, 207.5, 63.5)


class PlaneWorld:
    """Planes ``n . X = c`` (world frame) with a procedural texture."""

    def __init__(self, seed: int = 0, ground_height: float = 1.65, half_width: float = 5.0,
                 far: float = 60.0, shift: float = 0.0):
        rng = np.random.default_rng(seed)
        self.planes = [
            (np.array([0.0, 1.0, 0.0]), ground_height),
            (np.array([1.0, 0.0, 0.0]), half_width + shift),
            (np.array([-1.0, 0.0, 0.0]), half_width - shift),
            (np.array([0.0, 0.0, 1.0]), far),
        ]
        n_waves = 24
        directions = rng.normal(size=(n_waves, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        wavelengths = np.exp(rng.uniform(np.log(0.3), np.log(4.0), n_waves))
        self.k = directions * (2 * np.pi / wavelengths)[:, None]
        self.phase = rng.uniform(0, 2 * np.pi, n_waves)
        self.amp = rng.uniform(0.5, 1.0, n_waves) * (wavelengths / wavelengths.max()) ** 0.3

    def texture(self, X: np.ndarray) -> np.ndarray:
        s = np.sin(X @ self.k.T + self.phase) @ self.amp
        return 128.0 + 90.0 * np.tanh(s / (0.6 * np.sqrt(np.sum(self.amp**2))))

    def _hit_distance(self, T_world_cam: np.ndarray, rays_cam: np.ndarray) -> np.ndarray:
        """Ray parameter of the nearest plane hit (= z-depth since rays have z = 1), inf if none."""
        R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
        rays = rays_cam @ R.T
        best = np.full(rays.shape[:-1], np.inf)
        for n, off in self.planes:
            denom = rays @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (off - n @ c) / denom
            best = np.minimum(best, np.where((denom > 1e-9) & (t > 0), t, np.inf))
        return best

    def render(self, T_world_cam: np.ndarray, K: np.ndarray = K_416, size: tuple[int, int] = (416, 128),
               supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """(image float32 0..255, z-depth float32 metres at pixel centres, 0 = no hit) of a pose."""
        W, H = size
        s = supersample
        u, v = np.meshgrid((np.arange(W * s) + 0.5) / s - 0.5, (np.arange(H * s) + 0.5) / s - 0.5)
        t = self._hit_distance(T_world_cam, _rays(u, v, K))
        hit = np.isfinite(t)
        X = T_world_cam[:3, 3] + (_rays(u, v, K) @ T_world_cam[:3, :3].T) * np.where(hit, t, 0.0)[..., None]
        image = np.where(hit, self.texture(X), 200.0)
        image = image.reshape(H, s, W, s).mean(axis=(1, 3)).astype(np.float32)
        uc, vc = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        depth = self._hit_distance(T_world_cam, _rays(uc, vc, K))
        return image, np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def _rays(u: np.ndarray, v: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)


def forward_trajectory(frames: int, step: float = 0.8, yaw_deg: float = 0.6, seed: int = 0) -> np.ndarray:
    """(frames, 4, 4) T_world_cam driving forward with a gentle, varying turn and small bumps."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for i in range(1, frames):
        yaw = np.radians(yaw_deg) * np.sin(0.25 * i) + rng.normal(0, np.radians(0.1))
        pitch = rng.normal(0, np.radians(0.1))
        xi = np.array([pitch, yaw, 0.0, rng.normal(0, 0.02), rng.normal(0, 0.01), step * (1 + 0.1 * rng.normal())])
        poses.append(poses[-1] @ se3_exp(xi))
    return np.stack(poses)


TUM_FR1_K = intrinsics_matrix(517.306408, 516.469215, 318.643040, 255.313989)
TUM_FR1_DIST = np.array([0.262383, -0.953104, -0.005358, 0.002628])
TUM_DEPTH_PER_METRE = 5000.0


@dataclass(frozen=True)
class RgbdPair:
    """Undistorted TUM fr1 pair: images uint8 (grey + RGB), depth metres (0 = none)."""

    ref_rgb: np.ndarray
    cur_rgb: np.ndarray
    ref_depth: np.ndarray
    cur_depth: np.ndarray | None
    K: np.ndarray
    T_cur_ref: np.ndarray

    @property
    def ref_gray(self) -> np.ndarray:
        return cv2.cvtColor(self.ref_rgb, cv2.COLOR_RGB2GRAY)

    @property
    def cur_gray(self) -> np.ndarray:
        return cv2.cvtColor(self.cur_rgb, cv2.COLOR_RGB2GRAY)


def _tum_pose(path: Path) -> np.ndarray:
    tx, ty, tz, qx, qy, qz, qw = np.loadtxt(path)
    return make_pose(Rotation.from_quat([qx, qy, qz, qw]).as_matrix(), [tx, ty, tz])


def load_tum_pair(case_dir: Path, *, undistort: bool = False) -> RgbdPair:
    """A ``tum_fr1xyz/case_N`` pair with the fr1 intrinsics.

    ``undistort=True`` undistorts images (bilinear) and depth (nearest neighbour) with the same
    map (``cv2.initUndistortRectifyMap``, ``K`` kept). It is off by default because it measurably
    hurts here: the fr1 depth is registered to the colour image by the sensor driver without the
    distortion model, and on both pairs DVO and Open3D both get lower pose errors and lower
    photometric residuals on the raw images (see tests/test_dvo.py).
    """
    h, w = 480, 640
    maps = cv2.initUndistortRectifyMap(TUM_FR1_K, TUM_FR1_DIST, None, TUM_FR1_K, (w, h), cv2.CV_32FC1)

    def rgb(name: str) -> np.ndarray:
        img = cv2.cvtColor(cv2.imread(str(case_dir / name), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return cv2.remap(img, *maps, cv2.INTER_LINEAR) if undistort else img

    def depth(name: str) -> np.ndarray | None:
        if not (case_dir / name).exists():
            return None
        raw = cv2.imread(str(case_dir / name), cv2.IMREAD_UNCHANGED).astype(np.float32) / TUM_DEPTH_PER_METRE
        return cv2.remap(raw, *maps, cv2.INTER_NEAREST) if undistort else raw

    T_cur_ref = se3_inverse(_tum_pose(case_dir / "pose_curr.txt")) @ _tum_pose(case_dir / "pose_prev.txt")
    return RgbdPair(rgb("img_prev.png"), rgb("img_curr.png"), depth("dep_prev.png"), depth("dep_curr.png"),
                    TUM_FR1_K, T_cur_ref)


def open3d_odometry(ref_rgb: np.ndarray, ref_depth: np.ndarray, cur_rgb: np.ndarray, cur_depth: np.ndarray,
                    K: np.ndarray, depth_max: float, iterations: tuple[int, ...] = (20, 10, 5),
                    T_init: np.ndarray | None = None, depth_diff_max: float = 0.03) -> tuple[bool, np.ndarray]:
    """Open3D's RGB-D odometry (hybrid term) of the same pair: (success, T_cur_ref).

    ``depth_diff_max`` (Open3D's correspondence gate, metres) defaults to Open3D's indoor 0.03.
    """
    import open3d as o3d

    h, w = ref_depth.shape
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])

    def rgbd(rgb: np.ndarray, depth: np.ndarray) -> o3d.geometry.RGBDImage:
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(np.ascontiguousarray(depth, np.float32)),
            depth_scale=1.0, depth_trunc=depth_max, convert_rgb_to_intensity=True)

    option = o3d.pipelines.odometry.OdometryOption(
        iteration_number_per_pyramid_level=o3d.utility.IntVector(list(iterations)), depth_max=depth_max,
        depth_diff_max=depth_diff_max)
    ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(
        rgbd(ref_rgb, ref_depth), rgbd(cur_rgb, cur_depth), intr,
        np.eye(4) if T_init is None else T_init, o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm(), option)
    return bool(ok), np.asarray(T)


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    """(translation error in the pose's unit, rotation error in degrees) of ``T_gt^-1 T_est``."""
    E = se3_inverse(T_gt) @ T_est
    return float(np.linalg.norm(E[:3, 3])), rotation_angle_deg(E)


def ate_rmse(est: np.ndarray, gt: np.ndarray, *, with_scale: bool) -> tuple[float, float]:
    """(RMSE of positions after Umeyama SE(3)/Sim(3) alignment, fitted scale) of (N, 4, 4) poses."""
    from evo.core.geometry import umeyama_alignment

    P, G = est[:, :3, 3].T, gt[:, :3, 3].T
    R, t, c = umeyama_alignment(P, G, with_scale)
    return float(np.sqrt(np.mean(np.sum((c * R @ P + t[:, None] - G) ** 2, axis=0)))), float(c)
