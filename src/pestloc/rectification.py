"""Stereo rectification: the `StereoRig` built once from a calibration.

The rig wraps ``cv2.stereoRectify`` (``alpha=0`` by default,
``CALIB_ZERO_DISPARITY``) and keeps everything needed to move points and
images between the original (distorted) and the rectified views.
Whole-image maps are built lazily and cached; single points never need them.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from .errors import CalibrationError
from .types import StereoCalibration

log = logging.getLogger(__name__)

_SIDES = ("left", "right")
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


class CalibrationWarning(UserWarning):
    """A calibration that works but looks suspicious (baseline off-axis, strong rotation)."""


def _as_points(points, name: str) -> NDArray[np.float64]:
    points = np.asarray(points, dtype=float)
    if points.ndim == 1 and points.size == 2:
        points = points[None, :]
    if points.ndim != 2 or points.shape[1] != 2:
        raise ValueError(f"`{name}` must have shape (N, 2), got {points.shape}")
    return points


def undistort_points(points_xy, K, dist, R=None, P=None) -> NDArray[np.float64]:
    """Distorted pixels -> ideal points (``P`` None: normalised coordinates), ``(N, 2)``.

    Iterates OpenCV's undistortion to 1e-12 (the default 5 iterations leave
    errors of a few hundredths of a pixel at the corners of a distorted
    image). Works with OpenCV 4 (``undistortPointsIter``) and 5.
    """
    pts = np.asarray(points_xy, dtype=np.float64).reshape(-1, 1, 2)
    R = np.eye(3) if R is None else R
    if hasattr(cv2, "undistortPointsIter"):
        out = cv2.undistortPointsIter(pts, K, dist, R, P, _UNDISTORT_CRITERIA)
    else:
        out = cv2.undistortPoints(pts, K, dist, R=R, P=P, criteria=_UNDISTORT_CRITERIA)
    return out.reshape(-1, 2)


def _check_side(side: str) -> None:
    if side not in _SIDES:
        raise ValueError(f"side must be one of {list(_SIDES)}, got {side!r}")


@dataclass(frozen=True)
class StereoRig:
    """A calibrated, rectified stereo pair.

    Build it with ``StereoRig.from_calibration(calib)``. Rectified images of
    a horizontal rig have horizontal epipolar lines (``vertical`` is False);
    a rig whose baseline is mostly along y (one camera moved up) is
    rectified with vertical epipolar lines (``vertical`` is True).

    Attributes
    ----------
    calibration : StereoCalibration
    R1, R2 : (3, 3) ndarray
        Rotations from each original camera frame to its rectified frame.
    P1, P2 : (3, 4) ndarray
        Rectified projection matrices (pixels).
    """

    calibration: StereoCalibration
    R1: NDArray[np.float64]
    R2: NDArray[np.float64]
    P1: NDArray[np.float64]
    P2: NDArray[np.float64]
    alpha: float = 0.0
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    def __getstate__(self) -> dict:
        """Pickled without the cached full-image maps (`maps` makes them again)."""
        state = dict(self.__dict__)
        state["_cache"] = {}
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)

    # ------------------------------------------------------------------ build
    @staticmethod
    def from_calibration(calib: StereoCalibration, *, alpha: float = 0.0,
                         warn: bool = True) -> "StereoRig":
        """Rectify a calibration with ``cv2.stereoRectify``.

        Warns (`CalibrationWarning`) when T has more than 5 % of its length
        off its main axis or when rectification rotates a camera by more
        than 3 degrees.
        """
        if not (-1.0 <= alpha <= 1.0):
            raise ValueError(f"`alpha` must be in [-1, 1], got {alpha}")
        c = calib
        R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
            c.left.K, c.left.dist, c.right.K, c.right.dist, c.image_size_wh, c.R, c.T.reshape(3, 1),
            flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha)
        rig = StereoRig(c, R1, R2, P1, P2, alpha)
        if warn:
            for msg in rig.health_warnings():
                warnings.warn(msg, CalibrationWarning, stacklevel=2)
        return rig

    @staticmethod
    def ideal(*, focal_px: float, baseline_mm: float, image_size_wh: tuple[int, int],
              principal_point_xy: tuple[float, float] | None = None) -> "StereoRig":
        """A distortion-free, perfectly aligned horizontal rig (tests, examples).

        Examples
        --------
        >>> rig = StereoRig.ideal(focal_px=800, baseline_mm=60, image_size_wh=(640, 480))
        >>> round(rig.baseline_mm, 6), rig.vertical
        (60.0, False)
        """
        from .types import Camera
        w, h = image_size_wh
        cx, cy = principal_point_xy if principal_point_xy is not None else ((w - 1) / 2, (h - 1) / 2)
        K = np.array([[focal_px, 0, cx], [0, focal_px, cy], [0, 0, 1.0]])
        cam = Camera(K, np.zeros(5))
        calib = StereoCalibration((w, h), cam, cam, np.eye(3), np.array([-baseline_mm, 0.0, 0.0]))
        return StereoRig.from_calibration(calib)

    def health_warnings(self) -> list[str]:
        """Human-readable reasons to distrust this calibration (empty if none)."""
        out = []
        T = self.calibration.T
        main = float(np.max(np.abs(T)))
        off = float(np.sqrt(max(np.sum(T ** 2) - main ** 2, 0.0)))
        if off > 0.05 * np.linalg.norm(T):
            out.append(f"baseline T={np.round(T, 3).tolist()} has {100 * off / np.linalg.norm(T):.1f} % "
                       "of its length off its main axis (> 5 %)")
        for name, Rk in (("left", self.R1), ("right", self.R2)):
            ang = self.rotation_deg(Rk)
            if ang > 3.0:
                out.append(f"rectification rotates the {name} camera by {ang:.2f} deg (> 3 deg)")
        return out

    @staticmethod
    def rotation_deg(R: NDArray[np.float64]) -> float:
        """Angle of a rotation matrix, degrees."""
        return float(np.degrees(np.linalg.norm(cv2.Rodrigues(np.asarray(R, float))[0])))

    # ------------------------------------------------------------- properties
    @property
    def image_size_wh(self) -> tuple[int, int]:
        return self.calibration.image_size_wh

    @property
    def vertical(self) -> bool:
        """True when the rectified epipolar lines are vertical (baseline along y)."""
        return bool(abs(self.P2[1, 3]) > abs(self.P2[0, 3]))

    @property
    def fx_rect(self) -> float:
        return float(self.P1[0, 0])

    @property
    def fy_rect(self) -> float:
        return float(self.P1[1, 1])

    @property
    def cx_rect(self) -> float:
        return float(self.P1[0, 2])

    @property
    def cy_rect(self) -> float:
        return float(self.P1[1, 2])

    @property
    def f_rect(self) -> float:
        """Rectified focal length along the baseline (fx, or fy for a vertical rig)."""
        return self.fy_rect if self.vertical else self.fx_rect

    @property
    def baseline_mm(self) -> float:
        """Rectified baseline (mm), > 0."""
        if self.vertical:
            return float(abs(self.P2[1, 3] / self.P2[1, 1]))
        return float(abs(self.P2[0, 3] / self.P2[0, 0]))

    @property
    def baseline_sign(self) -> float:
        """+1 when the second camera sits at +x (or +y) of the first in the rectified frame.

        Disparity ``x_left_rect - x_right_rect`` is positive in front of the rig
        for +1 (right camera to the right); for a vertical rig the analogous
        quantity along y is used.
        """
        t = self.P2[1, 3] if self.vertical else self.P2[0, 3]
        return 1.0 if t < 0 else -1.0

    def disparity_range_px(self, depth_range_mm: tuple[float, float]) -> tuple[float, float]:
        """``[f_rect*B/Zmax, f_rect*B/Zmin]`` for a working depth range.

        Examples
        --------
        >>> rig = StereoRig.ideal(focal_px=2500, baseline_mm=50, image_size_wh=(3072, 2048))
        >>> rig.disparity_range_px((400, 600))
        (208.33333333333334, 312.5)
        """
        zmin, zmax = (float(v) for v in depth_range_mm)
        if not (0 < zmin < zmax):
            raise ValueError(f"`depth_range_mm` must satisfy 0 < min < max, got {depth_range_mm}")
        fb = self.f_rect * self.baseline_mm
        return fb / zmax, fb / zmin

    def _K_dist_R_P(self, side: str):
        _check_side(side)
        cam = self.calibration.left if side == "left" else self.calibration.right
        if side == "left":
            return cam.K, cam.dist, self.R1, self.P1
        return cam.K, cam.dist, self.R2, self.P2

    # ----------------------------------------------------------------- points
    def rectify_points(self, points_xy, side: str = "left") -> NDArray[np.float64]:
        """Original (distorted) pixels -> rectified pixels, ``(N, 2)``."""
        pts = _as_points(points_xy, "points_xy")
        K, dist, R, P = self._K_dist_R_P(side)
        if pts.shape[0] == 0:
            return pts.copy()
        return undistort_points(pts, K, dist, R, P)

    def unrectify_points(self, points_rect_xy, side: str = "left") -> NDArray[np.float64]:
        """Rectified pixels -> original (distorted) pixels, ``(N, 2)``."""
        pts = _as_points(points_rect_xy, "points_rect_xy")
        K, dist, R, P = self._K_dist_R_P(side)
        if pts.shape[0] == 0:
            return pts.copy()
        Pi = np.linalg.inv(P[:, :3])
        rays_rect = np.column_stack([pts, np.ones(len(pts))]) @ Pi.T
        rays = rays_rect @ R  # R.T @ ray, row-wise: rectified -> original frame
        img, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
        return img.reshape(-1, 2)

    # ----------------------------------------------------------------- images
    def maps(self, side: str = "left") -> tuple[NDArray, NDArray]:
        """Whole-image rectification maps (fixed-point, for ``cv2.remap``), cached."""
        _check_side(side)
        key = ("maps", side)
        if key not in self._cache:
            K, dist, R, P = self._K_dist_R_P(side)
            self._cache[key] = cv2.initUndistortRectifyMap(K, dist, R, P, self.image_size_wh, cv2.CV_16SC2)
        return self._cache[key]

    def rectify_image(self, image: NDArray, side: str = "left", *,
                      interpolation: int = cv2.INTER_LINEAR) -> NDArray:
        """Rectify a whole original image (same size)."""
        self.check_image(image, f"{side} image")
        m1, m2 = self.maps(side)
        return cv2.remap(image, m1, m2, interpolation)

    def roi_map(self, x0: int, y0: int, w: int, h: int, side: str = "left"):
        """Float maps for the rectified sub-window ``[x0, x0+w) x [y0, y0+h)``.

        Returns ``(map_x, map_y)`` of shape ``(h, w)``: the original-image
        coordinates of each rectified pixel, for ``cv2.remap``. Costs only
        ``w*h`` projections, not a whole-image map.
        """
        xs, ys = np.meshgrid(np.arange(x0, x0 + w, dtype=float), np.arange(y0, y0 + h, dtype=float))
        src = self.unrectify_points(np.column_stack([xs.ravel(), ys.ravel()]), side)
        return (src[:, 0].reshape(h, w).astype(np.float32), src[:, 1].reshape(h, w).astype(np.float32))

    def rectify_roi(self, image: NDArray, x0: int, y0: int, w: int, h: int, side: str = "left", *,
                    interpolation: int = cv2.INTER_LINEAR) -> NDArray:
        """Rectify only a sub-window of the rectified image (see `roi_map`)."""
        mx, my = self.roi_map(x0, y0, w, h, side)
        return cv2.remap(image, mx, my, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def check_image(self, image: NDArray, name: str = "image") -> None:
        """Raise `CalibrationError` when an image does not have the calibrated size."""
        h, w = image.shape[:2]
        if (w, h) != tuple(self.image_size_wh):
            raise CalibrationError(
                f"{name} is {w}x{h} px but the calibration is for "
                f"{self.image_size_wh[0]}x{self.image_size_wh[1]} px")
