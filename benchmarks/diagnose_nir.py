"""Why `nir` misses larvae: one row per missed gt larva, then tables by cause, flag and width.

Run: ``.venv/bin/python benchmarks/diagnose_nir.py [--set default] [--seeds 1000 1060]
[--cache /tmp/segcache]`` (scenes are those of bench_segmentation.py, read
from / written to the same cache). Tune on seeds 0-39, report on 1000+.

For every ground-truth larva not matched (mask IoU >= 0.5, one to one, as
`pestloc.evaluation.evaluate`) by the accepted instances, the segmenter is
rerun with ``keep_all=True`` and the larva is put in one cause:

- ``no candidate``: no refined candidate overlaps it; ``(lowres_*)`` says
  which low-resolution prefilter dropped a component over it, ``(below
  threshold)`` that none reached the darkness threshold;
- ``rejected: F``: a candidate has IoU >= 0.5 but fails filter(s) F
  (the first failing filter is used for the table);
- ``merged (with W)``: the best candidate covers >= 60 % of the larva but
  IoU < 0.5, because it also covers W: another larva, a distractor kind, or
  ``other`` (cast shadow, leaf-edge shadow, vein, soil...);
- ``fragment``: the best candidate covers < 60 % of the larva.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_segmentation import _load_or_make, _result  # noqa: E402

FLAGS = ("overlapping", "occluded", "under_leaf", "truncated", "curled", "across_leaf_edge")


def _box_hits(mask, box):
    x, y, w, h = (int(v) for v in box)
    return bool(mask[max(y, 0):y + h, max(x, 0):x + w].any())


def diagnose(scenes, seg, *, verbose=True):
    """Per missed larva: (scene, gt larva dict, cause, detail); plus all larvae with their status."""
    from pestloc.segmentation.nir import NirSegmenter
    diag = NirSegmenter(seg.config, keep_all=True)
    res = [_result(seg.segment(s["left"]), s["inst"].shape) for s in scenes]
    from pestloc.evaluation import EvaluationConfig, SceneTruth, evaluate
    truths = [SceneTruth(f"s{i}", s["gt"], s["inst"]) for i, s in enumerate(scenes)]
    rep = evaluate(truths, res, config=EvaluationConfig(compute_ap=False))
    fn = {(t["scene"], t["gt_id"]) for t in rep["per_target"] if t["match"] == "fn"}
    rows = []
    for k, sc in enumerate(scenes):
        larvae = sc["gt"]["larvae"]
        todo = [lv for lv in larvae if (f"s{k}", lv["id"]) in fn]
        for lv in larvae:
            if lv not in todo:
                rows.append(dict(scene=k, larva=lv, cause="detected", detail=""))
        if not todo:
            continue
        cands = diag.segment(sc["left"])
        feats = diag.last_features
        shape = sc["inst"].shape
        masks = [c.full_mask(shape) for c in cands]
        for lv in todo:
            g = sc["inst"] == lv["id"]
            ga = int(g.sum())
            best, bi, bcov = 0.0, -1, 0.0
            for i, m in enumerate(masks):
                inter = int((m & g).sum())
                if not inter:
                    continue
                iou = inter / (m.sum() + ga - inter)
                if iou > best:
                    best, bi, bcov = iou, i, inter / max(ga, 1)
            if bi < 0:
                pre = [p["reason"] for p in diag.last_prefilter if _box_hits(g, p["bbox_px"])]
                cause, detail = "no candidate", f"({pre[0]})" if pre else "(below threshold)"
            elif best >= 0.5:
                bad = diag.failed_filters(feats[bi])
                cause = "rejected" if bad else "matched elsewhere"
                detail = ",".join(bad)
            elif bcov >= 0.6:
                m = masks[bi] & ~g
                others = [o for o in np.unique(sc["inst"][m]) if o and o != lv["id"]]
                kinds = sorted({d["kind"] for d in sc["gt"].get("distractors", []) if _box_hits(m, d["bbox_px"])})
                cause = "merged"
                detail = "with larva" if others else (f"with {'/'.join(kinds)}" if kinds else "with other")
                detail += f" iou {best:.2f} extra {m.sum() / ga:.1f}x ok={not diag.failed_filters(feats[bi])}"
            else:
                cause, detail = "fragment", f"iou {best:.2f} covers {bcov:.2f}"
            rows.append(dict(scene=k, larva=lv, cause=cause, detail=detail, iou=best))
            if verbose:
                print(f"seed-idx {k:3d} id {lv['id']} w {2 * lv['radius_mm']:.1f} mm ({lv['body_width_px']:.0f} px) "
                      f"vis {lv['visible_px']:5d} flags {','.join(lv['flags']) or '-':<24} {cause}: {detail}")
    return rows, rep


def _table(rows, key, title):
    groups = defaultdict(Counter)
    for r in rows:
        for k in key(r):
            groups[k][r["cause"] if r["cause"] in ("detected",) else "missed"] += 1
    print(f"\n{title:<22} {'n':>4} {'found':>6} {'recall':>7}")
    for k in sorted(groups):
        c = groups[k]
        n = c["detected"] + c["missed"]
        print(f"{k:<22} {n:>4} {c['detected']:>6} {c['detected'] / max(n, 1):>7.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--set", default="default", choices=("default", "hard"))
    ap.add_argument("--seeds", type=int, nargs=2, default=(1000, 1060))
    ap.add_argument("--roi", type=int, nargs=4, default=(768, 512, 1536, 1024))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache"))
    ap.add_argument("-q", "--quiet", action="store_true", help="no per-larva lines")
    args = ap.parse_args()
    import cv2
    cv2.setNumThreads(2)
    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.nir import NirSegmenter
    from pestloc.synthetic import PRESETS, default_calibration
    cal = default_calibration(rng=0)
    seeds = range(*args.seeds)
    tag = f"{'test' if seeds.start >= 1000 else 'tune'}_{args.set}"
    scenes = [_load_or_make(args.cache, tag, PRESETS[args.set], s, tuple(args.roi)) for s in seeds]
    seg = NirSegmenter(scale=ScaleHint(cal.left.fx, (400.0, 600.0)))
    rows, rep = diagnose(scenes, seg, verbose=not args.quiet)
    det = rep["detection"]
    print(f"\n{args.set} seeds {seeds.start}-{seeds.stop - 1}: {len(rows)} larvae, TP {det['tp']} FP {det['fp']} "
          f"FN {det['fn']}, F1 {det['f1'] or 0:.3f} (precision {det['precision'] or 0:.3f}, "
          f"recall {det['recall'] or 0:.3f})")
    missed = [r for r in rows if r["cause"] != "detected"]
    print(f"\nmissed by cause ({len(missed)}):")
    causes = Counter(f"{r['cause']} {r['detail'].split('iou')[0].split(',')[0]}".strip() for r in missed)
    for c, v in causes.most_common():
        print(f"  {v:4d}  {c}")
    _table(rows, lambda r: [f for f in r["larva"]["flags"] if f in FLAGS] or ["(no flag)"], "flag")
    bins = (0, 2.0, 3.0, 4.0, 9.0)
    _table(rows, lambda r: [next(f"{a:.0f}-{b:.0f} mm" for a, b in zip(bins, bins[1:])
                                 if a <= 2 * r["larva"]["radius_mm"] < b)], "body width")
    pxbins = (0, 8, 12, 18, 100)
    _table(rows, lambda r: [next(f"{a:>2}-{b:<3} px" for a, b in zip(pxbins, pxbins[1:])
                                 if a <= r["larva"]["body_width_px"] < b)], "body width px")
    fps = [t for t in rep["per_target"] if t["match"] == "fp"]
    print(f"\nFPs {len(fps)}: on distractors {rep['fp_on_distractors']}")


if __name__ == "__main__":
    main()
