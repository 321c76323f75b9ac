"""End-to-end locating on generated scenes: accuracy with true masks, fire rule, vertical rig."""

from dataclasses import replace

import numpy as np
import pytest

from pestloc.errors import CalibrationError, InputError
from pestloc.pipeline import BLOCKING_FLAGS, Locator, LocatorConfig, Target, fire_decision
from pestloc.rectification import StereoRig
from pestloc.evaluation import decode_rle
from pestloc.results import to_result_dict
from pestloc.segmentation.base import instances_from_labels
from pestloc.synthetic import PRESETS, default_calibration, make_scene
from pestloc.types import Instance

ROI = (800, 500, 1400, 1000)


def _errors(scenes, locator):
    """Located - truth per unflagged larva, with the truth masks; also image errors / body width."""
    errs, img = [], []
    for s in scenes:
        det = locator.locate(s.left, s.right, instances=instances_from_labels(s.left_instances))
        gts = {g["id"]: g for g in s.gt["larvae"]}
        for t in det.targets:
            g = gts[t.instance.majority_label(s.left_instances)]
            if g["flags"]:
                continue
            if t.xyz_mm is None:                       # the pipeline's own verdict: counted by the caller
                assert "low_match" in t.flags, t.flags
                continue
            errs.append(np.asarray(t.xyz_mm) - g["strike_point_mm"])
            img.append((np.asarray(t.left_px) - g["left_px"]) / g["body_width_px"])
    return np.array(errs), np.array(img)


@pytest.fixture(scope="module")
def scenes():
    calib = default_calibration(rng=0)
    return [make_scene(PRESETS["default"], calib=calib, roi=ROI, rng=100 + i, n_larvae=3) for i in range(8)]


@pytest.fixture(scope="module")
def locator(scenes):
    return Locator(StereoRig.from_calibration(scenes[0].calib), segmenter="nir")


def test_accuracy_with_true_masks(scenes, locator):
    errs, img = _errors(scenes, locator)
    assert len(errs) >= 10
    mean = np.abs(errs).mean(axis=0)
    # measured on these 8 scenes (13 unflagged larvae, 12 located, 1 low_match: its right view
    # matches only half of the body): 0.04 / 0.09 / 0.17 mm (X / Y / Z), max 3D 0.53 mm
    assert mean[0] <= 0.15 and mean[1] <= 0.15
    assert mean[2] <= 0.25
    assert np.linalg.norm(errs, axis=1).max() <= 1.0
    assert np.abs(img).mean(axis=0).max() <= 0.06      # strike point in the image / body width (0.014 / 0.037)
    assert np.abs(img).max() <= 0.30


def test_result_dict_schema(scenes, locator):
    s = scenes[0]
    det = locator.locate(s.left, s.right, instances=instances_from_labels(s.left_instances))
    d = to_result_dict(det, left_image="l.png", right_image="r.png", decode_ms=3.0)
    assert d["format"] == "pestloc.result/1" and d["frame"] == "left_camera"
    assert d["image_size"] == [ROI[2], ROI[3]]
    assert set(d["timings_ms"]) == {"decode", "rectify", "segment", "strike", "match", "triangulate", "total"}
    assert d["timings_ms"]["decode"] == 3.0
    for t, tt in zip(d["targets"], det.targets):
        m = decode_rle(t["mask_rle"])
        assert m.shape == (ROI[3], ROI[2])
        np.testing.assert_array_equal(m, tt.instance.full_mask(m.shape))
        x, y, w, h = t["bbox_px"]
        assert m[y:y + h, x:x + w].sum() == m.sum()
        if t["xyz_mm"] is not None:
            assert len(t["sigma_mm"]) == 3 and all(v > 0 for v in t["sigma_mm"])
            assert t["disparity_px"] > 0 and t["body_width_mm"] > 0


def test_vertical_rig_end_to_end():
    calib = default_calibration(rng=0, vertical=True)
    scenes = [make_scene(PRESETS["easy"], calib=calib, roi=(900, 600, 1200, 900), rng=50 + i) for i in range(3)]
    rig = StereoRig.from_calibration(scenes[0].calib)
    assert rig.vertical
    errs, _ = _errors(scenes, Locator(rig, segmenter="nir"))
    assert len(errs) >= 4
    assert np.abs(errs).mean(axis=0).max() <= 0.3
    assert np.linalg.norm(errs, axis=1).max() <= 1.0


