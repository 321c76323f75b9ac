"""The learned acceptance of `nir` candidates: the model, its file, its fit, and `pestloc fit-nir`."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from pestloc.cli import main
from pestloc.errors import InputError
from pestloc.segmentation.acceptance import (ALL_FEATURES, BAND_FEATURES, BASE_FEATURES, FIRST_CANDIDATES,
                                             BEST_CANDIDATES, AcceptanceModel, base_features, candidate_rows,
                                             cross_validate, fit_acceptance, shipped_acceptance)
from pestloc.segmentation.base import ScaleHint
from pestloc.segmentation.nir import NirConfig, NirSegmenter, non_max_suppression, threshold_nir
from pestloc.types import Instance
from pestloc.synthetic import PRESETS, default_calibration, make_scene

CAL = default_calibration(rng=0)
SCALE = ScaleHint(CAL.left.fx, (400.0, 600.0))
ROI = (1152, 768, 768, 512)


def _toy(n=300, seed=0):
    rng = np.random.default_rng(seed)
    B = rng.normal(size=(n, len(BASE_FEATURES)))
    y = B[:, 3] * B[:, 5] > 0.2                       # a product: only the quadratic model can draw it
    return B, y


@pytest.fixture(scope="module")
def scene():
    return make_scene(PRESETS["default"], calib=CAL, roi=ROI, rng=104, n_larvae=3, right=False)


def test_quadratic_model_learns_a_product_the_linear_one_cannot():
    B, y = _toy(600)
    Bt, yt = _toy(1000, seed=1)
    quad = fit_acceptance(B, y, degree=2, lam=1e-4, threshold=0.5)
    lin = fit_acceptance(B, y, degree=1, lam=1e-4, threshold=0.5)
    acc_q = np.mean((quad.probability(Bt) >= 0.5) == yt)
    acc_l = np.mean((lin.probability(Bt) >= 0.5) == yt)
    assert acc_q >= 0.9          # measured 0.95
    assert acc_l <= 0.75         # measured 0.68, the share of the larger class
    p = quad.probability(Bt)
    assert np.all((p >= 0) & (p <= 1))


def test_fit_rejects_bad_input():
    B, y = _toy(50)
    with pytest.raises(ValueError, match="labels"):
        fit_acceptance(B, y[:-1])
    with pytest.raises(ValueError, match="both"):
        fit_acceptance(B, np.zeros(len(B), bool))
    with pytest.raises(ValueError, match="finite"):
        fit_acceptance(np.where(B > 2, np.nan, B), y)
    with pytest.raises(ValueError, match="lam"):
        fit_acceptance(B, y, lam=0.0)
    with pytest.raises(ValueError, match="degree"):
        fit_acceptance(B, y, degree=3)


def test_model_file_round_trip_and_clear_errors(tmp_path):
    B, y = _toy(80)
    m = fit_acceptance(B, y, threshold=0.6, meta={"note": "toy"})
    p = tmp_path / "m.json"
    m.save(p)
    back = AcceptanceModel.load(p)
    assert back == m and back.meta == m.meta and back.meta["note"] == "toy" and back.meta["converged"]
    np.testing.assert_array_equal(back.probability(B), m.probability(B))
    with pytest.raises(InputError, match="no such"):
        AcceptanceModel.load(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="unreadable"):
        AcceptanceModel.load(tmp_path / "bad.json")
    d = m.to_dict()
    for change, msg in (({"format": "other"}, "not a pestloc"), ({"features": ["a"]}, "features"),
                        ({"coef": d["coef"][:-1]}, "malformed"), ({"threshold": 1.5}, "malformed"),
                        ({"intercept": "x"}, "malformed"), ({"degree": 2.5}, "malformed")):
        (tmp_path / "c.json").write_text(json.dumps({**d, **change}))
        with pytest.raises(InputError, match=msg):
            AcceptanceModel.load(tmp_path / "c.json")


def test_model_records_the_candidates_it_was_fitted_on(tmp_path):
    B, y = _toy(80)
    m = fit_acceptance(B, y, candidates=BEST_CANDIDATES)
    assert m.candidates == {"refine_fractions": (0.4, 0.5), "open_fractions": (0.0, 0.6), "select": "best"}
    m.save(tmp_path / "m.json")
    assert AcceptanceModel.load(tmp_path / "m.json").candidates == m.candidates
    cfg = NirConfig().with_acceptance(m)                 # the model brings its candidate settings
    assert (cfg.acceptance, cfg.refine_fractions, cfg.open_fractions, cfg.select) == (
        m, (0.4, 0.5), (0.0, 0.6), "best")
    assert fit_acceptance(B, y).candidates == {**FIRST_CANDIDATES}
    d = m.to_dict()
    del d["candidates"]                                  # a session-19 file: fitted on nir's own candidates
    (tmp_path / "old.json").write_text(json.dumps(d))
    old = AcceptanceModel.load(tmp_path / "old.json")
    assert old.candidates == FIRST_CANDIDATES and NirConfig().with_acceptance(old).select == "first"
    for bad in ({"select": "all"}, {"refine_fractions": []}, {"open_fractions": "x"},
                {"refine_fractions": [0.6, 0.5]}, {"refine_fractions": [1.2]}, {"open_fractions": [2.5]},
                {"extra": 1}):
        (tmp_path / "bad.json").write_text(json.dumps({**m.to_dict(), "candidates": {**BEST_CANDIDATES, **bad}}))
        with pytest.raises(InputError, match="malformed"):
            AcceptanceModel.load(tmp_path / "bad.json")
    for bad in (None, {}, []):                           # present but empty is not a session-19 file
        (tmp_path / "bad.json").write_text(json.dumps({**m.to_dict(), "candidates": bad}))
        with pytest.raises(InputError, match="malformed"):
            AcceptanceModel.load(tmp_path / "bad.json")
    with pytest.raises(TypeError):
        m.candidates["select"] = "first"                  # read-only: a shipped model is shared
    # a model applied to candidates it was not fitted on is an error, not a silent mismatch
    with pytest.raises(ValueError, match="with_acceptance"):
        NirConfig(acceptance=m)
    with pytest.raises(ValueError, match="with_acceptance"):
        replace(NirConfig(), refine_fractions=(0.4, 0.5))
    assert hash(NirConfig()) == hash(NirConfig()) and hash(cfg) == hash(NirConfig().with_acceptance(m))


def test_non_max_suppression_keeps_the_best_of_overlapping_masks():
    a = Instance(np.ones((10, 10), bool), (0, 0), 0.9)
    b = Instance(np.ones((10, 10), bool), (5, 0), 0.95)      # half of a
    c = Instance(np.ones((10, 10), bool), (30, 30), 0.5)     # apart
    ring = np.ones((10, 10), bool)
    ring[2:8, 2:8] = False
    d = Instance(ring, (0, 0), 0.99)                          # a ring in a's box, wholly on a
    assert non_max_suppression([a, b, c], [0.9, 0.95, 0.5], 0.3) == [1, 2]
    assert non_max_suppression([a, b, c], [0.9, 0.95, 0.5], 0.6) == [1, 0, 2]
    assert non_max_suppression([a, a], [0.5, 0.5], 0.3) == [0]           # a tie keeps the first
    assert non_max_suppression([d, a], [0.99, 0.9], 0.99) == [0]         # the ring lies wholly on a
    inner = Instance(np.ones((6, 6), bool), (2, 2), 0.1)                  # in the ring's hole: no overlap
    assert non_max_suppression([d, inner], [0.99, 0.1], 0.0) == [0, 1]
    assert non_max_suppression([], [], 0.3) == []


def test_select_best_keeps_one_piece_per_larva(scene):
    m = replace(shipped_acceptance(), candidates=BEST_CANDIDATES)   # its scores, ranking more candidates
    seg = NirSegmenter(NirConfig().with_acceptance(m), scale=SCALE)
    assert seg.config.select == m.candidates["select"] == "best"
    out = seg.segment(scene.left)
    cands = seg.candidates(scene.left)
    assert {(f["refine_fraction"], f["open_fraction"]) for _, f in cands} == {
        (a, b) for a in m.candidates["refine_fractions"] for b in m.candidates["open_fractions"]}
    ok = [(i.offset_xy, i.mask.tobytes()) for i, f in cands if f["ok"]]
    assert ok == [(i.offset_xy, i.mask.tobytes()) for i in out] and len(out) >= 2
    assert non_max_suppression(out, [i.score for i in out], seg.config.nms_overlap) == sorted(
        range(len(out)), key=lambda k: -out[k].score)       # nothing left to suppress
    sup = [f for _, f in cands if f.get("suppressed")]
    assert sup and all(seg.failed_filters(f) == ["suppressed"] and f["acceptance"] >= m.threshold for f in sup)
    assert all("untrimmed" in f for _, f in cands)
    ids = [lv["id"] for lv in scene.gt["larvae"]]
    masks = np.stack([scene.left_instances == i for i in ids])
    _, y, _, _, match = candidate_rows(seg, scene.left, masks)
    hits = match[y & np.array([f["ok"] for _, f in cands])]
    assert len(hits) == len(set(hits.tolist())) >= 2           # no larva twice
    # the memo shared by the open fractions of a mask changes nothing
    class NoMemo(NirSegmenter):
        def _pieces(self, *a, memo=None, **k):
            return super()._pieces(*a, memo=None, **k)
    plain = NoMemo(seg.config, scale=SCALE)
    assert [(i.offset_xy, i.mask.tobytes(), i.score) for i in plain.segment(scene.left)] == [
        (i.offset_xy, i.mask.tobytes(), i.score) for i in seg.segment(scene.left)]
    assert plain.last_features == seg.last_features and len(seg.last_features) == len(out)
    # keep_all: every piece, no private keys, the accepted ones exactly `segment`'s
    diag = NirSegmenter(seg.config, keep_all=True)
    every = diag.segment(scene.left)
    assert len(every) > len(cands) and not any("_raw" in f for f in diag.last_features)
    assert [(i.offset_xy, i.mask.tobytes()) for i, f in zip(every, diag.last_features) if f["ok"]] == [
        (i.offset_xy, i.mask.tobytes()) for i in out]
    with pytest.raises(ValueError, match="select"):
        NirConfig(select="all")
    with pytest.raises(ValueError, match="nms_overlap"):
        NirConfig(nms_overlap=1.0)


def test_shipped_model_is_the_default():
    m = shipped_acceptance()
    assert NirConfig().acceptance is m                     # the default since session 20
    assert NirConfig(acceptance=None).acceptance is None   # the hand-set thresholds
    assert NirConfig().select == m.candidates["select"] == "first"    # fitted on nir's own candidates
    assert threshold_nir().config.acceptance is None and threshold_nir().config == NirConfig(acceptance=None)
    assert m.degree == 2 and m.threshold == 0.5 and m.features == ALL_FEATURES   # session 24's recipe
    assert m.uses_bands and NirSegmenter(NirConfig(), scale=SCALE)._bands    # nir measures the bands
    assert m.meta["report"]["cross_validated"]["f1"] > m.meta["report"]["hand_set_rule"]["f1"]
    with pytest.raises(TypeError, match="AcceptanceModel"):
        NirConfig(acceptance="model.json")


def test_nir_learned_is_a_registry_name():
    from pestloc.pipeline import Locator
    from pestloc.rectification import StereoRig
    from pestloc.segmentation import get
    seg = get("nir-learned", scale=SCALE)
    assert isinstance(seg, NirSegmenter) and seg.config.acceptance == shipped_acceptance()
    assert seg.config == get("nir", scale=SCALE).config          # the same since session 20
    hand = get("nir-thresholds", scale=SCALE)
    assert hand.config.acceptance is None and hand.config.scale == SCALE
    assert get("nir-thresholds", config=NirConfig(acceptance=fit_acceptance(*_toy(80)))).config.acceptance is None
    assert seg.config.scale == SCALE
    own = fit_acceptance(*_toy(80))
    assert get("nir-learned", config=NirConfig(acceptance=own)).config.acceptance is own
    loc = Locator(StereoRig.from_calibration(CAL, warn=False), segmenter="nir-learned")
    assert loc.segmenter.config.acceptance == shipped_acceptance()
    assert loc.segmenter.config.scale == ScaleHint(CAL.left.fx, loc.config.depth_range_mm)
    loc = Locator(StereoRig.from_calibration(CAL, warn=False), segmenter="nir-thresholds")
    assert loc.segmenter.config.acceptance is None
    assert loc.segmenter.config.scale == ScaleHint(CAL.left.fx, loc.config.depth_range_mm)


def test_base_features_are_in_millimetres():
    ft = dict(area_px=400.0, width_px=10.0, elongation=4.0, level=0.6, median_darkness=0.5, darkness_std=0.1,
              texture=0.05, edge_sharpness=0.3, width_cv=0.1, shading=0.02)
    a = base_features([ft], ScaleHint(2500.0, (400.0, 600.0)))[0]
    b = base_features([dict(ft, area_px=1600.0, width_px=20.0)], ScaleHint(5000.0, (400.0, 600.0)))[0]
    np.testing.assert_allclose(a, b)                   # twice the focal length, twice the pixels: same body
    assert a[0] == pytest.approx(np.log(400.0 * 0.2 ** 2))   # 0.2 mm per px at 500 mm, fx 2500


def test_cross_validation_is_seeded_and_keeps_groups_together():
    B, y = _toy(200)
    groups = np.repeat(np.arange(20), 10)
    p = cross_validate(B, y, groups, folds=4, seed=0)
    assert np.all(np.isfinite(p))
    np.testing.assert_array_equal(p, cross_validate(B, y, groups, folds=4, seed=0))
    assert not np.array_equal(p, cross_validate(B, y, groups, folds=4, seed=1))
    # a group's rows are scored by one model that never saw them: flipping that group's labels
    # changes no probability of that group
    y2 = y.copy()
    y2[groups == 3] = ~y2[groups == 3]
    q = cross_validate(B, y2, groups, folds=20, seed=0)
    r = cross_validate(B, y, groups, folds=20, seed=0)
    np.testing.assert_array_equal(q[groups == 3], r[groups == 3])
    assert not np.array_equal(q[groups != 3], r[groups != 3])
    with pytest.raises(ValueError, match="folds"):
        cross_validate(B, y, groups, folds=21)


def test_candidates_are_what_segment_decides_on(scene):
    seg = NirSegmenter(NirConfig(acceptance=shipped_acceptance(), select="first"), scale=SCALE)
    out = seg.segment(scene.left)
    cands = seg.candidates(scene.left)
    assert len(cands) >= len(out) >= 1
    assert all(seg._shape_ok(f) and "acceptance" in f for _, f in cands)
    acc = [(i.offset_xy, i.mask.tobytes()) for i, f in cands if f["ok"]]
    assert acc == [(i.offset_xy, i.mask.tobytes()) for i in out]
    assert all((f["acceptance"] >= seg.config.acceptance.threshold) == f["ok"] for _, f in cands)
    assert [i.score for i in out] == [f["acceptance"] for _, f in cands if f["ok"]]


def test_shipped_model_scores_pinned(scene):
    """The shipped model on this version's features: a change to `_features` or the model shows here."""
    seg = NirSegmenter(NirConfig(acceptance=shipped_acceptance()), scale=SCALE)
    got = [(c.offset_xy, f["acceptance"]) for c, f in seg.candidates(scene.left)]
    want = [((667, 201), 0.997373), ((431, 265), 0.000985), ((582, 274), 0.000673), ((519, 399), 0.991171)]
    assert [g[0] for g in got] == [w[0] for w in want]
    np.testing.assert_allclose([g[1] for g in got], [w[1] for w in want], atol=2e-6)


