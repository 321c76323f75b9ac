"""Smoke run of pestloc.benchmark on small ROI scenes: structure and sane numbers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pestloc import benchmark as bm

CFG = bm.BenchConfig(repeats=1, warmup=1, n_scenes=1, n_larvae=2, roi_wh=(384, 256), larvae_counts=(1, 3),
                     scales=(0.5, 1.0), depth_bands_mm=((420.0, 520.0),), rig_larvae=2, seed=2)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return bm.SceneCache(tmp_path_factory.mktemp("bench-cache"))


@pytest.fixture(scope="module")
def scenes(cache):
    return bm.stage_scenes(cache, CFG)


def _finite_positive(x) -> bool:
    return x is not None and math.isfinite(x) and x > 0


def test_scene_cache_round_trip(cache, scenes):
    s = scenes[0]
    assert s.left.shape == (256, 384) and s.left.dtype == np.uint8
    assert len(s.gt["larvae"]) == 2
    again = bm.SceneCache(cache.folder).get(seed=CFG.seed, n_larvae=CFG.n_larvae, roi=bm.centred_roi(CFG.roi_wh))
    assert np.array_equal(again.left, s.left) and np.array_equal(again.left_instances, s.left_instances)
    assert again.calib.image_size_wh == (384, 256)
    assert again.gt == s.gt


def test_scaled_calibration_and_roi():
    c = bm.scaled_calibration(0.5)
    assert c.image_size_wh == (1536, 1024) and c.left.fx == pytest.approx(1250.0)
    assert bm.centred_roi((768, 512), 2.0) == ((6144 - 1536) // 2, (4096 - 1024) // 2, 1536, 1024)
    assert bm.centred_roi(None) is None


def test_stages_and_reference(scenes):
    memo = {}
    st = bm.bench_stages(scenes, CFG, memo=memo)
    assert st["runs"] == {"nir": 1, "nir_one_process": 1, "gt_masks": 1}
    # the helper process changes the time, never the targets
    assert st["accuracy"]["nir_one_process"] == st["accuracy"]["nir"]
    for label in ("nir", "nir_one_process", "gt_masks"):
        t = st["timings_ms"][label]
        assert set(t) == set(bm.STAGE_KEYS)
        assert _finite_positive(t["total"]["median"]) and _finite_positive(t["decode"]["median"])
        assert t["total"]["min"] <= t["total"]["median"] <= t["total"]["max"]
        # the stages are timed inside total
        parts = sum(t[k]["min"] for k in ("rectify", "segment", "strike", "match", "triangulate"))
        assert parts <= t["total"]["max"] * 1.01
    assert st["timings_ms"]["gt_masks"]["segment"]["max"] < 1.0   # no segmentation with given masks
    acc = st["accuracy"]["gt_masks"]
    assert acc["n_gt"] == 2 and acc["tp"] >= 1   # a target judged a hole is dropped
    assert all(_finite_positive(acc["errors_mm"][ax]["mean"]) for ax in "xyz")
    ref = st["reference"]
    assert ref["total_ms"]["reference"] == 607.0 and ref["segment_ms"]["reference"] == 460.0
    assert ref["total_ms"]["ratio"] == pytest.approx(st["timings_ms"]["nir"]["total"]["median"] / 607.0)
    assert ("nir", False) in memo and ("nir", True) in memo


def test_baselines(scenes):
    b = bm.bench_baselines(scenes, CFG)
    assert set(b["segmenters"]) == {"nir", "otsu", "maskrcnn"}
    assert _finite_positive(b["segmenters"]["otsu"]["timings_ms"]["total"]["median"])
    sg = b["sgbm"]
    assert sg["n_gt"] == 2 and _finite_positive(sg["sgbm_ms"]["median"])
    # SGBM has no disparity in the first minDisparity + numDisparities columns (~318 px of this 384 px ROI)
    assert 0 <= sg["sgbm_errors_mm"]["n"] <= 2
    if sg["sgbm_errors_mm"]["n"]:
        assert _finite_positive(sg["sgbm_errors_mm"]["z"]["mean"])
    th = b["thinning"]
    assert th["n_masks"] >= 1
    assert {"pestloc improved (ours)", "skimage skeletonize", "cv2.ximgproc ZHANGSUEN"} <= set(th["methods"])
    assert all(_finite_positive(v["median_ms_per_mask"]) for v in th["methods"].values())
    assert th["methods"]["pestloc improved (ours)"]["ratio_to_ours"] == pytest.approx(1.0)
    assert "segment_ms" in b["learned"]["onnx"], b["learned"]
    assert "maskrcnn" in b["segmenters"]


def test_sgbm_matcher_covers_the_disparity_range(scenes):
    from pestloc.rectification import StereoRig
    rig = StereoRig.from_calibration(scenes[0].calib, warn=False)
    matcher, m0 = bm.sgbm_matcher(rig, (400.0, 600.0))
    dmin, dmax = rig.disparity_range_px((400.0, 600.0))
    assert matcher.getMinDisparity() == m0 <= dmin
    assert m0 + matcher.getNumDisparities() >= dmax and matcher.getNumDisparities() % 16 == 0


def test_sample_disparity_bilinear_and_invalid():
    d16 = np.full((4, 5), 16 * 10, np.int16)
    d16[:, 3:] = 16 * 12
    d16[0, 0] = 16 * 4 - 16   # invalid (below min_disparity = 4)
    got = bm.sample_disparity(d16, np.array([[2.5, 1.0], [1.0, 2.0], [0.2, 0.2], [4.5, 1.0]]), 4)
    assert got[0] == pytest.approx(11.0) and got[1] == pytest.approx(10.0)
    assert np.isnan(got[2]) and np.isnan(got[3])


def test_scaling_memory_rig_and_report(cache, scenes):
    sc = bm.bench_scaling(cache, CFG)
    assert [r["n_larvae"] for r in sc["larvae"]] == [1, 3]
    assert [r["image_wh"] for r in sc["size"]] == [[192, 128], [384, 256]]
    assert all(_finite_positive(r["timings_ms"]["total"]["median"]) for r in sc["larvae"] + sc["size"])
    me = bm.bench_memory(scenes[0])
    assert "error" not in me, me
    assert me["peak_rss_mb"] >= me["setup_peak_rss_mb"] > 50 and _finite_positive(me["tracemalloc_peak_mb"])
    assert me["setup_rss_mb"] <= me["setup_peak_rss_mb"] + 1.0
    assert me["locate_increment_mb"] is None or me["locate_increment_mb"] >= 0
    rig = bm.bench_rig(cache, CFG, scaling=sc)
    assert rig["depth"][0]["band_mm"] == [420.0, 520.0]
    assert rig["depth"][0]["dz_per_px_mm"] == pytest.approx(470.0 ** 2 / rig["depth"][0]["disparity_px"] / 470.0,
                                                            rel=1e-9)
    assert [r["focal_px"] for r in rig["resolution"]] == pytest.approx([1250.0, 2500.0])
    rep = {"format": bm.BENCH_FORMAT, "synthetic": True, "quick": True, "config": dict(CFG.__dict__),
           "machine": {"python": "3", "cpus": 2, "opencv": "5", "opencv_threads": 2},
           "scaling": sc, "memory": me, "rig": rig, "scenes_rendered": cache.rendered, "wall_s": 1.0}
    rep = bm.to_json_ready(rep)
    json.dumps(rep, allow_nan=False)
    from pestloc.commands.bench import to_markdown
    md = to_markdown(rep)
    assert "## Scaling" in md and "## Memory" in md and "## Rig design" in md and "Quick run" in md
    fig = bm.plot_scaling(rep["scaling"])
    assert len(fig.axes) == 2


def test_config_validation():
    with pytest.raises(ValueError, match="repeats"):
        bm.BenchConfig(repeats=0)
    with pytest.raises(ValueError, match="larvae_counts"):
        bm.BenchConfig(larvae_counts=(1, 60))
    with pytest.raises(ValueError, match="roi_wh"):
        bm.BenchConfig(roi_wh=(4000, 100))
    with pytest.raises(ValueError, match="sections"):
        bm.run_benchmark(CFG, bm.SceneCache(None), sections=("stages", "nope"))


def test_cli_rejects_unknown_sections(capsys):
    from pestloc.cli import main
    assert main(["bench", "--sections", "stages,bogus"]) == 2
    assert "--sections" in capsys.readouterr().err
