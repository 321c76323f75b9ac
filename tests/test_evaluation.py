"""Evaluation metrics on hand-made scenes whose answers are known exactly."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
from pycocotools import mask as mask_utils

from pestloc.cli import main
from pestloc.commands.evaluate import match_result_to_scene
from pestloc.evaluation import (EvaluationConfig, SceneTruth, evaluate, greedy_match, mask_iou_matrix,
                                validate_gt)
from pestloc.io import write_image, write_json

H, W = 60, 80  # H != W on purpose

# larva id -> (row slice, col slice): rectangles, areas 300, 200, 300
BOXES = {1: (slice(5, 15), slice(10, 40)), 2: (slice(30, 50), slice(50, 60)), 3: (slice(40, 55), slice(5, 25))}
STRIKE = {1: [10.0, -20.0, 500.0], 2: [-30.0, 15.0, 420.0], 3: [5.0, 40.0, 470.0]}
RADIUS = {1: 1.0, 2: 1.5, 3: 2.0}
LEFT_PX = {1: [25.0, 10.0], 2: [55.0, 40.0], 3: [15.0, 47.0]}
FLAGS = {1: [], 2: ["curled"], 3: ["occluded", "curled"]}


def _instances(ids=(1, 2, 3)) -> np.ndarray:
    inst = np.zeros((H, W), np.uint16)
    for k in ids:
        inst[BOXES[k]] = k
    return inst


def _gt(ids=(1, 2, 3), distractors=()) -> dict:
    return {"larvae": [{"id": k, "strike_point_mm": STRIKE[k], "radius_mm": RADIUS[k], "left_px": LEFT_PX[k],
                        "body_width_px": 10.0, "flags": FLAGS[k]} for k in ids],
            "distractors": list(distractors), "difficulty": "default", "seed": 1}


def _rle(mask: np.ndarray) -> dict:
    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [int(v) for v in r["size"]], "counts": r["counts"].decode("ascii")}


def _box_mask(rows: slice, cols: slice) -> np.ndarray:
    m = np.zeros((H, W), bool)
    m[rows, cols] = True
    return m


def _target(tid: int, mask: np.ndarray, xyz, left_px=None, score=0.9) -> dict:
    rows, cols = np.nonzero(mask)
    return {"id": tid, "left_px": left_px, "xyz_mm": xyz, "score": score, "fire": True, "flags": [],
            "bbox_px": [int(cols.min()), int(rows.min()), int(np.ptp(cols)) + 1, int(np.ptp(rows)) + 1],
            "mask_rle": _rle(mask)}


def _perfect(ids=(1, 2, 3)) -> dict:
    targets = [_target(i + 1, _box_mask(*BOXES[k]), STRIKE[k], LEFT_PX[k], score=0.9 - 0.1 * i)
               for i, k in enumerate(ids)]
    return {"format": "pestloc.result/1", "image_size": [W, H], "left_image": "scene_000/left.png",
            "targets": targets}


def _scene(name="scene_000", ids=(1, 2, 3), distractors=()) -> SceneTruth:
    return SceneTruth(name, _gt(ids, distractors), _instances(ids))


def _json_ok(report: dict) -> None:
    json.dumps(report, allow_nan=False)  # raises on NaN / inf


# ------------------------------------------------------------- matching
def test_perfect_result_scores_one():
    rep = evaluate([_scene()], [_perfect()])
    _json_ok(rep)
    d = rep["detection"]
    assert (d["n_gt"], d["tp"], d["fp"], d["fn"]) == (3, 3, 0, 0)
    assert d["precision"] == d["recall"] == d["f1"] == 1.0
    for ax in ("x", "y", "z", "xy_plane", "xyz"):
        assert rep["errors_mm"][ax]["mean"] == 0.0 and rep["errors_mm"][ax]["max"] == 0.0
    assert rep["errors_mm"]["z"]["mape_pct"] == 0.0
    assert rep["strike"] == {"spot_diameter_mm": 2.8, "hit_rate": 1.0, "hits": 3, "fired": 3, "fired_hits": 3,
                             "fired_fp": 0}
    assert rep["segmentation"] == {"ap": 1.0, "ap50": 1.0, "ap75": 1.0, "ranking": "targets"}
    assert [t["iou"] for t in rep["per_target"]] == [1.0, 1.0, 1.0]
    assert rep["fp_per_empty_frame"] is None
    assert rep["format"] == "pestloc.evaluation/1" and rep["scenes"] == 1


def test_one_miss():
    res = _perfect()
    del res["targets"][1]  # larva 2 not found
    rep = evaluate([_scene()], [res])
    d = rep["detection"]
    assert (d["tp"], d["fp"], d["fn"]) == (2, 0, 1)
    assert d["precision"] == 1.0 and d["recall"] == pytest.approx(2 / 3)
    assert d["f1"] == pytest.approx(0.8)
    assert rep["strike"]["hit_rate"] == pytest.approx(2 / 3)  # a miss counts as a miss
    fn = [t for t in rep["per_target"] if t["match"] == "fn"]
    assert len(fn) == 1 and fn[0]["gt_id"] == 2 and fn[0]["target_id"] is None and fn[0]["error_mm"] is None
    assert rep["by_flag"]["curled"]["detection"]["recall"] == 0.5
    assert rep["unflagged"]["detection"]["recall"] == 1.0


def test_one_false_positive_lowers_precision_and_ap():
    res = _perfect()
    fp = _target(9, _box_mask(slice(0, 4), slice(70, 80)), [0.0, 0.0, 450.0], score=0.99)
    res["targets"].append(fp)
    rep = evaluate([_scene()], [res])
    d = rep["detection"]
    assert (d["tp"], d["fp"], d["fn"]) == (3, 1, 0)
    assert d["precision"] == 0.75 and d["recall"] == 1.0
    # the FP has the top score: interpolated precision is 3/4 at every recall level
    assert rep["segmentation"]["ap"] == pytest.approx(0.75)
    assert rep["segmentation"]["ap50"] == pytest.approx(0.75)
    fps = [t for t in rep["per_target"] if t["match"] == "fp"]
    assert len(fps) == 1 and fps[0]["target_id"] == 9 and fps[0]["gt_id"] is None
    # subsets do not count FPs: they cannot be attributed to a flag or depth
    assert rep["unflagged"]["detection"]["fp"] is None and rep["unflagged"]["detection"]["precision"] is None


def test_ap_over_the_ranked_detections_sees_the_larvae_below_the_operating_threshold():
    """COCO's AP ranks every scored detection; the targets stop at the operating threshold."""
    res = _perfect(ids=(1, 3))                      # larva 2 missed at the operating point
    low = _target(7, _box_mask(*BOXES[2]), None, score=0.4)
    ranked = [[dict(t) for t in res["targets"]] + [low]]
    by_targets = evaluate([_scene()], [res])
    by_ranked = evaluate([_scene()], [res], ranked=ranked)
    assert by_targets["segmentation"]["ranking"] == "targets"
    assert by_ranked["segmentation"]["ranking"] == "ranked"
    assert by_targets["segmentation"]["ap50"] == pytest.approx(2 / 3, abs=0.01)   # recall stops at 2/3
    assert by_ranked["segmentation"]["ap50"] == pytest.approx(1.0)
    # detection counts still come from the targets
    assert by_ranked["detection"] == by_targets["detection"] and by_ranked["detection"]["fn"] == 1
    with pytest.raises(ValueError, match="one list per scene"):
        evaluate([_scene()], [res], ranked=[])


def test_swapped_xyz_are_scored_by_mask_iou_not_target_order():
    res = _perfect(ids=(1, 2))
    t1, t2 = res["targets"]
    t1["xyz_mm"], t2["xyz_mm"] = STRIKE[2], STRIKE[1]  # masks right, 3D points swapped
    rep = evaluate([_scene(ids=(1, 2))], [res])
    per = {t["gt_id"]: t for t in rep["per_target"]}
    assert per[1]["target_id"] == 1 and per[2]["target_id"] == 2
    assert per[1]["error_mm"] == pytest.approx(np.subtract(STRIKE[2], STRIKE[1]).tolist())
    assert per[2]["error_mm"] == pytest.approx(np.subtract(STRIKE[1], STRIKE[2]).tolist())
    assert rep["errors_mm"]["x"]["max"] == pytest.approx(40.0)
    assert rep["strike"]["hit_rate"] == 0.0
    assert rep["detection"]["tp"] == 2


def test_reversed_target_order_still_matches_by_iou():
    res = _perfect(ids=(1, 2))
    res["targets"].reverse()  # target id 2 (larva 2's mask) comes first
    rep = evaluate([_scene(ids=(1, 2))], [res])
    per = {t["gt_id"]: t for t in rep["per_target"]}
    assert per[1]["target_id"] == 1 and per[2]["target_id"] == 2
    assert rep["errors_mm"]["xyz"]["max"] == 0.0


