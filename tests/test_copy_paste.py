"""Copy-paste augmentation (`pestloc.learn.copy_paste`): donors, pasting, and the crop sampler's use of it."""

import cv2
import numpy as np
import pytest

from pestloc.learn.copy_paste import PasteConfig, donors_from, paste_larvae


def _body(shape, centre, axes, angle):
    m = np.zeros(shape, np.uint8)
    cv2.ellipse(m, centre, axes, angle, 0, 360, 1, -1)
    return m.astype(bool)


def _leaf(shape, level, bodies, darkness=0.5, seed=0):
    """A flat leaf at `level` with each body at `darkness` of it, a little noise."""
    rng = np.random.default_rng(seed)
    img = np.full(shape, float(level))
    for m in bodies:
        img[m] = level * darkness
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + rng.normal(0, 1.0, shape)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.fixture()
def donor_image():
    shape = (200, 300)
    lone = _body(shape, (70, 60), (40, 6), 30)
    pair_a = _body(shape, (200, 120), (40, 6), 0)
    pair_b = _body(shape, (200, 131), (40, 6), 10)       # within 3 px of pair_a: not a donor
    edge = _body(shape, (295, 40), (30, 5), 90)           # cut by the image border: not a donor
    masks = np.stack([lone, pair_a, pair_b, edge])
    return _leaf(shape, 200, masks, darkness=0.4), masks


def test_donors_are_isolated_whole_larvae(donor_image):
    img, masks = donor_image
    donors = donors_from(img, masks)
    assert len(donors) == 1
    d = donors[0]
    assert d.mask.sum() == masks[0].sum()
    assert abs(d.level - 200) < 3
    assert abs(np.median(d.image[d.mask]) / d.level - 0.4) < 0.05


