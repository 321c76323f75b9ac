"""Classical segmenters (otsu, nir, hsv) on generator scenes: detection, FP per distractor kind, speed.

Run: ``.venv/bin/python benchmarks/bench_segmentation.py [--seeds 1000 1110] [--empty 60]
[--cache /tmp/segcache] [--stereo]``.

Scenes are ROI renders at full pixel scale (``--roi``, default the central
1536x1024 of the 3072x2048 sensor) and are cached as ``.npz`` under
``--cache``; the first run renders them (about 3-5 s each, twice that with
``--stereo``). Prints, per segmenter and difficulty: F1 / precision /
recall (mask IoU >= 0.5, `pestloc.evaluation.evaluate`), mean mask IoU of
matched unflagged larvae, overlapping larvae found, FPs per distractor kind,
FPs on ``--empty`` empty frames (with ``--ap``, COCO mask AP over the
targets and, for ``maskrcnn``, also over every scored detection down to the
network's floor of 0.3, COCO's own protocol), and the segmenter's time on one full
3072x2048 frame (median of 7, segmenters taking turns, ``--threads`` OpenCV threads).
``--stereo`` also runs the full `pestloc.pipeline.Locator` (hole check on
and off) on the default scenes, and prints the 3D error on the unflagged
larvae it detects, with and without the shadow trim of the `nir` masks and
the continuation check (``LocatorConfig.continuation_check``, off by default;
and with ``--maskrcnn``, with and without growing its box-cut mask ends, and
with the continuation check; ``--edge-refiner R.onnx`` adds the rows
``maskrcnn+edge`` and ``nir+edge``, the same segmenters with that learned
edge refiner, and then the row ``maskrcnn`` runs without one). ``--compare-nir OLD_NIR.py`` also scores
and times another version of the nir module (``nir-cmp``) in the same run,
so that timings on a loaded machine compare. ``nir`` accepts its candidates
by the shipped learned model (the default since session 20);
``nir-thresholds`` is `nir` with its hand-set appearance thresholds (the
default before); ``--nir-acceptance MODEL.json`` adds a row ``nir-model``
for a model of `pestloc fit-nir` (e.g. one fitted with ``--select best``).
Tuning used seeds 0-39 (the learned acceptance: generator seeds 5000-5159,
6000-6031 and 7000-7059); report on 1000-1109 and, fresh in session 20,
``--seeds 1200 1310 --empty 100 --empty-seed 2200``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np


def _load_or_make(cache: Path, tag: str, cfg, seed: int, roi, *, n_larvae=None, right=False):
    from pestloc.synthetic import default_calibration, make_scene
    fn = cache / tag / f"{seed}.npz"
    if fn.exists():
        d = np.load(fn)
        if not right or "right" in d:
            return dict(left=d["left"], right=d["right"] if "right" in d else None, inst=d["inst"],
                        gt=json.loads(str(d["gt"])))
    sc = make_scene(cfg, calib=default_calibration(rng=0), roi=roi, rng=seed, n_larvae=n_larvae, right=right)
    fn.parent.mkdir(parents=True, exist_ok=True)
    arrays = dict(left=sc.left, inst=sc.left_instances, gt=json.dumps(sc.gt))
    if right:
        arrays["right"] = sc.right
    tmp = fn.with_suffix(".tmp.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, fn)
    return dict(left=sc.left, right=sc.right, inst=sc.left_instances, gt=sc.gt)


def _result(instances, shape_hw) -> dict:
    from pestloc.results import instance_to_rle
    H, W = shape_hw
    return {"format": "pestloc.result/1", "image_size": [W, H],
            "targets": [{"id": i + 1, "bbox_px": list(t.bbox_xywh), "mask_rle": instance_to_rle(t, (H, W)),
                         "score": float(t.score)} for i, t in enumerate(instances)]}


def _evaluate(scenes, results, *, ap=False, ranked=None) -> dict:
    from pestloc.evaluation import EvaluationConfig, SceneTruth, evaluate
    truths = [SceneTruth(f"s{i}", s["gt"], s["inst"]) for i, s in enumerate(scenes)]
    rep = evaluate(truths, results, config=EvaluationConfig(compute_ap=ap))
    if ap and ranked is not None:        # COCO's protocol: AP over every scored detection
        seg = evaluate(truths, results, config=EvaluationConfig(compute_ap=True), ranked=ranked)["segmentation"]
        rep["segmentation_ranked"] = seg
    ious = [t["iou"] for t in rep["per_target"] if t["match"] == "tp" and not t["flags"]]
    ovl = [t for t in rep["per_target"] if t["gt_id"] is not None and "overlapping" in t["flags"]]
    return dict(det=rep["detection"], fp_kinds=rep["fp_on_distractors"], seg=rep.get("segmentation") or {},
                seg_ranked=rep.get("segmentation_ranked"),
                miou=float(np.mean(ious)) if ious else float("nan"),
                ovl=(sum(t["match"] == "tp" for t in ovl), len(ovl)))


def _print_3d(name, scenes, results) -> None:
    """3D error of the pipeline on the unflagged larvae it detects (mask IoU >= 0.5) and may fire at.

    Over located targets without a blocking flag (`pestloc.pipeline.BLOCKING_FLAGS`), as issue #5's
    goals are stated for the true masks (benchmarks/accuracy_truth.py). Then every shot the robot would
    fire (``fire`` true), at any larva, flagged or not, and at no larva: a hit is within the 1.4 mm spot
    radius, a miss is further off (session 25: a change that helps the unflagged larvae can cost shots at
    the flagged ones).
    """
    from pestloc.evaluation import EvaluationConfig, SceneTruth, evaluate
    from pestloc.pipeline import BLOCKING_FLAGS
    truths = [SceneTruth(f"s{i}", s["gt"], s["inst"]) for i, s in enumerate(scenes)]
    rep = evaluate(truths, results, config=EvaluationConfig(compute_ap=False))
    flags = {(f"s{i}", t["id"]): set(t["flags"]) for i, r in enumerate(results) for t in r["targets"]}
    tp = [t for t in rep["per_target"] if t["match"] == "tp" and not t["flags"]]
    used = [t for t in tp if t["error_mm"] is not None and not BLOCKING_FLAGS & flags[(t["scene"], t["target_id"])]]
    err = np.array([t["error_mm"] for t in used])
    if not len(err):
        print(f"3D, {name}: no located unflagged larva")
        return
    n3 = np.linalg.norm(err, axis=1)
    m = np.abs(err).mean(axis=0)
    st = rep["strike"]
    print(f"3D, {name}: {len(err)} located of {len(tp)} detected unflagged larvae "
          f"(of {sum(1 for s in scenes for g in s['gt']['larvae'] if not g['flags'])}); mean |dX| / |dY| / |dZ| "
          f"{m[0]:.3f} / {m[1]:.3f} / {m[2]:.3f} mm, max 3D {n3.max():.2f} mm, hits (<= 1.4 mm) {int((n3 <= 1.4).sum())}, "
          f"{int((n3 > 1).sum())} above 1 mm: "
          + ", ".join(f"scene {t['scene']} larva {t['gt_id']} {e:.2f} mm" for t, e in zip(used, n3) if e > 1)
          + f"; every shot (fire=true, all larvae, flagged ones too): {st['fired'] + st['fired_fp']} fired, "
            f"{st['fired_hits']} hits, {st['fired'] - st['fired_hits']} misses, {st['fired_fp']} at no larva")


def _time_interleaved(pairs, reps=7) -> list[float]:
    """Median ms of ``seg.segment(img)`` per (seg, img), the segmenters taking turns (fair on a loaded machine)."""
    for seg, img in pairs:
        seg.segment(img)
    ts = [[] for _ in pairs]
    for _ in range(reps):
        for k, (seg, img) in enumerate(pairs):
            t = time.perf_counter()
            seg.segment(img)
            ts[k].append(1e3 * (time.perf_counter() - t))
    return [float(np.median(t)) for t in ts]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs=2, default=(1000, 1110),
                    help="first and last+1 seed (default: 110 scenes, 312 larvae on default)")
    ap.add_argument("--empty", type=int, default=60, help="empty default frames (seeds --empty-seed+)")
    ap.add_argument("--empty-seed", type=int, default=2000, help="first seed of the empty frames")
    ap.add_argument("--nir-acceptance", type=Path, default=None, metavar="MODEL.json",
                    help="also score `nir` with this `pestloc fit-nir` model (row nir-model)")
    ap.add_argument("--colour", type=int, default=30, help="colour scenes for hsv (seeds 3000+)")
    ap.add_argument("--roi", type=int, nargs=4, default=(768, 512, 1536, 1024))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--stereo", action="store_true", help="also run the pipeline with/without hole check")
    ap.add_argument("--compare-nir", type=Path, default=None, metavar="NIR_PY",
                    help="another version of nir.py (e.g. a copy of the old one): also scored and timed in this run")
    ap.add_argument("--maskrcnn", default=None, metavar="MODEL.onnx",
                    help="also score and time the maskrcnn segmenter ('shipped' for the packaged model)")
    ap.add_argument("--edge-refiner", default=None, metavar="REFINER.onnx",
                    help="with --maskrcnn: row maskrcnn without any edge refiner, row maskrcnn+edge with this one "
                         "('shipped' for the packaged one)")
    ap.add_argument("--ap", action="store_true", help="also compute COCO mask AP / AP50 / AP75 per row")
    args = ap.parse_args()
    import numba
    numba.set_num_threads(min(args.threads, numba.config.NUMBA_NUM_THREADS))
    cv2.setNumThreads(args.threads)
    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.hsv import HsvSegmenter
    from pestloc.segmentation.nir import NirSegmenter, OtsuSegmenter
    from pestloc.synthetic import PRESETS, default_calibration, make_scene

    cal = default_calibration(rng=0)
    from pestloc.segmentation.nir import NirConfig, threshold_nir
    hint = ScaleHint(cal.left.fx, (400.0, 600.0))
    segs = {"otsu": OtsuSegmenter(), "nir": NirSegmenter(scale=hint),     # the shipped learned acceptance
            "nir-thresholds": threshold_nir(scale=hint)}                 # the hand-set thresholds
    if args.nir_acceptance is not None:
        from pestloc.segmentation.acceptance import AcceptanceModel
        segs["nir-model"] = NirSegmenter(NirConfig().with_acceptance(AcceptanceModel.load(args.nir_acceptance)),
                                         scale=hint)
    if args.compare_nir is not None:
        import importlib.util
        import sys
        spec = importlib.util.spec_from_file_location("pestloc.segmentation._nir_compare", args.compare_nir)
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod
        spec.loader.exec_module(mod)
        segs["nir-cmp"] = mod.NirSegmenter(scale=ScaleHint(cal.left.fx, (400.0, 600.0)))
    if args.maskrcnn is not None:
        from pestloc.segmentation.maskrcnn import MaskRcnnConfig, MaskRcnnSegmenter
        model = None if args.maskrcnn == "shipped" else args.maskrcnn
        plain = MaskRcnnConfig() if args.edge_refiner is None else MaskRcnnConfig(edge_refiner=None)
        segs["maskrcnn"] = MaskRcnnSegmenter(model, config=plain, scale=hint, threads=args.threads)
        if args.edge_refiner is not None:
            segs["maskrcnn+edge"] = MaskRcnnSegmenter(model, config=MaskRcnnConfig(edge_refiner=args.edge_refiner),
                                                      scale=hint, threads=args.threads)
    if args.edge_refiner is not None:
        segs["nir+edge"] = NirSegmenter(NirConfig(edge_refiner=args.edge_refiner), scale=hint)
    roi = tuple(args.roi)
    seeds = range(*args.seeds)
    tag = lambda name: f"{'test' if seeds.start >= 1000 else 'tune'}_{name}"  # noqa: E731
    print(f"ROI {roi}, seeds {seeds.start}-{seeds.stop - 1}, cache {args.cache}")
    sets = {name: [_load_or_make(args.cache, tag(name), PRESETS[name], s, roi, right=args.stereo and name == "default")
                   for s in seeds] for name in ("default", "hard")}
    empty = [_load_or_make(args.cache, "empty", PRESETS["default"], s, roi, n_larvae=0)
             for s in range(args.empty_seed, args.empty_seed + args.empty)]
    colour = [_load_or_make(args.cache, "color", replace(PRESETS["default"], color=True), s, roi)
              for s in range(3000, 3000 + args.colour)]
    full = make_scene(PRESETS["default"], calib=cal, rng=5000, n_larvae=5, right=False).left
    full_bgr = cv2.cvtColor(full, cv2.COLOR_GRAY2BGR)

    hdr = (f"{'segmenter':<14} {'set':<8} {'n':>3} {'F1':>6} {'prec':>6} {'rec':>6} {'mIoU':>5} {'ovl':>6}  "
           f"{'FP by distractor kind (a FP may touch several)':<48}")
    print(hdr)
    rows = [(n, s, d) for n, s in segs.items() for d in ("default", "hard")] + [("hsv", HsvSegmenter(), "colour")]
    for name, seg, dname in rows:
        scenes = colour if dname == "colour" else sets[dname]
        res, ranked = [], []
        if hasattr(seg, "keep_ranked"):
            seg.keep_ranked = args.ap
        for s in scenes:
            res.append(_result(seg.segment(s["left"]), s["inst"].shape))
            if getattr(seg, "keep_ranked", False):
                ranked.append(_result(seg.last_ranked, s["inst"].shape)["targets"])
        if hasattr(seg, "keep_ranked"):
            seg.keep_ranked = False
        r = _evaluate(scenes, res, ap=args.ap, ranked=ranked or None)
        det = r["det"]
        kinds = ", ".join(f"{k} {v}" for k, v in r["fp_kinds"].items())
        fmt = lambda d: "AP {ap:.3f} AP50 {ap50:.3f} AP75 {ap75:.3f}".format(  # noqa: E731
            **{k: d.get(k) or 0.0 for k in ("ap", "ap50", "ap75")})
        aps = f" {fmt(r['seg'])}" if args.ap and r["seg"] else ""
        if r["seg_ranked"]:
            aps += f" | all scored detections (COCO): {fmt(r['seg_ranked'])}"
        print(f"{name:<14} {dname:<8} {len(scenes):>3} {det['f1'] or 0:>6.3f} {det['precision'] or 0:>6.3f} "
              f"{det['recall'] or 0:>6.3f} {r['miou']:>5.2f} {r['ovl'][0]:>3}/{r['ovl'][1]:<2}  "
              f"fp {det['fp']}: {kinds}{aps}")
    for name, seg in segs.items():
        fps = sum(len(seg.segment(s["left"])) for s in empty)
        print(f"{name:<14} empty    {len(empty):>3} FPs {fps} ({fps / max(len(empty), 1):.2f} per frame)")
    timed = [(name, seg, full_bgr if name == "hsv" else full)
             for name, seg in list(segs.items()) + [("hsv", HsvSegmenter())]]
    for (name, _, _), ms in zip(timed, _time_interleaved([(seg, img) for _, seg, img in timed])):
        print(f"{name:<14} full 3072x2048 frame: {ms:.1f} ms "
              f"(median of 7, interleaved, {args.threads} OpenCV threads)")
    if args.stereo:
        from pestloc.pipeline import Locator, LocatorConfig
        from pestloc.rectification import StereoRig
        from pestloc.results import to_result_dict
        from pestloc.synthetic import roi_calibration
        rig = StereoRig.from_calibration(roi_calibration(cal, roi))
        scenes = sets["default"]
        for hole in (False, True):
            loc = Locator(rig, segmenter=segs["nir"], config=replace(LocatorConfig(), hole_check=hole))
            res = [to_result_dict(loc.locate(s["left"], s["right"])) for s in scenes]
            r = _evaluate(scenes, res)
            det = r["det"]
            print(f"pipeline nir, hole check {'on ' if hole else 'off'}: F1 {det['f1'] or 0:.3f} "
                  f"prec {det['precision'] or 0:.3f} rec {det['recall'] or 0:.3f} fp {det['fp']} {r['fp_kinds']}")
            if hole == LocatorConfig().hole_check:            # the default pipeline, as users run it
                _print_3d("nir", scenes, res)
        if "nir+edge" in segs:
            _print_3d("nir+edge", scenes, [to_result_dict(Locator(rig, segmenter=segs["nir+edge"]).locate(
                s["left"], s["right"])) for s in scenes])
        loc = Locator(rig, segmenter=segs["nir"], config=replace(LocatorConfig(), continuation_check=True))
        _print_3d("nir, continuation check on", scenes,
                  [to_result_dict(loc.locate(s["left"], s["right"])) for s in scenes])
        for name in ("nir-thresholds", "nir-model"):
            for check in (False, True):
                if name not in segs:
                    continue
                loc = Locator(rig, segmenter=segs[name], config=replace(LocatorConfig(), continuation_check=check))
                _print_3d(name + (", continuation check on" if check else ""), scenes,
                          [to_result_dict(loc.locate(s["left"], s["right"])) for s in scenes])
        untrimmed = NirSegmenter(NirConfig(shadow_trim=None), scale=hint)
        loc = Locator(rig, segmenter=untrimmed)
        _print_3d("nir, no shadow trim", scenes, [to_result_dict(loc.locate(s["left"], s["right"])) for s in scenes])
        if "maskrcnn" in segs:
            extra = [("maskrcnn+edge", segs["maskrcnn+edge"])] if "maskrcnn+edge" in segs else []
            for name, seg in [("maskrcnn", segs["maskrcnn"])] + extra + [
                    ("maskrcnn, cut ends not grown", MaskRcnnSegmenter(
                        model, config=replace(segs["maskrcnn"].config, extend_cut_ends=False),
                        scale=hint, threads=args.threads))]:
                loc = Locator(rig, segmenter=seg)
                _print_3d(name, scenes, [to_result_dict(loc.locate(s["left"], s["right"])) for s in scenes])
            loc = Locator(rig, segmenter=segs["maskrcnn"], config=replace(LocatorConfig(), continuation_check=True))
            _print_3d("maskrcnn, continuation check on", scenes,
                      [to_result_dict(loc.locate(s["left"], s["right"])) for s in scenes])
            if "maskrcnn+edge" in segs:
                loc = Locator(rig, segmenter=segs["maskrcnn+edge"],
                              config=replace(LocatorConfig(), continuation_check=True))
                _print_3d("maskrcnn+edge, continuation check on", scenes,
                          [to_result_dict(loc.locate(s["left"], s["right"])) for s in scenes])


if __name__ == "__main__":
    main()