def test_candidate_rows_label_against_the_true_masks(scene):
    seg = NirSegmenter(NirConfig(acceptance=None), scale=SCALE)
    ids = [lv["id"] for lv in scene.gt["larvae"]]
    masks = np.stack([scene.left_instances == i for i in ids])
    B, y, iou, cascade, match = candidate_rows(seg, scene.left, masks)
    assert B.shape == (len(y), len(BASE_FEATURES)) and np.all(np.isfinite(B))
    assert y.sum() >= 2 and np.all((iou >= 0) & (iou <= 1)) and np.array_equal(y, iou >= 0.5)
    assert np.all(match[y] >= 0) and len(set(match[y])) == y.sum()    # each hit on its own larva here
    # the hand-set rule's accepted candidates are exactly `segment`'s output under that rule
    assert cascade.sum() == len(seg.segment(scene.left)) == len(threshold_nir(scale=SCALE).segment(scene.left))
    _, y0, iou0, _, m0 = candidate_rows(seg, scene.left, np.zeros((0,) + scene.left.shape, bool))
    assert not y0.any() and not iou0.any() and np.all(m0 == -1)
    with pytest.raises(ValueError, match="n, H, W"):
        candidate_rows(seg, scene.left, masks[0])


def test_fit_nir_cli_on_generated_scenes(tmp_path, capsys):
    data = tmp_path / "synth"
    assert main(["synth", "--out", str(data), "--scenes", "4", "--seed", "100", "--roi", *map(str, ROI),
                 "--left-only", "--no-progress"]) == 0
    empty = tmp_path / "empty"
    assert main(["synth", "--out", str(empty), "--scenes", "2", "--seed", "300", "--roi", *map(str, ROI),
                 "--larvae", "0", "--left-only", "--no-progress"]) == 0
    n_without = sum(not any(a["image_id"] == im["id"] for a in c["annotations"]) for c in (
        json.loads(next(p.glob("coco*.json")).read_text()) for p in (data, empty)) for im in c["images"])
    out = tmp_path / "acc.json"
    assert main(["fit-nir", str(data), str(empty), "--out", str(out), "--folds", "2"]) == 0
    text = capsys.readouterr().out
    assert "hand-set thresholds" in text and "learned, 2-fold CV" in text
    m = AcceptanceModel.load(out)
    rep = m.meta["report"]
    assert rep["larvae"] >= 4 and rep["hand_set_rule"]["tp"] >= 1 and m.meta["folds"] == 2
    assert m.candidates == FIRST_CANDIDATES and rep["larvae"] >= rep["larvae_with_a_candidate"] >= 1
    assert m.features == ALL_FEATURES and m.uses_bands and m.threshold == 0.5   # the shipped model's recipe
    assert rep["images"] == 6 and rep["empty_frames"] == n_without >= 2
    assert 0 <= rep["hand_set_rule"]["fp_on_empty_frames"] <= rep["hand_set_rule"]["fp"]
    best = tmp_path / "best.json"
    assert main(["fit-nir", str(data), str(empty), "--out", str(best), "--folds", "2", "--select", "best"]) == 0
    mb = AcceptanceModel.load(best)
    assert mb.candidates == BEST_CANDIDATES
    # the hand-set rule is reported on nir's own candidates either way; 'best' has more candidates
    assert mb.meta["report"]["hand_set_rule"] == rep["hand_set_rule"]
    assert mb.meta["report"]["candidates"] > rep["candidates"]
    assert mb.meta["report"]["larvae_with_a_candidate"] >= rep["larvae_with_a_candidate"]
    # the counting rule of fit-nir (threshold, then NMS per image over the untrimmed masks) is `segment`'s
    from pestloc.commands.fit_nir import kept_candidates
    from pestloc.learn.data import load_coco
    pool = NirSegmenter(NirConfig(acceptance=None, **BEST_CANDIDATES), scale=SCALE)
    use = NirSegmenter(NirConfig().with_acceptance(mb), scale=SCALE)
    n_kept = 0
    for s in load_coco(next(data.glob("coco*.json"))).samples:
        img = s.load_image()
        cands = pool.candidates(img)
        p = mb.probability(base_features([f for _, f in cands], SCALE, mb.features))
        keep = kept_candidates(p, mb.threshold, np.zeros(len(cands), int), [f["untrimmed"] for _, f in cands],
                               use.config.nms_overlap)
        got = [(i.offset_xy, i.mask.tobytes()) for (i, _), k in zip(cands, keep) if k]
        assert got == [(i.offset_xy, i.mask.tobytes()) for i in use.segment(img)]
        n_kept += len(got)
    assert n_kept >= 2
    assert m.meta["command"].startswith("pestloc") and "fit-nir" in m.meta["command"]
    seg = NirSegmenter(NirConfig(acceptance=m), scale=SCALE)
    sc = make_scene(PRESETS["default"], calib=CAL, roi=ROI, rng=100, n_larvae=None, right=False)
    assert all(0 <= i.score <= 1 for i in seg.segment(sc.left))
    capsys.readouterr()
    for args, needle in ((["--threshold", "1.5"], "--threshold"), (["--folds", "1"], "--folds"),
                         (["--folds", "-2"], "--folds"), (["--select", "all"], "--select"),
                         (["--features", "all"], "--features")):
        assert main(["fit-nir", str(data), "--out", str(out), *args]) == 2
        _one_line_error(capsys, needle)
    assert main(["fit-nir", str(tmp_path / "nothing"), "--out", str(out)]) == 2
    _one_line_error(capsys, "nothing")
    assert main(["fit-nir", str(data), "--out", str(tmp_path / "no" / "m.json")]) == 2
    _one_line_error(capsys, "cannot write")
    assert main(["fit-nir", str(data), "--out", str(tmp_path)]) == 2
    _one_line_error(capsys, "folder")


