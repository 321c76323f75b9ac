"""The learned edge refiner: its inputs, where it may change a mask, the shipped net, training and export."""

from __future__ import annotations

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from pestloc.errors import InputError
from pestloc.segmentation.edge_refiner import (BAND_PX, DEFAULT_REFINER, EdgeRefiner, apply_logits,
                                               refine_inputs)
from pestloc.types import Instance


def body_image(shape=(120, 200), body=((40, 60), (160, 64)), width=12, leaf=180, dark=90):
    """A leaf-grey image with one dark diagonal bar; returns the image and the bar's true mask."""
    img = np.full(shape, leaf, np.uint8)
    truth = np.zeros(shape, np.uint8)
    cv2.line(truth, body[0], body[1], 1, width)
    img[truth > 0] = dark
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    return img, truth > 0


def as_instance(mask, score=0.9):
    ys, xs = np.nonzero(mask)
    y0, x0 = ys.min(), xs.min()
    return Instance(mask[y0:ys.max() + 1, x0:xs.max() + 1].copy(), (int(x0), int(y0)), score)


def test_inputs_are_darkness_over_the_body_level_and_a_signed_mask():
    img, truth = body_image()
    prep = refine_inputs(img, as_instance(truth))
    assert prep is not None
    (X0, Y0), x, band, mask = prep
    assert x.shape == (2,) + mask.shape and x.dtype == np.float32
    win_truth = truth[Y0:Y0 + mask.shape[0], X0:X0 + mask.shape[1]]
    assert np.array_equal(mask, win_truth)
    assert set(np.unique(x[1])) == {-1.0, 1.0}
    inner = cv2.erode(win_truth.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert abs(np.median(x[0][inner]) - 1.0) < 0.15          # the body about 1
    assert abs(np.median(x[0][~mask]) - 0.0) < 0.05          # the leaf about 0
    # the band: only pixels near the rim, on both sides
    dist_in = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    dist_out = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5)
    assert band[mask].any() and band[~mask].any()
    assert dist_in[band & mask].max() <= BAND_PX + 1 and dist_out[band & ~mask].max() <= BAND_PX + 1
    assert not band[dist_in > BAND_PX + 1].any()


def test_inputs_are_none_where_there_is_nothing_to_refine():
    img, truth = body_image()
    flat = np.full_like(img, 180)
    assert refine_inputs(flat, as_instance(truth)) is None                  # no darker body
    assert refine_inputs(np.zeros_like(img), as_instance(truth)) is None    # black leaf
    assert refine_inputs(img, Instance(np.zeros((5, 5), bool), (10, 10))) is None


def test_only_the_band_changes_and_one_piece_is_kept():
    mask = np.zeros((40, 60), bool)
    mask[10:30, 10:50] = True
    band = np.zeros_like(mask)
    band[8:12, :] = True
    logit = np.full(mask.shape, 5.0, np.float32)        # the net says "in" everywhere
    new = apply_logits(logit, band, mask)
    assert np.array_equal(new[12:], mask[12:])           # off the band: the input
    assert new[8:12].all()                               # on it: the net
    new = apply_logits(-logit, band, mask)               # ... and "out": band pixels inside the mask go
    assert not new[8:12].any() and np.array_equal(new[12:], mask[12:])
    # of two pieces the net leaves, the one overlapping the input most is kept
    cut = np.zeros_like(mask)
    cut[:, 18:20] = True                                 # a band across the mask, the net says "out"
    new = apply_logits(np.full(mask.shape, -5.0, np.float32), cut, mask)
    assert new[10:30, 20:50].all() and not new[:, :20].any()
    # a piece that does not touch the input is dropped
    band2 = np.zeros_like(mask)
    band2[0:3, 0:3] = True
    assert np.array_equal(apply_logits(logit, band2, mask), mask)
    # the net emptying the mask gives the input back
    assert np.array_equal(apply_logits(np.full(mask.shape, -5.0, np.float32), np.ones_like(mask), mask), mask)


