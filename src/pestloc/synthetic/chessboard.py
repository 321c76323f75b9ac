"""Rendered stereo chessboard pairs with known poses (for calibration tests)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
from numpy.typing import NDArray

from ..types import StereoCalibration
from . import _kernels as _k
from .presets import PRESETS, SceneConfig
from .render import CameraResponse, PackedScene, expose, render_view
from .rig import project

CHESSBOARD_CONFIG = replace(PRESETS["easy"], name="chessboard", blur_px=1.0, read_noise_dn=0.8, supersample=8)


class ChessboardPair(tuple):
    """``(left, right)`` images; ``corners_mm`` holds the true inner corners.

    Attributes
    ----------
    corners_mm : (nx * ny, 3) ndarray of float
        Inner corners in the left camera frame, row by row (``nx`` per row),
        the order of ``cv2.findChessboardCorners`` up to a 180 degree turn.
    """

    corners_mm: NDArray[np.float64]

    def __new__(cls, left, right, corners_mm):
        obj = super().__new__(cls, (left, right))
        obj.corners_mm = corners_mm
        return obj


def _board_row(origin, ex, ey, square_mm, board_wh):
    row = np.zeros(_k.B_N)
    row[0:3] = origin
    row[3:6] = ex
    row[6:9] = ey
    row[9:12] = np.cross(ex, ey)
    row[_k.B_SQ] = square_mm
    row[_k.B_NX] = board_wh[0] + 1
    row[_k.B_NY] = board_wh[1] + 1
    row[_k.B_MARGIN] = square_mm
    return row


def _sample_pose(calib, board_wh, square_mm, rng, max_tilt_deg=30.0):
    W, H = calib.image_size_wh
    nx, ny = board_wh[0] + 1, board_wh[1] + 1
    m = square_mm
    span = np.array([nx * square_mm + 2 * m, ny * square_mm + 2 * m])
    f = min(calib.left.fx, calib.left.fy)
    z_fit = max(span[0] * f / W, span[1] * f / H) * 1.25
    for attempt in range(400):
        z = rng.uniform(z_fit, z_fit * 1.5) * (1.08 ** (attempt // 50))
        rv = np.radians([rng.uniform(-max_tilt_deg, max_tilt_deg), rng.uniform(-max_tilt_deg, max_tilt_deg),
                         rng.uniform(-20, 20)])
        Rb = cv2.Rodrigues(rv)[0]
        ex, ey = Rb[:, 0], Rb[:, 1]
        centre = np.array([rng.uniform(-0.3, 0.3) * W * z / f, rng.uniform(-0.3, 0.3) * H * z / f, z])
        origin = centre - ex * nx * square_mm / 2 - ey * ny * square_mm / 2
        corners = np.array([origin + x * ex + y * ey for x in (-m, nx * square_mm + m)
                            for y in (-m, ny * square_mm + m)])
        ok = True
        for side in ("left", "right"):
            xy = project(corners, calib, side)
            if not np.all((xy[:, 0] > 0.03 * W) & (xy[:, 0] < 0.97 * W) & (xy[:, 1] > 0.03 * H)
                          & (xy[:, 1] < 0.97 * H)):
                ok = False
                break
        if ok:
            return origin, ex, ey
    raise ValueError("cannot place the chessboard so that both views see all of it; "
                     "use a smaller `square_mm` or a larger image")


def render_chessboard_pairs(calib: StereoCalibration, n_pairs: int, board_wh: tuple[int, int] = (9, 6),
                            square_mm: float = 30.0, rng: np.random.Generator | int | None = None,
                            config: SceneConfig = CHESSBOARD_CONFIG) -> list[ChessboardPair]:
    """Render `n_pairs` stereo views of a chessboard in random poses, fully seen by both cameras.

    Parameters
    ----------
    calib : StereoCalibration
        The rig (and image size) to render with.
    n_pairs : int
        >= 0.
    board_wh : (int, int)
        Inner corners per row and per column, as for ``cv2.findChessboardCorners``.
    square_mm : float
        Square side, > 0.

    Returns
    -------
    list of ChessboardPair
        ``(left, right)`` uint8 images, with ``corners_mm`` the true inner corners.
    """
    if int(n_pairs) != n_pairs or n_pairs < 0:
        raise ValueError(f"`n_pairs` must be a non-negative integer, got {n_pairs}")
    bw, bh = (int(v) for v in board_wh)
    if bw < 2 or bh < 2:
        raise ValueError(f"`board_wh` must have at least 2x2 inner corners, got {board_wh}")
    if not square_mm > 0:
        raise ValueError(f"`square_mm` must be > 0, got {square_mm}")
    rng = np.random.default_rng(rng)
    nch = 3 if config.color else 1
    out = []
    for _ in range(int(n_pairs)):
        origin, ex, ey = _sample_pose(calib, (bw, bh), square_mm, rng)
        soil = np.zeros(_k.G_N)
        z = origin[2] + 300.0
        soil[0:3] = [0, 0, z]
        soil[3:6] = [0, 0, -1]
        soil[_k.G_SEED] = rng.integers(1, 2**30)
        soil[_k.G_ALB:_k.G_ALB + 3] = 0.3
        soil[_k.G_TEX] = 0.3
        light = np.zeros(_k.LT_N)
        light[0:3] = np.array([0.2, -0.1, -1.0]) / np.linalg.norm([0.2, -0.1, -1.0])
        light[_k.LT_AMB] = 0.45
        light[_k.LT_DIF] = 0.55
        light[_k.LT_WHITE] = 0.85
        light[_k.LT_BLACK] = 0.06
        ps = PackedScene(np.zeros((0, _k.L_N)), np.zeros((0, _k.D_N)), np.zeros(1, np.int64),
                         np.zeros((0, _k.V_N)), np.zeros((0, _k.S_N)), np.zeros(1, np.int64),
                         np.zeros((0, _k.M_N)), _board_row(origin, ex, ey, square_mm, (bw, bh))[None, :],
                         soil, light, [], np.zeros(0))
        imgs = []
        for side in ("left", "right"):
            res = render_view(ps, calib, side, nch=nch, supersample=config.supersample)
            cam = calib.left if side == "left" else calib.right
            imgs.append(expose(res.radiance, config, CameraResponse(), rng,
                               principal_point_xy=(cam.cx, cam.cy), sensor_size_wh=calib.image_size_wh))
        corners = np.array([origin + (i + 1) * square_mm * ex + (j + 1) * square_mm * ey
                            for j in range(bh) for i in range(bw)])
        out.append(ChessboardPair(imgs[0], imgs[1], corners))
    return out
