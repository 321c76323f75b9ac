"""ONNX export of a trained pestloc Mask R-CNN (``pestloc export``), and the torch/ONNX agreement check.

The exported graph is `ExportWrapper`: one crop ``(1, C, H, W)`` float32 in
0..255 (H, W multiples of 32, dynamic) to ``boxes``, ``scores`` and the
low-resolution ``masks`` of up to ``max_detections`` larvae. The model's
`ModelConfig` and its training summary travel in the ONNX metadata
(``pestloc_config``, ``pestloc_info``), so the segmenter needs nothing else.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

from ..errors import InputError
from .model import ExportWrapper, TorchRunner, load_checkpoint


def tracing_samples(cfg, n: int = 4):
    """Network inputs ``(1, C, 384, 512)`` float32 cut from generated scenes with larvae (easy preset).

    The exporter traces the network on an example, and torchvision's
    detection graph only exports correctly when that example yields
    detections, so it must show larvae.
    """
    from ..synthetic import PRESETS, make_scene

    for seed in range(n):
        sc = make_scene(PRESETS["easy"], roi=(1200, 800, 512, 384), rng=np.random.default_rng([11, seed]),
                        n_larvae=3, right=False)
        yield np.broadcast_to(sc.left.astype(np.float32), (1, cfg.in_channels) + sc.left.shape).copy()


def export_onnx(checkpoint: str | Path, out: str | Path, *, opset: int = 17, info: dict | None = None,
                sample: np.ndarray | None = None) -> Path:
    """Write the ONNX model of a ``pestloc train`` checkpoint; returns its path.

    `sample`, a ``(1, C, H, W)`` float32 network input (default: the first
    of `tracing_samples` that gives a detection), must give at least one
    detection; otherwise an `InputError` says so (a model that detects
    nothing cannot be traced).
    """
    import onnx

    model, cfg, ck = load_checkpoint(checkpoint)
    model.eval()
    wrapper = ExportWrapper(model, cfg).eval()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    dummy = None
    for cand in ([sample] if sample is not None else tracing_samples(cfg)):
        x = torch.from_numpy(np.ascontiguousarray(cand, np.float32))
        with torch.no_grad():
            if len(wrapper(x)[1]):
                dummy = x
                break
    if dummy is None:
        raise InputError(f"{checkpoint}: the model detects nothing on the tracing sample, so its detection "
                         "graph cannot be exported (train longer, or pass a sample image with larvae)")
    with warnings.catch_warnings():  # the TorchScript-based exporter's deprecation and tracer warnings
        warnings.simplefilter("ignore")
        torch.onnx.export(wrapper, (dummy,), str(out), opset_version=opset, input_names=["image"],
                          output_names=["boxes", "scores", "masks"], dynamo=False,
                          dynamic_axes={"image": {2: "height", 3: "width"}, "boxes": {0: "n"},
                                        "scores": {0: "n"}, "masks": {0: "n"}})
    m = onnx.load(str(out))
    # the latest validated epoch (with `--val-every`, an interrupted run may end on one without)
    last_val = next((h["val"] for h in reversed(ck.get("history") or []) if h.get("val")), {})
    summary = {"iteration": ck.get("iteration"), "best_ap50": ck.get("best_ap50"),
               "score_threshold": last_val.get("score_threshold"), "val": last_val,
               "train": ck.get("train"), "history": ck.get("history", [])[-1:], **(info or {})}
    for key, value in (("pestloc_config", cfg.to_dict()), ("pestloc_info", summary)):
        prop = m.metadata_props.add()
        prop.key, prop.value = key, json.dumps(value, default=str)
    onnx.save(m, str(out))
    return out


def mask_iou_pairs(a: list, b: list) -> list[float]:
    """Best mask IoU of each instance of `a` among those of `b` (full-image placement)."""
    return [max((ia.iou(ib) for ib in b), default=0.0) for ia in a]


def compare_torch_onnx(checkpoint: str | Path, onnx_path: str | Path, images: list[np.ndarray], **segmenter_kw) -> dict:
    """Run the same crop-based segmenter with the torch model and with ONNX Runtime on `images`.

    Returns the number of detections of each and the per-detection mask IoU
    of the torch detections against the ONNX ones (min, mean).
    """
    from ..segmentation.maskrcnn import MaskRcnnSegmenter

    model, cfg, _ = load_checkpoint(checkpoint)
    model.eval()
    seg_o = MaskRcnnSegmenter(onnx_path, **segmenter_kw)
    kw = dict(segmenter_kw, config=seg_o.config)   # the same thresholds (the ONNX file's own) for both
    seg_t = MaskRcnnSegmenter(runner=TorchRunner(model, cfg), in_channels=cfg.in_channels, **kw)
    ious, n_t, n_o = [], 0, 0
    for img in images:
        dt, do = seg_t.segment(img), seg_o.segment(img)
        n_t, n_o = n_t + len(dt), n_o + len(do)
        ious.extend(mask_iou_pairs(dt, do))
        ious.extend(mask_iou_pairs(do, dt))
    if not ious:
        raise InputError("no detection on the check images: nothing to compare")
    return {"torch_detections": n_t, "onnx_detections": n_o, "min_iou": float(min(ious)),
            "mean_iou": float(np.mean(ious))}
