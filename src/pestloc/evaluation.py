"""Evaluation: score located results (RESULT.json dicts) against ground truth.

Pure functions, no file I/O: the ``pestloc evaluate`` command reads the
scene folders and result files and hands them over as `SceneTruth` objects
and dicts. The report follows the ``pestloc.evaluation/1`` schema of
``INTERFACES.md``.

Detections are matched to ground-truth larvae by mask IoU (``>= 0.5`` by
default), one to one, best IoU first. Errors are "located minus truth" in
the left camera frame (mm), over matched targets that have an ``xyz_mm``.
Undefined metrics (nothing to average over) are ``None``, never NaN.
"""

from __future__ import annotations

import contextlib
import io
import math
import numbers
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pycocotools import mask as mask_utils
from scipy.ndimage import find_objects

REPORT_FORMAT = "pestloc.evaluation/1"
RESULT_FORMAT_PREFIX = "pestloc.result/"
RADIUS_BANDS_MM = ((0.75, 1.25), (1.25, 1.75), (1.75, 2.25))

__all__ = ["EvaluationConfig", "REPORT_FORMAT", "SceneTruth", "decode_rle", "evaluate", "greedy_match",
           "mask_iou_matrix", "target_rle", "validate_gt", "validate_result"]


@dataclass(frozen=True)
class EvaluationConfig:
    """How results are scored.

    Attributes
    ----------
    iou_threshold : float
        Minimum mask IoU, in (0, 1], for a detection to match a larva.
    spot_diameter_mm : float
        Laser spot diameter; a strike hits when the 3D error is within half of it.
    depth_band_mm : float
        Width of the ``by_depth_mm`` bands (by ground-truth strike Z).
    compute_ap : bool
        Compute COCO mask AP (``segmentation``) when every target carries a mask.
    """

    iou_threshold: float = 0.5
    spot_diameter_mm: float = 2.8
    depth_band_mm: float = 50.0
    compute_ap: bool = True

    def __post_init__(self) -> None:
        if not 0.0 < self.iou_threshold <= 1.0:
            raise ValueError(f"`iou_threshold` must be in (0, 1], got {self.iou_threshold}")
        if not self.spot_diameter_mm > 0:
            raise ValueError(f"`spot_diameter_mm` must be > 0, got {self.spot_diameter_mm}")
        if not self.depth_band_mm > 0:
            raise ValueError(f"`depth_band_mm` must be > 0, got {self.depth_band_mm}")


@dataclass(frozen=True, eq=False)
class SceneTruth:
    """Ground truth of one stereo scene.

    Attributes
    ----------
    name : str
        Scene name, e.g. ``"scene_000"`` (used in ``per_target``).
    gt : dict
        The ``gt.json`` dict (``larvae``, optional ``distractors``).
    left_instances : (H, W) ndarray of int
        Left instance map: 0 = background, k = visible pixels of larva id k.
    """

    name: str
    gt: dict
    left_instances: NDArray[np.integer] = field(repr=False)

    def __post_init__(self) -> None:
        inst = np.asarray(self.left_instances)
        if inst.ndim != 2 or not np.issubdtype(inst.dtype, np.integer):
            raise ValueError(f"`left_instances` of {self.name} must be a 2D integer array, "
                             f"got {inst.dtype} {inst.shape}")
        if inst.size and inst.min() < 0:
            raise ValueError(f"`left_instances` of {self.name} has negative ids")
        validate_gt(self.gt, name=f"{self.name} gt")
        object.__setattr__(self, "left_instances", inst)


# ------------------------------------------------------------- validation
def _is_num(x: Any) -> bool:
    return isinstance(x, numbers.Real) and not isinstance(x, (bool, np.bool_))


def _is_num_list(v: Any, n: int) -> bool:
    return isinstance(v, (list, tuple, np.ndarray)) and len(v) == n and all(_is_num(x) for x in v)