def test_empty_pair_gives_no_targets(locator):
    left = np.full((ROI[3], ROI[2]), 180, np.uint8)
    det = locator.locate(left, left.copy())
    assert det.targets == [] and det.warnings == []


def test_bad_images_are_clear_errors(locator):
    img = np.zeros((ROI[3], ROI[2]), np.uint8)
    with pytest.raises(CalibrationError, match="calibration is for"):
        locator.locate(np.zeros((100, 120), np.uint8), np.zeros((100, 120), np.uint8))
    with pytest.raises(InputError, match="8-bit"):
        locator.locate(img.astype(np.float32), img)


def test_instances_outside_or_empty_are_handled(locator):
    img = np.full((ROI[3], ROI[2]), 180, np.uint8)
    inside = np.zeros((20, 60), bool)
    inside[5:15, 5:55] = True
    insts = [Instance(np.ones((20, 60), bool), (-10, -5)), Instance(np.zeros((5, 5), bool), (10, 10)),
             Instance(np.ones((4, 4), bool), (ROI[2] + 5, 0)), Instance(inside, (300, 200))]
    det = locator.locate(img, img.copy(), instances=insts)
    assert len(det.targets) == 2
    cut = det.targets[0]
    assert cut.instance.offset_xy == (0, 0) and cut.instance.mask.shape == (15, 50)
    assert "truncated" in cut.flags and not cut.fire


def test_config_validation():
    with pytest.raises(ValueError, match="depth_range_mm"):
        LocatorConfig(depth_range_mm=(600, 400))
    with pytest.raises(ValueError, match="workspace_mm"):
        LocatorConfig(workspace_mm=(10, -10, 0, 1))
    with pytest.raises(ValueError, match="z_tolerance_mm"):
        LocatorConfig(z_tolerance_mm=0)


def _target(**kw):
    base = dict(id=1, instance=Instance(np.ones((3, 3), bool), (0, 0)), xyz_mm=np.array([1.0, 2.0, 500.0]),
                sigma_mm=np.array([0.05, 0.05, 0.2]), body_width_mm=3.0)
    base.update(kw)
    return Target(**base)


def test_fire_rule():
    cfg = LocatorConfig()
    assert fire_decision(_target(), cfg)
    for flag in sorted(BLOCKING_FLAGS):
        assert not fire_decision(_target(flags=[flag]), cfg), flag
    assert fire_decision(_target(flags=["curled"]), cfg)  # not a blocking flag
    assert not fire_decision(_target(xyz_mm=None), cfg)
    # lateral: 2*hypot(sx, sy) <= min(1.4, width/2)
    assert not fire_decision(_target(sigma_mm=np.array([0.5, 0.5, 0.1])), cfg)
    assert fire_decision(_target(body_width_mm=0.3), cfg)       # 2*hypot(0.05, 0.05) = 0.141 <= 0.15
    assert not fire_decision(_target(body_width_mm=0.28), cfg)  # 0.141 > 0.14
    # depth: 2*sz <= z_tolerance
    assert not fire_decision(_target(sigma_mm=np.array([0.05, 0.05, 1.01])), cfg)
    assert fire_decision(_target(sigma_mm=np.array([0.05, 0.05, 1.01])), LocatorConfig(z_tolerance_mm=2.1))


def test_no_shot_at_a_ring_closed_at_a_guess():
    """A curled larva whose ring shows no notch between head and tail (`ring_guessed`): its point may lie anywhere
    round the ring, so its lateral sigma is the ring's radius and it is not fired at; a ring closed at its notch
    is. Through the locator (nir, where it is the default), with true masks; `hold_guessed_rings=False` fires."""
    from dataclasses import replace as _replace
    from pestloc.segmentation.truth import instances_from_labels
    calib = default_calibration(rng=0)
    seen = {"guessed": 0, "notched": 0}
    for seed in (303, 305):                       # each holds one ring of each kind
        s = make_scene(_replace(PRESETS["default"], p_curled=1.0), calib=calib, roi=(768, 512, 1536, 1024), rng=seed,
                       n_larvae=3)
        rig = StereoRig.from_calibration(s.calib)
        inst = instances_from_labels(s.left_instances)
        det = Locator(rig, segmenter="nir", workers=1).locate(s.left, s.right, instances=inst)
        for t in det.targets:
            if "ring_guessed" in t.flags:
                seen["guessed"] += 1
                assert "curled" in t.flags and t.xyz_mm is not None and not t.fire
                assert 2 * np.hypot(*t.sigma_mm[:2]) > 1.4
            elif "curled" in t.flags:
                seen["notched"] += 1
                assert t.fire and 2 * np.hypot(*t.sigma_mm[:2]) <= 1.4
        off = Locator(rig, segmenter="nir", workers=1, config=LocatorConfig(hold_guessed_rings=False))
        for t in off.locate(s.left, s.right, instances=inst).targets:
            if "ring_guessed" in t.flags:
                assert 2 * np.hypot(*t.sigma_mm[:2]) <= 1.4
    assert seen == {"guessed": 2, "notched": 2}
    assert Locator(rig, segmenter="nir", workers=1).hold_guessed_rings           # the default: nir's masks only
    assert not Locator(rig, segmenter="otsu", workers=1).hold_guessed_rings
    assert Locator(rig, segmenter="otsu", workers=1, config=LocatorConfig(hold_guessed_rings=True)).hold_guessed_rings


