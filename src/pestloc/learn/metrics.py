"""Instance-mask metrics of detections against a COCO dataset: COCO mask AP, and P/R/F1 at IoU 0.5."""

from __future__ import annotations

import contextlib
import io
import warnings

import numpy as np
from pycocotools import mask as mask_utils

from ..evaluation import greedy_match
from ..types import Instance
from .data import CocoDataset


def instance_rle(inst: Instance, shape_hw: tuple[int, int]) -> dict:
    """COCO RLE of an instance's mask placed in a full image of `shape_hw`."""
    H, W = shape_hw
    full = np.zeros((H, W), np.uint8, order="F")
    x0, y0 = inst.offset_xy
    h, w = inst.mask.shape
    full[y0:y0 + h, x0:x0 + w] = inst.mask[: max(min(h, H - y0), 0), : max(min(w, W - x0), 0)]
    return mask_utils.encode(full)


def coco_mask_metrics(dataset: CocoDataset, detections: list[list[Instance]], *,
                      iou_threshold: float = 0.5, ap: bool = True) -> dict:
    """COCO mask AP (0.50:0.95), AP50, AP75 with pycocotools, and detection P/R/F1 at `iou_threshold`.

    Parameters
    ----------
    dataset : CocoDataset
        Ground truth; ``detections[i]`` belongs to ``dataset.samples[i]``.
    detections : list of list of Instance

    Returns
    -------
    dict
        ``AP``, ``AP50``, ``AP75`` (None without ground truth), ``precision``,
        ``recall``, ``F1``, ``tp``, ``fp``, ``fn``, ``mean_iou`` of the matches.
    """
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if len(detections) != len(dataset):
        raise ValueError(f"{len(detections)} detection lists for {len(dataset)} images")
    images, gts, dts = [], [], []
    tp = fp = fn = 0
    ious = []
    for k, (s, insts) in enumerate(zip(dataset.samples, detections), start=1):
        images.append({"id": k, "width": s.width, "height": s.height, "file_name": s.file_name})
        g = [mask_utils.encode(np.asfortranarray(m.astype(np.uint8))) for m in s.masks()]
        for r in g:
            gts.append({"id": len(gts) + 1, "image_id": k, "category_id": 1, "iscrowd": 0, "segmentation": r,
                        "area": float(mask_utils.area(r)), "bbox": [float(v) for v in mask_utils.toBbox(r)]})
        d = [instance_rle(i, (s.height, s.width)) for i in insts]
        for r, inst in zip(d, insts):
            dts.append({"image_id": k, "category_id": 1, "segmentation": r, "score": float(inst.score)})
        if g and d:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)
                iou = np.asarray(mask_utils.iou(d, g, [0] * len(g)), float).reshape(len(d), len(g))
            pairs = greedy_match(iou, iou_threshold)
            ious.extend(iou[i, j] for i, j in pairs)
            tp += len(pairs)
            fp += len(d) - len(pairs)
            fn += len(g) - len(pairs)
        else:
            fp += len(d)
            fn += len(g)
    out = {"tp": tp, "fp": fp, "fn": fn,
           "precision": tp / (tp + fp) if tp + fp else None, "recall": tp / (tp + fn) if tp + fn else None,
           "mean_iou": float(np.mean(ious)) if ious else None}
    p, r = out["precision"], out["recall"]
    out["F1"] = 2 * p * r / (p + r) if p and r else 0.0
    if not gts or not ap:
        return {**out, "AP": None, "AP50": None, "AP75": None}
    if not dts:
        return {**out, "AP": 0.0, "AP50": 0.0, "AP75": 0.0}
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        gt = COCO()
        gt.dataset = {"images": images, "annotations": gts, "categories": [{"id": 1, "name": "larva"}]}
        gt.createIndex()
        ev = COCOeval(gt, gt.loadRes(dts), iouType="segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return {**out, "AP": float(ev.stats[0]), "AP50": float(ev.stats[1]), "AP75": float(ev.stats[2])}