def test_fit_nir_on_one_source_image_skips_the_cross_validation(tmp_path, capsys):
    data = tmp_path / "one"
    assert main(["synth", "--out", str(data), "--scenes", "1", "--seed", "104", "--roi", *map(str, ROI),
                 "--larvae", "3", "--left-only", "--no-progress"]) == 0
    out = tmp_path / "m.json"
    assert main(["fit-nir", str(data), "--out", str(out)]) == 0
    text = capsys.readouterr()
    assert "cross-validation skipped" in text.err and "CV" not in text.out
    m = AcceptanceModel.load(out)
    assert m.meta["folds"] == 0 and "cross_validated" not in m.meta["report"] and m.meta["converged"]


def _one_line_error(capsys, needle):
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith("error:") and needle in err[-1], err
    assert not any("Traceback" in line for line in err)


def test_models_with_band_features(tmp_path, scene):
    """A model lists its features; band features are computed by `nir` only for a model that uses them."""
    rng = np.random.default_rng(3)
    B = rng.normal(size=(200, len(ALL_FEATURES)))
    y = B[:, 10] + 0.3 * B[:, 3] > 0                  # the band periodicity decides
    m = fit_acceptance(B, y, features=ALL_FEATURES, threshold=0.5)
    assert m.features == ALL_FEATURES and m.uses_bands and not fit_acceptance(B[:, :10], y).uses_bands
    assert np.mean((m.probability(B) >= 0.5) == y) >= 0.95
    m.save(tmp_path / "m.json")
    back = AcceptanceModel.load(tmp_path / "m.json")
    assert back == m and back.features == ALL_FEATURES
    np.testing.assert_array_equal(back.probability(B), m.probability(B))
    d = m.to_dict()
    for bad in (BAND_FEATURES + BASE_FEATURES, ("band_periodicity", "band_periodicity"), "log_area_mm2", [1, 2]):
        (tmp_path / "bad.json").write_text(json.dumps({**d, "features": list(bad) if not isinstance(bad, str)
                                                       else bad}))
        with pytest.raises(InputError, match="features"):
            AcceptanceModel.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="features"):
        fit_acceptance(B, y, features=("band_periodicity", "level"))      # not in ALL_FEATURES' order
    # nir: the shipped model's features decide whether the bands are measured (they cost ~1 ms a candidate)
    base = NirSegmenter(NirConfig(acceptance=fit_acceptance(B[:, :10], y)), scale=SCALE)
    banded = NirSegmenter(NirConfig(acceptance=m), scale=SCALE)
    assert not base._bands and banded._bands
    banded.segment(scene.left)
    assert banded.last_features and all("band_periodicity" in f for f in banded.last_features
                                        if not f.get("shape_only"))
    base.segment(scene.left)
    assert not any("band_periodicity" in f for f in base.last_features)
    cands = base.candidates(scene.left)                 # collect mode (fit-nir): always measured
    rows = base_features([f for _, f in cands], SCALE, ALL_FEATURES)
    assert rows.shape == (len(cands), 12) and np.all(np.isfinite(rows))
    np.testing.assert_array_equal(rows[:, :10], base_features([f for _, f in cands], SCALE))
    # the larvae of this scene are banded; what else passes the shape filters mostly is not
    ids = [lv["id"] for lv in scene.gt["larvae"]]
    masks = np.stack([scene.left_instances == i for i in ids])
    Bl, yl, *_ = candidate_rows(NirSegmenter(NirConfig(acceptance=None), scale=SCALE), scene.left, masks,
                                features=ALL_FEATURES)
    assert yl.sum() >= 2 and Bl[yl, 10].min() > 0.5 and Bl[yl, 10].min() > np.median(Bl[~yl, 10])


def test_fit_nir_band_features(tmp_path, capsys):
    data = tmp_path / "synth"
    assert main(["synth", "--out", str(data), "--scenes", "3", "--seed", "100", "--roi", *map(str, ROI),
                 "--left-only", "--no-progress"]) == 0
    out = tmp_path / "bands.json"
    assert main(["fit-nir", str(data), "--out", str(out), "--folds", "0", "--features", "bands"]) == 0
    m = AcceptanceModel.load(out)
    assert m.features == ALL_FEATURES and m.uses_bands
    seg = NirSegmenter(NirConfig().with_acceptance(m), scale=SCALE)
    sc = make_scene(PRESETS["default"], calib=CAL, roi=ROI, rng=101, n_larvae=None, right=False)
    out_insts = seg.segment(sc.left)
    assert all(0 <= i.score <= 1 for i in out_insts)
    scored = [f for f in seg.last_features if "acceptance" in f]
    assert scored and all("band_periodicity" in f and f["acceptance"] == m.score(f, SCALE) for f in scored)
