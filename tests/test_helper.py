"""The helper process (`pestloc.helper`): `nir`'s seeds and the locator's targets give the result of one process,
and every failure falls back safely."""

from __future__ import annotations

import numpy as np
import pytest

import json
import time

from pestloc import helper, match_jobs
from pestloc.errors import InputError
from pestloc.pipeline import Locator
from pestloc.rectification import StereoRig
from pestloc.results import to_result_dict
from pestloc.segmentation import seed_jobs
from pestloc.segmentation.base import ScaleHint
from dataclasses import replace

from pestloc.segmentation.nir import NirConfig, NirSegmenter
from pestloc.synthetic import PRESETS, default_calibration, make_scene

CAL = default_calibration(rng=0)
SCALE = ScaleHint(CAL.left.fx, (400.0, 600.0))
ROI = (768, 512, 1536, 1024)


@pytest.fixture(scope="module")
def frames():
    """Scenes with many seeds: distractors, shadows and several larvae (>= `seed_jobs.MIN_JOBS` seeds each)."""
    return [make_scene(PRESETS["default"], calib=CAL, roi=ROI, rng=s, n_larvae=5, right=False).left
            for s in (0, 1)]


STEAL_AFTER = helper.STEAL_AFTER


@pytest.fixture
def fresh_helper(monkeypatch):
    """A new helper that always waits for its child (the child's share then does not depend on the timing);
    `stealing` lets this process do a late child's chunks."""
    helper.shutdown()
    monkeypatch.setattr(helper, "STEAL_AFTER", float("inf"))
    yield
    helper.shutdown()


@pytest.fixture
def stealing(fresh_helper, monkeypatch):
    monkeypatch.setattr(helper, "STEAL_AFTER", STEAL_AFTER)


def _result(seg, img):
    out = seg.segment(img)
    return ([(i.offset_xy, i.mask.shape, i.mask.tobytes(), i.score) for i in out],
            [{k: v for k, v in f.items() if k != "shadow_trim"} for f in seg.last_features])


def test_two_processes_give_the_result_of_one(frames, fresh_helper):
    one = NirSegmenter(scale=SCALE, workers=1)
    two = NirSegmenter(scale=SCALE, workers=2)
    assert helper.wait_until_ready()
    jobs0 = helper.status()["jobs"]
    for img in frames:
        assert _result(two, img) == _result(one, img)
    assert helper.status()["jobs"] > jobs0 + 2          # the helper did refine some of the seeds


def test_candidates_with_keep_all_are_the_same_too(frames, fresh_helper):
    one = NirSegmenter(scale=SCALE, workers=1, keep_all=True)
    two = NirSegmenter(scale=SCALE, workers=2, keep_all=True)
    assert helper.wait_until_ready()
    a, b = one.candidates(frames[0]), two.candidates(frames[0])
    assert len(a) == len(b) > seed_jobs.MIN_JOBS
    for (ia, fa), (ib, fb) in zip(a, b):
        assert ia.offset_xy == ib.offset_xy and np.array_equal(ia.mask, ib.mask)
        assert {k: v for k, v in fa.items() if k != "shadow_trim"} == {k: v for k, v in fb.items()
                                                                        if k != "shadow_trim"}


def test_a_helper_that_dies_is_replaced_by_this_process(frames, fresh_helper):
    one = NirSegmenter(scale=SCALE, workers=1)
    two = NirSegmenter(scale=SCALE, workers=2)
    assert helper.wait_until_ready()
    expected = _result(one, frames[1])
    helper._HELPER._proc.kill()
    helper._HELPER._proc.wait()
    with pytest.warns(RuntimeWarning, match="helper process"):
        got = _result(two, frames[1])
    assert got == expected
    assert helper.status()["failed"]
    assert _result(two, frames[1]) == expected           # and on, in one process, without more warnings


