"""Curled larvae the default pipeline fires at, with both ring-closing rules (docs/strike_point.md).

Run: ``.venv/bin/python benchmarks/figure_ring_closing.py [--seeds 10000 10110] [--segmenter nir]
[--cache /tmp/segcache28] [--out docs/img/ring_closing.png]``. The stereo scenes are those of
bench_segmentation.py (``--stereo``), read from / written to its cache. For every shot fired at a larva
the generator calls curled, one tile: the image, the mask (red), the true strike point (green), the point
with ``ring_closing="narrowest"`` (the default, magenta) and with ``"notch"`` (cyan), and both errors.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_segmentation import _load_or_make  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs=2, default=(10000, 10110))
    ap.add_argument("--segmenter", default="nir", choices=("nir", "maskrcnn"))
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache28"))
    ap.add_argument("--out", type=Path, default=Path("docs/img/ring_closing_nir.png"))
    ap.add_argument("--tile", type=int, default=120, help="tile side, px of the image")
    ap.add_argument("--p-curled", type=float, default=None,
                    help="scenes with this share of curled larvae instead of the default preset's (cache folder "
                         "test_curledNN)")
    args = ap.parse_args()
    from pestloc.evaluation import EvaluationConfig, SceneTruth, evaluate
    from pestloc.pipeline import Locator, LocatorConfig
    from pestloc.rectification import StereoRig
    from pestloc.results import to_result_dict
    from pestloc.segmentation import get as get_segmenter
    from pestloc.segmentation.base import ScaleHint
    from pestloc.strike import StrikeConfig
    from pestloc.synthetic import PRESETS, default_calibration, roi_calibration
    roi = (768, 512, 1536, 1024)
    cal = default_calibration(rng=0)
    rig = StereoRig.from_calibration(roi_calibration(cal, roi))
    seg = get_segmenter(args.segmenter, scale=ScaleHint(cal.left.fx, (400.0, 600.0)))
    preset, tag = PRESETS["default"], "test_default"
    if args.p_curled is not None:
        from dataclasses import replace
        preset, tag = replace(preset, p_curled=args.p_curled), f"test_curled{round(100 * args.p_curled):02d}"
    scenes = [_load_or_make(args.cache, tag, preset, s, roi, right=True) for s in range(*args.seeds)]
    truths = [SceneTruth(f"s{i}", s["gt"], s["inst"]) for i, s in enumerate(scenes)]
    runs = {}
    for rule in ("narrowest", "notch"):
        loc = Locator(rig, segmenter=seg, config=LocatorConfig(strike=StrikeConfig(ring_closing=rule)))
        res = [to_result_dict(loc.locate(s["left"], s["right"])) for s in scenes]
        runs[rule] = (res, evaluate(truths, res, config=EvaluationConfig(compute_ap=False)))
    tiles, r = [], args.tile // 2
    counts = {rule: [0, 0] for rule in runs}
    for i, s in enumerate(scenes):
        for lv in s["gt"]["larvae"]:
            if "curled" not in lv["flags"]:
                continue
            pts = {}
            for rule, (res, rep) in runs.items():
                t = next((t for t in rep["per_target"] if t["scene"] == f"s{i}" and t["gt_id"] == lv["id"]
                          and t["target_id"] is not None), None)
                tgt = None if t is None else next(x for x in res[i]["targets"] if x["id"] == t["target_id"])
                if tgt is not None and tgt["fire"] and t["error_mm"] is not None:
                    e = float(np.linalg.norm(t["error_mm"]))
                    pts[rule] = (tgt, e)
                    counts[rule][e > 1.4] += 1
            if len(pts) < 2:
                continue
            gx, gy = lv["left_px"]
            img = s["left"]
            x0, y0 = int(min(max(gx - r, 0), img.shape[1] - 2 * r)), int(min(max(gy - r, 0), img.shape[0] - 2 * r))
            crop = cv2.cvtColor(img[y0:y0 + 2 * r, x0:x0 + 2 * r], cv2.COLOR_GRAY2BGR)
            from pycocotools import mask as mu
            rle = dict(pts["narrowest"][0]["mask_rle"])
            rle["counts"] = rle["counts"].encode() if isinstance(rle["counts"], str) else rle["counts"]
            m = mu.decode(rle)[y0:y0 + 2 * r, x0:x0 + 2 * r].astype(np.uint8)
            crop = cv2.resize(crop, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
            cnts, _ = cv2.findContours(cv2.resize(m, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST),
                                       cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(crop, cnts, -1, (0, 0, 255), 1)
            for colour, (px, py) in (((0, 255, 0), (gx, gy)), ((255, 0, 255), pts["narrowest"][0]["left_px"]),
                                     ((255, 255, 0), pts["notch"][0]["left_px"])):
                cv2.circle(crop, (int(2 * (px - x0)), int(2 * (py - y0))), 4, colour, -1)
            cv2.putText(crop, f"seed {args.seeds[0] + i}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 255, 255), 1)
            cv2.putText(crop, f"{pts['narrowest'][1]:.1f} / {pts['notch'][1]:.1f} mm", (4, 2 * args.tile - 6),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 255, 255), 1)
            tiles.append(crop)
    for rule, (hit, miss) in counts.items():
        st = runs[rule][1]["strike"]
        print(f"{args.segmenter}, ring_closing={rule}: curled larvae fired at {hit + miss}, hits {hit}, misses {miss}; "
              f"every shot: {st['fired'] + st['fired_fp']} fired, {st['fired_hits']} hits, "
              f"{st['fired'] - st['fired_hits']} misses, {st['fired_fp']} at no larva")
    if tiles:
        per = 6
        blank = np.zeros_like(tiles[0])
        rows = [np.hstack(tiles[k:k + per] + [blank] * (per - len(tiles[k:k + per]))) for k in range(0, len(tiles), per)]
        args.out.parent.mkdir(parents=True, exist_ok=True)
        sheet = cv2.resize(np.vstack(rows), None, fx=0.75, fy=0.75, interpolation=cv2.INTER_AREA)  # 1.5x the image
        cv2.imwrite(str(args.out), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(f"{len(tiles)} tiles -> {args.out}")


if __name__ == "__main__":
    main()
