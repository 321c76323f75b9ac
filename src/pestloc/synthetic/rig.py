"""The reference stereo rig, ROI calibrations and cached per-camera ray grids."""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np
from numpy.typing import NDArray

from ..types import Camera, StereoCalibration
from . import _kernels as _k

REFERENCE_SIZE_WH = (3072, 2048)
REFERENCE_FOCAL_PX = 2500.0
REFERENCE_BASELINE_MM = 49.5
REFERENCE_PP_LEFT = (1589.60, 1034.15)
REFERENCE_PP_RIGHT = (1609.84, 1051.87)
REFERENCE_DIST_LEFT = (-0.08754, 0.162294, 0.00021, -0.000656, 0.000185)
REFERENCE_DIST_RIGHT = (-0.086044, 0.155954, -0.000308, -0.000562, 0.000337)


def default_calibration(rng: np.random.Generator | int | None = 0, *, vertical: bool = False,
                        baseline_mm: float = REFERENCE_BASELINE_MM, focal_px: float = REFERENCE_FOCAL_PX,
                        image_size_wh: tuple[int, int] = REFERENCE_SIZE_WH) -> StereoCalibration:
    """The reference rig: 3072x2048 px, f = 2500 px, 49.5 mm baseline, real distortion.

    A small random relative rotation (tenths of a degree) and a small offset
    of the second camera make rectification necessary.

    Parameters
    ----------
    rng : Generator or int or None
        Draws the small rotation and offset (``0`` gives the same rig every time).
    vertical : bool
        Move the second camera along +y (down) by the baseline instead of +x,
        so ``T ≈ [0, -baseline_mm, 0]``.
    baseline_mm, focal_px : float
        Must be > 0.
    image_size_wh : (int, int)
        Principal points scale with the size.

    Returns
    -------
    StereoCalibration
        ``X_right = R @ X_left + T`` in mm.

    Examples
    --------
    >>> c = default_calibration()
    >>> c.image_size_wh, round(c.baseline_mm, 1), bool(c.T[0] < 0)
    ((3072, 2048), 49.5, True)
    """
    if not baseline_mm > 0:
        raise ValueError(f"`baseline_mm` must be > 0, got {baseline_mm}")
    if not focal_px > 0:
        raise ValueError(f"`focal_px` must be > 0, got {focal_px}")
    w, h = (int(v) for v in image_size_wh)
    if w <= 0 or h <= 0:
        raise ValueError(f"`image_size_wh` must be positive, got {image_size_wh}")
    rng = np.random.default_rng(rng)
    sx = w / REFERENCE_SIZE_WH[0]
    sy = h / REFERENCE_SIZE_WH[1]
    K1 = np.array([[focal_px, 0, REFERENCE_PP_LEFT[0] * sx], [0, focal_px, REFERENCE_PP_LEFT[1] * sy], [0, 0, 1]])
    K2 = np.array([[focal_px, 0, REFERENCE_PP_RIGHT[0] * sx], [0, focal_px, REFERENCE_PP_RIGHT[1] * sy], [0, 0, 1]])
    rot_deg = rng.normal(0.0, 0.25, 3)
    R = cv2.Rodrigues(np.radians(rot_deg))[0]
    off = rng.normal(0.0, 0.004, 2) * baseline_mm
    if vertical:
        T = np.array([off[0], -baseline_mm, off[1]])
    else:
        T = np.array([-baseline_mm, off[0], off[1]])
    T *= baseline_mm / np.linalg.norm(T)
    return StereoCalibration((w, h), Camera(K1, np.array(REFERENCE_DIST_LEFT)),
                             Camera(K2, np.array(REFERENCE_DIST_RIGHT)), R, T)


