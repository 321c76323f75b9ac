"""Datasets for the learned segmenter: LabelMe -> COCO, load_coco, split by source, augmentation, CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from pestloc import io
from pestloc.cli import main
from pestloc.errors import InputError
from pestloc.evaluation import decode_rle
from pestloc.learn.augment import AugmentConfig, augment, random_affine
from pestloc.learn.data import (CocoDataset, Sample, boxes_from_masks, labelme_to_coco, load_coco, merge_datasets,
                                source_key, split_by_source, write_coco)

LABELME = Path(__file__).parent / "data" / "labelme"


def _shoelace(flat):
    x, y = np.asarray(flat[0::2]), np.asarray(flat[1::2])
    return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    from pestloc.synthetic.dataset import write_dataset
    root = tmp_path_factory.mktemp("gen")
    dirs = write_dataset(root, n_scenes=3, seed=3, roi=(1024, 768, 384, 256), n_larvae=3, progress=False)
    return root, dirs


@pytest.fixture
def converted(tmp_path):
    out = tmp_path / "coco" / "labelme.json"
    return labelme_to_coco(LABELME, out=out), out


# ---------------------------------------------------------------- LabelMe
def test_labelme_counts_areas_and_skips(converted):
    coco, out = converted
    assert out.is_file() and json.loads(out.read_text()) == coco
    assert [Path(i["file_name"]).name for i in coco["images"]] == ["img01.png", "img01_rot90.png", "img02.png"]
    per_image = [sum(a["image_id"] == i["id"] for a in coco["annotations"]) for i in coco["images"]]
    assert per_image == [3, 2, 2]  # circle, point, linestrip and the 'leaf' polygon are not instances
    assert coco["info"]["skipped_shapes"] == {"circle": 1, "linestrip": 1, "point": 1}
    assert coco["categories"] == [{"id": 1, "name": "larva"}]
    for a in coco["annotations"]:
        exact = sum(_shoelace(p) for p in a["segmentation"])
        assert a["area"] == pytest.approx(exact, rel=0.02)
        im = next(i for i in coco["images"] if i["id"] == a["image_id"])
        rle = mask_utils.merge(mask_utils.frPyObjects(a["segmentation"], im["height"], im["width"]))
        assert a["area"] == mask_utils.area(rle)
        assert a["bbox"] == pytest.approx(mask_utils.toBbox(rle).tolist())


def test_labelme_rectangle_and_group(converted):
    coco, _ = converted
    rect = coco["annotations"][2]  # img01's rectangle (30, 80)-(70, 100)
    assert rect["segmentation"] == [[30, 80, 70, 80, 70, 100, 30, 100]]
    assert rect["area"] == 40 * 20 and rect["bbox"] == [30, 80, 40, 20]
    grouped = [a for a in coco["annotations"] if a["image_id"] == 3 and len(a["segmentation"]) == 2]
    assert len(grouped) == 1  # two polygons with group_id 1 form one instance


def test_labelme_embedded_image_written_beside_out(converted):
    coco, out = converted
    written = out.parent / "img02.png"
    assert coco["images"][2]["file_name"] == "img02.png" and written.is_file()
    img = io.read_image(written)
    assert img.shape == (120, 160) and img.dtype == np.uint8
    with pytest.raises(InputError, match="img02.json.*imageData"):
        labelme_to_coco(LABELME)  # no `out`: nowhere to put the embedded image


def test_labelme_errors(tmp_path):
    with pytest.raises(InputError, match="no LabelMe JSON"):
        labelme_to_coco(tmp_path)
    with pytest.raises(InputError, match="not found"):
        labelme_to_coco(tmp_path / "nope")
    shutil.copy(LABELME / "img01.png", tmp_path / "a.png")
    d = json.loads((LABELME / "img01.json").read_text())
    d["imagePath"] = "a.png"
    d["shapes"][1]["points"] = d["shapes"][1]["points"][:2]
    (tmp_path / "a.json").write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"a\.json: shape 1 .*2 points; need >= 3"):
        labelme_to_coco(tmp_path, out=tmp_path / "c.json")


def test_labelme_roundtrip_load_coco(converted):
    coco, out = converted
    ds = load_coco(out)
    assert len(ds) == 3 and ds.n_instances == 7 and ds.category_name == "larva"
    assert [s.source for s in ds.samples] == ["img01", "img01", "img02"]
    s = ds.samples[1]
    img, masks = s.load_image(), s.masks()
    assert img.shape == (160, 120) and masks.shape == (2, 160, 120) and masks.dtype == bool
    assert [int(m.sum()) for m in masks] == [a["area"] for a in s.annotations]
    assert img[masks[0]].mean() > 150 > img[~masks.any(0)].mean()
    np.testing.assert_array_equal(s.boxes_xyxy(), boxes_from_masks(masks))
    np.testing.assert_allclose(s.boxes_xyxy()[:, 2:] - s.boxes_xyxy()[:, :2],
                               [a["bbox"][2:] for a in s.annotations])


# ---------------------------------------------------------------- COCO
def test_load_generator_dataset(generated):
    root, dirs = generated
    ds = load_coco(root / "coco_left.json")
    assert len(ds) == 3 and ds.sources == ["scene_000", "scene_001", "scene_002"]
    for s, d in zip(ds.samples, dirs):
        assert s.path == (d / "left.png").absolute() and s.source == d.name
        inst = io.read_image(d / "left_instances.png")
        masks = s.masks()
        assert masks.shape == (len(s.annotations),) + inst.shape == (len(s.annotations), 256, 384)
        for a, m in zip(s.annotations, masks):
            np.testing.assert_array_equal(m, inst == a["gt_id"])
        assert s.load_image().shape[:2] == (256, 384)


def test_load_coco_uncompressed_rle_and_category_filter(tmp_path, generated):
    root, _ = generated
    d = json.loads((root / "coco_left.json").read_text())
    ann = d["annotations"][0]
    truth = decode_rle({"size": ann["segmentation"]["size"], "counts": ann["segmentation"]["counts"].encode()})
    flat = np.asfortranarray(truth).ravel(order="F")
    changes = np.flatnonzero(np.diff(np.r_[0, flat, 1 - flat[-1]]))
    ann["segmentation"]["counts"] = np.diff(np.r_[0, changes]).tolist()  # uncompressed COCO RLE
    d["categories"].append({"id": 2, "name": "leaf"})
    d["annotations"].append(dict(d["annotations"][1], id=999, category_id=2))
    d["annotations"].append(dict(d["annotations"][1], id=998, iscrowd=1))
    p = root / "variant.json"
    p.write_text(json.dumps(d))
    ds = load_coco(p, category="LARVA")
    s = next(s for s in ds.samples if s.image_id == ann["image_id"])
    assert [a["id"] for a in s.annotations] == [a["id"] for a in d["annotations"][:-2]
                                                if a["image_id"] == ann["image_id"]]
    np.testing.assert_array_equal(s.masks()[0], truth.astype(bool))
    assert load_coco(p, category="leaf").n_instances == 1
    with pytest.raises(InputError, match="no category 'moth'"):
        load_coco(p, category="moth")


@pytest.mark.parametrize("edit, match", [
    (lambda d: d.pop("images"), "missing key 'images'"),
    (lambda d: d["images"][0].pop("width"), "lacks key 'width'"),
    (lambda d: d["annotations"][0].update(image_id=77), "unknown image 77"),
    (lambda d: d["annotations"][0].pop("segmentation"), "lacks key 'segmentation'"),
    (lambda d: d["annotations"][0].update(segmentation=[[1, 2, 3, 4]]), ">= 3"),
    (lambda d: d["images"][1].update(file_name="scene_001/missing.png"), "not found.*missing.png"),
])
def test_load_coco_errors_name_the_file(generated, edit, match):
    root, _ = generated
    d = json.loads((root / "coco_left.json").read_text())
    edit(d)
    p = root / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=match) as e:
        load_coco(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_load_coco_bad_json_and_image(tmp_path, generated):
    p = tmp_path / "broken.json"
    p.write_text("{not json")
    with pytest.raises(InputError, match="broken.json: not valid JSON"):
        load_coco(p)
    root, _ = generated
    d = json.loads((root / "coco_left.json").read_text())
    d["images"][0].update(file_name=str(root / "scene_000" / "left_instances.png"))  # 16-bit
    p.write_text(json.dumps(d))
    ds = load_coco(p, image_root=root)
    with pytest.raises(InputError, match="8-bit"):
        ds.samples[0].load_image()
    s = ds.samples[1]
    with pytest.raises(InputError, match="384x256 px but the dataset says 100x256"):
        Sample(s.image_id, s.file_name, s.path, 100, 256).load_image()
    d["images"][1].update(width=100)
    p.write_text(json.dumps(d))
    with pytest.raises(InputError, match=r"RLE size \[256, 384\] does not match image 2"):
        load_coco(p, image_root=root)


def test_to_coco_roundtrip_keeps_sources(tmp_path, generated):
    root, _ = generated
    ds = load_coco(root / "coco_left.json")
    out = tmp_path / "elsewhere" / "copy.json"
    write_coco(ds.to_coco(image_root=out.parent), out)
    back = load_coco(out)
    assert [s.path for s in back.samples] == [s.path for s in ds.samples]
    assert [s.source for s in back.samples] == [s.source for s in ds.samples]
    assert back.samples[2].annotations == ds.samples[2].annotations
    absolute = ds.to_coco()
    assert all(Path(i["file_name"]).is_absolute() for i in absolute["images"])
    with pytest.raises(ValueError, match="images"):
        write_coco({"annotations": []}, out)


# ---------------------------------------------------------------- sources and split
@pytest.mark.parametrize("name, key", [
    ("scene_012/left.png", "scene_012"), ("scene_012/right.png", "scene_012"),
    ("img12_aug3.png", "img12"), ("img12_rot90.png", "img12"), ("img12_flip.png", "img12"),
    ("sub/IMG12-hflip_scale1.25.jpg", "img12"), ("img12.png", "img12"), ("img_12.png", "img_12"),
    ("rot90.png", "rot90"), ("leaf_rotten.png", "leaf_rotten"), ("C:\\data\\img3_aug1.png", "img3"),
])
def test_source_key(name, key):
    assert source_key(name) == key


def _fake_dataset(sizes):
    samples, k = [], 0
    for g, n in enumerate(sizes):
        for j in range(n):
            k += 1
            samples.append(Sample(k, f"img{g}_aug{j}.png", Path(f"/x/img{g}_aug{j}.png"), 8, 6))
    return CocoDataset(samples)


def test_split_by_source_no_leak_sizes_and_seed():
    rng = np.random.default_rng(1)
    ds = _fake_dataset(rng.integers(1, 6, size=40))
    train, val = split_by_source(ds, val_fraction=0.25, seed=4)
    assert len(train) + len(val) == len(ds)
    assert not set(train.sources) & set(val.sources)
    assert abs(len(val) - 0.25 * len(ds)) <= 3
    again = split_by_source(ds, 0.25, seed=4)[1]
    assert [s.image_id for s in again.samples] == [s.image_id for s in val.samples]
    other = split_by_source(ds, 0.25, seed=5)[1]
    assert [s.image_id for s in other.samples] != [s.image_id for s in val.samples]
    shuffled = ds.subset(np.random.default_rng(0).permutation(len(ds)))
    assert sorted(s.image_id for s in split_by_source(shuffled, 0.25, seed=4)[1].samples) == \
        sorted(s.image_id for s in val.samples)


def test_split_edge_cases():
    train, val = split_by_source(_fake_dataset([5, 1]), 0.01)
    assert len(val) >= 1 and len(train) >= 1 and not set(train.sources) & set(val.sources)
    train, val = split_by_source(_fake_dataset([1, 1]), 0.99)
    assert len(train) == len(val) == 1
    train, val = split_by_source(_fake_dataset([4]), 0.5)
    assert len(train) == 4 and len(val) == 0
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match="val_fraction"):
            split_by_source(_fake_dataset([2, 2]), bad)


# ---------------------------------------------------------------- augmentation
GEOMETRY_ONLY = AugmentConfig(brightness=0.0, contrast=0.0, noise_dn=(0.0, 0.0))


def _square_scene():
    y, x = np.mgrid[0:90, 0:130]
    img = (30 + 0.2 * x + 0.1 * y).astype(np.uint8)
    masks = np.zeros((2, 90, 130), bool)
    masks[0, 20:44, 70:100] = True
    masks[1, 55:70, 15:40] = True
    img[masks[0]] = 220
    img[masks[1]] = 160
    return img, masks


def test_augment_masks_follow_image():
    img, masks = _square_scene()
    for seed in range(12):
        out, m = augment(img, masks, np.random.default_rng(seed), GEOMETRY_ONLY)
        assert out.shape == img.shape and out.dtype == np.uint8 and m.dtype == bool and m.shape[1:] == img.shape
        assert m.shape[0] >= 2
        for k, value in ((0, 220), (1, 160)):
            if m[k].sum() > 30:
                assert abs(out[m[k]].mean() - value) < 12, (seed, k)
        covered = m.any(0)
        assert out[~covered].max() < 140  # every bright pixel, mirrored copies included, is labelled


def test_augment_deterministic_and_photometric():
    img, masks = _square_scene()
    a = augment(img, masks, np.random.default_rng(7))
    b = augment(img, masks, np.random.default_rng(7))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    c = augment(img, masks, np.random.default_rng(8))
    assert not np.array_equal(a[0], c[0])
    cfg = AugmentConfig(p_geometric=0.0, brightness=0.2, contrast=0.0, noise_dn=(0.0, 0.0))
    out, m = augment(img, masks, 3, cfg)
    np.testing.assert_array_equal(m, masks)
    shift = out.astype(int) - img.astype(int)
    assert np.ptp(shift) == 0 and shift.flat[0] != 0  # one additive offset, masks untouched


def test_augment_identity_and_flip():
    img, masks = _square_scene()
    out, m = augment(img, masks, 0, AugmentConfig.identity())
    np.testing.assert_array_equal(out, img)
    np.testing.assert_array_equal(m, masks)
    colour = np.dstack([img, img // 2, 255 - img])
    flip = AugmentConfig(rotation_deg=0.0, scale=(1.0, 1.0), hflip=1.0, vflip=0.0, brightness=0.0, contrast=0.0,
                         noise_dn=(0.0, 0.0))
    np.testing.assert_array_equal(random_affine(np.random.default_rng(0), flip, (130, 90)),
                                  [[-1, 0, 129], [0, 1, 0]])
    out, m = augment(colour, masks, 0, flip)
    np.testing.assert_array_equal(out, colour[:, ::-1])
    np.testing.assert_array_equal(m, masks[:, :, ::-1])


def test_random_affine_rotation_and_scale():
    cfg = AugmentConfig(rotation_deg=30.0, scale=(0.5, 2.0), hflip=0.0, vflip=0.0)
    for seed in range(5):
        M = random_affine(np.random.default_rng(seed), cfg, (131, 91))
        s = np.sqrt(abs(np.linalg.det(M[:, :2])))
        angle = np.degrees(np.arctan2(-M[0, 1], M[0, 0]))
        assert 0.5 <= s <= 2.0 and abs(angle) <= 30.0
        np.testing.assert_allclose(M[:, :2] @ [65, 45] + M[:, 2], [65, 45])  # centre is fixed


@pytest.mark.parametrize("kwargs, name", [
    ({"hflip": 1.5}, "hflip"), ({"scale": (1.2, 0.9)}, "scale"), ({"scale": (0.0, 1.0)}, "scale"),
    ({"noise_dn": (-1.0, 2.0)}, "noise_dn"), ({"rotation_deg": -5}, "rotation_deg"),
    ({"contrast": 1.0}, "contrast"), ({"p_geometric": float("nan")}, "p_geometric"),
    ({"brightness": "x"}, "brightness"),
])
def test_augment_config_validation(kwargs, name):
    with pytest.raises(ValueError, match=name):
        AugmentConfig(**kwargs)


def test_augment_input_validation():
    img, masks = _square_scene()
    with pytest.raises(ValueError, match="image"):
        augment(img.astype(np.float32), masks, 0)
    with pytest.raises(ValueError, match="masks"):
        augment(img, masks[:, :-1], 0)


# ---------------------------------------------------------------- CLI
def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error:"), err
    for n in needles:
        assert n in err[-1], err[-1]
    assert not any("Traceback" in line for line in err)


def test_cli_labelme2coco_info_split(tmp_path, capsys):
    out = tmp_path / "c.json"
    assert main(["dataset", "labelme2coco", str(LABELME), "--out", str(out), "--label", "Larva"]) == 0
    text = capsys.readouterr().out
    assert "3 images, 7 instances" in text and "1 circle" in text
    assert main(["dataset", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "instances" in text and "median mask width" in text and "7" in text
    assert main(["dataset", "split", str(out), "--out-dir", str(tmp_path / "split"), "--val", "0.3"]) == 0
    text = capsys.readouterr().out
    assert "train: 2 images" in text and "val: 1 images" in text
    train, val = load_coco(tmp_path / "split" / "train.json"), load_coco(tmp_path / "split" / "val.json")
    assert train.sources == ["img01"] and val.sources == ["img02"]


def test_cli_split_generator_dataset(tmp_path, generated, capsys):
    root, _ = generated
    assert main(["dataset", "split", str(root / "coco_left.json"), "--out-dir", str(tmp_path), "--seed", "1"]) == 0
    capsys.readouterr()
    d = json.loads((tmp_path / "train.json").read_text())
    assert all(not Path(i["file_name"]).is_absolute() for i in d["images"])  # relative to --out-dir
    train, val = load_coco(tmp_path / "train.json"), load_coco(tmp_path / "val.json")
    assert len(train) + len(val) == 3 and len(val) >= 1
    assert not set(train.sources) & set(val.sources)
    assert train.samples[0].masks().shape[1:] == (256, 384)


def test_cli_errors(tmp_path, capsys):
    assert main(["dataset", "info", str(tmp_path / "missing.json")]) == 2
    _one_line_error(capsys, "missing.json")
    assert main(["dataset", "labelme2coco", str(tmp_path), "--out", str(tmp_path / "c.json")]) == 2
    _one_line_error(capsys, "no LabelMe JSON", str(tmp_path))
    (tmp_path / "x.json").write_text(json.dumps({"images": [], "annotations": []}))
    assert main(["dataset", "split", str(tmp_path / "x.json"), "--out-dir", str(tmp_path), "--val", "1.5"]) == 2
    _one_line_error(capsys, "--val")
    assert main(["dataset", "split", str(tmp_path / "x.json"), "--out-dir", str(tmp_path)]) == 2
    _one_line_error(capsys, "x.json", "categories")


def test_cli_merge_two_generator_sets_keeps_scenes_apart(tmp_path, generated, capsys):
    root, _ = generated
    other = tmp_path / "hard"
    shutil.copytree(root, other)  # same scene folder names: scene_000 ... in both
    out = tmp_path / "mix" / "coco.json"
    assert main(["dataset", "merge", str(root), str(other / "coco_left.json"), "--out", str(out)]) == 0
    assert "6 images" in capsys.readouterr().out
    merged = load_coco(out)
    a, b = load_coco(root / "coco_left.json"), load_coco(other / "coco_left.json")
    assert len(merged) == 6 and merged.n_instances == a.n_instances + b.n_instances
    assert len(merged.sources) == 6  # scene_000 of each set is its own group
    ids = [x["id"] for s in merged.samples for x in s.annotations]
    assert len(set(ids)) == len(ids) and [s.image_id for s in merged.samples] == [1, 2, 3, 4, 5, 6]
    for s, t in zip(merged.samples, a.samples + b.samples):  # masks and image files carried over
        assert s.path == t.path and np.array_equal(s.masks(), t.masks())
    train, val = split_by_source(merged, 0.5, seed=0)
    assert not set(train.sources) & set(val.sources)
    assert main(["dataset", "merge", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    _one_line_error(capsys, "nothing")
    assert main(["dataset", "merge", str(root), str(root / "coco_left.json"), "--out", str(out)]) == 2
    _one_line_error(capsys, "the same COCO file")
    assert main(["dataset", "merge", str(out.parent), str(root), "--out", str(tmp_path / "again.json")]) == 0
    assert len(load_coco(tmp_path / "again.json")) == 9     # a merged folder (coco.json) merges again


def test_merge_keeps_photograph_sources_and_checks_names():
    a = CocoDataset([Sample(1, "img3.png", Path("/a/img3.png"), 8, 8)])
    b = CocoDataset([Sample(7, "aug/img3_flip.png", Path("/b/aug/img3_flip.png"), 8, 8)])
    m = merge_datasets([a, b])
    assert [s.source for s in m.samples] == ["img3", "img3"]  # copies of one photo stay one group
    with pytest.raises(ValueError, match="differ"):
        merge_datasets([a, b], names=["x", "x"])
    with pytest.raises(ValueError, match="empty"):
        merge_datasets([])