def test_a_frame_interrupted_here_leaves_no_answer_for_the_next(frames, fresh_helper, monkeypatch):
    one = NirSegmenter(scale=SCALE, workers=1)
    expected = _result(one, frames[1])
    two = NirSegmenter(scale=SCALE, workers=2)
    assert helper.wait_until_ready()
    plain = NirSegmenter._refine

    def interrupted(self, *a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(NirSegmenter, "_refine", interrupted)     # this process only: the child's is intact
    with pytest.raises(KeyboardInterrupt):
        two.segment(frames[0])
    monkeypatch.setattr(NirSegmenter, "_refine", plain)
    with pytest.warns(RuntimeWarning, match="interrupted"):
        assert _result(two, frames[1]) == expected


def test_only_a_plain_segmenter_is_shared(fresh_helper):
    class Sub(NirSegmenter):
        pass
    seg = NirSegmenter(scale=SCALE, workers=2)
    assert seed_jobs._plain(seg) and not seed_jobs._plain(Sub(scale=SCALE))
    assert seed_jobs._plain(NirSegmenter(scale=SCALE, workers=2, config=None))
    seg._pieces = lambda *a, **k: []                             # a patched instance keeps its work here
    assert not seed_jobs._plain(seg)


def test_a_child_that_cannot_start_is_reported_without_waiting(fresh_helper, monkeypatch):
    import time
    monkeypatch.setattr(helper.sys, "executable", "/bin/false")
    t = time.perf_counter()
    assert not helper.wait_until_ready(timeout_s=20.0)
    assert time.perf_counter() - t < 10.0
    assert helper.status()["failed"]


def test_one_worker_never_starts_a_helper(frames, fresh_helper):
    seg = NirSegmenter(scale=SCALE, workers=1)
    seg.segment(frames[0])
    assert not helper.status()["started"]


@pytest.mark.parametrize("value, expected", [("1", 1), ("2", 2), ("8", 2)])
def test_workers_from_the_environment(monkeypatch, value, expected):
    monkeypatch.setenv("PESTLOC_WORKERS", value)
    assert helper.default_workers() == expected
    assert NirSegmenter(scale=SCALE).workers == expected


@pytest.mark.parametrize("value", ["0", "two", "-1"])
def test_bad_workers_are_refused(monkeypatch, value):
    monkeypatch.setenv("PESTLOC_WORKERS", value)
    with pytest.raises(InputError, match="PESTLOC_WORKERS"):      # the CLI's one-line error, not a traceback
        helper.default_workers()
    with pytest.raises(ValueError, match="workers"):
        NirSegmenter(scale=SCALE, workers=0)


def test_jobs_are_taken_costliest_first_and_every_one_once():
    rng = np.random.default_rng(0)
    jobs = [seed_jobs.SeedJob((0, 0, 1, 1), None, 0.0, (0, 0), np.zeros((int(h), int(w)), np.uint8), (0, 0), None)
            for h, w in rng.integers(5, 200, size=(30, 2))]
    cost = seed_jobs.job_costs(jobs)
    from collections import deque
    pending = deque(sorted(range(len(jobs)), key=lambda i: -cost[i]))
    taken = []
    while pending:
        chunk = helper.take_chunk(pending, cost, 0.15 * sum(cost[i] for i in pending))
        assert chunk
        taken += chunk
    assert sorted(taken) == list(range(len(jobs)))
    assert [cost[i] for i in taken] == sorted(cost, reverse=True)


# ------------------------------------------------------------------ the locator's targets
def _located(loc, sc) -> str:
    r = to_result_dict(loc.locate(sc.left, sc.right))
    r.pop("timings_ms")
    return json.dumps(r, sort_keys=True, default=str)


@pytest.mark.parametrize("vertical", [False, True])
def test_targets_matched_in_two_processes_are_those_of_one(vertical, fresh_helper):
    calib = default_calibration(rng=0, vertical=vertical)
    scenes = [make_scene(PRESETS["default"], calib=calib, roi=ROI, rng=s, n_larvae=6) for s in (3, 4)]
    rig = StereoRig.from_calibration(scenes[0].calib, warn=False)
    one = Locator(rig, segmenter=NirSegmenter(scale=SCALE, workers=1), workers=1)
    two = Locator(rig, workers=2)
    assert helper.wait_until_ready()
    for sc in scenes:
        assert _located(two, sc) == _located(one, sc)
    assert helper.status()["jobs_by_kind"].get("match", 0) >= 2
    assert helper.status()["jobs_by_kind"].get("strike", 0) >= 1
    det = two.locate(scenes[0].left, scenes[0].right)
    t = det.timings_ms                                   # the shared stages are wall time: they fit in the total
    assert sum(t[k] for k in ("rectify", "segment", "strike", "match", "triangulate")) <= t["total"] * 1.001


def test_guessed_rings_are_held_in_the_child_too():
    """The child rebuilds the locator without its segmenter: whether it holds rings closed at a guess (nir's
    default) travels with the jobs, so the child's targets are this process's on curled larvae."""
    import pickle
    from dataclasses import replace as _replace
    import pestloc.pipeline as pipeline
    sc = make_scene(_replace(PRESETS["default"], p_curled=1.0), calib=CAL, roi=(768, 512, 1536, 1024), rng=303,
                    n_larvae=3)
    rig = StereoRig.from_calibration(sc.calib, warn=False)
    loc = Locator(rig, segmenter=NirSegmenter(scale=SCALE, workers=1), workers=1)
    assert loc.hold_guessed_rings
    jobs = []
    real = match_jobs.match_targets
    pipeline.match_targets = lambda locator, js, *a: jobs.extend(pickle.loads(pickle.dumps(j)) for j in js) \
        or real(locator, js, *a)
    try:
        det = loc.locate(sc.left, sc.right)
    finally:
        pipeline.match_targets = real
    here = {t.id: t for t in det.targets}
    assert any("ring_guessed" in t.flags and not t.fire for t in here.values())
    key, blob = match_jobs._owner(loc)
    match_jobs._LOCATORS.pop(key, None)          # rebuilt as the child rebuilds it
    served = match_jobs.serve({}, key, blob, jobs)
    assert len(served) == len(jobs) and all(r is not None for r in served)
    guessed = 0
    for (tgt, _, _), job in zip(served, jobs):
        ref = next(t for t in here.values() if t.instance.offset_xy == tgt.instance.offset_xy)
        assert tgt.fire == ref.fire and np.allclose(tgt.sigma_mm, ref.sigma_mm)
        guessed += "ring_guessed" in tgt.flags
    assert guessed >= 1


def test_a_target_the_child_cannot_finish_is_finished_here(fresh_helper):
    sc = make_scene(PRESETS["default"], calib=CAL, roi=ROI, rng=3, n_larvae=6)
    rig = StereoRig.from_calibration(sc.calib, warn=False)
    loc = Locator(rig, workers=2)
    jobs = []
    real = match_jobs.match_targets
    match_jobs_spy = lambda locator, js, *a: jobs.extend(js) or real(locator, js, *a)   # noqa: E731
    import pestloc.pipeline as pipeline
    pipeline.match_targets = match_jobs_spy
    try:
        loc.locate(sc.left, sc.right)
    finally:
        pipeline.match_targets = real
    assert len(jobs) >= 2
    # a crop too small for its matches: the child, without the images, answers None for it
    import pickle
    bad = pickle.loads(pickle.dumps(jobs[0]))
    roi = bad.prep[-1]
    roi.x0 += 100000                     # no match fits in it: each makes a new crop (from the images)
    roi.h *= 50                          # and it looks the costliest job: the child gets it first
    state: dict = {}
    key, blob = match_jobs._owner(loc)
    assert match_jobs.serve(state, key, blob, [pickle.loads(pickle.dumps(bad))]) == [None]
    # through the helper, that job is done here (its matches make a new crop from the images)
    assert helper.wait_until_ready()
    fresh = [pickle.loads(pickle.dumps(j)) for j in (bad, *jobs[1:])]
    for j in fresh:
        j.prep[-1].matcher = loc.matcher
    got = match_jobs.match_targets(loc, fresh, sc.left, sc.right, dict.fromkeys(match_jobs.STAGES, 0.0))
    assert helper.status()["jobs_back"] == 1
    ref = [pickle.loads(pickle.dumps(j)) for j in (bad, *jobs[1:])]
    for j in ref:
        j.prep[-1].matcher = loc.matcher
    loc.workers = 1
    want = match_jobs.match_targets(loc, ref, sc.left, sc.right, dict.fromkeys(match_jobs.STAGES, 0.0))
    assert [json.dumps(to_result_dict_target(t), default=str) for t, _ in got] == [
        json.dumps(to_result_dict_target(t), default=str) for t, _ in want]


def to_result_dict_target(tgt) -> dict:
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in vars(tgt).items() if k != "instance"}


