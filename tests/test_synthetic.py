"""Synthetic scenes: API, ground truth, instance maps, reproducibility, datasets and the CLI."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils

from pestloc import io
from pestloc.cli import main
from pestloc.errors import InputError
from pestloc.rectification import StereoRig
from pestloc.synthetic import (PRESETS, Scene, SceneConfig, default_calibration, make_scene, write_dataset,
                               write_scene)
from pestloc.synthetic import _kernels as _k
from pestloc.triangulation import project_points, triangulate

ROI = (1216, 784, 640, 480)
SMALL_ROI = (1300, 850, 320, 240)
FLAGS = {"occluded", "overlapping", "curled", "truncated", "across_leaf_edge"}
LARVA_KEYS = {"id", "strike_point_mm", "centreline_mid_mm", "radius_mm", "length_mm", "left_px", "right_px",
              "body_width_px", "visible_px", "flags"}


@pytest.fixture(scope="module")
def scene() -> Scene:
    return make_scene(PRESETS["default"], roi=ROI, rng=11, n_larvae=4)


def test_default_calibration_is_the_reference_rig():
    c = default_calibration()
    assert c.image_size_wh == (3072, 2048)
    assert c.left.fx == c.left.fy == 2500
    assert (c.left.cx, c.left.cy) == (1589.60, 1034.15)
    assert (c.right.cx, c.right.cy) == (1609.84, 1051.87)
    np.testing.assert_allclose(c.left.dist, [-0.08754, 0.162294, 0.00021, -0.000656, 0.000185])
    assert abs(c.baseline_mm - 49.5) < 1e-9 and c.T[0] < -49.0 and abs(c.T[1]) < 1.0
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(c.R)[0]))
    assert 0.05 < angle < 1.5  # rectification is needed
    v = default_calibration(vertical=True)
    assert v.T[1] < -49.0 and abs(v.T[0]) < 1.0
    assert StereoRig.from_calibration(v).vertical


def test_scene_arrays_and_gt_schema(scene):
    H, W = ROI[3], ROI[2]
    assert scene.left.shape == scene.right.shape == (H, W) and scene.left.dtype == np.uint8
    assert scene.left_instances.dtype == np.uint16 and scene.left_instances.shape == (H, W)
    assert scene.calib.image_size_wh == (W, H)
    assert scene.calib.left.cx == pytest.approx(1589.60 - ROI[0])
    assert scene.calib.right.cy == pytest.approx(1051.87 - ROI[1])
    gt = scene.gt
    assert set(gt) == {"larvae", "distractors", "difficulty", "seed"}
    assert gt["difficulty"] == "default" and gt["seed"] == 11
    assert len(gt["larvae"]) == 4
    for L in gt["larvae"]:
        assert set(L) == LARVA_KEYS
        assert set(L["flags"]) <= FLAGS
        assert 0.75 <= L["radius_mm"] <= 2.25 and 15 <= L["length_mm"] <= 35.5
    for d in gt["distractors"]:
        assert d["kind"] in {"larva_shaped_hole", "dark_vein", "frass", "shadow"} and len(d["bbox_px"]) == 4
    json.dumps(gt)


def test_strike_point_and_projections(scene):
    rig = StereoRig.from_calibration(scene.calib)
    fx = scene.calib.left.fx
    for L in scene.gt["larvae"]:
        sp = np.array(L["strike_point_mm"])
        C = np.array(L["centreline_mid_mm"])
        r = L["radius_mm"]
        assert np.linalg.norm(sp - C) == pytest.approx(r, abs=1e-5)
        # on the side of the body facing the camera
        assert (sp - C) @ (-C / np.linalg.norm(C)) > 0.5 * r
        assert 400 <= sp[2] <= 600
        np.testing.assert_allclose(project_points(sp, rig, "left")[0], L["left_px"], atol=1e-4)
        np.testing.assert_allclose(project_points(sp, rig, "right")[0], L["right_px"], atol=1e-4)
        assert L["body_width_px"] == pytest.approx(2 * r * fx / sp[2], rel=1e-5)
        # the two projections triangulate back to the strike point
        pl = rig.rectify_points(np.array([L["left_px"]]), "left")
        pr = rig.rectify_points(np.array([L["right_px"]]), "right")
        assert abs(pl[0, 1] - pr[0, 1]) < 1e-3
        np.testing.assert_allclose(triangulate(pl, pl[:, 0] - pr[:, 0], rig)[0], sp, atol=1e-3)


def test_instances_are_the_visible_pixels(scene):
    inst = scene.left_instances
    for L in scene.gt["larvae"]:
        assert L["visible_px"] == np.count_nonzero(inst == L["id"])
        if not L["flags"]:
            x, y = np.rint(L["left_px"]).astype(int)
            assert inst[y, x] == L["id"]  # the strike point faces the camera: visible
            xr, yr = np.rint(L["right_px"]).astype(int)
            assert scene.right_instances[yr, xr] == L["id"]
            cover = scene.stats["cover_px"][L["id"] - 1]
            assert abs(L["visible_px"] - cover) <= 0.05 * cover
    # larvae are darker than the leaves
    lab = inst > 0
    assert scene.left[lab].mean() < scene.left[~lab].mean()


def _ray(calib, xy):
    cam = calib.left
    yd = (xy[1] - cam.cy) / cam.fy
    xd = (xy[0] - cam.cx) / cam.fx
    x, y = _k._undistort(xd, yd, np.r_[cam.dist, np.zeros(12 - cam.dist.size)])
    d = np.array([x, y, 1.0])
    return d / np.linalg.norm(d)


def test_larva_under_a_leaf_is_not_labelled_where_the_leaf_covers_it():
    cfg = replace(PRESETS["easy"], p_under_leaf=1.0)
    s = make_scene(cfg, roi=ROI, rng=5, n_larvae=1)
    L = s.gt["larvae"][0]
    assert "occluded" in L["flags"]
    cover = s.stats["cover_px"][0]
    assert 0 < L["visible_px"] < 0.9 * cover  # map area < unoccluded projection
    ps = s.packed
    inst = s.left_instances
    ys, xs = np.nonzero(cv2.dilate((inst == 1).astype(np.uint8), np.ones((25, 25))))
    rng = np.random.default_rng(0)
    checked = {"leaf_in_front": 0, "larva_in_front": 0}
    for i in rng.choice(len(xs), size=min(1500, len(xs)), replace=False):
        x, y = xs[i], ys[i]
        if np.unique(inst[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2]).size > 1:
            continue  # edge pixel (labelled by sub-sample majority)
        d = _ray(s.calib, (x, y))
        t_larva = min([t for t in (_k._capsule_hit(0., 0., 0., *d, ps.segs[j], ps.larvae[0, 0])
                                   for j in range(ps.sstart[0], ps.sstart[1])) if t > 0], default=np.inf)
        if not np.isfinite(t_larva):
            continue
        t_leaf = min([t for t in (_k._leaf_hit(ps.leaves[i], ps.decals, ps.dstart[i], ps.dstart[i + 1], 0., 0., 0.,
                                               *d, 1e-6, 1e30)[0] for i in range(len(ps.leaves))) if t > 0],
                     default=np.inf)
        if t_leaf < t_larva:
            assert inst[y, x] == 0, "pixel of the covering leaf labelled as larva"
            checked["leaf_in_front"] += 1
        else:
            assert inst[y, x] == 1
            checked["larva_in_front"] += 1
    assert checked["leaf_in_front"] > 20 and checked["larva_in_front"] > 20


def test_hard_cases_get_their_flags():
    cases = {"p_curled": "curled", "p_truncated": "truncated", "p_across_edge": "across_leaf_edge"}
    for field, flag in cases.items():
        cfg = replace(PRESETS["easy"], **{field: 1.0})
        s = make_scene(cfg, roi=ROI, rng=3, n_larvae=1, right=False)
        assert flag in s.gt["larvae"][0]["flags"], (field, s.gt["larvae"][0]["flags"])
    s = make_scene(replace(PRESETS["easy"], p_overlap=1.0), roi=ROI, rng=4, n_larvae=2, right=False)
    assert all("overlapping" in L["flags"] for L in s.gt["larvae"])
    truncated = make_scene(replace(PRESETS["easy"], p_truncated=1.0), roi=ROI, rng=3, n_larvae=1, right=False)
    m = truncated.left_instances == 1
    assert m[0].any() or m[-1].any() or m[:, 0].any() or m[:, -1].any()


def test_reproducible_and_independent_of_scene_count(tmp_path):
    a = make_scene(PRESETS["hard"], roi=SMALL_ROI, rng=7)
    b = make_scene(PRESETS["hard"], roi=SMALL_ROI, rng=7)
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert np.array_equal(a.left_instances, b.left_instances) and a.gt == b.gt
    c = make_scene(PRESETS["hard"], roi=SMALL_ROI, rng=8)
    assert not np.array_equal(a.left, c.left)
    cfg = replace(PRESETS["default"], max_larvae=2)
    write_dataset(tmp_path / "two", n_scenes=2, seed=3, config=cfg, roi=SMALL_ROI, progress=False)
    write_dataset(tmp_path / "three", n_scenes=3, seed=3, config=cfg, roi=SMALL_ROI, progress=False)
    for name in ("left.png", "right.png", "left_instances.png", "gt.json", "calib.json"):
        assert (tmp_path / "two/scene_001" / name).read_bytes() == (tmp_path / "three/scene_001" / name).read_bytes()


def test_empty_scenes_and_larva_count():
    cfg = replace(PRESETS["easy"], p_empty=0.5, leaf_coverage=3.0)
    n = [len(make_scene(cfg, roi=(1300, 850, 480, 360), rng=i, right=False).gt["larvae"]) for i in range(8)]
    assert 0 in n and max(n) <= 5 and sum(k > 0 for k in n) >= 2, n
    s = make_scene(replace(PRESETS["easy"], max_larvae=0), roi=SMALL_ROI, rng=1)
    assert s.gt["larvae"] == [] and not s.left_instances.any()


def test_colour_mode_has_red_larvae():
    s = make_scene(replace(PRESETS["easy"], color=True), roi=ROI, rng=2, n_larvae=2)
    assert s.left.shape == (ROI[3], ROI[2], 3)
    hsv = cv2.cvtColor(s.left, cv2.COLOR_BGR2HSV)
    lab = s.left_instances > 0
    hue = hsv[..., 0][lab].astype(int)
    red = (hue < 12) | (hue > 168)
    assert red.mean() > 0.8
    assert hsv[..., 1][lab].mean() > 100
    bg = hsv[..., 0][~lab].astype(int)
    assert ((bg < 12) | (bg > 168)).mean() < 0.2


def test_vertical_rig_scene():
    calib = default_calibration(vertical=True)
    s = make_scene(PRESETS["easy"], calib=calib, roi=ROI, rng=1, n_larvae=1)
    L = s.gt["larvae"][0]
    dx, dy = np.subtract(L["left_px"], L["right_px"])
    assert abs(dy) > 150 and abs(dx) < 40


def test_write_scene_and_dataset_files(tmp_path, scene):
    paths = write_scene(tmp_path / "s", scene)
    assert [p.name for p in paths] == ["left.png", "right.png", "left_instances.png", "right_instances.png",
                                       "calib.json", "gt.json"]
    inst = io.read_image(paths[2])
    assert inst.dtype == np.uint16 and np.array_equal(inst, scene.left_instances)
    c = io.read_calibration(paths[4])
    assert c.image_size_wh == (ROI[2], ROI[3]) and np.allclose(c.left.K, scene.calib.left.K)
    folders = write_dataset(tmp_path / "ds", n_scenes=2, seed=1, config=PRESETS["default"], roi=SMALL_ROI,
                            chessboards=1, square_mm=5, n_larvae=2, progress=False)
    assert [f.name for f in folders] == ["scene_000", "scene_001"]
    coco = json.loads((tmp_path / "ds/coco_left.json").read_text())
    assert [im["file_name"] for im in coco["images"]] == ["scene_000/left.png", "scene_001/left.png"]
    assert coco["categories"][0]["name"] == "larva"
    for ann in coco["annotations"]:
        im = coco["images"][ann["image_id"] - 1]
        inst = io.read_image(tmp_path / "ds" / im["file_name"].replace("left.png", "left_instances.png"))
        with warnings.catch_warnings():  # pycocotools' decode under numpy 2
            warnings.simplefilter("ignore", DeprecationWarning)
            m = mask_utils.decode(ann["segmentation"]).astype(bool)
        assert np.array_equal(m, inst == ann["gt_id"])
    assert (tmp_path / "ds/chessboards/left_00.png").is_file()
    assert (tmp_path / "ds/chessboards/right_00.png").is_file()
    assert io.read_calibration(tmp_path / "ds/chessboards/calib.json").image_size_wh == (SMALL_ROI[2], SMALL_ROI[3])


def test_bad_arguments():
    with pytest.raises(ValueError, match="depth_range_mm"):
        SceneConfig(depth_range_mm=(-50.0, 300.0))
    with pytest.raises(ValueError, match="p_curled"):
        SceneConfig(p_curled=1.5)
    for bad, word in [({"leaf_albedo": float("nan")}, "finite"), ({"body_length_mm": (15.0, float("inf"))}, "finite"),
                      ({"ambient": -5.0}, "ambient"), ({"specular_leaf": 2.0}, "specular_leaf"),
                      ({"max_larvae": 51}, "max_larvae"), ({"n_shadows": 1e6}, "n_shadows"),
                      ({"light_softness_deg": -1.0}, "light_softness_deg")]:
        with pytest.raises(ValueError, match=word):
            SceneConfig(**bad)
    with pytest.raises(ValueError, match="roi"):
        make_scene(PRESETS["easy"], roi=(3000, 0, 640, 480))
    with pytest.raises(ValueError, match="n_larvae"):
        make_scene(PRESETS["easy"], roi=SMALL_ROI, n_larvae=-1)
    with pytest.raises(ValueError, match="baseline_mm"):
        default_calibration(baseline_mm=0)
    with pytest.raises(InputError, match="scenes"):
        write_dataset("/tmp/never", n_scenes=-2, progress=False)


def test_cli_synth_set_changes_the_preset(tmp_path):
    """`--set KEY=VALUE` overrides scene settings: every larva overlapping, at most 4 per scene."""
    from pestloc.commands.synth import _parse_settings

    out = tmp_path / "crowd"
    rc = main(["synth", "--out", str(out), "--scenes", "3", "--seed", "4", "--roi", *map(str, SMALL_ROI),
               "--left-only", "--set", "p_overlap=1", "--set", "p_empty=0", "--set", "max_larvae=4",
               "--no-progress"])
    assert rc == 0
    scenes = [json.loads((out / f"scene_00{k}/gt.json").read_text())["larvae"] for k in range(3)]
    assert all(len(lv) <= 4 for lv in scenes), [len(lv) for lv in scenes]
    flags = [lv["flags"] for larvae in scenes if len(larvae) >= 2 for lv in larvae]   # one larva has no partner
    assert len(flags) >= 2 and all("overlapping" in f for f in flags), flags
    rc = main(["synth", "--out", str(tmp_path / "plain"), "--scenes", "3", "--seed", "4", "--roi",
               *map(str, SMALL_ROI), "--left-only", "--no-progress"])
    assert rc == 0
    plain = [lv["flags"] for k in range(3)
             for lv in json.loads((tmp_path / f"plain/scene_00{k}/gt.json").read_text())["larvae"]]
    assert not all("overlapping" in f for f in plain), plain
    got = _parse_settings(["body_width_mm=2,4", "shadows=false", "n_frass=0", "jpeg_quality=90"], PRESETS["default"])
    assert got == {"body_width_mm": (2.0, 4.0), "shadows": False, "n_frass": 0.0, "jpeg_quality": 90}
    assert isinstance(got["jpeg_quality"], int) and isinstance(got["n_frass"], float)


def test_cli_synth(tmp_path, capsys):
    out = tmp_path / "cli"
    rc = main(["synth", "--out", str(out), "--scenes", "2", "--seed", "4", "--difficulty", "hard",
               "--roi", *map(str, SMALL_ROI), "--no-progress"])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["coco_left.json", "scene_000", "scene_001"]
    gt = json.loads((out / "scene_001/gt.json").read_text())
    assert gt["difficulty"] == "hard" and gt["seed"] == 4
    blocked = tmp_path / "file"
    blocked.write_text("x")
    for argv, word in [(["--scenes", "-1"], "scenes"), (["--chessboards", "-3"], "chessboards"),
                       (["--depth-range-mm", "-100", "50"], "depth"), (["--difficulty", "medium"], "difficulty"),
                       (["--roi", "0", "0", "0", "10"], "roi"), (["--baseline-mm", "-5"], "rig"),
                       (["--board", "9by6"], "board"), (["--set", "p_overlap"], "KEY=VALUE"),
                       (["--set", "foo=1"], "foo"), (["--set", "max_larvae=2.5"], "integer"),
                       (["--set", "body_width_mm=3"], "LOW,HIGH"), (["--set", "shadows=maybe"], "true or false"),
                       (["--set", "p_overlap=1.5"], "p_overlap"), (["--set", "leaf_albedo=nan"], "finite"),
                       (["--set", "exposure=inf"], "finite"), (["--set", "ambient=-5"], "ambient"),
                       (["--set", "max_larvae=100000"], "max_larvae"), (["--set", "depth_range_mm=400,inf"], "finite"),
                       (["--set", "n_frass=1", "--set", "n_frass=2"], "twice"),
                       (["--jpeg", "90", "--set", "jpeg_quality=50"], "--jpeg")]:
        capsys.readouterr()
        rc = main(["synth", "--out", str(tmp_path / "bad"), "--no-progress", *argv])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.startswith("error:") and word in err and len(err.splitlines()) == 1, (argv, err)
    rc = main(["synth", "--out", str(blocked / "sub"), "--scenes", "1", "--no-progress"])
    assert rc == 2 and "error:" in capsys.readouterr().err
