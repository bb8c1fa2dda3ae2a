"""Single-image depth evaluation: the Eigen protocol on KITTI and the Make3D protocol.

Eigen protocol (Eigen et al. 2014, as used by Zhou et al., Godard et al. and the paper's
Table 1): ground truth from the LiDAR scan projected into the image, the Garg crop, depths in
[1e-3, 80] m, the prediction resized to the ground truth's size and multiplied per image by
``median(gt) / median(pred)`` (paper section 5.2), then clipped to [1e-3, 80] m. Metrics: abs rel,
sq rel, RMSE, RMSE log, and the fractions with ``max(gt/pred, pred/gt) < 1.25, 1.25^2, 1.25^3``.

Make3D protocol (paper section 5.3 after Godard et al.): the central crop of height = width / 2,
ground truth under 70 m, the same median scaling; log10 error reported too.

Dense protocol (``dense``, for references that cover the whole image, such as SGBM stereo on a
real clip): no crop, reference depths in [1, 80] m, the same median scaling. The Garg crop exists
because the LiDAR has no returns in the top ~40 % of the image; applied to a dense reference it
discards exactly the rows where a ground-plane-like prediction fails (docs/evaluation.md).

Constant baseline: every figure can be reported next to that of a constant prediction under the
same mask and the same median scaling (the constant then becomes the per-image median of the
reference), :func:`evaluate_with_baseline`. A model that does not beat it has learnt no depth.

LiDAR projection: velodyne ``.bin`` (float32 x, y, z, reflectance), ``P_rect @ R_rect @
T_cam_velo``; points with positive camera depth whose rounded pixel (integer-centre convention)
lies inside the image; the nearest point wins where several fall into one pixel.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from vo.data.kitti import parse_kitti_calib
from vo.errors import DataError

log = logging.getLogger(__name__)

#: Garg et al.'s crop (fractions of height, height, width, width): rows 40.8-99.2 %, columns 3.6-96.4 %.
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
EIGEN_MIN_DEPTH_M = 1e-3
EIGEN_MAX_DEPTH_M = 80.0
MAKE3D_MAX_DEPTH_M = 70.0
DENSE_MIN_DEPTH_M = 1.0
DENSE_MAX_DEPTH_M = 80.0
#: The protocols :func:`evaluation_mask` knows.
PROTOCOLS = ("eigen", "dense", "make3d")


@dataclass(frozen=True)
class DepthMetrics:
    """Errors of one image (or the mean over images); metres for sq rel and RMSE."""

    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    log10: float
    a1: float
    a2: float
    a3: float

    def to_dict(self) -> dict[str, float]:
        return asdict(self)

    @staticmethod
    def mean(items: Iterable[DepthMetrics]) -> DepthMetrics:
        rows = [m.to_dict() for m in items]
        if not rows:
            raise DataError("no image was evaluated (no valid ground-truth pixels)")
        return DepthMetrics(**{k: float(np.mean([r[k] for r in rows])) for k in rows[0]})

    def format_table(self) -> str:
        names = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
        header = " ".join(f"{n:>9}" for n in names)
        return header + "\n" + " ".join(f"{getattr(self, n):9.4f}" for n in names)


def compute_depth_metrics(gt: np.ndarray, pred: np.ndarray) -> DepthMetrics:
    """Metrics of matching 1-D arrays of positive depths (already masked and scaled)."""
    gt = np.asarray(gt, dtype=np.float64)
    pred = np.asarray(pred, dtype=np.float64)
    if gt.shape != pred.shape or gt.size == 0:
        raise DataError(f"depth metrics need equal, non-empty arrays, got {gt.shape} and {pred.shape}")
    ratio = np.maximum(gt / pred, pred / gt)
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(gt - pred) / gt)),
        sq_rel=float(np.mean((gt - pred) ** 2 / gt)),
        rmse=float(np.sqrt(np.mean((gt - pred) ** 2))),
        rmse_log=float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        log10=float(np.mean(np.abs(np.log10(gt) - np.log10(pred)))),
        a1=float(np.mean(ratio < 1.25)),
        a2=float(np.mean(ratio < 1.25**2)),
        a3=float(np.mean(ratio < 1.25**3)),
    )


def garg_crop_mask(height: int, width: int) -> np.ndarray:
    """Boolean (H, W) mask of Garg et al.'s evaluation crop."""
    top, bottom, left, right = (int(f * n) for f, n in zip(GARG_CROP, (height, height, width, width), strict=True))
    mask = np.zeros((height, width), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def central_crop_mask(height: int, width: int) -> np.ndarray:
    """Boolean (H, W) mask of the central band of height ``width / 2`` (Make3D, 2:1 like KITTI-trained nets)."""
    band = min(height, width // 2)
    top = (height - band) // 2
    mask = np.zeros((height, width), dtype=bool)
    mask[top : top + band] = True
    return mask


def resize_prediction(pred_depth: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """A predicted depth map (h, w) resized bilinearly to the ground truth's (H, W)."""
    if pred_depth.shape == tuple(size_hw):
        return pred_depth.astype(np.float64)
    return cv2.resize(pred_depth.astype(np.float32), (size_hw[1], size_hw[0]), interpolation=cv2.INTER_LINEAR)


def evaluation_mask(gt_depth: np.ndarray, pred: np.ndarray, protocol: str = "eigen") -> tuple[np.ndarray, float]:
    """The pixels ``protocol`` evaluates (crop, reference range, finite positive prediction) and its depth cap.

    Args:
        gt_depth: (H, W) reference depth in metres (0 = none).
        pred: (H, W) prediction already at the reference's size.
        protocol: ``"eigen"`` (Garg crop, 1e-3..80 m), ``"dense"`` (no crop, 1..80 m) or ``"make3d"``
            (central crop, < 70 m).
    """
    H, W = gt_depth.shape
    if protocol == "eigen":
        mask = garg_crop_mask(H, W) & (gt_depth > EIGEN_MIN_DEPTH_M) & (gt_depth < EIGEN_MAX_DEPTH_M)
        cap = EIGEN_MAX_DEPTH_M
    elif protocol == "dense":
        mask = (gt_depth > DENSE_MIN_DEPTH_M) & (gt_depth < DENSE_MAX_DEPTH_M)
        cap = DENSE_MAX_DEPTH_M
    elif protocol == "make3d":
        mask = central_crop_mask(H, W) & (gt_depth > 0) & (gt_depth < MAKE3D_MAX_DEPTH_M)
        cap = MAKE3D_MAX_DEPTH_M
    else:
        raise DataError(f"unknown depth protocol {protocol!r}; use one of {', '.join(PROTOCOLS)}")
    return mask & np.isfinite(pred) & (pred > 0), cap


def _masked_metrics(gt_depth: np.ndarray, pred: np.ndarray, mask: np.ndarray, cap: float,
                    median_scaling: bool) -> DepthMetrics:
    gt, p = gt_depth[mask].astype(np.float64), pred[mask].astype(np.float64)
    if median_scaling:
        p = p * (np.median(gt) / np.median(p))
    return compute_depth_metrics(gt, np.clip(p, EIGEN_MIN_DEPTH_M, cap))


def evaluate_image(
    gt_depth: np.ndarray,
    pred_depth: np.ndarray,
    *,
    protocol: str = "eigen",
    median_scaling: bool = True,
) -> DepthMetrics | None:
    """Metrics of one prediction against sparse ground truth (0 = none); None if no valid pixel.

    Args:
        gt_depth: (H, W) metres.
        pred_depth: (h, w) depth in any consistent unit (resized to (H, W), then median-scaled).
        protocol: see :func:`evaluation_mask`.
    """
    pred = resize_prediction(pred_depth, gt_depth.shape)
    mask, cap = evaluation_mask(gt_depth, pred, protocol)
    if not mask.any():
        return None
    return _masked_metrics(gt_depth, pred, mask, cap, median_scaling)


def evaluate_image_with_baseline(
    gt_depth: np.ndarray,
    pred_depth: np.ndarray,
    *,
    protocol: str = "eigen",
) -> tuple[DepthMetrics, DepthMetrics] | None:
    """``(prediction, constant)`` metrics of one image on the same pixels, both median-scaled; None if no valid pixel.

    The constant is evaluated on the prediction's mask, so the two differ only in the depth values.
    """
    pred = resize_prediction(pred_depth, gt_depth.shape)
    mask, cap = evaluation_mask(gt_depth, pred, protocol)
    if not mask.any():
        return None
    return (_masked_metrics(gt_depth, pred, mask, cap, True),
            _masked_metrics(gt_depth, np.ones_like(pred), mask, cap, True))


def read_velodyne(path: str | os.PathLike) -> np.ndarray:
    """LiDAR points (N, 4) float32 (x, y, z metres in the velodyne frame, reflectance) from a KITTI ``.bin``."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: velodyne scan not found")
    data = np.fromfile(path, dtype=np.float32)
    if data.size == 0 or data.size % 4:
        raise DataError(f"{path}: a velodyne scan holds float32 quadruples (x, y, z, r); got {data.size} floats")
    return data.reshape(-1, 4)


def _matrix(calib: dict[str, np.ndarray], key: str, shape: tuple[int, int], path: Path) -> np.ndarray:
    if key not in calib or calib[key].size != shape[0] * shape[1]:
        raise DataError(f"{path}: needs {key} with {shape[0] * shape[1]} numbers")
    return calib[key].reshape(shape)


def _homogeneous(M: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[: M.shape[0], : M.shape[1]] = M
    return out


def object_calib_projection(path: str | os.PathLike, camera: int = 2) -> np.ndarray:
    """3x4 ``P_camera @ R0_rect @ Tr_velo_to_cam`` from a KITTI object-format calib file."""
    path = Path(path)
    calib = parse_kitti_calib(path)
    P = _matrix(calib, f"P{camera}", (3, 4), path)
    R0 = _homogeneous(_matrix(calib, "R0_rect", (3, 3), path))
    Tr = _homogeneous(_matrix(calib, "Tr_velo_to_cam", (3, 4), path))
    return P @ R0 @ Tr


def raw_calib_projection(date_dir: str | os.PathLike, camera: int = 2) -> np.ndarray:
    """3x4 ``P_rect_0N @ R_rect_00 @ [R|T]_velo_to_cam`` from a KITTI raw date folder."""
    date_dir = Path(date_dir)
    cam_path, velo_path = date_dir / "calib_cam_to_cam.txt", date_dir / "calib_velo_to_cam.txt"
    cam, velo = parse_kitti_calib(cam_path), parse_kitti_calib(velo_path)
    P = _matrix(cam, f"P_rect_{camera:02d}", (3, 4), cam_path)
    R_rect = _homogeneous(_matrix(cam, "R_rect_00", (3, 3), cam_path))
    T = np.eye(4)
    T[:3, :3] = _matrix(velo, "R", (3, 3), velo_path)
    T[:3, 3] = _matrix(velo, "T", (3, 1), velo_path)[:, 0]
    return P @ R_rect @ T


def lidar_depth_map(points_velo: np.ndarray, P_velo_to_image: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Sparse z-depth (H, W) float32 metres (0 = none) of LiDAR points projected into the image.

    Args:
        points_velo: (N, 3+) points in the velodyne frame.
        P_velo_to_image: 3x4 projection (e.g. from :func:`object_calib_projection`).
        size_hw: image (height, width).
    """
    H, W = size_hw
    X = np.c_[points_velo[:, :3].astype(np.float64), np.ones(len(points_velo))]
    uvz = X @ np.asarray(P_velo_to_image, dtype=np.float64).T
    z = uvz[:, 2]
    front = z > 0
    uvz, z = uvz[front], z[front]
    u = np.round(uvz[:, 0] / z).astype(np.int64)
    v = np.round(uvz[:, 1] / z).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z = u[inside], v[inside], z[inside]
    depth = np.full((H, W), np.inf)
    np.minimum.at(depth, (v, u), z)
    depth[np.isinf(depth)] = 0.0
    return depth.astype(np.float32)


#: ``predict(rgb_uint8 (H, W, 3)) -> inverse depth (h, w)`` in relative units.
InverseDepthPredictor = Callable[[np.ndarray], np.ndarray]


def evaluate_predictor(
    samples: Iterable[tuple[np.ndarray, np.ndarray]],
    predict: InverseDepthPredictor,
    *,
    protocol: str = "eigen",
) -> tuple[DepthMetrics, list[DepthMetrics | None]]:
    """Mean metrics over ``(rgb image, gt depth)`` samples and the per-image metrics (None = no GT)."""
    per_image = []
    for image, gt in samples:
        inv_depth = np.asarray(predict(image), dtype=np.float64)
        with np.errstate(divide="ignore"):
            per_image.append(evaluate_image(gt, 1.0 / inv_depth, protocol=protocol))
    return DepthMetrics.mean(m for m in per_image if m is not None), per_image


@dataclass(frozen=True)
class DepthEvaluation:
    """A predictor's metrics beside those of a constant depth, on the same images, pixels and scaling.

    Attributes:
        mean: the predictor's mean over the images with valid pixels.
        constant: the constant prediction's mean over the same images.
        per_image: per-image ``(prediction, constant)`` metrics (None: no valid pixel).
    """

    mean: DepthMetrics
    constant: DepthMetrics
    per_image: list[tuple[DepthMetrics, DepthMetrics] | None]

    @property
    def count(self) -> int:
        """Images that had valid pixels."""
        return sum(p is not None for p in self.per_image)

    def format_table(self) -> str:
        """Both rows under one header, the prediction first."""
        model, constant = self.mean.format_table().splitlines(), self.constant.format_table().splitlines()
        return "\n".join([f"{'':>9} {model[0]}", f"{'model':>9} {model[1]}", f"{'constant':>9} {constant[1]}"])


def evaluate_with_baseline(
    samples: Iterable[tuple[np.ndarray, np.ndarray]],
    predict: InverseDepthPredictor,
    *,
    protocol: str = "eigen",
) -> DepthEvaluation:
    """:func:`evaluate_predictor` with the constant-depth baseline beside it (:func:`evaluate_image_with_baseline`)."""
    per_image = []
    for image, gt in samples:
        inv_depth = np.asarray(predict(image), dtype=np.float64)
        with np.errstate(divide="ignore"):
            per_image.append(evaluate_image_with_baseline(gt, 1.0 / inv_depth, protocol=protocol))
    valid = [p for p in per_image if p is not None]
    return DepthEvaluation(DepthMetrics.mean(m for m, _ in valid), DepthMetrics.mean(c for _, c in valid), per_image)


def kitti_object_samples(folder: str | os.PathLike, camera: int = 2) -> Iterable[tuple[np.ndarray, np.ndarray]]:
    """``(rgb, LiDAR depth)`` of every frame of a KITTI object layout (``image_2/``, ``velodyne/``, ``calib/``)."""
    from vo.data.images import read_image, to_rgb

    folder = Path(folder)
    images = sorted((folder / f"image_{camera}").glob("*.png"))
    if not images:
        raise DataError(f"{folder / f'image_{camera}'}: no PNG images")
    for image_path in images:
        image = to_rgb(read_image(image_path))
        P = object_calib_projection(folder / "calib" / f"{image_path.stem}.txt", camera)
        points = read_velodyne(folder / "velodyne" / f"{image_path.stem}.bin")
        yield image, lidar_depth_map(points, P, image.shape[:2])


def list_file_samples(path: str | os.PathLike) -> Iterable[tuple[np.ndarray, np.ndarray]]:
    """Samples from a list file: ``IMAGE DEPTH_PNG`` or ``IMAGE VELODYNE_BIN OBJECT_CALIB`` per line (relative to the file)."""
    from vo.data.images import read_depth_png, read_image, to_rgb

    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: list file not found")
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        files = [(path.parent / p) for p in parts]
        image = to_rgb(read_image(files[0]))
        if len(files) == 2 and files[1].suffix.lower() == ".png":
            yield image, read_depth_png(files[1])
        elif len(files) == 3 and files[1].suffix.lower() == ".bin":
            yield image, lidar_depth_map(read_velodyne(files[1]), object_calib_projection(files[2]), image.shape[:2])
        else:
            raise DataError(f"{path}:{number}: expected 'IMAGE DEPTH.png' or 'IMAGE SCAN.bin CALIB.txt', got {line.strip()!r}")


def odometry_samples(
    root: str | os.PathLike,
    seq: str,
    *,
    camera: int = 2,
    reference: str = "gt",
    every: int = 1,
) -> Iterable[tuple[np.ndarray, np.ndarray]]:
    """Every ``every``-th frame of a KITTI odometry sequence with reference depth.

    ``reference``: ``"gt"`` reads ``depth_N/`` (synthetic sequences, or KITTI with projected depth);
    ``"stereo"`` computes SGBM depth from the stereo pair (camera 0 with 1, or 2 with 3), for real
    sequences without depth ground truth (a reference with stereo's own errors, say so when reporting).
    """
    from vo.data.images import to_rgb
    from vo.data.kitti import KittiOdometrySequence

    if reference not in ("gt", "stereo"):
        raise DataError(f"unknown depth reference {reference!r}; use 'gt' or 'stereo'")
    if every < 1:
        raise DataError(f"every must be at least 1, got {every}")
    sequence = KittiOdometrySequence(root, seq, camera=camera, with_right=reference == "stereo",
                                     with_depth=reference == "gt")
    stereo = None
    if reference == "stereo":
        from vo.depth.stereo import StereoDepthSource

        stereo = StereoDepthSource()
    for i in range(0, len(sequence), every):
        frame = sequence[i]
        gt = frame.depth if stereo is None else stereo.predict(frame).depth
        yield to_rgb(frame.image), np.where(np.isfinite(gt), gt, 0.0).astype(np.float32)


def eigen_raw_samples(split_file: str | os.PathLike, raw_root: str | os.PathLike) -> Iterable[tuple[np.ndarray, np.ndarray]]:
    """The Eigen test images (``date/drive frame side`` lines) with their projected LiDAR depth."""
    from vo.data.images import read_image, to_rgb

    raw_root = Path(raw_root)
    for line in Path(split_file).read_text().splitlines():
        if not line.strip():
            continue
        drive, frame, side = line.split()
        camera = 2 if side == "l" else 3
        date = drive.split("/")[0]
        image = to_rgb(read_image(raw_root / drive / f"image_{camera:02d}" / "data" / f"{int(frame):010d}.png"))
        points = read_velodyne(raw_root / drive / "velodyne_points" / "data" / f"{int(frame):010d}.bin")
        yield image, lidar_depth_map(points, raw_calib_projection(raw_root / date, camera), image.shape[:2])