def validate_gt(gt: Any, *, name: str = "gt") -> None:
    """Check a ``gt.json`` dict; raise ValueError naming what is wrong.

    >>> validate_gt({"larvae": [{"id": 1, "strike_point_mm": [0, 0, 500]}]})
    >>> validate_gt({"larvae": [{"id": 0, "strike_point_mm": [0, 0, 500]}]})
    Traceback (most recent call last):
    ...
    ValueError: gt: larva 0 `id` must be an integer >= 1, got 0
    """
    if not isinstance(gt, dict):
        raise ValueError(f"{name}: expected a JSON object, got {type(gt).__name__}")
    larvae = gt.get("larvae")
    if not isinstance(larvae, list):
        raise ValueError(f"{name}: `larvae` must be a list, got {type(larvae).__name__}")
    seen: set[int] = set()
    for i, lv in enumerate(larvae):
        if not isinstance(lv, dict):
            raise ValueError(f"{name}: larva {i} must be an object")
        lid = lv.get("id")
        if not isinstance(lid, numbers.Integral) or isinstance(lid, (bool, np.bool_)) or lid < 1:
            raise ValueError(f"{name}: larva {i} `id` must be an integer >= 1, got {lid!r}")
        if lid in seen:
            raise ValueError(f"{name}: larva id {lid} appears twice")
        seen.add(lid)
        if not _is_num_list(lv.get("strike_point_mm"), 3):
            raise ValueError(f"{name}: larva {lid} `strike_point_mm` must be 3 numbers, "
                             f"got {lv.get('strike_point_mm')!r}")
        flags = lv.get("flags", [])
        if not isinstance(flags, list) or not all(isinstance(f, str) for f in flags):
            raise ValueError(f"{name}: larva {lid} `flags` must be a list of strings")
        for key, n in (("left_px", 2), ("centreline_mid_mm", 3)):
            if lv.get(key) is not None and not _is_num_list(lv[key], n):
                raise ValueError(f"{name}: larva {lid} `{key}` must be {n} numbers")
        for key in ("radius_mm", "body_width_px"):
            v = lv.get(key)
            if v is not None and not _is_num(v):
                raise ValueError(f"{name}: larva {lid} `{key}` must be a number, got {v!r}")
    dis = gt.get("distractors", [])
    if not isinstance(dis, list):
        raise ValueError(f"{name}: `distractors` must be a list")
    for i, d in enumerate(dis):
        if not isinstance(d, dict) or not isinstance(d.get("kind"), str) or not _is_num_list(d.get("bbox_px"), 4):
            raise ValueError(f"{name}: distractor {i} needs a `kind` string and `bbox_px` [x, y, w, h]")


def validate_result(result: Any, *, name: str = "result") -> None:
    """Check a RESULT.json dict (format and ``targets``); raise ValueError if unusable."""
    if not isinstance(result, dict):
        raise ValueError(f"{name}: expected a JSON object, got {type(result).__name__}")
    fmt = result.get("format", RESULT_FORMAT_PREFIX + "1")
    if not str(fmt).startswith(RESULT_FORMAT_PREFIX):
        raise ValueError(f"{name}: format must be {RESULT_FORMAT_PREFIX}N, got {fmt!r}")
    targets = result.get("targets")
    if not isinstance(targets, list) or not all(isinstance(t, dict) for t in targets):
        raise ValueError(f"{name}: `targets` must be a list of objects")
    for i, t in enumerate(targets):
        if t.get("mask_rle") is None and not _is_num_list(t.get("bbox_px"), 4):
            raise ValueError(f"{name}: target {i} has neither `mask_rle` nor `bbox_px`")
        xyz = t.get("xyz_mm")
        if xyz is not None and not _is_num_list(xyz, 3):
            raise ValueError(f"{name}: target {i} `xyz_mm` must be null or [x, y, z] numbers, got {xyz!r}")
        if "fire" in t and not isinstance(t["fire"], (bool, np.bool_)):
            raise ValueError(f"{name}: target {i} `fire` must be true or false, got {t['fire']!r}")