def check_roi(roi, image_size_wh: tuple[int, int]) -> tuple[int, int, int, int] | None:
    """Validate an ``(x, y, w, h)`` window of the sensor; returns ints or None."""
    if roi is None:
        return None
    try:
        x, y, w, h = (int(v) for v in roi)
    except (TypeError, ValueError):
        raise ValueError(f"`roi` must be (x, y, w, h), got {roi!r}") from None
    W, H = image_size_wh
    if w <= 0 or h <= 0 or x < 0 or y < 0 or x + w > W or y + h > H:
        raise ValueError(f"`roi` {(x, y, w, h)} must be a non-empty window inside the {W}x{H} image")
    return x, y, w, h


def roi_calibration(calib: StereoCalibration, roi) -> StereoCalibration:
    """The calibration of a sub-window: principal points shifted, ``image_size`` = ROI size.

    Examples
    --------
    >>> c = roi_calibration(default_calibration(), (1000, 600, 640, 480))
    >>> c.image_size_wh, round(c.left.cx, 2)
    ((640, 480), 589.6)
    """
    r = check_roi(roi, calib.image_size_wh)
    if r is None:
        return calib
    x, y, w, h = r

    def shift(cam: Camera) -> Camera:
        K = cam.K.copy()
        K[0, 2] -= x
        K[1, 2] -= y
        return Camera(K, cam.dist.copy())

    extra = dict(calib.extra)
    extra["roi_of_sensor"] = [x, y, w, h]
    return StereoCalibration((w, h), shift(calib.left), shift(calib.right), calib.R, calib.T,
                             calib.rms_px, calib.rms_per_pair_px, extra)


def dist12(cam: Camera) -> NDArray[np.float64]:
    """The distortion padded to the 12 terms the kernels use (tilt terms rejected)."""
    d = np.asarray(cam.dist, float).ravel()
    if d.size > 12 and np.any(d[12:] != 0):
        raise ValueError("the synthetic renderer does not support tilted-sensor distortion (taux, tauy)")
    out = np.zeros(12)
    out[:min(d.size, 12)] = d[:12]
    return out


_GRID_CACHE: OrderedDict = OrderedDict()
_GRID_CACHE_SIZE = 4


def ray_grid(cam: Camera, image_size_wh: tuple[int, int]) -> NDArray[np.float64]:
    """Undistorted normalised coordinates ``(x/z, y/z)`` of every pixel centre, ``(H, W, 2)``.

    Computed once per camera and size by a Newton inverse of OpenCV's
    distortion model (converged to ~1e-15) and cached (a few grids).
    """
    W, H = image_size_wh
    k = dist12(cam)
    key = (W, H, cam.K.tobytes(), k.tobytes())
    g = _GRID_CACHE.get(key)
    if g is None:
        g = _k.undistort_grid(H, W, cam.fx, cam.fy, cam.cx, cam.cy, float(cam.K[0, 1]), k)
        g.setflags(write=False)
        _GRID_CACHE[key] = g
        while len(_GRID_CACHE) > _GRID_CACHE_SIZE:
            _GRID_CACHE.popitem(last=False)
    else:
        _GRID_CACHE.move_to_end(key)
    return g


def camera_pose(calib: StereoCalibration, side: str):
    """Centre (3,) and camera-to-left-frame rotation (3, 3) of one camera."""
    if side == "left":
        return np.zeros(3), np.eye(3)
    R = calib.R
    return -R.T @ calib.T, R.T.copy()


def project(points_mm, calib: StereoCalibration, side: str) -> NDArray[np.float64]:
    """Project left-frame points into the original (distorted) image, ``(N, 2)``."""
    p = np.asarray(points_mm, float).reshape(-1, 3)
    if p.shape[0] == 0:
        return np.zeros((0, 2))
    if side == "left":
        rvec, tvec, cam = np.zeros(3), np.zeros(3), calib.left
    else:
        rvec, tvec, cam = cv2.Rodrigues(calib.R)[0].ravel(), calib.T, calib.right
    img, _ = cv2.projectPoints(p.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.dist)
    return img.reshape(-1, 2)