def test_iou_below_threshold_is_fp_and_fn():
    res = _perfect(ids=(1,))
    res["targets"][0] = _target(1, _box_mask(slice(5, 15), slice(25, 55)), STRIKE[1])  # IoU 150/450
    rep = evaluate([_scene(ids=(1,))], [res])
    assert (rep["detection"]["tp"], rep["detection"]["fp"], rep["detection"]["fn"]) == (0, 1, 1)
    fn = rep["per_target"][0]
    assert fn["match"] == "fn" and fn["iou"] == pytest.approx(1 / 3)
    assert rep["errors_mm"]["xyz"]["mean"] is None and rep["errors_mm"]["n"] == 0
    loose = evaluate([_scene(ids=(1,))], [res], config=EvaluationConfig(iou_threshold=0.3))
    assert loose["detection"]["tp"] == 1


def test_greedy_matching_is_one_to_one_best_first():
    res = _perfect(ids=(1,))
    worse = _target(2, _box_mask(slice(5, 15), slice(10, 34)), [0, 0, 0])  # IoU 0.8
    res["targets"].insert(0, worse)
    rep = evaluate([_scene(ids=(1,))], [res])
    assert (rep["detection"]["tp"], rep["detection"]["fp"]) == (1, 1)
    assert rep["per_target"][0]["target_id"] == 1 and rep["per_target"][0]["iou"] == 1.0
    assert greedy_match(np.array([[0.9, 0.8], [0.85, 0.0]])) == [(0, 0)]
    assert greedy_match(np.zeros((0, 3))) == []


def test_mask_iou_matrix_values():
    inst = _instances()
    m = _box_mask(slice(5, 15), slice(10, 25)) | _box_mask(slice(30, 40), slice(50, 60))
    iou, masks = mask_iou_matrix([{"mask_rle": _rle(m)}], inst, [1, 2, 3])
    # |t| = 250; with 1: 150 / (250 + 300 - 150); with 2: 100 / (250 + 200 - 100)
    assert iou[0] == pytest.approx([150 / 400, 100 / 350, 0.0])
    assert masks[0].sum() == 250


def test_rle_counts_as_bytes_or_uncompressed_list():
    res = _perfect(ids=(1, 2))
    res["targets"][0]["mask_rle"]["counts"] = res["targets"][0]["mask_rle"]["counts"].encode("ascii")
    runs, cur, n = [], 0, 0  # uncompressed COCO RLE: column-major runs, zeros first
    for v in _box_mask(*BOXES[2]).ravel(order="F"):
        if v == cur:
            n += 1
        else:
            runs, cur, n = runs + [n], v, 1
    runs.append(n)
    res["targets"][1]["mask_rle"] = {"size": [H, W], "counts": runs}
    rep = evaluate([_scene(ids=(1, 2))], [res])
    assert rep["detection"]["tp"] == 2 and [t["iou"] for t in rep["per_target"]] == [1.0, 1.0]


