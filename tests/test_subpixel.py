"""Subpixel fits: known answers, and no pixel-locking on exactly shifted textures."""

import numpy as np
import pytest

from pestloc.matching import MatchConfig, _half_resample, match_points
from pestloc.subpixel import (_GRID, _LOO, _PINV, HALF_PIXEL_KERNEL, _best_poly_row,
                              _parabola_row, best_poly_peak, half_pixel_resample, parabola_peak)


def shifted_pair(rng, shape_hw, disparity_px, *, blur_px, noise, contrast=40.0):
    """Smooth random texture (Gaussian lens blur) and its exact Fourier shift.

    ``left(x) = right(x - d)``: the match of left (y, x) is right (y, x - d).
    Independent Gaussian noise of ``noise`` grey levels is added to each image.
    """
    H, W = shape_hw
    F = np.fft.fft2(rng.standard_normal((H, W)))
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    F *= np.exp(-2 * (np.pi * blur_px) ** 2 * (fx**2 + fy**2))
    right = np.real(np.fft.ifft2(F))
    left = np.real(np.fft.ifft2(F * np.exp(-2j * np.pi * fx * disparity_px)))
    s = contrast / right.std()
    left = left * s + 128 + rng.normal(0, noise, (H, W))
    right = right * s + 128 + rng.normal(0, noise, (H, W))
    return left.astype(np.float32), right.astype(np.float32)


def locking_bins(subpixel, *, blur_px, noise=2.0, n_pairs=40, seed=0, window_px=(61, 21)):
    """Mean disparity error per tenth of the true fractional disparity."""
    rng = np.random.default_rng(seed)
    err, frac = [], []
    xs = np.arange(400.0, 1500.0, 100.0)
    pts = np.column_stack([xs, np.full(xs.size, 27.0)])
    for k in range(n_pairs):
        delta = (k + rng.uniform()) / n_pairs
        d_true = 243 + delta
        left, right = shifted_pair(rng, (50, 1536), d_true, blur_px=blur_px, noise=noise)
        res = match_points(left, right, pts, disparity_range_px=(209, 313), window_px=window_px,
                           config=MatchConfig(subpixel=subpixel))
        assert res.valid.all(), set(res.reason)
        err.append(res.disparity_px - d_true)
        frac.append(np.full(xs.size, delta))
    err, frac = np.concatenate(err), np.concatenate(frac)
    b = np.minimum((frac * 10).astype(int), 9)
    return np.array([err[b == i].mean() for i in range(10)])


def test_parabola_peak_vertex_exact():
    x = np.array([-1.0, 0.0, 1.0])
    y = np.stack([3 - 2 * (x - v) ** 2 for v in (-0.4, 0.0, 0.3)])
    off, peak, curv = parabola_peak(y)
    np.testing.assert_allclose(off, [-0.4, 0.0, 0.3], atol=1e-12)
    np.testing.assert_allclose(peak, 3.0, atol=1e-12)
    np.testing.assert_allclose(curv, 4.0, atol=1e-12)


def test_parabola_peak_not_concave_gives_zero_and_no_crest():
    off, peak, curv = parabola_peak(np.array([[1.0, 0.5, 1.0]]))
    assert off[0] == 0 and peak[0] == 0.5 and curv[0] < 0


@pytest.mark.parametrize("deg", [2, 3, 4])
def test_best_poly_recovers_polynomial_crest(deg):
    u = np.arange(-3, 4) - 0.23                         # crest at +0.23
    y = 1 - 0.1 * u**2 + (0.004 * u**3 if deg >= 3 else 0) + (-0.002 * u**4 if deg == 4 else 0)
    off, peak, curv, chosen = best_poly_peak(y[None])
    # crest of the true polynomial around +0.23 (cubic/quartic terms shift it slightly)
    grid = np.linspace(-0.5, 0.5, 100001)
    g = grid - 0.23
    f = 1 - 0.1 * g**2 + (0.004 * g**3 if deg >= 3 else 0) + (-0.002 * g**4 if deg == 4 else 0)
    assert abs(off[0] - grid[np.argmax(f)]) < 2e-4
    assert abs(peak[0] - f.max()) < 1e-9 + 1e-6
    assert chosen[0] == deg                              # exact data: PRESS picks the true degree
    assert curv[0] > 0


def test_numba_kernels_agree_with_numpy_references():
    rng = np.random.default_rng(3)
    y = rng.standard_normal((300, 7))
    y[:, 3] += 2.5                                       # a crest near the middle
    ref = best_poly_peak(y)
    got = np.array([_best_poly_row(row, _PINV, _LOO, _GRID) for row in y]).T
    for a, b in zip(ref, got):
        np.testing.assert_allclose(b, a, atol=1e-9)
    p_ref = parabola_peak(y[:, 2:5])
    p_got = np.array([_parabola_row(*row) for row in y[:, 2:5]]).T
    for a, b in zip(p_ref, p_got):
        np.testing.assert_allclose(b, a, atol=1e-12)


def test_best_poly_peak_constrained_to_half_sample():
    y = np.arange(7.0)[None]                            # monotone: crest at the boundary
    off, *_ = best_poly_peak(y)
    assert off[0] == pytest.approx(0.5)


def test_half_pixel_resample_sinusoid_and_numba_twin():
    x = np.arange(64.0)
    strip = np.stack([np.sin(2 * np.pi * x / 9.0), np.cos(2 * np.pi * x / 13.0)])
    out = half_pixel_resample(strip)
    xe = np.arange(out.shape[1]) + 3.5
    exact = np.stack([np.sin(2 * np.pi * xe / 9.0), np.cos(2 * np.pi * xe / 13.0)])
    assert np.max(np.abs(out - exact)) < 0.01
    np.testing.assert_allclose(_half_resample(strip.astype(np.float32), HALF_PIXEL_KERNEL), out,
                               atol=1e-5)
    assert HALF_PIXEL_KERNEL.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(HALF_PIXEL_KERNEL, HALF_PIXEL_KERNEL[::-1])


@pytest.mark.parametrize("blur_px", [0.7, 1.2])
def test_best_poly_no_pixel_locking(blur_px):
    bins = locking_bins("best_poly", blur_px=blur_px)
    print(f"\nbest_poly blur {blur_px}: bin means", np.round(bins, 4))
    assert np.max(np.abs(bins)) < 0.05


def test_locking_test_detects_parabola_locking():
    # the same harness must see the 3-point parabola lock on a sharp texture
    bins_parab = locking_bins("parabola", blur_px=0.5)
    bins_none = locking_bins("none", blur_px=0.5)
    print("\nparabola blur 0.5: bin means", np.round(bins_parab, 4))
    assert np.max(np.abs(bins_parab)) > 0.05
    assert np.max(np.abs(bins_none)) > 0.4               # integer: sawtooth of +-0.45