def test_refine_keeps_multi_piece_masks_and_drops_big_changes(monkeypatch):
    """A mask in two pieces (a larva cut by a leaf edge) is left alone; so is a change that is not an edge fix."""
    img, truth = body_image(body=((20, 60), (180, 60)), width=16)
    ref = EdgeRefiner()
    two = truth.copy()
    two[:, 95:103] = False                               # an 8 px gap: two pieces
    inst = as_instance(two)
    out = ref.refine(img, inst)
    assert out.offset_xy == inst.offset_xy and np.array_equal(out.mask, inst.mask)
    # the guard: a net saying "in" everywhere grows the rim by the band on both sides
    monkeypatch.setattr(EdgeRefiner, "logits", lambda self, x: np.full(x.shape[1:], 5.0, np.float32))
    wide = ref.refine(img, as_instance(truth))
    assert wide.area_px > truth.sum()                    # 16 px wide: IoU about 0.8, accepted
    thin_img, thin = body_image(body=((20, 60), (180, 60)), width=4)
    kept = ref.refine(thin_img, as_instance(thin))       # 4 px wide: IoU about 0.5, the input stays
    assert kept.area_px == thin.sum()


def test_refined_masks_do_not_take_a_neighbours_pixels(monkeypatch):
    """Two touching bodies, a net that grows every rim by the band: neither takes the other's input pixels,
    each keeps its own, and each refined instance remembers its input (`Instance.unrefined`)."""
    img = np.full((80, 200), 180, np.uint8)
    a = np.zeros((80, 200), np.uint8)
    b = np.zeros((80, 200), np.uint8)
    cv2.line(a, (20, 40), (99, 40), 1, 14)
    cv2.line(b, (100, 40), (180, 40), 1, 14)
    a[:, 100:] = 0                                        # end to end, touching along a seam
    b[:, :100] = 0
    a, b = a > 0, b > 0
    img[a | b] = 90
    inputs = [as_instance(a), as_instance(b)]
    monkeypatch.setattr(EdgeRefiner, "logits", lambda self, x: np.full(x.shape[1:], 5.0, np.float32))
    ref = EdgeRefiner()
    alone = [ref.refine(img, t) for t in inputs]
    grown = [np.zeros_like(a) for _ in alone]
    for g, t in zip(grown, alone):
        x, y = t.offset_xy
        h, w = t.mask.shape
        g[y:y + h, x:x + w] = t.mask
    assert (grown[0] & b).any() and (grown[1] & a).any()  # one at a time, each grows into the other
    out = ref(img, inputs)
    full = [np.zeros_like(a) for _ in out]
    for f, t in zip(full, out):
        x, y = t.offset_xy
        h, w = t.mask.shape
        f[y:y + h, x:x + w] = t.mask
    assert not (full[0] & b).any() and not (full[1] & a).any()
    assert (full[0] & a).sum() == a.sum() and (full[1] & b).sum() == b.sum()
    assert full[0].sum() > a.sum() and full[1].sum() > b.sum()  # still grown where nobody else is
    assert out[0].unrefined is inputs[0] and out[1].unrefined is inputs[1]


def test_refined_masks_neither_share_gained_pixels_nor_come_apart(monkeypatch):
    """Two bodies 3 px apart both grow into the gap: neither keeps it. A 1 px strip of a neighbour's mask
    2 px off a body would cut the grown rim off in a sliver: the piece on the body is kept, whole."""
    def place(insts, shape):
        out = []
        for t in insts:
            f = np.zeros(shape, bool)
            x, y = t.offset_xy
            h, w = t.mask.shape
            f[y:y + h, x:x + w] = t.mask
            out.append(f)
        return out

    monkeypatch.setattr(EdgeRefiner, "logits", lambda self, x: np.full(x.shape[1:], 5.0, np.float32))
    ref = EdgeRefiner()
    img = np.full((90, 200), 180, np.uint8)
    a = np.zeros(img.shape, bool)
    b = np.zeros(img.shape, bool)
    a[30:44, 20:180] = True
    b[47:61, 20:180] = True                               # a 3 px gap between them
    img[a | b] = 90
    fa, fb = place(ref(img, [as_instance(a), as_instance(b)]), img.shape)
    assert not (fa & fb).any()
    assert fa.sum() > a.sum() and fb.sum() > b.sum()       # grown on their free sides
    strip = np.zeros(img.shape, bool)
    strip[27, 10:190] = True                              # 2 px off a's top edge (row 30)
    fa, _ = place(ref(img, [as_instance(a), as_instance(strip)]), img.shape)
    assert not (fa & strip).any() and (fa & a).sum() == a.sum()
    assert cv2.connectedComponents(fa.astype(np.uint8), connectivity=8)[0] == 2   # one piece