def test_targets_without_masks_fall_back_to_box_iou():
    res = _perfect(ids=(1, 2))
    for t in res["targets"]:
        del t["mask_rle"]
    rep = evaluate([_scene(ids=(1, 2))], [res])
    assert rep["detection"]["tp"] == 2
    assert rep["segmentation"] is None  # no masks: no mask AP


# -------------------------------------------------------------- metrics
def test_errors_mape_and_z_bias_by_radius_band():
    res = _perfect()
    offsets = {1: [0.3, -0.4, 0.5], 2: [-0.6, 0.8, -0.3], 3: [0.0, 0.0, 0.0]}
    for t, k in zip(res["targets"], (1, 2, 3)):
        t["xyz_mm"] = (np.add(STRIKE[k], offsets[k])).tolist()
    rep = evaluate([_scene()], [res])
    e = rep["errors_mm"]
    assert e["x"]["mean"] == pytest.approx(0.3) and e["x"]["max"] == pytest.approx(0.6)
    assert e["x"]["rmse"] == pytest.approx(math.sqrt((0.09 + 0.36) / 3))
    assert e["xy_plane"]["max"] == pytest.approx(1.0) and e["xy_plane"]["mean"] == pytest.approx(0.5)
    assert e["z"]["mape_pct"] == pytest.approx((0.5 / 500 + 0.3 / 420) / 3 * 100)
    assert e["xyz"]["max"] == pytest.approx(math.sqrt(0.36 + 0.64 + 0.09))
    zb = rep["z_bias_by_radius_mm"]
    assert zb["0.75-1.25"] == pytest.approx(0.5) and zb["1.25-1.75"] == pytest.approx(-0.3)
    assert zb["1.75-2.25"] == pytest.approx(0.0)
    assert list(zb) == ["0.75-1.25", "1.25-1.75", "1.75-2.25"]


def test_hit_rate_uses_spot_radius_in_3d():
    res = _perfect(ids=(1, 2))
    res["targets"][0]["xyz_mm"] = np.add(STRIKE[1], [0.0, 0.0, 1.39]).tolist()  # inside 1.4 mm
    res["targets"][1]["xyz_mm"] = np.add(STRIKE[2], [1.0, 1.0, 0.0]).tolist()   # 1.414 mm: outside
    res["targets"][0]["fire"] = False
    res["targets"].append(_target(3, _box_mask(slice(0, 3), slice(0, 3)), [0, 0, 500]))  # fires at nothing
    rep = evaluate([_scene(ids=(1, 2))], [res])
    assert rep["strike"]["hit_rate"] == 0.5 and rep["strike"]["hits"] == 1
    # fired: the miss (1.414 mm) fired, the hit did not, and one FP fired
    assert (rep["strike"]["fired"], rep["strike"]["fired_hits"], rep["strike"]["fired_fp"]) == (1, 0, 1)


def test_null_or_nan_xyz_is_tp_without_error_and_a_strike_miss():
    res = _perfect()
    res["targets"][0]["xyz_mm"] = None
    res["targets"][1]["xyz_mm"] = [float("nan"), 1.0, 2.0]
    rep = evaluate([_scene()], [res])
    _json_ok(rep)
    assert rep["detection"]["tp"] == 3
    assert rep["errors_mm"]["n"] == 1 and rep["strike"]["hit_rate"] == pytest.approx(1 / 3)
    assert [t["error_mm"] is None for t in rep["per_target"]] == [True, True, False]


def test_errors_over_body_width():
    res = _perfect(ids=(1, 2))
    res["targets"][0]["left_px"] = [LEFT_PX[1][0] + 2.0, LEFT_PX[1][1] - 1.0]  # width 10 px
    rep = evaluate([_scene(ids=(1, 2))], [res])
    bw = rep["errors_over_body_width"]
    assert bw["x"] == {"mean": pytest.approx(0.1), "max": pytest.approx(0.2)}
    assert bw["y"] == {"mean": pytest.approx(0.05), "max": pytest.approx(0.1)}


