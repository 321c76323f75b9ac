"""Cut a larva's own cast shadow off its mask.

Under a light off the optical axis a larva lying on a leaf casts a shadow
beside it, and past one end when the light falls along the body. In
relative darkness the shadow is nearly as dark as the body (a leaf lit by
the ambient term only), so a darkness threshold takes it in, and the
skeleton of such a mask runs beside the body's centreline and past its
middle: on generator scenes the `nir` masks carried a band of shadow on one
side of 26 % of the body's area (median) and their 3D strike points were
0.35 mm off in X and Y.

What tells the body from its shadow is the body's *rim*: a lit cylinder is
darker at both silhouette edges than along its back, and its dark rim ends
where the flat shadow plateau begins. Across the body (profiles along the
normals of the mask's path):

1. the outermost rim peak on each side (a local maximum of darkness with
   ``peak_prominence``), and its distance to the mask's edge. On the clean
   side the edge lies a blur width past the rim; on the shadow side the
   plateau lies in between. When one side's median distance exceeds the
   other's by ``min_side_excess_px``, that side carries a shadow;
2. there, the body's edge is where the darkness falls below halfway
   between the rim peak and the plateau beyond it (a half-contrast edge,
   smoothed along the body); mask pixels beyond it are dropped.

Along the body, the same rim test at each end (profiles along the path's
end direction, reaching ``end_span`` body widths inside) gives each end's
overhang; the larger one is cut back, with a round cap, when it is at least
``min_end_cut_px`` and the other end looks clean (its overhang below
``other_end_max`` of the body width): a single light casts a shadow past
one end only.

Masks the strike-point rules flag (curled, fragmented, too small) are left
as they are, and so is an end on the array's border (a larva cut by the
image). See docs/segmentation.md for what this changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba as nb
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import median_filter

from ..strike import strike_point


@dataclass(frozen=True)
class ShadowTrimConfig:
    """Tunables of `trim_cast_shadow` (chosen on generator seeds 0-39, docs/segmentation.md)."""

    peak_prominence: float = 0.04      # of a rim peak, in relative darkness
    min_side_excess_px: float = 1.5    # shadow side: rim-to-edge distance this much above the other side's
    min_end_cut_px: float = 1.75       # an end's overhang worth cutting (a clean end measures 1.1-1.6 px)
    end_span: float = 1.5              # end profiles reach this many body widths inside the tip
    max_end_cut: float = 1.0           # at most this many body widths off one end
    other_end_max: float = 0.15        # ... and only while the other end's overhang stays below this share

    def __post_init__(self) -> None:
        for name in ("peak_prominence", "min_side_excess_px", "min_end_cut_px", "end_span", "max_end_cut",
                     "other_end_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ValueError(f"`{name}` must be a number > 0, got {v!r}")


@dataclass(frozen=True)
class ShadowTrim:
    """What `trim_cast_shadow` did: the side (+1 / -1 along the path's left normal, 0 none),
    the pixels it dropped there, the end it cut (0 first, 1 last, None) and by how much, and the
    overhang it measured at each end (px, 0 where no rim was found)."""

    side: int = 0
    side_px: int = 0
    end: int | None = None
    end_cut_px: float = 0.0
    overhang_px: tuple[float, float] = (0.0, 0.0)


_LAT_STEP = 0.5                        # px between samples across the body
_END_STEP = 0.25                       # px between samples along an end


def trim_cast_shadow(mask: NDArray[np.bool_], darkness: NDArray,
                     config: ShadowTrimConfig = ShadowTrimConfig()) -> tuple[NDArray[np.bool_], ShadowTrim]:
    """The mask without the larva's cast shadow.

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        One larva's mask, in a window that holds it with a margin of a few
        pixels (touching the window's edge only where the image ends).
    darkness : (H, W) ndarray of float
        Relative darkness ``(background - image) / background`` of the same
        window (smoothed by about 1 px).
    config : ShadowTrimConfig

    Returns
    -------
    mask : (H, W) ndarray of bool
        The trimmed mask (the input itself when nothing was cut); a trimmed
        mask is one 8-connected piece (a mask in several pieces is flagged
        `fragmented` by the strike-point rules and comes back as it was).
    trim : ShadowTrim

    Examples
    --------
    A lit cylinder's profile (dark rims, lighter back) with a flat shadow
    plateau on its lower side:

    >>> y = np.arange(40.0)[:, None] * np.ones((1, 120))
    >>> body = np.clip(1 - np.abs(y - 16) / 7, 0, 1)           # 14 px wide, centred on row 16
    >>> d = np.where(body > 0, 0.85 - 0.3 * body, 0.0)        # rim 0.85, back 0.55
    >>> d = np.where((y > 22) & (y < 31), 0.65, d)             # shadow band rows 23-30
    >>> d[:, :10] = 0; d[:, 110:] = 0
    >>> m = d > 0.3
    >>> out, info = trim_cast_shadow(m, cv2.GaussianBlur(d.astype(np.float32), (0, 0), 1.0))
    >>> rows = np.flatnonzero(out[:, 60])
    >>> int(m[:, 60].sum()), (int(rows[0]), int(rows[-1])), info.side != 0   # the body is rows 10-22
    (21, (10, 22), True)
    """
    mask = np.asarray(mask, dtype=bool)
    d = np.asarray(darkness, dtype=np.float32)
    if mask.ndim != 2 or d.shape != mask.shape:
        raise ValueError(f"`mask` and `darkness` must be 2-D of one shape, got {mask.shape}, {d.shape}")
    if not mask.any():
        return mask, ShadowTrim()
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    y0, x0 = max(int(rows[0]) - 2, 0), max(int(cols[0]) - 2, 0)
    win = (slice(y0, int(rows[-1]) + 3), slice(x0, int(cols[-1]) + 3))
    m = mask[win]                        # the mask's own box (+2 px): the window's margins cost time
    off = np.array([x0, y0], np.float64)
    sp = _body_path(m)
    if sp is None:
        return mask, ShadowTrim()
    out, side, side_px = _trim_side(m, d, sp, config, off)
    if side:
        sp = _body_path(out)
    if sp is None:
        trim = ShadowTrim(side, side_px)
    else:
        out, end, cut, overhang = _trim_end(out, d, sp, config, off, mask.shape)
        trim = ShadowTrim(side, side_px, end, cut, overhang)
    if out is m:
        return mask, trim
    full = np.zeros_like(mask)
    full[win] = out
    return full, trim


@dataclass(frozen=True)
class _Path:
    path_xy: NDArray[np.float64]         # in the mask's pixels
    arclength_px: NDArray[np.float64]
    body_width_px: float


def _body_path(mask: NDArray[np.bool_]) -> _Path | None:
    """The strike point's body path of a mask, or None when the mask is flagged (curled, fragmented,
    too small) or too short."""
    try:
        sp = strike_point(mask)
    except ValueError:
        return None
    if sp.flags or sp.body_length_px < 2 * sp.body_width_px:
        return None
    return _Path(sp.path_xy, sp.arclength_px, float(sp.body_width_px))


def _largest(m: NDArray[np.bool_]) -> NDArray[np.bool_]:
    n, lab, st, _ = cv2.connectedComponentsWithStats(m.view(np.uint8), connectivity=8)
    if n <= 2:
        return m
    return lab == 1 + int(np.argmax(st[1:, cv2.CC_STAT_AREA]))


def _at(path: NDArray, cum: NDArray, s: NDArray) -> NDArray:
    return np.column_stack([np.interp(s, cum, path[:, 0]), np.interp(s, cum, path[:, 1])])


def _sample(f: NDArray[np.float32], pts_xy: NDArray, border: int = cv2.BORDER_REPLICATE) -> NDArray[np.float32]:
    """Bilinear samples of `f` at ``(..., 2)`` points ``(x, y)`` (outside: replicated edge, or 0)."""
    q = (pts_xy if pts_xy.ndim == 3 else pts_xy.reshape(1, -1, 2)).astype(np.float32)   # rows, cols < 32767
    out = cv2.remap(f, q[..., 0], q[..., 1], cv2.INTER_LINEAR, borderMode=border, borderValue=0)
    return out.reshape(pts_xy.shape[:-1])


def _nearest_sample(shape, samples_xy: NDArray, rows: NDArray, cols: NDArray) -> NDArray[np.intp]:
    """Index of the nearest of `samples_xy` (about 1 px apart) for each pixel ``(rows, cols)``.

    A distance transform with labels (a discrete Voronoi diagram of the
    samples' pixels) instead of a k-d tree: a tenth of the time.
    """
    H, W = shape
    ix = np.clip(np.rint(samples_xy[:, 0]).astype(np.intp), 0, W - 1)
    iy = np.clip(np.rint(samples_xy[:, 1]).astype(np.intp), 0, H - 1)
    seeds = np.full(shape, 255, np.uint8)
    seeds[iy, ix] = 0
    _, labels = cv2.distanceTransformWithLabels(seeds, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    lut = np.zeros(int(labels.max()) + 1, np.intp)
    lut[labels[iy, ix]] = np.arange(len(samples_xy))     # samples sharing a pixel: the last one
    return lut[labels[rows, cols]]


@nb.njit(cache=True)
def _prominence(p, k, lo, hi, pad_lo, pad_hi):  # pragma: no cover - numba
    """Topographic prominence of the peak ``p[k]`` within ``p[lo..hi]`` (as `scipy.signal.peak_prominences`,
    with a -1 sample beyond each padded end)."""
    v = p[k]
    left, i = v, k - 1
    while i >= lo and p[i] <= v:
        left = min(left, p[i])
        i -= 1
    if i < lo and pad_lo:
        left = -1.0
    right, i = v, k + 1
    while i <= hi and p[i] <= v:
        right = min(right, p[i])
        i += 1
    if i > hi and pad_hi:
        right = -1.0
    return v - max(left, right)


@nb.njit(cache=True)
def _peaks(p, lo, hi, prom, pad_lo, pad_hi):  # pragma: no cover - numba
    """Indices of the local maxima of ``p[lo..hi]`` with prominence >= `prom` (a flat top counts once,
    at its middle, as in `scipy.signal.find_peaks`)."""
    out = []
    k = lo
    while k <= hi:
        left = p[k - 1] if k > lo else (-1.0 if pad_lo else np.inf)
        if p[k] > left:
            ahead = k + 1
            while ahead <= hi and p[ahead] == p[k]:
                ahead += 1
            right = p[ahead] if ahead <= hi else (-1.0 if pad_hi else np.inf)
            if right < p[k]:
                mid = (k + ahead - 1) // 2
                if _prominence(p, mid, lo, hi, pad_lo, pad_hi) >= prom:
                    out.append(mid)
                k = ahead
                continue
        k += 1
    return out


@nb.njit(cache=True)
def _half_contrast(p, peak, edge):  # pragma: no cover - numba
    """First index from `peak` toward `edge` where `p` drops below halfway from the peak to the
    plateau beyond it (the median of ``p`` past the peak); -1 when fewer than 3 samples lie between."""
    step = 1 if edge > peak else -1
    n = abs(edge - peak)
    if n < 3:
        return -1
    rest = np.empty(n)
    for j in range(n):
        rest[j] = p[peak + step * (j + 1)]
    level = 0.5 * (p[peak] + np.median(rest))
    if level >= p[peak]:                     # darker past the peak than the peak: no plateau edge
        return -1
    for j in range(n + 1):
        if p[peak + step * j] < level:
            return peak + step * j
    return -1


@nb.njit(cache=True)
def _side_profiles(prof, inside, k0, prom):  # pragma: no cover - numba
    """Per cross-section: rim-to-edge distances and half-contrast edges (sample indices) on both sides."""
    n, K = prof.shape
    e = np.full((n, 2), np.nan)
    edge = np.full((n, 2), np.nan)
    for i in range(n):
        if not inside[i, k0]:
            continue
        a = k0
        while a > 0 and inside[i, a - 1]:
            a -= 1
        b = k0
        while b < K - 1 and inside[i, b + 1]:
            b += 1
        pk = _peaks(prof[i], a, b, prom, True, True)
        if len(pk) < 2:
            continue
        pa, pb = pk[0], pk[-1]
        e[i, 0], e[i, 1] = pa - a, b - pb
        ha, hb = _half_contrast(prof[i], pa, a), _half_contrast(prof[i], pb, b)
        edge[i, 0] = a if ha < 0 else ha + 0.5
        edge[i, 1] = b if hb < 0 else hb - 0.5
    return e, edge


def _trim_side(mask, d, sp, cfg: ShadowTrimConfig, off):
    path, cum, w = sp.path_xy, sp.arclength_px, sp.body_width_px
    s = np.arange(0.6 * w, cum[-1] - 0.6 * w, 1.0)
    if len(s) < 5:
        return mask, 0, 0
    c = _at(path, cum, s)
    tg = _at(path, cum, s + 2) - _at(path, cum, s - 2)
    tg /= np.linalg.norm(tg, axis=1, keepdims=True) + 1e-9
    nrm = np.column_stack([-tg[:, 1], tg[:, 0]])
    half_span = 1.5 * w + 3
    t = np.arange(-half_span, half_span + 1e-9, _LAT_STEP)
    P = c[:, None, :] + t[None, :, None] * nrm[:, None, :]
    prof = _sample(d, P + off)
    inside = _sample(mask.astype(np.float32), P, cv2.BORDER_CONSTANT) > 0.5
    e_idx, edge_idx = _side_profiles(prof, inside, len(t) // 2, cfg.peak_prominence)
    e = e_idx * _LAT_STEP                        # rim-to-edge distance, px: (-normal side, +normal side)
    edge = t[0] + edge_idx * _LAT_STEP           # half-contrast edge position along the normal, px
    n = len(s)
    ok = np.isfinite(e[:, 0])
    if ok.sum() < 5:
        return mask, 0, 0
    med = np.median(e[ok], axis=0)
    if abs(med[1] - med[0]) < cfg.min_side_excess_px:
        return mask, 0, 0
    side = 1 if med[1] > med[0] else -1
    idx = np.arange(n)
    lim = np.interp(idx, idx[ok], edge[ok, 1 if side > 0 else 0])
    lim = side * median_filter(lim, size=max(5, int(w / 2) | 1), mode="nearest")
    rows, cols = np.nonzero(mask)
    pts = np.column_stack([cols, rows]).astype(np.float64)
    nn = _nearest_sample(mask.shape, c, rows, cols)
    lateral = side * np.einsum("ij,ij->i", pts - c[nn], nrm[nn])
    drop = lateral > lim[nn]
    if not drop.any():
        return mask, 0, 0
    out = mask.copy()
    out[rows[drop], cols[drop]] = False
    out = _largest(out)
    if not out.any():
        return mask, 0, 0
    return out, side, int(mask.sum() - out.sum())


def _trim_end(mask, d, sp, cfg: ShadowTrimConfig, off, full_shape):
    path, cum, w = sp.path_xy, sp.arclength_px, sp.body_width_px
    H, W = full_shape
    cuts, geo = [0.0, 0.0], [None, None]
    t = np.arange(-cfg.end_span * w, 0.5 * w + 1e-9, _END_STEP)
    k0 = int(np.argmin(np.abs(t)))
    for j, tip in enumerate((path[0], path[-1])):
        if not (2 <= tip[0] + off[0] <= W - 3 and 2 <= tip[1] + off[1] <= H - 3):
            continue                                    # on the image border: a cut larva, not a shadow
        inner = _at(path, cum, np.array([w if j == 0 else cum[-1] - w]))[0]
        u = tip - inner
        if np.linalg.norm(u) < 1e-6:
            continue
        u = u / np.linalg.norm(u)
        P = tip[None] + t[:, None] * u[None]
        p = _sample(d, P + off)
        m = _sample(mask.astype(np.float32), P, cv2.BORDER_CONSTANT) > 0.5
        if m[k0]:                                       # the last inside sample of the run through the tip
            b = len(t) - 1 if m[k0:].all() else k0 + int(np.argmin(m[k0:])) - 1
        elif m[:k0].any():
            b = int(np.flatnonzero(m[:k0])[-1])
        else:
            continue
        pk = _peaks(p, 0, b, cfg.peak_prominence, False, True)
        if not len(pk):
            continue
        h = _half_contrast(p, pk[-1], b)
        if h < 0:
            continue
        cuts[j] = round(float(t[b] - (t[h] - 0.5 * _END_STEP)), 2)
        geo[j] = (tip, u, float(t[b]))
    j = int(np.argmax(cuts))
    if cuts[j] < cfg.min_end_cut_px or cuts[1 - j] >= cfg.other_end_max * w or geo[j] is None:
        return mask, None, 0.0, tuple(cuts)
    tip, u, t_end = geo[j]
    t_new = max(t_end - cuts[j], -cfg.max_end_cut * w)
    r = 0.5 * w
    centre = tip + (t_new - r) * u
    rows, cols = np.nonzero(mask)
    pts = np.column_stack([cols, rows]).astype(np.float64)
    drop = ((pts - tip) @ u > t_new - r) & (np.hypot(*(pts - centre).T) > r + 0.5)
    if not drop.any():
        return mask, None, 0.0, tuple(cuts)
    rows, cols = rows[drop], cols[drop]                 # ... and near that end along the path
    dense_s = np.arange(0.0, cum[-1] + 1e-9, 1.0)
    s_near = dense_s[_nearest_sample(mask.shape, _at(path, cum, dense_s), rows, cols)]
    reach = w - t_new                                   # arc length from the tip that a cut may touch
    near = s_near < reach if j == 0 else s_near > cum[-1] - reach
    if not near.any():
        return mask, None, 0.0, tuple(cuts)
    out = mask.copy()
    out[rows[near], cols[near]] = False
    out = _largest(out)
    if not out.any():
        return mask, None, 0.0, tuple(cuts)
    return out, j, round(float(t_end - t_new), 2), tuple(cuts)
