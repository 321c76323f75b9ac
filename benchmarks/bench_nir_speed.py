"""Speed of the `nir` segmenter on full 3072x2048 frames: per frame, per stage, against plain Otsu.

Run: ``.venv/bin/python benchmarks/bench_nir_speed.py [--scenes 3] [--repeats 7] [--threads 2]
[--cache ~/.cache/pestloc-bench] [--compare-nir OLD_NIR.py] [--no-locate]``.

The frames are the left images of ``pestloc bench``'s stage scenes (preset
``default``, 5 larvae, seeds 0..``--scenes``-1, shared cache). Each
segmenter is timed on each frame after a warm-up, the segmenters taking
turns (fair on a loaded machine; `bench_segmentation._time_interleaved`),
and the median of ``--repeats`` runs is printed per frame, with the
plain-Otsu baseline (`OtsuSegmenter`: blur, global Otsu, components, instances)
measured in the same run, and the bare reference ``otsu-cc`` (the same
blur, threshold and ``connectedComponentsWithStats``, without building
instances) with the ratio to it; ``nir-1proc`` is `nir` in one process
(``workers=1``: no helper process, `pestloc.helper`), with the
ratio of `nir` to it. ``--compare-nir`` also times another version of the
nir module (e.g. a copy of the old one).

Last, the whole ``Locator.locate`` of the same pairs is timed with
``nir``, with ``nir`` in one process and with ``nir`` without its shadow
trim, taking turns.

The stage table times the nir segmenter's own functions (inclusive: a
function's time contains the functions it calls) with wrappers, in
separate runs so that they do not slow the headline numbers; the
low-resolution pass is the frame time minus `_refine`.
"""

from __future__ import annotations

import argparse
import functools
import importlib.util
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
METHODS = ("_threshold", "_split_big", "_refine", "_crop", "_component_mask", "_pieces", "_split",
           "_split_touching")
FUNCTIONS = ("_components", "_fill_small_holes", "_features", "_shape")


class _OtsuComponents:
    """The bare reference: blur, global Otsu, ``connectedComponentsWithStats`` (no instances built)."""

    def segment(self, image):
        grey = cv2.GaussianBlur(image, (0, 0), 1.0)
        _, dark = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
        return cv2.connectedComponentsWithStats(dark, connectivity=8)[0]


def _load(name: str, path: Path):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod


def _instrument(mod, seg) -> dict[str, list[float]]:
    """Wrap the segmenter's stage functions that exist in `mod` with timers; returns the log."""
    log: dict[str, list[float]] = defaultdict(list)

    def timed(name, fn):
        @functools.wraps(fn)
        def wrapper(*a, **k):
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                log[name].append(time.perf_counter() - t)
        return wrapper

    for name in METHODS:
        if hasattr(seg, name):
            setattr(seg, name, timed(name, getattr(seg, name)))
    for name in FUNCTIONS:
        if hasattr(mod, name):
            setattr(mod, name, timed(name, getattr(mod, name)))
    return log


def _stages(mod, frames, scale, repeats: int) -> list[tuple[str, float, float]]:
    """(stage, ms per frame, calls per frame) of an instrumented fresh segmenter, in one process (the
    wrappers do not reach the helper process)."""
    seg = _one_process(mod, scale)
    originals = {n: getattr(mod, n) for n in FUNCTIONS if hasattr(mod, n)}
    log = _instrument(mod, seg)
    try:
        for im in frames:
            seg.segment(im)
        log.clear()
        totals = []
        for _ in range(repeats):
            for im in frames:
                t = time.perf_counter()
                seg.segment(im)
                totals.append(time.perf_counter() - t)
    finally:
        for n, fn in originals.items():
            setattr(mod, n, fn)
    k = len(totals)
    rows = [("segment (whole)", 1e3 * sum(totals) / k, 1.0),
            ("low-res pass (whole - _refine)", 1e3 * (sum(totals) - sum(log.get("_refine", []))) / k, 1.0)]
    rows += [(n, 1e3 * sum(log[n]) / k, len(log[n]) / k) for n in METHODS + FUNCTIONS if n in log]
    return rows


