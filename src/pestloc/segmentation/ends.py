"""Masks that stop short of a body's end: the darkness around a mask, the corridor past its ends, growth there.

A threshold segmenter loses a body's end where the light or the background
changes along it: across the edge of a cast shadow, or where the end runs
into a big dark region and the frame's background estimate drops to the
body's own grey (docs/segmentation.md, "Where the `nir` tail comes from").
What is left looks like a shorter larva, and its arc-length midpoint is
millimetres off. `grow_cut_ends` grows such a mask on past an end where the
image says the body goes on (`pestloc.end_checks.continuation_scores`),
inside a corridor that carries the body's axis straight on, and cuts the
growth back where the body's rim ends (`shadow.trim_cast_shadow`), as the
Mask R-CNN segmenter does past a box side that cut its mask.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from ..end_checks import continuation_scores
from ..strike import strike_point
from ..types import Instance
from .shadow import ShadowTrimConfig, trim_cast_shadow

__all__ = ["darkness_window", "end_corridor", "grow_cut_ends"]


def darkness_window(grey: NDArray[np.uint8], mask: NDArray[np.bool_], offset_xy, pad: int, ring_px: int, *,
                    min_body_px: int):
    """A mask in a window `pad` px around it, and the image's relative darkness there.

    The leaf level is the 75th percentile of the smoothed image in a ring
    up to `ring_px` around the mask; the body's level the 75th percentile
    of the darkness inside it. Returns ``((X0, Y0), mask, darkness, level)``
    in window coordinates, or None when the ring or the mask is too small
    (< 10 and `min_body_px` pixels), the leaf is black or the body no darker.
    """
    ox, oy = offset_xy
    H, W = grey.shape
    X0, Y0 = max(ox - pad, 0), max(oy - pad, 0)
    X1, Y1 = min(ox + mask.shape[1] + pad, W), min(oy + mask.shape[0] + pad, H)
    s = cv2.GaussianBlur(grey[Y0:Y1, X0:X1], (0, 0), 1.0).astype(np.float32)
    big = np.zeros(s.shape, bool)
    big[oy - Y0:oy - Y0 + mask.shape[0], ox - X0:ox - X0 + mask.shape[1]] = mask
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * ring_px + 1, 2 * ring_px + 1))
    outside = (cv2.dilate(big.view(np.uint8), disc) > 0) & ~big
    if outside.sum() < 10 or big.sum() < min_body_px:
        return None
    leaf = float(np.percentile(s[outside], 75))
    if leaf <= 1:
        return None
    dark = (leaf - s) / leaf
    level = float(np.percentile(dark[big], 75))
    if level <= 0.05:
        return None
    return (X0, Y0), big, dark, level


def end_corridor(shape: tuple[int, int], path: NDArray, half_width: float, reach: float,
                 ends=(0, 1)) -> NDArray[np.bool_]:
    """Pixels within `half_width` + 1.5 px of the body's axis carried straight on past its `ends`.

    The axis at an end is the chord from two half widths inside the tip to
    the tip (`path` in the window's coordinates, its first point end 0, its
    last end 1); the corridor starts a half width behind the tip and reaches
    `reach` px (+ a half width) past it.
    """
    path = np.asarray(path, float)
    r = float(half_width)
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    ok = np.zeros(shape, bool)
    for k in ends:
        e, s_in = (0, min(2 * r, cum[-1])) if k == 0 else (len(path) - 1, max(cum[-1] - 2 * r, 0.0))
        q = np.array([np.interp(s_in, cum, path[:, 0]), np.interp(s_in, cum, path[:, 1])])
        u = path[e] - q
        n = float(np.hypot(*u))
        if n == 0:
            continue
        u /= n
        along = (xx - path[e][0]) * u[0] + (yy - path[e][1]) * u[1]
        across = np.abs((xx - path[e][0]) * u[1] - (yy - path[e][1]) * u[0])
        ok |= (along >= -r) & (along <= reach + r) & (across <= r + 1.5)
    return ok


def grow_cut_ends(grey: NDArray[np.uint8], inst: Instance, *, reach: float = 1.5, fraction: float = 0.5,
                  gate: float = 0.6, trim: ShadowTrimConfig | None = ShadowTrimConfig(),
                  others: list[Instance] = ()) -> Instance:
    """`inst` grown past each end where the body goes on (continuation score >= `gate`).

    Past such an end, pixels darker than `fraction` of the body's darkness
    level (against the leaf ring around the mask, `darkness_window`),
    connected to the mask and inside the `end_corridor` (up to `reach` body
    widths past the tip, plus half a width) are added; the grown mask is
    then cut back where the body's rim ends (`trim_cast_shadow` with `trim`;
    None: no cut): a growth into the larva's own shadow past its tip, or into
    a dark region, has no rim. Only grown pixels can go; the mask's own stay.
    No end grows whose corridor reaches another instance of `others` (two
    larvae end to end: each tip would read as the body going on into the
    other). Returned unchanged where nothing is grown, the mask is not a
    single plain body (a `strike_point` flag, default settings), or nothing
    grown survives the cut. Where the leaf past the cut is about as dark as
    the masked body (a deep shadow over the body's end) the end test gives
    no verdict and nothing grows.
    """
    sp = strike_point(inst.mask)
    if sp.path_xy is None or len(sp.path_xy) < 4 or sp.flags or not sp.body_width_px > 0:
        return inst
    w = float(sp.body_width_px)
    scores = continuation_scores(grey, inst.mask, inst.offset_xy, sp.path_xy, w)
    ends = [k for k, v in enumerate(scores) if np.isfinite(v) and v >= gate]
    if not ends:
        return inst
    px = int(np.ceil(reach * w))
    win = darkness_window(grey, inst.mask, inst.offset_xy, px + 8, 7, min_body_px=1)
    if win is None:
        return inst
    (X0, Y0), big, dark, level = win
    path = sp.path_xy + np.array([inst.offset_xy[0] - X0, inst.offset_xy[1] - Y0], float)
    taken = np.zeros(big.shape, bool)
    for o in others:
        taken |= o.in_window(X0, Y0, *big.shape)
    taken &= ~big
    if taken.any():
        taken = cv2.dilate(taken.view(np.uint8), np.ones((5, 5), np.uint8)) > 0
    ok = big.copy()
    for k in ends:
        lane = end_corridor(big.shape, path, 0.5 * w, px, (k,)) & ~big
        if not (lane & taken).any():
            ok |= lane
    if not (ok & ~big).any():
        return inst
    cand = ((dark >= fraction * level) & ok) | big
    n, lab = cv2.connectedComponents(cand.view(np.uint8), connectivity=8)
    hits = np.bincount(lab[big], minlength=n)
    hits[0] = 0
    new = lab == int(np.argmax(hits))
    if int(new.sum()) <= int(big.sum()):
        return inst
    if trim is not None:
        cut, _ = trim_cast_shadow(new, dark, trim)
        new = big | (cut & new)
    if int(new.sum()) <= int(big.sum()):
        return inst
    ys, xs = np.nonzero(new)
    y0, x0 = int(ys.min()), int(xs.min())
    return Instance(new[y0:ys.max() + 1, x0:xs.max() + 1].copy(), (X0 + x0, Y0 + y0), inst.score, inst.label)
