"""Real-data check: Middlebury 2014 "Motorcycle" (quarter size) with subpixel ground truth.

Protocol (see tests/data/middlebury_motorcycle/SOURCE.md): 2000 seeded random
pixels with finite ground truth and a local grey standard deviation above 8 in
a 15x15 window; 15x15 ZNCC windows, disparities 0..80. Outliers are
``|error| >= 3 px``; on the rest we compare the median absolute error of
best_poly, parabola and no refinement.
"""

from pathlib import Path

import cv2
import numpy as np
import pytest

from pestloc.matching import MatchConfig, match_points

DATA = Path(__file__).parent / "data" / "middlebury_motorcycle"
N_POINTS = 2000
WIN = 15


@pytest.fixture(scope="module")
def motorcycle():
    left = cv2.imread(str(DATA / "motorcycle_left.png"), cv2.IMREAD_COLOR)
    right = cv2.imread(str(DATA / "motorcycle_right.png"), cv2.IMREAD_COLOR)
    gt = np.load(DATA / "motorcycle_disp.npz")["arr_0"]
    assert left is not None and right is not None and gt.shape == left.shape[:2]
    grey = cv2.cvtColor(left, cv2.COLOR_BGR2GRAY).astype(np.float64)
    mean = cv2.blur(grey, (WIN, WIN))
    std = np.sqrt(np.maximum(cv2.blur(grey * grey, (WIN, WIN)) - mean**2, 0))
    ok = np.isfinite(gt) & (std > 8)
    h = WIN // 2
    ok[:h], ok[-h:], ok[:, :h], ok[:, -h:] = False, False, False, False
    ys, xs = np.nonzero(ok)
    pick = np.random.default_rng(2024).choice(ys.size, N_POINTS, replace=False)
    pts = np.column_stack([xs[pick], ys[pick]]).astype(float)
    return left, right, pts, gt[ys[pick], xs[pick]].astype(float)


def test_motorcycle_subpixel_beats_parabola_beats_integer(motorcycle):
    left, right, pts, gt = motorcycle
    errors = {}
    for sub in ("best_poly", "parabola", "none"):
        res = match_points(left, right, pts, disparity_range_px=(0, 80), window_px=WIN,
                           config=MatchConfig(subpixel=sub))
        assert np.all(np.isfinite(res.disparity_px))
        errors[sub] = res.disparity_px - gt
    inlier = np.abs(errors["none"]) < 3
    medians = {k: float(np.median(np.abs(e[inlier]))) for k, e in errors.items()}
    means = {k: float(np.mean(np.abs(e[inlier]))) for k, e in errors.items()}
    print(f"\nMiddlebury motorcycle, {len(gt)} points, outliers (|err| >= 3 px): "
          f"{1 - inlier.mean():.1%}")
    for k in errors:
        print(f"  {k:9s}  median |err| {medians[k]:.3f} px   mean {means[k]:.3f} px")
    assert 0.05 < 1 - inlier.mean() < 0.30             # a plain window matcher's share
    assert medians["best_poly"] < medians["parabola"] < medians["none"]
    assert medians["none"] > 0.28                       # integer: ~1/4 px expected
    assert medians["best_poly"] < 0.97 * medians["parabola"]


def test_motorcycle_confidence_separates_outliers(motorcycle):
    left, right, pts, gt = motorcycle
    res = match_points(left, right, pts, disparity_range_px=(0, 80), window_px=WIN)
    bad = np.abs(res.disparity_px - gt) >= 3
    # points declared valid must be much cleaner than the rest
    assert bad[res.valid].mean() < 0.5 * bad[~res.valid].mean()
    assert 0.3 < res.valid.mean() < 0.95
    # the edge-of-window reason must not fire on the true range (GT d >= 7)
    assert np.mean(res.reason == "outside_depth_range") < 0.03