def _one_process(mod, scale):
    """`mod`'s NirSegmenter without the helper process (older versions had none)."""
    try:
        return mod.NirSegmenter(scale=scale, workers=1)
    except TypeError:
        return mod.NirSegmenter(scale=scale)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=3, help="frames (seeds 0..N-1 of `pestloc bench`)")
    ap.add_argument("--repeats", type=int, default=7, help="timed runs per frame and segmenter")
    ap.add_argument("--threads", type=int, default=2, help="OpenCV threads")
    ap.add_argument("--cache", type=Path, default=Path("~/.cache/pestloc-bench"), help="scene cache folder")
    ap.add_argument("--compare-nir", type=Path, default=None, metavar="NIR_PY",
                    help="another version of nir.py, timed in the same run (nir-cmp)")
    ap.add_argument("--no-locate", action="store_true",
                    help="skip timing the whole Locator.locate with and without the shadow trim")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    from pestloc import benchmark as bm
    from pestloc.pipeline import LocatorConfig
    from pestloc.segmentation import nir
    from pestloc.segmentation.base import ScaleHint

    sys.path.insert(0, str(HERE))
    from bench_segmentation import _time_interleaved

    cache = bm.SceneCache(args.cache)
    cfg = bm.BenchConfig(n_scenes=args.scenes)
    scenes = bm.stage_scenes(cache, cfg)
    frames = [s.left for s in scenes]
    scale = ScaleHint(scenes[0].calib.left.fx, LocatorConfig().depth_range_mm)  # as the Locator's
    mods = {"nir": nir}
    if args.compare_nir is not None:
        mods["nir-cmp"] = _load("pestloc.segmentation._nir_speed_cmp", args.compare_nir)
    segs = {name: m.NirSegmenter(scale=scale) for name, m in mods.items()}
    segs["nir-1proc"] = _one_process(nir, scale)
    from pestloc import helper
    helper.wait_until_ready()
    segs["otsu"] = nir.OtsuSegmenter()
    segs["otsu-cc"] = _OtsuComponents()
    h, w = frames[0].shape
    print(f"{len(frames)} frames {w}x{h} (preset {cfg.preset}, {cfg.n_larvae} larvae), {args.threads} OpenCV "
          f"threads, median of {args.repeats} interleaved runs after a warm-up")
    names = list(segs)
    print(f"{'frame':<7}" + "".join(f"{n + ' ms':>12}" for n in names) + f"{'nir/otsu-cc':>12}{'nir/1proc':>12}"
          + (f"{'nir / cmp':>12}" if "nir-cmp" in segs else "") + f"{'instances':>11}")
    per = defaultdict(list)
    for i, im in enumerate(frames):
        ms = dict(zip(names, _time_interleaved([(segs[n], im) for n in names], reps=args.repeats)))
        for n in names:
            per[n].append(ms[n])
        print(f"s{i:<6}" + "".join(f"{ms[n]:>12.1f}" for n in names) + f"{ms['nir'] / ms['otsu-cc']:>11.2f}x"
              + f"{ms['nir'] / ms['nir-1proc']:>11.2f}x"
              + (f"{ms['nir'] / ms['nir-cmp']:>11.2f}x" if "nir-cmp" in ms else "")
              + f"{len(segs['nir'].segment(im)):>11}")
    med = {n: float(np.median(v)) for n, v in per.items()}
    print(f"{'median':<7}" + "".join(f"{med[n]:>12.1f}" for n in names) + f"{med['nir'] / med['otsu-cc']:>11.2f}x"
          + f"{med['nir'] / med['nir-1proc']:>11.2f}x"
          + (f"{med['nir'] / med['nir-cmp']:>11.2f}x" if "nir-cmp" in med else ""))
    for name, m in mods.items():
        print(f"\nstages of {name} ({m.__file__}), inclusive ms per frame, mean of {args.repeats} x "
              f"{len(frames)} instrumented runs:")
        print(f"  {'stage':<32}{'ms/frame':>10}{'calls/frame':>13}")
        for stage, t, calls in _stages(m, frames, scale, args.repeats):
            print(f"  {stage:<32}{t:>10.2f}{calls:>13.1f}")
    if not args.no_locate:
        _time_locate(scenes, scale, args.repeats)


def _time_locate(scenes, scale, repeats: int) -> None:
    """Whole `Locator.locate` per pair (images in memory: no decoding), `nir` with and without its
    shadow trim taking turns; the trimmed masks are smaller, so the matching costs less."""
    from pestloc.pipeline import Locator
    from pestloc.rectification import StereoRig
    from pestloc.segmentation.nir import NirConfig, NirSegmenter
    rig = StereoRig.from_calibration(scenes[0].calib)
    locs = {"nir": Locator(rig, segmenter=NirSegmenter(scale=scale)),
            "nir, one process": Locator(rig, segmenter=NirSegmenter(scale=scale, workers=1), workers=1),
            "nir, no shadow trim": Locator(rig, segmenter=NirSegmenter(NirConfig(shadow_trim=None), scale=scale))}
    total, seg = defaultdict(list), defaultdict(list)
    for loc in locs.values():
        for s in scenes:
            loc.locate(s.left, s.right)                      # warm-up (JIT kernels, caches)
    for _ in range(repeats):
        for s in scenes:
            for name, loc in locs.items():
                t = time.perf_counter()
                det = loc.locate(s.left, s.right)
                total[name].append((time.perf_counter() - t) * 1e3)
                seg[name].append(det.timings_ms["segment"])
    print(f"\nLocator.locate per pair ({len(scenes)} pairs x {repeats}, taking turns), median [min-max] ms:")
    for name in locs:
        print(f"  {name:<22} total {np.median(total[name]):6.1f} [{min(total[name]):.1f}-{max(total[name]):.1f}]"
              f"   segment {np.median(seg[name]):6.1f}")


if __name__ == "__main__":
    main()
