"""Training a pestloc Mask R-CNN on crops (``pestloc train``); needs the ``torch`` extra.

The model trains on fixed-size crops (``ModelConfig.crop_px``, 256 px) cut at
full resolution from the training images, one centred on each
ground-truth larva (jittered by up to a quarter crop) and the others (most of
them: 2350 of 2727 in the shipped recipe) on the dark proposals that inference
will also crop around (`pestloc.learn.crops`; without
the core rescue of big faint regions, which came after the shipped model, so
that its recipe, with ``--torchvision-roi-align``, gives the same weights), so
the network sees the shadows, veins, frass and holes it must reject. Each crop
is cut 1.5 times larger, augmented (`pestloc.learn.augment`: rotation, scale,
flips, brightness, contrast, noise) and centre-cropped, so rotations leave no
empty corners. An instance counts in a crop when at least 30 % of it (and 30
pixels) is inside.

With ``copy_paste`` a share of the larva-centred crops, and ``paste_proposal_share``
of the crops around proposals (by default the same share), also get larvae pasted
in (`pestloc.learn.copy_paste`), before the augmentation.

One *epoch* visits every crop centre of the training set once. After each
epoch (every ``val_every`` epochs, and the last) the whole inference path
(`MaskRcnnSegmenter` with the torch model) runs on the validation images and
COCO mask AP is computed with pycocotools; the validated checkpoint with the
best AP50 is kept as ``best.pt`` beside ``last.pt`` and the log
``train_log.jsonl``. With ``ema`` a moving average of the weights
(`pestloc.learn.ema`) is validated too and written as ``last_ema.pt``, a
checkpoint that `pestloc export` takes like any other.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..errors import InputError
from .augment import AugmentConfig, augment
from .copy_paste import Donor, PasteConfig, check_share, donors_from, paste_larvae
from .crops import ProposalConfig, layout_crops, propose
from .data import CocoDataset, boxes_from_masks
from .ema import WeightAverage, average_history, check_decay
from .model import ModelConfig, TorchRunner, build_model, checkpoint_dict, load_checkpoint
from .roi_pool import set_separable

OPTIMIZERS = ("sgd", "adamw")


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation settings; the defaults are the reference paper's (SGD, lr 0.001, momentum 0.9, batch 1)."""

    epochs: int = 10
    batch_size: int = 1
    optimizer: str = "sgd"
    lr: float = 0.001
    momentum: float = 0.9
    weight_decay: float = 1e-4
    warmup_iters: int = 100
    min_lr_fraction: float = 0.05        # cosine decay down to this share of lr
    seed: int = 0
    threads: int = 0                     # torch threads (0: torch's default)
    val_images: int = 0                  # validate on at most this many images (0: all)
    val_every: int = 1                   # validate after every this many epochs, and after the last
    max_iters: int = 0                   # stop early after this many iterations (0: no limit)
    augment: bool = True                 # off: crops as they are (overfitting checks)
    rescue_proposals: bool = False       # sample proposal crops with the core rescue of big faint regions
                                         # too, as inference proposes (off: the shipped model's sampling)
    separable_roi_align: bool = True     # RoIAlign as matrix products in training (learn/roi_pool.py): same
                                         # values, a faster backward; off: torchvision's CPU kernel
    copy_paste: float = 0.0              # share of crops that get larvae pasted in (learn/copy_paste.py);
                                         # 0: none, and the crops of earlier recipes draw for draw
    paste_proposal_share: float | None = None  # share of the crops around proposals that get a paste;
                                         # None: `copy_paste`, 0: they stay pure negatives
    ema: float = 0.0                     # decay of a moving average of the weights (learn/ema.py), written
                                         # as last_ema.pt and validated beside the weights; 0: none

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ValueError(f"`optimizer` must be one of {OPTIMIZERS}, got {self.optimizer!r}")
        for name in ("epochs", "batch_size", "val_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"`{name}` must be an integer >= 1, got {v!r}")
        if not self.lr > 0:
            raise ValueError(f"`lr` must be > 0, got {self.lr}")
        check_share("copy_paste", self.copy_paste)
        if self.paste_proposal_share is not None:
            check_share("paste_proposal_share", self.paste_proposal_share)
        check_decay(self.ema)
        if (self.copy_paste > 0 or self.paste_proposal_share) and not self.augment:
            raise ValueError("`copy_paste` is an augmentation: it needs `augment` on")


class CropSampler:
    """Crop centres of a dataset and augmented training crops around them."""

    def __init__(self, dataset: CocoDataset, model_cfg: ModelConfig, *, proposals: ProposalConfig | None = None,
                 augment_cfg: AugmentConfig | None = None, copy_paste: float = 0.0,
                 paste_cfg: PasteConfig | None = None, paste_proposal_share: float | None = None) -> None:
        self.cfg = model_cfg
        self.augment_cfg = augment_cfg or AugmentConfig()
        check_share("copy_paste", copy_paste)
        self.copy_paste = float(copy_paste)
        if paste_proposal_share is not None:
            check_share("paste_proposal_share", paste_proposal_share)
        # the share of pasted crops by kind: [around a proposal, centred on a larva]
        self.paste_share = (float(copy_paste if paste_proposal_share is None else paste_proposal_share),
                            self.copy_paste)
        self.paste_cfg = paste_cfg or PasteConfig()
        self.donors: list[Donor] = []
        self.images, self.masks, centres, kinds = [], [], [], []
        # Without the proposals' core rescue unless asked (`TrainConfig.rescue_proposals`): the shipped
        # model was sampled before it existed, and its recipe (with torchvision's RoIAlign) gives the
        # same weights bit for bit on the same kind of CPU.
        # Inference, and so the validation after each epoch, proposes with it (docs/maskrcnn.md).
        prop = proposals or ProposalConfig(rescue_cores=False)
        for i, s in enumerate(dataset.samples):
            img = s.load_image()
            grey = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            self.images.append(grey)      # inference sees grey too (copied into 3 channels if need be)
            m = s.masks()
            self.masks.append(m)
            if max(self.paste_share) > 0:
                self.donors.extend(donors_from(grey, m))
            for b in boxes_from_masks(m):
                centres.append((i, (b[0] + b[2]) / 2, (b[1] + b[3]) / 2))
                kinds.append(1)
            for c in layout_crops(propose(grey, prop), (s.width, s.height)):
                centres.append((i, (c[0] + c[2]) / 2, (c[1] + c[3]) / 2))
                kinds.append(0)
        if not centres:
            raise InputError("the training set has no larva and no proposal to crop around")
        self.centres = np.array(centres, np.float64)
        self.kinds = np.array(kinds)

    def __len__(self) -> int:
        return len(self.centres)

    def crop(self, k: int, rng: np.random.Generator) -> tuple[torch.Tensor, dict]:
        """Augmented crop number `k` (a jittered centre) and its torchvision target."""
        S = self.cfg.crop_px
        B = int(round(1.5 * S)) // 2 * 2
        i, cx, cy = self.centres[k]
        img, masks = self.images[int(i)], self.masks[int(i)]
        H, W = img.shape[:2]
        if self.kinds[k] == 1:
            cx, cy = cx + rng.uniform(-S / 4, S / 4), cy + rng.uniform(-S / 4, S / 4)
        x0 = int(np.clip(round(cx - B / 2), 0, max(W - B, 0)))
        y0 = int(np.clip(round(cy - B / 2), 0, max(H - B, 0)))
        patch = img[y0:y0 + B, x0:x0 + B]
        m = masks[:, y0:y0 + B, x0:x0 + B]
        ph, pw = B - patch.shape[0], B - patch.shape[1]
        if ph or pw:  # image smaller than a crop
            patch = cv2.copyMakeBorder(patch, 0, ph, 0, pw, cv2.BORDER_REFLECT_101)
            m = np.pad(m, ((0, 0), (0, ph), (0, pw)))
        m = m[m.any(axis=(1, 2))]
        o = (B - S) // 2
        # a share of 0 draws nothing: those crops are cut as without copy-paste (a proposal crop stays a
        # pure negative)
        share = self.paste_share[int(self.kinds[k])]
        if share > 0 and self.donors and rng.random() < share:
            patch, m = paste_larvae(patch, m, self.donors, rng, self.paste_cfg, centre_box=(o, o, o + S, o + S))
            m = m[m.any(axis=(1, 2))]
        patch, m = augment(patch, m, rng, self.augment_cfg)
        area_big = m.sum(axis=(1, 2))
        patch, m = patch[o:o + S, o:o + S], m[:, o:o + S, o:o + S]
        area = m.sum(axis=(1, 2))
        m = m[(area >= 30) & (area >= 0.3 * area_big)]
        x = torch.from_numpy(np.ascontiguousarray(patch)).float().div_(255.0)[None]
        x = x.expand(self.cfg.in_channels, -1, -1).contiguous()
        boxes = boxes_from_masks(m) if len(m) else np.zeros((0, 4), np.float32)
        target = {"boxes": torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4),
                  "labels": torch.ones(len(m), dtype=torch.int64),
                  "masks": torch.from_numpy(np.ascontiguousarray(m, dtype=np.uint8))}
        return x, target


