"""Stereo matching of target points along rectified rows.

:func:`match_points` finds, for points of the rectified left image, their
disparity ``d = x_left_rect - x_right_rect`` by comparing a window of the
left image (optionally mask-shaped) with the right image along the same row,
over ``d`` in the caller's range only. It refines ``d`` to subpixel precision,
returns confidence measures, a 1-sigma disparity error and, optionally, the
best row offset (a calibration health check). :func:`match_centroids` pairs
instance centroids under the same constraints (coarse estimate / fallback).

Method and formulas: ``docs/matching.md``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal, Sequence

import cv2
import numba as nb
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import linear_sum_assignment

from .subpixel import _GRID, _LOO, _PINV, HALF_PIXEL_KERNEL, _best_poly_row, _parabola_row

log = logging.getLogger(__name__)

__all__ = ["CentroidMatches", "MatchConfig", "MatchResult", "REASONS", "match_centroids",
           "match_points", "window_mask"]

_METHODS = {"zncc": 0, "ncc": 1, "ssd": 2}
_SUBPIXEL = ("best_poly", "parabola", "none")
_MARGIN_PX = 3          # extra disparities searched beyond each end of the range
_KERNEL = HALF_PIXEL_KERNEL   # half-pixel interpolation (8 taps: columns c-3 .. c+4)

#: Reason codes, in the order they are checked (the first that applies wins).
REASONS = ("out_of_image", "near_border", "low_texture", "outside_depth_range",
           "flat_peak", "low_score", "ambiguous", "lr_inconsistent")


@dataclass(frozen=True)
class MatchConfig:
    """Options of :func:`match_points`.

    Attributes
    ----------
    method : {"zncc", "ncc", "ssd"}
        Window comparison. ``"zncc"`` (zero-mean NCC, invariant to a linear
        brightness change between the cameras), ``"ncc"`` (plain NCC) or
        ``"ssd"`` scored as ``1 - SSD / (2 * sum((T - mean T)**2))`` so that
        higher is better, 1 is a perfect match and uncorrelated windows of
        equal variance score about 0.
    subpixel : {"best_poly", "parabola", "none"}
        ``"best_poly"``: scores every half pixel (right strip interpolated),
        degree 2/3/4 chosen by leave-one-out error; ``"parabola"``: 3 integer
        samples; ``"none"``: integer disparity.
    row_search_px : int
        Also search rows ``y - row_search_px .. y + row_search_px`` of the
        right image (calibration health); 0 searches the same row only.
    min_score : float
        Peak score below which a match is ``low_score``.
    min_ratio : float
        Minimum ``second_ratio`` = (1 - second peak) / (1 - best peak).
    min_texture : float
        Minimum template variance (grey levels squared).
    lr_check : bool
        Match back from right to left; disagreement > 1 px is ``lr_inconsistent``.
    noise_sigma : float or None
        Image noise (grey levels, 1 sigma) for ``sigma_px``; ``None`` estimates
        it from the peak score (see ``docs/matching.md``).
    """

    method: Literal["zncc", "ncc", "ssd"] = "zncc"
    subpixel: Literal["best_poly", "parabola", "none"] = "best_poly"
    row_search_px: int = 0
    min_score: float = 0.7
    min_ratio: float = 1.15
    min_texture: float = 4.0
    lr_check: bool = True
    noise_sigma: float | None = None

    def __post_init__(self) -> None:
        if self.method not in _METHODS:
            raise ValueError(f"method must be one of {sorted(_METHODS)}, got {self.method!r}")
        if self.subpixel not in _SUBPIXEL:
            raise ValueError(f"subpixel must be one of {sorted(_SUBPIXEL)}, got {self.subpixel!r}")
        if int(self.row_search_px) != self.row_search_px or not 0 <= self.row_search_px <= 16:
            raise ValueError(f"row_search_px must be an integer in 0..16, "
                             f"got {self.row_search_px!r}")
        if self.noise_sigma is not None and not self.noise_sigma > 0:
            raise ValueError(f"noise_sigma must be > 0 or None, got {self.noise_sigma!r}")


@dataclass(frozen=True)
class MatchResult:
    """Per-point output of :func:`match_points` (all arrays have length N).

    Attributes
    ----------
    disparity_px : (N,) float
        Subpixel ``x_left_rect - x_right_rect`` at the window centre; NaN where
        no score curve could be computed.
    score : (N,) float
        Peak score (ZNCC/NCC in [-1, 1]; SSD score <= 1).
    second_ratio : (N,) float
        (1 - second peak) / (1 - best peak), >= 1 when distinct; the second peak
        is the best local maximum at least half a window width away; inf if none.
    sharpness : (N,) float
        ``-d2 score / dd2`` at the peak, per px squared.
    texture : (N,) float
        Template variance (masked pixels only), grey levels squared.
    lr_consistent : (N,) bool
        Right-to-left match agrees within 1 px (True when the check is off).
    sigma_px : (N,) float
        1-sigma disparity error predicted from curvature and noise.
    row_offset_px : (N,) float
        Best right-row offset (subpixel); NaN when ``row_search_px == 0``.
    right_xy : (N, 2) float
        Matched point in the rectified right image: ``(x - d, y + row offset)``.
    valid : (N,) bool
        ``reason == ""``.
    reason : (N,) str
        First failed check of :data:`REASONS`, ``""`` when valid.
    """

    disparity_px: NDArray[np.float64]
    score: NDArray[np.float64]
    second_ratio: NDArray[np.float64]
    sharpness: NDArray[np.float64]
    texture: NDArray[np.float64]
    lr_consistent: NDArray[np.bool_]
    sigma_px: NDArray[np.float64]
    row_offset_px: NDArray[np.float64]
    right_xy: NDArray[np.float64]
    valid: NDArray[np.bool_]
    reason: NDArray[np.str_]


@nb.njit(cache=True, fastmath=True)
def _ccorr(S, K, o, n):  # pragma: no cover - numba
    """``out[k] = sum(K * S[o:o+h, k:k+w])`` for k < n.

    4 taps per pass over k (vectorises); per row only the columns between the
    first and last non-zero tap (a mask's extent). Keep the plain ``while``
    loops: a ``continue`` or a stepped ``range`` here stops LLVM vectorising
    the inner loop (6x slower, measured).
    """
    h, w = K.shape
    out = np.zeros(n, np.float32)
    if n < 8:                               # a few positions: dot products over the window
        for k in range(n):
            acc = np.float32(0.0)
            for r in range(h):
                for c in range(w):
                    acc += K[r, c] * S[o + r, k + c]
            out[k] = acc
        return out
    for r in range(h):
        c_lo = 0
        while c_lo < w and K[r, c_lo] == 0:
            c_lo += 1
        if c_lo == w:
            continue
        c_hi = w
        while K[r, c_hi - 1] == 0:
            c_hi -= 1
        row = S[o + r]
        c = c_lo
        while c + 4 <= c_hi:
            t0, t1, t2, t3 = K[r, c], K[r, c + 1], K[r, c + 2], K[r, c + 3]
            for k in range(n):
                j = k + c
                out[k] += t0 * row[j] + t1 * row[j + 1] + t2 * row[j + 2] + t3 * row[j + 3]
            c += 4
        while c < c_hi:
            t = K[r, c]
            for k in range(n):
                out[k] += t * row[k + c]
            c += 1
    return out


@nb.njit(cache=True)
def _centre(strip):  # pragma: no cover - numba
    """``(strip - c)`` as float32 and ``c``, the strip mean (keeps float32 sums exact enough)."""
    rows, cols = strip.shape
    c = 0.0
    for r in range(rows):
        for k in range(cols):
            c += strip[r, k]
    c /= rows * cols
    S = np.empty((rows, cols), np.float32)
    for r in range(rows):
        for k in range(cols):
            S[r, k] = strip[r, k] - c
    return S, c


@nb.njit(cache=True, fastmath=True)
def _scores(strip, T, M, masked, method, n_off):  # pragma: no cover - numba
    """Scores of template T (h, w) over strip (h + n_off - 1, n + w - 1), (n_off, n)."""
    S, c = _centre(strip)
    return _scores_centred(S, c, T, M, masked, method, n_off)


@nb.njit(cache=True, fastmath=True)
def _scores_centred(S, c, T, M, masked, method, n_off):  # pragma: no cover - numba
    """:func:`_scores` on a centred float32 strip ``S = strip - c``."""
    h, w = T.shape
    n = S.shape[1] - w + 1
    rows = S.shape[0]
    nm = 0.0
    st = 0.0
    for r in range(h):
        for k in range(w):
            nm += M[r, k]
            st += M[r, k] * T[r, k]
    mu = st / nm
    T0 = np.empty((h, w), np.float32)
    tt0 = 0.0
    for r in range(h):
        for k in range(w):
            T0[r, k] = M[r, k] * (T[r, k] - mu)
            tt0 += T0[r, k] * T0[r, k]
    out = np.empty((n_off, n))
    B = np.zeros(n)
    Q = np.zeros(n)
    if masked:                      # row prefix sums: masked window sums run by run
        Pb = np.zeros((rows, S.shape[1] + 1))
        Pq = np.zeros((rows, S.shape[1] + 1))
        for r in range(rows):
            for k in range(S.shape[1]):
                v = np.float64(S[r, k])
                Pb[r, k + 1] = Pb[r, k] + v
                Pq[r, k + 1] = Pq[r, k] + v * v
    for o in range(n_off):
        A = _ccorr(S, T0, o, n)
        if masked:
            B[:] = 0.0
            Q[:] = 0.0
            for r in range(h):
                c0 = 0
                while c0 < w:
                    if M[r, c0] == 0.0:
                        c0 += 1
                        continue
                    c1 = c0
                    while c1 < w and M[r, c1] != 0.0:
                        c1 += 1
                    for k in range(n):          # run [c0, c1) of the mask's row r
                        B[k] += Pb[o + r, k + c1] - Pb[o + r, k + c0]
                        Q[k] += Pq[o + r, k + c1] - Pq[o + r, k + c0]
                    c0 = c1
        if not masked:
            colb = np.zeros(S.shape[1])
            colq = np.zeros(S.shape[1])
            for r in range(h):
                for k in range(S.shape[1]):
                    s = S[o + r, k]
                    colb[k] += s
                    colq[k] += s * s
            b = 0.0
            q = 0.0
            for k in range(w):
                b += colb[k]
                q += colq[k]
            for k in range(n):
                B[k] = b
                Q[k] = q
                if k + w < S.shape[1]:
                    b += colb[k + w] - colb[k]
                    q += colq[k + w] - colq[k]
        for k in range(n):
            a = np.float64(A[k])
            bb = np.float64(B[k])
            qq = np.float64(Q[k])
            if method == 0:
                vs = qq - bb * bb / nm
                den = tt0 * vs
                out[o, k] = a / np.sqrt(den) if den > 1e-12 * nm * nm and vs > 1e-6 * nm else 0.0
            else:
                mts = a + mu * bb + mu * c * nm
                mt2 = tt0 + nm * mu * mu
                ms2 = qq + 2.0 * c * bb + c * c * nm
                if method == 1:
                    den = mt2 * ms2
                    out[o, k] = mts / np.sqrt(den) if den > 0 else 0.0
                else:
                    out[o, k] = 1.0 - (mt2 - 2.0 * mts + ms2) / (2.0 * max(tt0, 1e-12))
    return out


@nb.njit(cache=True)
def _half_resample(strip, kern):  # pragma: no cover - numba
    """Numba twin of :func:`pestloc.subpixel.half_pixel_resample`."""
    nt = kern.size
    n = strip.shape[1] - nt + 1
    out = np.zeros((strip.shape[0], n), np.float32)
    row = np.empty(strip.shape[1], np.float32)
    for r in range(strip.shape[0]):
        for j in range(strip.shape[1]):
            row[j] = strip[r, j]
        for t in range(nt):                 # tap-outer: the inner loop vectorises
            kt = kern[t]
            for j in range(n):
                out[r, j] += kt * row[j + t]
    return out


@nb.njit(cache=True)
def _match_one(L, R, xi, yi, hw, hh, M, masked, method, dlo, dhi, olo, ohi, mode, lr,
               kern, samples):  # pragma: no cover - numba
    """Search one point; fills ``samples`` (9,) = scores at d0-2 .. d0+2 every 0.5 px.

    ``mode``: 0 none, 1 parabola, 2 best_poly. Returns d0, best row offset, best
    score, second peak, subpixel row fraction, LR agreement, template variance,
    edge flag (0 inside, 1 at dlo, 2 at dhi), subpixel offset from d0 (px),
    refined peak score and curvature (per px^2, NaN without 3 samples).
    """
    half = mode == 2
    W = L.shape[1]
    T = np.empty((2 * hh + 1, 2 * hw + 1), np.float32)
    s1 = 0.0
    s2 = 0.0
    nm = 0.0
    for r in range(2 * hh + 1):
        for c in range(2 * hw + 1):
            v = np.float32(L[yi - hh + r, xi - hw + c])
            T[r, c] = v
            if M[r, c] != 0.0:
                s1 += v
                s2 += v * v
                nm += 1.0
    tex = max(s2 / nm - (s1 / nm) ** 2, 0.0)
    strip = R[yi - hh + olo:yi + hh + ohi + 1, xi - dhi - hw:xi - dlo + hw + 1]
    sc = _scores(strip, T, M, masked, method, ohi - olo + 1)    # k: d = dhi - k
    n = sc.shape[1]
    oi = 0
    kb = 0
    for o in range(sc.shape[0]):
        for k in range(n):
            if sc[o, k] > sc[oi, kb]:
                oi = o
                kb = k
    best = sc[oi, kb]
    d0 = dhi - kb
    j = n - 1 - kb                                  # ascending-d index
    second = -np.inf
    for k in range(n):
        if abs(k - kb) < hw:
            continue
        v = sc[oi, k]
        if (k == 0 or v >= sc[oi, k - 1]) and (k == n - 1 or v >= sc[oi, k + 1]):
            second = max(second, v)
    row_frac = 0.0
    if 0 < oi < sc.shape[0] - 1:
        a = 0.0
        b = 0.0
        cc = 0.0
        for k in range(n):
            a = max(a, sc[oi - 1, k]) if k > 0 else sc[oi - 1, k]
            cc = max(cc, sc[oi + 1, k]) if k > 0 else sc[oi + 1, k]
        b = best
        curv = a - 2 * b + cc
        if curv < 0:
            row_frac = min(max(0.5 * (a - cc) / curv, -0.5), 0.5)
    for q in range(-2, 3):
        if 0 <= kb - q < n:
            samples[2 * (q + 2)] = sc[oi, kb - q]
    o_best = olo + oi
    yr = yi + o_best
    xr0 = xi - d0
    edge = 1 if j == 0 else (2 if j == n - 1 else 0)
    pad = (kern.size - 2) // 2
    if half and 2 <= j <= n - 3:
        a0 = xr0 - 2 - hw - pad
        b0 = xr0 + 2 + hw + pad + 1
        if a0 >= 0 and b0 <= W:
            hs = _half_resample(R[yr - hh:yr + hh + 1, a0:b0], kern)
            hsc = _scores(hs, T, M, masked, method, 1)          # d = d0+1.5 .. d0-1.5
            for q in range(4):
                samples[7 - 2 * q] = hsc[0, q]
    lr_ok = True
    if lr and edge == 0:
        Tr = np.empty((2 * hh + 1, 2 * hw + 1), np.float32)
        for r in range(2 * hh + 1):
            for c in range(2 * hw + 1):
                Tr[r, c] = R[yr - hh + r, xr0 - hw + c]
        llo = max(dlo, hw - xr0)
        lhi = min(dhi, W - 1 - hw - xr0)
        if lhi - llo >= 2:
            lc = _scores(L[yi - hh:yi + hh + 1, xr0 + llo - hw:xr0 + lhi + hw + 1], Tr, M,
                         masked, method, 1)
            kl = 0
            for k in range(lc.shape[1]):
                if lc[0, k] > lc[0, kl]:
                    kl = k
            lr_ok = abs(llo + kl - d0) <= 1
    sub, peak, sharp = _subpixel(samples, mode, best)
    return d0, o_best, best, second, row_frac, lr_ok, tex, edge, sub, peak, sharp


@nb.njit(cache=True)
def _subpixel(samples, mode, best):  # pragma: no cover - numba
    """Offset from d0 (px), peak score and curvature (per px^2) from the 9 samples."""
    ok3 = np.isfinite(samples[2]) and np.isfinite(samples[6])
    off_p, pk_p, curv_p = 0.0, best, np.nan
    if ok3:
        off_p, pk_p, curv_p = _parabola_row(samples[2], samples[4], samples[6])
    if mode == 2 and np.all(np.isfinite(samples)):
        c = 3
        for q in (4, 5):
            if samples[q] > samples[c]:
                c = q
        u, pk, curv, _ = _best_poly_row(samples[c - 3:c + 4], _PINV, _LOO, _GRID)
        return 0.5 * (c - 4) + 0.5 * u, min(pk, 1.0), curv / 0.25   # per sample^2 -> px^2
    if mode >= 1 and ok3:
        return off_p, pk_p, curv_p
    return 0.0, best, curv_p


def _as_grey(image, name: str) -> NDArray:
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img[..., :3].astype(np.float32) if img.dtype != np.uint8 else
                           np.ascontiguousarray(img[..., :3]), cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ValueError(f"`{name}` must be a 2D grey or (H, W, 3) image, got shape {img.shape}")
    if img.dtype not in (np.uint8, np.float32):
        img = img.astype(np.float32)
    return img


def _window(window_px) -> tuple[int, int]:
    wh = (window_px, window_px) if np.isscalar(window_px) else tuple(window_px)
    if len(wh) != 2 or any(int(v) != v or v < 3 or v % 2 == 0 for v in wh):
        raise ValueError(f"`window_px` must be an odd int >= 3 or (w, h) of them, "
                         f"got {window_px!r}")
    return int(wh[0]), int(wh[1])


def _ranges(disparity_range_px, n: int) -> NDArray[np.float64]:
    r = np.asarray(disparity_range_px, dtype=float)
    if r.shape == (2,):
        r = np.tile(r, (n, 1))
    if r.shape != (n, 2) or not np.all(np.isfinite(r)):
        raise ValueError(f"`disparity_range_px` must be finite (2,) or ({n}, 2), got shape "
                         f"{np.shape(disparity_range_px)}")
    if np.any(r[:, 0] >= r[:, 1]):
        raise ValueError(f"`disparity_range_px` needs dmin < dmax, got {r[r[:, 0] >= r[:, 1]][0]}")
    return r


def _masks(template_masks, n: int, wh: tuple[int, int]) -> list:
    if template_masks is None:
        return [None] * n
    if len(template_masks) != n:
        raise ValueError(f"`template_masks` must have one entry per point ({n}), "
                         f"got {len(template_masks)}")
    out = []
    for i, m in enumerate(template_masks):
        if m is not None:
            m = np.asarray(m)
            if m.shape != (wh[1], wh[0]):
                raise ValueError(f"`template_masks[{i}]` must have shape (h, w) = "
                                 f"{(wh[1], wh[0])}, got {m.shape}")
            m = m.astype(bool)
        out.append(m)
    return out


def match_points(left_rect, right_rect, points_xy, *, disparity_range_px, window_px,
                 template_masks: Sequence[NDArray | None] | None = None,
                 config: MatchConfig = MatchConfig()) -> MatchResult:
    """Match points of the rectified left image along their rows of the right image.

    Parameters
    ----------
    left_rect, right_rect : (H, W) or (H, W, 3) ndarray of uint8 or float
        Rectified pair (BGR is converted to grey; pass grey for speed).
    points_xy : (N, 2) array_like of float
        ``(x, y)`` in the rectified left image; integer = pixel centre. The
        window is centred on the nearest pixel, and the disparity is that of
        the window centre.
    disparity_range_px : (2,) or (N, 2) array_like of float
        ``(dmin, dmax)`` searched, ``dmin < dmax``; from
        ``StereoRig.disparity_range_px(depth_range_mm)`` or a coarse estimate
        (:func:`match_centroids`) per point.
    window_px : int or (w, h)
        Odd window size in pixels (columns, rows).
    template_masks : sequence of (h, w) bool ndarray or None, optional
        Per point, the pixels of the window that count (the larva's own
        region); ``None`` entries use the full window.
    config : MatchConfig

    Returns
    -------
    MatchResult
        Points that cannot be matched are data: ``valid`` False with a reason.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> right = cv2.GaussianBlur(rng.uniform(0, 255, (60, 200)), (0, 0), 1.5)
    >>> left = np.roll(right, 37, axis=1)                  # d = 37 everywhere
    >>> res = match_points(left, right, [[120.0, 30.0]], disparity_range_px=(20, 60),
    ...                    window_px=(21, 11))
    >>> float(np.round(res.disparity_px[0], 1)), bool(res.valid[0]), str(res.reason[0])
    (37.0, True, '')
    """
    cfg = config
    L = _as_grey(left_rect, "left_rect")
    R = _as_grey(right_rect, "right_rect")
    if L.shape != R.shape:
        raise ValueError(f"`left_rect` and `right_rect` must have the same shape, "
                         f"got {L.shape} and {R.shape}")
    pts = np.asarray(points_xy, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"`points_xy` must have shape (N, 2), got {pts.shape}")
    n = len(pts)
    w, h = _window(window_px)
    ranges = _ranges(disparity_range_px, n)
    masks = _masks(template_masks, n, (w, h))
    method = _METHODS[cfg.method]
    H, W = L.shape
    hw, hh, rs = w // 2, h // 2, int(cfg.row_search_px)

    score = np.full(n, np.nan)
    ratio = np.full(n, np.nan)
    texture = np.full(n, np.nan)
    lr_ok = np.ones(n, bool)
    row_off = np.full(n, np.nan)
    npix = np.ones(n)
    reason = np.array([""] * n, dtype=object)
    samples = np.full((n, 9), np.nan)   # scores at d0-2 .. d0+2, every half pixel
    ones = np.ones((h, w), np.float32)

    mode = _SUBPIXEL.index(cfg.subpixel)          # "best_poly", "parabola", "none" -> 2, 1, 0
    mode = 2 - mode
    disp = np.full(n, np.nan)
    sharp = np.full(n, np.nan)
    lr_flag = bool(cfg.lr_check)
    for i, (x, y) in enumerate(pts.tolist()):
        if not (math.isfinite(x) and math.isfinite(y) and -0.5 <= x < W - 0.5 and -0.5 <= y < H - 0.5):
            reason[i] = "out_of_image"
            continue
        xi, yi = int(round(x)), int(round(y))
        if xi - hw < 0 or xi + hw >= W or yi - hh < 0 or yi + hh >= H:
            reason[i] = "near_border"
            continue
        masked = masks[i] is not None
        if masked:
            M = masks[i].astype(np.float32)
            npix[i] = float(np.count_nonzero(masks[i]))
        else:
            M = ones
            npix[i] = float(w * h)
        if npix[i] < 3:
            reason[i] = "low_texture"
            texture[i] = 0.0
            continue
        dmin, dmax = ranges[i].tolist()
        lo_r, hi_r = math.floor(dmin) - _MARGIN_PX, math.ceil(dmax) + _MARGIN_PX
        dlo, dhi = max(lo_r, xi - (W - 1 - hw)), min(hi_r, xi - hw)
        if dhi - dlo < 2:
            reason[i] = "near_border"
            continue
        olo, ohi = max(-rs, hh - yi), min(rs, H - 1 - hh - yi)
        d0, o_best, best, s2, row_frac, lr, tex, edge, sub, peak, curv = _match_one(
            L, R, xi, yi, hw, hh, M, masked, method, dlo, dhi, olo, ohi, mode, lr_flag,
            _KERNEL, samples[i])
        disp[i] = d0 + sub
        score[i] = peak
        sharp[i] = curv
        texture[i] = tex
        lr_ok[i] = lr
        ratio[i] = (1.0 - s2) / max(1.0 - best, 1e-9)       # integer peak vs integer peak
        if rs:
            row_off[i] = o_best + row_frac
        if tex < cfg.min_texture:
            reason[i] = "low_texture"
        elif edge == 1:
            reason[i] = "outside_depth_range" if dlo == lo_r else "near_border"
        elif edge == 2:
            reason[i] = "outside_depth_range" if dhi == hi_r else "near_border"

    valid_curve = np.isfinite(disp)
    with np.errstate(divide="ignore", invalid="ignore"):
        if cfg.noise_sigma is None:
            var_d = 2.0 * np.clip(1.0 - score, 1e-6, None) / (npix * sharp)
        else:
            var_d = 2.0 * cfg.noise_sigma**2 / (npix * texture * sharp)
        if cfg.subpixel == "none":
            var_d = var_d + 1.0 / 12.0                     # integer rounding
        sigma = np.where((sharp > 0) & valid_curve, np.sqrt(var_d), np.inf)
    rows = pts[:, 1] + np.where(np.isnan(row_off), 0.0, row_off)
    right_xy = np.column_stack([pts[:, 0] - disp, rows])
    for i in range(n):
        if reason[i]:
            continue
        dmin, dmax = ranges[i]
        if texture[i] < cfg.min_texture:
            reason[i] = "low_texture"
        elif not (dmin - 0.5 <= disp[i] <= dmax + 0.5):
            reason[i] = "outside_depth_range"
        elif not sharp[i] > 0:
            reason[i] = "flat_peak"
        elif score[i] < cfg.min_score:
            reason[i] = "low_score"
        elif ratio[i] < cfg.min_ratio:
            reason[i] = "ambiguous"
        elif not lr_ok[i]:
            reason[i] = "lr_inconsistent"
    reason = reason.astype(str)
    return MatchResult(disparity_px=disp, score=score, second_ratio=ratio, sharpness=sharp,
                       texture=texture, lr_consistent=lr_ok, sigma_px=sigma,
                       row_offset_px=row_off, right_xy=right_xy, valid=reason == "",
                       reason=reason)


def window_mask(mask, point_xy, window_px) -> NDArray[np.bool_]:
    """Crop a full-image mask to the window :func:`match_points` uses at a point.

    Parameters
    ----------
    mask : (H, W) array_like of bool
        The target's instance mask in the rectified left image.
    point_xy : (2,) array_like of float
        ``(x, y)`` of the point (the window is centred on its nearest pixel).
    window_px : int or (w, h)
        Odd window size, as given to :func:`match_points`.

    Returns
    -------
    (h, w) ndarray of bool
        Pixels outside the image are False.

    Examples
    --------
    >>> m = np.zeros((6, 8), bool); m[2, 5] = True
    >>> window_mask(m, (4.6, 2.2), (3, 3)).astype(int)
    array([[0, 0, 0],
           [0, 1, 0],
           [0, 0, 0]])
    """
    m = np.asarray(mask).astype(bool)
    if m.ndim != 2:
        raise ValueError(f"`mask` must be a 2D image mask, got shape {m.shape}")
    w, h = _window(window_px)
    xi, yi = (int(np.rint(float(v))) for v in point_xy)
    out = np.zeros((h, w), bool)
    y0, x0 = yi - h // 2, xi - w // 2
    ys = slice(max(y0, 0), min(y0 + h, m.shape[0]))
    xs = slice(max(x0, 0), min(x0 + w, m.shape[1]))
    if ys.start < ys.stop and xs.start < xs.stop:
        out[ys.start - y0:ys.stop - y0, xs.start - x0:xs.stop - x0] = m[ys, xs]
    return out


@dataclass(frozen=True)
class CentroidMatches:
    """Output of :func:`match_centroids` (arrays indexed like the left centroids).

    Attributes
    ----------
    right_index : (N,) int
        Index of the paired right centroid, -1 if none.
    disparity_px : (N,) float
        ``x_left - x_right`` of the pair, NaN if none.
    row_diff_px : (N,) float
        ``y_right - y_left`` of the pair, NaN if none.
    """

    right_index: NDArray[np.intp]
    disparity_px: NDArray[np.float64]
    row_diff_px: NDArray[np.float64]


def match_centroids(left_centroids_xy, right_centroids_xy, disparity_range_px, *,
                    row_tolerance_px: float = 3.0) -> CentroidMatches:
    """Pair instance centroids one to one under the row and disparity constraints.

    Parameters
    ----------
    left_centroids_xy, right_centroids_xy : (N, 2), (M, 2) array_like of float
        ``(x, y)`` centroids in the rectified left / right images.
    disparity_range_px : (2,) array_like of float
        ``(dmin, dmax)``: a pair needs ``dmin <= x_left - x_right <= dmax``.
    row_tolerance_px : float
        A pair needs ``|y_left - y_right| <= row_tolerance_px``.

    Returns
    -------
    CentroidMatches
        The assignment minimising the total row difference (Hungarian), ties
        broken towards disparities near the middle of the range.

    Examples
    --------
    >>> m = match_centroids([[300, 50], [500, 80]], [[260, 80.5], [100, 50.2]], (150, 250))
    >>> m.right_index.tolist(), m.disparity_px.tolist()
    ([1, 0], [200.0, 240.0])
    """
    lc = np.asarray(left_centroids_xy, dtype=float).reshape(-1, 2)
    rc = np.asarray(right_centroids_xy, dtype=float).reshape(-1, 2)
    dmin, dmax = _ranges(disparity_range_px, 1)[0]
    if not row_tolerance_px >= 0:
        raise ValueError(f"`row_tolerance_px` must be >= 0, got {row_tolerance_px!r}")
    n = len(lc)
    out = CentroidMatches(np.full(n, -1, np.intp), np.full(n, np.nan), np.full(n, np.nan))
    if n == 0 or len(rc) == 0:
        return out
    d = lc[:, None, 0] - rc[None, :, 0]
    dy = rc[None, :, 1] - lc[:, None, 1]
    ok = (d >= dmin) & (d <= dmax) & (np.abs(dy) <= row_tolerance_px)
    big = 1e6
    cost = np.where(ok, np.abs(dy) + 1e-3 * np.abs(d - 0.5 * (dmin + dmax)) / (dmax - dmin), big)
    li, ri = linear_sum_assignment(cost)
    keep = ok[li, ri]
    li, ri = li[keep], ri[keep]
    out.right_index[li] = ri
    out.disparity_px[li] = d[li, ri]
    out.row_diff_px[li] = dy[li, ri]
    return out
