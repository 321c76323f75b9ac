"""``maskrcnn``: a learned instance segmenter, Mask R-CNN on crops, run by ONNX Runtime.

1. Proposals: regions darker than the leaf around them (`pestloc.learn.crops`),
   generous, at half resolution; crops of 96-320 px around them at full
   resolution (thin larvae keep their 6 px).
2. The network (`pestloc.learn.model`, exported by ``pestloc export``) runs on
   each crop: boxes, scores and 56x56 mask probabilities.
3. Each mask is pasted into its box, detections seen by two crops are merged
   (the one not cut by its crop's edge wins), and each mask is optionally
   *refined against the image*: inside its box, the pixels darker than half
   of the body's own darkness level (relative to the local leaf brightness),
   within a few pixels of the network's mask. The network's mask decides
   what is a larva; the image decides where its edge lies.

Inference needs only ONNX Runtime (the ``onnx`` extra); torch is not imported.
A small model trained on generator scenes ships in ``pestloc/data``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..io import open_onnx
from ..learn.crops import CropLayout, ProposalConfig, layout_crops, merge_crops, propose
from ..types import Instance
from ..strike import strike_point
from .ends import darkness_window, end_corridor
from .shadow import trim_cast_shadow
from .base import ScaleHint

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "data" / "maskrcnn_lite.onnx"

# crop (1, C, H, W) float32 0..255 -> boxes (N, 4), scores (N,), masks (N, M, M)
CropRunner = Callable[[NDArray[np.float32]], tuple[NDArray, NDArray, NDArray]]


@dataclass(frozen=True)
class MaskRcnnConfig:
    """Tunables of `MaskRcnnSegmenter` (the network's own settings travel with the model)."""

    score_threshold: float | None = None  # None: the model's own (chosen on its validation set), else 0.5
    mask_threshold: float = 0.5
    refine: bool = False                 # re-cut each mask on the image (measured: lowers AP with the
                                         # shipped model's 56x56 masks; see docs/maskrcnn.md)
    refine_fraction: float = 0.5         # darker than this share of the body's darkness level
    refine_reach_px: int = 3             # refined mask stays within this of the network's mask
    refine_min_iou: float = 0.6          # otherwise the network's mask is kept
    extend_cut_ends: bool = True         # a mask cut flat by its own box (the box was short) grows on
                                         # into the image past that box side
    extend_reach: float = 0.6            # ... by at most this many body widths
    extend_corridor: bool = True         # ... only along the body's axis carried on past its end
                                         # (not into a neighbour or a shadow beside it)
    merge_overlap: float = 0.5           # intersection / smaller area above this: one larva
    mosaic: bool = True                  # one network call per frame (False: one per crop)
    mosaic_gap_px: int = 32              # leaf-grey gap between crops packed into one network input
    mosaic_width_px: int = 1024          # reference canvas width: 3/4-2x of it are tried (`_pack`)
    merge_crops: bool = False            # overlapping / nearby crops joined where that shrinks the mosaic
                                         # (with `mosaic` only):
                                         # 18 % faster, F1 -0.01 to -0.02 held out (docs/maskrcnn.md)
    min_area_px: int = 40
    min_texture: float = 0.037           # `body_texture` floor: smooth dark veins out (0: off); tuning
                                         # seeds 0-199: 10 -> 4 vein FPs for 1 of 473 larvae (docs/maskrcnn.md)
    edge_refiner: str | None = None      # the learned edge refiner run on each output mask
                                         # (`edge_refiner.EdgeRefiner`): "shipped", an .onnx path, or None
    proposals: ProposalConfig = field(default_factory=ProposalConfig)
    layout: CropLayout = field(default_factory=CropLayout)

    def __post_init__(self) -> None:
        for name in ("score_threshold", "mask_threshold", "refine_fraction", "refine_min_iou", "merge_overlap"):
            v = getattr(self, name)
            if v is not None and not 0 < v < 1:
                raise ValueError(f"`{name}` must be in (0, 1), got {v}")
        if not (np.isfinite(self.min_texture) and 0 <= self.min_texture < 1):
            raise ValueError(f"`min_texture` must be in [0, 1), got {self.min_texture}")
        if not (np.isfinite(self.extend_reach) and 0 < self.extend_reach <= 3):
            raise ValueError(f"`extend_reach` must be in (0, 3] body widths, got {self.extend_reach}")
        if self.edge_refiner is not None and not (isinstance(self.edge_refiner, str) and self.edge_refiner):
            raise ValueError(f"`edge_refiner` must be 'shipped', a file path or None, got {self.edge_refiner!r}")


class OnnxRunner:
    """Runs an exported pestloc model with ONNX Runtime on the CPU."""

    def __init__(self, path: str | Path, *, threads: int | None = None) -> None:
        path = Path(path)
        self.session, meta = open_onnx(path, what="model", needed_by="the maskrcnn segmenter", threads=threads)
        if "pestloc_config" not in meta:
            raise InputError(f"{path} is not a pestloc model (made by `pestloc export`)")
        self.config = json.loads(meta["pestloc_config"])
        self.info = json.loads(meta.get("pestloc_info", "{}"))
        self.in_channels = int(self.config.get("in_channels", 1))
        self.input_name = self.session.get_inputs()[0].name

    def __call__(self, crop: NDArray[np.float32]):
        boxes, scores, masks = self.session.run(None, {self.input_name: crop})
        return boxes, scores, masks


class MaskRcnnSegmenter:
    """Larva instances from a Mask R-CNN on crops around dark proposals (see module doc).

    Parameters
    ----------
    model : path, optional
        An ONNX file written by ``pestloc export`` (default: the shipped demo model).
    config : MaskRcnnConfig, optional
        A ``score_threshold`` of None (the default) takes the one stored in
        the model (the best F1 on its validation set), or 0.5.
    scale : ScaleHint, optional
        Focal length and depth range, for the proposals' sizes in mm.
    runner : callable, optional
        Runs the network on one crop instead of ONNX Runtime (the torch model
        in training and tests: `pestloc.learn.model.TorchRunner`).
    threads : int, optional
        ONNX Runtime intra-op threads (default: its own choice).
    keep_ranked : bool
        Also keep every scored detection in `last_ranked` (for COCO AP; see `segment`).
    """

    def __init__(self, model: str | Path | None = None, *, config: MaskRcnnConfig | None = None,
                 scale: ScaleHint | None = None, runner: CropRunner | None = None,
                 in_channels: int | None = None, threads: int | None = None, keep_ranked: bool = False) -> None:
        from dataclasses import replace

        if runner is None:
            onnx = OnnxRunner(model or DEFAULT_MODEL, threads=threads)
            runner, in_channels = onnx, onnx.in_channels
            self.model_info = onnx.info
        else:
            self.model_info = {}
        cfg = config or MaskRcnnConfig()
        if cfg.score_threshold is None:  # the operating threshold chosen on the model's validation set
            cfg = replace(cfg, score_threshold=float(self.model_info.get("score_threshold") or 0.5))
        if scale is not None:
            cfg = replace(cfg, proposals=replace(cfg.proposals, scale=scale))
        self.config = cfg
        self.runner = runner
        self.in_channels = int(in_channels or 1)
        self.last_stats: dict = {}
        self.keep_ranked = bool(keep_ranked)
        self.last_ranked: list[Instance] = []
        self.edge_refiner = None
        if cfg.edge_refiner is not None:
            from .edge_refiner import EdgeRefiner
            self.edge_refiner = EdgeRefiner(None if cfg.edge_refiner == "shipped" else cfg.edge_refiner,
                                            threads=threads)

    # ------------------------------------------------------------ public
    def segment(self, image: NDArray[np.uint8]) -> list[Instance]:
        """Larva instances of one ``(H, W)`` grey or BGR uint8 image, as mask crops.

        With ``keep_ranked``, `last_ranked` gets the ranked list that COCO's
        AP is computed over: the output itself, then the instances of the
        detections below the operating threshold (down to the exported
        model's own floor, 0.3; put through the same merging and mask steps
        among themselves) that do not repeat an output instance (mask IoU
        < 0.5). Cut at the threshold, it is the output. It is reset on every
        call (empty without ``keep_ranked``).
        """
        from .nir import check_image

        self.last_ranked = []
        grey = check_image(image)
        H, W = grey.shape
        cfg = self.config
        boxes = propose(grey, cfg.proposals)
        crops = layout_crops(boxes, (W, H), cfg.layout)
        if cfg.merge_crops and cfg.mosaic:
            crops = merge_crops(crops, (W, H), gap_px=cfg.mosaic_gap_px, multiple_px=cfg.layout.multiple_px,
                                max_side_px=cfg.mosaic_width_px - 2 * cfg.mosaic_gap_px)
        floor = 0.0 if self.keep_ranked else cfg.score_threshold
        if not len(crops):
            dets = []
        elif cfg.mosaic:
            dets = self._run_mosaic(grey, crops, floor)
        else:
            dets = [d for c in crops for d in self._run_mosaic(grey, c[None], floor)]
        out, smooth = self._finish(grey, [d for d in dets if d["score"] >= cfg.score_threshold])
        if self.keep_ranked:
            low = self._finish(grey, [d for d in dets if d["score"] < cfg.score_threshold])[0]
            self.last_ranked = out + [b for b in low if all(b.iou(a) < 0.5 for a in out)]
        self.last_stats = {"proposals": int(len(boxes)), "crops": int(len(crops)),
                           "crop_px": int(sum((c[2] - c[0]) * (c[3] - c[1]) for c in crops)),
                           "detections": len(out), "smooth_dropped": smooth}
        return out

    def _finish(self, grey: NDArray[np.uint8], dets: list[dict]) -> tuple[list[Instance], int]:
        """Detections merged, grown, refined and filtered into instances; and how many were too smooth."""
        cfg = self.config
        merged = self._merge(dets)
        if cfg.extend_cut_ends:
            merged = [self._extend(grey, d) for d in merged]
        if cfg.refine:
            merged = [self._refine(grey, d) for d in merged]
        out = []
        smooth = 0
        for d in merged:
            m = d["mask"]
            if m.sum() < cfg.min_area_px:
                continue
            if cfg.min_texture > 0 and body_texture(grey, d) < cfg.min_texture:   # nan (no core): kept
                smooth += 1
                continue
            ys, xs = np.nonzero(m)
            y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
            ox, oy = d["offset"]
            out.append(Instance(m[y0:y1, x0:x1].copy(), (int(ox + x0), int(oy + y0)), float(d["score"])))
        if self.edge_refiner is not None:
            out = self.edge_refiner(grey, out)
        return out, smooth

    # ----------------------------------------------------------- helpers
    def _run_mosaic(self, grey: NDArray[np.uint8], crops: NDArray, min_score: float) -> list[dict]:
        """Pack the crops into one canvas (leaf-grey gaps), run the network once, paste per crop.

        One call instead of one per crop: the network's fixed costs (RPN,
        NMS, heads) are paid once per frame. A detection belongs to the crop
        holding its box centre and is clipped to it.
        """
        cfg = self.config
        places, canvas = _pack(grey, crops, cfg.layout.multiple_px, cfg.mosaic_gap_px, cfg.mosaic_width_px)
        inp = np.broadcast_to(canvas.astype(np.float32), (1, self.in_channels) + canvas.shape)
        boxes, scores, masks = self.runner(np.ascontiguousarray(inp))
        out = []
        for b, sc, p in zip(np.asarray(boxes), np.asarray(scores), np.asarray(masks)):
            if sc < min_score:
                continue
            cx, cy = (b[0] + b[2]) / 2, (b[1] + b[3]) / 2
            for crop, (px, py) in zip(crops, places):
                cw, ch = int(crop[2] - crop[0]), int(crop[3] - crop[1])
                if px <= cx < px + cw and py <= cy < py + ch:
                    d = self._paste(np.asarray(b, np.float64) - [px, py, px, py], p, float(sc), crop, grey.shape)
                    if d is not None:
                        out.append(d)
                    break
        return out

    def _paste(self, b: NDArray, p: NDArray, score: float, crop: NDArray, shape_hw) -> dict | None:
        """A detection's mask (M x M probabilities over box `b`, crop coordinates) as an image-space mask."""
        cfg = self.config
        H, W = shape_hw
        x0, y0, x1, y1 = (int(v) for v in crop)
        cw, ch = x1 - x0, y1 - y0
        # torchvision learns the M x M mask over the box in pixel-index coordinates (its training
        # targets come from roi_align with aligned=False): cell j's centre is at index
        # b0 + (j + 0.5) * w / M, so pixel u samples cell (u - b0) * M / w - 0.5, and the mask
        # reaches half a pixel past the box's right and bottom edges.
        bx0, by0 = int(np.floor(max(b[0], 0))), int(np.floor(max(b[1], 0)))
        bx1, by1 = int(np.ceil(min(b[2] + 0.5, cw))), int(np.ceil(min(b[3] + 0.5, ch)))
        if bx1 - bx0 < 2 or by1 - by0 < 2:
            return None
        M = p.shape[-1]
        sx, sy = M / max(b[2] - b[0], 1e-3), M / max(b[3] - b[1], 1e-3)
        A = np.array([[sx, 0, (bx0 - b[0]) * sx - 0.5], [0, sy, (by0 - b[1]) * sy - 0.5]], np.float32)
        prob = cv2.warpAffine(p.astype(np.float32), A, (bx1 - bx0, by1 - by0),
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        m = prob >= cfg.mask_threshold
        if not m.any():
            return None
        e = 2
        cut = ((bx0 <= e and x0 > 0) or (by0 <= e and y0 > 0)
               or (bx1 >= cw - e and x1 < W) or (by1 >= ch - e and y1 < H))
        return {"mask": m, "offset": (x0 + bx0, y0 + by0), "score": score, "cut": bool(cut),
                "crop": (x0, y0, x1, y1)}

    def _extend(self, grey: NDArray[np.uint8], d: dict) -> dict:
        """Grow a mask past the sides of its box that cut it flat (a box too short for the body).

        A rounded end touches its box side over a few pixels, a flank lying
        along it over much more than the body's width; a body cut by its box
        touches it over about its width. Past such a side (not on the image
        border), pixels darker than half the body's darkness level (as
        `_refine`), connected to the mask and within ``extend_reach`` body
        widths of that side, are added, and the grown end is cut back where
        the body's rim ends (`trim_cast_shadow`: the growth runs on into the
        larva's end shadow, or stops square at the strip's far edge).
        """
        cfg = self.config
        m = d["mask"]
        ox, oy = d["offset"]
        H, W = grey.shape
        h, w = m.shape
        if h < 3 or w < 3:
            return d
        width = 2.0 * float(cv2.distanceTransform(np.pad(m, 1).astype(np.uint8), cv2.DIST_L2, 3).max())
        reach = int(np.ceil(cfg.extend_reach * width))
        runs = {"left": m[:, 0], "right": m[:, -1], "top": m[0], "bottom": m[-1]}
        at_border = {"left": ox == 0, "right": ox + w >= W, "top": oy == 0, "bottom": oy + h >= H}
        # a cut end meets the side over about a body width; a flank lying along it, over much more
        sides = [k for k, v in runs.items()
                 if max(3, 0.6 * width) <= int(v.sum()) <= 1.6 * width and not at_border[k]]
        if not sides or reach < 2:
            return d
        win = _darkness_window(grey, d, reach + 8, 7, min_body_px=1)
        if win is None:
            return d
        (X0, Y0), big, dark, level = win
        bx, by = ox - X0, oy - Y0
        allowed = big.copy()
        for k in sides:                      # the strip past that side, over the run's extent (+ reach)
            idx = np.flatnonzero(runs[k])
            if k in ("left", "right"):
                r0, r1 = max(by + idx[0] - reach, 0), by + idx[-1] + reach + 1
                c0, c1 = (max(bx - reach, 0), bx) if k == "left" else (bx + w, bx + w + reach)
            else:
                c0, c1 = max(bx + idx[0] - reach, 0), bx + idx[-1] + reach + 1
                r0, r1 = (max(by - reach, 0), by) if k == "top" else (by + h, by + h + reach)
            allowed[r0:r1, c0:c1] = True
        cand = ((dark >= 0.5 * level) & allowed) | big
        n, lab = cv2.connectedComponents(cand.view(np.uint8), connectivity=8)
        hits = np.bincount(lab[big], minlength=n)
        hits[0] = 0
        new = lab == int(np.argmax(hits))   # the main piece (measured: keeping stray pieces of the network's
                                            # mask too made one more target `fragmented`, 114 vs 115 located)
        if cfg.extend_corridor:
            new = self._corridor(big, new, reach)
        if int(new.sum()) <= int(big.sum()):
            return d
        # the growth stops at the strip's far edge or runs on into the larva's end shadow: cut it
        # back where the body's rim ends, with a round cap (the `nir` masks' shadow trim)
        new, _ = trim_cast_shadow(new, dark)
        return dict(d, mask=new, offset=(X0, Y0), extended=sides)

    @staticmethod
    def _corridor(big: NDArray[np.bool_], new: NDArray[np.bool_], reach: int) -> NDArray[np.bool_]:
        """The growth kept where it continues the body: within its half width (+1.5 px) of the axis
        carried straight on past each end of the network mask's body path, up to `reach` beyond it."""
        sp = strike_point(big)
        path = sp.path_xy
        if path is None or len(path) < 3 or not np.isfinite(sp.body_width_px):
            return big
        ok = big | end_corridor(big.shape, path, 0.5 * float(sp.body_width_px), reach)
        grown = new & ok
        n_lab, lab = cv2.connectedComponents(grown.view(np.uint8), connectivity=8)
        hits = np.bincount(lab[big], minlength=n_lab)
        hits[0] = 0
        return lab == int(np.argmax(hits))

    def _merge(self, dets: list[dict]) -> list[dict]:
        """One detection per larva: uncut before cut, then by score; overlapping ones are absorbed."""
        order = sorted(dets, key=lambda d: (d["cut"], -d["score"]))
        kept: list[dict] = []
        for d in order:
            absorbed = False
            for k in kept:
                inter = _overlap(k, d)
                if k["cut"] and d["cut"]:
                    # two pieces of one long body seen by overlapping tiles: compare them where both
                    # tiles see, not over the whole pieces
                    same = inter > 0 and inter >= self.config.merge_overlap * min(
                        _area_in(k, _common(k["crop"], d["crop"])), _area_in(d, _common(k["crop"], d["crop"])))
                    if same:
                        _union_into(k, d)
                else:
                    same = inter >= self.config.merge_overlap * min(k["mask"].sum(), d["mask"].sum())
                if same:
                    absorbed = True
                    break
            if not absorbed:
                kept.append(dict(d))
        return kept

    def _refine(self, grey: NDArray[np.uint8], d: dict) -> dict:
        """The mask re-cut on the image: darker than half the body's level, near the network's mask."""
        cfg = self.config
        r = cfg.refine_reach_px
        win = _darkness_window(grey, d, r + 8, r + 8, min_body_px=10)
        if win is None:
            return d
        (X0, Y0), big, dark, level = win
        big = big.view(np.uint8)
        near = cv2.dilate(big, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) > 0
        cand = ((dark >= cfg.refine_fraction * level) & near).astype(np.uint8)
        n, lab = cv2.connectedComponents(cand, connectivity=8)
        if n <= 1:
            return d
        hits = np.bincount(lab[big > 0], minlength=n)
        hits[0] = 0
        new = lab == int(np.argmax(hits))
        ff = np.pad(new.astype(np.uint8), 1)
        cv2.floodFill(ff, None, (0, 0), 2)
        new = ff[1:-1, 1:-1] != 2
        inter = float((new & (big > 0)).sum())
        iou = inter / max(float((new | (big > 0)).sum()), 1.0)
        if iou < cfg.refine_min_iou:
            return d
        return dict(d, mask=new, offset=(X0, Y0), refined=True)


def _pack(grey: NDArray[np.uint8], crops: NDArray, multiple: int, gap: int, width: int):
    """Pack crops into a canvas filled with the bright-leaf grey level, `gap` pixels between them.

    Bottom-left skyline packing (tallest first), tried at canvas widths of
    3/4, 1, 5/4, 3/2 and 2 times `width` (each at least the widest crop plus
    its gaps); the canvas with the least area wins, since the
    network's cost grows with its input's area. Returns the top-left canvas
    position of each crop and the canvas, whose sides are multiples of
    `multiple`.
    """
    sizes = [(int(c[2] - c[0]), int(c[3] - c[1])) for c in crops]
    w_min = max(w for w, _ in sizes) + 2 * gap
    widths = sorted({-(-max(k * width // 4, w_min) // multiple) * multiple for k in (3, 4, 5, 6, 8)})
    best = None
    for Wc in widths:
        places, Hc = _skyline(sizes, Wc, gap)
        Hc = -(-Hc // multiple) * multiple
        if best is None or Hc * Wc < best[0]:
            best = (Hc * Wc, Wc, Hc, places)
    _, Wc, Hc, places = best
    leaf = int(np.percentile(grey[::8, ::8], 90))
    canvas = np.full((Hc, Wc), leaf, np.uint8)
    for c, (px, py) in zip(crops, places):
        x0, y0, x1, y1 = (int(v) for v in c)
        canvas[py:py + y1 - y0, px:px + x1 - x0] = grey[y0:y1, x0:x1]
    return places, canvas


def _skyline(sizes: list[tuple[int, int]], width: int, gap: int) -> tuple[list[tuple[int, int]], int]:
    """Bottom-left skyline placement of ``(w, h)`` boxes in a strip `width` wide.

    Each box takes ``w + gap`` by ``h + gap`` (its gap to the right and
    below), and the strip starts `gap` in from the left and top, so boxes
    keep `gap` from each other and from every side. Returns the top-left of
    each box and the strip's height.

    >>> _skyline([(10, 10), (10, 5), (10, 5)], 32, 2)
    ([(2, 2), (14, 2), (14, 9)], 16)
    """
    sky = [[gap, width, gap]]                       # segments [x0, x1) at height y, left to right
    places: list[tuple[int, int]] = [(0, 0)] * len(sizes)
    for i in sorted(range(len(sizes)), key=lambda k: (-sizes[k][1], -sizes[k][0])):
        ww, hh = sizes[i][0] + gap, sizes[i][1] + gap
        pick = None
        for j in range(len(sky)):
            x = sky[j][0]
            if x + ww > width:
                break
            y, k = sky[j][2], j
            while sky[k][1] < x + ww:
                k += 1
                y = max(y, sky[k][2])
            if pick is None or y < pick[1]:
                pick = (x, y)
        x, y = pick
        places[i] = (x, y)
        new = []
        for s in sky:                                # cut [x, x + ww) out, then put the box's top in
            if s[1] <= x or s[0] >= x + ww:
                new.append(s)
                continue
            if s[0] < x:
                new.append([s[0], x, s[2]])
            if s[1] > x + ww:
                new.append([x + ww, s[1], s[2]])
        new.append([x, x + ww, y + hh])
        new.sort()
        sky = [new[0]]
        for s in new[1:]:                            # join level neighbours
            if s[2] == sky[-1][2] and s[0] == sky[-1][1]:
                sky[-1][1] = s[1]
            else:
                sky.append(s)
    return places, max(s[2] for s in sky)


def _overlap(a: dict, b: dict) -> float:
    """Pixels shared by two detections (masks with offsets)."""
    (ax, ay), (bx, by) = a["offset"], b["offset"]
    ah, aw = a["mask"].shape
    bh, bw = b["mask"].shape
    x0, y0, x1, y1 = max(ax, bx), max(ay, by), min(ax + aw, bx + bw), min(ay + ah, by + bh)
    if x1 <= x0 or y1 <= y0:
        return 0.0
    return float((a["mask"][y0 - ay:y1 - ay, x0 - ax:x1 - ax] & b["mask"][y0 - by:y1 - by, x0 - bx:x1 - bx]).sum())


def _common(a, b) -> tuple[int, int, int, int]:
    """Intersection of two ``x0, y0, x1, y1`` rectangles (possibly empty)."""
    return max(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), min(a[3], b[3])


def _area_in(d: dict, rect) -> float:
    """Mask pixels of detection `d` inside `rect`."""
    ox, oy = d["offset"]
    h, w = d["mask"].shape
    x0, y0, x1, y1 = max(rect[0], ox), max(rect[1], oy), min(rect[2], ox + w), min(rect[3], oy + h)
    if x1 <= x0 or y1 <= y0:
        return 0.0
    return float(d["mask"][y0 - oy:y1 - oy, x0 - ox:x1 - ox].sum())


def _union_into(a: dict, b: dict) -> None:
    """Grow detection `a` to the union of both masks (two crops each saw part of one larva)."""
    (ax, ay), (bx, by) = a["offset"], b["offset"]
    ah, aw = a["mask"].shape
    bh, bw = b["mask"].shape
    x0, y0 = min(ax, bx), min(ay, by)
    x1, y1 = max(ax + aw, bx + bw), max(ay + ah, by + bh)
    m = np.zeros((y1 - y0, x1 - x0), bool)
    m[ay - y0:ay - y0 + ah, ax - x0:ax - x0 + aw] |= a["mask"]
    m[by - y0:by - y0 + bh, bx - x0:bx - x0 + bw] |= b["mask"]
    a.update(mask=m, offset=(x0, y0), score=max(a["score"], b["score"]))


def body_texture(grey: NDArray[np.uint8], d: dict) -> float:
    """Banded texture of a detection: fine-scale grey spread inside its body over the leaf level.

    The standard deviation of the smoothed image (sigma 1 px) minus its
    sigma-3 blur, over the mask's core (more than 2 px in from its edge),
    divided by the leaf level around it (`_darkness_window`'s ring). A
    larva's segments and the bright rims of its folds keep it up; a dark
    vein or a smooth shadow is flat (the `nir` segmenter's texture cue).
    Returns nan where the mask has no core or no leaf around it, or where
    `_darkness_window` finds no body darker than its leaf (the floor then
    keeps the detection).
    """
    win = _darkness_window(grey, d, 16, 7, min_body_px=1)
    if win is None:
        return float("nan")
    (X0, Y0), big, dark, _ = win
    core = cv2.distanceTransform(np.pad(big, 1).view(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1] > 2.0
    if int(np.count_nonzero(core)) <= 10:
        return float("nan")
    s = 1.0 - dark                        # the smoothed image over the leaf level
    return float(np.std(s[core] - cv2.GaussianBlur(s, (0, 0), 3.0)[core]))


def _darkness_window(grey: NDArray[np.uint8], d: dict, pad: int, ring_px: int, *, min_body_px: int):
    """`ends.darkness_window` of a detection dict (its ``mask`` and ``offset``)."""
    return darkness_window(grey, d["mask"], d["offset"], pad, ring_px, min_body_px=min_body_px)