def test_workspace_and_depth_flags(scenes):
    s = scenes[0]
    rig = StereoRig.from_calibration(s.calib)
    tiny = Locator(rig, segmenter="nir", config=LocatorConfig(workspace_mm=(1000, 1001, 1000, 1001)))
    det = tiny.locate(s.left, s.right, instances=instances_from_labels(s.left_instances))
    located = [t for t in det.targets if t.xyz_mm is not None]
    assert located and all("outside_workspace" in t.flags and not t.fire for t in located)


def test_a_body_longer_than_a_larva_is_not_fired_at(scenes):
    """`max_body_length_mm`: longer bodies (two larvae under one mask) get `too_long` and `occluded`."""
    s = scenes[0]
    rig = StereoRig.from_calibration(s.calib)
    insts = instances_from_labels(s.left_instances)
    plain = Locator(rig, segmenter="nir").locate(s.left, s.right, instances=insts)
    located = [t for t in plain.targets if t.xyz_mm is not None]
    assert located and all("too_long" not in t.flags for t in plain.targets)   # generator bodies: 15-35 mm
    assert all(t.body_length_mm < 40.0 for t in located)
    cap = min(t.body_length_mm for t in located) - 0.5
    short = Locator(rig, segmenter="nir", config=LocatorConfig(max_body_length_mm=cap))
    det = short.locate(s.left, s.right, instances=insts)
    capped = [t for t in det.targets if t.xyz_mm is not None]
    assert len(capped) == len(located)
    assert all("too_long" in t.flags and t.flags.count("occluded") == 1 and not t.fire for t in capped)
    off = Locator(rig, segmenter="nir", config=LocatorConfig(max_body_length_mm=None))
    assert [t.fire for t in off.locate(s.left, s.right, instances=insts).targets] == [t.fire for t in plain.targets]
    with pytest.raises(ValueError, match="max_body_length_mm"):
        LocatorConfig(max_body_length_mm=0)


def test_two_larvae_joined_under_one_mask_are_too_long(scenes):
    """Two true masks joined by a bridge into one body longer than 40 mm: `too_long`, not fired at."""
    import cv2
    for s in scenes:
        larvae = [g for g in s.gt["larvae"] if g["visible_px"] > 0]
        if len(larvae) < 2:
            continue
        a, b = larvae[0], larvae[1]
        ma, mb = s.left_instances == a["id"], s.left_instances == b["id"]
        pa, pb = np.argwhere(ma)[:, ::-1], np.argwhere(mb)[:, ::-1]    # (x, y)
        ia = np.linspace(0, len(pa) - 1, 200).astype(int)
        ib = np.linspace(0, len(pb) - 1, 200).astype(int)
        dist = np.linalg.norm(pa[ia][:, None] - pb[ib][None], axis=2)
        k, j = np.unravel_index(np.argmin(dist), dist.shape)             # nearly the closest pixels
        m = (ma | mb).astype(np.uint8)
        cv2.line(m, tuple(int(v) for v in pa[ia[k]]), tuple(int(v) for v in pb[ib[j]]), 1,
                 int(round(min(a["body_width_px"], b["body_width_px"]))))
        joined = Instance.from_full_mask(m.astype(bool))
        rig = StereoRig.from_calibration(s.calib)
        det = Locator(rig, segmenter="nir", config=LocatorConfig(hole_check=False)).locate(
            s.left, s.right, instances=[joined])
        t = det.targets[0]
        if t.xyz_mm is None or t.body_length_mm is None or t.body_length_mm <= 40.0:
            continue
        assert "too_long" in t.flags and "occluded" in t.flags and not t.fire
        return
    pytest.fail("no joined pair longer than 40 mm was located in the fixture's scenes")


