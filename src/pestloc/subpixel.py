"""Subpixel peak location on sampled matching-score curves.

Score curves here are "higher is better" (ZNCC, NCC or a normalised SSD score)
sampled at equally spaced disparities. Three refinements:

- :func:`parabola_peak`: the classic 3-point parabola through the best sample
  and its two neighbours. Known to pixel-lock (its error depends on the true
  fractional disparity) because a correlation peak is not a parabola.
- :func:`best_poly_peak`: polynomials of degree 2, 3 and 4 fitted by least
  squares to 7 samples centred on the best one; the degree with the smallest
  leave-one-out (PRESS) error wins and its crest, constrained to within half a
  sample spacing of the centre sample, is the peak. Used by
  :mod:`pestloc.matching` on scores sampled every half pixel (the half-pixel
  samples come from the right image interpolated with :data:`HALF_PIXEL_KERNEL`).
- :func:`half_pixel_resample`: that interpolation.

See ``docs/matching.md`` for why the reference's "best of degree 2, 3, 4 on
5 samples by R^2" is ill-posed and what replaces it.
"""

from __future__ import annotations

import numba as nb
import numpy as np
from numpy.typing import NDArray

__all__ = ["HALF_PIXEL_KERNEL", "POLY_OFFSETS", "WEIGHT_SIGMA", "best_poly_peak",
           "half_pixel_resample", "parabola_peak"]


def _lanczos_half_kernel(taps: int = 8) -> NDArray[np.float32]:
    offsets = np.arange(taps) - taps / 2 + 0.5            # -3.5 .. 3.5 for 8 taps
    k = np.sinc(offsets) * np.sinc(offsets / (taps / 2))
    return (k / k.sum()).astype(np.float32)


#: 8-tap Lanczos-4 kernel giving the value at ``c + 0.5`` from columns ``c-3 .. c+4``.
#: Symmetric, so a half-pixel shift has no phase error, only a slight attenuation
#: of the highest frequencies.
HALF_PIXEL_KERNEL: NDArray[np.float32] = _lanczos_half_kernel(8)

#: Abscissae (in samples) of the 7 samples :func:`best_poly_peak` fits.
POLY_OFFSETS: NDArray[np.float64] = np.arange(-3, 4, dtype=float)

_DEGREES = (2, 3, 4)
_GRID = np.linspace(-0.5, 0.5, 201)                    # crest search, in samples
#: Gaussian weight width (samples) of the fits: the crest is a local property.
WEIGHT_SIGMA = 2.0


def _fit_matrices():
    sw = np.diag(np.exp(-POLY_OFFSETS**2 / (4 * WEIGHT_SIGMA**2)))   # sqrt of the weights
    mats = []
    for deg in _DEGREES:
        V = np.vander(POLY_OFFSETS, deg + 1, increasing=True)
        pinv = np.linalg.pinv(sw @ V) @ sw             # weighted LS: coef = pinv @ y
        hat = V @ pinv
        resid = np.eye(len(POLY_OFFSETS)) - hat        # r = resid @ y
        loo = sw @ (resid / (1.0 - np.diag(hat))[:, None])   # weighted PRESS residuals
        mats.append((pinv, loo))
    return mats


_FITS = _fit_matrices()
_GRID_V = np.vander(_GRID, 5, increasing=True)         # (G, 5)
# the same matrices packed for the numba kernels: (3, 5, 7) zero-padded, (3, 7, 7)
_PINV = np.zeros((len(_DEGREES), 5, len(POLY_OFFSETS)))
_LOO = np.zeros((len(_DEGREES), len(POLY_OFFSETS), len(POLY_OFFSETS)))
for _m, (_p, _l) in enumerate(_FITS):
    _PINV[_m, :_p.shape[0]] = _p
    _LOO[_m] = _l


