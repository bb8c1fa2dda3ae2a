"""SE(3) and pinhole-camera geometry: the one place these conventions live.

Conventions (used everywhere in the project):

- Poses are 4x4 float64 matrices named ``T_a_b``: they map points from frame ``b`` to frame ``a``
  (``X_a = T_a_b @ X_b``). A trajectory is a sequence of ``T_world_cam`` (camera to world).
- Camera frame: KITTI/OpenCV, x right, y down, z forward.
- Twists are 6-vectors ``xi = (omega, v)``: rotation (axis-angle, radians) first, then
  translation, as in the paper's DDVO and its official code. ``se3_exp(xi)`` gives the matrix.
- Pixels: integer coordinates at pixel centres (OpenCV), ``u`` along columns, ``v`` along rows.
  Intrinsics ``K`` are 3x3 in pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

_EPS = 1e-12


def skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrix ``[w]x`` of a 3-vector (``[w]x @ a == w x a``)."""
    wx, wy, wz = np.asarray(w, dtype=np.float64)
    return np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])


def so3_exp(omega: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues)."""
    omega = np.asarray(omega, dtype=np.float64)
    theta = float(np.linalg.norm(omega))
    W = skew(omega)
    if theta < 1e-8:
        return np.eye(3) + W + 0.5 * W @ W
    return np.eye(3) + np.sin(theta) / theta * W + (1.0 - np.cos(theta)) / theta**2 * W @ W


def so3_log(R: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix; stable near 0 and pi (angle from atan2)."""
    R = np.asarray(R, dtype=np.float64)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin_theta = 0.5 * float(np.linalg.norm(vee))
    cos_theta = 0.5 * (float(np.trace(R)) - 1.0)
    theta = float(np.arctan2(sin_theta, cos_theta))
    if theta < 1e-6:
        return 0.5 * vee
    if np.pi - theta < 1e-3:
        # Near pi the antisymmetric part vanishes: take the axis from the symmetric part R + I.
        B = ((R + R.T) / 2.0 - cos_theta * np.eye(3)) / (1.0 - cos_theta)  # = axis axis^T
        k = int(np.argmax(np.diag(B)))
        axis = B[k] / np.sqrt(max(B[k, k], _EPS))
        axis /= np.linalg.norm(axis)
        if np.dot(axis, vee) < 0:
            axis = -axis
        return theta * axis
    return theta / (2.0 * sin_theta) * vee


def _so3_left_jacobian(omega: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(omega))
    W = skew(omega)
    if theta < 1e-8:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return (
        np.eye(3)
        + (1.0 - np.cos(theta)) / theta**2 * W
        + (theta - np.sin(theta)) / theta**3 * W @ W
    )


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 transform of a twist ``xi = (omega, v)`` (exact exponential map of se(3))."""
    xi = np.asarray(xi, dtype=np.float64).reshape(6)
    omega, v = xi[:3], xi[3:]
    T = np.eye(4)
    T[:3, :3] = so3_exp(omega)
    T[:3, 3] = _so3_left_jacobian(omega) @ v
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist ``(omega, v)`` of a 4x4 transform; inverse of :func:`se3_exp`."""
    T = np.asarray(T, dtype=np.float64)
    omega = so3_log(T[:3, :3])
    v = np.linalg.solve(_so3_left_jacobian(omega), T[:3, 3])
    return np.concatenate([omega, v])


def se3_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform without a general matrix inverse."""
    T = np.asarray(T, dtype=np.float64)
    out = np.eye(4)
    R_t = T[:3, :3].T
    out[:3, :3] = R_t
    out[:3, 3] = -R_t @ T[:3, 3]
    return out


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation (or of the rotation part of a 4x4 transform) in degrees."""
    R = np.asarray(R, dtype=np.float64)[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def orthonormality_error(R: np.ndarray) -> float:
    """Largest absolute entry of ``R^T R - I``: 0 for an exact rotation."""
    R = np.asarray(R, dtype=np.float64)[:3, :3]
    return float(np.abs(R.T @ R - np.eye(3)).max())


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD projection, determinant +1)."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=np.float64)[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 pinhole intrinsics in pixels."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by factors ``sx`` (width) and ``sy`` (height).

    Convention: pixel centres sit at integer coordinates and a resize maps pixel edges to pixel
    edges (what ``cv2.resize`` does), so ``u' = (u + 0.5) * sx - 0.5``. The principal point
    therefore moves by half a pixel more than a plain ``cx * sx``.
    """
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 0] = K[0, 0] * sx
    out[1, 1] = K[1, 1] * sy
    out[0, 1] = K[0, 1] * sx
    out[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    out[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return out


def resize_intrinsics(K: np.ndarray, old_wh: tuple[int, int], new_wh: tuple[int, int]) -> np.ndarray:
    """Intrinsics after resizing an image from ``old_wh`` to ``new_wh`` (width, height)."""
    return scale_intrinsics(K, new_wh[0] / old_wh[0], new_wh[1] / old_wh[1])


def flip_intrinsics_horizontal(K: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics of a horizontally mirrored image of the given width (``cx' = W - 1 - cx``)."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[0, 2] = width - 1 - out[0, 2]
    return out


def pixel_grid(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """Float32 pixel coordinates ``(u, v)`` of every pixel centre, each of shape (H, W)."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    return u, v


def unproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """3D points (H, W, 3) in the camera frame of a depth map in metres (z-depth, not range)."""
    H, W = depth.shape
    u, v = pixel_grid(H, W)
    z = depth.astype(np.float64)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=-1)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (..., 2) and depth (...) of camera-frame points (..., 3).

    Points at or behind the camera get ``nan`` coordinates.
    """
    points = np.asarray(points, dtype=np.float64)
    z = points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_z = np.where(z > _EPS, 1.0 / z, np.nan)
    u = K[0, 0] * points[..., 0] * inv_z + K[0, 2]
    v = K[1, 1] * points[..., 1] * inv_z + K[1, 2]
    return np.stack([u, v], axis=-1), z


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points of shape (..., 3)."""
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def relative_pose(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """``T_a_b``: the pose of camera ``b`` seen from camera ``a``."""
    return se3_inverse(T_world_a) @ T_world_b


def downsample_image(image: np.ndarray) -> np.ndarray:
    """Half-size float32 image by 2x2 box averaging (an odd last row/column is dropped).

    The result's pixel ``(i, j)`` is centred at ``(2i + 0.5, 2j + 0.5)`` of the input, which is
    the pixel-centre convention of :func:`scale_intrinsics` with factor 0.5.
    """
    h, w = image.shape[0] // 2, image.shape[1] // 2
    img = np.asarray(image, dtype=np.float32)[: 2 * h, : 2 * w]
    return cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)


def downsample_depth(depth: np.ndarray) -> np.ndarray:
    """Half-size z-depth: the mean inverse depth of the valid pixels of each 2x2 block.

    Invalid input depth (0 or non-finite) is ignored; a block without valid pixels gives 0.
    Geometry as :func:`downsample_image`.
    """
    h, w = depth.shape[0] // 2, depth.shape[1] // 2
    d = np.asarray(depth, dtype=np.float32)[: 2 * h, : 2 * w].reshape(h, 2, w, 2)
    valid = np.isfinite(d) & (d > 0)
    inv = np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0)
    count = valid.sum(axis=(1, 3))
    inv_mean = inv.sum(axis=(1, 3)) / np.maximum(count, 1)
    return np.where(count > 0, 1.0 / np.where(count > 0, inv_mean, 1.0), 0.0).astype(np.float32)


def pyramid_intrinsics(K: np.ndarray, level: int) -> np.ndarray:
    """Intrinsics of pyramid level ``level`` (level 0 = full size, each level halves the size)."""
    out = np.asarray(K, dtype=np.float64)
    for _ in range(level):
        out = scale_intrinsics(out, 0.5, 0.5)
    return out


def image_pyramid(image: np.ndarray, levels: int) -> list[np.ndarray]:
    """``levels`` float32 images, finest first, each half the size of the previous one."""
    out = [np.asarray(image, dtype=np.float32)]
    for _ in range(levels - 1):
        out.append(downsample_image(out[-1]))
    return out


def depth_pyramid(depth: np.ndarray, levels: int) -> list[np.ndarray]:
    """``levels`` float32 z-depth maps (0 = invalid), finest first; see :func:`downsample_depth`.

    Same result as repeated :func:`downsample_depth` (up to float rounding), computed with two
    OpenCV 2x2 box averages per level: of the inverse depth (0 where invalid) and of the
    validity mask, whose ratio is the mean inverse depth of the valid pixels.
    """
    d0 = np.asarray(depth, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = (d0 > 0) & np.isfinite(d0)
    out = [np.where(valid, d0, np.float32(0.0))]
    inv = np.zeros_like(out[0])
    np.divide(np.float32(1.0), out[0], out=inv, where=valid)
    weight = valid.astype(np.float32)
    for _ in range(levels - 1):
        h, w = inv.shape[0] // 2, inv.shape[1] // 2
        inv_mean = cv2.resize(inv[: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA)
        fraction = cv2.resize(weight[: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA)
        has = fraction > 0
        inv = np.zeros_like(inv_mean)
        np.divide(inv_mean, fraction, out=inv, where=has)
        level = np.zeros_like(inv)
        np.divide(np.float32(1.0), inv, out=level, where=has)
        out.append(level)
        weight = has.astype(np.float32)
    return out


def orthonormalize_poses(T: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses with each rotation replaced by its nearest rotation (batched SVD)."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:, :3, :3])
    D = np.ones((len(T), 3))
    D[:, 2] = np.sign(np.linalg.det(U @ Vt))
    T[:, :3, :3] = (U * D[:, None, :]) @ Vt
    return T


def strided_intrinsics(K: np.ndarray, stride: int) -> np.ndarray:
    """Intrinsics of ``image[::stride, ::stride]`` (its pixel ``i`` is pixel ``i * stride``)."""
    out = np.asarray(K, dtype=np.float64).copy()
    out[:2] /= stride
    out[2, 2] = 1.0
    return out
