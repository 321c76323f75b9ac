"""Stereo calibration from chessboard pairs (Zhang's method, via OpenCV).

Each camera is calibrated alone (``cv2.calibrateCamera``), then the pair
(``cv2.stereoCalibrate`` with the intrinsics fixed). A rig made of one
camera moved by a known baseline is built with `mono_rig`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from .errors import CalibrationError
from .types import Camera, StereoCalibration

log = logging.getLogger(__name__)

MIN_PAIRS = 3  # Zhang's method needs at least three views of the plane
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
_STEREO_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-5)


@dataclass(frozen=True)
class Board:
    """A chessboard: inner corners ``(columns, rows)`` and square size (mm)."""

    inner_corners_wh: tuple[int, int] = (9, 6)
    square_mm: float = 30.0

    def __post_init__(self) -> None:
        c, r = self.inner_corners_wh
        if c < 2 or r < 2:
            raise ValueError(f"`inner_corners_wh` must be at least (2, 2), got {self.inner_corners_wh}")
        if not self.square_mm > 0:
            raise ValueError(f"`square_mm` must be > 0, got {self.square_mm}")

    def object_points(self) -> NDArray[np.float32]:
        """Board corners in the board frame, mm, row-major like findChessboardCorners: ``(N, 3)``."""
        c, r = self.inner_corners_wh
        grid = np.mgrid[0:c, 0:r].T.reshape(-1, 2).astype(np.float32)
        return np.column_stack([grid * self.square_mm, np.zeros(len(grid), np.float32)]).astype(np.float32)

    @staticmethod
    def parse(text: str, square_mm: float) -> "Board":
        """``"9x6"`` -> Board((9, 6), square_mm)."""
        try:
            c, r = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise ValueError(f"board must look like '9x6' (inner corners, columns x rows), got {text!r}") from None
        return Board((c, r), float(square_mm))


def find_corners(image: NDArray, board: Board) -> NDArray[np.float32] | None:
    """Chessboard corners with subpixel refinement, ``(N, 2)``, or None if not found."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(grey, board.inner_corners_wh, flags=flags)
    if not found:
        return None
    corners = cv2.cornerSubPix(grey, corners, (11, 11), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2)


@dataclass(frozen=True)
class CalibrationReport:
    """What a calibration run found, for the CLI summary."""

    calibration: StereoCalibration
    used: tuple[str, ...]
    skipped: tuple[str, ...]
    rms_left_px: float
    rms_right_px: float
    rms_per_pair_px: tuple[float, ...] = field(default_factory=tuple)

    @property
    def rotation_deg(self) -> float:
        return float(np.degrees(np.linalg.norm(cv2.Rodrigues(self.calibration.R)[0])))


def calibrate_stereo(left_images: list[NDArray], right_images: list[NDArray], board: Board, *,
                     names: list[str] | None = None, progress=None) -> CalibrationReport:
    """Calibrate a stereo rig from chessboard image pairs.

    Parameters
    ----------
    left_images, right_images : list of (H, W[, 3]) ndarray of uint8
        The pairs, in order; all images must share one size.
    board : Board
    names : list of str, optional
        One name per pair, used in messages.
    progress : callable, optional
        Called once per pair after its corners are searched.

    Raises
    ------
    CalibrationError
        Fewer than 3 pairs with the board in both images, or mixed sizes.
    """
    if len(left_images) != len(right_images):
        raise CalibrationError(f"{len(left_images)} left images but {len(right_images)} right images")
    names = names or [f"pair {i}" for i in range(len(left_images))]
    sizes = {im.shape[:2] for im in list(left_images) + list(right_images)}
    if len(sizes) > 1:
        raise CalibrationError("images have different sizes: " +
                               ", ".join(f"{w}x{h}" for h, w in sorted(sizes)))
    if not sizes:
        raise CalibrationError("no image pairs given")
    h, w = sizes.pop()
    obj, (pts_l, pts_r), used, skipped = _collect_views(list(zip(left_images, right_images)), names, board,
                                                         progress, "pair(s) with the board in both images")
    return _calibrate_from_points(obj, pts_l, pts_r, (w, h), used, skipped)


def _collect_views(views, names, board: Board, progress, what: str):
    """Corners of every view (a tuple of images seen together); views missing the board anywhere are skipped.

    Returns ``(object_points, points_per_camera, used, skipped)``; raises
    `CalibrationError` with fewer than `MIN_PAIRS` usable views.
    """
    n_cams = len(views[0]) if views else 0
    obj, pts, used, skipped = [], [[] for _ in range(n_cams)], [], []
    for name, images in zip(names, views):
        corners = [find_corners(im, board) for im in images]
        missing = [side for side, c in zip(("left", "right"), corners) if c is None]
        if missing:
            skipped.append(name)
            log.warning("board not found in %s (%s): skipped", name, " and ".join(missing) if n_cams > 1 else "image")
        else:
            obj.append(board.object_points())
            for k, c in enumerate(corners):
                pts[k].append(c.astype(np.float32))
            used.append(name)
        if progress is not None:
            progress()
    if len(used) < MIN_PAIRS:
        raise CalibrationError(f"only {len(used)} usable {what}; Zhang's method needs at least {MIN_PAIRS}")
    return obj, pts, used, skipped


