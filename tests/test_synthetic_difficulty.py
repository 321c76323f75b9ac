"""The difficulty presets are hard enough: a plain Otsu baseline must fail often enough on them."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pestloc.synthetic import PRESETS, make_scene

ROI = (1260, 810, 512, 384)
SEEDS = range(100, 118)


def otsu_baseline(image: np.ndarray, *, min_area_px: int = 30, max_area_px: int = 20000) -> list[np.ndarray]:
    """Otsu threshold (dark = foreground) + 8-connected components + an area filter."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    _, fg = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    return [lab == i for i in range(1, n) if min_area_px <= stats[i, cv2.CC_STAT_AREA] <= max_area_px]


def match_counts(pred: list[np.ndarray], instances: np.ndarray, iou_min: float = 0.5) -> tuple[int, int, int]:
    """One-to-one greedy matching by mask IoU >= iou_min: (tp, fp, fn)."""
    gts = [instances == k for k in np.unique(instances) if k > 0]
    cand = []
    for i, g in enumerate(gts):
        for j, p in enumerate(pred):
            inter = np.count_nonzero(g & p)
            if inter:
                iou = inter / np.count_nonzero(g | p)
                if iou >= iou_min:
                    cand.append((iou, i, j))
    used_g, used_p = set(), set()
    for _iou, i, j in sorted(cand, reverse=True):
        if i not in used_g and j not in used_p:
            used_g.add(i)
            used_p.add(j)
    tp = len(used_g)
    return tp, len(pred) - tp, len(gts) - tp


def test_matching_helper():
    inst = np.zeros((20, 30), np.uint16)
    inst[2:8, 3:12] = 1
    inst[12:18, 15:28] = 2
    exact = [inst == 1, inst == 2]
    assert match_counts(exact, inst) == (2, 0, 0)
    half = np.zeros_like(inst, bool)
    half[2:8, 3:6] = True        # IoU 1/3 with larva 1
    assert match_counts([half, inst == 2, inst == 2], inst) == (1, 2, 1)


def _f1(name: str) -> float:
    tp = fp = fn = 0
    for seed in SEEDS:
        s = make_scene(PRESETS[name], roi=ROI, rng=seed, right=False)
        a, b, c = match_counts(otsu_baseline(s.left), s.left_instances)
        tp, fp, fn = tp + a, fp + b, fn + c
    assert tp + fn >= 25  # enough larvae to measure
    return 2 * tp / max(2 * tp + fp + fn, 1)


@pytest.mark.parametrize("name, ceiling", [("default", 0.95), ("hard", 0.85)])
def test_otsu_baseline_f1_is_capped(name, ceiling):
    f1 = _f1(name)
    print(f"Otsu baseline F1 on {name}: {f1:.3f}")
    assert f1 <= ceiling
