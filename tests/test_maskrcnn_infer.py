"""The crop-based learned segmenter without a network: proposals, crop layout, mask pasting, merging."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from pestloc.errors import InputError
from pestloc.learn.crops import CropLayout, ProposalConfig, layout_crops, merge_crops, pad_crop, propose
from pestloc.segmentation import get as get_segmenter
from pestloc.segmentation.base import ScaleHint
from pestloc.segmentation.maskrcnn import MaskRcnnConfig, MaskRcnnSegmenter

SCALE = ScaleHint(focal_px=2500.0)
F1_FLOOR = 0.85  # measured 0.936 (22 of 24 larvae, 1 false positive) with the shipped model (session 8's: 0.957)


def bar_image(x0=300, x1=460, y0=200, y1=214, shape=(480, 800)):
    img = np.full(shape, 170, np.uint8)
    img[y0:y1, x0:x1] = 70
    return img


def test_propose_finds_a_dark_bar_and_ignores_flat_leaves():
    img = bar_image()
    boxes = propose(img, ProposalConfig(scale=SCALE))
    assert boxes.shape == (1, 4)
    x0, y0, x1, y1 = boxes[0]
    assert x0 <= 300 and y0 <= 200 and x1 >= 460 and y1 >= 214
    assert x1 - x0 < 180 and y1 - y0 < 30
    assert propose(np.full((480, 800), 170, np.uint8), ProposalConfig(scale=SCALE)).shape == (0, 4)


def test_a_bar_joined_to_faint_soil_is_still_proposed():
    # Soil's texture is faintly dark everywhere against its own closing, so a larva lying half on
    # it joins one huge region whose clearly dark share is far below the floor: without the core
    # rescue nothing is proposed there (the held-out misses that lay across a leaf edge).
    rng = np.random.default_rng(0)
    img = bar_image()
    soil = cv2.GaussianBlur(rng.normal(0, 1, (480, 360)), (0, 0), 2.0)
    img[:, :360] = np.clip(80 + 8 * soil / soil.std(), 0, 255).astype(np.uint8)
    img[200:214, 300:460] = 70
    assert propose(img, ProposalConfig(scale=SCALE, rescue_cores=False)).shape == (0, 4)
    boxes = propose(img, ProposalConfig(scale=SCALE))
    # the bar's part on the leaf (x >= 360; its part on the soil is no darker than the soil), not
    # the soil around it; the crop's margin then shows the network the rest
    on_bar = [b for b in boxes.tolist() if b[0] <= 362 and b[2] >= 460 and b[1] <= 200 and b[3] >= 214]
    assert len(on_bar) == 1 and on_bar[0][3] - on_bar[0][1] < 30


@pytest.mark.parametrize("detect_scale", [0.5, 1.0])
def test_core_rescue_needs_a_big_faint_region(detect_scale):
    # A faint square with a dark core: rescued only when the square is at least rescue_min_area_mm2
    # (at the far depth's scale, as the other floors), whatever the detection scale.
    f, z1 = SCALE.focal_px, SCALE.depth_range_mm[1]
    floor_mm2 = 250.0
    side_px = np.sqrt(floor_mm2) * f / z1                 # full-resolution side of a 250 mm^2 square
    rng = np.random.default_rng(1)
    for k, rescued in ((0.8, False), (1.6, True)):
        s = int(round(k * side_px))
        img = np.full((480, 800), 170, np.uint8)
        soil = cv2.GaussianBlur(rng.normal(0, 1, (s, s)), (0, 0), 2.0)
        img[100:100 + s, 100:100 + s] = np.clip(80 + 8 * soil / soil.std(), 0, 255).astype(np.uint8)
        img[100 + s // 2 - 2:100 + s // 2 + 2, 100 + s // 2 - 15:100 + s // 2 + 15] = 30   # a 4 x 30 px core
        cfg = ProposalConfig(scale=SCALE, detect_scale=detect_scale, rescue_min_area_mm2=floor_mm2)
        assert propose(img, replace(cfg, rescue_cores=False)).shape == (0, 4)
        assert propose(img, cfg).shape == ((1, 4) if rescued else (0, 4)), (k, detect_scale)


def test_layout_covers_every_box_with_margin_and_tiles_big_ones():
    lay = CropLayout()
    boxes = np.array([[10, 10, 60, 30], [500, 300, 1300, 340], [20, 12, 50, 28]])
    crops = layout_crops(boxes, (1600, 1000), lay)
    for x0, y0, x1, y1 in boxes:
        # each box lies inside the union of crops
        cover = np.zeros((1000, 1600), bool)
        for c in crops:
            cover[c[1]:c[3], c[0]:c[2]] = True
        assert cover[y0:y1, x0:x1].all()
    sides = np.concatenate([crops[:, 2] - crops[:, 0], crops[:, 3] - crops[:, 1]])
    assert sides.max() <= lay.max_side_px and (sides % lay.multiple_px == 0).all()
    assert len(crops) >= 4                      # the 800 px long box needs several tiles
    assert sum(1 for c in crops if c[0] < 100) == 1   # the small box inside the first crop gets none


def test_merged_crops_hold_every_crop_and_cost_less():
    rng = np.random.default_rng(3)
    W, H = 1200, 900
    xy = rng.integers(0, [W - 200, H - 200], size=(40, 2))
    boxes = np.concatenate([xy, xy + rng.integers(8, 200, size=(40, 2))], axis=1)
    crops = layout_crops(boxes, (W, H))
    merged = merge_crops(crops, (W, H), gap_px=32, multiple_px=32, max_side_px=480)

    def cost(c):
        return int(((c[:, 2] - c[:, 0] + 32) * (c[:, 3] - c[:, 1] + 32)).sum())

    assert 0 < len(merged) < len(crops) and cost(merged) < cost(crops)
    for c in crops:   # every crop lies whole inside one merged crop: the network sees all it saw
        assert any(m[0] <= c[0] and m[1] <= c[1] and c[2] <= m[2] and c[3] <= m[3] for m in merged)
    sides = np.concatenate([merged[:, 2] - merged[:, 0], merged[:, 3] - merged[:, 1]])
    assert (sides % 32 == 0).all() and sides.max() <= 480
    assert (merged[:, :2] >= 0).all() and (merged[:, 2] <= W).all() and (merged[:, 3] <= H).all()
    # far-apart crops stay apart; a single crop is returned as is
    apart = np.array([[0, 0, 96, 96], [600, 600, 696, 696]])
    assert merge_crops(apart, (W, H)).tolist() == apart.tolist()
    assert merge_crops(apart[:1], (W, H)).tolist() == apart[:1].tolist()


def test_merged_crops_give_the_same_instance():
    img = bar_image(x0=100, x1=640, y0=200, y1=214, shape=(480, 1000))
    on = MaskRcnnSegmenter(runner=BarRunner(), scale=SCALE, config=MaskRcnnConfig(refine=False, min_texture=0.0, merge_crops=True))
    off = MaskRcnnSegmenter(runner=BarRunner(), scale=SCALE, config=MaskRcnnConfig(refine=False, min_texture=0.0))
    a, b = on.segment(img), off.segment(img)
    assert len(a) == len(b) == 1
    assert on.last_stats["crops"] < off.last_stats["crops"]
    fa, fb = a[0].full_mask(img.shape), b[0].full_mask(img.shape)
    assert (fa & fb).sum() / (fa | fb).sum() > 0.97


def test_pad_crop_pads_to_multiples():
    img = np.arange(100 * 90, dtype=np.uint32).reshape(100, 90).astype(np.uint8)
    p = pad_crop(img, np.array([5, 7, 75, 100]), 32)
    assert p.shape == (96, 96)
    assert np.array_equal(p[:93, :70], img[7:100, 5:75])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mosaic_keeps_crops_apart_and_smaller_than_shelf_packing(seed):
    from pestloc.segmentation.maskrcnn import _pack
    rng = np.random.default_rng(seed)
    H, W = 2048, 3072
    grey = rng.integers(0, 255, (H, W), dtype=np.uint8)
    n, gap, q = 60, 32, 32
    wh = rng.choice(np.arange(96, 321, 32), size=(n, 2))
    xy = np.stack([rng.integers(0, W - 320, n), rng.integers(0, H - 320, n)], axis=1)
    crops = np.concatenate([xy, xy + wh], axis=1)
    places, canvas = _pack(grey, crops, q, gap, 1024)
    assert canvas.shape[0] % q == 0 and canvas.shape[1] % q == 0
    rects = [(px, py, px + int(w), py + int(h)) for (px, py), (w, h) in zip(places, wh)]
    for (x0, y0, x1, y1), c in zip(rects, crops):
        assert x0 >= gap and y0 >= gap and x1 + gap <= canvas.shape[1] and y1 + gap <= canvas.shape[0]
        assert np.array_equal(canvas[y0:y1, x0:x1], grey[c[1]:c[3], c[0]:c[2]])
    for i in range(n):                      # every pair at least `gap` apart along x or along y
        for j in range(i + 1, n):
            a, b = rects[i], rects[j]
            assert b[0] - a[2] >= gap or a[0] - b[2] >= gap or b[1] - a[3] >= gap or a[1] - b[3] >= gap
    # shelf packing (the previous layout) at width 1024: rows of crops, tallest first
    x, y, row = gap, gap, 0
    for w, h in sorted(wh.tolist(), key=lambda s: -s[1]):
        if x + w + gap > 1024:
            x, y, row = gap, y + row + gap, 0
        x, row = x + w + gap, max(row, h)
    shelf = 1024 * -(-(y + row + gap) // q) * q
    assert canvas.size < 0.95 * shelf          # 0.79-0.83 on the crops of `pestloc bench`'s frames

def roi_sample(mask, box, M):
    """What torchvision's mask targets hold: `mask` sampled at the M x M cell centres of `box`
    in pixel-index coordinates (roi_align, aligned=False, one sample per cell)."""
    import cv2
    b0, b1, b2, b3 = box
    u = b0 + (np.arange(M) + 0.5) * (b2 - b0) / M
    v = b1 + (np.arange(M) + 0.5) * (b3 - b1) / M
    mx, my = np.meshgrid(u.astype(np.float32), v.astype(np.float32))
    return cv2.remap(mask.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


class BarRunner:
    """A fake network: one detection per dark connected region, with the masks torchvision learns."""

    def __init__(self, M=56):
        self.M = M
        self.calls = 0

    def __call__(self, crop):
        import cv2
        self.calls += 1
        dark = crop[0, 0] < 120
        n, lab, st, _ = cv2.connectedComponentsWithStats(dark.astype(np.uint8))
        boxes = np.array([[x, y, x + w, y + h] for x, y, w, h, _ in st[1:]], np.float32).reshape(-1, 4)
        masks = np.array([roi_sample(lab == k + 1, b, self.M) for k, b in enumerate(boxes)], np.float32)
        return boxes, np.full(len(boxes), 0.9, np.float32), masks.reshape(-1, self.M, self.M)


@pytest.mark.parametrize("refine", [False, True])
def test_segmenter_pastes_masks_at_the_right_place(refine):
    img = bar_image()
    seg = MaskRcnnSegmenter(runner=BarRunner(), scale=SCALE, config=MaskRcnnConfig(refine=refine, min_texture=0.0))
    out = seg.segment(img)
    assert len(out) == 1
    full, truth = out[0].full_mask(img.shape[:2]), img < 120
    iou = (full & truth).sum() / (full | truth).sum()
    assert iou > 0.97
    assert seg.last_stats["crops"] == 1 and seg.runner.calls == 1


def test_a_smooth_dark_bar_is_dropped_and_a_banded_body_kept():
    """The texture floor: a vein is dark but flat, a larva's segments band it (`body_texture`)."""
    import cv2
    from pestloc.segmentation.maskrcnn import body_texture
    rng = np.random.default_rng(0)
    smooth = bar_image(y0=196, y1=214).astype(np.float32)
    banded = smooth.copy()
    banded[196:214, 300:460] += 25 * np.sign(np.sin(2 * np.pi * np.arange(160) / 9.0))[None, :]  # segments
    imgs = {}
    for k, v in (("smooth", smooth), ("banded", banded)):     # soft edges (optics) and sensor noise
        v = cv2.GaussianBlur(v, (0, 0), 1.5) + rng.normal(0, 1.5, v.shape).astype(np.float32)
        imgs[k] = np.clip(v, 0, 255).astype(np.uint8)
    det = {"mask": np.ones((18, 160), bool), "offset": (300, 196)}
    tex = {k: body_texture(im, det) for k, im in imgs.items()}
    floor = MaskRcnnConfig().min_texture                      # real dark veins 0.028-0.033, larvae >= 0.041
    assert tex["smooth"] < floor - 0.002 and tex["banded"] > floor + 0.02, tex
    for k, im in imgs.items():
        seg = MaskRcnnSegmenter(runner=BarRunner(), scale=SCALE, config=MaskRcnnConfig(refine=False))
        out = seg.segment(im)
        assert len(out) == (k == "banded"), k
        assert seg.last_stats["smooth_dropped"] == (k == "smooth")
        off = MaskRcnnSegmenter(runner=BarRunner(), scale=SCALE, config=MaskRcnnConfig(refine=False, min_texture=0.0))
        assert len(off.segment(im)) == 1