def test_subsets_by_flag_and_depth():
    rep = evaluate([_scene()], [_perfect()])
    assert rep["unflagged"]["detection"]["n_gt"] == 1
    assert {k: v["detection"]["n_gt"] for k, v in rep["by_flag"].items()} == {"curled": 2, "occluded": 1}
    assert {k: v["detection"]["n_gt"] for k, v in rep["by_depth_mm"].items()} == \
        {"400-450": 1, "450-500": 1, "500-550": 1}
    assert rep["per_target"][2]["flags"] == ["occluded", "curled"]


# ---------------------------------------------------------- edge cases
def test_empty_frames_with_false_positive():
    fp = _target(1, _box_mask(slice(0, 5), slice(0, 5)), [0.0, 0.0, 500.0])
    empty = [SceneTruth(f"scene_00{i}", {"larvae": []}, np.zeros((H, W), np.uint16)) for i in range(2)]
    rep = evaluate(empty, [{"targets": [fp]}, {"targets": []}])
    _json_ok(rep)
    assert rep["fp_per_empty_frame"] == 0.5 and rep["empty_frames"] == 2
    d = rep["detection"]
    assert (d["n_gt"], d["fp"], d["precision"], d["recall"], d["f1"]) == (0, 1, 0.0, None, None)
    assert rep["strike"]["hit_rate"] is None and rep["segmentation"]["ap"] is None
    # mixed: one scene with larvae, one empty frame
    rep = evaluate([_scene(), empty[0]], [_perfect(), {"targets": [fp]}])
    assert rep["fp_per_empty_frame"] == 1.0 and rep["detection"]["precision"] == 0.75


def test_no_targets_and_missing_result():
    rep = evaluate([_scene(), _scene("scene_001", ids=(1,))], [{"targets": []}, None])
    _json_ok(rep)
    d = rep["detection"]
    assert (d["tp"], d["fp"], d["fn"], d["recall"], d["precision"], d["f1"]) == (0, 0, 4, 0.0, None, None)
    assert rep["errors_mm"]["xyz"] == {"mean": None, "max": None, "rmse": None}
    assert rep["errors_mm"]["z"]["mape_pct"] is None
    assert rep["z_bias_by_radius_mm"]["0.75-1.25"] is None
    assert rep["strike"]["hit_rate"] == 0.0 and rep["segmentation"]["ap"] == 0.0
    assert all(t["iou"] is None for t in rep["per_target"])


def test_fp_on_distractors_by_kind():
    dis = [{"kind": "larva_shaped_hole", "bbox_px": [60, 0, 20, 10]}, {"kind": "leaf_vein", "bbox_px": [0, 20, 5, 5]}]
    res = _perfect(ids=(1,))
    res["targets"].append(_target(5, _box_mask(slice(2, 6), slice(65, 75)), None))   # on the hole
    res["targets"].append(_target(6, _box_mask(slice(55, 60), slice(70, 80)), None))  # elsewhere
    rep = evaluate([_scene(ids=(1,), distractors=dis)], [res])
    assert rep["fp_on_distractors"] == {"larva_shaped_hole": 1, "leaf_vein": 0}
    assert rep["detection"]["fp"] == 2


