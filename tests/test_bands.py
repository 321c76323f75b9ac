"""The banding along a body (`pestloc.segmentation.bands`) and the centre line it follows."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pestloc.segmentation.bands import MIN_LENGTH_PX, band_features
from pestloc.strike import body_path


def _tube(period_px=None, *, curve=0.0, amplitude=25.0, width=12, length=200, noise=0.0, seed=0):
    """A grey image of a dark tube on a bright leaf, ringed every `period_px` along its arc (None: smooth)."""
    H, W = 140, length + 40
    t = np.linspace(0, 1, 400)
    xs = 20 + t * length
    ys = 70 + curve * 40 * np.sin(np.pi * t)
    mask = np.zeros((H, W), np.uint8)
    cv2.polylines(mask, [np.round(np.column_stack([xs, ys]) * 16).astype(np.int32)], False, 1, width,
                  cv2.LINE_8, 4)
    mask = mask.astype(bool)
    # arc length of each mask pixel: that of the nearest centre-line sample
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(xs), np.diff(ys)))])
    yy, xx = np.nonzero(mask)
    k = np.argmin((xx[:, None] - xs[None]) ** 2 + (yy[:, None] - ys[None]) ** 2, axis=1)
    img = np.full((H, W), 200.0, np.float32)
    ring = 0.0 if period_px is None else np.exp(-(((arc[k] % period_px) - period_px / 2) ** 2) / 4.0)
    img[yy, xx] = 120.0 - amplitude * ring
    img += np.random.default_rng(seed).normal(0, noise, img.shape).astype(np.float32) if noise else 0
    return mask, cv2.GaussianBlur(img, (0, 0), 1.0)


@pytest.mark.parametrize("curve", [0.0, 0.6])
def test_rings_along_a_straight_or_bent_body_are_periodic(curve):
    mask, img = _tube(15.0, curve=curve, noise=3.0)
    per, amp = band_features(mask, img)
    assert per > 0.7                                 # measured 0.93 (straight), 0.90 (bent)
    assert 4.0 < amp < 25.0                          # the rings' grey levels, smoothed and detrended


def test_a_smooth_or_noisy_body_is_not():
    for noise in (0.0, 3.0):
        mask, img = _tube(None, noise=noise, curve=0.4, seed=1)
        per, amp = band_features(mask, img)
        assert per < 0.35 and amp < 2.0              # noise 3: measured 0.15, 0.9


def test_amplitude_follows_the_contrast_periodicity_does_not():
    mask, weak = _tube(15.0, amplitude=10.0)
    _, strong = _tube(15.0, amplitude=30.0)
    (p1, a1), (p2, a2) = band_features(mask, weak), band_features(mask, strong)
    assert a2 == pytest.approx(3 * a1, rel=0.02) and p2 == pytest.approx(p1, abs=0.02)


def test_rings_outside_the_lag_range_do_not_count():
    mask, img = _tube(60.0)                           # 0.3 of the length: a slow trend, not segments
    assert band_features(mask, img)[0] < 0.5


def test_too_short_or_empty_bodies_give_zeros():
    mask = np.zeros((30, 30), bool)
    assert band_features(mask, np.zeros((30, 30), np.float32)) == (0.0, 0.0)
    # a ringed body just too short for the guard gives zeros; the same rings over a longer body do not
    short, img = _tube(4.0, length=int(MIN_LENGTH_PX), width=6, noise=2.0)
    assert band_features(short, img) == (0.0, 0.0)
    long_, img = _tube(4.0, length=80, width=6, noise=2.0)
    assert band_features(long_, img) != (0.0, 0.0)


def test_masks_of_any_dtype_and_clean_rings():
    mask, img = _tube(15.0)
    per, amp = band_features(mask, img)
    assert band_features(mask.astype(np.int64), img) == (per, amp) == band_features(mask.astype(np.uint8), img)
    assert 0.9 < per <= 1.0


def test_body_path_follows_a_bent_body_end_to_end():
    mask, _ = _tube(None, curve=0.8)
    path, cum = body_path(mask)
    assert len(path) > 50 and np.all(np.diff(cum) > 0)
    # every path point lies on the mask, and the path spans the body (short of its round ends)
    assert mask[np.rint(path[:, 1]).astype(int), np.rint(path[:, 0]).astype(int)].all()
    assert abs(path[0, 0] - path[-1, 0]) > 170
    assert body_path(np.zeros((5, 5), bool))[0].shape == (0, 2)