def test_a_band_joined_to_the_body_is_a_narrow_section(scenes):
    """A true mask with a band half the body's width running on from one end: `narrow_section`, no shot.

    The true masks themselves get no such flag (bodies are about equally wide end to end).
    """
    import cv2
    from pestloc.strike import body_path
    cfg = LocatorConfig(hole_check=False, max_narrow_section=1.0)
    tested = 0
    for s in scenes:
        rig = StereoRig.from_calibration(s.calib)
        insts = instances_from_labels(s.left_instances)
        plain = Locator(rig, segmenter="nir", config=cfg).locate(s.left, s.right, instances=insts)
        assert all("narrow_section" not in t.flags for t in plain.targets)
        for g in s.gt["larvae"]:
            m = s.left_instances == g["id"]
            if g["flags"] or m.sum() < 400:
                continue
            path, cum = body_path(m)
            if len(path) < 10:
                continue
            tip, inner = path[-1], path[-6]
            u = (tip - inner) / np.linalg.norm(tip - inner)
            w = g["body_width_px"]
            end = tip + 2.5 * w * u               # 2.5 body widths on; a line drawn 0.4 w thick is about half
            band = m.astype(np.uint8)             # as wide as the body
            cv2.line(band, tuple(int(round(v)) for v in tip), tuple(int(round(v)) for v in end), 1,
                     max(2, int(0.4 * w)))
            inst = Instance.from_full_mask(band.astype(bool))
            t = Locator(rig, segmenter="nir", config=cfg).locate(s.left, s.right, instances=[inst]).targets[0]
            assert "narrow_section" in t.flags and "occluded" in t.flags and not t.fire
            off = Locator(rig, segmenter="nir", config=replace(cfg, max_narrow_section=None))
            assert "narrow_section" not in off.locate(s.left, s.right, instances=[inst]).targets[0].flags
            tested += 1
            break
    assert tested >= 2
    with pytest.raises(ValueError, match="max_narrow_section"):
        LocatorConfig(max_narrow_section=0)


def test_robot_frame(scenes):
    s = scenes[1]
    M = np.eye(4)
    M[:3, 3] = [10.0, -20.0, 5.0]
    loc = Locator(StereoRig.from_calibration(s.calib), segmenter="nir", robot_from_camera=M)
    det = loc.locate(s.left, s.right, instances=instances_from_labels(s.left_instances))
    t = next(t for t in det.targets if t.xyz_mm is not None)
    np.testing.assert_allclose(t.xyz_robot_mm, t.xyz_mm + [10.0, -20.0, 5.0])
    with pytest.raises(ValueError, match="rigid"):
        Locator(loc.rig, segmenter="nir", robot_from_camera=np.ones((4, 4)))


def test_profile_fit_ignores_a_run_of_mismatches():
    """Two neighbouring samples matched 5 px off pull a least-squares line; the least-median guard drops them."""
    from pestloc.pipeline import _fit_profile
    s = np.linspace(0, 80, 9)
    d = 250.0 + 0.02 * s
    bad = d.copy()
    bad[6:8] -= 5.0
    sig = np.full(9, 0.1)
    plain = _fit_profile(s, bad, sig, max_degree=1)
    robust = _fit_profile(s, bad, sig, max_degree=1, robust=True)
    x = np.array([0.0, 40.0, 80.0])
    assert np.abs(plain(x)[0] - (250.0 + 0.02 * x)).max() > 0.3
    assert np.abs(robust(x)[0] - (250.0 + 0.02 * x)).max() < 1e-6
    assert robust.rms < 1e-6


def test_profile_degree_chosen_by_leave_one_out():
    """A clear bend keeps the quadratic; noise on a straight profile does not buy one."""
    from pestloc.pipeline import _fit_profile
    rng = np.random.default_rng(0)
    s = np.linspace(0, 100, 10)
    sig = np.full(10, 0.05)
    bent = 250.0 + 1e-3 * (s - 50.0) ** 2            # 2.5 px higher at the ends than in the middle
    f = _fit_profile(s, bent, sig, max_degree=2, select=True)
    assert abs(f(np.array([50.0]))[0][0] - 250.0) < 0.05
    straight = 250.0 + 0.01 * s + rng.normal(0, 0.05, 10)
    f = _fit_profile(s, straight, sig, max_degree=2, select=True)
    mid = f(np.array([0.0, 50.0, 100.0]))[0]
    assert abs(mid[0] - 2 * mid[1] + mid[2]) < 1e-9     # no curvature left: degree 1


