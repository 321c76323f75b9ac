"""The learned segmenter: speed of each configuration (torch vs ONNX Runtime), refinement gain, agreement.

Run: ``.venv/bin/python benchmarks/bench_maskrcnn.py [--model M.onnx] [--checkpoint best.pt]
[--scenes 30] [--cache /tmp/segcache] [--threads 2]``

Prints, all measured in this run on generator scenes (synthetic):

1. time per 3072x2048 frame (median of 5, after one warm-up) of the shipped
   crop-based model with ONNX Runtime and with torch, its stages, and for
   comparison whole-image configurations with random weights (time only):
   the reference's ResNet50-FPN at 1024 px long side and the lite network on
   the whole frame at full and at half resolution; ratios against the
   ONNX crop-based path;
2. mask quality with and without the refinement against the image, and with
   the crops merged (``merge_crops``, which is also timed in 1.) (COCO
   mask AP, AP75, mean IoU of matched larvae) on ``--scenes`` default scenes
   (seeds 1000+, the held-out set of bench_segmentation.py);
3. torch vs ONNX Runtime: per-detection mask IoU over the same scenes.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _median_ms(fn, reps=5) -> float:
    fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t))
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="ONNX model (default: the shipped one)")
    ap.add_argument("--checkpoint", type=Path, default=None, help="its torch checkpoint (torch rows, agreement)")
    ap.add_argument("--scenes", type=int, default=30)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache"))
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    from bench_segmentation import _evaluate, _load_or_make, _result

    from pestloc.learn import crops as crops_mod
    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.maskrcnn import MaskRcnnSegmenter
    from pestloc.synthetic import PRESETS, default_calibration

    cal = default_calibration(rng=0)
    scale = ScaleHint(cal.left.fx, (400.0, 600.0))
    full = _load_or_make(args.cache, "full", PRESETS["default"], 5000, None, n_larvae=5)["left"]
    onnx_seg = MaskRcnnSegmenter(args.model, scale=scale, threads=args.threads)
    print(f"model: {args.model or 'shipped'}; {onnx_seg.model_info.get('summary', '')}")
    merged_seg = MaskRcnnSegmenter(args.model, scale=scale, threads=args.threads,
                                   config=replace(onnx_seg.config, merge_crops=True))
    rows = [("crops, ONNX Runtime", lambda: onnx_seg.segment(full)),
            ("crops joined where they overlap (merge_crops=True), ONNX Runtime", lambda: merged_seg.segment(full))]
    torch_seg = None
    if args.checkpoint is not None:
        import torch
        torch.set_num_threads(args.threads)
        from pestloc.learn.model import ModelConfig, TorchRunner, build_model, load_checkpoint
        model, mcfg, _ = load_checkpoint(args.checkpoint)
        model.eval()
        torch_seg = MaskRcnnSegmenter(runner=TorchRunner(model, mcfg), in_channels=mcfg.in_channels,
                                      config=onnx_seg.config)   # the ONNX file's thresholds
        rows.append(("crops, torch", lambda: torch_seg.segment(full)))
        ref = build_model(ModelConfig.reference()).eval()
        lite = build_model(ModelConfig()).eval()
        x1024 = torch.rand(1, 3, 683, 1024)
        xfull = torch.rand(1, 1, 2048, 3072)
        xhalf = torch.rand(1, 1, 1024, 1536)

        def _run(m, x):
            with torch.no_grad():
                m.backbone(x)
        rows.append(("R50-FPN whole image 1024 px, backbone+FPN only (random weights)", lambda: _run(ref, x1024)))
        rows.append(("lite whole frame 3072x2048, backbone+FPN only (random weights)", lambda: _run(lite, xfull)))
        rows.append(("lite whole frame at half size, backbone+FPN only (random weights)", lambda: _run(lite, xhalf)))
    base = None
    print(f"\n{'configuration (one 3072x2048 frame)':<70} {'ms':>8} {'x crops-ONNX':>13}")
    for name, fn in rows:
        ms = _median_ms(fn, reps=5 if "whole" not in name else 2)
        base = base or ms
        print(f"{name:<70} {ms:>8.1f} {ms / base:>13.2f}")
    st = onnx_seg.last_stats
    t_prop = _median_ms(lambda: crops_mod.propose(full, onnx_seg.config.proposals))
    print(f"proposals {st['proposals']}, crops {st['crops']} ({st['crop_px'] / full.size:.1%} of the frame), "
          f"detections {st['detections']}; proposal stage {t_prop:.1f} ms")

    scenes = [_load_or_make(args.cache, "test_default", PRESETS["default"], s, (768, 512, 1536, 1024))
              for s in range(1000, 1000 + args.scenes)]
    print(f"\nmask refinement and crop merging, {len(scenes)} default scenes (seeds 1000-{999 + len(scenes)}), "
          "ROI 1536x1024")
    print("AP over the targets (the operating point's detections) | over every scored detection (COCO's protocol)")
    print(f"{'masks':<22} {'F1':>6} {'AP':>6} {'AP50':>6} {'AP75':>6} | {'AP':>6} {'AP50':>6} {'AP75':>6} {'mIoU':>6}")
    for name, change in (("network (56x56)", {}), ("refined on the image", {"refine": True}),
                         ("crops merged", {"merge_crops": True})):
        seg = MaskRcnnSegmenter(args.model, scale=scale, threads=args.threads,
                                config=replace(onnx_seg.config, **change), keep_ranked=True)
        res, ranked = [], []
        for s in scenes:
            res.append(_result(seg.segment(s["left"]), s["inst"].shape))
            ranked.append(_result(seg.last_ranked, s["inst"].shape)["targets"])
        r = _evaluate(scenes, res, ap=True, ranked=ranked)
        a = {k: r["seg"].get(k) or 0.0 for k in ("ap", "ap50", "ap75")}
        b = {k: r["seg_ranked"].get(k) or 0.0 for k in ("ap", "ap50", "ap75")}
        print(f"{name:<22} {r['det']['f1'] or 0:>6.3f} {a['ap']:>6.3f} {a['ap50']:>6.3f} {a['ap75']:>6.3f} | "
              f"{b['ap']:>6.3f} {b['ap50']:>6.3f} {b['ap75']:>6.3f} {r['miou']:>6.3f}")
    if torch_seg is not None:
        from pestloc.learn.export import mask_iou_pairs
        ious, nt, no = [], 0, 0
        for s in scenes:
            dt, do = torch_seg.segment(s["left"]), onnx_seg.segment(s["left"])
            nt, no = nt + len(dt), no + len(do)
            ious += mask_iou_pairs(dt, do) + mask_iou_pairs(do, dt)
        print(f"\ntorch vs ONNX Runtime: {nt} / {no} detections, per-detection mask IoU min {min(ious):.4f}, "
              f"mean {np.mean(ious):.4f}")


if __name__ == "__main__":
    main()