# ---------------------------------------------------------- validation
def test_validation_errors():
    with pytest.raises(ValueError, match="strike_point_mm"):
        validate_gt({"larvae": [{"id": 1, "strike_point_mm": [1, 2]}]})
    with pytest.raises(ValueError, match="appears twice"):
        validate_gt({"larvae": [{"id": 1, "strike_point_mm": [1, 2, 3]}] * 2})
    with pytest.raises(ValueError, match="larvae"):
        validate_gt({"distractors": []})
    with pytest.raises(ValueError, match="distractor 0"):
        validate_gt({"larvae": [], "distractors": [{"kind": "x"}]})
    with pytest.raises(ValueError, match="2D integer"):
        SceneTruth("s", _gt(), np.zeros((H, W, 3), np.uint16))
    with pytest.raises(ValueError, match="one entry per scene"):
        evaluate([_scene()], [])
    res = _perfect()
    res["targets"][0]["mask_rle"]["size"] = [W, H]
    with pytest.raises(ValueError, match="size"):
        evaluate([_scene()], [res])
    with pytest.raises(ValueError, match="format"):
        evaluate([_scene()], [{"format": "pestloc.batch/1", "targets": []}])
    with pytest.raises(ValueError, match="image_size"):
        evaluate([_scene()], [{"image_size": [H, W], "targets": []}])
    with pytest.raises(ValueError, match="iou_threshold"):
        EvaluationConfig(iou_threshold=0.0)
    for key, bad, needle in (("xyz_mm", "abc", "xyz_mm"), ("xyz_mm", [1, 2], "xyz_mm"), ("fire", "yes", "fire")):
        res = _perfect()                   # was scored as a fired, unlocated miss without a word
        res["targets"][0][key] = bad
        with pytest.raises(ValueError, match=needle):
            evaluate([_scene()], [res])


# --------------------------------------------------- pestloc evaluate
def _write_scenes(root: Path, n: int = 2) -> None:
    rng = np.random.default_rng(3)
    for i in range(n):
        d = root / f"scene_{i:03d}"
        write_json(d / "gt.json", _gt())
        write_image(d / "left_instances.png", _instances())
        write_image(d / "left.png", rng.integers(0, 255, (H, W), dtype=np.uint8))


def test_command_scores_saved_results(tmp_path, capsys):
    scenes, res_dir = tmp_path / "scenes", tmp_path / "results"
    _write_scenes(scenes)
    r0 = _perfect()
    r0["left_image"] = str(scenes / "scene_000" / "left.png")  # absolute, from this machine
    r1 = _perfect()
    r1["left_image"] = "D:\\runs\\scene_001\\left.png"          # from another machine
    r1["targets"][0]["xyz_mm"] = np.add(STRIKE[1], [0, 0, 2.0]).tolist()
    write_json(res_dir / "a.json", r0)
    write_json(res_dir / "sub" / "b.json", r1)
    write_json(res_dir / "summary.json", {"format": "pestloc.batch/1", "pairs": []})
    out, md, plots = tmp_path / "rep.json", tmp_path / "rep.md", tmp_path / "plots"
    rc = main(["evaluate", str(scenes), "--results", str(res_dir), "--out", str(out),
               "--markdown", str(md), "--plots", str(plots)])
    assert rc == 0
    rep = json.loads(out.read_text())
    assert rep["scenes"] == 2 and rep["detection"]["tp"] == 6 and rep["detection"]["fp"] == 0
    assert rep["strike"]["hit_rate"] == pytest.approx(5 / 6)
    assert rep["errors_mm"]["z"]["max"] == pytest.approx(2.0)
    assert rep["missing_results"] == [] and rep["warnings"] == []
    assert "| all | 6 | 6 | 0 | 0 |" in md.read_text()
    assert sorted(p.name for p in plots.iterdir()) == ["error_histograms.png", "errors_vs_depth.png",
                                                       "worst_cases.png"]
    assert "Detection" in capsys.readouterr().out