def test_logits_see_the_training_padding_at_the_image_edge():
    """A window cut by the image's edge gets the padding the net was trained on (leaf: 0, mask -1)."""
    img, truth = body_image(body=((0, 60), (120, 60)), width=12)      # runs off the left edge
    ref = EdgeRefiner()
    prep = refine_inputs(img, as_instance(truth))
    (X0, _), x, band, mask = prep
    assert X0 == 0 and mask[:, 0].any()
    lg = ref.logits(x)
    r = 8
    xp = np.zeros((2, x.shape[1] + 2 * r, x.shape[2] + 2 * r), np.float32)
    xp[1] = -1.0
    xp[:, r:-r, r:-r] = x
    raw = ref.session.run(None, {ref.session.get_inputs()[0].name: xp[None]})[0][0, 0, r:-r, r:-r]
    assert np.allclose(lg, raw, atol=1e-5)
    new = apply_logits(lg, band, mask)
    iou = (new & mask).sum() / (new | mask).sum()
    assert iou > 0.8                                      # the true mask in: nearly unchanged


def test_bad_refiner_files_give_clear_errors(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="cannot load edge refiner"):
        EdgeRefiner(bad)
    with pytest.raises(InputError, match="does not exist"):
        EdgeRefiner(tmp_path / "missing.onnx")
    from pestloc.segmentation.maskrcnn import DEFAULT_MODEL
    with pytest.raises(InputError, match="not a pestloc edge refiner"):
        EdgeRefiner(DEFAULT_MODEL)
    with pytest.raises(ValueError, match="min_agreement"):
        EdgeRefiner(DEFAULT_REFINER, min_agreement=1.5)
    from pestloc.segmentation.maskrcnn import MaskRcnnConfig
    with pytest.raises(ValueError, match="edge_refiner"):
        MaskRcnnConfig(edge_refiner="")


def test_shipped_refiner_improves_the_shipped_models_masks():
    """On held-out generator scenes (seeds 7100+), the refined masks fit the true ones better."""
    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.maskrcnn import MaskRcnnConfig, MaskRcnnSegmenter
    from pestloc.synthetic import PRESETS, make_scene

    hint = ScaleHint(2500.0, (400.0, 600.0))
    plain = MaskRcnnSegmenter(config=MaskRcnnConfig(edge_refiner=None), scale=hint)
    refined = MaskRcnnSegmenter(config=MaskRcnnConfig(edge_refiner="shipped"), scale=hint)
    before, after = [], []
    for s in range(7100, 7104):
        sc = make_scene(PRESETS["default"], roi=(768, 512, 1536, 1024), rng=s, n_larvae=4, right=False)
        gt = [sc.left_instances == k for k in np.unique(sc.left_instances)[1:]]
        for found, into in ((plain.segment(sc.left), before), (refined.segment(sc.left), after)):
            for g in gt:
                ious = [(f & g).sum() / (f | g).sum() for f in (i.full_mask(sc.left.shape[:2]) for i in found)]
                if ious and max(ious) >= 0.5:
                    into.append(max(ious))
    assert len(before) >= 10 and abs(len(after) - len(before)) <= 1
    assert np.mean(after) >= np.mean(before) + 0.02, (np.mean(before), np.mean(after))


torch = pytest.importorskip("torch")


