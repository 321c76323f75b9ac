"""Ray-cast rendering of a packed scene through one camera, and the imaging model.

Each pixel's ray comes from the TRUE distortion model (Newton inverse, cached
grid); analytic surfaces are intersected exactly; pixels whose 3x3
neighbourhood holds a label/depth discontinuity or a texture edge are
re-rendered with ``n x n`` sub-pixel rays.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from ..types import StereoCalibration
from . import _kernels as _k
from .rig import camera_pose, dist12, ray_grid


@dataclass
class PackedScene:
    """The kernel tables of one scene (left camera frame, mm)."""

    leaves: NDArray[np.float64]
    decals: NDArray[np.float64]
    dstart: NDArray[np.int64]
    larvae: NDArray[np.float64]
    segs: NDArray[np.float64]
    sstart: NDArray[np.int64]
    markers: NDArray[np.float64]
    boards: NDArray[np.float64]
    soil: NDArray[np.float64]
    light: NDArray[np.float64]
    leaf_points: list                    # per leaf, (M, 3) bound points
    larva_radius: NDArray[np.float64]

    def tuple(self):
        return (self.leaves, self.decals, self.dstart, self.larvae, self.segs, self.sstart, self.markers,
                self.boards, self.soil, self.light)


def _norm_bbox(points_cam: NDArray[np.float64], margin_mm: float) -> NDArray[np.float64]:
    """Bounding box ``[xmin, xmax, ymin, ymax]`` in normalised coordinates of points grown by a margin."""
    z = points_cam[:, 2]
    if np.any(z <= margin_mm):
        front = z > margin_mm
        if not np.any(front):
            return np.array([1.0, -1.0, 1.0, -1.0])  # empty box: never tested
        # part of the object is behind the camera: test it everywhere
        return np.array([-1e9, 1e9, -1e9, 1e9])
    xn = points_cam[:, 0] / z
    yn = points_cam[:, 1] / z
    g = margin_mm * (1.0 + np.maximum(np.abs(xn), np.abs(yn))) ** 2 / (z - margin_mm)
    return np.array([np.min(xn - g), np.max(xn + g), np.min(yn - g), np.max(yn + g)])


def camera_bboxes(ps: PackedScene, calib: StereoCalibration, side: str):
    """Per-object boxes in this camera's normalised image plane (for culling)."""
    o, M = camera_pose(calib, side)
    Rc = M.T

    def cam(p):
        return (np.asarray(p, float).reshape(-1, 3) - o) @ Rc.T

    lbb = np.array([_norm_bbox(cam(p), 2.0) for p in ps.leaf_points]).reshape(-1, 4)
    sbb = np.zeros((ps.segs.shape[0], 4))
    vbb = np.zeros((ps.larvae.shape[0], 4))
    for k in range(ps.larvae.shape[0]):
        r = ps.larvae[k, _k.V_R]
        j0, j1 = ps.sstart[k], ps.sstart[k + 1]
        for j in range(j0, j1):
            sbb[j] = _norm_bbox(cam(ps.segs[j, 0:6]), 1.05 * r + 0.05)
        b = sbb[j0:j1]
        vbb[k] = [b[:, 0].min(), b[:, 1].max(), b[:, 2].min(), b[:, 3].max()]
    mbb = np.zeros((ps.markers.shape[0], 4))
    for i, mk in enumerate(ps.markers):
        mbb[i] = _norm_bbox(cam(mk[0:3]), 1.1 * mk[_k.M_ROUT] + 0.05)
    bbb = np.zeros((ps.boards.shape[0], 4))
    for i, bd in enumerate(ps.boards):
        o_, ex, ey, sq = bd[0:3], bd[3:6], bd[6:9], bd[_k.B_SQ]
        m = bd[_k.B_MARGIN]
        xs = np.array([-m, sq * bd[_k.B_NX] + m])
        ys = np.array([-m, sq * bd[_k.B_NY] + m])
        corners = np.array([o_ + x * ex + y * ey for x in xs for y in ys])
        bbb[i] = _norm_bbox(cam(corners), 1.0)
    return lbb, vbb, sbb, mbb, bbb


def edge_mask(lab: NDArray[np.int32], dep: NDArray[np.float32], tex: NDArray[np.uint8],
              foot: float) -> NDArray[np.bool_]:
    """Pixels whose 3x3 neighbourhood holds a label change, a depth jump or a texture edge, ``(H, W)``.

    The depth threshold is 0.6 mm plus two pixel footprints (``2 * depth * foot``)
    of the nearer pixel of each neighbouring pair.
    """
    out = tex.astype(bool)
    thr = np.float32(0.6) + np.float32(2.0 * foot) * dep
    # each of the 4 forward neighbour directions marks both pixels of a discontinuous pair
    for (ya, xa), (yb, xb) in (((slice(None), slice(0, -1)), (slice(None), slice(1, None))),
                               ((slice(0, -1), slice(None)), (slice(1, None), slice(None))),
                               ((slice(0, -1), slice(0, -1)), (slice(1, None), slice(1, None))),
                               ((slice(0, -1), slice(1, None)), (slice(1, None), slice(0, -1)))):
        d = lab[ya, xa] != lab[yb, xb]
        d |= np.abs(dep[ya, xa] - dep[yb, xb]) > np.minimum(thr[ya, xa], thr[yb, xb])
        out[ya, xa] |= d
        out[yb, xb] |= d
    return out


