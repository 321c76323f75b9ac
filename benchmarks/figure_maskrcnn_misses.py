"""docs/img/maskrcnn_misses.png: larvae the shipped `maskrcnn` model misses, drawn over the image.

Run: ``.venv/bin/python benchmarks/figure_maskrcnn_misses.py [--model shipped|MODEL.onnx]
[--cache /tmp/segcache] [--out docs/img/maskrcnn_misses.png] [SEED:LARVA ...]``.

Each row is one held-out generator scene (``default``, the 1536x1024 window
of `bench_segmentation.py`), cut around one missed larva and magnified 2x:
left the image; middle the true outlines (the missed larva in yellow, the
others in green); right the segmenter's output (red, with its score) and the
detections below its operating threshold (magenta). The default rows
(`benchmarks/diagnose_maskrcnn.py` lists every miss): two crossing larvae
under one mask; a thin larva crossing a thick one, with no detection; two
larvae end to end under one mask.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from bench_segmentation import _load_or_make
from diagnose_maskrcnn import _full

ROI = (768, 512, 1536, 1024)
DEFAULT_ROWS = ("1065:2", "1018:4", "1074:1")
HALF = 80          # half side of the cut, image pixels
ZOOM = 2


def _outline(img, mask, colour) -> None:
    cs, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(img, cs, -1, colour, 1)


def labelled_row(panels, seed: int, larva: int) -> np.ndarray:
    """Panels side by side with white gaps, labelled with the scene and the larva."""
    row = np.hstack([np.pad(p, ((2, 2), (2, 2), (0, 0)), constant_values=255) for p in panels])
    cv2.putText(row, f"seed {seed}, larva {larva}", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 0), 1,
                cv2.LINE_AA)
    return row


def write_figure(out: Path, rows) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.vstack(rows), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {out}")


def figure_args(doc: str, rows, out: str) -> argparse.Namespace:
    """The command line of a figure script: SEED:LARVA rows, --model, --cache, --out."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("rows", nargs="*", default=list(rows), metavar="SEED:LARVA")
    ap.add_argument("--model", default="shipped")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/segcache"))
    ap.add_argument("--out", type=Path, default=Path(out))
    return ap.parse_args()


def scene_around(cache: Path, item: str, half: int):
    """Scene `SEED:LARVA` (cached), the larva's id, and the top-left corner and slices of a
    (2 half)-pixel square cut around the larva, inside the image."""
    from pestloc.synthetic import PRESETS

    seed, larva = (int(v) for v in item.split(":"))
    sc = _load_or_make(cache, "test_default" if seed >= 1000 else "tune_default", PRESETS["default"], seed, ROI)
    inst = sc["inst"]
    if not (inst == larva).any():
        raise SystemExit(f"seed {seed} has no visible larva {larva}")
    ys, xs = np.nonzero(inst == larva)
    cy, cx = int(ys.mean()), int(xs.mean())
    H, W = inst.shape
    y0, x0 = min(max(cy - half, 0), H - 2 * half), min(max(cx - half, 0), W - 2 * half)
    return sc, seed, larva, (x0, y0), (slice(y0, y0 + 2 * half), slice(x0, x0 + 2 * half))


def main() -> None:
    args = figure_args(__doc__, DEFAULT_ROWS, "docs/img/maskrcnn_misses.png")

    from pestloc.segmentation.base import ScaleHint
    from pestloc.segmentation.maskrcnn import MaskRcnnSegmenter
    from pestloc.synthetic import default_calibration

    cal = default_calibration(rng=0)
    seg = MaskRcnnSegmenter(None if args.model == "shipped" else args.model,
                            scale=ScaleHint(cal.left.fx, (400.0, 600.0)))
    seg.keep_ranked = True
    rows = []
    for item in args.rows:
        sc, seed, larva, _, cut = scene_around(args.cache, item, HALF)
        out = seg.segment(sc["left"])
        low = seg.last_ranked[len(out):]
        inst = sc["inst"]
        big = lambda a: cv2.resize(a, None, fx=ZOOM, fy=ZOOM, interpolation=cv2.INTER_NEAREST)  # noqa: E731
        grey = cv2.cvtColor(sc["left"][cut], cv2.COLOR_GRAY2BGR)
        panels = [big(grey), big(grey), big(grey)]
        for k in np.unique(inst[cut]):
            if k:
                _outline(panels[1], big((inst[cut] == k).astype(np.uint8)), (0, 255, 255) if k == larva
                         else (0, 200, 0))
        for dets, colour in ((low, (255, 0, 255)), (out, (0, 0, 255))):
            for d in dets:
                m = _full(d, inst.shape)[cut]
                if not m.any():
                    continue
                _outline(panels[2], big(m.astype(np.uint8)), colour)
                yy, xx = np.nonzero(m)
                cv2.putText(panels[2], f"{d.score:.2f}", (int(xx.min()) * ZOOM, max(int(yy.min()) * ZOOM - 4, 12)),
                            cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
        rows.append(labelled_row(panels, seed, larva))
    write_figure(args.out, rows)


if __name__ == "__main__":
    main()