def test_a_job_that_cannot_be_pickled_is_done_here(fresh_helper):
    assert helper.wait_until_ready()
    jobs = [lambda: None for _ in range(6)]            # lambdas do not pickle
    out = helper.run_shared("refine", ("k", b""), jobs, [1.0] * 6, lambda i: i * 10)
    assert out == [0, 10, 20, 30, 40, 50]
    assert not helper.status()["failed"]


def test_the_child_runs_this_copy_of_pestloc(fresh_helper):
    assert helper.wait_until_ready()
    assert not helper.status()["failed"]             # its package folder is ours (checked when it starts)


def test_growing_ends_in_a_window_is_growing_them_in_the_frame(frames):
    """`seed_jobs.grow_window` holds every pixel `grow_cut_ends` reads: in-window results are the frame's."""
    from pestloc.segmentation.ends import grow_cut_ends
    seg = NirSegmenter(scale=SCALE, workers=1, config=replace(NirConfig(), grow_ends=False))
    cfg = seg.config
    params = dict(reach=cfg.grow_reach, fraction=cfg.grow_fraction, gate=cfg.grow_gate, trim=cfg.shadow_trim)
    grown = 0
    extra = [make_scene(PRESETS[p], calib=CAL, roi=ROI, rng=s, n_larvae=6, right=False).left
             for p, s in (("default", 9), ("default", 14), ("hard", 3))]     # one end grows in each
    for img in list(frames) + extra:
        insts = seg.segment(img)
        key, blob = helper.owner_key(params)
        jobs = [seed_jobs._grow_job(img, insts, i, cfg.grow_reach) for i in range(len(insts))]
        windowed = seed_jobs.serve_grow({}, key, blob, jobs)
        for i, (inst, w) in enumerate(zip(insts, windowed)):
            g = grow_cut_ends(img, inst, others=insts[:i] + insts[i + 1:], **params)
            assert g.offset_xy == w.offset_xy and np.array_equal(g.mask, w.mask)
            grown += g is not inst
    assert grown >= 3                                   # the growth itself was compared