def test_ranked_detections_keep_low_scores_and_leave_the_output_unchanged():
    class TwoScores(BarRunner):
        def __call__(self, crop):
            boxes, scores, masks = super().__call__(crop)
            wide = (boxes[:, 2] - boxes[:, 0]) > 120
            return boxes, np.where(wide, 0.95, 0.5).astype(np.float32), masks
    img = bar_image()
    img[300:314, 300:380] = 70                            # a second, shorter bar: the low score
    cfg = MaskRcnnConfig(refine=False, min_texture=0.0, score_threshold=0.9)
    plain = MaskRcnnSegmenter(runner=TwoScores(), scale=SCALE, config=cfg)
    ranked = MaskRcnnSegmenter(runner=TwoScores(), scale=SCALE, config=cfg, keep_ranked=True)
    a, b = plain.segment(img), ranked.segment(img)
    assert [(i.offset_xy, i.score) for i in a] == [(i.offset_xy, i.score) for i in b]
    assert [np.array_equal(i.mask, j.mask) for i, j in zip(a, b)] == [True] * len(a)
    assert plain.last_ranked == [] and len(a) >= 1
    assert len(ranked.last_ranked) > len(b) and min(i.score for i in ranked.last_ranked) < 0.9
    # cut at the operating threshold, the ranked list is the output
    top = [i for i in ranked.last_ranked if i.score >= cfg.score_threshold]
    assert [(i.offset_xy, i.score) for i in top] == [(i.offset_xy, i.score) for i in b]
    assert all(np.array_equal(i.mask, j.mask) for i, j in zip(top, b))
    ranked.keep_ranked = False                            # never stale: reset on every call
    ranked.segment(img)
    assert ranked.last_ranked == []