def test_whole_mask_depth_model_changes_sign_with_width():
    """Thin bodies are mostly margin (leaf, deeper); thick ones mostly top surface (nearer)."""
    from pestloc.pipeline import Locator, LocatorConfig
    loc = Locator.__new__(Locator)
    loc.config = LocatorConfig()
    m, g = loc.config.mask_margin_px, loc.config.whole_surface_weight
    assert loc._whole_offset_radii(6.0) > 0 > loc._whole_offset_radii(28.0)
    w0 = 2 * m / (g * np.pi / 4)                       # where the two shares balance
    assert abs(loc._whole_offset_radii(w0)) < 1e-12


def test_cut_end_flags_a_body_cut_straight():
    """A body end cut straight (a leaf edge over it) makes the target `occluded`; rounded ends do not."""
    import cv2
    from pestloc.strike import strike_point
    loc = Locator(StereoRig.from_calibration(default_calibration(rng=0)), segmenter="nir")
    m = np.zeros((60, 200), np.uint8)
    cv2.line(m, (30, 30), (170, 30), 1, 12)
    m = m.astype(bool)
    assert not loc._cut_end(m, strike_point(m))
    m[:, 150:] = False
    assert loc._cut_end(m, strike_point(m))
    assert "occluded" in BLOCKING_FLAGS


def test_cut_end_is_also_tested_on_the_mask_before_the_edge_refiner():
    """A refined mask whose cut end was rounded off by the refiner: `cut_end_on` says which mask is tested."""
    import cv2
    from pestloc.strike import strike_point
    from pestloc.types import Instance
    rig = StereoRig.from_calibration(default_calibration(rng=0))
    whole = np.zeros((60, 200), np.uint8)
    cv2.line(whole, (30, 30), (170, 30), 1, 12)
    whole = whole.astype(bool)
    cut = whole.copy()
    cut[:, 150:] = False                                 # the segmenter's mask: cut straight
    rounded = np.zeros((60, 200), np.uint8)
    cv2.line(rounded, (30, 30), (144, 30), 1, 12)        # what a refiner trained on whole larvae makes of it
    refined = Instance(rounded.astype(bool), (100, 200), unrefined=Instance(cut, (100, 200)))
    sp = strike_point(refined.mask)
    H, W = rig.image_size_wh[1], rig.image_size_wh[0]
    assert not Locator(rig, segmenter="nir")._cut_end(refined.mask, sp)
    for on, flagged in (("unrefined", True), ("both", True), ("refined", False)):
        loc = Locator(rig, segmenter="nir", config=LocatorConfig(cut_end_on=on))
        assert loc._has_cut_end(refined, sp, H, W) is flagged, on
    plain = Instance(rounded.astype(bool), (100, 200))   # no refiner ran: only its own mask counts
    assert not Locator(rig, segmenter="nir")._has_cut_end(plain, sp, H, W)
    with pytest.raises(ValueError, match="cut_end_on"):
        LocatorConfig(cut_end_on="raw")