def _lr_at(it: int, total: int, cfg: TrainConfig) -> float:
    if it < cfg.warmup_iters:
        return cfg.lr * (0.1 + 0.9 * it / max(cfg.warmup_iters, 1))
    t = (it - cfg.warmup_iters) / max(total - cfg.warmup_iters, 1)
    return cfg.lr * (cfg.min_lr_fraction + (1 - cfg.min_lr_fraction) * 0.5 * (1 + math.cos(math.pi * min(t, 1.0))))


def load_initial_weights(model, path: str | Path) -> dict:
    """Start from a local state dict: a pestloc checkpoint, a torchvision Mask R-CNN or an ImageNet ResNet50.

    Tensors whose name and shape fit are copied; the others (the class-specific
    predictors of a COCO model, say) stay random. Returns counts for the log.
    """
    try:
        sd = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise InputError(f"weights file {path} does not exist") from None
    except Exception as e:
        raise InputError(f"cannot read weights file {path}: {type(e).__name__}") from None
    if isinstance(sd, dict) and sd.get("format") == "pestloc-maskrcnn":
        sd = sd["state_dict"]
    if not isinstance(sd, dict):
        raise InputError(f"{path} does not hold a state dict")
    own = model.state_dict()
    if not any(k in own for k in sd) and any(("backbone.body." + k) in own for k in sd):
        sd = {"backbone.body." + k: v for k, v in sd.items()}   # an ImageNet classifier's weights
    fit = {k: v for k, v in sd.items() if k in own and getattr(v, "shape", None) == own[k].shape}
    if not fit:
        raise InputError(f"no tensor of {path} fits this model's architecture")
    model.load_state_dict(fit, strict=False)
    return {"loaded": len(fit), "skipped": len(sd) - len(fit), "model_tensors": len(own)}