@pytest.mark.parametrize("length", [450, 540, 600, 800])
def test_a_long_body_cut_by_several_crops_is_one_instance(length):
    img = bar_image(x0=100, x1=100 + length, y0=200, y1=214, shape=(480, 1000))
    seg = MaskRcnnSegmenter(runner=BarRunner(), scale=SCALE, config=MaskRcnnConfig(refine=False, min_texture=0.0))
    out = seg.segment(img)
    assert seg.last_stats["crops"] >= 2 and seg.runner.calls == 1   # one mosaic, one network call
    assert len(out) == 1
    assert out[0].mask.sum() >= 0.97 * length * 14


def test_a_thin_diagonal_body_pastes_back_onto_itself():
    """Paste geometry on the hard case: a 6 px wide anti-diagonal body (its box is mostly empty)."""
    import cv2
    img = np.full((400, 400), 170, np.uint8)
    cv2.line(img, (300, 60), (90, 280), 70, 6)
    seg = MaskRcnnSegmenter(runner=BarRunner(), scale=SCALE, config=MaskRcnnConfig(refine=False, min_texture=0.0))
    out = seg.segment(img)
    assert len(out) == 1
    full, truth = out[0].full_mask(img.shape[:2]), img < 120
    # measured 0.893 (the 56x56 grid over a 210x220 box is 3.8 px a cell); half a pixel off gave 0.731
    assert (full & truth).sum() / (full | truth).sum() > 0.85


