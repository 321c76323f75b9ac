"""Crossing larvae (an X) split into their bodies: segmentation/crossing.py and its use in `nir`."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from pestloc.segmentation.base import ScaleHint
from pestloc.segmentation.crossing import CrossingConfig, split_crossing
from pestloc.segmentation.nir import NirConfig, NirSegmenter
from pestloc.skeleton import thin


def _capsule(shape, a, b, width):
    m = np.zeros(shape, np.uint8)
    cv2.line(m, a, b, 1, width)
    for p in (a, b):
        cv2.circle(m, p, width // 2, 1, -1)
    return m.astype(bool)


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


@pytest.mark.parametrize("angle_deg, widths", [(90, (12, 12)), (45, (12, 12)), (60, (14, 8)), (30, (10, 10))])
def test_an_x_of_two_bodies_gives_each_body(angle_deg, widths):
    shape = (240, 240)
    c = np.array([120.0, 120.0])
    bodies = []
    for k, (ang, w) in enumerate(zip((10.0, 10.0 + angle_deg), widths)):
        u = np.array([np.cos(np.radians(ang)), np.sin(np.radians(ang))])
        half = 80 - 10 * k
        a, b = (tuple(int(v) for v in np.round(c + s * half * u)) for s in (-1, 1))
        bodies.append(_capsule(shape, a, b, w))
    union = bodies[0] | bodies[1]
    out = split_crossing(union)
    assert out is not None and len(out) == 2
    for truth in bodies:
        assert max(_iou(o, truth) for o in out) >= 0.9
    both = out[0] & out[1]
    assert both.sum() > 0 and (both & ~(bodies[0] & bodies[1])).sum() <= 0.5 * both.sum()


def test_three_bodies_crossing():
    shape = (260, 260)
    c = np.array([130.0, 130.0])
    bodies = []
    for ang in (0.0, 60.0, 120.0):
        u = np.array([np.cos(np.radians(ang)), np.sin(np.radians(ang))])
        a, b = (tuple(int(v) for v in np.round(c + s * 90 * u)) for s in (-1, 1))
        bodies.append(_capsule(shape, a, b, 10))
    out = split_crossing(bodies[0] | bodies[1] | bodies[2])
    assert out is not None and len(out) == 3
    for truth in bodies:
        assert max(_iou(o, truth) for o in out) >= 0.8


def test_what_is_not_a_crossing_is_left_alone():
    shape = (200, 200)
    straight = _capsule(shape, (30, 100), (170, 100), 12)
    banana = np.zeros(shape, np.uint8)
    cv2.ellipse(banana, (100, 160), (80, 80), 0, 200, 340, 1, 12)
    tee = straight | _capsule(shape, (100, 100), (100, 20), 12)      # an end on another's side
    vee = _capsule(shape, (40, 30), (100, 170), 12) | _capsule(shape, (160, 30), (100, 170), 12)
    blob = np.zeros(shape, np.uint8)
    cv2.circle(blob, (100, 100), 40, 1, -1)
    for m in (straight, banana.astype(bool), tee, vee, blob.astype(bool), np.zeros(shape, bool)):
        assert split_crossing(m) is None
    # a bent body meeting another: the arms do not continue each other within max_bend_deg
    bent = _capsule(shape, (30, 100), (100, 100), 12) | _capsule(shape, (100, 100), (150, 40), 12)
    cross = bent | _capsule(shape, (100, 30), (100, 170), 12)
    assert split_crossing(cross, CrossingConfig(max_bend_deg=20.0, min_margin_deg=10.0)) is None


def test_a_bump_near_a_tip_is_pruned_not_its_arm():
    shape = (240, 240)
    a = _capsule(shape, (30, 120), (210, 120), 11)
    b = _capsule(shape, (120, 30), (120, 210), 11)
    bumped = a | b
    bumped[109:118, 38:43] = True                        # a bump on the outline 8-13 px from a tip
    assert thin(bumped).sum() > thin(a | b).sum()          # it grows a spur near that tip
    out = split_crossing(bumped)
    assert out is not None and len(out) == 2
    assert max(_iou(o, a) for o in out) >= 0.85 and max(_iou(o, b) for o in out) >= 0.85


def test_config_and_input_validated():
    with pytest.raises(ValueError, match="max_solidity"):
        CrossingConfig(max_solidity=0)
    with pytest.raises(TypeError, match="crossing"):
        NirConfig(crossing={"max_bend_deg": 30})
    with pytest.raises(ValueError, match="max_bend_deg"):
        CrossingConfig(max_bend_deg=120)
    with pytest.raises(ValueError, match="tangent_widths"):
        CrossingConfig(tangent_widths=0)
    with pytest.raises(ValueError, match="2-D"):
        split_crossing(np.zeros((3, 4, 5), bool))


def test_nir_finds_both_larvae_of_an_x():
    rng = np.random.default_rng(3)
    img = np.clip(rng.normal(180, 2, (300, 400)), 0, 255).astype(np.float32)
    truths = [_capsule(img.shape, (90, 210), (310, 90), 16), _capsule(img.shape, (120, 60), (300, 250), 14)]
    for t in truths:                                   # a lit tube: dark rim, lighter back, bands
        dt = cv2.distanceTransform(t.astype(np.uint8), cv2.DIST_L2, 5)
        stripes = 1.0 + 0.12 * np.sin(np.arange(img.shape[1]) / 2.5)[None, :]
        img[t] = ((45 + 50 * dt / dt.max()) * stripes + rng.normal(0, 3, img.shape))[t]
    img = cv2.GaussianBlur(img, (0, 0), 0.8).astype(np.uint8)
    scale = ScaleHint(2500.0, (400.0, 600.0))
    # the split is tested under the hand-set rule: this toy image (a flat grey leaf, two tubes) is far from
    # the generator scenes the learned acceptance was fitted on
    on = NirSegmenter(replace(NirConfig(), acceptance=None), scale=scale).segment(img)
    off = NirSegmenter(replace(NirConfig(), crossing=None, acceptance=None), scale=scale).segment(img)

    def full(i):
        m = np.zeros(img.shape, bool)
        x, y = i.offset_xy
        m[y:y + i.mask.shape[0], x:x + i.mask.shape[1]] = i.mask
        return m

    assert all(max((_iou(full(i), t) for i in on), default=0) >= 0.7 for t in truths)
    assert not all(max((_iou(full(i), t) for i in off), default=0) >= 0.5 for t in truths)


def test_hull_of_the_row_ends_is_the_hull_of_the_mask():
    """`split_crossing`'s solidity test takes the hull of each row's run ends: the same polygon."""
    rng = np.random.default_rng(3)
    row3 = np.ones((1, 3), np.uint8)
    for k in range(200):
        m = np.zeros((40, 50), np.uint8)
        for _ in range(int(rng.integers(1, 4))):
            p0, p1 = rng.integers(0, [50, 40], size=(2, 2))
            cv2.line(m, tuple(map(int, p0)), tuple(map(int, p1)), 1, int(rng.integers(1, 8)))
        if k % 3 == 0:
            m |= (rng.random(m.shape) < 0.05).astype(np.uint8)   # scattered pixels, some on the border
        rim = cv2.subtract(m, cv2.erode(m, row3, borderType=cv2.BORDER_CONSTANT, borderValue=0))
        a = cv2.contourArea(cv2.convexHull(cv2.findNonZero(m)))
        b = cv2.contourArea(cv2.convexHull(cv2.findNonZero(rim)))
        assert a == b
