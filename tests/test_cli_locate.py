"""`pestloc locate` and `pestloc demo` from the command line (in-process)."""

import json
import shutil

import numpy as np
import pytest

from pestloc import io
from pestloc.cli import main
from pestloc.synthetic import PRESETS, write_dataset


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    dirs = write_dataset(root, n_scenes=3, seed=5, config=PRESETS["default"], roi=(900, 500, 1200, 900),
                         n_larvae=2, progress=False)
    return root, dirs


def _one_line_error(capsys, *needles):
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error:"), err
    for n in needles:
        assert n in err[-1], err[-1]
    assert not any("Traceback" in line for line in err)


def test_locate_one_pair(tmp_path, data, capsys):
    _, dirs = data
    d = dirs[0]
    out = tmp_path / "r.json"
    rc = main(["locate", str(d / "left.png"), str(d / "right.png"), "--calib", str(d / "calib.json"),
               "--out", str(out), "--csv", str(tmp_path / "t.csv"), "--annotate", str(tmp_path / "ann")])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["format"] == "pestloc.result/1" and r["left_image"].endswith("left.png")
    assert r["timings_ms"]["decode"] > 0 and r["timings_ms"]["total"] > 0
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert len(rows) == 1 + len(r["targets"])
    assert (tmp_path / "ann" / "left_left_annotated.png").is_file()


