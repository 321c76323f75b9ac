"""A learned edge refiner: a small fully convolutional net re-decides each mask's rim on the image.

A Mask R-CNN mask is 56x56 cells stretched over its box: along a diagonal
body 150 px long a cell spans almost three pixels, so the rim is off by a
pixel in many places (measured on held-out generator scenes: mean mask IoU
0.90 with the true masks; about 200 wrong pixels per larva of 2100, two
thirds of them within a pixel of the true edge). Re-cutting at half the
body's darkness (`MaskRcnnConfig.refine`) takes in the blur and the larva's
own cast shadow. This refiner learns where the edge is from the image and
the mask together:

- input, in a window `PAD_PX` around the mask: the image's darkness relative
  to the leaf around the mask, divided by the body's own darkness level (leaf
  about 0, body about 1, whatever the light), and the mask (+1 in, -1 out);
- output: a logit per pixel; only pixels within `BAND_PX` of the mask's rim
  may change, and the piece that overlaps the input mask most is kept (a
  mask in several pieces is left alone); a result that overlaps the
  input less than `MIN_AGREEMENT` (IoU) is not an edge correction, and the
  input stays.

The network is trained by `pestloc train-refiner` (`pestloc.learn.edge_refine`,
torch) on a segmenter's own masks over annotated images, and runs here with
ONNX Runtime (no torch). `refine_inputs` builds the input for both.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..io import open_onnx
from ..types import Instance

REACH_PX = 8         # the net's receptive radius: 3x3 kernels with dilations 1, 2, 4, 1
PAD_PX = 10          # window margin around a mask: at least REACH_PX + the band
BAND_PX = 2          # pixels this close to the mask's rim may change (2 beat 1, 3 and 4 on validation)
RING_PX = 8          # the leaf level is read in a ring this wide around the mask
MIN_AGREEMENT = 0.7  # a refined mask must overlap its input this much (IoU), else the input stays
DEFAULT_REFINER = Path(__file__).resolve().parent.parent / "data" / "edge_refiner.onnx"


def refine_inputs(grey: NDArray[np.uint8], inst: Instance, *, pad_px: int = PAD_PX, band_px: int = BAND_PX):
    """The refiner's input for one instance, in a window around its mask.

    Parameters
    ----------
    grey : (H, W) ndarray of uint8
        The image the mask was found in.
    inst : Instance
        The mask to refine.
    pad_px, band_px : int
        The window's margin around the mask (at least `REACH_PX` + `band_px`);
        how close to its rim a pixel may change.

    Returns
    -------
    tuple or None
        ``((X0, Y0), x, band, mask)``: the window's offset in the image; ``x``,
        ``(2, h, w)`` float32 (relative darkness over the body's level,
        clipped to [-2, 3]; the mask as +1 / -1); ``band``, ``(h, w)`` bool,
        the pixels within `band_px` of the rim; ``mask``, the input mask in
        the window. None when the mask is empty, the ring around it is too
        small or the leaf is black, or the body is no darker than the leaf.
    """
    m = inst.mask
    if not m.any():
        return None
    pad_px = max(pad_px, REACH_PX + band_px)
    ox, oy = inst.offset_xy
    H, W = grey.shape
    X0, Y0 = max(ox - pad_px, 0), max(oy - pad_px, 0)
    X1, Y1 = min(ox + m.shape[1] + pad_px, W), min(oy + m.shape[0] + pad_px, H)
    g = grey[Y0:Y1, X0:X1].astype(np.float32)
    big = np.zeros(g.shape, np.uint8)
    big[oy - Y0:oy - Y0 + m.shape[0], ox - X0:ox - X0 + m.shape[1]] = m
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * RING_PX + 1, 2 * RING_PX + 1))
    ring = (cv2.dilate(big, disc) > 0) & (big == 0)
    if ring.sum() < 10:
        return None
    leaf = float(np.percentile(cv2.GaussianBlur(g, (0, 0), 1.0)[ring], 75))
    if leaf <= 1:
        return None
    dark = (leaf - g) / leaf
    level = float(np.percentile(dark[big > 0], 75))
    if level <= 0.05:
        return None
    x = np.empty((2,) + g.shape, np.float32)
    x[0] = np.clip(dark / level, -2.0, 3.0)
    x[1] = 2.0 * big - 1.0
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * band_px + 1, 2 * band_px + 1))
    band = (cv2.dilate(big, k) > 0) & ~(cv2.erode(big, k, borderType=cv2.BORDER_REPLICATE) > 0)
    return (X0, Y0), x, band, big > 0


def apply_logits(logit: NDArray[np.float32], band: NDArray[np.bool_], mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The refined window mask: the input off the band, the net's sign on it, one piece kept.

    The piece kept is the 8-connected component overlapping `mask` most;
    when nothing overlaps (the net emptied it), `mask` itself is returned.
    `mask` is one piece (`EdgeRefiner.refine` leaves masks of several
    pieces alone); a neck narrower than the band may still be cut, and the
    smaller side is then dropped.
    """
    new = np.where(band, logit > 0, mask)
    n, lab = cv2.connectedComponents(new.astype(np.uint8), connectivity=8)
    if n <= 1:
        return mask
    hits = np.bincount(lab[mask], minlength=n)
    hits[0] = 0
    if hits.max() == 0:
        return mask
    return lab == int(np.argmax(hits))