@nb.njit(cache=True)
def _parabola_row(ym, y0, yp):  # pragma: no cover - numba
    """Scalar :func:`parabola_peak`: (offset, peak, curvature)."""
    curv = -(ym - 2.0 * y0 + yp)
    if not curv > 0:
        return 0.0, y0, curv
    slope = 0.5 * (yp - ym)
    off = min(max(slope / curv, -1.0), 1.0)
    return off, y0 + slope * off - 0.5 * curv * off * off, curv


@nb.njit(cache=True)
def _best_poly_row(y, pinv, loo, grid):  # pragma: no cover - numba
    """Scalar :func:`best_poly_peak` on one row of 7 samples: (offset, peak, curvature, degree)."""
    m_best = -1
    best = np.inf
    for m in range(pinv.shape[0]):
        press = 0.0
        for i in range(y.size):
            r = 0.0
            for j in range(y.size):
                r += loo[m, i, j] * y[j]
            press += r * r
        press /= y.size
        if m_best < 0 or press < best * (1 - 1e-9):
            best = press
            m_best = m
    coef = np.zeros(5)
    for k in range(5):
        for j in range(y.size):
            coef[k] += pinv[m_best, k, j] * y[j]
    g_max = 0
    v_best = -np.inf
    vals = np.empty(grid.size)
    for g in range(grid.size):
        u = grid[g]
        v = coef[0] + u * (coef[1] + u * (coef[2] + u * (coef[3] + u * coef[4])))
        vals[g] = v
        if v > v_best:
            v_best = v
            g_max = g
    u = grid[g_max]
    if 0 < g_max < grid.size - 1:
        off, _, _ = _parabola_row(vals[g_max - 1], vals[g_max], vals[g_max + 1])
        u = min(max(u + min(max(off, -1.0), 1.0) * (grid[1] - grid[0]), grid[0]), grid[-1])
    peak = coef[0] + u * (coef[1] + u * (coef[2] + u * (coef[3] + u * coef[4])))
    d2 = 2 * coef[2] + 6 * coef[3] * u + 12 * coef[4] * u * u
    return u, peak, -d2, m_best + 2


def half_pixel_resample(strip: NDArray) -> NDArray[np.float32]:
    """Interpolate a strip half a pixel to the right, column by column.

    Parameters
    ----------
    strip : (H, W) ndarray
        Image rows; ``W >= 8``.

    Returns
    -------
    out : (H, W - 7) ndarray of float32
        ``out[:, j]`` is the value at column ``j + 3.5`` of ``strip``.

    Examples
    --------
    >>> ramp = np.tile(np.arange(10.0), (2, 1))
    >>> np.round(half_pixel_resample(ramp)[0], 4)
    array([3.5, 4.5, 5.5], dtype=float32)
    """
    s = np.asarray(strip, dtype=np.float32)
    n = s.shape[1] - len(HALF_PIXEL_KERNEL) + 1
    out = np.zeros((s.shape[0], n), np.float32)
    for k, wk in enumerate(HALF_PIXEL_KERNEL):
        out += wk * s[:, k:k + n]
    return out


