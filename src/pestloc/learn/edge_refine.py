"""Training the edge refiner (`pestloc.segmentation.edge_refiner`) on a segmenter's own masks.

1. `collect_windows`: the segmenter runs on each annotated image; each
   output mask matched to a true one (mask IoU at least `min_iou`) gives a
   window: the refiner's input (`refine_inputs`), its rim band and the true
   mask there. Masks of images the segmenter was trained on are better than
   on new images, so train the refiner on images the segmenter did not see.
2. `train_refiner`: patches centred on band pixels, binary cross-entropy
   over the band only (the rest is never changed), Adam; seeded.
3. `export_refiner`: ONNX with free height and width, its settings and
   training summary in the metadata (`pestloc_kind` = ``edge_refiner``).

Needs torch (the ``torch`` extra); inference does not.
"""

from __future__ import annotations

import json
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from ..segmentation.edge_refiner import BAND_PX, PAD_PX, REACH_PX, refine_inputs
from ..segmentation.nir import check_image
from ..types import Instance


@dataclass(frozen=True)
class RefinerTrainConfig:
    """Settings of `train_refiner`."""

    iterations: int = 3000
    batch_size: int = 32
    patch_px: int = 48
    channels: int = 16
    lr: float = 3e-3
    seed: int = 0
    threads: int | None = None

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.batch_size < 1:
            raise ValueError("`iterations` and `batch_size` must be at least 1")
        if self.patch_px < 2 * REACH_PX + 8:
            raise ValueError(f"`patch_px` must be at least {2 * REACH_PX + 8}")
        if not (self.lr > 0 and np.isfinite(self.lr)):
            raise ValueError(f"`lr` must be positive, got {self.lr}")
        if self.seed < 0:
            raise ValueError(f"`seed` must be >= 0, got {self.seed}")
        if self.threads is not None and self.threads < 1:
            raise ValueError(f"`threads` must be at least 1, got {self.threads}")


def collect_windows(samples: Iterable, segment: Callable[[NDArray[np.uint8]], list[Instance]], *,
                    min_iou: float = 0.5, band_px: int = BAND_PX, progress=None) -> list[dict]:
    """Training windows from annotated images.

    Parameters
    ----------
    samples : iterable of `pestloc.learn.data.Sample`
        Annotated images (their masks are the truth).
    segment : callable
        Image ``(H, W)`` uint8 -> instances (e.g. a `MaskRcnnSegmenter`'s ``segment``).
    min_iou : float
        An output mask is used when its best true mask overlaps it this much.
    band_px : int
        The rim band's half width (`refine_inputs`); the refiner is trained and run with one value.
    progress : callable, optional
        Called once per image.

    Returns
    -------
    list of dict
        ``x`` (2, h, w) float32, ``band`` (h, w) bool, ``target`` (h, w) bool,
        ``iou`` (the input mask's IoU with the truth), ``band_px``.
    """
    out = []
    for s in samples:
        grey = check_image(s.load_image())
        truth = s.masks()
        for inst in segment(grey):
            prep = refine_inputs(grey, inst, band_px=band_px)
            if prep is None or not len(truth):
                continue
            (X0, Y0), x, band, mask = prep
            h, w = mask.shape
            tw = truth[:, Y0:Y0 + h, X0:X0 + w]
            inter = (tw & mask).sum(axis=(1, 2))
            union = truth.sum(axis=(1, 2)) - tw.sum(axis=(1, 2)) + (tw | mask).sum(axis=(1, 2))
            iou = inter / np.maximum(union, 1)
            k = int(np.argmax(iou))
            if iou[k] >= min_iou:
                out.append({"x": x, "band": band, "target": tw[k].copy(), "iou": float(iou[k]), "band_px": band_px})
        if progress is not None:
            progress()
    return out


def _net(channels: int):
    import torch.nn as nn

    class RefinerNet(nn.Module):
        """Four 3x3 convolutions (dilations 1, 2, 4, 1), a 1x1 head, plus a learned share of the input mask."""

        def __init__(self) -> None:
            super().__init__()
            c = channels
            self.body = nn.Sequential(
                nn.Conv2d(2, c, 3, padding=1), nn.ReLU(),
                nn.Conv2d(c, c, 3, padding=2, dilation=2), nn.ReLU(),
                nn.Conv2d(c, c, 3, padding=4, dilation=4), nn.ReLU(),
                nn.Conv2d(c, c, 3, padding=1), nn.ReLU(),
                nn.Conv2d(c, 1, 1))
            self.prior = nn.Conv2d(1, 1, 1)          # the input mask's own vote
            nn.init.constant_(self.prior.weight, 2.0)
            nn.init.zeros_(self.prior.bias)

        def forward(self, x):
            return self.body(x) + self.prior(x[:, 1:2])

    return RefinerNet()