# --------------------------------------------------------------- matching
def target_rle(target: dict, shape_hw: tuple[int, int], name: str = "target") -> dict:
    """A target's ``mask_rle`` as a compressed COCO RLE (counts as bytes).

    Accepts ``counts`` as str, bytes or an uncompressed list; raises
    ValueError (naming `name`) when the RLE is malformed or its ``size``
    ``[H, W]`` differs from `shape_hw`.
    """
    rle = target["mask_rle"]
    if not isinstance(rle, dict) or "counts" not in rle or "size" not in rle:
        raise ValueError(f"{name}: `mask_rle` must be a COCO RLE with `size` and `counts`")
    h, w = (int(v) for v in rle["size"])
    if (h, w) != tuple(shape_hw):
        raise ValueError(f"{name}: `mask_rle` size {[h, w]} differs from the instance map {list(shape_hw)}")
    counts = rle["counts"]
    if isinstance(counts, list):  # uncompressed RLE
        return mask_utils.frPyObjects({"size": [h, w], "counts": counts}, h, w)
    return {"size": [h, w], "counts": counts.encode("ascii") if isinstance(counts, str) else counts}


def decode_rle(rle: dict) -> NDArray[np.bool_]:
    """Decode a compressed COCO RLE into an ``(H, W)`` bool mask.

    pycocotools' ``decode`` trips a numpy 2 DeprecationWarning (``__array__``
    without ``copy``); it is harmless and silenced here only.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return mask_utils.decode(rle).astype(bool)


def _box_iou(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """IoU of boxes ``[x, y, w, h]``: (T, 4) x (G, 4) -> (T, G)."""
    ax0, ay0, ax1, ay1 = a[:, 0:1], a[:, 1:2], a[:, 0:1] + a[:, 2:3], a[:, 1:2] + a[:, 3:4]
    bx0, by0, bx1, by1 = b[:, 0], b[:, 1], b[:, 0] + b[:, 2], b[:, 1] + b[:, 3]
    iw = np.clip(np.minimum(ax1, bx1) - np.maximum(ax0, bx0), 0, None)
    ih = np.clip(np.minimum(ay1, by1) - np.maximum(ay0, by0), 0, None)
    inter = iw * ih
    union = a[:, 2:3] * a[:, 3:4] + b[:, 2] * b[:, 3] - inter
    return np.divide(inter, union, out=np.zeros_like(inter, dtype=float), where=union > 0)


def _gt_boxes(inst: NDArray, gt_ids: list[int]) -> NDArray[np.float64]:
    boxes = np.zeros((len(gt_ids), 4))
    slices = find_objects(inst)
    for j, g in enumerate(gt_ids):
        sl = slices[g - 1] if g <= len(slices) else None
        if sl is not None:
            boxes[j] = [sl[1].start, sl[0].start, sl[1].stop - sl[1].start, sl[0].stop - sl[0].start]
    return boxes


def mask_iou_matrix(targets: list[dict], left_instances: NDArray[np.integer],
                    gt_ids: list[int]) -> tuple[NDArray[np.float64], list[NDArray[np.bool_] | None]]:
    """Mask IoU of every target with every ground-truth larva.

    Parameters
    ----------
    targets : list of dict
        RESULT.json targets; ``mask_rle`` (COCO RLE of the left original
        image) is used, else ``bbox_px`` (box IoU against the larva's box).
    left_instances : (H, W) ndarray of int
        Ground-truth instance map (0 = background).
    gt_ids : list of int
        Larva ids, the columns of the result.

    Returns
    -------
    iou : (T, G) ndarray of float
    masks : list of (H, W) ndarray of bool or None
        Decoded target masks (None where the target has no ``mask_rle``).

    Examples
    --------
    >>> inst = np.zeros((4, 6), np.uint16); inst[1:3, 1:3] = 1
    >>> m = np.zeros((4, 6), np.uint8); m[1:3, 1:4] = 1
    >>> rle = mask_utils.encode(np.asfortranarray(m))
    >>> mask_iou_matrix([{"mask_rle": rle}], inst, [1])[0]
    array([[0.66666667]])
    """
    inst = np.asarray(left_instances)
    shape = inst.shape
    max_id = max([int(inst.max()) if inst.size else 0] + [int(g) for g in gt_ids])
    gt_area = np.bincount(inst.ravel(), minlength=max_id + 1).astype(float)
    ids = np.asarray(gt_ids, dtype=np.intp)
    iou = np.zeros((len(targets), len(gt_ids)))
    masks: list[NDArray[np.bool_] | None] = []
    boxes = None
    for i, t in enumerate(targets):
        if t.get("mask_rle") is None:
            if boxes is None:
                boxes = _gt_boxes(inst, list(gt_ids))
            iou[i] = _box_iou(np.asarray([t["bbox_px"]], float), boxes)[0] if len(gt_ids) else iou[i]
            masks.append(None)
            continue
        rle = target_rle(t, shape, f"target {t.get('id', i)}")
        m = decode_rle(rle)
        masks.append(m)
        x, y, w, h = (int(round(v)) for v in mask_utils.toBbox(rle))
        inside = inst[y:y + h, x:x + w][m[y:y + h, x:x + w]]
        area_t = float(inside.size)
        if area_t == 0 or not len(gt_ids):
            continue
        inter = np.bincount(inside, minlength=max_id + 1).astype(float)[ids]
        union = area_t + gt_area[ids] - inter
        iou[i] = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    return iou, masks


def greedy_match(iou: NDArray[np.float64], threshold: float = 0.5) -> list[tuple[int, int]]:
    """One-to-one matches ``(row, col)`` with ``iou >= threshold``, best IoU first.

    Ties are broken by row, then column, so the result is deterministic.

    >>> greedy_match(np.array([[0.6, 0.9], [0.0, 0.7]]))
    [(0, 1)]
    >>> greedy_match(np.array([[0.6, 0.55], [0.0, 0.7]]))
    [(1, 1), (0, 0)]
    """
    iou = np.asarray(iou, dtype=float)
    if iou.ndim != 2:
        raise ValueError(f"`iou` must be a 2D array, got shape {iou.shape}")
    rows, cols = np.nonzero(iou >= threshold)
    order = np.lexsort((cols, rows, -iou[rows, cols]))
    used_r: set[int] = set()
    used_c: set[int] = set()
    pairs = []
    for k in order:
        r, c = int(rows[k]), int(cols[k])
        if r not in used_r and c not in used_c:
            used_r.add(r)
            used_c.add(c)
            pairs.append((r, c))
    return pairs


# ---------------------------------------------------------------- metrics
def _vec(v: Any, n: int) -> NDArray[np.float64] | None:
    """A finite float vector of length n, or None (null, NaN, malformed)."""
    if v is None:
        return None
    try:
        a = np.asarray(v, dtype=float).ravel()
    except (TypeError, ValueError):
        return None
    return a if a.size == n and np.all(np.isfinite(a)) else None


def _stats(values: NDArray, *, rmse: bool = True) -> dict[str, float | None]:
    a = np.abs(values)
    out = {"mean": float(a.mean()) if a.size else None, "max": float(a.max()) if a.size else None}
    if rmse:
        out["rmse"] = float(np.sqrt(np.mean(a ** 2))) if a.size else None
    return out


def _ratio(num: float, den: float) -> float | None:
    return float(num) / den if den else None


def _band_label(lo: float, hi: float) -> str:
    return f"{lo:g}-{hi:g}"


def _radius_band(r: float) -> tuple[float, float]:
    k = math.floor((r - RADIUS_BANDS_MM[0][0]) / 0.5)
    lo = round(RADIUS_BANDS_MM[0][0] + 0.5 * k, 6)
    return lo, round(lo + 0.5, 6)


def _block(recs: list[dict], cfg: EvaluationConfig, fp: int | None = None) -> dict[str, Any]:
    """Detection, error, strike, bias and body-width blocks over gt records."""
    n_gt = len(recs)
    tps = [r for r in recs if r["target"] is not None]
    tp = len(tps)
    recall = _ratio(tp, n_gt)
    precision = _ratio(tp, tp + fp) if fp is not None else None
    f1 = None
    if precision is not None and recall is not None:
        f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    det = {"n_gt": n_gt, "tp": tp, "fp": fp, "fn": n_gt - tp, "precision": precision,
           "recall": recall, "f1": f1, "iou_threshold": cfg.iou_threshold}

    with_err = [r for r in tps if r["error"] is not None]
    e = np.array([r["error"] for r in with_err], float).reshape(-1, 3)
    z_true = np.array([r["gt_xyz"][2] for r in with_err], float)
    errors = {"x": _stats(e[:, 0]), "y": _stats(e[:, 1]), "z": _stats(e[:, 2]),
              "xy_plane": _stats(np.hypot(e[:, 0], e[:, 1])), "xyz": _stats(np.linalg.norm(e, axis=1)),
              "n": len(with_err)}
    ok_z = np.abs(z_true) > 0
    errors["z"]["mape_pct"] = (float(np.mean(np.abs(e[ok_z, 2]) / np.abs(z_true[ok_z])) * 100)
                               if ok_z.any() else None)

    radius = cfg.spot_diameter_mm / 2
    hit = [r for r in with_err if float(np.linalg.norm(r["error"])) <= radius]
    fired = [r for r in tps if r["target"].get("fire") is True]
    strike = {"spot_diameter_mm": cfg.spot_diameter_mm, "hit_rate": _ratio(len(hit), n_gt), "hits": len(hit),
              "fired": len(fired), "fired_hits": sum(1 for r in hit if r["target"].get("fire") is True)}

    bands: dict[tuple[float, float], list[float]] = {b: [] for b in RADIUS_BANDS_MM}
    for r in with_err:
        rad = r["gt"].get("radius_mm")
        if rad is not None:
            bands.setdefault(_radius_band(float(rad)), []).append(float(r["error"][2]))
    z_bias = {_band_label(*b): (float(np.mean(v)) if v else None) for b, v in sorted(bands.items())}

    bw = []
    for r in tps:
        lp, glp = _vec(r["target"].get("left_px"), 2), _vec(r["gt"].get("left_px"), 2)
        width = r["gt"].get("body_width_px")
        if lp is not None and glp is not None and width and width > 0:
            bw.append(np.abs(lp - glp) / float(width))
    bw_a = np.array(bw, float).reshape(-1, 2)
    over_bw = {"x": _stats(bw_a[:, 0], rmse=False), "y": _stats(bw_a[:, 1], rmse=False)}
    return {"detection": det, "errors_mm": errors, "strike": strike,
            "z_bias_by_radius_mm": z_bias, "errors_over_body_width": over_bw}


def _subset_blocks(recs: list[dict], cfg: EvaluationConfig) -> dict[str, Any]:
    by_flag: dict[str, list[dict]] = {}
    by_depth: dict[float, list[dict]] = {}
    for r in recs:
        for f in r["gt"].get("flags", []):
            by_flag.setdefault(f, []).append(r)
        lo = math.floor(r["gt_xyz"][2] / cfg.depth_band_mm) * cfg.depth_band_mm
        by_depth.setdefault(lo, []).append(r)
    return {"unflagged": _block([r for r in recs if not r["gt"].get("flags")], cfg),
            "by_flag": {f: _block(v, cfg) for f, v in sorted(by_flag.items())},
            "by_depth_mm": {_band_label(lo, lo + cfg.depth_band_mm): _block(v, cfg)
                            for lo, v in sorted(by_depth.items())}}


def _segmentation_ap(scenes: list[SceneTruth], dts: list[dict]) -> dict[str, float | None]:
    """COCO mask AP (all, IoU .5, IoU .75) with pycocotools, prints silenced."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    images, anns = [], []
    for k, s in enumerate(scenes, start=1):
        inst = s.left_instances
        h, w = inst.shape
        images.append({"id": k, "width": w, "height": h, "file_name": f"{s.name}/left.png"})
        full = np.zeros((h, w), np.uint8, order="F")  # one Fortran buffer: fill a box, encode, clear
        boxes = find_objects(inst)
        for lv in s.gt["larvae"]:
            box = boxes[lv["id"] - 1] if lv["id"] <= len(boxes) else None
            if box is not None:
                full[box] = inst[box] == lv["id"]
            rle = mask_utils.encode(full)
            if box is not None:
                full[box] = 0
            anns.append({"id": len(anns) + 1, "image_id": k, "category_id": 1, "iscrowd": 0,
                         "segmentation": rle, "area": float(mask_utils.area(rle)),
                         "bbox": [float(v) for v in mask_utils.toBbox(rle)]})
    if not anns:
        return {"ap": None, "ap50": None, "ap75": None}
    if not dts:
        return {"ap": 0.0, "ap50": 0.0, "ap75": 0.0}
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO()
        gt.dataset = {"images": images, "annotations": anns, "categories": [{"id": 1, "name": "larva"}]}
        gt.createIndex()
        dt = gt.loadRes(dts)
        ev = COCOeval(gt, dt, iouType="segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    vals = [float(v) for v in ev.stats[:3]]
    return {key: (v if v >= 0 else None) for key, v in zip(("ap", "ap50", "ap75"), vals)}


def _fp_distractor_kinds(mask: NDArray[np.bool_] | None, box: NDArray | None, distractors: list[dict]) -> set[str]:
    kinds = set()
    for d in distractors:
        x, y, w, h = (int(round(v)) for v in d["bbox_px"])
        x0, y0 = max(x, 0), max(y, 0)
        if mask is not None:
            hit = w > 0 and h > 0 and bool(mask[y0:y + h, x0:x + w].any())
        else:
            hit = box is not None and _box_iou(box[None], np.array([[x, y, w, h]], float))[0, 0] > 0
        if hit:
            kinds.add(d["kind"])
    return kinds


# ------------------------------------------------------------------ main
def evaluate(scenes: list[SceneTruth], results: list[dict | None], *,
             config: EvaluationConfig = EvaluationConfig(),
             ranked: list[list[dict]] | None = None) -> dict[str, Any]:
    """Score located results against ground truth: the evaluation report.

    Parameters
    ----------
    scenes : list of SceneTruth
        Ground truth, one per scene.
    results : list of dict or None
        RESULT.json dicts in the same order; None = no result for that
        scene (all its larvae count as missed).
    config : EvaluationConfig
    ranked : list of list of dict, optional
        Per scene, every scored detection of the segmenter (``mask_rle`` and
        ``score``, as targets carry them), not only those above its operating
        threshold: COCO's AP ranks detections by score down to a low floor,
        so AP is computed over these when given (``segmentation.ranking``:
        ``"ranked"``), else over the result's targets (``"targets"``, which
        cuts the precision-recall curve at the operating point). Detection
        counts, P/R/F1 and 3D errors always come from `results`.

    Returns
    -------
    report : dict
        ``pestloc.evaluation/1``; JSON-ready (no NaN, plain Python types).
        Errors are located minus truth, in mm, in the left camera frame.
    """
    if len(scenes) != len(results):
        raise ValueError(f"`results` must have one entry per scene: {len(results)} for {len(scenes)} scenes")
    if ranked is not None and len(ranked) != len(scenes):
        raise ValueError(f"`ranked` must have one list per scene: {len(ranked)} for {len(scenes)} scenes")
    cfg = config
    recs: list[dict] = []
    per_target: list[dict] = []
    fp_total = fp_empty = n_empty = fired_fp = 0
    fp_kinds: dict[str, int] = {}
    dts: list[dict] = []
    all_masks = True
    for k, (scene, res) in enumerate(zip(scenes, results), start=1):
        if res is not None:
            validate_result(res, name=f"{scene.name} result")
        targets = res["targets"] if res is not None else []
        inst = scene.left_instances
        if res is not None and _is_num_list(res.get("image_size"), 2) and \
                tuple(int(v) for v in res["image_size"])[::-1] != inst.shape:
            raise ValueError(f"{scene.name}: result image_size {res['image_size']} differs from the "
                             f"instance map (H, W) = {inst.shape}")
        larvae = scene.gt["larvae"]
        gt_ids = [lv["id"] for lv in larvae]
        iou, masks = mask_iou_matrix(targets, inst, gt_ids)
        pairs = dict((g, t) for t, g in greedy_match(iou, cfg.iou_threshold))
        matched_t = set(pairs.values())
        for j, lv in enumerate(larvae):
            t = pairs.get(j)
            tgt = targets[t] if t is not None else None
            gt_xyz = np.asarray(lv["strike_point_mm"], float)
            xyz = _vec(tgt.get("xyz_mm"), 3) if tgt is not None else None
            err = (xyz - gt_xyz) if xyz is not None else None
            recs.append({"gt": lv, "target": tgt, "error": err, "gt_xyz": gt_xyz})
            best = float(iou[:, j].max()) if len(targets) else None
            per_target.append({
                "scene": scene.name, "gt_id": lv["id"],
                "target_id": tgt.get("id", t + 1) if tgt is not None else None,
                "match": "tp" if tgt is not None else "fn",
                "iou": float(iou[t, j]) if t is not None else best,
                "error_mm": err.tolist() if err is not None else None,
                "flags": list(lv.get("flags", [])),
                "target_flags": list(tgt.get("flags", [])) if tgt is not None else [],
                "fire": tgt.get("fire") if tgt is not None else None,
                "gt_xyz_mm": gt_xyz.tolist(), "xyz_mm": xyz.tolist() if xyz is not None else None,
                "gt_left_px": lv.get("left_px"),
                "left_px": _list_or_none(tgt.get("left_px"), 2) if tgt is not None else None,
                "bbox_px": tgt.get("bbox_px") if tgt is not None else None,
                "radius_mm": lv.get("radius_mm")})
        fps = [i for i in range(len(targets)) if i not in matched_t]
        fp_total += len(fps)
        if not larvae:
            n_empty += 1
            fp_empty += len(fps)
        for kind in {d["kind"] for d in scene.gt.get("distractors", [])}:
            fp_kinds.setdefault(kind, 0)
        for i in fps:
            tgt = targets[i]
            fired_fp += tgt.get("fire") is True
            box = _vec(tgt.get("bbox_px"), 4)
            for kind in _fp_distractor_kinds(masks[i], box, scene.gt.get("distractors", [])):
                fp_kinds[kind] += 1
            xyz = _vec(tgt.get("xyz_mm"), 3)
            per_target.append({
                "scene": scene.name, "gt_id": None, "target_id": tgt.get("id", i + 1), "match": "fp",
                "iou": float(iou[i].max()) if len(gt_ids) else None, "error_mm": None, "flags": [],
                "target_flags": list(tgt.get("flags", [])), "fire": tgt.get("fire"),
                "gt_xyz_mm": None, "xyz_mm": xyz.tolist() if xyz is not None else None,
                "gt_left_px": None, "left_px": _list_or_none(tgt.get("left_px"), 2),
                "bbox_px": tgt.get("bbox_px"), "radius_mm": None})
        if ranked is not None:
            for i, det in enumerate(ranked[k - 1]):
                score = det.get("score")
                dts.append({"image_id": k, "category_id": 1,
                            "segmentation": target_rle(det, inst.shape, f"{scene.name} ranked detection {i + 1}"),
                            "score": float(score) if _is_num(score) else 1.0})
            continue
        for i, tgt in enumerate(targets):
            if masks[i] is None:
                all_masks = False
            else:
                score = tgt.get("score")
                dts.append({"image_id": k, "category_id": 1, "segmentation": target_rle(tgt, inst.shape, "target"),
                            "score": float(score) if _is_num(score) else 1.0})

    report: dict[str, Any] = {"format": REPORT_FORMAT, "scenes": len(scenes)}
    report.update(_block(recs, cfg, fp=fp_total))
    report["strike"]["fired_fp"] = fired_fp
    report["fp_per_empty_frame"] = _ratio(fp_empty, n_empty)
    report["empty_frames"] = n_empty
    report["segmentation"] = _segmentation_ap(scenes, dts) if (cfg.compute_ap and all_masks) else None
    if report["segmentation"] is not None:
        report["segmentation"]["ranking"] = "ranked" if ranked is not None else "targets"
    report["fp_on_distractors"] = dict(sorted(fp_kinds.items()))
    report.update(_subset_blocks(recs, cfg))
    report["per_target"] = per_target
    return _clean(report)


def _list_or_none(v: Any, n: int) -> list[float] | None:
    a = _vec(v, n)
    return a.tolist() if a is not None else None


def _clean(obj: Any) -> Any:
    """Plain JSON types; NaN and inf become None."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj
