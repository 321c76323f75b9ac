"""Image tests of a mask's ends: does the body go on past where its mask stops?

A segmenter may stop a mask in the middle of a body: where the body runs
out of a leaf's shadow into the light, across a dark band of the leaf, or
where a split of touching larvae cut one of them. What is left looks like
a whole, shorter larva, with a rounded end (the `nir` shadow trim rounds
it), so the shape tests of :mod:`pestloc.strike` and the pipeline's cut-end
test pass it, and its arc-length midpoint is millimetres from the larva's.
The image past the end tells: beyond a real tip lies leaf, as bright as
the leaf beside it; beyond a cut, the body goes on, about as dark relative
to the leaf beside it as the masked body is.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["continuation_scores", "body_goes_on"]


def _sample(g: NDArray[np.float32], excl: NDArray[np.bool_], tip, t, n, s01, u01, w: float) -> float:
    """Mean of `g` over a small grid (s along `t`, u along `n`, in body widths), mask pixels left out.

    NaN when less than 80 % of the grid lies in the window or nothing outside the mask remains.
    """
    ss = np.linspace(s01[0] * w, s01[1] * w, 6)
    uu = np.linspace(u01[0] * w, u01[1] * w, 4)
    pts = tip[None, None] + ss[:, None, None] * t + uu[None, :, None] * n
    c = np.round(pts[..., 0]).astype(int)
    r = np.round(pts[..., 1]).astype(int)
    inside = (r >= 0) & (r < g.shape[0]) & (c >= 0) & (c < g.shape[1])
    if inside.mean() < 0.8:
        return float("nan")
    r, c = r[inside], c[inside]
    keep = ~excl[r, c]
    return float(np.mean(g[r[keep], c[keep]])) if keep.any() else float("nan")


def continuation_scores(grey: NDArray[np.uint8], mask: NDArray[np.bool_], offset_xy, path_xy: NDArray,
                        width_px: float, *, min_contrast: float = 0.2) -> list[float]:
    """For each end of a body's path: how much the image past the mask's tip looks like more body.

    At each end, the tip is where the path, produced along its last body
    width, leaves the mask. Past it, a strip along the axis (0.3-1.3
    widths out, half a width wide) is compared with two flank strips beside
    it (0.9-1.5 widths to either side): ``(leaf - strip) / (leaf - body)``
    on the image smoothed with sigma 1 px, where `leaf` is the brighter
    flank and `body` the median of the masked body. About 0 beyond a real
    tip, about 1 where the body goes on. NaN where it cannot be told: the
    strips leave the image, or the body is not darker than that leaf by
    `min_contrast` of the leaf's level (a body in a shadow next to a leaf
    in the shadow too, soil beside the end).

    Parameters
    ----------
    grey : (H, W) uint8
        The image the mask was segmented in.
    mask, offset_xy : the instance's mask crop and its (x, y) offset in `grey`.
    path_xy : (N, 2) float
        The body's skeleton path in mask coordinates (`StrikeResult.path_xy`).
    width_px : float
        Body width.
    """
    path = np.asarray(path_xy, float)
    w = float(width_px)
    if path.ndim != 2 or len(path) < 4 or not w > 0:
        return []
    H, W = grey.shape
    ox, oy = (int(v) for v in offset_xy)
    pad = int(np.ceil(2.0 * w)) + 2
    X0, Y0 = max(ox - pad, 0), max(oy - pad, 0)
    X1, Y1 = min(ox + mask.shape[1] + pad, W), min(oy + mask.shape[0] + pad, H)
    g = cv2.GaussianBlur(grey[Y0:Y1, X0:X1], (0, 0), 1.0).astype(np.float32)
    big = np.zeros(g.shape, bool)
    big[oy - Y0:oy - Y0 + mask.shape[0], ox - X0:ox - X0 + mask.shape[1]] = mask
    if not big.any():
        return []
    body = float(np.median(g[big]))
    p = path + np.array([ox - X0, oy - Y0], float)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    out = []
    for P, sp in ((p[::-1], s[-1] - s[::-1]), (p, s)):          # the path's start, then its end
        k = min(int(np.searchsorted(sp, sp[-1] - max(w, 3.0))), len(P) - 2)
        t = P[-1] - P[k]
        if not np.linalg.norm(t) > 0:
            out.append(float("nan"))
            continue
        t = t / np.linalg.norm(t)
        n = np.array([-t[1], t[0]])
        tip = P[-1].copy()
        for _ in range(int(2 * w) + 3):                          # on to the mask's edge
            q = tip + t
            c, r = int(round(q[0])), int(round(q[1]))
            if not (0 <= r < big.shape[0] and 0 <= c < big.shape[1]) or not big[r, c]:
                break
            tip = q
        strip = _sample(g, big, tip, t, n, (0.3, 1.3), (-0.25, 0.25), w)
        flanks = [_sample(g, big, tip, t, n, (0.3, 1.3), u, w) for u in ((0.9, 1.5), (-1.5, -0.9))]
        leaf = np.nanmax(flanks) if np.isfinite(flanks).any() else float("nan")
        if not (np.isfinite(strip) and np.isfinite(leaf)) or leaf - body <= 0 or leaf - body < min_contrast * leaf:
            out.append(float("nan"))
            continue
        out.append(float((leaf - strip) / (leaf - body)))
    return out


def body_goes_on(grey: NDArray[np.uint8], mask: NDArray[np.bool_], offset_xy, path_xy: NDArray,
                 width_px: float, *, score_range: tuple[float, float] = (0.6, 2.0)) -> bool:
    """True when past some end of the mask the body goes on (a continuation score in `score_range`).

    The upper bound keeps out strips much darker than the body itself
    (soil past a leaf's edge, a hole), which are not more body.
    """
    lo, hi = score_range
    return any(lo <= v <= hi for v in continuation_scores(grey, mask, offset_xy, path_xy, width_px))