def test_paste_keeps_relative_darkness_and_occludes_the_larva_below(donor_image):
    img, masks = donor_image
    donors = donors_from(img, masks)
    shape = (256, 256)
    below = _body(shape, (128, 128), (50, 8), 0)
    dest = _leaf(shape, 100, [below], darkness=0.6, seed=1)
    cfg = PasteConfig(max_pasted=1, p_cross=1.0, shadow=(0.0, 0.0))
    out, m = paste_larvae(dest, below[None], donors, np.random.default_rng(5), cfg)
    assert out.shape == dest.shape and out.dtype == np.uint8
    assert m.shape == (2,) + shape
    new = m[1]
    assert new.sum() > 0.6 * donors[0].mask.sum()
    # placed across the larva: some of its pixels are now the pasted one's, and the larva lost exactly those
    assert (new & below).any()
    assert np.array_equal(m[0], below & ~new)
    # the pasted body is 0.4 of the leaf level where it landed (100), not of the donor's leaf (200)
    inner = cv2.erode(new.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert abs(np.median(out[inner]) - 40) < 6
    # outside the pasted body (no shadow asked for) nothing changed
    far = cv2.dilate(new.astype(np.uint8), np.ones((7, 7), np.uint8)) == 0
    assert np.abs(out[far].astype(int) - dest[far]).max() <= 1


def test_paste_shadow_darkens_only_next_to_the_body(donor_image):
    img, masks = donor_image
    donors = donors_from(img, masks)
    dest = np.full((256, 256), 150, np.uint8)
    cfg = PasteConfig(max_pasted=1, p_cross=0.0, shadow=(0.3, 0.3), shadow_offset_px=(6.0, 6.0))
    out, m = paste_larvae(dest, np.zeros((0, 256, 256), bool), donors, np.random.default_rng(2), cfg)
    new = m[-1]
    # 3-7 px from the body, past its soft edge: 150 without a shadow, the shadow's core darker
    near = (cv2.dilate(new.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0) & \
           (cv2.dilate(new.astype(np.uint8), np.ones((7, 7), np.uint8)) == 0)
    far = cv2.dilate(new.astype(np.uint8), np.ones((41, 41), np.uint8)) == 0
    assert out[near].min() < 150 * 0.85
    plain, _ = paste_larvae(dest, np.zeros((0, 256, 256), bool), donors, np.random.default_rng(2),
                            PasteConfig(max_pasted=1, p_cross=0.0, shadow=(0.0, 0.0), shadow_offset_px=(6.0, 6.0)))
    assert plain[near].min() >= 149
    assert (out[far] == 150).all()


def test_paste_is_seeded_and_lands_where_asked(donor_image):
    img, masks = donor_image
    donors = donors_from(img, masks)
    dest = np.full((384, 384), 160, np.uint8)
    none = np.zeros((0, 384, 384), bool)
    cfg = PasteConfig(max_pasted=3)
    a = paste_larvae(dest, none, donors, np.random.default_rng(9), cfg, centre_box=(64, 64, 320, 320))
    b = paste_larvae(dest, none, donors, np.random.default_rng(9), cfg, centre_box=(64, 64, 320, 320))
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    assert 1 <= len(a[1]) <= 3
    one = PasteConfig(max_pasted=1)
    for seed in range(20):
        # centre_box is (x0, y0, x1, y1): the centre lands at x 100, y 250
        _, m = paste_larvae(dest, none, donors, np.random.default_rng(seed), one, centre_box=(100, 250, 101, 251))
        assert len(m) == 1
        ys, xs = np.nonzero(m[0])
        assert abs((ys.min() + ys.max()) / 2 - 250) < 3 and abs((xs.min() + xs.max()) / 2 - 100) < 3


def test_paste_without_donors_changes_nothing():
    dest = np.full((64, 64), 100, np.uint8)
    m = np.zeros((1, 64, 64), bool)
    m[0, 10:20, 10:40] = True
    out, mo = paste_larvae(dest, m, [], np.random.default_rng(0))
    assert out is dest and mo is m


@pytest.mark.parametrize("kwargs", [{"max_pasted": 0}, {"max_pasted": 1.5}, {"p_cross": 1.2}, {"p_cross": True},
                                    {"scale": (1.0, 5.0)}, {"shadow_offset_px": (2.0, 80.0)},
                                    {"scale": (0.0, 1.0)}, {"scale": (1.2, 1.0)}, {"shadow": (0.2, 1.5)},
                                    {"shadow_offset_px": (-1.0, 2.0)}, {"shadow": "dark"}])
def test_paste_config_validation(kwargs):
    with pytest.raises(ValueError):
        PasteConfig(**kwargs)


def test_paste_input_validation(donor_image):
    img, masks = donor_image
    with pytest.raises(ValueError, match="image"):
        donors_from(img.astype(np.float32), masks)
    with pytest.raises(ValueError, match="masks"):
        donors_from(img, masks[:, :10])
    with pytest.raises(ValueError, match="masks"):
        paste_larvae(img, masks[:, :, :5], [], np.random.default_rng(0))


def test_sampler_pastes_only_when_asked(tmp_path):
    pytest.importorskip("torch")    # installed by `make test`
    from pestloc.learn.data import load_coco
    from pestloc.learn.model import ModelConfig
    from pestloc.learn.train import CropSampler, TrainConfig
    from pestloc.synthetic import PRESETS
    from pestloc.synthetic.dataset import write_dataset

    write_dataset(tmp_path, n_scenes=2, seed=11, config=PRESETS["easy"], roi=(1000, 700, 768, 512),
                  n_larvae=3, progress=False, right=False)
    ds = load_coco(tmp_path / "coco_left.json")
    plain = CropSampler(ds, ModelConfig())
    off = CropSampler(ds, ModelConfig(), copy_paste=0.0)
    on = CropSampler(ds, ModelConfig(), copy_paste=1.0, paste_proposal_share=0.0)
    every = CropSampler(ds, ModelConfig(), copy_paste=1.0)
    props = CropSampler(ds, ModelConfig(), copy_paste=0.0, paste_proposal_share=1.0)   # proposal crops only
    assert not off.donors and on.donors and props.donors
    nothing = CropSampler(ds, ModelConfig(), copy_paste=1.0)
    nothing.donors = []
    extra = extra_every = extra_props = 0
    ring = np.ones((9, 9), np.uint8)
    for k in range(len(plain)):
        # explicit 0, and pasting without a donor, draw the crops of a sampler without copy-paste
        xa, ta = plain.crop(k, np.random.default_rng(k))
        for other in (off, nothing):
            xb, tb = other.crop(k, np.random.default_rng(k))
            assert np.array_equal(xa.numpy(), xb.numpy()) and np.array_equal(ta["masks"].numpy(), tb["masks"].numpy())
        xc, tc = on.crop(k, np.random.default_rng(k))
        xp, tp = props.crop(k, np.random.default_rng(k))
        if on.kinds[k] == 1:
            assert np.array_equal(xa.numpy(), xp.numpy())
        else:
            extra_props += len(tp["masks"]) - len(ta["masks"])
        if on.kinds[k] == 0:   # larva crops only: a crop around a proposal keeps teaching what is not a larva
            assert np.array_equal(xa.numpy(), xc.numpy())
            extra_every += len(every.crop(k, np.random.default_rng(k))[1]["masks"]) - len(ta["masks"])
            continue
        extra += len(tc["masks"]) - len(ta["masks"])
        img = xc[0].numpy()
        for m in tc["masks"].numpy().astype(bool):   # through paste, augment and centre crop, masks stay on bodies
            around = (cv2.dilate(m.astype(np.uint8), ring) > 0) & ~tc["masks"].numpy().any(axis=0)
            if m.sum() >= 60 and around.sum() >= 60:
                assert img[m].mean() < img[around].mean() - 0.03, k
    n_larva_crops = int((on.kinds == 1).sum())
    assert n_larva_crops >= 4 and (on.kinds == 0).any()
    assert extra >= n_larva_crops // 2, (extra, n_larva_crops)
    assert extra_every >= int((on.kinds == 0).sum()) // 2, extra_every   # by default proposal crops get larvae too
    assert extra_props >= int((on.kinds == 0).sum()) // 2, extra_props
    for bad in ({"copy_paste": 1.5}, {"copy_paste": True}, {"copy_paste": 0.5, "augment": False}):
        with pytest.raises(ValueError, match="copy_paste"):
            TrainConfig(**bad)
    with pytest.raises(ValueError, match="val_every"):
        TrainConfig(val_every=1.5)
    with pytest.raises(ValueError, match="copy_paste"):
        CropSampler(ds, ModelConfig(), copy_paste=-0.1)
    for bad in ({"paste_proposal_share": 1.5}, {"paste_proposal_share": -0.5}):
        with pytest.raises(ValueError, match="paste_proposal_share"):
            TrainConfig(**bad)
        with pytest.raises(ValueError, match="paste_proposal_share"):
            CropSampler(ds, ModelConfig(), **bad)
    with pytest.raises(ValueError, match="augment"):
        TrainConfig(paste_proposal_share=0.5, augment=False)
