"""The `Locator`'s targets as jobs that the helper process can match and triangulate (`pestloc.helper`).

(`strike_points` does the same for each instance's strike point and cut-end test, which read only its mask.)

Once a target's strike point and sample points are known and its rectified
crops of both images are cut (`Locator._match_prepare`), its matching and
triangulation (`Locator._match_finish`) read nothing else of the frame. A
`MatchJob` carries the target and those crops; `match_targets` has part of
a frame's jobs done by the helper process on the second core and returns
every target in order, the same as one process gives (tests/test_helper.py).

The child rebuilds the locator from its rig, configuration and robot
transform (`serve`), so only a plain `Locator` is shared. A job the child
cannot finish (its matches would need the images outside the crops, which
the crops' margins are made to prevent) is done in this process.

Timings: with the helper, the matching of the targets runs in both
processes at once; the ``match`` and ``triangulate`` stages then report that
section's wall time, split between them in proportion to the time each
took in the jobs, so that the stages still add up to the frame's time.
"""

from __future__ import annotations

import pickle
import time
from typing import Any, NamedTuple

import numpy as np

from . import helper

JOB_OVERHEAD = 60000.0   # px² of crop added to each target's crop area in its cost estimate
STAGES = ("rectify", "match", "triangulate")


class MatchJob(NamedTuple):
    """One target prepared for matching: the target, `Locator._match_prepare`'s tuple (with the rectified
    crops), its 2D strike point (full image, px) and its `StrikePoint`."""

    tgt: Any
    prep: tuple
    p2d: np.ndarray
    sp: Any


def match_targets(locator, jobs: list[MatchJob], grey_l, grey_r, timings: dict) -> list[tuple[Any, list]]:
    """``(target, row offsets)`` of each job, matched and triangulated; `timings` (ms) gets their stages."""
    def finish(i, tm):
        j = jobs[i]
        offsets: list = []
        locator._match_finish(j.tgt, j.prep, j.p2d, j.sp, grey_l, grey_r, tm, offsets)
        return j.tgt, offsets

    if not (_plain(locator) and locator.workers >= 2 and len(jobs) >= 2):
        return [finish(i, timings) for i in range(len(jobs))]

    def local(i):
        tm = dict.fromkeys(STAGES, 0.0)
        return (*finish(i, tm), tm)
    t0 = time.perf_counter()
    done = helper.run_shared("match", _owner(locator), jobs, [j.prep[-1].w * j.prep[-1].h + JOB_OVERHEAD
                                                                 for j in jobs], local, workers=locator.workers)
    wall = 1e3 * (time.perf_counter() - t0)
    spent = {k: sum(d[2].get(k, 0.0) for d in done) for k in STAGES}
    total = sum(spent.values())
    for k in STAGES:                       # the section's wall time, shared out as the jobs spent theirs
        timings[k] += wall * spent[k] / total if total > 0 else 0.0
    return [(tgt, offsets) for tgt, offsets, _ in done]


def _plain(locator) -> bool:
    """Whether the child's rebuilt locator does what `locator` does (a `Locator` itself, no method replaced)."""
    from .pipeline import Locator
    own = vars(locator)
    return type(locator) is Locator and not any(k in own for k, v in vars(Locator).items() if callable(v))


def _parts(locator) -> tuple:
    """What `_match_finish` reads of a locator: its rig, configuration, robot transform, workspace, disparity
    range, its matcher's settings and whether it holds guessed rings (which depends on its segmenter; attributes
    a caller may have set after construction included)."""
    m = locator.matcher
    return (locator.rig, locator.config, locator.robot_from_camera, locator.workspace_mm,
            locator.disparity_range_px, m.disparity_range_px, m.match_config, m.mask_margin_px,
            locator.hold_guessed_rings)


def _owner(locator) -> tuple[str, bytes]:
    """`helper.owner_key` of `_parts` of the locator, cached on it while they stay the same objects."""
    parts = _parts(locator)
    cached = getattr(locator, "_helper_key", None)
    if cached is not None and all(a is b for a, b in zip(cached[0], parts)):
        return cached[1]
    key = helper.owner_key(parts)
    locator._helper_key = (parts, key)
    return key


def strike_points(locator, instances: list, H: int, W: int) -> list[tuple[Any, bool]]:
    """``(strike_point, cut end)`` of each instance, as `Locator.locate` computes them, on two processes where
    it pays: the `StrikePoint` of its mask (border-aware) and, unless the mask is ``fragmented``,
    `Locator._has_cut_end`. Both read only the instance (its mask, and its unrefined mask if it has one)."""
    from .pipeline import _touches_border
    from .strike import strike_point

    def local(i):
        inst = instances[i]
        sp = strike_point(inst.mask, config=locator.config.strike, touches_border=_touches_border(inst, H, W))
        return sp, ("fragmented" not in sp.flags and locator._has_cut_end(inst, sp, H, W))
    if not (_plain(locator) and locator.workers >= 2 and len(instances) >= 2):
        return [local(i) for i in range(len(instances))]
    return helper.run_shared("strike", _owner(locator), instances, [_strike_cost(i) for i in instances], local,
                             (H, W), workers=locator.workers)


def _strike_cost(inst) -> float:
    """A strike job's cost estimate: the pixels it thins (the unrefined mask is thinned again for its cut ends)."""
    return float(inst.mask.size + (inst.unrefined.mask.size if inst.unrefined is not None else 0))


def serve_strike(state: dict, key: str, blob: bytes | None, instances: list, H: int, W: int) -> list:
    """The child's side of `strike_points` (`helper.HANDLERS`)."""
    from .pipeline import _touches_border
    from .strike import strike_point
    loc = _child_locator(key, blob)
    out = []
    for inst in instances:
        sp = strike_point(inst.mask, config=loc.config.strike, touches_border=_touches_border(inst, H, W))
        out.append((sp, "fragmented" not in sp.flags and loc._has_cut_end(inst, sp, H, W)))
    return out


_LOCATORS: dict = {}                       # the child's locators, by key (one per rig and configuration)


def _child_locator(key: str, blob: bytes | None):
    if blob is not None and key not in _LOCATORS:
        from .pipeline import Locator
        from .roi_matching import RoiMatcher
        rig, config, robot_from_camera, workspace, d_range, m_range, m_config, m_margin, hold = pickle.loads(blob)
        loc = Locator(rig, segmenter="truth", config=config, robot_from_camera=robot_from_camera, workers=1)
        loc.workspace_mm, loc.disparity_range_px, loc.hold_guessed_rings = workspace, d_range, hold
        if (m_range, m_config, m_margin) != (loc.matcher.disparity_range_px, loc.matcher.match_config,
                                            loc.matcher.mask_margin_px):
            loc.matcher = RoiMatcher(rig, m_range, match_config=m_config, mask_margin_px=m_margin)
        _LOCATORS[key] = loc
    return _LOCATORS[key]


def serve(state: dict, key: str, blob: bytes | None, jobs: list[MatchJob]) -> list:
    """The child's side (`helper.HANDLERS`): rebuild the locator of `key`, finish each job (None: it could not)."""
    loc = _child_locator(key, blob)
    out = []
    for j in jobs:
        j.prep[-1].matcher = loc.matcher
        tm = dict.fromkeys(STAGES, 0.0)
        offsets: list = []
        try:
            loc._match_finish(j.tgt, j.prep, j.p2d, j.sp, None, None, tm, offsets)
        except Exception:                  # e.g. a match outside the crops, which needs the images: done there
            out.append(None)
            continue
        out.append((j.tgt, offsets, tm))
    return out