def test_locate_tests_the_cut_end_on_the_mask_the_cut_end_on_setting_names(scenes):
    """Through `locate`: a larva whose mask before refining is cut straight (and after it whole), and the
    other way round; which of the two masks' ends count is `cut_end_on`'s choice."""
    from pestloc.types import Instance
    s = scenes[0]
    rig = StereoRig.from_calibration(s.calib)
    gid = next(g["id"] for g in s.gt["larvae"] if not g["flags"])
    whole = Instance.from_full_mask(s.left_instances == gid)
    ys, xs = np.nonzero(whole.mask)
    pts = np.column_stack([xs, ys]).astype(float)
    axis = np.linalg.svd(pts - pts.mean(axis=0))[2][0]
    t = (pts - pts.mean(axis=0)) @ axis
    cut_mask = whole.mask.copy()
    cut_mask[ys[t > 0.5 * t.max()], xs[t > 0.5 * t.max()]] = False   # cut straight across, a quarter off
    cut = Instance(cut_mask, whole.offset_xy)

    def flags(inst, on):
        det = Locator(rig, segmenter="nir", config=LocatorConfig(cut_end_on=on)).locate(
            s.left, s.right, instances=[inst])
        return det.targets[0].flags

    assert "occluded" not in flags(whole, "both") and "occluded" in flags(cut, "both")
    refined_whole = Instance(whole.mask, whole.offset_xy, unrefined=cut)      # the refiner rounded the cut off
    assert "occluded" in flags(refined_whole, "both") and "occluded" in flags(refined_whole, "unrefined")
    assert "occluded" not in flags(refined_whole, "refined")
    refined_cut = Instance(cut.mask, cut.offset_xy, unrefined=whole)          # the refiner cut a whole mask
    assert "occluded" in flags(refined_cut, "both") and "occluded" in flags(refined_cut, "refined")
    assert "occluded" not in flags(refined_cut, "unrefined")


def test_cut_end_flags_an_oblique_cut():
    """A leaf edge crossing the end at 40 degrees leaves a narrow tip (the width test misses it); the
    straight edge across the body does not escape the span test, and turning that test off shows it."""
    import cv2
    from pestloc.strike import strike_point
    rig = StereoRig.from_calibration(default_calibration(rng=0))
    m = np.zeros((80, 240), np.uint8)
    cv2.line(m, (30, 40), (200, 40), 1, 14)
    yy, xx = np.mgrid[:80, :240]
    m = m.astype(bool) & ((xx - 160) < np.tan(np.radians(40)) * (yy - 40))
    sp = strike_point(m)
    assert Locator(rig, segmenter="nir")._cut_end(m, sp)
    assert not Locator(rig, segmenter="nir", config=LocatorConfig(cut_edge_span=0))._cut_end(m, sp)


def test_cut_end_thresholds_pass_a_blunt_end_and_flag_a_square_one():
    """Session 25's thresholds (1.0, 0.75): a bar with 2 px corner radii (width ratio 0.95, the blunt
    ends of a Mask R-CNN mask) is not a cut; the old (0.95, 0.7) called it one; a square end still is."""
    import cv2
    from pestloc.strike import strike_point
    rig = StereoRig.from_calibration(default_calibration(rng=0))

    def bar(r, t=14):
        m = np.zeros((60, 220), np.uint8)
        cv2.rectangle(m, (30 + r, 23), (190 - r, 22 + t), 1, -1)
        cv2.rectangle(m, (30, 23 + r), (190, 22 + t - r), 1, -1)
        for cx, cy in ((30 + r, 23 + r), (190 - r, 23 + r), (30 + r, 22 + t - r), (190 - r, 22 + t - r)):
            cv2.circle(m, (cx, cy), r, 1, -1)
        return m.astype(bool)

    new, old = Locator(rig, segmenter="nir"), Locator(rig, segmenter="nir", config=LocatorConfig(
        cut_end_ratio=0.95, cut_edge_span=0.7))
    blunt, square = bar(2), bar(0)
    assert not new._cut_end(blunt, strike_point(blunt)) and old._cut_end(blunt, strike_point(blunt))
    assert new._cut_end(square, strike_point(square)) and old._cut_end(square, strike_point(square))


def test_local_angle_to_the_rows_follows_a_bent_body():
    """An L-shaped path: along the rows on one arm (cos^2 near 1), across them on the other (near 0),
    where the end-to-end direction gives one value (about 1/2) for the whole body."""
    rig = StereoRig.from_calibration(default_calibration(rng=0))
    loc = Locator(rig, segmenter="nir")
    c = np.array([1536.0, 1024.0])
    arm = np.arange(0, 61, 1.0)
    path = np.vstack([c + np.column_stack([arm - 60, 0 * arm]), c + np.column_stack([0 * arm[1:], arm[1:]])])
    s_path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    c2 = loc._local_c2(path, s_path, np.array([20.0, 100.0]), 8.0)
    assert c2[0] > 0.98 and c2[1] < 0.02
    assert 0.3 < loc._row_alignment(path)[1] < 0.7


