"""The cast-shadow trim of `nir` masks (segmentation/shadow.py) on drawn lit cylinders."""

import cv2
import numpy as np
import pytest

from pestloc.segmentation.shadow import ShadowTrimConfig, trim_cast_shadow


def _capsule(shape, a_xy, b_xy, radius):
    """Distance of each pixel to the segment a-b, and the capsule of `radius` around it."""
    yy, xx = np.mgrid[:shape[0], :shape[1]].astype(float)
    a, b = np.asarray(a_xy, float), np.asarray(b_xy, float)
    ab = b - a
    t = np.clip(((xx - a[0]) * ab[0] + (yy - a[1]) * ab[1]) / (ab @ ab), 0, 1)
    dist = np.hypot(xx - (a[0] + t * ab[0]), yy - (a[1] + t * ab[1]))
    return dist, dist <= radius


def _scene(shadow_xy=(0.0, 0.0), shape=(90, 160), a=(30, 40), b=(130, 52), radius=8.0):
    """Darkness of a lit cylinder (rims 0.85, back 0.55) with its cast shadow (0.65) offset by `shadow_xy`.

    Returns the blurred darkness, the thresholded mask (body + shadow) and the true body.
    """
    dist, body = _capsule(shape, a, b, radius)
    sa, sb = np.add(a, shadow_xy), np.add(b, shadow_xy)
    _, shadow = _capsule(shape, sa, sb, radius)
    d = np.zeros(shape)
    d[shadow] = 0.65
    d[body] = 0.85 - 0.3 * np.sqrt(1 - (dist[body] / radius) ** 2)
    d = cv2.GaussianBlur(d.astype(np.float32), (0, 0), 1.0)
    return d, d > 0.3, body


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_side_shadow_is_cut_to_the_body():
    d, mask, body = _scene(shadow_xy=(-2.0, 9.0))            # beside the body, a little past the first end
    out, info = trim_cast_shadow(mask, d)
    assert _iou(mask, body) < 0.75
    assert info.side != 0 and info.side_px > 300
    assert _iou(out, body) > 0.92, _iou(out, body)


def test_end_shadow_is_cut_back_with_a_round_cap():
    ab = np.subtract((130, 52), (30, 40))
    v = 9.0 * ab / np.linalg.norm(ab)                        # along the body, past the second end
    d, mask, body = _scene(shadow_xy=v)
    out, info = trim_cast_shadow(mask, d)
    assert info.side == 0 and info.end is not None
    assert abs(info.end_cut_px - 9.0) <= 2.0, info
    assert max(info.overhang_px) == pytest.approx(info.end_cut_px, abs=0.01) and min(info.overhang_px) < 1.6
    assert np.nonzero(mask & ~out)[1].min() > 125               # only past the second end
    assert _iou(mask, body) < 0.92 < _iou(out, body)
    # the cut end stays round: the last columns of the body taper
    cols = np.flatnonzero(out.any(axis=0))
    assert out[:, cols[-1]].sum() < 0.5 * out[:, cols[len(cols) // 2]].sum()


def test_oblique_shadow_cut_on_side_and_end():
    d, mask, body = _scene(shadow_xy=(7.0, 7.0))
    out, info = trim_cast_shadow(mask, d)
    assert info.side != 0
    assert _iou(out, body) > _iou(mask, body) + 0.1
    assert _iou(out, body) > 0.9


def test_no_shadow_leaves_the_mask_alone():
    d, mask, body = _scene()
    out, info = trim_cast_shadow(mask, d)
    assert info.side == 0 and info.end is None
    assert np.array_equal(out, mask)


def test_both_ends_overhanging_is_not_a_shadow():
    # the same plateau past both ends cannot come from one light: leave the ends
    dist, body = _capsule((90, 200), (40, 45), (160, 45), 8.0)
    _, longer = _capsule((90, 200), (30, 45), (170, 45), 8.0)
    d = np.where(longer, 0.65, 0.0)
    d[body] = 0.85 - 0.3 * np.sqrt(1 - (dist[body] / 8.0) ** 2)
    d = cv2.GaussianBlur(d.astype(np.float32), (0, 0), 1.0)
    out, info = trim_cast_shadow(d > 0.3, d)
    assert info.end is None
    assert np.array_equal(out, d > 0.3)


def test_end_on_the_border_is_not_cut():
    # the body runs off the window's right edge (a larva cut by the image): that end is not a shadow
    ab = np.subtract((150, 52), (30, 40))
    d, mask, _ = _scene(shadow_xy=8.0 * ab / np.linalg.norm(ab), shape=(90, 150), b=(150, 52))
    _, info = trim_cast_shadow(mask, d)
    assert info.end is None


def test_curled_mask_left_alone():
    yy, xx = np.mgrid[:80, :80]
    r = np.hypot(xx - 40, yy - 40)
    ring = (r > 12) & (r < 24) & ~((xx > 40) & (np.abs(yy - 40) < 4))   # a C, nearly closed
    d = np.where(ring, 0.7, 0.0).astype(np.float32)
    out, info = trim_cast_shadow(ring, d)
    assert info == type(info)() and np.array_equal(out, ring)


def test_inputs_validated():
    d, mask, _ = _scene()
    with pytest.raises(ValueError, match="one shape"):
        trim_cast_shadow(mask, d[:-1])
    with pytest.raises(ValueError, match="peak_prominence"):
        ShadowTrimConfig(peak_prominence=0)
    with pytest.raises(ValueError, match="max_end_cut"):
        ShadowTrimConfig(max_end_cut=float("nan"))
    out, info = trim_cast_shadow(np.zeros((10, 10), bool), np.zeros((10, 10)))
    assert not out.any() and info.side == 0