def test_locate_truth_segmenter_and_extrinsics(tmp_path, data):
    _, dirs = data
    d = next(d for d in dirs if any(g["visible_px"] > 500 for g in json.loads((d / "gt.json").read_text())["larvae"]))
    ext = tmp_path / "robot.json"
    M = np.eye(4)
    M[:3, 3] = [1, 2, 3]
    ext.write_text(json.dumps({"format": "pestloc.extrinsics/1", "robot_from_camera": M.tolist(), "units": "mm"}))
    out = tmp_path / "r.json"
    rc = main(["locate", str(d / "left.png"), str(d / "right.png"), "--calib", str(d / "calib.json"),
               "--segmenter", "truth", "--extrinsics", str(ext), "--out", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    gt = json.loads((d / "gt.json").read_text())
    assert len(r["targets"]) == sum(1 for g in gt["larvae"] if g["visible_px"] > 0)
    t = next(t for t in r["targets"] if t["xyz_mm"])
    np.testing.assert_allclose(t["xyz_robot_mm"], np.add(t["xyz_mm"], [1, 2, 3]), atol=2e-3)


def test_batch_keeps_going_past_a_bad_pair(tmp_path, data, capsys):
    _, dirs = data
    L, R = tmp_path / "L", tmp_path / "R"
    L.mkdir()
    R.mkdir()
    for i, d in enumerate(dirs):
        shutil.copy(d / "left.png", L / f"p{i}.png")
        shutil.copy(d / "right.png", R / f"p{i}.png")
    (L / "p1.png").write_bytes((L / "p1.png").read_bytes()[:200])  # truncated file
    out = tmp_path / "out"
    rc = main(["locate", str(L), str(R), "--calib", str(dirs[0] / "calib.json"), "--out", str(out)])
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["format"] == "pestloc.batch/1" and len(summary["pairs"]) == 3
    bad = summary["pairs"][1]
    assert bad["result"] is None and "decode" in bad["error"]
    assert summary["pairs"][0]["result"] == "p0.json" and (out / "p0.json").is_file()


@pytest.mark.parametrize("case", ["missing", "sizes", "calib_size", "bad_calib", "depth", "segmenter", "extr",
                                  "length", "nan_calib", "inf_depth", "nan_extr", "rough_extr", "out_is_dir",
                                  "csv_is_dir", "hsv_on_grey", "workers_env", "z_tolerance", "near_depth", "frac_size", "k_row",
                                  "side_list", "inf_T", "rms_text"])
def test_bad_input_one_line(tmp_path, data, capsys, monkeypatch, case):
    _, dirs = data
    d = dirs[0]
    left, right, calib = d / "left.png", d / "right.png", d / "calib.json"
    extra = []
    needles = ()
    if case == "missing":
        left, needles = tmp_path / "nope.png", ("not found",)
    elif case == "sizes":
        img = io.read_image(right)
        io.write_image(tmp_path / "small.png", img[:-10])
        right, needles = tmp_path / "small.png", ("calibration is for",)
    elif case == "calib_size":
        c = json.loads(calib.read_text())
        c["image_size"] = [3072, 2048]
        calib = tmp_path / "c.json"
        calib.write_text(json.dumps(c))
        needles = ("calibration is for",)
    elif case == "bad_calib":
        calib = tmp_path / "c.json"
        calib.write_text("{not json")
        needles = ("not valid JSON",)
    elif case == "depth":
        extra, needles = ["--depth-range-mm", "600", "400"], ("depth_range_mm",)
    elif case == "segmenter":
        extra, needles = ["--segmenter", "magic"], ("--segmenter",)
    elif case == "length":
        extra, needles = ["--max-body-length-mm", "-5"], ("max_body_length_mm",)
    elif case == "extr":
        e = tmp_path / "e.json"
        e.write_text(json.dumps({"format": "pestloc.extrinsics/1", "robot_from_camera": [[1, 2], [3, 4]]}))
        extra, needles = ["--extrinsics", str(e)], ("4x4",)
    elif case == "nan_calib":                    # a NaN principal point: refused, not a traceback later
        c = json.loads(calib.read_text())
        c["left"]["K"][0][2] = float("nan")
        calib = tmp_path / "c.json"
        calib.write_text(json.dumps(c))
        needles = ("finite",)
    elif case == "near_depth":                   # disparities far wider than the image: accepted before
        extra, needles = ["--depth-range-mm", "1", "2"], ("disparities",)
    elif case in ("frac_size", "k_row", "side_list", "rms_text"):   # accepted (or a cryptic message) before
        c = json.loads(calib.read_text())
        if case == "frac_size":
            c["image_size"], needles = [c["image_size"][0] + 0.7, c["image_size"][1]], ("whole pixels",)
        elif case == "k_row":
            c["left"]["K"][2] = [0.1, 0, 5]
            needles = ("camera matrix",)
        elif case == "rms_text":
            c["rms_px"], needles = "abc", ("rms_px",)
        else:
            c["left"], needles = [1, 2], ("'left' must be an object",)
        calib = tmp_path / "c.json"
        calib.write_text(json.dumps(c))
    elif case == "inf_T":                        # a traceback before
        c = json.loads(calib.read_text())
        c["T"][0] = float("inf")
        calib = tmp_path / "c.json"
        calib.write_text(json.dumps(c))
        needles = ("finite",)
    elif case == "inf_depth":                    # accepted before, and silently found nothing
        extra, needles = ["--depth-range-mm", "400", "inf"], ("depth_range_mm",)
    elif case == "z_tolerance":
        extra, needles = ["--z-tolerance-mm", "nan"], ("z_tolerance_mm",)
    elif case in ("nan_extr", "rough_extr"):
        M = np.eye(4)
        if case == "nan_extr":                   # accepted before: fire true with a null robot point
            M[0, 3] = float("nan")
        else:                                    # a 30 degree turn written to 4 decimals: refused, saying why
            c, sn = round(np.cos(np.pi / 6), 4), round(np.sin(np.pi / 6), 4)
            M[:2, :2] = [[c, -sn], [sn, c]]
        e = tmp_path / "e.json"
        e.write_text(json.dumps({"format": "pestloc.extrinsics/1", "robot_from_camera":
                                 [[None if np.isnan(v) else v for v in row] for row in M.tolist()]}))
        extra, needles = ["--extrinsics", str(e)], (("finite",) if case == "nan_extr" else ("off by", "digits"))
    elif case == "out_is_dir":
        (tmp_path / "r.json").mkdir()
        needles = ("is a folder",)
    elif case == "csv_is_dir":
        (tmp_path / "t.csv").mkdir()
        extra, needles = ["--csv", str(tmp_path / "t.csv")], ("is a folder",)
    elif case == "hsv_on_grey":
        extra, needles = ["--segmenter", "hsv"], ("colour",)
    elif case == "workers_env":
        monkeypatch.setenv("PESTLOC_WORKERS", "abc")
        needles = ("PESTLOC_WORKERS",)
    rc = main(["locate", str(left), str(right), "--calib", str(calib), "--out", str(tmp_path / "r.json"), *extra])
    assert rc == 2
    _one_line_error(capsys, *needles)


def test_batch_of_scene_folders_names_results_by_folder(tmp_path, data):
    root, dirs = data
    out, ann = tmp_path / "out", tmp_path / "ann"
    rc = main(["locate", str(root / "scene_*" / "left.png"), str(root / "scene_*" / "right.png"),
               "--calib", str(dirs[0] / "calib.json"), "--out", str(out), "--annotate", str(ann)])
    assert rc == 0
    pairs = json.loads((out / "summary.json").read_text())["pairs"]
    assert [p["result"] for p in pairs] == [f"{d.name}_left.json" for d in dirs]
    assert all(p["left_image"].endswith(f"{d.name}/left.png") for p, d in zip(pairs, dirs))
    # the annotated images are named as the results, one pair each (they overwrote each other before)
    assert sorted(f.name for f in ann.iterdir()) == sorted(f"{d.name}_left_{side}_annotated.png"
                                                           for d in dirs for side in ("left", "right"))


def test_locate_with_opencv_stereo_calib_files(tmp_path, data, capsys):
    """The two files OpenCV's stereo_calib sample writes (no image size in them): the size comes from the images,
    and the targets are those of the same calibration in JSON."""
    import cv2
    _, dirs = data
    d = dirs[0]
    cal = io.read_calibration(d / "calib.json")
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in (("M1", cal.left.K), ("D1", cal.left.dist), ("M2", cal.right.K), ("D2", cal.right.dist)):
        fs.write(k, np.asarray(v, float).reshape(1, -1) if k.startswith("D") else np.asarray(v, float))
    fs.release()
    fs = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", np.asarray(cal.R, float))
    fs.write("T", np.asarray(cal.T, float).reshape(3, 1))
    fs.release()
    from pestloc.errors import CalibrationError
    with pytest.raises(CalibrationError, match="image_size"):
        io.read_calibration(tmp_path / "intrinsics.yml")
    outs = {}
    for name, c in (("json", d / "calib.json"), ("yml", tmp_path / "intrinsics.yml")):
        outs[name] = tmp_path / f"{name}.json"
        assert main(["locate", str(d / "left.png"), str(d / "right.png"), "--calib", str(c),
                     "--out", str(outs[name]), "--workers", "1"]) == 0
    a, b = (json.loads(outs[k].read_text())["targets"] for k in ("json", "yml"))
    # images of another size than the calibration's: refused (its principal point falls outside them)
    half = tmp_path / "half"
    half.mkdir()
    for side in ("left", "right"):
        img = io.read_image(d / f"{side}.png")
        io.write_image(half / f"{side}.png", img[: img.shape[0] // 2, : img.shape[1] // 2])
    assert main(["locate", str(half / "left.png"), str(half / "right.png"), "--calib", str(tmp_path / "intrinsics.yml"),
                 "--out", str(tmp_path / "h.json")]) == 2
    # a missing image is named as such, not as a missing image size
    capsys.readouterr()
    assert main(["locate", str(tmp_path / "nope.png"), str(d / "right.png"), "--calib",
                 str(tmp_path / "intrinsics.yml"), "--out", str(tmp_path / "n.json")]) == 2
    _one_line_error(capsys, "not found")
    assert a and len(a) == len(b) and any(t["xyz_mm"] for t in a)
    for ta, tb in zip(a, b):
        assert (ta["xyz_mm"] is None) == (tb["xyz_mm"] is None) and ta["fire"] == tb["fire"]
        if ta["xyz_mm"] is not None:
            assert ta["xyz_mm"] == pytest.approx(tb["xyz_mm"], abs=2e-3)


def test_a_pair_where_no_larva_matches_warns(tmp_path, data, capsys):
    """The left image given twice (or a pair swapped): every larva unmatched inside the disparity range gives the
    warning `no_match` and a hint on stderr; a good pair gives neither."""
    _, dirs = data
    d = next(d for d in dirs if len(json.loads((d / "gt.json").read_text())["larvae"]) >= 2)
    for right, warned in ((d / "left.png", True), (d / "right.png", False)):
        out = tmp_path / "r.json"
        assert main(["locate", str(d / "left.png"), str(right), "--calib", str(d / "calib.json"), "--out", str(out),
                     "--workers", "1"]) == 0
        r = json.loads(out.read_text())
        err = capsys.readouterr().err
        assert ("no_match" in r["warnings"]) == warned and ("swapped" in err) == warned, (r["warnings"], err)
        if warned:
            assert len(r["targets"]) >= 2 and not any(t["fire"] for t in r["targets"])


def test_one_pair_whose_names_hold_glob_characters(tmp_path, data, capsys):
    """Two files are one pair, whatever their names: "left[1].png" is not a pattern here."""
    _, dirs = data
    d = dirs[0]
    shutil.copy(d / "left.png", tmp_path / "left[1].png")
    shutil.copy(d / "right.png", tmp_path / "right[1].png")
    out = tmp_path / "r.json"
    rc = main(["locate", str(tmp_path / "left[1].png"), str(tmp_path / "right[1].png"),
               "--calib", str(d / "calib.json"), "--out", str(out)])
    assert rc == 0 and out.is_file()
    assert json.loads(out.read_text())["format"] == "pestloc.result/1"
    capsys.readouterr()                          # a mistyped right image: said so, in one line
    assert main(["locate", str(tmp_path / "left[1].png"), str(tmp_path / "right[2].png"),
                 "--calib", str(d / "calib.json"), "--out", str(tmp_path / "r2.json")]) == 2
    _one_line_error(capsys, "no right images found", "right[2].png")


def test_usage_error_is_not_a_traceback(capsys):
    assert main(["locate"]) == 2
    assert "Traceback" not in capsys.readouterr().err


def test_demo_runs(tmp_path, capsys):
    rc = main(["demo", "--out", str(tmp_path / "demo"), "--scenes", "2", "--seed", "3"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "synthetic" in out and "precision" in out
    rep = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert rep["format"] == "pestloc.evaluation/1" and rep["scenes"] == 2
    assert any((tmp_path / "demo" / "annotated").glob("*_left_annotated.png"))


def test_locate_with_centroid_search(tmp_path, data, monkeypatch):
    """--centroid-search pairs each target with the right view's instance: same points as without it."""
    from pestloc.pipeline import Locator
    _, dirs = data
    d = next(d for d in dirs if any(g["visible_px"] > 500 for g in json.loads((d / "gt.json").read_text())["larvae"]))
    base = ["locate", str(d / "left.png"), str(d / "right.png"), "--calib", str(d / "calib.json"),
            "--segmenter", "truth"]
    paired = []
    orig = Locator._centroid_disparities

    def spy(self, left_inst, right_inst):
        out = orig(self, left_inst, right_inst)
        paired.append(int(np.isfinite(out).sum()))
        return out
    monkeypatch.setattr(Locator, "_centroid_disparities", spy)
    assert main(base + ["--out", str(tmp_path / "a.json")]) == 0
    assert not paired
    assert main(base + ["--centroid-search", "--out", str(tmp_path / "b.json")]) == 0
    assert paired and paired[0] >= 1
    a = json.loads((tmp_path / "a.json").read_text())["targets"]
    b = json.loads((tmp_path / "b.json").read_text())["targets"]
    assert len(a) == len(b) and any(t["xyz_mm"] for t in b)
    assert sum(bool(t["xyz_mm"]) for t in a) == sum(bool(t["xyz_mm"]) for t in b)
    for ta, tb in zip(a, b):
        if ta["xyz_mm"] and tb["xyz_mm"]:
            np.testing.assert_allclose(ta["xyz_mm"], tb["xyz_mm"], atol=0.05)


def test_locate_continuation_check_is_opt_in(tmp_path, data, monkeypatch):
    """--continuation-check runs the end test on every target; without it the test is never asked."""
    from pestloc import pipeline
    _, dirs = data
    d = dirs[0]
    base = ["locate", str(d / "left.png"), str(d / "right.png"), "--calib", str(d / "calib.json"),
            "--segmenter", "truth"]
    asked = []
    orig = pipeline.body_goes_on

    def spy(*a, **k):
        asked.append(1)
        return orig(*a, **k)
    monkeypatch.setattr(pipeline, "body_goes_on", spy)
    assert main(base + ["--out", str(tmp_path / "a.json")]) == 0
    assert not asked
    assert main(base + ["--continuation-check", "--out", str(tmp_path / "b.json")]) == 0
    n = len(json.loads((tmp_path / "b.json").read_text())["targets"])
    assert n >= 1 and len(asked) >= 1


def test_locate_max_body_length_option(tmp_path, data):
    """--max-body-length-mm below the larvae's length blocks every shot (too_long); 0 turns the limit off."""
    _, dirs = data
    d = dirs[0]
    base = ["locate", str(d / "left.png"), str(d / "right.png"), "--calib", str(d / "calib.json"),
            "--segmenter", "truth"]
    assert main(base + ["--out", str(tmp_path / "a.json"), "--max-body-length-mm", "0"]) == 0
    assert main(base + ["--out", str(tmp_path / "b.json"), "--max-body-length-mm", "1"]) == 0
    from pestloc.commands.locate import build_locator
    for value, expected in ((0.0, None), (40.0, 40.0), (55.5, 55.5)):
        loc, _ = build_locator(d / "calib.json", "nir", (400.0, 600.0), None, 2.0, None,
                               max_body_length_mm=value)
        assert loc.config.max_body_length_mm == expected
    a, b = (json.loads((tmp_path / f).read_text())["targets"] for f in ("a.json", "b.json"))
    located = [t for t in a if t["xyz_mm"] is not None]
    assert located and all("too_long" not in t["flags"] for t in a)
    assert all("too_long" in t["flags"] and not t["fire"] for t in b if t["xyz_mm"] is not None)


def test_locate_with_a_fitted_nir_acceptance_model(tmp_path, data, capsys):
    """--nir-acceptance takes the shipped model or a `pestloc fit-nir` file, which decides what is kept."""
    from dataclasses import replace

    from pestloc.segmentation.acceptance import AcceptanceModel, shipped_acceptance
    _, dirs = data
    d = dirs[0]
    base = ["locate", str(d / "left.png"), str(d / "right.png"), "--calib", str(d / "calib.json")]
    assert main(base + ["--out", str(tmp_path / "a.json")]) == 0
    n_default = len(json.loads((tmp_path / "a.json").read_text())["targets"])
    assert n_default >= 1
    strict = tmp_path / "strict.json"
    replace(shipped_acceptance(), intercept=-1e3).save(strict)         # no candidate is a larva
    assert main(base + ["--nir-acceptance", str(strict), "--out", str(tmp_path / "b.json")]) == 0
    assert json.loads((tmp_path / "b.json").read_text())["targets"] == []
    shipped = tmp_path / "shipped.json"
    shipped_acceptance().save(shipped)
    assert AcceptanceModel.load(shipped) == shipped_acceptance()
    assert main(base + ["--nir-acceptance", str(shipped), "--out", str(tmp_path / "c.json")]) == 0
    assert main(base + ["--nir-acceptance", "shipped", "--out", str(tmp_path / "f.json")]) == 0
    assert main(base + ["--segmenter", "nir-learned", "--out", str(tmp_path / "g.json")]) == 0
    assert main(base + ["--out", str(tmp_path / "h.json")]) == 0           # nir: the shipped model by default
    c, f, g, h = (json.loads((tmp_path / n).read_text())["targets"] for n in ("c.json", "f.json", "g.json", "h.json"))
    assert len(c) >= 1
    assert [t["mask_rle"] for t in c] == [t["mask_rle"] for t in f] == [t["mask_rle"] for t in g] == [
        t["mask_rle"] for t in h]
    assert main(base + ["--segmenter", "nir-thresholds", "--out", str(tmp_path / "i.json")]) == 0
    from pestloc.io import read_calibration, read_image
    from pestloc.pipeline import Locator
    from pestloc.rectification import StereoRig
    from pestloc.results import to_result_dict
    loc = Locator(StereoRig.from_calibration(read_calibration(d / "calib.json"), warn=False),
                  segmenter="nir-thresholds")
    want = to_result_dict(loc.locate(read_image(d / "left.png"), read_image(d / "right.png")))["targets"]
    got = json.loads((tmp_path / "i.json").read_text())["targets"]
    assert got and [t["mask_rle"] for t in got] == [t["mask_rle"] for t in want]     # the hand-set rule's
    assert [t["score"] for t in got] == [t["score"] for t in want]       # scores: the darkness level's, and
    assert [t["score"] for t in got] != [t["score"] for t in h]          # not the learned probabilities
    assert all(0 <= t["score"] <= 1 for t in c)
    capsys.readouterr()
    assert main(base + ["--nir-acceptance", str(tmp_path / "none.json"), "--out", str(tmp_path / "d.json")]) == 2
    _one_line_error(capsys, "none.json")
    assert main(base + ["--segmenter", "otsu", "--nir-acceptance", str(shipped), "--out", str(tmp_path / "e.json")]) == 2
    _one_line_error(capsys, "--nir-acceptance")
    assert main(base + ["--segmenter", "nir-thresholds", "--nir-acceptance", str(shipped),
                        "--out", str(tmp_path / "e.json")]) == 2
    _one_line_error(capsys, "--nir-acceptance")
    bad = shipped_acceptance().to_dict()
    bad["candidates"] = {"refine_fractions": [0.6, 0.5], "open_fractions": [0.6], "select": "first"}
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    assert main(base + ["--nir-acceptance", str(tmp_path / "bad.json"), "--out", str(tmp_path / "e.json")]) == 2
    _one_line_error(capsys, "bad.json", "malformed")


def test_locate_edge_refiner_option(tmp_path, data, capsys):
    """--edge-refiner (maskrcnn, nir): 'shipped' changes the masks of the same detections, 'none' is off,
    a bad file or another segmenter is one clear error."""
    _, dirs = data
    d = dirs[0]
    base = ["locate", str(d / "left.png"), str(d / "right.png"), "--calib", str(d / "calib.json"),
            "--segmenter", "maskrcnn"]
    assert main(base + ["--edge-refiner", "none", "--out", str(tmp_path / "a.json")]) == 0
    assert main(base + ["--edge-refiner", "shipped", "--out", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / n).read_text())["targets"] for n in ("a.json", "b.json"))
    assert len(a) == len(b) >= 1
    assert [t["score"] for t in a] == [t["score"] for t in b]
    assert [t["mask_rle"] for t in a] != [t["mask_rle"] for t in b]
    capsys.readouterr()
    assert main(base + ["--edge-refiner", str(tmp_path / "missing.onnx"), "--out", str(tmp_path / "c.json")]) != 0
    _one_line_error(capsys, "does not exist")
    assert main(base[:-2] + ["--segmenter", "otsu", "--edge-refiner", "shipped", "--out", str(tmp_path / "c.json")]) != 0
    _one_line_error(capsys, "--edge-refiner is for --segmenter maskrcnn or nir")
    assert main(base + ["--edge-refiner", " ", "--out", str(tmp_path / "c.json")]) != 0
    _one_line_error(capsys, "--edge-refiner must be")
    from pestloc.commands.locate import build_locator
    for seg, acc, want_acc in (("nir-thresholds", None, False), ("nir", "shipped", True), ("nir-learned", None, True)):
        loc, _ = build_locator(d / "calib.json", seg, (400.0, 600.0), None, 2.0, None, nir_acceptance=acc,
                               edge_refiner="shipped")
        assert loc.segmenter._edge is not None and (loc.segmenter.config.acceptance is not None) == want_acc
    nir = base[:-2]                                   # nir, the default segmenter, takes it too
    assert main(nir + ["--out", str(tmp_path / "d.json")]) == 0
    assert main(nir + ["--edge-refiner", "shipped", "--out", str(tmp_path / "e.json")]) == 0
    d_, e_ = (json.loads((tmp_path / n).read_text())["targets"] for n in ("d.json", "e.json"))
    assert len(d_) == len(e_) >= 1 and [t["score"] for t in d_] == [t["score"] for t in e_]
    assert [t["mask_rle"] for t in d_] != [t["mask_rle"] for t in e_]


def test_batch_in_one_process_gives_the_same_results(tmp_path, data):
    root, dirs = data
    outs = {}
    for w in ("1", "2"):
        out = tmp_path / f"out{w}"
        assert main(["locate", str(root / "scene_*" / "left.png"), str(root / "scene_*" / "right.png"),
                     "--calib", str(dirs[0] / "calib.json"), "--out", str(out), "--workers", w]) == 0
        outs[w] = [{k: v for k, v in json.loads(p.read_text()).items() if k != "timings_ms"}
                   for p in sorted(out.glob("scene_*_left.json"))]
    assert len(outs["1"]) == len(dirs) and outs["1"] == outs["2"]


def test_set_workers_reaches_the_segmenter():
    from pestloc.commands.locate import set_workers
    from pestloc.pipeline import Locator
    from pestloc.rectification import StereoRig
    from pestloc.synthetic import default_calibration
    loc = Locator(StereoRig.from_calibration(default_calibration(rng=0), warn=False))
    set_workers(loc, 1)
    assert loc.workers == 1 and loc.segmenter.workers == 1
