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
    assert (out & cut).sum() == cut.sum()                        # only grown pixels are ever cut back


def test_growth_stays_in_the_corridor_past_the_end():
    img, body = _scene()
    patch = np.zeros(body.shape, bool)
    patch[60:88, 120:175] = True                                 # dark ground beside the lost end
    img[patch & ~body] = 40
    cut = body & (np.arange(body.shape[1])[None, :] < 125)
    out = _full(grow_cut_ends(img, _instance(cut)), body.shape)
    assert _iou(out, body) > 0.85
    assert not (out & patch & ~body).any()


def test_two_larvae_end_to_end_do_not_grow_into_each_other():
    img = np.full((200, 240), 150.0)
    a = _capsule(img.shape, (30, 100), (100, 100), 16)
    b = _capsule(img.shape, (116, 100), (200, 100), 16)          # the tips touch
    a[:, 108:] = False
    b[:, :108] = False
    img[a | b] = 60
    img = np.clip(cv2.GaussianBlur(img, (0, 0), 1.5), 0, 255).astype(np.uint8)
    ia, ib = _instance(a), _instance(b)
    alone = _full(grow_cut_ends(img, ia), a.shape)
    assert (alone & ~a).sum() > 20                               # each tip reads as "the body goes on"
    assert grow_cut_ends(img, ia, others=[ib]) is ia
    assert grow_cut_ends(img, ib, others=[ia]) is ib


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
    with pytest.raises(ValueError, match="`grow_fraction` must"):
        NirConfig(grow_fraction=1.5)
    with pytest.raises(ValueError, match="`grow_reach` must"):
        NirConfig(grow_reach=float("inf"))
    with pytest.raises(ValueError, match="`grow_gate` must"):
        NirConfig(grow_gate=0)
    with pytest.raises(TypeError, match="grow_ends"):
        NirConfig(grow_ends="no")


def test_the_nir_segmenter_grows_its_masks_only_when_asked(monkeypatch):
    """`NirConfig.grow_ends` runs `grow_cut_ends` on every accepted mask, with the others as obstacles."""
    from pestloc.segmentation import ends, nir
    from pestloc.segmentation.base import ScaleHint
    from pestloc.synthetic import PRESETS, default_calibration, make_scene
    cal = default_calibration(rng=0)
    img = make_scene(PRESETS["default"], calib=cal, roi=(800, 500, 1400, 1000), rng=4000, n_larvae=3,
                     right=False).left
    calls = []

    def spy(grey, inst, **kw):
        calls.append((inst, kw))
        return inst
    monkeypatch.setattr(ends, "grow_cut_ends", spy)
    hint = ScaleHint(cal.left.fx, (400.0, 600.0))
    out = nir.NirSegmenter(scale=hint, workers=1).segment(img)    # the spy sees this process's calls only
    assert len(out) >= 2 and len(calls) == len(out)
    assert all(len(kw["others"]) == len(out) - 1 and all(o is not inst for o in kw["others"])
               for inst, kw in calls)
    assert calls[0][1]["reach"] == 1.5 and calls[0][1]["trim"] is not None
    calls.clear()
    nir.NirSegmenter(NirConfig(grow_ends=False), scale=hint, workers=1).segment(img)
    assert not calls