def _calibrate_from_points(obj, pts_l, pts_r, size_wh, used, skipped) -> CalibrationReport:
    rms_l, K1, D1, _, _ = cv2.calibrateCamera(obj, pts_l, size_wh, None, None)
    rms_r, K2, D2, _, _ = cv2.calibrateCamera(obj, pts_r, size_wh, None, None)
    rms, K1, D1, K2, D2, R, T, _E, _F, _rv, _tv, per_view = cv2.stereoCalibrateExtended(
        obj, pts_l, pts_r, K1, D1, K2, D2, size_wh, np.eye(3), np.zeros((3, 1)),
        flags=cv2.CALIB_FIX_INTRINSIC, criteria=_STEREO_CRITERIA)
    per_pair = tuple(float(np.sqrt((a * a + b * b) / 2)) for a, b in np.asarray(per_view).reshape(-1, 2))
    calib = StereoCalibration(size_wh, Camera(K1, D1.ravel()), Camera(K2, D2.ravel()), R, T.ravel(),
                              rms_px=float(rms), rms_per_pair_px=per_pair)
    return CalibrationReport(calib, tuple(used), tuple(skipped), float(rms_l), float(rms_r), per_pair)


def calibrate_stereo_points(object_points, points_left, points_right, image_size_wh) -> StereoCalibration:
    """Calibrate from known corner positions (no detection): lists of ``(N, 3)`` / ``(N, 2)`` arrays."""
    if len(object_points) < MIN_PAIRS:
        raise CalibrationError(f"need at least {MIN_PAIRS} views, got {len(object_points)}")
    obj = [np.asarray(o, np.float32) for o in object_points]
    pl = [np.asarray(p, np.float32).reshape(-1, 2) for p in points_left]
    pr = [np.asarray(p, np.float32).reshape(-1, 2) for p in points_right]
    n = [f"view {i}" for i in range(len(obj))]
    return _calibrate_from_points(obj, pl, pr, tuple(image_size_wh), n, []).calibration


def calibrate_mono(images: list[NDArray], board: Board, *, names: list[str] | None = None,
                   progress=None) -> tuple[Camera, float, list[str], list[str]]:
    """Calibrate one camera; returns ``(camera, rms_px, used, skipped)``."""
    names = names or [f"image {i}" for i in range(len(images))]
    sizes = {im.shape[:2] for im in images}
    if len(sizes) != 1:
        raise CalibrationError("images have different sizes" if sizes else "no images given")
    h, w = sizes.pop()
    obj, (pts,), used, skipped = _collect_views([(im,) for im in images], names, board, progress,
                                                "image(s) with the board")
    rms, K, D, _, _ = cv2.calibrateCamera(obj, pts, (w, h), None, None)
    return Camera(K, D.ravel()), float(rms), used, skipped


def mono_rig(camera: Camera, image_size_wh: tuple[int, int], baseline_mm: float, axis: str = "x", *,
             rms_px: float | None = None) -> StereoCalibration:
    """A rig made of one camera moved by a known pure translation.

    The "left" view is the first position, the "right" view the second,
    taken after moving the camera by `baseline_mm` along its own +x axis
    (``axis="x"``, image right) or +y axis (``axis="y"``, image down). A
    negative baseline moves it the other way (e.g. ``-b`` along y: moved up
    in the image). With ``X_right = R X_left + T``, a camera centre moved by
    ``+b`` along x gives ``T = [-b, 0, 0]``.

    Examples
    --------
    >>> cam = Camera(np.array([[500., 0, 320], [0, 500., 240], [0, 0, 1]]), np.zeros(5))
    >>> mono_rig(cam, (640, 480), 50.0, "y").T.tolist()
    [0.0, -50.0, 0.0]
    """
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be one of ['x', 'y'], got {axis!r}")
    if not baseline_mm or not np.isfinite(baseline_mm):
        raise ValueError(f"`baseline_mm` must be a non-zero finite number, got {baseline_mm}")
    T = np.zeros(3)
    T[0 if axis == "x" else 1] = -float(baseline_mm)
    return StereoCalibration(tuple(image_size_wh), camera, camera, np.eye(3), T, rms_px=rms_px,
                             extra={"mono_baseline_axis": axis})
