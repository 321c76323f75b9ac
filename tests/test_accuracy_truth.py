"""3D accuracy on generated scenes with the true masks (issue #5), CI-sized.

The full measurement (>= 300 unflagged larvae, seeds 3000-3199) is
``benchmarks/accuracy_truth.py``; these tests run its CI seed set (4000-4009)
with the same scene settings, and a pixel-locking check on a baseline sweep.
"""

import numpy as np
import pytest

from pestloc.pipeline import Locator, LocatorConfig
from pestloc.rectification import StereoRig
from pestloc.segmentation.base import instances_from_labels
from pestloc.synthetic import PRESETS, default_calibration, make_scene

ROI = (800, 500, 1400, 1000)          # as benchmarks/accuracy_truth.py
CI_SEEDS = range(4000, 4010)
BANDS = ((0.75, 1.25), (1.25, 1.75), (1.75, 2.25))


def _gt_of(t, labels, gts):
    return gts.get(t.instance.majority_label(labels))


@pytest.fixture(scope="module")
def ci_scenes():
    calib = default_calibration(rng=0)
    return [make_scene(PRESETS["default"], calib=calib, roi=ROI, rng=seed, n_larvae=3) for seed in CI_SEEDS]


def _records(scenes, config=None):
    loc = Locator(StereoRig.from_calibration(scenes[0].calib), segmenter="nir", config=config or LocatorConfig())
    rows = []
    for s in scenes:
        det = loc.locate(s.left, s.right, instances=instances_from_labels(s.left_instances))
        gts = {g["id"]: g for g in s.gt["larvae"]}
        for t in det.targets:
            g = _gt_of(t, s.left_instances, gts)
            if g is None or g["flags"]:
                continue
            if t.xyz_mm is None:                       # not located (low_match): at most one, see below
                rows.append(dict(err=None, flags=list(t.flags)))
                continue
            rows.append(dict(err=np.asarray(t.xyz_mm) - g["strike_point_mm"], sigma=np.asarray(t.sigma_mm),
                             radius=g["radius_mm"],
                             img=(np.asarray(t.left_px) - g["left_px"]) / g["body_width_px"]))
    missed = [r for r in rows if r["err"] is None]
    assert len(missed) <= 1, missed
    return [r for r in rows if r["err"] is not None]


@pytest.fixture(scope="module")
def records(ci_scenes):
    return _records(ci_scenes)


def test_3d_error_with_true_masks(records):
    E = np.array([r["err"] for r in records])
    assert len(E) >= 18
    mean = np.abs(E).mean(axis=0)
    # measured on these 10 scenes (19 larvae): 0.061 / 0.052 / 0.178 mm, max 3D 0.71 mm
    assert mean[0] <= 0.15 and mean[1] <= 0.15
    assert mean[2] <= 0.25
    assert np.linalg.norm(E, axis=1).max() <= 1.0


def test_predicted_sigma_matches_spread(records):
    E = np.array([r["err"] for r in records])
    S = np.array([r["sigma"] for r in records])
    ratio = np.sqrt(np.mean((E / S) ** 2, axis=0))      # RMS of the normalised errors, per axis
    assert np.all(ratio <= 1.5) and np.all(ratio >= 1 / 1.5), ratio


def test_z_bias_flat_across_radius(records):
    E = np.array([r["err"] for r in records])
    rad = np.array([r["radius"] for r in records])
    # goal (issue #5, >= 300 larvae, benchmarks/accuracy_truth.py): within 0.1 mm per band; here only
    # 5-7 larvae per band (standard error about 0.13 mm): measured +0.20 / +0.02 / -0.02 mm
    for lo, hi in BANDS:
        m = (rad >= lo) & (rad <= hi + 1e-9)
        assert m.sum() >= 4
        assert abs(E[m, 2].mean()) <= 0.3, (lo, hi, E[m, 2].mean())


def test_refined_strike_point_over_body_width(records):
    img = np.abs(np.array([r["img"] for r in records]))
    # measured: mean 0.014 / 0.018, max 0.068 / 0.055 (x / y)
    assert img.mean(axis=0).max() <= 0.05
    assert img.max() <= 0.15


def test_2d_midpoint_strike_point_over_body_width(ci_scenes):
    """Issue #4's goal for the 2D method: the image arc-length midpoint (the lifted path only gives its
    depth and the body's slope there, which moves the surface point facing the camera along the body)."""
    img = np.abs(np.array([r["img"] for r in _records(ci_scenes, LocatorConfig(arc_length_3d=False))]))
    assert len(img) >= 18
    # measured (19 larvae): mean 0.017 / 0.020, max 0.064 / 0.065 (x / y); report seeds (309): 0.022 / 0.021,
    # max 0.131 / 0.139
    assert img.mean(axis=0)[0] <= 0.09 and img.mean(axis=0)[1] <= 0.07
    assert img.max(axis=0)[0] <= 0.23 and img.max(axis=0)[1] <= 0.16


