"""docs/img/shadow_trim.png: `nir` masks before and after the cast-shadow trim, against the true masks.

Run: ``.venv/bin/python benchmarks/figure_shadow_trim.py [--cache /tmp/segcache] [--out docs/img/shadow_trim.png]
[SEED/LARVA ...]``.

Each panel is one larva of a held-out generator scene (``default``,
1536x1024 window of the 3072x2048 sensor, as `bench_segmentation.py`),
magnified 3x: the true mask in green, the `nir` mask without the trim in
blue, with it in red (where red and blue agree only red shows).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from bench_segmentation import _load_or_make

ROI = (768, 512, 1536, 1024)
DEFAULT_CASES = ("1004/3", "1040/5", "1082/4", "1016/2")


def _union_for(seg, scene, gid):
    """Union of the segmenter's instances whose majority ground-truth label is `gid`."""
    full = np.zeros(scene["inst"].shape, bool)
    for inst in seg.segment(scene["left"]):
        x0, y0 = inst.offset_xy
        h, w = inst.mask.shape
        lab = scene["inst"][y0:y0 + h, x0:x0 + w][inst.mask]
        ids, cnt = np.unique(lab[lab > 0], return_counts=True)
        if len(ids) and int(ids[np.argmax(cnt)]) == gid:
            full[y0:y0 + h, x0:x0 + w] |= inst.mask
    return full


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("cases", nargs="*", default=DEFAULT_CASES, help="SEED/LARVA_ID of the test_default set")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache"))
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent.parent / "docs/img/shadow_trim.png")
    args = ap.parse_args()
    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.nir import NirConfig, NirSegmenter
    from pestloc.synthetic import PRESETS, default_calibration
    scale = ScaleHint(default_calibration(rng=0).left.fx, (400.0, 600.0))
    before, after = NirSegmenter(NirConfig(shadow_trim=None), scale=scale), NirSegmenter(scale=scale)
    tiles = []
    for case in args.cases:
        seed, gid = (int(v) for v in case.split("/"))
        s = _load_or_make(args.cache, "test_default", PRESETS["default"], seed, ROI, right=True)
        truth = s["inst"] == gid
        m0, m1 = _union_for(before, s, gid), _union_for(after, s, gid)
        ys, xs = np.nonzero(truth | m0)
        pad = 12
        y0, x0 = max(ys.min() - pad, 0), max(xs.min() - pad, 0)
        y1, x1 = min(ys.max() + pad, truth.shape[0]), min(xs.max() + pad, truth.shape[1])
        big = cv2.resize(cv2.cvtColor(s["left"][y0:y1, x0:x1], cv2.COLOR_GRAY2BGR), None, fx=3, fy=3,
                         interpolation=cv2.INTER_NEAREST)
        for m, colour in ((m0, (255, 80, 0)), (truth, (0, 220, 0)), (m1, (0, 0, 255))):
            cs, _ = cv2.findContours(m[y0:y1, x0:x1].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
            cv2.drawContours(big, [c * 3 + 1 for c in cs], -1, colour, 2)
        tile = cv2.resize(big, (360, int(round(360 * big.shape[0] / big.shape[1]))), interpolation=cv2.INTER_AREA)
        cv2.putText(tile, f"seed {seed}, larva {gid}", (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 0), 1)
        tiles.append(tile)
    h = max(t.shape[0] for t in tiles)
    row = np.hstack([cv2.copyMakeBorder(t, 0, h - t.shape[0], 0, 4, cv2.BORDER_CONSTANT, value=(255, 255, 255))
                     for t in tiles])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(args.out), row)
    print(f"wrote {args.out} ({row.shape[1]}x{row.shape[0]})")


if __name__ == "__main__":
    main()