class ShortBoxRunner(BarRunner):
    """Like `BarRunner`, but every box stops `short` px before the body's right end (a box regressed
    too short), and so does its mask."""

    def __init__(self, short, M=56):
        super().__init__(M)
        self.short = short

    def __call__(self, crop):
        import cv2
        self.calls += 1
        dark = crop[0, 0] < 120
        n, lab, st, _ = cv2.connectedComponentsWithStats(dark.astype(np.uint8))
        boxes = np.array([[x, y, x + w - self.short, y + h] for x, y, w, h, _ in st[1:]], np.float32).reshape(-1, 4)
        masks = np.array([roi_sample(lab == k + 1, b, self.M) for k, b in enumerate(boxes)], np.float32)
        return boxes, np.full(len(boxes), 0.9, np.float32), masks.reshape(-1, self.M, self.M)


def test_a_mask_cut_by_a_short_box_grows_back_to_the_body_end():
    img = bar_image()
    truth = img < 120
    ious = {}
    for extend in (False, True):
        seg = MaskRcnnSegmenter(runner=ShortBoxRunner(10), scale=SCALE,
                                config=MaskRcnnConfig(refine=False, min_texture=0.0, extend_cut_ends=extend))
        out = seg.segment(img)
        assert len(out) == 1
        full = out[0].full_mask(img.shape[:2])
        ious[extend] = (full & truth).sum() / (full | truth).sum()
        if extend:
            assert np.flatnonzero(full.any(axis=0))[-1] >= np.flatnonzero(truth.any(axis=0))[-1] - 1
    assert ious[False] < 0.95 and ious[True] > 0.99, ious      # measured 0.944 and 0.999