def _sweep(seed, n_steps=10, step_mm=0.02):
    """One larva rendered with baselines 49.5 + k * step_mm: the true disparity sweeps about 1 px.

    Returns (true disparity, estimated - true) per step, or None if the larva is flagged.
    """
    out = []
    for k in range(n_steps):
        c = default_calibration(rng=0, baseline_mm=49.5 + k * step_mm)
        s = make_scene(PRESETS["default"], calib=c, roi=(1216, 784, 640, 480), rng=seed, n_larvae=1)
        g = s.gt["larvae"][0]
        assert not g["flags"]
        rig = StereoRig.from_calibration(s.calib)
        det = Locator(rig, segmenter="nir").locate(s.left, s.right,
                                                  instances=instances_from_labels(s.left_instances))
        X = np.asarray(g["strike_point_mm"])
        d_true = rig.f_rect * rig.baseline_mm / (X @ rig.R1.T)[2]
        out.append((d_true, det.targets[0].disparity_px - d_true))
    return np.array(out)


def test_no_pixel_locking_on_generated_scenes():
    """Disparity error against the true disparity's fractional part, on a baseline sweep of the same larvae.

    The same larva seen with 10 baselines 0.02 mm apart: its true
    disparity moves by about 0.1 px per step, through every tenth of a
    pixel, while the scene stays the same; the per-larva mean error (its
    systematic depth error, independent of the fractional part) is removed,
    what is left per tenth is the pixel-locking.
    """
    frac, dev = [], []
    for seed in (2, 3):
        r = _sweep(seed)
        frac.append(r[:, 0] % 1.0)
        dev.append(r[:, 1] - r[:, 1].mean())
    frac, dev = np.concatenate(frac), np.concatenate(dev)
    b = np.minimum((frac * 10).astype(int), 9)
    bins = np.array([dev[b == i].mean() for i in range(10) if (b == i).any()])
    assert len(bins) >= 9
    # measured: |bin| <= 0.011 px (seeds 2-8 of the same sweep)
    assert np.abs(bins).max() <= 0.05, np.round(bins, 3)


def _nir_records(scenes, nir_config):
    """3D errors of the located, unblocked, unflagged larvae that `nir` detects (mask IoU >= 0.5), and
    the detected masks' IoU."""
    from pestloc.pipeline import BLOCKING_FLAGS
    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.nir import NirSegmenter
    calib = scenes[0].calib
    seg = NirSegmenter(nir_config, scale=ScaleHint(calib.left.fx, (400.0, 600.0)))
    loc = Locator(StereoRig.from_calibration(calib), segmenter=seg)
    errs, ious = [], []
    for s in scenes:
        gts = {g["id"]: g for g in s.gt["larvae"]}
        for t in loc.locate(s.left, s.right).targets:
            gid = t.instance.majority_label(s.left_instances)
            g = gts.get(gid)
            if g is None or g["flags"]:
                continue
            m = t.instance.full_mask(s.left_instances.shape)
            truth = s.left_instances == gid
            iou = (m & truth).sum() / (m | truth).sum()
            if iou < 0.5:
                continue
            ious.append(iou)
            if t.xyz_mm is not None and not BLOCKING_FLAGS & set(t.flags):
                errs.append(np.asarray(t.xyz_mm) - g["strike_point_mm"])
    return np.array(errs), np.array(ious)


def test_3d_error_with_nir_masks_and_the_shadow_trim(ci_scenes):
    """Issue #6: #5's 3D goals on the larvae `nir` detects. Its masks take in the larva's cast shadow;
    the shadow trim (segmentation/shadow.py) cuts it off, which is what brings X and Y near the goals."""
    from pestloc.segmentation.nir import NirConfig
    E, iou = _nir_records(ci_scenes, NirConfig())
    E0, iou0 = _nir_records(ci_scenes, NirConfig(shadow_trim=None))
    assert len(E) >= 14 and len(E0) >= 14
    mean, mean0 = np.abs(E).mean(axis=0), np.abs(E0).mean(axis=0)
    # measured (17 larvae, the learned acceptance and the hand-set thresholds alike): trimmed 0.074 / 0.133 /
    # 0.204 mm, max 3D 0.65 mm, mask IoU 0.914; untrimmed 0.269 / 0.365 / 0.220 mm, max 1.88 mm, IoU 0.835.
    # Larger held-out sets: docs/segmentation.md
    assert mean[0] <= 0.15 and mean[1] <= 0.2 and mean[2] <= 0.3, mean
    assert np.linalg.norm(E, axis=1).max() <= 1.2
    assert mean[:2].sum() <= 0.5 * mean0[:2].sum(), (mean, mean0)
    assert iou.mean() >= 0.88 and iou.mean() >= iou0.mean() + 0.05, (iou.mean(), iou0.mean())
