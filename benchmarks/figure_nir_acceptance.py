"""docs/img/nir_acceptance.png: held-out larvae that `nir`'s learned acceptance keeps and its thresholds reject.

Run: ``.venv/bin/python benchmarks/figure_nir_acceptance.py [--cache /tmp/segcache]
[--out docs/img/nir_acceptance.png] [--rows 4] [SEED:LARVA ...]``.

Each row is one held-out generator scene (``default``, the 1536x1024 window
of `bench_segmentation.py`), cut around one larva and magnified 2x: left the
image; right the `nir` candidate (yellow: the true larva's outline in green
under it), labelled with the learned larva probability and the hand-set
appearance thresholds it fails. Without ``SEED:LARVA`` arguments the rows are
the first ``--rows`` unflagged larvae of seeds 1000+ that only the learned
rule finds.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from figure_maskrcnn_misses import HALF, ROI, ZOOM, _outline, labelled_row, scene_around, write_figure


def _found(seg, sc) -> dict[int, tuple]:
    """{true larva id: (instance, features)} of the candidates with mask IoU >= 0.5 (cast-shadow trimmed)."""
    inst = sc["inst"]
    out = {}
    for cand, ft in seg.candidates(sc["left"]):
        x0, y0 = cand.offset_xy
        h, w = cand.mask.shape
        ids, inter = np.unique(inst[y0:y0 + h, x0:x0 + w][cand.mask], return_counts=True)
        for k, n in zip(ids, inter):
            if k and n / ((inst == k).sum() + cand.mask.sum() - n) >= 0.5:
                out[int(k)] = (cand, ft)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("items", nargs="*", metavar="SEED:LARVA")
    ap.add_argument("--rows", type=int, default=4)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache"))
    ap.add_argument("--out", type=Path, default=Path("docs/img/nir_acceptance.png"))
    args = ap.parse_args()

    from bench_segmentation import _load_or_make
    from pestloc.segmentation.acceptance import shipped_acceptance
    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.nir import NirConfig, NirSegmenter
    from pestloc.synthetic import PRESETS, default_calibration

    cal = default_calibration(rng=0)
    seg = NirSegmenter(NirConfig(acceptance=shipped_acceptance()), scale=ScaleHint(cal.left.fx, (400.0, 600.0)))
    items = list(args.items)
    seed = 1000
    while not args.items and len(items) < args.rows and seed < 1110:
        sc = _load_or_make(args.cache, "test_default", PRESETS["default"], seed, ROI)
        unflagged = {g["id"] for g in sc["gt"]["larvae"] if not g["flags"]}
        for k, (_, ft) in sorted(_found(seg, sc).items()):
            if k in unflagged and ft["ok"] and not seg.cascade_accepts(ft) and len(items) < args.rows:
                items.append(f"{seed}:{k}")
        seed += 1
    rows = []
    for item in items:
        sc, s, larva, _, cut = scene_around(args.cache, item, HALF)
        cand = _found(seg, sc).get(larva)
        big = lambda a: cv2.resize(a, None, fx=ZOOM, fy=ZOOM, interpolation=cv2.INTER_NEAREST)  # noqa: E731
        grey = cv2.cvtColor(sc["left"][cut], cv2.COLOR_GRAY2BGR)
        panels = [big(grey), big(grey)]
        _outline(panels[1], big((sc["inst"][cut] == larva).astype(np.uint8)), (0, 200, 0))
        if cand is not None:
            inst, ft = cand
            m = np.zeros(sc["inst"].shape, np.uint8)
            x0, y0 = inst.offset_xy
            m[y0:y0 + inst.mask.shape[0], x0:x0 + inst.mask.shape[1]] = inst.mask
            _outline(panels[1], big(m[cut]), (0, 255, 255))
            fails = [k for k, v in seg._appearance_checks(ft).items() if not v]
            text = [f"p = {ft['acceptance']:.2f}", "thresholds: " + (", ".join(fails) or "pass")]
        else:
            text = ["no candidate"]
        for i, t in enumerate(text):
            cv2.putText(panels[1], t, (6, panels[1].shape[0] - 10 - 18 * (len(text) - 1 - i)),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 255, 255), 1, cv2.LINE_AA)
        rows.append(labelled_row(panels, s, larva))
    if not rows:
        raise SystemExit("no larva found that only the learned rule keeps")
    write_figure(args.out, rows)


if __name__ == "__main__":
    main()
