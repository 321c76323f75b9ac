"""`Detections` -> the RESULT.json schema of INTERFACES.md (masks decode with `evaluation.decode_rle`)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from pycocotools import mask as mask_utils

from .types import Instance

RESULT_FORMAT = "pestloc.result/1"
TIMING_KEYS = ("decode", "rectify", "segment", "strike", "match", "triangulate", "total")


def instance_to_rle(inst: Instance, image_shape_hw: tuple[int, int]) -> dict:
    """COCO RLE (compressed) of an instance in the full image, without building the full mask."""
    H, W = image_shape_hw
    x0, y0 = inst.offset_xy
    cols, rows = np.nonzero(inst.mask.T)  # column-major order, like COCO
    xs, ys = cols + x0, rows + y0
    keep = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    lin = (xs[keep].astype(np.int64) * H + ys[keep])
    counts = _runs(lin, H * W)
    rle = mask_utils.frPyObjects({"size": [H, W], "counts": counts}, H, W)
    return {"size": [int(H), int(W)], "counts": rle["counts"].decode("ascii")}


def _runs(lin: NDArray[np.int64], total: int) -> list[int]:
    """Alternating zero/one run lengths (starting with zeros) of sorted foreground indices."""
    if lin.size == 0:
        return [int(total)]
    breaks = np.flatnonzero(np.diff(lin) != 1)
    starts = np.concatenate([[lin[0]], lin[breaks + 1]])
    ends = np.concatenate([lin[breaks], [lin[-1]]]) + 1
    out = np.empty(2 * len(starts) + 1, dtype=np.int64)
    out[0] = starts[0]
    out[1::2] = ends - starts
    out[2:-1:2] = starts[1:] - ends[:-1]
    out[-1] = total - ends[-1]
    return [int(v) for v in out]


def _num(v, nd=3):
    if v is None:
        return None
    v = float(v)
    return round(v, nd) if np.isfinite(v) else None


def _vec(v, nd=3):
    if v is None:
        return None
    return [_num(x, nd) for x in np.asarray(v, float).ravel()]


def to_result_dict(det, *, left_image: str | None = None, right_image: str | None = None,
                   include_masks: bool = True, decode_ms: float = 0.0) -> dict:
    """The RESULT.json dict of a `pipeline.Detections`."""
    W, H = det.image_size_wh
    targets = []
    for t in det.targets:
        targets.append({
            "id": int(t.id),
            "left_px": _vec(t.left_px),
            "right_px": _vec(t.right_px),
            "disparity_px": _num(t.disparity_px),
            "xyz_mm": _vec(t.xyz_mm),
            "sigma_mm": _vec(t.sigma_mm, 4),
            "xyz_robot_mm": _vec(t.xyz_robot_mm),
            "bbox_px": list(t.instance.bbox_xywh),
            "mask_rle": instance_to_rle(t.instance, (H, W)) if include_masks else None,
            "body_width_px": _num(t.body_width_px),
            "body_width_mm": _num(t.body_width_mm),
            "body_length_mm": _num(t.body_length_mm, 2),
            "score": _num(t.score),
            "match_score": _num(t.match_score),
            "fire": bool(t.fire),
            "flags": list(dict.fromkeys(t.flags)),
        })
    timings = {k: round(float(det.timings_ms.get(k, 0.0)), 2) for k in TIMING_KEYS}
    timings["decode"] = round(float(decode_ms), 2)
    return {
        "format": RESULT_FORMAT,
        "image_size": [int(W), int(H)],
        "frame": "left_camera",
        "left_image": left_image,
        "right_image": right_image,
        "targets": targets,
        "warnings": list(det.warnings),
        "timings_ms": timings,
    }
