"""The helper process of `nir` (`pestloc.segmentation.helper`): the same result as one process, and a safe fallback."""

from __future__ import annotations

import numpy as np
import pytest

from pestloc.segmentation import helper
from pestloc.segmentation.base import ScaleHint
from pestloc.segmentation.nir import NirSegmenter
from pestloc.synthetic import PRESETS, default_calibration, make_scene

CAL = default_calibration(rng=0)
SCALE = ScaleHint(CAL.left.fx, (400.0, 600.0))
ROI = (768, 512, 1536, 1024)


@pytest.fixture(scope="module")
def frames():
    """Scenes with many seeds: distractors, shadows and several larvae (>= `helper.MIN_JOBS` seeds each)."""
    return [make_scene(PRESETS["default"], calib=CAL, roi=ROI, rng=s, n_larvae=5, right=False).left
            for s in (0, 1)]


@pytest.fixture
def fresh_helper():
    helper.shutdown()
    yield
    helper.shutdown()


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
    assert len(a) == len(b) > helper.MIN_JOBS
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
    assert helper._plain(seg) and not helper._plain(Sub(scale=SCALE))
    assert helper._plain(NirSegmenter(scale=SCALE, workers=2, config=None))
    seg._pieces = lambda *a, **k: []                             # a patched instance keeps its work here
    assert not helper._plain(seg)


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
    with pytest.raises(ValueError, match="PESTLOC_WORKERS"):
        helper.default_workers()
    with pytest.raises(ValueError, match="workers"):
        NirSegmenter(scale=SCALE, workers=0)


def test_jobs_are_taken_costliest_first_and_every_one_once():
    rng = np.random.default_rng(0)
    jobs = [helper.SeedJob((0, 0, 1, 1), None, 0.0, (0, 0), np.zeros((int(h), int(w)), np.uint8), (0, 0), None)
            for h, w in rng.integers(5, 200, size=(30, 2))]
    cost = helper.job_costs(jobs)
    from collections import deque
    pending = deque(sorted(range(len(jobs)), key=lambda i: -cost[i]))
    taken = []
    while pending:
        chunk = helper.take_chunk(pending, cost, 0.15 * sum(cost[i] for i in pending))
        assert chunk
        taken += chunk
    assert sorted(taken) == list(range(len(jobs)))
    assert [cost[i] for i in taken] == sorted(cost, reverse=True)
