"""`nir`'s seeds, and its instances' cut ends, as jobs for the helper process (`pestloc.helper`).

`NirSegmenter._refine` reads only a window of the frame around each low-res
seed, so a seed and its windows make a self-contained `SeedJob`;
`refine_seeds` has part of a frame's jobs refined by the helper process on
the second core and returns every result in the seeds' order, the same as
one process gives (tests/test_helper.py). The child rebuilds the segmenter
from its configuration (`serve`), so only a plain `NirSegmenter` is shared:
a subclass, or an instance with a method replaced (a timing wrapper, a
test's patch), runs in one process.

`grow_ends` does the same for the growth of cut ends
(`ends.grow_cut_ends`) of each accepted instance: a `GrowJob` carries the
window of the frame that it reads (`grow_window`).
"""

from __future__ import annotations

import pickle
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .. import helper

MIN_JOBS = 4            # fewer seeds than this: not worth the transfer
JOB_OVERHEAD = 12000.0  # px² added to each job's window area in its cost estimate (~1 ms of work)


class SeedJob(NamedTuple):
    """One low-res seed of `NirSegmenter` and the pixels its refinement reads.

    Attributes
    ----------
    box : (int, int, int, int)
        The seed's ``(x, y, w, h)`` in the low-res frame.
    seed_lr : (h, w) ndarray of bool
        Its mask in that box.
    t_min : float
        The darkness that split it off a bigger component (0: none).
    xy : (int, int)
        Full-resolution ``(x, y)`` of the window `grey`.
    grey : ndarray of uint8
        The grey frame's window around the seed.
    xy_lowres : (int, int)
        Low-res ``(x, y)`` of the window `bg`.
    bg : ndarray of uint8
        The low-res background (closing) window covering `grey`.
    """

    box: tuple[int, int, int, int]
    seed_lr: NDArray[np.bool_]
    t_min: float
    xy: tuple[int, int]
    grey: NDArray[np.uint8]
    xy_lowres: tuple[int, int]
    bg: NDArray[np.uint8]


def refine_seeds(segmenter, jobs: list[SeedJob], thr: float, floor: float, collect: bool) -> list[list]:
    """``[segmenter._refine(job, thr, floor, collect) for job in jobs]``, on two processes where it pays."""
    def local(i):
        return segmenter._refine(jobs[i], thr, floor, collect)
    if not _plain(segmenter):
        return [local(i) for i in range(len(jobs))]
    return helper.run_shared("refine", _owner(segmenter), jobs, job_costs(jobs), local, (thr, floor, collect),
                             workers=segmenter.workers, min_jobs=MIN_JOBS)


def job_costs(jobs: list[SeedJob]) -> list[float]:
    """Estimated cost of each job: its full-resolution window's area plus `JOB_OVERHEAD` (a fit to timings:
    it explains 64 % of the variance of the seeds' times on twelve frames)."""
    return [float(j.grey.shape[0] * j.grey.shape[1]) + JOB_OVERHEAD for j in jobs]


def _plain(segmenter) -> bool:
    """Whether the child's rebuilt segmenter does what `segmenter` does: a `NirSegmenter` itself (no subclass)
    with no method replaced on the instance."""
    from .nir import NirSegmenter
    own = vars(segmenter)
    return type(segmenter) is NirSegmenter and not any(k in own for k, v in vars(NirSegmenter).items() if callable(v))


def _owner(segmenter) -> tuple[str, bytes]:
    """`helper.owner_key` of what the child needs to rebuild `segmenter` (config and ``keep_all``), cached."""
    cached = getattr(segmenter, "_helper_key", None)
    if cached is not None and cached[0] is segmenter.config and cached[1] == segmenter.keep_all:
        return cached[2]
    key = helper.owner_key((segmenter.config, segmenter.keep_all))
    segmenter._helper_key = (segmenter.config, segmenter.keep_all, key)
    return key