@dataclass
class RenderResult:
    radiance: NDArray[np.float32]      # (H, W, nch)
    instances: NDArray[np.uint16]      # (H, W), only visible larva pixels
    cover_px: NDArray[np.int64]        # (n_larvae,) pixel-centre rays meeting each larva at all
    edge_px: int


def render_view(ps: PackedScene, calib: StereoCalibration, side: str, *, nch: int = 1,
                supersample: int = 4) -> RenderResult:
    """Render one camera of the calibration (its image size and intrinsics)."""
    cam = calib.left if side == "left" else calib.right
    W, H = calib.image_size_wh
    grid = ray_grid(cam, (W, H))
    o, M = camera_pose(calib, side)
    cb = camera_bboxes(ps, calib, side)
    sc = ps.tuple()
    foot = 1.0 / min(cam.fx, cam.fy)
    nv = ps.larvae.shape[0]
    col = np.zeros((H, W, nch), np.float32)
    lab = np.zeros((H, W), np.int32)
    dep = np.zeros((H, W), np.float32)
    tex = np.zeros((H, W), np.uint8)
    cover = np.zeros((H, max(nv, 1)), np.int64)
    e_i = np.zeros(0, np.int64)
    k12 = dist12(cam)
    skew = float(cam.K[0, 1])
    _k.render_pixels(True, grid, e_i, e_i, 1, cam.fx, cam.fy, cam.cx, cam.cy, skew, k12, o[0], o[1], o[2], M,
                     foot, sc, cb, nch, col, lab, dep, tex, np.zeros((1, 1), np.uint16), cover)
    inst = np.where((lab >= 1) & (lab <= nv), lab, 0).astype(np.uint16)
    n_edge = 0
    if supersample > 1:
        mask = edge_mask(lab, dep, tex, foot)
        rows, cols = np.nonzero(mask)
        n_edge = rows.size
        if n_edge:
            _k.render_pixels(False, grid, rows.astype(np.int64), cols.astype(np.int64), int(supersample), cam.fx,
                             cam.fy, cam.cx, cam.cy, skew, k12, o[0], o[1], o[2], M, foot, sc, cb, nch, col,
                             lab, dep, tex, inst, cover)
    return RenderResult(col, inst, cover.sum(axis=0)[:nv], n_edge)


@dataclass(frozen=True)
class CameraResponse:
    """Per-camera gain and offset (DN) of the imaging model."""

    gain: float = 1.0
    offset_dn: float = 0.0


def expose(radiance: NDArray[np.float32], cfg, response: CameraResponse, rng: np.random.Generator, *,
           principal_point_xy, sensor_size_wh, roi_offset_xy=(0, 0)) -> NDArray[np.uint8]:
    """Vignetting, optical blur, gain/offset, shot and read noise, 8-bit quantisation, optional JPEG.

    Parameters
    ----------
    radiance : (H, W, nch) ndarray of float32
        Linear scene radiance, 1.0 ~ a white Lambertian surface facing the light.
    principal_point_xy : (float, float)
        In the full sensor's pixels (vignetting is centred there).
    roi_offset_xy : (int, int)
        Sensor position of pixel (0, 0) of `radiance`.

    Returns
    -------
    (H, W) or (H, W, 3) ndarray of uint8
    """
    H, W, nch = radiance.shape
    img = radiance.astype(np.float32, copy=True)
    if cfg.vignetting > 0:
        x = np.arange(W, dtype=np.float32) + roi_offset_xy[0] - principal_point_xy[0]
        y = np.arange(H, dtype=np.float32) + roi_offset_xy[1] - principal_point_xy[1]
        half_diag2 = (sensor_size_wh[0] ** 2 + sensor_size_wh[1] ** 2) / 4.0
        r2 = (y[:, None] ** 2 + x[None, :] ** 2) / half_diag2
        img *= (1.0 - cfg.vignetting * np.minimum(r2, 1.5))[:, :, None]
    if cfg.blur_px > 0:
        for ch in range(nch):
            img[:, :, ch] = cv2.GaussianBlur(img[:, :, ch], (0, 0), cfg.blur_px, borderType=cv2.BORDER_REFLECT)
    dn = img * np.float32(255.0 * cfg.exposure * response.gain) + np.float32(response.offset_dn + 2.0)
    if cfg.shot_noise_dn > 0 or cfg.read_noise_dn > 0:
        var = np.float32(cfg.read_noise_dn ** 2) + np.float32(cfg.shot_noise_dn) * np.maximum(dn, 0)
        dn = dn + np.sqrt(var) * rng.standard_normal(dn.shape, dtype=np.float32)
    out = np.clip(np.rint(dn), 0, 255).astype(np.uint8)
    out = out[:, :, 0] if nch == 1 else out
    if cfg.jpeg_quality:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)])
        out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED if nch == 3 else cv2.IMREAD_GRAYSCALE)
    return out