def test_segment_with_the_helper_grows_the_same_ends(frames, fresh_helper):
    one = NirSegmenter(scale=SCALE, workers=1)
    two = NirSegmenter(scale=SCALE, workers=2)
    assert helper.wait_until_ready()
    for img in frames:
        assert _result(two, img) == _result(one, img)
    assert helper.status()["jobs_by_kind"].get("grow", 0) >= 2


# ------------------------------------------------------------------ a late child, warnings in the child
def _slow_local(i):
    time.sleep(0.01)
    return i


def _warm() -> dict:
    """The helper started, its echo handler imported and every chunk answered; the status then."""
    assert helper.wait_until_ready()
    helper.run_shared("echo", ("k", b""), list(range(4)), [1.0] * 4, _slow_local)
    deadline = time.perf_counter() + 60.0
    while helper._HELPER.unanswered and time.perf_counter() < deadline:
        time.sleep(0.01)
    assert not helper._HELPER.unanswered
    return helper.status()


def _frame(f: int, delay_s: float = 0.0, n: int = 8) -> tuple[list, float]:
    """One frame of echo jobs ``100 * f + i`` (its own values: an answer of another frame would show)."""
    jobs = [100 * f + i for i in range(n)]

    def local(i):
        time.sleep(0.01)
        return jobs[i]
    t = time.perf_counter()
    out = helper.run_shared("echo", ("k", b""), jobs, [1.0] * n, local, (delay_s,))
    assert out == jobs
    return out, time.perf_counter() - t


def test_a_late_child_is_not_waited_for(stealing):
    before = _warm()
    _, took = _frame(1, delay_s=1.0)
    assert took < 0.8                      # the child sleeps 1 s on each chunk: its chunks were done here
    st = helper.status()
    assert st["jobs_stolen"] > before["jobs_stolen"] and not st["failed"]
    _frame(2)                              # the child still busy with them: this frame is done here
    assert helper.status()["jobs_by_kind"] == st["jobs_by_kind"]
    deadline = time.perf_counter() + 30.0  # its late answers come in and land nowhere
    while helper._HELPER.unanswered and time.perf_counter() < deadline:
        time.sleep(0.05)
    _frame(3)                              # then it takes part again
    assert helper.status()["jobs_by_kind"].get("echo", 0) > st["jobs_by_kind"].get("echo", 0)
    assert not helper.status()["failed"]


def test_a_child_that_answers_in_time_keeps_its_share(stealing, monkeypatch):
    monkeypatch.setattr(helper, "STEAL_MIN_S", 2.0)   # a slow CI machine: a scheduling delay is not lateness
    before = _warm()

    def local(i):
        time.sleep(0.05)
        return i
    out = helper.run_shared("echo", ("k", b""), list(range(12)), [1.0] * 12, local)
    assert out == list(range(12))
    st = helper.status()
    assert st["jobs_by_kind"].get("echo", 0) - before["jobs_by_kind"].get("echo", 0) >= 2
    assert st["jobs_stolen"] == before["jobs_stolen"]


