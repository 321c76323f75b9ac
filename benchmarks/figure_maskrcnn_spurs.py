"""docs/img/maskrcnn_spurs.png: cut-end growth that runs past a body's end, the shipped `maskrcnn` model.

Run: ``.venv/bin/python benchmarks/figure_maskrcnn_spurs.py [--model shipped|MODEL.onnx]
[--cache /tmp/segcache] [--out docs/img/maskrcnn_spurs.png] [SEED:LARVA ...]``.

Each row is one held-out generator scene (``default``, the 1536x1024 window
of `bench_segmentation.py`), cut around one larva and magnified 2x: left the
image with the true outline (green) and the true strike point (green dot);
middle the segmenter's mask with the cut-end growth off
(``MaskRcnnConfig(extend_cut_ends=False)``, red); right the default
segmenter's mask (red) and the strike point of that mask (red dot). The
default rows are 3 of the 4 held-out targets more than 1 mm off in 3D in
`benchmarks/RESULTS.md`: the growth past a flat-cut end ran into a leaf
edge's shadow and left a square spur (seeds 1014, 1007), or the network's
own mask reaches into a neighbouring larva (1033); a spur moves the
arc-length midpoint (docs/maskrcnn.md).
"""

from __future__ import annotations

import cv2
import numpy as np

from diagnose_maskrcnn import _full
from figure_maskrcnn_misses import _outline, figure_args, labelled_row, scene_around, write_figure

DEFAULT_ROWS = ("1014:1", "1007:3", "1033:2")
HALF = 100         # half side of the cut, image pixels
ZOOM = 2


def main() -> None:
    args = figure_args(__doc__, DEFAULT_ROWS, "docs/img/maskrcnn_spurs.png")

    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.maskrcnn import MaskRcnnConfig, MaskRcnnSegmenter
    from pestloc.strike import strike_point
    from pestloc.synthetic import default_calibration

    cal = default_calibration(rng=0)
    model = None if args.model == "shipped" else args.model
    scale = ScaleHint(cal.left.fx, (400.0, 600.0))
    segs = [MaskRcnnSegmenter(model, scale=scale, config=MaskRcnnConfig(extend_cut_ends=False)),
            MaskRcnnSegmenter(model, scale=scale)]
    big = lambda a: cv2.resize(a, None, fx=ZOOM, fy=ZOOM, interpolation=cv2.INTER_NEAREST)  # noqa: E731
    dot = lambda img, xy, colour: cv2.circle(img, (int(round(xy[0] * ZOOM)), int(round(xy[1] * ZOOM))),  # noqa: E731
                                             4, colour, -1, cv2.LINE_AA)
    rows = []
    for item in args.rows:
        sc, seed, larva, (x0, y0), cut = scene_around(args.cache, item, HALF)
        inst = sc["inst"]
        truth = inst == larva
        gt = next(lv for lv in sc["gt"]["larvae"] if lv["id"] == larva)
        grey = cv2.cvtColor(sc["left"][cut], cv2.COLOR_GRAY2BGR)
        panels = [big(grey) for _ in range(3)]
        _outline(panels[0], big(truth[cut].astype(np.uint8)), (0, 200, 0))
        dot(panels[0], (gt["left_px"][0] - x0, gt["left_px"][1] - y0), (0, 200, 0))
        for panel, seg in zip(panels[1:], segs):
            found = [d for d in seg.segment(sc["left"]) if (_full(d, inst.shape) & truth).any()]
            if not found:
                continue
            d = max(found, key=lambda d: int((_full(d, inst.shape) & truth).sum()))
            _outline(panel, big(_full(d, inst.shape)[cut].astype(np.uint8)), (0, 0, 255))
            if seg is segs[1]:
                p = strike_point(d.mask).point_xy + d.offset_xy
                dot(panel, (p[0] - x0, p[1] - y0), (0, 0, 255))
        rows.append(labelled_row(panels, seed, larva))
    write_figure(args.out, rows)


if __name__ == "__main__":
    main()
