"""docs/img/crossing_split.png: `nir` instances of crossing larvae without and with the crossing split.

Run: ``.venv/bin/python benchmarks/figure_crossing.py [--cache /tmp/segcache] [--out docs/img/crossing_split.png]
[SEED ...]``.

Each row is one generator scene (``default``, 1536x1024 window of the
3072x2048 sensor, as `bench_segmentation.py`; seeds below 1000 are tuning
scenes, 1000 and up held out), cut around its larvae flagged
``overlapping`` and magnified 2x: left the image, middle the `nir`
instances with ``NirConfig(crossing=None)``, right with the crossing split
(the default); one colour per instance, the true outlines of the
overlapping larvae in thin green.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from bench_segmentation import _load_or_make

ROI = (768, 512, 1536, 1024)
DEFAULT_SEEDS = (39,)
COLOURS = ((0, 0, 255), (255, 128, 0), (0, 220, 255), (255, 0, 255), (0, 128, 255))


def _draw(img, insts, shape, window, truth):
    x0, y0, x1, y1 = window
    out = cv2.cvtColor(img[y0:y1, x0:x1], cv2.COLOR_GRAY2BGR)
    out = cv2.resize(out, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    for m in truth:
        cs, _ = cv2.findContours(cv2.resize(m[y0:y1, x0:x1].astype(np.uint8), None, fx=2, fy=2,
                                            interpolation=cv2.INTER_NEAREST), cv2.RETR_EXTERNAL,
                                 cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, cs, -1, (0, 200, 0), 1)
    k = 0
    for inst in insts:
        full = np.zeros(shape, np.uint8)
        ix, iy = inst.offset_xy
        full[iy:iy + inst.mask.shape[0], ix:ix + inst.mask.shape[1]] = inst.mask
        sub = full[y0:y1, x0:x1]
        if not sub.any():
            continue
        cs, _ = cv2.findContours(cv2.resize(sub, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST),
                                 cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, cs, -1, COLOURS[k % len(COLOURS)], 2)
        k += 1
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("seeds", nargs="*", type=int, default=list(DEFAULT_SEEDS))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache"))
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "docs/img/crossing_split.png")
    args = ap.parse_args()
    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.nir import NirConfig, NirSegmenter
    from pestloc.synthetic import PRESETS, default_calibration

    scale = ScaleHint(default_calibration(rng=0).left.fx, (400.0, 600.0))
    with_split, without = NirSegmenter(scale=scale), NirSegmenter(replace(NirConfig(), crossing=None), scale=scale)
    rows = []
    for seed in args.seeds:
        tag = "test_default" if seed >= 1000 else "tune_default"
        sc = _load_or_make(args.cache, tag, PRESETS["default"], seed, ROI)
        ids = [g["id"] for g in sc["gt"]["larvae"] if "overlapping" in g["flags"]]
        if not ids:
            print(f"seed {seed}: no overlapping larvae, skipped")
            continue
        truth = [sc["inst"] == i for i in ids]
        ys, xs = np.nonzero(np.any(truth, axis=0))
        H, W = sc["inst"].shape
        window = (max(xs.min() - 30, 0), max(ys.min() - 30, 0), min(xs.max() + 30, W), min(ys.max() + 30, H))
        raw = cv2.resize(cv2.cvtColor(sc["left"][window[1]:window[3], window[0]:window[2]], cv2.COLOR_GRAY2BGR),
                         None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
        panels = [raw] + [_draw(sc["left"], seg.segment(sc["left"]), (H, W), window, truth)
                          for seg in (without, with_split)]
        rows.append(np.hstack([np.pad(p, ((0, 0), (0, 6), (0, 0))) for p in panels]))
    if not rows:
        raise SystemExit("no scene with overlapping larvae among the seeds")
    width = max(r.shape[1] for r in rows)
    img = np.vstack([np.pad(r, ((0, 6), (0, width - r.shape[1]), (0, 0))) for r in rows])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), img)
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")


if __name__ == "__main__":
    main()
