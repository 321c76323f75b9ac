"""Classical segmenters (nir, otsu, hsv) on small fixed sets of generator scenes.

Thresholds are measured values with a margin (see docs/segmentation.md);
the scenes are small ROI renders so the module stays well under 90 s.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from pestloc.segmentation import get
from pestloc.segmentation.base import ScaleHint
from pestloc.segmentation.hsv import HsvConfig, HsvSegmenter
from pestloc.segmentation.nir import NirConfig, NirSegmenter, OtsuSegmenter
from pestloc.synthetic import PRESETS, default_calibration, make_scene

ROI = (1152, 768, 768, 512)          # x, y, w, h of the 3072x2048 sensor, full pixel scale
BIG_ROI = (768, 512, 1536, 1024)
CAL = default_calibration(rng=0)
SCALE = ScaleHint(CAL.left.fx, (400.0, 600.0))
NIR_DEFAULT_F1 = 0.66  # measured 0.74 on `default_set` (the hand-set thresholds 0.73; see docs for larger sets)


def _scenes(cfg, seeds, n_larvae):
    return [make_scene(cfg, calib=CAL, roi=ROI, rng=s, n_larvae=n_larvae, right=False) for s in seeds]


def _f1(scenes, seg) -> tuple[float, int]:
    """Detection F1 (mask IoU >= 0.5, one to one, greedy) and the FP count."""
    tp = fp = fn = 0
    for sc in scenes:
        insts = seg.segment(sc.left)
        ids = [lv["id"] for lv in sc.gt["larvae"]]
        area = np.bincount(sc.left_instances.ravel(), minlength=max(ids + [0]) + 1)
        iou = np.zeros((len(insts), len(ids)))
        for i, inst in enumerate(insts):
            x0, y0 = inst.offset_xy
            h, w = inst.mask.shape
            v = sc.left_instances[y0:y0 + h, x0:x0 + w][inst.mask]
            if ids:
                inter = np.bincount(v, minlength=area.size)[ids]
                iou[i] = inter / (inst.mask.sum() + area[ids] - inter)
        used_r, used_c = set(), set()
        for r, c in sorted(zip(*np.nonzero(iou >= 0.5)), key=lambda rc: -iou[rc]):
            if r not in used_r and c not in used_c:
                used_r.add(r)
                used_c.add(c)
        tp += len(used_r)
        fp += len(insts) - len(used_r)
        fn += len(ids) - len(used_c)
    return (2 * tp / max(2 * tp + fp + fn, 1)), fp


@pytest.fixture(scope="module")
def default_set():
    return _scenes(PRESETS["default"], range(100, 110), 3)


@pytest.fixture(scope="module")
def hard_set():
    return [make_scene(PRESETS["hard"], calib=CAL, roi=BIG_ROI, rng=s, right=False) for s in range(200, 208)]


def test_nir_f1_on_default_scenes(default_set):
    f1, _ = _f1(default_set, NirSegmenter(scale=SCALE))
    assert f1 >= NIR_DEFAULT_F1


def test_nir_beats_plain_otsu_on_default(default_set):
    # measured: nir 0.74 (1 FP), otsu 0.38 (27 FP)
    f_nir, fp_nir = _f1(default_set, NirSegmenter(scale=SCALE))
    f_otsu, fp_otsu = _f1(default_set, OtsuSegmenter())
    assert f_nir >= f_otsu + 0.15
    assert fp_nir <= fp_otsu / 4


def test_nir_no_false_positives_on_empty_frames():
    # measured: 0 FPs on seeds 300-307, also with the hand-set thresholds (larger sets: docs)
    empty = _scenes(PRESETS["default"], range(300, 304), 0)
    assert all(not sc.gt["larvae"] for sc in empty)
    seg = get("nir", scale=SCALE)
    assert sum(len(seg.segment(sc.left)) for sc in empty) == 0
    assert sum(len(OtsuSegmenter().segment(sc.left)) for sc in empty) > 8


def test_nir_beats_otsu_on_hard(hard_set):
    f_nir, fp_nir = _f1(hard_set, NirSegmenter(scale=SCALE))
    f_otsu, fp_otsu = _f1(hard_set, OtsuSegmenter())
    # measured: nir 0.26 (0 FP; the hand-set thresholds 0.18), otsu 0.02 (76 FP); larger sets: docs
    assert f_nir - f_otsu >= 0.10
    assert fp_nir <= fp_otsu / 5


def test_nir_masks_match_truth_on_a_clean_larva():
    sc = make_scene(PRESETS["easy"], calib=CAL, roi=ROI, rng=5, n_larvae=1, right=False)
    insts = NirSegmenter(scale=SCALE).segment(sc.left)
    assert len(insts) == 1
    full = insts[0].full_mask(sc.left.shape)
    truth = sc.left_instances == 1
    assert (full & truth).sum() / (full | truth).sum() >= 0.7


def test_hsv_f1_on_colour_scenes():
    scenes = _scenes(replace(PRESETS["default"], color=True), range(400, 405), 3)
    assert all(sc.left.ndim == 3 for sc in scenes)
    f1, _ = _f1(scenes, HsvSegmenter())
    assert f1 >= 0.95


def test_hsv_rejects_grey_and_black_pixels_the_hue_0_trap():
    img = np.zeros((60, 80, 3), np.uint8)
    img[10:30, 10:40] = 128            # grey: hue 0, saturation 0
    img[35:55, 10:40] = 3              # near black
    img[10:50, 50:70] = (20, 20, 200)  # red (BGR)
    seg = HsvSegmenter(HsvConfig(area_px=(50, 10000)))
    mask = seg.color_mask(img)
    assert not mask[10:30, 10:40].any() and not mask[35:55, 10:40].any()
    assert mask[15:45, 55:65].all()
    insts = seg.segment(img)
    assert len(insts) == 1 and insts[0].bbox_xywh[0] >= 49


def test_hsv_hue_ranges_are_degrees_and_validated():
    img = np.zeros((20, 20, 3), np.uint8)
    img[:, :10] = (200, 40, 40)        # blue, hue 240 deg
    only_blue = HsvSegmenter(HsvConfig(hue_ranges_deg=((220.0, 260.0),), open_px=1, blur_sigma_px=0.0))
    m = only_blue.color_mask(img)
    assert m[:, :10].all() and not m[:, 10:].any()
    for bad in (((30.0, 10.0),), ((-5.0, 10.0),), ((350.0, 370.0),), ()):
        with pytest.raises(ValueError, match="hue"):
            HsvConfig(hue_ranges_deg=bad)
    with pytest.raises(ValueError, match="min_saturation"):
        HsvConfig(min_saturation=300)


@pytest.mark.parametrize("seg", [NirSegmenter(), OtsuSegmenter()])
@pytest.mark.parametrize("bad", [np.zeros((40, 50, 4), np.uint8), np.zeros(100, np.uint8),
                                 np.zeros((40, 50), np.float32), np.zeros((3, 50), np.uint8)])
def test_bad_images_raise(seg, bad):
    with pytest.raises(ValueError, match="image"):
        seg.segment(bad)


def test_hsv_needs_colour():
    with pytest.raises(ValueError, match="colour"):
        HsvSegmenter().segment(np.zeros((30, 30), np.uint8))


def test_nir_config_validated():
    with pytest.raises(ValueError, match="detect_scale"):
        NirConfig(detect_scale=0.0)
    with pytest.raises(ValueError, match="width_mm"):
        NirConfig(width_mm=(5.0, 1.0))
    with pytest.raises(ValueError, match="min_darkness"):
        NirConfig(min_darkness=0.9, max_darkness=0.8)



def _band(img, x0, y0, x1, y1, value, rng):
    """A dark capsule-ish band with banded texture (a flat stand-in for a larva)."""
    yy, xx = np.mgrid[y0:y1, x0:x1]
    tex = 8.0 * np.sin((xx + yy) * 0.8)
    img[y0:y1, x0:x1] = np.clip(value + tex + rng.normal(0, 2, tex.shape), 0, 255)


def _iou(inst, truth):
    m = inst.full_mask(truth.shape)
    return (m & truth).sum() / (m | truth).sum()


def test_fill_small_holes_keeps_a_curl_open():
    from pestloc.segmentation.nir import _fill_small_holes
    ring = np.zeros((80, 80), np.uint8)
    cv2.circle(ring, (40, 40), 28, 1, thickness=12)     # a curled body: the inside stays open
    out = _fill_small_holes(ring)
    assert not out[40, 40] and out.sum() == ring.sum()
    band = np.zeros((40, 120), np.uint8)
    band[10:30, 10:110] = 1
    band[19:21, 20:100] = 0                             # a specular stripe along the back: filled
    assert _fill_small_holes(band)[20, 50] and _fill_small_holes(band).sum() == 20 * 100


def test_touching_larvae_split_by_the_seam():
    rng = np.random.default_rng(0)
    img = np.clip(rng.normal(180, 2, (200, 300)), 0, 255).astype(np.uint8)
    _band(img, 60, 70, 220, 86, 60, rng)                # two bodies side by side,
    _band(img, 60, 88, 220, 104, 60, rng)
    img[86:88, 60:220] = 130                            # a lighter seam between them
    truth_a = np.zeros(img.shape, bool)
    truth_a[70:86, 60:220] = True
    truth_b = np.zeros(img.shape, bool)
    truth_b[88:104, 60:220] = True
    off = NirSegmenter(scale=SCALE, keep_all=True).segment(img)
    assert max((_iou(i, truth_a) for i in off), default=0) < 0.5           # one merged mask
    on = NirSegmenter(NirConfig(touch_fractions=(0.7, 0.85)), scale=SCALE, keep_all=True).segment(img)
    assert max(_iou(i, truth_a) for i in on) >= 0.7 and max(_iou(i, truth_b) for i in on) >= 0.7


def test_big_dark_components_split_by_raising_the_threshold():
    rng = np.random.default_rng(1)
    img = np.clip(rng.normal(180, 2, (400, 800)), 0, 255).astype(np.uint8)
    img[200:230, 50:750] = 120                          # a long shadow band (darkness 0.33)
    _band(img, 192, 230, 208, 380, 60, rng)             # two bodies touching it
    _band(img, 492, 50, 508, 200, 60, rng)
    truths = []
    for x0, y0, y1 in ((192, 230, 380), (492, 50, 200)):
        t = np.zeros(img.shape, bool)
        t[y0:y1, x0:x0 + 16] = True
        truths.append(t)
    off = NirSegmenter(scale=SCALE, keep_all=True).segment(img)
    assert all(max((_iou(i, t) for i in off), default=0) < 0.5 for t in truths)
    on = NirSegmenter(NirConfig(split_steps=8), scale=SCALE, keep_all=True).segment(img)
    assert all(max((_iou(i, t) for i in on), default=0) >= 0.6 for t in truths)


# ------------------------------------------------ speed-ups equal the plain computations
def test_sparse_components_equal_opencv_stats():
    from pestloc.segmentation.nir import _components
    rng = np.random.default_rng(3)
    mask = (cv2.GaussianBlur(rng.random((300, 400)).astype(np.float32), (0, 0), 3) > 0.53).astype(np.uint8)
    values = rng.integers(0, 256, mask.shape, dtype=np.uint8)
    n, lab, st, lv, dv = _components(mask, values)
    n_ref, lab_ref, st_ref, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    assert n == n_ref > 10 and np.array_equal(lab, lab_ref)
    assert np.array_equal(st[1:], st_ref[1:])
    assert np.array_equal(lv, lab_ref[mask > 0]) and np.array_equal(dv, values[mask > 0])


def test_median_is_numpys_bit_for_bit():
    from pestloc.segmentation.nir import _median
    rng = np.random.default_rng(4)
    for n in (1, 2, 3, 10, 11, 256, 257):
        v = (rng.random(n) * 255).astype(np.float32)
        assert _median(v) == np.median(v) and _median(v).dtype == np.float32


def test_percentile_is_numpys_bit_for_bit():
    from pestloc.segmentation.nir import _percentile
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 10, 11, 257, 2522):
        for dtype in (np.float32, np.float64, np.uint8):
            v = (rng.random(n) * 255).astype(dtype)
            v[: n // 3] = v[0]                            # ties
            for q in (0, 10, 50, 75, 90, 100):
                want = np.percentile(v, q)
                got = _percentile(v.copy(), q)
                assert got == want and np.asarray(got).dtype == np.asarray(want).dtype, (n, dtype, q)
    v = np.array([1.0, np.nan, 3.0, 2.0], np.float32)
    assert np.isnan(_percentile(v, 25)) and np.isnan(np.percentile(v, 25))   # a NaN anywhere: NaN, as numpy


def test_window_of_a_component_gives_the_full_array_features():
    # `_component_mask` and `_features` work on a window around one label; the result must equal
    # closing, filling and measuring on the whole array (as before the windows)
    from pestloc.segmentation.nir import _DISC3, _features, _fill_small_holes
    rng = np.random.default_rng(5)
    H, W = 160, 260
    lab2 = np.zeros((H, W), np.int32)
    cv2.ellipse(lab2, (130, 80), (90, 9), 20, 0, 360, 1, -1)       # a larva-like band
    lab2[78:81, 100:110] = 0                                       # a small hole
    cv2.circle(lab2, (20, 20), 6, 2, -1)                           # another label
    s = cv2.GaussianBlur(rng.normal(150, 20, (H, W)).astype(np.float32), (0, 0), 1.0)
    bgu = np.full((H, W), 180, np.float32) + rng.normal(0, 3, (H, W)).astype(np.float32)
    d = (bgu - s) / bgu
    seg = NirSegmenter(scale=SCALE)
    (wx, wy), mask_w = seg._component_mask(lab2, 1)
    assert mask_w.size < 0.6 * lab2.size
    full = _fill_small_holes(cv2.morphologyEx((lab2 == 1).astype(np.uint8), cv2.MORPH_CLOSE, _DISC3))
    assert mask_w.sum() == full.sum() and np.array_equal(full[wy:wy + mask_w.shape[0], wx:wx + mask_w.shape[1]],
                                                         mask_w)
    win = (slice(wy, wy + mask_w.shape[0]), slice(wx, wx + mask_w.shape[1]))
    parts, pre = seg._split(mask_w, 0.6)
    f_win = _features(mask_w, d[win], s[win], bgu[win], 0.6, None, pre)
    f_full = _features(full, d, s, bgu, 0.6)
    assert f_win.keys() == f_full.keys()
    for k in f_full:
        assert f_win[k] == pytest.approx(f_full[k], rel=1e-5, abs=1e-9), k
