"""Triangulation of rectified matches and projection of 3D points."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from .rectification import StereoRig, _as_points, _check_side


def triangulate(points_left_rect_xy, disparity_px, rig: StereoRig) -> NDArray[np.float64]:
    """Triangulate rectified matches into 3D points.

    Parameters
    ----------
    points_left_rect_xy : (N, 2) ndarray of float
        ``(x, y)`` pixels in the rectified left image.
    disparity_px : (N,) ndarray of float
        Disparity along the baseline, > 0 in front of the rig:
        ``x_left_rect - x_right_rect`` for the usual horizontal rig (right
        camera at +x); for a vertical rig the same along y.
    rig : StereoRig

    Returns
    -------
    points_mm : (N, 3) ndarray of float
        Points in the left camera's original (unrectified) frame, mm: the
        rectifying rotation is undone. Rows with disparity <= 0 or NaN are NaN.

    Examples
    --------
    >>> rig = StereoRig.ideal(focal_px=800, baseline_mm=60, image_size_wh=(640, 480),
    ...                       principal_point_xy=(320., 240.))
    >>> triangulate(np.array([[330., 240.]]), np.array([10.]), rig)
    array([[  60.,    0., 4800.]])
    """
    pts = _as_points(points_left_rect_xy, "points_left_rect_xy")
    d = np.asarray(disparity_px, dtype=float).ravel()
    if d.shape[0] != pts.shape[0]:
        raise ValueError(f"`disparity_px` must have {pts.shape[0]} values, got {d.shape[0]}")
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(d > 0, rig.f_rect * rig.baseline_mm / d, np.nan)
    x = (pts[:, 0] - rig.cx_rect) * z / rig.fx_rect
    y = (pts[:, 1] - rig.cy_rect) * z / rig.fy_rect
    p_rect = np.column_stack([x, y, z])
    return p_rect @ rig.R1  # row-wise R1.T @ p: rectified -> original left frame


def depth_to_disparity(depth_rect_mm, rig: StereoRig) -> NDArray[np.float64]:
    """Rectified depth (mm) -> disparity (px): ``f_rect * B / Z``."""
    z = np.asarray(depth_rect_mm, dtype=float)
    return rig.f_rect * rig.baseline_mm / z


def to_rectified_frame(points_mm, rig: StereoRig) -> NDArray[np.float64]:
    """Left original camera frame -> rectified left frame (mm), ``(N, 3)``."""
    p = np.asarray(points_mm, dtype=float).reshape(-1, 3)
    return p @ rig.R1.T


def project_points(points_mm, rig: StereoRig, side: str = "left") -> NDArray[np.float64]:
    """Project 3D points of the left camera frame into an original (distorted) image.

    Parameters
    ----------
    points_mm : (N, 3) ndarray of float
        Points in the left camera's original frame, mm.
    side : {"left", "right"}

    Returns
    -------
    points_xy : (N, 2) ndarray of float
    """
    _check_side(side)
    p = np.asarray(points_mm, dtype=float).reshape(-1, 3)
    c = rig.calibration
    if side == "left":
        rvec, tvec, cam = np.zeros(3), np.zeros(3), c.left
    else:
        rvec, tvec, cam = cv2.Rodrigues(c.R)[0].ravel(), c.T, c.right
    if p.shape[0] == 0:
        return np.zeros((0, 2))
    img, _ = cv2.projectPoints(p.reshape(-1, 1, 3), rvec, tvec, cam.K, cam.dist)
    return img.reshape(-1, 2)


def project_points_rect(points_mm, rig: StereoRig, side: str = "left") -> NDArray[np.float64]:
    """Project 3D points of the left camera frame into a rectified image, ``(N, 2)``."""
    _check_side(side)
    p = np.asarray(points_mm, dtype=float).reshape(-1, 3)
    q = p @ rig.R1.T  # P1 and P2 both take points of the rectified left frame
    P = rig.P1 if side == "left" else rig.P2
    h = np.column_stack([q, np.ones(len(q))]) @ P.T
    return h[:, :2] / h[:, 2:3]