class BandRunner(BarRunner):
    """One detection: the dark rows of a horizontal body (rows holding a run longer than 60 px),
    its box stopping `short` px before the body's right end, as does its mask."""

    def __init__(self, short, M=56):
        super().__init__(M)
        self.short = short

    def __call__(self, crop):
        import cv2
        self.calls += 1
        dark = crop[0, 0] < 120
        body = dark & (dark.sum(axis=1) > 60)[:, None]
        x, y, w, h = cv2.boundingRect(body.astype(np.uint8))
        box = np.array([[x, y, x + w - self.short, y + h]], np.float32)
        return box, np.full(1, 0.9, np.float32), roi_sample(body, box[0], self.M)[None]


def test_a_grown_end_does_not_run_into_a_neighbour_beside_it():
    """A body whose cut end meets a second larva lying across it (a T): the growth continues the body
    along its axis (`extend_corridor`) and stays out of the neighbour."""
    img = bar_image(x0=100, x1=300, y0=200, y1=214, shape=(480, 640))
    img[150:280, 302:316] = img.min()                   # the neighbour, across the body's end
    band = np.zeros(img.shape[:2], bool)
    band[198:217, :] = True                             # the body's rows (+- a pixel or two)
    out = {}
    for corridor in (False, True):
        seg = MaskRcnnSegmenter(runner=BandRunner(12), scale=SCALE,
                                config=MaskRcnnConfig(refine=False, min_texture=0.0, extend_corridor=corridor))
        found = seg.segment(img)
        assert len(found) == 1
        out[corridor] = found[0].full_mask(img.shape[:2])
    assert (out[False] & ~band).sum() > 100             # grown into the neighbour's rows
    assert (out[True] & ~band).sum() <= 10
    assert np.flatnonzero(out[True].any(axis=0))[-1] >= 296  # and still grown back towards the end


def test_registry_and_bad_model_files(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="cannot load model"):
        get_segmenter("maskrcnn", model=bad)
    with pytest.raises(InputError, match="does not exist"):
        get_segmenter("maskrcnn", model=tmp_path / "missing.onnx")


def test_config_validation():
    with pytest.raises(ValueError, match="score_threshold"):
        MaskRcnnConfig(score_threshold=1.5)
    with pytest.raises(ValueError, match="margin_px"):
        CropLayout(margin_px=200)
    with pytest.raises(ValueError, match="extend_reach"):
        MaskRcnnConfig(extend_reach=0)
    with pytest.raises(ValueError, match="rescue_darkness"):
        ProposalConfig(rescue_darkness=0.1)          # not above min_darkness: the cores would be the region
    with pytest.raises(ValueError, match="rescue_min_area_mm2"):
        ProposalConfig(rescue_min_area_mm2=-1.0)


def test_shipped_model_segments_generated_larvae():
    """The packaged ONNX model on held-out default scenes (seeds 7100+, 4 larvae each): real thresholds."""
    from pestloc.synthetic import PRESETS, make_scene

    seg = get_segmenter("maskrcnn")
    assert seg.model_info.get("score_threshold") and seg.model_info.get("val", {}).get("AP50")
    tp = fp = fn = 0
    for s in range(7100, 7106):
        sc = make_scene(PRESETS["default"], roi=(768, 512, 1536, 1024), rng=s, n_larvae=4, right=False)
        found = seg.segment(sc.left)
        gt = [sc.left_instances == k for k in np.unique(sc.left_instances)[1:]]
        used = set()
        for inst in found:
            full = inst.full_mask(sc.left.shape[:2])
            ious = [(full & g).sum() / (full | g).sum() if k not in used else 0.0 for k, g in enumerate(gt)]
            k = int(np.argmax(ious)) if ious else -1
            if k >= 0 and ious[k] >= 0.5:
                used.add(k)
                tp += 1
            else:
                fp += 1
        fn += len(gt) - len(used)
    f1 = 2 * tp / (2 * tp + fp + fn)
    assert f1 >= F1_FLOOR, (tp, fp, fn)