def validate(model, cfg: ModelConfig, dataset: CocoDataset, *, max_images: int = 0,
             thresholds: tuple[float, ...] = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9), **segmenter_kw) -> dict:
    """COCO mask AP/AP50/AP75 and P/R/F1 at IoU 0.5 of the whole crop-based inference path.

    AP is computed over every detection scoring >= 0.05 (COCO practice);
    precision, recall and F1 at each score threshold in `thresholds`
    (``by_threshold``); the top-level ``F1`` is the best of them, and
    ``score_threshold`` the threshold that gives it.
    """
    from dataclasses import replace

    from ..segmentation.maskrcnn import MaskRcnnConfig, MaskRcnnSegmenter
    from .metrics import coco_mask_metrics

    low = replace(cfg, export_score_threshold=min(cfg.export_score_threshold, 0.05))
    seg = MaskRcnnSegmenter(runner=TorchRunner(model, low), in_channels=cfg.in_channels,
                            config=MaskRcnnConfig(score_threshold=0.05), **segmenter_kw)
    ds = dataset if not max_images or len(dataset) <= max_images else dataset.subset(range(max_images))
    dets = [seg.segment(s.load_image()) for s in ds.samples]
    out = coco_mask_metrics(ds, dets)
    by = {}
    for t in thresholds:
        r = coco_mask_metrics(ds, [[d for d in ds_ if d.score >= t] for ds_ in dets], ap=False)
        by[f"{t:.2f}"] = {k: r[k] for k in ("precision", "recall", "F1", "tp", "fp", "fn", "mean_iou")}
    best = max(by, key=lambda k: by[k]["F1"])
    out.update({k: by[best][k] for k in ("precision", "recall", "F1", "tp", "fp", "fn", "mean_iou")})
    out["score_threshold"] = float(best)
    out["by_threshold"] = by
    return out


