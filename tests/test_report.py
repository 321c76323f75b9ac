"""Report rendering: rich tables, Markdown and PNG plots of an evaluation report."""

from __future__ import annotations

import copy

import cv2
import numpy as np
import pytest
from pycocotools import mask as mask_utils
from rich.console import Console

from pestloc.evaluation import SceneTruth, evaluate
from pestloc.io import write_image
from pestloc.report import print_summary, summary_tables, to_markdown, write_plots

H, W = 50, 70


def _rle(mask):
    r = mask_utils.encode(np.asfortranarray(mask.astype(np.uint8)))
    return {"size": [H, W], "counts": r["counts"].decode("ascii")}


@pytest.fixture(scope="module")
def case():
    inst = np.zeros((H, W), np.uint16)
    inst[5:15, 10:40] = 1
    inst[25:45, 45:55] = 2
    gt = {"larvae": [{"id": 1, "strike_point_mm": [1.0, 2.0, 480.0], "radius_mm": 1.2, "left_px": [25.0, 10.0],
                      "body_width_px": 10.0, "flags": []},
                     {"id": 2, "strike_point_mm": [-3.0, 4.0, 530.0], "radius_mm": 1.9, "left_px": [50.0, 35.0],
                      "body_width_px": 8.0, "flags": ["curled"]}],
          "distractors": [{"kind": "larva_shaped_hole", "bbox_px": [0, 40, 10, 10]}]}
    fp_mask = np.zeros((H, W), bool)
    fp_mask[42:48, 2:8] = True
    targets = [{"id": 1, "mask_rle": _rle(inst == 1), "xyz_mm": [1.5, 2.0, 481.0], "left_px": [26.0, 10.0],
                "score": 0.9, "fire": True, "flags": []},
               {"id": 2, "mask_rle": _rle(inst == 2), "xyz_mm": [-3.0, 4.2, 529.0], "left_px": [50.0, 36.0],
                "score": 0.8, "fire": False, "flags": ["curled"]},
               {"id": 3, "mask_rle": _rle(fp_mask), "xyz_mm": None, "score": 0.2, "fire": False, "flags": []}]
    result = {"format": "pestloc.result/1", "left_image": "scene_000/left.png", "targets": targets}
    report = evaluate([SceneTruth("scene_000", gt, inst)], [result])
    return report, inst, result


def test_summary_tables_and_rich_output(case):
    report, _, _ = case
    titles = [t for t, _, _ in summary_tables(report)]
    assert titles[0].startswith("Detection") and len(titles) == 4
    console = Console(record=True, width=160)
    print_summary(report, console=console)
    text = console.export_text()
    assert "0.667" in text  # precision 2 / 3
    assert "100.0 %" in text and "larva_shaped_hole" in text
    assert "unflagged" in text and "flag curled" in text and "depth mm 450-500" in text


def test_markdown_has_the_same_tables(case):
    report, _, _ = case
    md = to_markdown(report)
    assert md.startswith("# pestloc evaluation\n")
    assert "| all | 2 | 2 | 1 | 0 | 0.667 | 1.000 | 0.800 |" in md
    assert md.count("\n## ") == 4
    for line in md.splitlines():  # every table row has as many cells as its header
        if line.startswith("| metric"):
            assert line.count(" | ") == 2


def test_undefined_metrics_render_as_dash():
    empty = evaluate([SceneTruth("s", {"larvae": []}, np.zeros((H, W), np.uint16))], [{"targets": []}])
    md = to_markdown(empty)
    assert "nan" not in md.lower() and "None" not in md
    assert "| all | 0 | 0 | 0 | 0 | – | – | – |" in md


def test_write_plots(case, tmp_path):
    report, inst, result = case
    scenes = tmp_path / "scenes"
    img = np.random.default_rng(0).integers(0, 255, (H, W, 3), dtype=np.uint8)
    write_image(scenes / "scene_000" / "left.png", img)
    write_image(scenes / "scene_000" / "left_instances.png", inst)
    paths = write_plots(report, scenes, tmp_path / "plots", results={"scene_000": result})
    assert [p.name for p in paths] == ["errors_vs_depth.png", "error_histograms.png", "worst_cases.png"]
    for p in paths:
        png = cv2.imread(str(p))
        assert png is not None and png.shape[0] > 100 and png.std() > 1.0
    # no matched target with a 3D point: nothing to plot
    none = copy.deepcopy(report)
    for t in none["per_target"]:
        t["error_mm"] = None
    assert write_plots(none, scenes, tmp_path / "plots2") == []


def test_write_plots_without_images_still_writes(case, tmp_path):
    report, _, _ = case
    paths = write_plots(report, tmp_path / "nowhere", tmp_path / "plots")
    assert len(paths) == 3 and all(p.stat().st_size > 1000 for p in paths)