def parabola_peak(samples: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Vertex of the parabola through three equally spaced samples.

    Parameters
    ----------
    samples : (N, 3) ndarray of float
        Scores at offsets -1, 0, +1 (in samples); the middle one should be the
        largest.

    Returns
    -------
    offset : (N,) ndarray of float
        Vertex abscissa in samples, clipped to [-1, 1]; 0 where the samples are
        not concave.
    peak : (N,) ndarray of float
        Parabola value at the vertex (the middle sample where not concave).
    curvature : (N,) ndarray of float
        ``-f''``, per sample squared; <= 0 means no crest.

    Examples
    --------
    >>> off, peak, curv = parabola_peak(np.array([[1 - 1.2**2, 1 - 0.2**2, 1 - 0.8**2]]))
    >>> float(np.round(off[0], 6)), float(np.round(peak[0], 6)), float(curv[0])
    (0.2, 1.0, 2.0)
    """
    y = np.asarray(samples, dtype=float)
    ym, y0, yp = y[:, 0], y[:, 1], y[:, 2]
    curv = -(ym - 2 * y0 + yp)
    slope = 0.5 * (yp - ym)
    ok = curv > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        off = np.where(ok, np.clip(slope / np.where(ok, curv, 1.0), -1.0, 1.0), 0.0)
    peak = np.where(ok, y0 + slope * off - 0.5 * curv * off**2, y0)
    return off, peak, curv


def best_poly_peak(samples: NDArray) -> tuple[NDArray, NDArray, NDArray, NDArray]:
    """Crest of the best-fitting polynomial (degree 2, 3 or 4) through 7 samples.

    Parameters
    ----------
    samples : (N, 7) ndarray of float
        Scores at offsets -3 .. +3 (in samples) around the best sample, which
        sits in the middle.

    Returns
    -------
    offset : (N,) ndarray of float
        Crest abscissa in samples, in [-0.5, 0.5].
    peak : (N,) ndarray of float
        Fitted score at the crest.
    curvature : (N,) ndarray of float
        ``-f''`` at the crest, per sample squared (<= 0: no crest).
    degree : (N,) ndarray of int
        Chosen degree: the smallest leave-one-out (PRESS) prediction error.

    Notes
    -----
    With 7 samples every degree keeps at least 2 residual degrees of freedom,
    so the leave-one-out error is defined for all three and penalises the
    quartic's extra freedom (unlike R^2, which always prefers it). The fits
    and the PRESS error are weighted by a Gaussian of
    :data:`WEIGHT_SIGMA` samples around the centre. The crest is
    searched on a 0.005-sample grid over [-0.5, 0.5] and polished by a parabola
    through the grid maximum, so a cubic without an interior maximum still
    returns its best point in the interval.

    Examples
    --------
    >>> u = np.arange(-3, 4) - 0.3                      # true crest at +0.3
    >>> off, peak, curv, deg = best_poly_peak((1 - 0.1 * u**2)[None])
    >>> float(np.round(off[0], 4)), float(np.round(curv[0], 4)), int(deg[0])
    (0.3, 0.2, 2)
    >>> off, *_ = best_poly_peak(np.exp(-u**2 / 8)[None])   # Gaussian crest
    >>> bool(abs(off[0] - 0.3) < 0.02)
    True
    """
    y = np.asarray(samples, dtype=float)
    n = y.shape[0]
    coefs = np.zeros((n, 5))
    best_press = np.full(n, np.inf)
    degree = np.zeros(n, int)
    for deg, (pinv, loo) in zip(_DEGREES, _FITS):
        press = np.mean((y @ loo.T) ** 2, axis=1)
        better = press < best_press * (1 - 1e-9)
        c = y @ pinv.T
        coefs[better] = 0.0
        coefs[better, :deg + 1] = c[better]
        best_press = np.where(better, press, best_press)
        degree = np.where(better, deg, degree)
    values = coefs @ _GRID_V.T                         # (N, G)
    g_max = np.argmax(values, axis=1)
    g = np.clip(g_max, 1, len(_GRID) - 2)
    rows = np.arange(n)
    off_g, _, _ = parabola_peak(np.stack([values[rows, g - 1], values[rows, g],
                                          values[rows, g + 1]], axis=1))
    step = _GRID[1] - _GRID[0]
    u = np.clip(_GRID[g] + np.clip(off_g, -1, 1) * step, -0.5, 0.5)
    u = np.where(g_max != g, _GRID[g_max], u)           # maximum on the boundary
    powers = np.stack([u**k for k in range(5)], axis=1)
    peak = np.sum(coefs * powers, axis=1)
    d2 = 2 * coefs[:, 2] + 6 * coefs[:, 3] * u + 12 * coefs[:, 4] * u**2
    return u, peak, -d2, degree