def test_centroid_pairs_narrow_the_search(scenes, locator, monkeypatch):
    """With the right view's instances, each target is paired by centroid: its disparity lies near the
    true one, the template search covers only the margin around it, and the located points stay put."""
    from pestloc.roi_matching import RoiMatcher
    monkeypatch.setattr(locator, "workers", 1)     # the spy below sees this process's matches only
    s = scenes[0]
    left_inst = instances_from_labels(s.left_instances)
    right_inst = instances_from_labels(s.right_instances)
    plain = locator.locate(s.left, s.right, instances=left_inst)
    ranges = []
    orig = RoiMatcher.match

    def spy(self, *a, disparity_range_px=None, **kw):
        ranges.append(disparity_range_px)
        return orig(self, *a, disparity_range_px=disparity_range_px, **kw)
    RoiMatcher.match = spy
    try:
        paired = locator.locate(s.left, s.right, instances=left_inst, right_instances=right_inst)
    finally:
        RoiMatcher.match = orig
    gts = {g["id"]: g for g in s.gt["larvae"]}
    n_paired = 0
    for a, b in zip(plain.targets, paired.targets):
        g = gts[b.instance.majority_label(s.left_instances)]
        if g["flags"] or b.centroid_disparity_px is None:
            continue
        n_paired += 1
        X = np.asarray(g["strike_point_mm"]) @ locator.rig.R1.T
        d_true = locator.rig.f_rect * locator.rig.baseline_mm / X[2]
        assert abs(b.centroid_disparity_px - d_true) < 4.0
        if a.xyz_mm is not None and b.xyz_mm is not None:
            assert np.linalg.norm(np.asarray(a.xyz_mm) - b.xyz_mm) < 0.05
    assert n_paired >= 2
    narrowed = [np.asarray(r, float) for r in ranges if r is not None]
    assert narrowed and max(np.ptp(r) for r in narrowed) <= 2 * locator.config.centroid_margin_px + 1e-9
    centres = [b.centroid_disparity_px for b in paired.targets if b.centroid_disparity_px is not None]
    assert all(min(abs(r.mean() - c) for c in centres) < 1e-9 for r in narrowed)   # centred on a pair's
    assert all(t.centroid_disparity_px is None for t in plain.targets)


def test_a_misleading_centroid_pair_falls_back_to_the_full_search(scenes, locator):
    """Right masks shifted by 14 px (a segmentation that differs between the views): the peak leaves the
    narrowed window; the target is matched again over the full range and located as without pairs."""
    s = scenes[0]
    left_inst = instances_from_labels(s.left_instances)
    plain = locator.locate(s.left, s.right, instances=left_inst)
    shifted = instances_from_labels(np.roll(s.right_instances, 14, axis=1))
    det = locator.locate(s.left, s.right, instances=left_inst, right_instances=shifted)
    n = 0
    for a, b in zip(plain.targets, det.targets):
        assert a.flags == b.flags
        if a.xyz_mm is not None:
            np.testing.assert_allclose(b.xyz_mm, a.xyz_mm, atol=0.05)
            if b.centroid_disparity_px is not None:
                n += 1
                assert b.wide_search
    assert n >= 2


def test_centroid_fallback_for_a_template_too_flat(scenes):
    """A strike point whose templates are all too flat to match: without a centroid pair it stays
    `low_match` with no 3D point; with one it takes the pair's disparity, flagged `centroid_match`,
    with an uncertainty that keeps `fire` off."""
    from pestloc.matching import MatchConfig
    s = scenes[0]
    rig = StereoRig.from_calibration(s.calib)
    flat = Locator(rig, segmenter="nir", config=LocatorConfig(match=MatchConfig(min_texture=1e9)))
    left_inst = instances_from_labels(s.left_instances)
    none = flat.locate(s.left, s.right, instances=left_inst)
    assert none.targets and all(t.xyz_mm is None and "low_match" in t.flags for t in none.targets)
    det = flat.locate(s.left, s.right, instances=left_inst, right_instances=instances_from_labels(s.right_instances))
    gts = {g["id"]: g for g in s.gt["larvae"]}
    used = [t for t in det.targets if "centroid_match" in t.flags]
    assert used
    for t in used:
        g = gts[t.instance.majority_label(s.left_instances)]
        assert t.xyz_mm is not None and not t.fire and "low_match" in t.flags   # the template did fail
        if not g["flags"]:
            assert np.linalg.norm(np.asarray(t.xyz_mm) - g["strike_point_mm"]) < 8.0
        assert t.sigma_mm[2] > 1.0
    # a long baseline makes 1 px of disparity worth less depth: the sigma would let it fire, low_match does not
    c = default_calibration(rng=0, baseline_mm=100.0)
    s2 = make_scene(PRESETS["default"], calib=c, roi=ROI, rng=102, n_larvae=3)
    flat2 = Locator(StereoRig.from_calibration(s2.calib), segmenter="nir",
                    config=LocatorConfig(match=MatchConfig(min_texture=1e9)))
    det2 = flat2.locate(s2.left, s2.right, instances=instances_from_labels(s2.left_instances),
                        right_instances=instances_from_labels(s2.right_instances))
    used2 = [t for t in det2.targets if "centroid_match" in t.flags]
    assert used2 and not any(t.fire for t in used2)
    off = Locator(rig, segmenter="nir", config=LocatorConfig(match=MatchConfig(min_texture=1e9),
                                                             centroid_fallback=False))
    det = off.locate(s.left, s.right, instances=left_inst, right_instances=instances_from_labels(s.right_instances))
    assert all(t.xyz_mm is None for t in det.targets)