def serve(state: dict, key: str, blob: bytes | None, jobs: list[SeedJob], thr: float, floor: float,
          collect: bool) -> list[list]:
    """The child's side (`helper.HANDLERS`): rebuild the segmenter of `key` (from `blob`, when sent), refine."""
    if blob is not None:
        from dataclasses import replace

        from .nir import NirSegmenter
        config, keep_all = pickle.loads(blob)
        state[key] = NirSegmenter(replace(config, edge_refiner=None), keep_all=keep_all, workers=1)
    seg = state[key]
    return [seg._refine(j, thr, floor, collect) for j in jobs]


# ------------------------------------------------------------------ growing cut ends (`ends.grow_cut_ends`)
class GrowJob(NamedTuple):
    """One accepted instance whose cut ends may grow back, with the window of the frame that this reads.

    ``inst`` and ``others`` (the frame's other instances that reach into the window) are in the window's
    coordinates; ``xy`` is the window's offset in the frame.
    """

    grey: NDArray[np.uint8]
    xy: tuple[int, int]
    inst: Any
    others: list


def grow_window(shape_hw: tuple[int, int], inst, reach: float) -> tuple[int, int, int, int]:
    """``(x0, y0, x1, y1)``: the frame window that `grow_cut_ends` of `inst` reads, clipped to the frame.

    Its reads reach ``ceil(2 w) + 2`` px (`continuation_scores`) and ``ceil(reach w) + 8`` px
    (`darkness_window`) beyond the mask's box, w the body width, which is below the box's longer side; the
    window reaches ``ceil(max(2, reach) * side) + 10`` px. Where it is not clipped, both functions' own
    windows lie inside it; where it is, its edge is the frame's, so they clip where they would.
    """
    h, w = inst.mask.shape
    pad = int(np.ceil(max(2.0, float(reach)) * max(h, w))) + 10
    x, y = inst.offset_xy
    H, W = shape_hw
    return max(x - pad, 0), max(y - pad, 0), min(x + w + pad, W), min(y + h + pad, H)


def _grow_job(grey, insts: list, i: int, reach: float) -> GrowJob:
    from ..types import Instance
    x0, y0, x1, y1 = grow_window(grey.shape, insts[i], reach)

    def shifted(t):
        return Instance(t.mask, (t.offset_xy[0] - x0, t.offset_xy[1] - y0), t.score, t.label)
    others = []
    for k, t in enumerate(insts):
        (tx, ty), (th, tw) = t.offset_xy, t.mask.shape
        if k != i and tx < x1 and ty < y1 and tx + tw > x0 and ty + th > y0:
            others.append(shifted(t))
    return GrowJob(grey[y0:y1, x0:x1], (x0, y0), shifted(insts[i]), others)


def grow_ends(segmenter, grey, insts: list) -> list:
    """`grow_cut_ends` of each instance (the others as ``others``), on two processes where it pays."""
    from .ends import grow_cut_ends
    cfg = segmenter.config
    params = dict(reach=cfg.grow_reach, fraction=cfg.grow_fraction, gate=cfg.grow_gate, trim=cfg.shadow_trim)

    def local(i):
        return grow_cut_ends(grey, insts[i], others=insts[:i] + insts[i + 1:], **params)
    if not _plain(segmenter) or segmenter.workers < 2 or len(insts) < 2:
        return [local(i) for i in range(len(insts))]
    jobs = [_grow_job(grey, insts, i, cfg.grow_reach) for i in range(len(insts))]
    return helper.run_shared("grow", helper.owner_key(params), jobs, [float(j.grey.size) for j in jobs], local,
                             workers=segmenter.workers, min_jobs=2)


def serve_grow(state: dict, key: str, blob: bytes | None, jobs: list[GrowJob]) -> list:
    """The child's side of `grow_ends` (`helper.HANDLERS`): each job's grown instance, in frame coordinates."""
    from ..types import Instance
    from .ends import grow_cut_ends
    if blob is not None:
        state[key] = pickle.loads(blob)
    out = []
    for j in jobs:
        r = grow_cut_ends(j.grey, j.inst, others=j.others, **state[key])
        out.append(Instance(r.mask, (r.offset_xy[0] + j.xy[0], r.offset_xy[1] + j.xy[1]), r.score, r.label))
    return out
