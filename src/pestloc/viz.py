"""Annotated images of a located pair: masks, skeletons, strike points, 3D coordinates."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

_GREEN, _RED, _YELLOW, _CYAN = (60, 220, 60), (40, 40, 235), (0, 215, 255), (230, 200, 0)


def _bgr(image: NDArray) -> NDArray:
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()


def annotate_left(image: NDArray, det, *, truth_px: dict[int, NDArray] | None = None) -> NDArray:
    """The left image with each target's mask outline, skeleton path, strike point and xyz."""
    out = _bgr(image)
    scale = max(1, int(round(max(out.shape[:2]) / 1500)))
    for t in det.targets:
        colour = _GREEN if t.fire else _RED
        x0, y0 = t.instance.offset_xy
        cnts, _ = cv2.findContours(t.instance.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(out, [c + [x0, y0] for c in cnts], -1, colour, scale)
        if t.path_xy is not None and len(t.path_xy) > 1:
            cv2.polylines(out, [np.round(t.path_xy).astype(np.int32).reshape(-1, 1, 2)], False, _CYAN, 1)
        if t.left_px is not None:
            p = tuple(int(round(v)) for v in t.left_px)
            cv2.drawMarker(out, p, _YELLOW, cv2.MARKER_CROSS, 8 * scale, scale)
            label = f"#{t.id}"
            if t.xyz_mm is not None:
                label += " ({:.1f}, {:.1f}, {:.1f}) mm".format(*t.xyz_mm)
            if t.flags:
                label += " " + ",".join(t.flags)
            bx, by, bw, bh = t.instance.bbox_xywh
            cv2.putText(out, label, (bx, max(by - 4 * scale, 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.45 * scale,
                        colour, scale, cv2.LINE_AA)
    return out


def annotate_right(image: NDArray, det) -> NDArray:
    """The right image with each matched strike point."""
    out = _bgr(image)
    scale = max(1, int(round(max(out.shape[:2]) / 1500)))
    for t in det.targets:
        if t.right_px is None:
            continue
        p = tuple(int(round(v)) for v in t.right_px)
        colour = _GREEN if t.fire else _RED
        cv2.drawMarker(out, p, _YELLOW, cv2.MARKER_CROSS, 8 * scale, scale)
        cv2.putText(out, f"#{t.id} d={t.disparity_px:.2f}px", (p[0] + 6, p[1] - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45 * scale, colour, scale, cv2.LINE_AA)
    return out


def side_by_side(a: NDArray, b: NDArray, *, max_width: int = 2400) -> NDArray:
    out = np.hstack([a, b])
    if out.shape[1] > max_width:
        s = max_width / out.shape[1]
        out = cv2.resize(out, None, fx=s, fy=s, interpolation=cv2.INTER_AREA)
    return out
