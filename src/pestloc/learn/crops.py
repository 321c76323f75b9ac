"""Where a learned segmenter looks: cheap dark-region proposals and the crops around them.

Whole-frame Mask R-CNN on a 3072x2048 image costs seconds on two CPU cores,
and downscaling the frame would shrink the thinnest larvae (6 px wide) to a
few pixels. So the learned segmenter runs at full resolution on crops around
*proposals*: regions darker than the leaf around them, found at half
resolution by the same relative-darkness measure as the `nir` segmenter but
with a generous threshold and no shape or appearance filters (the network
decides). Training samples crops the same way (before the core rescue of
faint regions, which came after the shipped model: see `ProposalConfig`), so
the model sees at training time what it will see at inference: larvae, and
the shadows, veins, frass and holes that a darkness threshold also lets
through.

Everything here is NumPy/OpenCV; the network code is in `pestloc.learn.model`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from ..segmentation.base import ScaleHint, to_grey


@dataclass(frozen=True)
class ProposalConfig:
    """Tunables of `propose` (darkness is relative to the local leaf level, 0..1)."""

    detect_scale: float = 0.5            # search at this image scale
    blur_sigma_px: float = 1.0           # at full resolution
    background_kernel_mm: float = 7.0    # grey closing, wider than the widest body at the near depth
    min_darkness: float = 0.12           # region extent: generous, the network decides
    min_peak_darkness: float = 0.4       # a region needs a share of pixels this dark ...
    min_peak_share: float = 0.1          # ... at least this share (larvae: >= 0.57 at their 90th percentile)
    min_area_mm2: float = 3.0            # over the whole depth range (the far end)
    min_length_mm: float = 4.0
    min_background: float = 0.25         # share of the bright leaf level below which = soil
    rescue_cores: bool = True            # a region failing only `min_peak_share` (a larva joined to a
                                         # big faint one, soil's texture, a leaf edge's shadow) still
                                         # proposes its clearly dark cores (docs/maskrcnn.md) ...
    rescue_darkness: float = 0.4         # ... the pixels at least this dark ...
    rescue_min_area_mm2: float = 250.0   # ... of a faint region this big (two of the largest larvae;
                                         # smaller faint regions are shadows and stains, not joins)
    scale: ScaleHint = ScaleHint()

    def __post_init__(self) -> None:
        if not 0 < self.detect_scale <= 1:
            raise ValueError(f"`detect_scale` must be in (0, 1], got {self.detect_scale}")
        if not 0 < self.min_darkness < 1:
            raise ValueError(f"`min_darkness` must be in (0, 1), got {self.min_darkness}")
        if not self.min_darkness < self.rescue_darkness < 1:
            raise ValueError(f"`rescue_darkness` must be in (min_darkness, 1), got {self.rescue_darkness}")
        if not (np.isfinite(self.rescue_min_area_mm2) and self.rescue_min_area_mm2 >= 0):
            raise ValueError(f"`rescue_min_area_mm2` must be >= 0, got {self.rescue_min_area_mm2}")


def propose(image: NDArray[np.uint8], config: ProposalConfig = ProposalConfig()) -> NDArray[np.int64]:
    """Boxes of dark regions that might hold a larva.

    A region is its connected pixels at least `min_darkness` dark; it is
    proposed when a `min_peak_share` of it is `min_peak_darkness` dark. A
    big region that fails only that share (`rescue_min_area_mm2` or more:
    a larva joined to textured soil or a leaf edge's shadow) proposes its
    own `rescue_darkness` cores instead (`rescue_cores`).

    Parameters
    ----------
    image : (H, W) or (H, W, 3) ndarray of uint8
    config : ProposalConfig

    Returns
    -------
    (N, 4) ndarray of int64
        ``x0, y0, x1, y1`` (exclusive ends) in full-resolution pixels, largest first.

    Examples
    --------
    >>> img = np.full((200, 300), 160, np.uint8)
    >>> img[95:101, 60:200] = 60
    >>> propose(img, ProposalConfig(scale=ScaleHint(focal_px=500.0))).tolist()
    [[58, 92, 202, 104]]
    """
    grey = to_grey(image)
    H, W = grey.shape
    cfg = config
    ds = cfg.detect_scale
    f = cfg.scale.focal_px
    z0, z1 = cfg.scale.depth_range_mm
    small = grey if ds == 1 else cv2.resize(grey, (max(round(W * ds), 1), max(round(H * ds), 1)),
                                            interpolation=cv2.INTER_AREA)
    sm = cv2.GaussianBlur(small, (0, 0), max(cfg.blur_sigma_px * ds, 0.5))
    k = int(round(cfg.background_kernel_mm * f / z0 * ds)) | 1
    bg = cv2.morphologyEx(sm, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    leaf = float(np.percentile(sm[::4, ::4], 90))
    floor = max(20.0, cfg.min_background * leaf)
    d8 = cv2.divide(cv2.subtract(bg, sm), cv2.max(bg, int(np.ceil(floor))), scale=255)
    d8[bg < floor] = 0
    dark = (d8 >= int(np.ceil(cfg.min_darkness * 255))).astype(np.uint8)
    n, lab, st, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
    peak = np.bincount(lab[d8 >= int(np.ceil(cfg.min_peak_darkness * 255))], minlength=n)
    amin = cfg.min_area_mm2 * (f / z1 * ds) ** 2
    lmin = cfg.min_length_mm * f / z1 * ds
    sized = [i for i in range(1, n) if st[i, cv2.CC_STAT_AREA] >= amin and max(st[i, 2], st[i, 3]) >= lmin]
    peaked = {i: peak[i] >= cfg.min_peak_share * st[i, cv2.CC_STAT_AREA] for i in sized}
    s = st[[i for i in sized if peaked[i]]]
    faint = ([i for i in sized if not peaked[i]
              and st[i, cv2.CC_STAT_AREA] >= cfg.rescue_min_area_mm2 * (f / z1 * ds) ** 2]
             if cfg.rescue_cores else [])
    if faint:
        # A larva lying half over soil or in a leaf edge's shadow joins the faint region around it,
        # whose clearly dark share is then far below the floor; its own core still stands out.
        in_faint = np.zeros(n, bool)
        in_faint[faint] = True
        cores = (in_faint[lab] & (d8 >= int(np.ceil(cfg.rescue_darkness * 255)))).astype(np.uint8)
        _, _, s2, _ = cv2.connectedComponentsWithStats(cores, connectivity=8)
        ok = (s2[1:, cv2.CC_STAT_AREA] >= amin) & (np.maximum(s2[1:, 2], s2[1:, 3]) >= lmin)
        s = np.concatenate([s, s2[1:][ok]])
    if not len(s):
        return np.zeros((0, 4), np.int64)
    order = np.argsort(-s[:, cv2.CC_STAT_AREA], kind="stable")
    s = s[order]
    x0 = np.floor(s[:, 0] / ds) - 2
    y0 = np.floor(s[:, 1] / ds) - 2
    x1 = np.ceil((s[:, 0] + s[:, 2]) / ds) + 2
    y1 = np.ceil((s[:, 1] + s[:, 3]) / ds) + 2
    boxes = np.stack([np.clip(x0, 0, W), np.clip(y0, 0, H), np.clip(x1, 0, W), np.clip(y1, 0, H)], axis=1)
    return boxes.astype(np.int64)


@dataclass(frozen=True)
class CropLayout:
    """How crops are cut around proposals (pixels at full resolution)."""

    margin_px: int = 24        # context kept around a proposal
    multiple_px: int = 32      # crop sides are multiples of this (the network's largest stride)
    min_side_px: int = 96
    max_side_px: int = 320     # bigger proposals are tiled with overlapping crops

    def __post_init__(self) -> None:
        if not (self.multiple_px > 0 and self.min_side_px % self.multiple_px == 0
                and self.max_side_px % self.multiple_px == 0 and self.min_side_px <= self.max_side_px):
            raise ValueError("crop sides must be multiples of `multiple_px` with min <= max")
        if not 0 <= 2 * self.margin_px < self.max_side_px:
            raise ValueError(f"`margin_px` must be in [0, max_side_px / 2), got {self.margin_px}")


def _span(lo: int, hi: int, limit: int, layout: CropLayout) -> list[tuple[int, int]]:
    """Crop intervals covering ``[lo, hi)`` plus the margin, inside ``[0, limit)``."""
    m, q = layout.margin_px, layout.multiple_px
    need = hi - lo + 2 * m
    side = int(np.clip(-(-need // q) * q, layout.min_side_px, layout.max_side_px))
    side = min(side, max(limit // q * q, min(limit, layout.min_side_px)))
    if need <= side:
        c = (lo + hi) / 2
        a = int(np.clip(round(c - side / 2), 0, max(limit - side, 0)))
        return [(a, min(a + side, limit))]
    step = side - 2 * m
    n = int(np.ceil((hi - lo) / step))
    starts = np.linspace(lo - m, hi + m - side, n) if n > 1 else np.array([lo - m])
    out = []
    for s in starts:
        a = int(np.clip(round(s), 0, max(limit - side, 0)))
        out.append((a, min(a + side, limit)))
    return out


def layout_crops(boxes: NDArray, image_size_wh: tuple[int, int],
                 layout: CropLayout = CropLayout()) -> NDArray[np.int64]:
    """Crops ``x0, y0, x1, y1`` that hold every proposal box with its margin.

    A box already inside another crop (margin included) gets no crop of its
    own; boxes larger than ``max_side_px`` are tiled with crops that overlap
    by twice the margin.

    Examples
    --------
    >>> layout_crops(np.array([[100, 100, 140, 120], [110, 105, 130, 115]]), (640, 480)).tolist()
    [[72, 62, 168, 158]]
    """
    W, H = image_size_wh
    m = layout.margin_px
    crops: list[tuple[int, int, int, int]] = []
    for x0, y0, x1, y1 in np.asarray(boxes, np.int64).reshape(-1, 4):
        if any(cx0 <= max(x0 - m, 0) and cy0 <= max(y0 - m, 0) and min(x1 + m, W) <= cx1 and min(y1 + m, H) <= cy1
               for cx0, cy0, cx1, cy1 in crops):
            continue
        for a, b in _span(int(y0), int(y1), H, layout):
            for c, d in _span(int(x0), int(x1), W, layout):
                crops.append((c, a, d, b))
    return np.array(crops, np.int64).reshape(-1, 4)


def pad_crop(grey: NDArray[np.uint8], crop: NDArray, side_multiple: int = 32) -> NDArray[np.uint8]:
    """The crop of ``grey``, padded by edge replication to sides that are multiples of `side_multiple`."""
    x0, y0, x1, y1 = (int(v) for v in crop)
    patch = grey[y0:y1, x0:x1]
    h, w = patch.shape
    ph, pw = -(-h // side_multiple) * side_multiple - h, -(-w // side_multiple) * side_multiple - w
    if ph or pw:
        patch = cv2.copyMakeBorder(patch, 0, ph, 0, pw, cv2.BORDER_REPLICATE)
    return np.ascontiguousarray(patch)


def merge_crops(crops: NDArray, image_size_wh: tuple[int, int], *, gap_px: int = 32, multiple_px: int = 32,
                max_side_px: int = 960) -> NDArray[np.int64]:
    """Overlapping or nearby crops joined into one where that makes the network's input smaller.

    In a mosaic each crop costs its area plus a gap around it, and crops that
    overlap are computed twice. Two crops are replaced by their bounding
    rectangle (sides rounded up to `multiple_px`, kept inside the image, no
    side above `max_side_px`) when that costs less than the two apart, the
    cost of a crop being ``(w + gap) * (h + gap)``; the most saving pair
    first, until no pair saves. Crops must lie inside the image (as
    `layout_crops` makes them); then a joined rectangle holds both. A
    bigger crop shows the network the same pixels with more context, so no
    region is dropped: the union of the crops only grows.

    Examples
    --------
    >>> merge_crops(np.array([[0, 0, 96, 96], [64, 0, 160, 96], [400, 400, 496, 496]]), (640, 640)).tolist()
    [[0, 0, 160, 96], [400, 400, 496, 496]]
    """
    W, H = image_size_wh
    c = np.asarray(crops, np.int64).reshape(-1, 4).copy()
    if len(c) < 2:
        return c
    q, g = int(multiple_px), int(gap_px)

    def rounded(x0, x1, limit):
        side = np.minimum(-(-(x1 - x0) // q) * q, limit)
        a = np.clip(x0, 0, np.maximum(limit - side, 0))
        return a, a + side

    def joined(i, j):
        """Rounded bounding rectangles of crop(s) `i` with crops `j` and the cost saved."""
        x0, x1 = rounded(np.minimum(c[i, 0], c[j, 0]), np.maximum(c[i, 2], c[j, 2]), W)
        y0, y1 = rounded(np.minimum(c[i, 1], c[j, 1]), np.maximum(c[i, 3], c[j, 3]), H)
        saving = cost[i] + cost[j] - (x1 - x0 + g) * (y1 - y0 + g)
        ok = ((x1 - x0) <= max_side_px) & ((y1 - y0) <= max_side_px)
        return np.stack([x0, y0, x1, y1], axis=-1), np.where(ok, saving, -1)

    n = len(c)
    alive = np.ones(n, bool)
    cost = (c[:, 2] - c[:, 0] + g) * (c[:, 3] - c[:, 1] + g)
    idx = np.arange(n)
    _, saving = joined(idx[:, None], idx[None, :])
    np.fill_diagonal(saving, -1)
    best = np.argmax(saving, axis=1)             # per row: the best partner and its saving
    best_val = saving[idx, best]
    while True:      # one merge per pass; only the merged crop's row and column change
        i = int(np.argmax(best_val))
        j = int(best[i])
        if best_val[i] <= 0:                     # a merge that saves nothing only adds context
            break
        c[i] = joined(np.array([i]), np.array([j]))[0][0]
        cost[i] = (c[i, 2] - c[i, 0] + g) * (c[i, 3] - c[i, 1] + g)
        alive[j] = False
        saving[j, :] = saving[:, j] = -1
        _, row = joined(np.full(n, i), idx)
        row[~alive] = -1
        row[i] = -1
        saving[i, :] = saving[:, i] = row
        best_val[j] = -1
        stale = np.flatnonzero(alive & ((best == i) | (best == j)))
        stale = np.union1d(stale, [i])
        best[stale] = np.argmax(saving[stale], axis=1)
        best_val[stale] = saving[stale, best[stale]]
        better = alive & (row > best_val)
        best[better], best_val[better] = i, row[better]
    return c[alive]