def train(train_set: CocoDataset, val_set: CocoDataset | None, out_dir: str | Path, *,
          model_cfg: ModelConfig = ModelConfig(), train_cfg: TrainConfig = TrainConfig(),
          weights: str | Path | None = None, resume: str | Path | None = None,
          trainable_backbone_layers: int = 5, progress: bool = True, log=print) -> dict:
    """Train, validate after every ``val_every`` epochs and the last, write ``last.pt``, ``best.pt`` and
    ``train_log.jsonl`` into `out_dir`.

    Returns the summary written as ``train_summary.json``.
    """
    from ..progress import progress_bar

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if train_cfg.threads:
        torch.set_num_threads(train_cfg.threads)
    torch.manual_seed(train_cfg.seed)
    rng = np.random.default_rng(train_cfg.seed)
    t_start = time.perf_counter()
    start_it, best, history = 0, -1.0, []
    if resume is not None:
        model, model_cfg, ck = load_checkpoint(resume)
        if "ema_decay" in ck:
            raise InputError(f"{resume} holds a weight average (last_ema.pt), which is for export: "
                             "resume from the run's last.pt")
        start_it, best, history = int(ck.get("iteration", 0)), float(ck.get("best_ap50", -1.0)), ck.get("history", [])
        rng = np.random.default_rng([train_cfg.seed, start_it])
    else:
        model = build_model(model_cfg, trainable_backbone_layers=trainable_backbone_layers)
        ck = None
    set_separable(model, train_cfg.separable_roi_align)
    init = load_initial_weights(model, weights) if weights is not None and resume is None else None
    ema = None
    if train_cfg.ema > 0:
        ema = WeightAverage(model, train_cfg.ema)
        if ck is not None and "ema" in ck:
            ema.load_state_dict(ck["ema"])
        elif ck is not None:
            log("the checkpoint holds no weight average: it starts from the resumed weights")
    elif ck is not None and "ema" in ck:
        log("the checkpoint holds a weight average; without `ema` it is not carried on")
    sampler = CropSampler(train_set, model_cfg, proposals=ProposalConfig(rescue_cores=train_cfg.rescue_proposals),
                          augment_cfg=None if train_cfg.augment else AugmentConfig.identity(),
                          copy_paste=train_cfg.copy_paste,
                          paste_proposal_share=train_cfg.paste_proposal_share)
    per_epoch = int(math.ceil(len(sampler) / train_cfg.batch_size))
    total = per_epoch * train_cfg.epochs
    if train_cfg.max_iters:
        total = min(total, train_cfg.max_iters)
    params = [p for p in model.parameters() if p.requires_grad]
    if train_cfg.optimizer == "sgd":
        opt = torch.optim.SGD(params, lr=train_cfg.lr, momentum=train_cfg.momentum, weight_decay=train_cfg.weight_decay)
    else:
        opt = torch.optim.AdamW(params, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
    if ck is not None and "optimizer" in ck:
        opt.load_state_dict(ck["optimizer"])
    log_path = out / "train_log.jsonl"
    meta = {"model": model_cfg.to_dict(), "train": asdict(train_cfg), "train_images": len(train_set),
            "val_images": 0 if val_set is None else len(val_set), "crop_centres": len(sampler),
            "paste_donors": len(sampler.donors),
            "iterations": total, "initial_weights": None if weights is None else str(weights), "init": init,
            "torch": torch.__version__, "threads": torch.get_num_threads()}
    with log_path.open("a") as fh:
        fh.write(json.dumps({"event": "start", "at_iteration": start_it, **meta}) + "\n")
    model.train()
    it = start_it
    running: dict[str, float] = {}
    order = rng.permutation(len(sampler))
    with progress_bar("training", total - start_it, enabled=progress) as advance:
        while it < total:
            epoch = it // per_epoch
            pos = (it % per_epoch) * train_cfg.batch_size
            if pos == 0 and it != start_it:
                order = rng.permutation(len(sampler))
            idx = [order[(pos + j) % len(order)] for j in range(train_cfg.batch_size)]
            batch = [sampler.crop(int(k), rng) for k in idx]
            for g in opt.param_groups:
                g["lr"] = _lr_at(it, total, train_cfg)
            losses = model([b[0] for b in batch], [b[1] for b in batch])
            loss = sum(losses.values())
            if not torch.isfinite(loss):
                raise RuntimeError(f"training diverged at iteration {it} (loss {float(loss)}); lower --lr")
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 10.0)
            opt.step()
            if ema is not None:
                ema.update(model)
            for k, v in losses.items():
                x = float(v.detach())
                running[k] = 0.9 * running.get(k, x) + 0.1 * x
            it += 1
            advance()
            if it % 50 == 0:
                with log_path.open("a") as fh:
                    fh.write(json.dumps({"event": "iter", "iteration": it, "epoch": epoch, "lr": opt.param_groups[0]["lr"],
                                         "loss": sum(running.values()), **running,
                                         "elapsed_s": time.perf_counter() - t_start}) + "\n")
            if it % per_epoch == 0 or it == total:
                rec = {"event": "epoch", "epoch": epoch + 1, "iteration": it, "elapsed_s": time.perf_counter() - t_start,
                       "loss": sum(running.values())}
                if val_set is not None and len(val_set) and ((epoch + 1) % train_cfg.val_every == 0 or it == total):
                    model.eval()
                    rec["val"] = validate(model, model_cfg, val_set, max_images=train_cfg.val_images)
                    if ema is not None:
                        rec["val_ema"] = validate(ema.average, model_cfg, val_set, max_images=train_cfg.val_images)
                    model.train()
                history.append(rec)
                with log_path.open("a") as fh:
                    fh.write(json.dumps(rec) + "\n")
                ap50 = rec.get("val", {}).get("AP50")
                ap50 = -1.0 if ap50 is None else ap50          # a validation set without larvae has no AP
                extra = {} if ema is None else {"ema": ema.state_dict()}
                state = checkpoint_dict(model, model_cfg, iteration=it, best_ap50=max(best, ap50),
                                        history=history, optimizer=opt.state_dict(), train=asdict(train_cfg),
                                        trainable_backbone_layers=trainable_backbone_layers, **extra)
                torch.save(state, out / "last.pt")
                if ema is not None:
                    torch.save(checkpoint_dict(ema.average, model_cfg, iteration=it, history=average_history(history),
                                               train=asdict(train_cfg), ema_decay=ema.decay, ema_steps=ema.steps,
                                               trainable_backbone_layers=trainable_backbone_layers),
                               out / "last_ema.pt")
                if ap50 >= best:        # before the first validation (ap50 -1) best.pt is the latest
                    best = ap50
                    torch.save(state, out / "best.pt")
                v, ve = rec.get("val") or {}, rec.get("val_ema") or {}
                log(f"epoch {epoch + 1}: loss {rec['loss']:.3f}"
                    + (f", val AP {v['AP']:.3f} AP50 {v['AP50']:.3f}" if v.get("AP") is not None else "")
                    + (f", F1 {v['F1']:.3f}" if v else "")
                    + (f"; average: AP {ve['AP']:.3f} AP50 {ve['AP50']:.3f}" if ve.get("AP") is not None else "")
                    + (f", F1 {ve['F1']:.3f}" if ve else ""))
    summary = {**meta, "wall_s": time.perf_counter() - t_start, "best_ap50": best, "history": history}
    (out / "train_summary.json").write_text(json.dumps(summary, indent=1))
    return summary