def test_a_narrowed_search_outside_the_range_is_an_error(scenes, locator):
    """RoiMatcher.match clips a narrowed search to its range; one wholly outside it says so."""
    s = scenes[0]
    pts = locator.rig.rectify_points(np.array([[700.0, 500.0]]), "left")
    dmin, dmax = locator.matcher.disparity_range_px
    ok = locator.matcher.match(s.left, s.right, pts, 21, disparity_range_px=(dmin - 50, dmin + 10))
    assert len(ok.disparity_px) == 1
    with pytest.raises(ValueError, match="overlap"):
        locator.matcher.match(s.left, s.right, pts, 21, disparity_range_px=(dmax + 5, dmax + 20))


def test_crossing_bodies_are_flagged_and_a_strike_point_on_the_crossing_is_blocked(locator):
    import cv2
    img = np.full((ROI[3], ROI[2]), 180, np.uint8)
    across = np.zeros(img.shape, np.uint8)
    cv2.line(across, (300, 300), (500, 300), 1, 14)         # its middle (400, 300) lies on the crossing
    along = np.zeros(img.shape, np.uint8)
    cv2.line(along, (400, 220), (400, 480), 1, 12)           # its middle (400, 350) is clear of it
    lone = np.zeros(img.shape, np.uint8)
    cv2.line(lone, (700, 600), (900, 640), 1, 14)
    insts = [Instance.from_full_mask(m.astype(bool)) for m in (across, along, lone)]
    det = locator.locate(img, img.copy(), instances=insts)
    a, b, c = det.targets
    assert "overlapping" in a.flags and a.flags.count("occluded") == 1
    assert "occluded" in BLOCKING_FLAGS and "overlapping" not in BLOCKING_FLAGS
    assert "overlapping" in b.flags and "occluded" not in b.flags
    assert "overlapping" not in c.flags and "occluded" not in c.flags


def test_hole_check_needs_the_leaf_in_front_on_both_sides(locator, monkeypatch):
    """A candidate far behind the leaf on both sides is a hole; a larva on a low leaf with a higher
    leaf's edge beside it on one side only is not (the deeper probe decides)."""
    from types import SimpleNamespace
    rig = locator.rig
    fb = rig.f_rect * rig.baseline_mm
    d_cand = fb / 560.0
    path = np.column_stack([np.linspace(300, 360, 20), np.full(20, 400.0)])
    p2d = path[10]
    grey = np.zeros((rig.calibration.image_size_wh[1], rig.calibration.image_size_wh[0]), np.uint8)

    def verdict(z_probes, valid=(True, True)):
        res = SimpleNamespace(disparity_px=np.array([fb / z for z in z_probes]), valid=np.array(valid))
        monkeypatch.setattr(locator, "match_rect", lambda *a, **k: res)
        tgt = Target(1, Instance(np.ones((4, 60), bool), (300, 398)), body_width_px=12.0)
        locator._hole_check(tgt, grey, grey, p2d, path, d_cand, 15, None)
        return "hole" in tgt.flags

    assert verdict((500.0, 500.0))                       # leaf 60 mm in front on both sides: a hole
    assert verdict((500.0, 900.0), (True, False))        # the one probe that matched says so too
    assert not verdict((500.0, 560.0))                   # its own leaf on one side: a larva
    assert not verdict((557.0, 558.0))                   # on the leaf around it
    assert not verdict((500.0, 500.0), (False, False))   # nothing matched: no verdict
