"""Why the `maskrcnn` segmenter misses larvae: one row per missed gt larva, then tables by cause and flag.

Run: ``.venv/bin/python benchmarks/diagnose_maskrcnn.py [--model shipped|MODEL.onnx] [--difficulty default]
[--seeds 1000 1110] [--cache /tmp/segcache]`` (the scenes of bench_segmentation.py, read from /
written to the same cache). Report on seeds 1000+, the held-out set.

Each ground-truth larva with a visible mask is put in one cause, by its
best mask IoU with the segmenter's output (its operating threshold
applied) and with every scored detection down to the network's floor
(`MaskRcnnSegmenter.keep_ranked`):

- ``found``: an output instance has IoU >= 0.5 (best IoU per larva, not
  one to one; a mask over two larvae counts at most for the one it mostly
  covers);
- ``low score``: only a detection below the operating threshold has
  IoU >= 0.5;
- ``poor mask (IoU 0.3-0.5)`` / ``poor mask (IoU < 0.3)``: the best
  detection overlaps the larva but its mask does not fit (a mask over two
  crossing larvae, a body cut short, a mask that takes in a shadow);
- ``nothing``: no detection overlaps it.

Output instances with IoU < 0.5 with every larva are counted as false
positives, split by whether they overlap a larva at all (a second
detection of a found larva is not counted, unlike in
`pestloc.evaluation.evaluate`). The flag table gives the share found and
the other causes as counts.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_segmentation import _load_or_make  # noqa: E402

CAUSES = ("found", "low score", "poor mask (IoU 0.3-0.5)", "poor mask (IoU < 0.3)", "nothing")
SHORT = {"low score": "low score", "poor mask (IoU 0.3-0.5)": "IoU .3-.5", "poor mask (IoU < 0.3)": "IoU < .3",
         "nothing": "nothing"}


def _full(inst, shape_hw) -> np.ndarray:
    m = np.zeros(shape_hw, bool)
    x, y = inst.offset_xy
    h, w = inst.mask.shape
    m[y:y + h, x:x + w] = inst.mask
    return m


def _best(gm: np.ndarray, masks: list[tuple[np.ndarray, float]]) -> tuple[float, float]:
    """Best IoU with the larva's mask `gm` over (mask, score) pairs, and that detection's score."""
    best_iou, best_score = 0.0, 0.0
    for m, score in masks:
        inter = int(np.count_nonzero(m & gm))
        if inter:
            iou = inter / int(np.count_nonzero(m | gm))
            if iou > best_iou:
                best_iou, best_score = iou, score
    return best_iou, best_score


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="shipped", help="an exported .onnx, or 'shipped'")
    ap.add_argument("--difficulty", dest="dname", default="default", choices=("default", "hard"))
    ap.add_argument("--seeds", type=int, nargs=2, default=(1000, 1110))
    ap.add_argument("--roi", type=int, nargs=4, default=(768, 512, 1536, 1024))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)

    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.maskrcnn import MaskRcnnSegmenter
    from pestloc.synthetic import PRESETS, default_calibration

    cal = default_calibration(rng=0)
    seg = MaskRcnnSegmenter(None if args.model == "shipped" else args.model,
                            scale=ScaleHint(cal.left.fx, (400.0, 600.0)), threads=args.threads)
    seg.keep_ranked = True
    seeds = range(*args.seeds)
    tag = f"{'test' if seeds.start >= 1000 else 'tune'}_{args.dname}"
    causes: Counter = Counter()
    by_flag: dict = defaultdict(Counter)
    fps: Counter = Counter()
    print(f"model {args.model}, set {args.dname}, seeds {seeds.start}-{seeds.stop - 1}, "
          f"operating threshold {seg.config.score_threshold}")
    for s in seeds:
        sc = _load_or_make(args.cache, tag, PRESETS[args.dname], s, tuple(args.roi))
        inst = sc["inst"]
        out = [(_full(t, inst.shape), t.score) for t in seg.segment(sc["left"])]
        ranked = [(_full(t, inst.shape), t.score) for t in seg.last_ranked]
        gms = {g["id"]: inst == g["id"] for g in sc["gt"]["larvae"]}
        for g in sc["gt"]["larvae"]:
            gm = gms[g["id"]]
            if not gm.any():
                continue
            oi, _ = _best(gm, out)
            ri, rs = _best(gm, ranked)
            cause = ("found" if oi >= 0.5 else "low score" if ri >= 0.5 else "poor mask (IoU 0.3-0.5)"
                     if ri >= 0.3 else "poor mask (IoU < 0.3)" if ri > 0 else "nothing")
            causes[cause] += 1
            for f in g["flags"] or ["none"]:
                by_flag[f][cause] += 1
            if cause != "found":
                print(f"  seed {s} larva {g['id']}: {cause:<24} flags {','.join(g['flags']) or '-':<34} "
                      f"width {g['body_width_px']:4.1f} px, visible {g['visible_px']:5d} px, "
                      f"best IoU {ri:.2f} (score {rs:.2f}), of the output {oi:.2f}")
        for m, _ in out:
            best = max((_best(gm, [(m, 1.0)])[0] for gm in gms.values()), default=0.0)
            if best < 0.5:
                fps["on a larva (IoU < 0.5)" if best > 0 else "off every larva"] += 1
    n = sum(causes.values())
    print(f"\n{n} larvae with a visible mask")
    print(f"{'cause':<26} {'larvae':>6}")
    for c in CAUSES:
        print(f"{c:<26} {causes[c]:>6}")
    print(f"\n{'flag':<18} {'n':>4} {'found':>6} " + " ".join(f"{SHORT[c]:>10}" for c in CAUSES[1:]))
    for f in sorted(by_flag, key=lambda k: (k != "none", k)):
        row = by_flag[f]
        tot = sum(row.values())
        print(f"{f:<18} {tot:>4} {row['found'] / tot:>6.2f} " + " ".join(f"{row[c]:>10}" for c in CAUSES[1:]))
    print("\nfalse positives: " + (", ".join(f"{k} {v}" for k, v in fps.items()) or "none"))


if __name__ == "__main__":
    main()