def test_a_short_training_run_learns_to_pull_a_grown_rim_back_and_exports_exactly(tmp_path):
    """Masks grown by 2 px: a few hundred steps teach the net the edge; ONNX gives torch's logits."""
    from pestloc.learn.edge_refine import RefinerTrainConfig, _net, export_refiner, train_refiner

    rng = np.random.default_rng(0)
    wins = []
    for k in range(12):
        a = (int(rng.integers(20, 60)), int(rng.integers(20, 100)))
        b = (int(rng.integers(140, 180)), int(rng.integers(20, 100)))
        img, truth = body_image(body=(a, b), width=int(rng.integers(8, 16)))
        img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
        grown = cv2.dilate(truth.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        (X0, Y0), x, band, mask = refine_inputs(img, as_instance(grown))
        h, w = mask.shape
        wins.append({"x": x, "band": band, "target": truth[Y0:Y0 + h, X0:X0 + w], "iou": 0.0, "band_px": BAND_PX})
    net, log = train_refiner(wins[:9], RefinerTrainConfig(iterations=300, batch_size=16, threads=2))
    assert log["windows"] == 9 and log["band_px"] == BAND_PX and log["loss"] < 0.3
    path = export_refiner(net, tmp_path / "r.onnx", log)
    ref = EdgeRefiner(path, threads=1)
    assert ref.info["windows"] == 9
    gains = []
    for wnd in wins[9:]:
        lg = ref.logits(wnd["x"])
        r = 8                                              # the padding `logits` adds, as in training
        xp = np.zeros((1, 2, wnd["x"].shape[1] + 2 * r, wnd["x"].shape[2] + 2 * r), np.float32)
        xp[0, 1] = -1.0
        xp[0, :, r:-r, r:-r] = wnd["x"]
        with torch.no_grad():
            lt = net(torch.from_numpy(xp)).numpy()[0, 0, r:-r, r:-r]
        assert np.abs(lg - lt).max() < 1e-3
        m = wnd["x"][1] > 0
        new = apply_logits(lg, wnd["band"], m)
        iou = lambda u: (u & wnd["target"]).sum() / (u | wnd["target"]).sum()   # noqa: E731
        gains.append(iou(new) - iou(m))
    assert min(gains) > 0.05, gains
    assert sum(p.numel() for p in _net(16).parameters()) < 10_000


def test_train_refiner_command(tmp_path, capsys):
    from pestloc.cli import main

    data = tmp_path / "d"
    assert main(["synth", "--out", str(data), "--scenes", "2", "--seed", "7200", "--roi", "768", "512",
                 "1536", "1024", "--left-only"]) == 0
    out = tmp_path / "r.onnx"
    assert main(["train-refiner", str(data), "--out", str(out), "--iterations", "20", "--threads", "2"]) == 0
    assert out.is_file() and out.with_suffix(".json").is_file()
    info = EdgeRefiner(out).info
    assert info["config"]["iterations"] == 20 and info["band_px"] == BAND_PX and info["windows"] >= 2
    capsys.readouterr()
    assert main(["train-refiner", str(data), "--out", str(out), "--band-px", "0"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error:") and "--band-px" in err[-1]
    assert main(["train-refiner", str(tmp_path / "nowhere"), "--out", str(out)]) != 0
    assert "not found" in capsys.readouterr().err
    assert main(["train-refiner", str(data), "--out", str(tmp_path / "r.json")]) != 0
    assert ".onnx" in capsys.readouterr().err
    assert main(["train-refiner", str(data), "--out", str(out), "--seed", "-1"]) != 0
    assert "seed" in capsys.readouterr().err


def test_the_shipped_refiner_also_fits_nir_masks_better():
    """`NirConfig(edge_refiner="shipped")`: the same detections, rims closer to the truth (seeds 7100+)."""
    from pestloc.segmentation.nir import NirConfig, NirSegmenter
    from pestloc.segmentation.base import ScaleHint
    from pestloc.synthetic import PRESETS, make_scene

    with pytest.raises(ValueError, match="edge_refiner"):
        NirConfig(edge_refiner="")
    hint = ScaleHint(2500.0, (400.0, 600.0))
    plain, refined = NirSegmenter(scale=hint), NirSegmenter(NirConfig(edge_refiner="shipped"), scale=hint)
    before, after = [], []
    for s in range(7100, 7104):
        sc = make_scene(PRESETS["default"], roi=(768, 512, 1536, 1024), rng=s, n_larvae=4, right=False)
        gt = [sc.left_instances == k for k in np.unique(sc.left_instances)[1:]]
        a, b = plain.segment(sc.left), refined.segment(sc.left)
        assert len(a) == len(b) and [t.score for t in a] == [t.score for t in b]
        for t, u in zip(a, b):
            fa, fb = t.full_mask(sc.left.shape[:2]), u.full_mask(sc.left.shape[:2])
            ious = [((fa & g).sum() / (fa | g).sum(), (fb & g).sum() / (fb | g).sum()) for g in gt]
            k = int(np.argmax([x[0] for x in ious]))
            if ious[k][0] >= 0.5:
                before.append(ious[k][0])
                after.append(ious[k][1])
    assert len(before) >= 6
    assert np.mean(after) >= np.mean(before) + 0.01, (np.mean(before), np.mean(after))
