"""Matching on rectified windows only: the pipeline never rectifies whole images.

`RoiMatcher` builds float rectification maps for both cameras once and,
per target, remaps just the window around its points in the left image and
the strip of the right image they can match in. It also normalises the
epipolar geometry so that one matcher serves every rig: a vertical rig
(baseline along y) is matched along columns by transposing the windows, a
rig whose second camera sits at -x or -y by flipping them; in the
matcher's frame the match always lies at ``x - d`` with ``d > 0``.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
from numpy.typing import NDArray

from .matching import MatchConfig, MatchResult, match_points
from .rectification import StereoRig
from .types import Instance


class RoiMatcher:
    """Constrained matching of rectified points, remapping only the windows it needs.

    Parameters
    ----------
    rig : StereoRig
    disparity_range_px : (float, float)
        Searched disparities along the baseline (> 0 in front of the rig).
    match_config : MatchConfig
    mask_margin_px : int
        Dilation of mask-shaped templates (whole-mask matches).
    """

    def __init__(self, rig: StereoRig, disparity_range_px: tuple[float, float], *,
                 match_config: MatchConfig = MatchConfig(), mask_margin_px: int = 2) -> None:
        self.rig = rig
        self.disparity_range_px = disparity_range_px
        self.match_config = match_config
        self.mask_margin_px = mask_margin_px
        self._maps = {side: cv2.initUndistortRectifyMap(*self._kdrp(side), rig.image_size_wh, cv2.CV_32FC1)
                      for side in ("left", "right")}

    def _kdrp(self, side):
        c = self.rig.calibration
        cam = c.left if side == "left" else c.right
        R, P = (self.rig.R1, self.rig.P1) if side == "left" else (self.rig.R2, self.rig.P2)
        return cam.K, cam.dist, R, P

    def roi(self, left, right, pts_rect: NDArray, window_px: int, *, row_search_px: int = 0,
            extra_px: float = 0.0) -> "RoiWindow":
        """Rectified crops of both images that serve every match of ``pts_rect`` (and ``extra_px`` around).

        Build one per target and pass it to :meth:`match` as ``roi=``: the
        passes of a target (body core, whole mask, derivative along the
        body, leaf probes) then share one remap of each image, one
        rectified mask per instance and one derivative image per direction.
        """
        x0, y0, x1, y1 = self._bounds(pts_rect, window_px, row_search_px, extra_px)
        return RoiWindow(self, left, right, x0, y0, x1 - x0, y1 - y0)

    def match(self, left, right, pts_rect: NDArray, window_px: int, *, instance: Instance | None = None,
              row_search_px: int = 0, erode_px: int = 0, along_dir_xy: NDArray | None = None,
              roi: "RoiWindow | None" = None, min_score: float | None = None,
              lr_check: bool | None = None, disparity_range_px=None) -> MatchResult:
        """Match rectified left points into the right image.

        Parameters
        ----------
        left, right : (H, W) ndarray of uint8
            The original (distorted) grey images.
        pts_rect : (N, 2) ndarray of float
            Points in the rectified left image.
        window_px : int
            Odd template size.
        instance : Instance, optional
            Makes the template mask-shaped: the instance's mask, rectified,
            dilated by ``mask_margin_px`` (or eroded by ``erode_px`` for the
            body's core), so that what lies beside the body does not steer
            the match.
        along_dir_xy : (2,) ndarray, optional
            Match the image derivative along this rectified direction (the
            body's axis) instead of the image itself.
        roi : RoiWindow, optional
            Crops from :meth:`roi` to reuse; a new one is made when the
            points do not fit in it.
        min_score : float, optional
            Overrides the configuration's ``min_score`` for this call.
        lr_check : bool, optional
            Overrides the configuration's ``lr_check`` for this call.
        disparity_range_px : (2,) or (N, 2) array_like, optional
            A narrower search than the matcher's range (e.g. around a coarse
            estimate), clipped to it (each range must overlap it: ValueError
            otherwise); the crops stay those of the full range.

        Returns
        -------
        MatchResult
            Disparities along the baseline, > 0 in front of the rig.
        """
        dmin, dmax = self.disparity_range_px
        rng = (dmin, dmax)
        if disparity_range_px is not None:
            r = np.clip(np.asarray(disparity_range_px, float), dmin, dmax)
            lo_hi = r.reshape(-1, 2)
            if not np.all(lo_hi[:, 0] < lo_hi[:, 1]):
                raise ValueError(f"`disparity_range_px` must overlap the matcher's range ({dmin:.1f}, {dmax:.1f})")
            rng = r if r.ndim == 2 else (float(r[0]), float(r[1]))
        if roi is None or not roi.contains(self._bounds(pts_rect, window_px, row_search_px)):
            roi = self.roi(left, right, pts_rect, window_px, row_search_px=row_search_px)
        L, R = roi.images(along_dir_xy)
        pts = self._pts_to_epipolar(pts_rect - [roi.x0, roi.y0], (roi.w, roi.h))
        masks = None
        if instance is not None:
            masks = self._template_masks(roi.mask(instance, erode_px), pts, window_px)
        cfg = replace(self.match_config, row_search_px=row_search_px)
        if min_score is not None:
            cfg = replace(cfg, min_score=min_score)
        if lr_check is not None:
            cfg = replace(cfg, lr_check=lr_check)
        return match_points(L, R, pts, disparity_range_px=rng, window_px=window_px,
                            template_masks=masks, config=cfg)

    def _bounds(self, pts_rect, window_px, row_search_px, extra_px=0.0):
        """(x0, y0, x1, y1) that a ROI must cover for these points (see :meth:`roi`)."""
        dmin, dmax = self.disparity_range_px
        half = window_px // 2 + row_search_px + 2 + int(np.ceil(max(extra_px, 0.0)))
        lo = np.floor(pts_rect.min(axis=0)).astype(int) - half
        hi = np.ceil(pts_rect.max(axis=0)).astype(int) + half + 1
        along = 1 if self.rig.vertical else 0
        reach = int(np.ceil(dmax)) + 8
        if self.rig.baseline_sign > 0:
            lo[along] -= reach
        else:
            hi[along] += reach
        return int(lo[0]), int(lo[1]), int(hi[0]), int(hi[1])

    def _template_masks(self, M, pts, window_px):
        """The mask's window at each point (False outside the crop); None where it has < 9 pixels."""
        hw = window_px // 2
        n = 2 * hw + 1
        H, W = M.shape
        masks = []
        for x, y in np.rint(pts).astype(int).tolist():
            ya, yb, xa, xb = max(y - hw, 0), min(y + hw + 1, H), max(x - hw, 0), min(x + hw + 1, W)
            win = np.zeros((n, n), bool)
            if ya < yb and xa < xb:
                win[ya - (y - hw):yb - (y - hw), xa - (x - hw):xb - (x - hw)] = M[ya:yb, xa:xb] > 0
            masks.append(win if np.count_nonzero(win) >= 9 else None)
        return masks

    def _remap_roi(self, image, side, x0, y0, w, h, *, origin_xy=(0, 0), nearest=False) -> NDArray[np.float32]:
        """The rectified window ``[x0, x0+w) x [y0, y0+h)`` of an original image (or of a crop at origin_xy)."""
        mx, my = self._maps[side]
        H, W = mx.shape
        xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
        out = np.zeros((h, w), np.float32)
        if xa < xb and ya < yb:
            ox, oy = origin_xy
            mxs, mys = mx[ya:yb, xa:xb], my[ya:yb, xa:xb]
            if ox or oy:
                mxs, mys = mxs - np.float32(ox), mys - np.float32(oy)
            out[ya - y0:yb - y0, xa - x0:xb - x0] = cv2.remap(
                image, mxs, mys,
                cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT, borderValue=0).astype(np.float32)
        return out

    def _to_epipolar(self, a: NDArray) -> NDArray:
        """Rectified window -> matcher frame (search along +x, right image at x - d)."""
        if self.rig.vertical:
            a = a.T
        if self.rig.baseline_sign < 0:
            a = a[:, ::-1]
        return np.ascontiguousarray(a)

    def _pts_to_epipolar(self, pts_local: NDArray, roi_wh) -> NDArray:
        p = pts_local.copy()
        w, h = roi_wh
        if self.rig.vertical:
            p = p[:, ::-1]
            w, h = h, w
        if self.rig.baseline_sign < 0:
            p[:, 0] = (w - 1) - p[:, 0]
        return p


def _along(img: NDArray, t: NDArray) -> NDArray[np.float32]:
    """Derivative of the image along the direction ``t = (tx, ty)`` (3x3 Sobel)."""
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    return (t[0] * gx + t[1] * gy).astype(np.float32)


class RoiWindow:
    """Rectified crops ``[x0, x0+w) x [y0, y0+h)`` of both images, in the matcher's frame (lazy extras).

    Made by :meth:`RoiMatcher.roi`; caches the derivative images per
    direction and the rectified (eroded or dilated) masks per instance.
    """

    def __init__(self, matcher: RoiMatcher, left, right, x0: int, y0: int, w: int, h: int) -> None:
        self.matcher = matcher
        self.x0, self.y0, self.w, self.h = x0, y0, w, h
        self.L = matcher._to_epipolar(matcher._remap_roi(left, "left", x0, y0, w, h))
        self.R = matcher._to_epipolar(matcher._remap_roi(right, "right", x0, y0, w, h))
        self._along: dict = {}
        self._masks: dict = {}

    def __getstate__(self) -> dict:
        """Pickled without its matcher (whose maps are the size of the images) and its caches (keyed by
        object id); the receiver sets ``matcher`` to its own, equal one (`pestloc.match_jobs`)."""
        state = dict(self.__dict__)
        state.update(matcher=None, _along={}, _masks={})
        return state

    def contains(self, bounds) -> bool:
        x0, y0, x1, y1 = bounds
        return self.x0 <= x0 and self.y0 <= y0 and x1 <= self.x0 + self.w and y1 <= self.y0 + self.h

    def images(self, along_dir_xy=None):
        """The crops, or their derivative along a rectified direction."""
        if along_dir_xy is None:
            return self.L, self.R
        m = self.matcher
        t = m._pts_to_epipolar(np.array([[0.0, 0.0], along_dir_xy], float), (self.w, self.h))
        t = t[1] - t[0]  # the direction in the matcher's frame (transposes and flips included)
        t = t / (np.linalg.norm(t) + 1e-12)
        key = (round(float(t[0]), 6), round(float(t[1]), 6))
        if key not in self._along:
            self._along[key] = (_along(self.L, t), _along(self.R, t))
        return self._along[key]

    def mask(self, inst: Instance, erode_px: int = 0) -> NDArray[np.uint8]:
        """The instance's mask rectified into the crop: eroded by ``erode_px`` or dilated by the margin."""
        key = (id(inst), int(erode_px))
        if key in self._masks:
            return self._masks[key]
        m = self.matcher
        base_key = (id(inst), None)
        if base_key not in self._masks:
            # remap only the part of the crop that can hold the mask: its box, rectified, plus a margin
            ox, oy = inst.offset_xy
            hh, ww = inst.mask.shape
            xs, ys = np.linspace(ox - 1, ox + ww, 5), np.linspace(oy - 1, oy + hh, 5)
            edge = np.array([(x, y) for x in xs for y in ys if x in (xs[0], xs[-1]) or y in (ys[0], ys[-1])])
            q = m.rig.rectify_points(edge, "left")
            pad = 3 + int(m.mask_margin_px)
            bx0 = max(int(np.floor(q[:, 0].min())) - pad, self.x0)
            by0 = max(int(np.floor(q[:, 1].min())) - pad, self.y0)
            bx1 = min(int(np.ceil(q[:, 0].max())) + pad + 1, self.x0 + self.w)
            by1 = min(int(np.ceil(q[:, 1].max())) + pad + 1, self.y0 + self.h)
            full = np.zeros((self.h, self.w), np.uint8)
            if bx0 < bx1 and by0 < by1:
                full[by0 - self.y0:by1 - self.y0, bx0 - self.x0:bx1 - self.x0] = m._remap_roi(
                    inst.mask.astype(np.uint8), "left", bx0, by0, bx1 - bx0, by1 - by0,
                    origin_xy=(ox, oy), nearest=True)
            self._masks[base_key] = m._to_epipolar(full)
        M = self._masks[base_key]
        if erode_px > 0:
            M = cv2.erode(M, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1,) * 2))
        elif m.mask_margin_px > 0:
            g = m.mask_margin_px
            M = cv2.dilate(M, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * g + 1, 2 * g + 1)))
        self._masks[key] = M
        return M
