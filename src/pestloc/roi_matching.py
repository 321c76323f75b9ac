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

    def match(self, left, right, pts_rect: NDArray, window_px: int, *, instance: Instance | None = None,
              row_search_px: int = 0, erode_px: int = 0, along_dir_xy: NDArray | None = None) -> MatchResult:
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

        Returns
        -------
        MatchResult
            Disparities along the baseline, > 0 in front of the rig.
        """
        dmin, dmax = self.disparity_range_px
        half = window_px // 2 + row_search_px + 2
        lo = np.floor(pts_rect.min(axis=0)).astype(int) - half
        hi = np.ceil(pts_rect.max(axis=0)).astype(int) + half + 1
        along = 1 if self.rig.vertical else 0
        reach = int(np.ceil(dmax)) + 8  # the matcher searches 3 px past the range, plus its kernel
        if self.rig.baseline_sign > 0:  # the right image holds the match at (coordinate - d)
            lo[along] -= reach
        else:
            hi[along] += reach
        x0, y0 = int(lo[0]), int(lo[1])
        w, h = int(hi[0] - lo[0]), int(hi[1] - lo[1])
        L = self._to_epipolar(self._remap_roi(left, "left", x0, y0, w, h))
        R = self._to_epipolar(self._remap_roi(right, "right", x0, y0, w, h))
        pts = self._pts_to_epipolar(pts_rect - [x0, y0], (w, h))
        if along_dir_xy is not None:
            t = self._pts_to_epipolar(np.array([[0.0, 0.0], along_dir_xy], float), (w, h))
            t = t[1] - t[0]  # the direction in the matcher's frame (transposes and flips included)
            t = t / (np.linalg.norm(t) + 1e-12)
            L, R = _along(L, t), _along(R, t)
        masks = None
        if instance is not None:
            masks = self._template_masks(instance, x0, y0, w, h, pts, window_px, erode_px)
        cfg = replace(self.match_config, row_search_px=row_search_px)
        return match_points(L, R, pts, disparity_range_px=(dmin, dmax), window_px=window_px,
                            template_masks=masks, config=cfg)

    def _template_masks(self, inst, x0, y0, w, h, pts, window_px, erode_px):
        ox, oy = inst.offset_xy
        M = self._to_epipolar(self._remap_roi(inst.mask.astype(np.uint8), "left", x0, y0, w, h,
                                              origin_xy=(ox, oy), nearest=True)).astype(np.uint8)
        if erode_px > 0:
            M = cv2.erode(M, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * erode_px + 1,) * 2))
        elif self.mask_margin_px > 0:
            m = self.mask_margin_px
            M = cv2.dilate(M, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1)))
        hw = window_px // 2
        Mp = np.pad(M, hw)
        masks = []
        for x, y in np.rint(pts).astype(int):
            win = Mp[y:y + 2 * hw + 1, x:x + 2 * hw + 1] > 0
            masks.append(win if win.shape == (2 * hw + 1, 2 * hw + 1) and win.sum() >= 9 else None)
        return masks

    def _remap_roi(self, image, side, x0, y0, w, h, *, origin_xy=(0, 0), nearest=False) -> NDArray[np.float32]:
        """The rectified window ``[x0, x0+w) x [y0, y0+h)`` of an original image (or of a crop at origin_xy)."""
        mx, my = self._maps[side]
        H, W = mx.shape
        xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
        out = np.zeros((h, w), np.float32)
        if xa < xb and ya < yb:
            ox, oy = origin_xy
            out[ya - y0:yb - y0, xa - x0:xb - x0] = cv2.remap(
                image, mx[ya:yb, xa:xb] - ox, my[ya:yb, xa:xb] - oy,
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