def _patches(windows: list[dict], centres: NDArray, patch: int):
    """Stack ``patch`` x ``patch`` crops of the windows around ``centres`` ((window, row, col) rows)."""
    half = patch // 2
    xs = np.zeros((len(centres), 2, patch, patch), np.float32)
    xs[:, 1] = -1.0
    ys = np.zeros((len(centres), 1, patch, patch), np.float32)
    ws = np.zeros((len(centres), 1, patch, patch), np.float32)
    for i, (k, r, c) in enumerate(centres):
        win = windows[k]
        h, w = win["band"].shape
        r0, c0 = r - half, c - half
        a0, b0 = max(r0, 0), max(c0, 0)
        a1, b1 = min(r0 + patch, h), min(c0 + patch, w)
        pr, pc = a0 - r0, b0 - c0
        xs[i, :, pr:pr + a1 - a0, pc:pc + b1 - b0] = win["x"][:, a0:a1, b0:b1]
        ys[i, 0, pr:pr + a1 - a0, pc:pc + b1 - b0] = win["target"][a0:a1, b0:b1]
        ws[i, 0, pr:pr + a1 - a0, pc:pc + b1 - b0] = win["band"][a0:a1, b0:b1]
    # the border the net sees padded is not scored
    ws[:, :, :REACH_PX], ws[:, :, -REACH_PX:], ws[:, :, :, :REACH_PX], ws[:, :, :, -REACH_PX:] = 0, 0, 0, 0
    return xs, ys, ws


def train_refiner(windows: list[dict], config: RefinerTrainConfig | None = None, *, progress=None):
    """Fit the refiner net on `collect_windows` output.

    Returns
    -------
    (model, log)
        The torch module (eval mode) and a dict: ``config``, ``windows``,
        ``band_px`` (the windows' band setting), ``band_pixels``, ``loss`` (mean of the last tenth of the iterations),
        ``seconds``.
    """
    import torch

    cfg = config or RefinerTrainConfig()
    if not windows:
        raise InputError("no training windows: the segmenter found no mask matching a true one")
    bands = {int(w.get("band_px", BAND_PX)) for w in windows}
    if len(bands) != 1:
        raise ValueError(f"the windows mix band widths {sorted(bands)}")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    centres = np.concatenate([np.column_stack([np.full(len(r), k), r, c])
                              for k, w in enumerate(windows) for r, c in [np.nonzero(w["band"])]])
    model = _net(cfg.channels)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, cfg.iterations)
    losses = []
    t0 = time.perf_counter()
    model.train()
    for it in range(cfg.iterations):
        pick = centres[rng.integers(0, len(centres), cfg.batch_size)]
        xs, ys, ws = (torch.from_numpy(a) for a in _patches(windows, pick, cfg.patch_px))
        if rng.random() < 0.5:                      # the light's direction is not learned: mirror
            xs, ys, ws = xs.flip(-1), ys.flip(-1), ws.flip(-1)
        loss = (torch.nn.functional.binary_cross_entropy_with_logits(model(xs), ys, reduction="none") * ws).sum()
        loss = loss / ws.sum().clamp(min=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress(it, losses[-1])
    model.eval()
    tail = losses[-max(len(losses) // 10, 1):]
    band_px = bands.pop()
    log = {"config": asdict(cfg), "windows": len(windows), "band_px": band_px, "band_pixels": int(len(centres)),
           "loss": float(np.mean(tail)), "seconds": round(time.perf_counter() - t0, 1),
           "pad_px": max(PAD_PX, REACH_PX + band_px)}
    return model, log


def export_refiner(model, out: str | Path, info: dict | None = None, *, opset: int = 17) -> Path:
    """Write the refiner as ONNX (input ``x`` (1, 2, H, W), output ``logit`` (1, 1, H, W))."""
    import onnx
    import torch

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    dummy = torch.zeros(1, 2, 64, 48)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model, (dummy,), str(out), opset_version=opset, input_names=["x"],
                          output_names=["logit"], dynamo=False,
                          dynamic_axes={"x": {2: "height", 3: "width"}, "logit": {2: "height", 3: "width"}})
    m = onnx.load(str(out))
    for key, value in (("pestloc_kind", "edge_refiner"), ("pestloc_info", json.dumps(info or {}, default=str))):
        prop = m.metadata_props.add()
        prop.key, prop.value = key, value
    onnx.save(m, str(out))
    return out