def test_command_missing_result_counts_as_missed(tmp_path):
    scenes, res_dir = tmp_path / "scenes", tmp_path / "results"
    _write_scenes(scenes)
    write_json(res_dir / "x.json", _perfect())  # left_image scene_000/left.png
    out = tmp_path / "rep.json"
    assert main(["evaluate", str(scenes), "--results", str(res_dir), "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["missing_results"] == ["scene_001"] and rep["detection"]["recall"] == 0.5
    assert rep["warnings"]


def test_command_errors(tmp_path, capsys):
    out = str(tmp_path / "rep.json")
    (tmp_path / "empty").mkdir()
    assert main(["evaluate", str(tmp_path / "empty"), "--results", str(tmp_path), "--out", out]) == 2
    assert "no scenes" in capsys.readouterr().err
    scenes = tmp_path / "scenes"
    _write_scenes(scenes, 1)
    res_dir = tmp_path / "results"
    res_dir.mkdir()
    assert main(["evaluate", str(scenes), "--results", str(res_dir), "--out", out]) == 2
    assert "no RESULT.json" in capsys.readouterr().err
    write_json(res_dir / "a.json", _perfect())
    write_json(res_dir / "b.json", _perfect())
    assert main(["evaluate", str(scenes), "--results", str(res_dir), "--out", out]) == 2
    assert "two results for scene_000" in capsys.readouterr().err
    # locating here needs calib.json (and the locator): a clear error either way
    assert main(["evaluate", str(scenes), "--out", out]) == 2
    assert "error:" in capsys.readouterr().err
    assert main(["evaluate", str(scenes), "--results", str(tmp_path / "nope"), "--out", out]) == 2
    assert "results folder not found" in capsys.readouterr().err
    bad = copy.deepcopy(_gt())
    bad["larvae"][0]["strike_point_mm"] = "here"
    write_json(scenes / "scene_000" / "gt.json", bad)
    assert main(["evaluate", str(scenes), "--results", str(res_dir), "--out", out]) == 2
    err = capsys.readouterr().err
    assert "gt.json" in err and "strike_point_mm" in err
    (scenes / "scene_000" / "gt.json").write_text("{not json")
    assert main(["evaluate", str(scenes), "--results", str(res_dir), "--out", out]) == 2
    assert "not valid JSON" in capsys.readouterr().err
    assert not Path(out).exists()


def test_match_result_to_scene_variants():
    names = ["scene_000", "scene_001", "day2/scene_000"]
    assert match_result_to_scene("scene_001/left.png", names) == 1
    assert match_result_to_scene("/mnt/x/day2/scene_000/left.png", names) == 2
    assert match_result_to_scene("/mnt/x/scene_000/left.png", names) == 0
    assert match_result_to_scene("/mnt/x/other/left.png", names) is None
    assert match_result_to_scene(None, names, fallback="scene_001.json") == 1


# ------------------------------------------- locating here (fake locator)
def _calib(cx: float = 41.0) -> dict:
    K = [[100.0, 0.0, cx], [0.0, 100.0, 29.0], [0.0, 0.0, 1.0]]
    return {"format": "pestloc.stereo-calibration/1", "image_size": [W, H],
            "left": {"K": K, "dist": [0.0] * 5}, "right": {"K": K, "dist": [0.0] * 5},
            "R": np.eye(3).tolist(), "T": [-50.0, 0.0, 0.0], "units": "mm"}


@pytest.fixture
def fake_pipeline(monkeypatch):
    """A stand-in ``pestloc.pipeline`` whose locator returns a perfect result."""
    import sys
    import types

    built = []

    class LocatorConfig:
        pass

    class Locator:
        def __init__(self, rig, *, segmenter, config):
            built.append((rig, segmenter))

        def locate_dict(self, left, right, *, left_image, right_image, instances=None):
            assert left.shape == (H, W) and right.shape == (H, W)
            assert instances is not None and len(instances) == 3  # truth: gt instances handed over
            if left_image.startswith("scene_002"):
                from pestloc.errors import InputError
                raise InputError("cannot segment")
            return dict(_perfect(), left_image=left_image, right_image=right_image)

    mod = types.ModuleType("pestloc.pipeline")
    mod.Locator, mod.LocatorConfig = Locator, LocatorConfig
    monkeypatch.setitem(sys.modules, "pestloc.pipeline", mod)
    return built


def _write_located_scenes(root: Path, calibs: list[dict]) -> None:
    _write_scenes(root, len(calibs))
    for i, c in enumerate(calibs):
        d = root / f"scene_{i:03d}"
        write_json(d / "calib.json", c)
        write_image(d / "right.png", np.zeros((H, W), np.uint8))


def test_command_locates_with_one_locator_per_calibration(tmp_path, fake_pipeline):
    scenes, out = tmp_path / "scenes", tmp_path / "rep.json"
    _write_located_scenes(scenes, [_calib(), _calib(), _calib(43.0)])
    assert main(["evaluate", str(scenes), "--segmenter", "truth", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert len(fake_pipeline) == 1 and fake_pipeline[0][1] == "truth"  # shared: first scene's calibration
    assert any("differs" in w for w in rep["warnings"]) and any("scene_002" in w for w in rep["warnings"])
    assert rep["detection"]["tp"] == 6 and rep["detection"]["fn"] == 3  # scene_002 failed: all missed
    assert rep["source"]["calibration"] == "shared" and rep["source"]["segmenter"] == "truth"
    fake_pipeline.clear()
    assert main(["evaluate", str(scenes), "--calib-per-scene", "--segmenter", "truth", "--out", str(out)]) == 0
    assert len(fake_pipeline) == 2  # two distinct calibrations, three scenes
    rep = json.loads(out.read_text())
    assert not any("differs" in w for w in rep["warnings"]) and rep["source"]["calibration"] == "per_scene"


def test_command_with_the_real_locator_runs_end_to_end(tmp_path, capsys):
    """The real pipeline API (no accuracy claim: the tiny scenes are noise)."""
    scenes, out = tmp_path / "scenes", tmp_path / "rep.json"
    _write_located_scenes(scenes, [_calib(), _calib()])
    assert main(["evaluate", str(scenes), "--segmenter", "truth", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["detection"]["tp"] == 6 and rep["segmentation"]["ap"] == pytest.approx(1.0)
    assert main(["evaluate", str(scenes), "--segmenter", "bogus", "--out", str(out)]) == 2
    assert "cannot build the locator" in capsys.readouterr().err


def test_command_takes_ap_over_the_segmenters_ranked_detections(tmp_path, monkeypatch):
    """A segmenter with `keep_ranked` (maskrcnn) hands `pestloc evaluate` its detections below the operating
    threshold: AP is computed over them (COCO's protocol), P/R/F1 over the targets."""
    import sys
    import types

    from pestloc.types import Instance

    class RankingSegmenter:
        keep_ranked = False
        last_ranked: list = []

    class LocatorConfig:
        pass

    class Locator:
        def __init__(self, rig, *, segmenter, config):
            self.segmenter = RankingSegmenter()

        def locate_dict(self, left, right, *, left_image, right_image, instances=None):
            assert self.segmenter.keep_ranked        # switched on by the evaluation
            # larva 3 only scored below the operating threshold: not a target, but ranked
            self.segmenter.last_ranked = [Instance(np.ones((r.stop - r.start, c.stop - c.start), bool),
                                                   (c.start, r.start), s)
                                          for (r, c), s in ((BOXES[1], 0.9), (BOXES[2], 0.8), (BOXES[3], 0.2))]
            return dict(_perfect(ids=(1, 2)), left_image=left_image, right_image=right_image)

    mod = types.ModuleType("pestloc.pipeline")
    mod.Locator, mod.LocatorConfig = Locator, LocatorConfig
    monkeypatch.setitem(sys.modules, "pestloc.pipeline", mod)
    scenes, out = tmp_path / "scenes", tmp_path / "rep.json"
    _write_located_scenes(scenes, [_calib(), _calib()])
    assert main(["evaluate", str(scenes), "--segmenter", "nir", "--out", str(out)]) == 0
    rep = json.loads(out.read_text())
    assert rep["detection"]["tp"] == 4 and rep["detection"]["fn"] == 2      # the targets: 2 of 3 per scene
    assert rep["segmentation"]["ranking"] == "ranked"
    assert rep["segmentation"]["ap50"] == pytest.approx(1.0)                 # all 3 larvae in the ranking
