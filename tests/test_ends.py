"""Growing masks cut short past an end where the body goes on (`pestloc.segmentation.ends`)."""

import cv2
import numpy as np
import pytest

from pestloc.segmentation.ends import end_corridor, grow_cut_ends
from pestloc.segmentation.nir import NirConfig
from pestloc.types import Instance


def _capsule(shape, a, b, width):
    m = np.zeros(shape, np.uint8)
    cv2.line(m, a, b, 1, thickness=width)
    return m.astype(bool)


def _scene(shadow_from=None, shade=0.75):
    """A 16 px wide body from x=40 to x=160 on a leaf; from x=`shadow_from` on, leaf and body in shadow."""
    img = np.full((200, 220), 150.0)
    body = _capsule(img.shape, (40, 100), (160, 100), 16)
    img[body] = 60
    if shadow_from is not None:
        img[:, shadow_from:] *= shade
    img = cv2.GaussianBlur(img, (0, 0), 1.5)
    return np.clip(img, 0, 255).astype(np.uint8), body


def _instance(mask):
    ys, xs = np.nonzero(mask)
    return Instance(mask[ys.min():ys.max() + 1, xs.min():xs.max() + 1].copy(), (int(xs.min()), int(ys.min())))


def _full(inst, shape):
    m = np.zeros(shape, bool)
    x, y = inst.offset_xy
    h, w = inst.mask.shape
    m[y:y + h, x:x + w] = inst.mask
    return m


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_a_mask_cut_short_grows_back_along_the_body():
    img, body = _scene()
    cut = body & (np.arange(body.shape[1])[None, :] < 125)      # a fifth of the body lost
    out = _full(grow_cut_ends(img, _instance(cut)), body.shape)
    assert _iou(cut, body) < 0.8 and _iou(out, body) > 0.9
    assert (out & ~body).sum() < 0.05 * body.sum()               # grown along the body, not beside it


def test_a_mask_cut_at_a_shadow_edge_grows_into_the_shadowed_end():
    img, body = _scene(shadow_from=120)
    cut = body & (np.arange(body.shape[1])[None, :] < 118)
    out = _full(grow_cut_ends(img, _instance(cut)), body.shape)
    assert _iou(out, body) > _iou(cut, body) + 0.1
    assert (out & ~body).sum() < 0.08 * body.sum()
    # a deep shadow (leaf there as dark as the lit body): the end test gives no verdict, nothing grows
    img, body = _scene(shadow_from=120, shade=0.45)
    inst = _instance(cut)
    assert grow_cut_ends(img, inst) is inst


def test_whole_bodies_and_plain_leaf_are_left_alone():
    img, body = _scene()
    inst = _instance(body)
    out = grow_cut_ends(img, inst)
    assert out is inst
    dark_past_tip = img.copy()
    dark_past_tip[:, 172:] = 20                                 # soil past the tip: not more body
    out = grow_cut_ends(dark_past_tip, inst)
    assert (_full(out, body.shape) & ~body).sum() < 0.05 * body.sum()


def test_the_corridor_carries_the_axis_on_past_the_chosen_ends():
    path = np.column_stack([np.linspace(40, 160, 121), np.full(121, 100.0)])
    ok = end_corridor((200, 220), path, 8.0, 20, ends=(1,))
    assert ok[100, 175] and not ok[100, 25] and not ok[120, 175]  # past the end, not the start, not beside
    assert ok[100, 188] and not ok[100, 200]                        # up to the reach + a half width
    both = end_corridor((200, 220), path, 8.0, 20)
    assert both[100, 25] and both[100, 175]


def test_growth_settings_are_checked():
    with pytest.raises(ValueError, match="grow_fraction"):
        NirConfig(grow_fraction=1.5)
    with pytest.raises(ValueError, match="grow_reach"):
        NirConfig(grow_reach=0)
