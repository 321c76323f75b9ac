"""`nir`'s seeds as jobs that the helper process can refine (`pestloc.helper`).

`NirSegmenter._refine` reads only a window of the frame around each low-res
seed, so a seed and its windows make a self-contained `SeedJob`;
`refine_seeds` has part of a frame's jobs refined by the helper process on
the second core and returns every result in the seeds' order, the same as
one process gives (tests/test_helper.py). The child rebuilds the segmenter
from its configuration (`serve`), so only a plain `NirSegmenter` is shared:
a subclass, or an instance with a method replaced (a timing wrapper, a
test's patch), runs in one process.
"""

from __future__ import annotations

import pickle
from typing import NamedTuple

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