def test_a_child_stuck_past_the_timeout_is_given_up(stealing, monkeypatch):
    assert helper.wait_until_ready()
    monkeypatch.setattr(helper, "TIMEOUT_S", 0.3)
    assert helper.run_shared("echo", ("k", b""), list(range(8)), [1.0] * 8, _slow_local, (30.0,)) == list(range(8))
    assert not helper.status()["failed"]
    time.sleep(0.4)
    with pytest.warns(RuntimeWarning, match="did not answer"):
        assert helper.run_shared("echo", ("k", b""), list(range(8)), [1.0] * 8, _slow_local) == list(range(8))
    assert helper.status()["failed"]


def test_a_stuck_child_is_given_up_only_by_the_thread_holding_it(stealing, monkeypatch):
    """While another thread's frame holds the child, a stale chunk does not end it there: that frame runs here
    and the child is given up by the next frame that can take it."""
    assert helper.wait_until_ready()
    monkeypatch.setattr(helper, "TIMEOUT_S", 0.3)
    assert helper.run_shared("echo", ("k", b""), list(range(8)), [1.0] * 8, _slow_local, (30.0,)) == list(range(8))
    time.sleep(0.4)
    h = helper._HELPER
    assert h.stale()
    assert h.lock.acquire(blocking=False)          # another frame holds the child
    try:
        assert helper.run_shared("echo", ("k", b""), list(range(8)), [1.0] * 8, _slow_local) == list(range(8))
        assert not helper.status()["failed"]
    finally:
        h.lock.release()
    with pytest.warns(RuntimeWarning, match="did not answer"):
        assert helper.run_shared("echo", ("k", b""), list(range(8)), [1.0] * 8, _slow_local) == list(range(8))
    assert helper.status()["failed"]


def test_a_warning_in_the_child_is_given_here(fresh_helper):
    import warnings

    def local(i):
        warnings.warn("echo", UserWarning)
        time.sleep(0.05)                   # slower than the child: its chunks are not done here for lateness
        return i
    before = _warm()
    with pytest.warns(UserWarning, match="echo"):
        out = helper.run_shared("echo", ("k", b""), list(range(8)), [1.0] * 8, local, (0.0, True))
    assert out == list(range(8))
    st = helper.status()
    assert st["jobs_back"] > before["jobs_back"]                  # the child's answers: None, done here
    assert st["jobs_by_kind"] == before["jobs_by_kind"]


def test_strike_points_in_the_child_are_those_of_this_process(fresh_helper):
    """Unrefined (cut) masks, a mask at the frame's border and a fragmented one, under each cut-end setting."""
    import pickle
    from pestloc.pipeline import LocatorConfig
    from pestloc.types import Instance
    sc = make_scene(PRESETS["default"], calib=CAL, roi=ROI, rng=3, n_larvae=6)
    rig = StereoRig.from_calibration(sc.calib, warn=False)
    H, W = sc.left.shape[:2]
    insts = [Instance.from_full_mask(sc.left_instances == i) for i in np.unique(sc.left_instances) if i]
    extra = []
    for inst in insts[:3]:
        m = inst.mask.copy()
        m[:, : m.shape[1] // 3] = False
        extra.append(Instance(inst.mask, inst.offset_xy, unrefined=Instance(m, inst.offset_xy)))
    extra.append(Instance(insts[0].mask, (0, 5)))
    f = np.zeros((30, 60), bool)
    f[5:15, 2:25] = True
    f[5:15, 35:58] = True
    extra.append(Instance(f, (400, 400)))
    every = insts + extra

    def fields(res):
        return [pickle.dumps((s.point_xy, s.flags, s.body_width_px, s.path_xy, cut)) for s, cut in res]
    cuts = set()
    for cfg in (LocatorConfig(), LocatorConfig(cut_end_on="refined"), LocatorConfig(cut_end_on="unrefined")):
        loc = Locator(rig, segmenter="truth", config=cfg, workers=1)
        key, blob = match_jobs._owner(loc)
        here = match_jobs.strike_points(loc, every, H, W)
        child = match_jobs.serve_strike({}, key, blob, pickle.loads(pickle.dumps(every)), H, W)
        assert fields(child) == fields(here)
        cuts |= {cut for _, cut in here}
        assert any("fragmented" in s.flags for s, _ in here)
    assert cuts == {True, False}               # both answers of the cut-end test occur
