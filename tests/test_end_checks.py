"""The continuation test of a mask's ends (`pestloc.end_checks`) on drawn bodies."""

import cv2
import numpy as np
import pytest

from pestloc.end_checks import body_goes_on, continuation_scores
from pestloc.strike import strike_point


def _capsule(shape, a, b, width):
    m = np.zeros(shape, np.uint8)
    cv2.line(m, a, b, 1, thickness=width)
    return m.astype(bool)


def _scene(leaf=150, body=60, soil=None):
    """A 16 px wide body from x=40 to x=160 on a leaf (soil from x=168 on, if given)."""
    img = np.full((200, 220), leaf, np.uint8)
    if soil is not None:
        img[:, 168:] = soil
    img[_capsule(img.shape, (40, 100), (160, 100), 16)] = body
    return cv2.GaussianBlur(img, (0, 0), 0.8)


def _mask_to(x_end):
    full = _capsule((200, 220), (40, 100), (x_end, 100), 16)
    ys, xs = np.nonzero(full)
    y0, x0 = ys.min(), xs.min()
    crop = full[y0:ys.max() + 1, x0:xs.max() + 1]
    sp = strike_point(crop)
    return crop, (int(x0), int(y0)), sp


def test_a_mask_stopped_in_the_middle_of_the_body_is_caught():
    img = _scene()
    crop, off, sp = _mask_to(100)                      # 60 % of the body
    scores = continuation_scores(img, crop, off, sp.path_xy, sp.body_width_px)
    assert len(scores) == 2
    assert min(scores) < 0.2 and 0.8 < max(scores) < 1.2   # the real tail end, and the cut one
    assert body_goes_on(img, crop, off, sp.path_xy, sp.body_width_px)


def test_a_whole_body_is_not_flagged():
    img = _scene()
    crop, off, sp = _mask_to(160)
    scores = continuation_scores(img, crop, off, sp.path_xy, sp.body_width_px)
    assert np.all(np.abs(scores) < 0.2), scores
    assert not body_goes_on(img, crop, off, sp.path_xy, sp.body_width_px)


def test_soil_all_round_the_end_gives_no_verdict():
    # the body ends at a leaf edge with dark soil beyond it: no leaf beside the strip to compare with
    img = _scene(soil=10)
    crop, off, sp = _mask_to(160)
    assert np.isnan(continuation_scores(img, crop, off, sp.path_xy, sp.body_width_px)).sum() == 1
    assert not body_goes_on(img, crop, off, sp.path_xy, sp.body_width_px)


def test_a_strip_far_darker_than_the_body_is_not_more_body():
    # a pale body with a black gap (a hole through the leaf) just past its tip, leaf beside the gap
    img = _scene(leaf=150, body=100)
    img[92:109, 170:200] = 0
    crop, off, sp = _mask_to(160)
    assert max(continuation_scores(img, crop, off, sp.path_xy, sp.body_width_px)) > 2.0
    assert not body_goes_on(img, crop, off, sp.path_xy, sp.body_width_px)


def test_no_verdict_where_the_body_is_not_darker_than_the_leaf():
    img = _scene(leaf=70, body=60)                     # a body in deep shadow beside shadowed leaf
    crop, off, sp = _mask_to(100)
    assert all(np.isnan(continuation_scores(img, crop, off, sp.path_xy, sp.body_width_px)))
    assert not body_goes_on(img, crop, off, sp.path_xy, sp.body_width_px)


def test_short_paths_and_bad_widths_give_no_scores():
    img = _scene()
    crop, off, sp = _mask_to(100)
    assert continuation_scores(img, crop, off, sp.path_xy[:3], sp.body_width_px) == []
    assert continuation_scores(img, crop, off, sp.path_xy, 0.0) == []


@pytest.mark.parametrize("rng", [(1.0, 0.5), (0.0, 2.0), (float("nan"), 2.0), (0.6, float("nan"))])
def test_locator_config_checks_the_range(rng):
    from pestloc.pipeline import LocatorConfig
    with pytest.raises(ValueError, match="continuation_range"):
        LocatorConfig(continuation_range=rng)


def test_black_surroundings_give_no_verdict_and_no_warning():
    img = np.zeros((200, 220), np.uint8)                # leaf and body both 0: nothing to divide by
    crop, off, sp = _mask_to(100)
    assert all(np.isnan(continuation_scores(img, crop, off, sp.path_xy, sp.body_width_px)))


def test_the_locator_flags_a_mask_that_stops_in_the_body_only_when_asked():
    from dataclasses import replace

    from pestloc.pipeline import Locator, LocatorConfig
    from pestloc.rectification import StereoRig
    from pestloc.synthetic import default_calibration, roi_calibration
    from pestloc.types import Instance
    rig = StereoRig.from_calibration(roi_calibration(default_calibration(rng=0), (1000, 700, 400, 300)))
    left = np.full((300, 400), 150, np.uint8)
    cv2.line(left, (100, 150), (260, 150), 60, thickness=16)
    left = cv2.GaussianBlur(left, (0, 0), 0.8)
    right = np.roll(left, -250, axis=1)                  # about 500 mm away
    full = np.zeros((300, 400), bool)
    full[_capsule((300, 400), (100, 150), (180, 150), 16)] = True   # half the body
    ys, xs = np.nonzero(full)
    cut = Instance(full[ys.min():ys.max() + 1, xs.min():xs.max() + 1], (int(xs.min()), int(ys.min())))
    flags = {}
    for on in (False, True):
        loc = Locator(rig, segmenter="nir", config=replace(LocatorConfig(), continuation_check=on))
        det = loc.locate(left, right, instances=[cut])
        flags[on] = det.targets[0].flags
    assert "occluded" in flags[True] and "occluded" not in flags[False]