class EdgeRefiner:
    """Runs an exported edge refiner (``pestloc train-refiner``) with ONNX Runtime on the CPU.

    Parameters
    ----------
    path : path, optional
        The ``.onnx`` file; default: the one shipped with pestloc (trained on
        the shipped Mask R-CNN's masks over generator scenes).
    threads : int, optional
        ONNX Runtime intra-op threads.
    min_agreement : float
        A refined mask whose IoU with the input is below this is dropped and
        the input kept: a big change is not an edge correction (measured: the
        net cutting a crossing pair's mask at a neck).
    """

    def __init__(self, path: str | Path | None = None, *, threads: int | None = None,
                 min_agreement: float = MIN_AGREEMENT) -> None:
        if not 0 <= min_agreement < 1:
            raise ValueError(f"`min_agreement` must be in [0, 1), got {min_agreement}")
        self.min_agreement = float(min_agreement)
        path = Path(path) if path is not None else DEFAULT_REFINER
        self.session, meta = open_onnx(path, what="edge refiner", needed_by="the edge refiner", threads=threads)
        if meta.get("pestloc_kind") != "edge_refiner":
            raise InputError(f"{path} is not a pestloc edge refiner (made by `pestloc train-refiner`)")
        self.info = json.loads(meta.get("pestloc_info", "{}"))
        self.band_px = int(self.info.get("band_px", BAND_PX))
        self.pad_px = int(self.info.get("pad_px", PAD_PX))
        self.path = path
        self._input = self.session.get_inputs()[0].name

    def logits(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        """Per-pixel logits ``(h, w)`` of one input ``(2, h, w)`` from `refine_inputs`.

        The input is padded by `REACH_PX` as in training (darkness 0, mask -1:
        outside the window is leaf), so a window cut by the image's edge sees
        what the net was trained on, not the network's own zero padding.
        """
        r = REACH_PX
        xp = np.empty((1, 2, x.shape[1] + 2 * r, x.shape[2] + 2 * r), np.float32)
        xp[0, 0], xp[0, 1] = 0.0, -1.0
        xp[0, :, r:-r, r:-r] = x
        return self.session.run(None, {self._input: xp})[0][0, 0, r:-r, r:-r]

    def refine(self, grey: NDArray[np.uint8], inst: Instance) -> Instance:
        """`inst` with its rim re-decided.

        Unchanged where `refine_inputs` gives None, where the mask is in
        several pieces (a larva cut by a leaf edge: keeping one piece, or
        joining them, would hide the ``fragmented`` flag that stops a shot at
        the visible piece's middle), and where the result overlaps the input
        less than `min_agreement`.
        """
        if cv2.connectedComponents(inst.mask.astype(np.uint8), connectivity=8)[0] > 2:
            return inst
        prep = refine_inputs(grey, inst, band_px=self.band_px, pad_px=self.pad_px)
        if prep is None:
            return inst
        (X0, Y0), x, band, mask = prep
        new = apply_logits(self.logits(x), band, mask)
        if (new & mask).sum() < self.min_agreement * (new | mask).sum():
            return inst
        return _cropped(new, (X0, Y0), inst)

    def __call__(self, grey: NDArray[np.uint8], instances: list[Instance]) -> list[Instance]:
        """Every instance refined; no refined mask takes a pixel that it did not hold and another one holds.

        A pixel gained by refinement is dropped when it lies in another
        instance's input mask or was gained by another refinement too:
        otherwise the masks of two touching larvae could each grow by up to
        the band into the other's body, and the shared pixels would flag
        both `overlapping`. A refined mask that this leaves in several pieces
        keeps the one overlapping its input most.
        """
        out = [self.refine(grey, t) for t in instances]
        if len(instances) > 1:
            refined = [i for i, (new, old) in enumerate(zip(out, instances)) if new is not old]
            out = [_off_others(out[i], i, instances, [out[j] for j in refined if j != i]) if i in refined
                   else out[i] for i in range(len(out))]
        return out


def _cropped(mask: NDArray[np.bool_], offset_xy, source: Instance) -> Instance:
    """`mask` (placed at `offset_xy`) cut to its box, as the refinement of `source`."""
    ys, xs = np.nonzero(mask)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    return Instance(mask[y0:y1, x0:x1].copy(), (int(offset_xy[0] + x0), int(offset_xy[1] + y0)),
                    source.score, source.label, unrefined=source)


def _off_others(new: Instance, i: int, inputs: list[Instance], refined: list[Instance]) -> Instance:
    """`new` (the refinement of ``inputs[i]``) without the pixels it gained inside the other inputs' masks
    or the other `refined` masks; of several pieces, the one overlapping ``inputs[i]`` most."""
    X0, Y0 = new.offset_xy
    h, w = new.mask.shape
    taken = np.zeros((h, w), bool)
    for other in [t for j, t in enumerate(inputs) if j != i] + list(refined):
        taken |= other.in_window(X0, Y0, h, w)
    if not (taken & new.mask).any():
        return new
    own = inputs[i]
    mine = own.in_window(X0, Y0, h, w)
    keep = new.mask & ~(taken & ~mine)
    if not keep.any():
        return own
    n, lab = cv2.connectedComponents(keep.view(np.uint8), connectivity=8)
    if n > 2:
        best = 1 + int(np.argmax(np.bincount(lab[mine], minlength=n)[1:]))
        keep = lab == best
    return _cropped(keep, (X0, Y0), own)
