"""``pestloc train``: train a Mask R-CNN larva segmenter on COCO data (needs the ``torch`` extra)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..errors import InputError


def register(app: typer.Typer) -> None:
    app.command("train")(train)


def _need_torch() -> None:
    try:
        import torch  # noqa: F401
        import torchvision  # noqa: F401
    except ImportError:
        raise InputError("pestloc train needs PyTorch: pip install 'pestloc[torch]'") from None


def coco_path(data: Path, what: str = "training data") -> Path:
    """A COCO file, or a folder holding ``coco_left.json`` (``pestloc synth``) or ``train.json``."""
    if data.is_dir():
        for name in ("coco_left.json", "train.json", "coco.json"):
            if (data / name).is_file():
                return data / name
        raise InputError(f"{data} holds no coco_left.json, train.json or coco.json")
    if not data.is_file():
        raise InputError(f"{what} not found: {data}")
    return data


def train(
    data: Path = typer.Argument(..., help="COCO instances JSON, or a `pestloc synth` folder (coco_left.json)."),
    out: Path = typer.Option(..., "--out", help="Output folder: last.pt, best.pt, train_log.jsonl, train_summary.json "
                                                "(and last_ema.pt with --ema)."),
    val: Path = typer.Option(None, "--val", help="Validation COCO file or folder (default: split DATA by source)."),
    val_fraction: float = typer.Option(0.2, "--val-fraction", help="Share of DATA's source images for validation."),
    backbone: str = typer.Option("lite", "--backbone", help="lite (crops, CPU) or resnet50 (the reference's)."),
    epochs: int = typer.Option(10, "--epochs", help="Passes over the training crop centres."),
    batch_size: int = typer.Option(1, "--batch-size", help="Crops per iteration (reference: 1)."),
    optimizer: str = typer.Option("sgd", "--optimizer", help="sgd (reference) or adamw."),
    lr: float = typer.Option(0.001, "--lr", help="Peak learning rate (reference: 0.001)."),
    momentum: float = typer.Option(0.9, "--momentum", help="SGD momentum (reference: 0.9)."),
    weights: Path = typer.Option(None, "--weights", help="Local state dict to start from (pestloc checkpoint, "
                                                         "torchvision Mask R-CNN or ImageNet ResNet50)."),
    trainable_layers: int = typer.Option(None, "--trainable-layers",
                                         help="resnet50: trainable stages 0-5 (default 3 with --weights, else 5)."),
    resume: Path = typer.Option(None, "--resume", help="Continue from a last.pt checkpoint."),
    seed: int = typer.Option(0, "--seed", help="Seed of the split, the crop order and the augmentation."),
    threads: int = typer.Option(0, "--threads", help="Torch threads (0: torch's default)."),
    max_iters: int = typer.Option(0, "--max-iters", help="Stop after this many iterations (0: no limit)."),
    val_images: int = typer.Option(0, "--val-images", help="Validate on at most this many images (0: all)."),
    val_every: int = typer.Option(1, "--val-every", help="Validate after every N epochs and after the last "
                                                          "(validation does not change the weights)."),
    rescue_proposals: bool = typer.Option(False, "--rescue-proposals/--no-rescue-proposals",
                                          help="Also sample crops around the dark cores of big faint regions "
                                               "(soil, leaf-edge shadows), as inference proposes; off: the "
                                               "shipped model's sampling."),
    separable_roi_align: bool = typer.Option(True, "--separable-roi-align/--torchvision-roi-align",
                                             help="RoIAlign in training as matrix products (same values, "
                                                  "a faster backward pass on a CPU) or torchvision's kernel."),
    copy_paste: float = typer.Option(0.0, "--copy-paste", help="Share of the training crops that get 1-2 "
                                                                "training larvae pasted in, mostly across a "
                                                                "larva (0: none)."),
    paste_proposal_share: float = typer.Option(None, "--paste-proposal-share",
                                               help="Share of the crops around proposals (the network's "
                                                    "negatives) that get larvae pasted in; default: "
                                                    "--copy-paste's share, 0: they stay pure negatives."),
    larva_crops_only: bool = typer.Option(False, "--paste-larva-crops-only",
                                          help="Same as --paste-proposal-share 0."),
    ema: float = typer.Option(0.0, "--ema", help="Also keep a moving average of the weights with this decay "
                                                  "(0.999: the last 1000 steps, once past a ramp that keeps the "
                                                  "first 9000 averaged over their last tenth), validated beside "
                                                  "them and written as last_ema.pt for export (0: off)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Train the crop-based Mask R-CNN; validation mask AP after every epoch (or every --val-every)."""
    _need_torch()
    from ..learn.data import load_coco, split_by_source
    from ..learn.model import BACKBONES, ModelConfig
    from ..learn.train import OPTIMIZERS, TrainConfig
    from ..learn.train import train as run_training

    if backbone not in BACKBONES:
        raise InputError(f"--backbone must be one of {list(BACKBONES)}, got {backbone!r}")
    if optimizer not in OPTIMIZERS:
        raise InputError(f"--optimizer must be one of {list(OPTIMIZERS)}, got {optimizer!r}")
    if epochs < 1 or batch_size < 1 or val_every < 1 or not lr > 0:
        raise InputError("--epochs, --batch-size and --val-every must be >= 1 and --lr > 0")
    if not 0.0 <= copy_paste <= 1.0:
        raise InputError(f"--copy-paste must be in [0, 1], got {copy_paste}")
    if larva_crops_only:
        if paste_proposal_share not in (None, 0.0):
            raise InputError("--paste-larva-crops-only means --paste-proposal-share 0: give one of them")
        paste_proposal_share = 0.0
    if paste_proposal_share is not None and not 0.0 <= paste_proposal_share <= 1.0:
        raise InputError(f"--paste-proposal-share must be in [0, 1], got {paste_proposal_share}")
    if not 0.0 <= ema < 1.0:
        raise InputError(f"--ema must be in [0, 1) (0: off), got {ema}")
    if trainable_layers is not None and not 0 <= trainable_layers <= 5:
        raise InputError(f"--trainable-layers must be in 0..5, got {trainable_layers}")
    ds = load_coco(coco_path(data))
    if val is not None:
        train_set, val_set = ds, load_coco(coco_path(val, "validation data"))
    else:
        if not 0 < val_fraction < 1:
            raise InputError(f"--val-fraction must be in (0, 1), got {val_fraction}")
        train_set, val_set = split_by_source(ds, val_fraction, seed=seed)
    model_cfg = ModelConfig() if backbone == "lite" else ModelConfig.reference()
    tl = trainable_layers if trainable_layers is not None else (3 if weights is not None else 5)
    cfg = TrainConfig(epochs=epochs, batch_size=batch_size, optimizer=optimizer, lr=lr, momentum=momentum,
                      seed=seed, threads=threads, max_iters=max_iters, val_images=val_images,
                      val_every=val_every,
                      rescue_proposals=rescue_proposals, separable_roi_align=separable_roi_align,
                      copy_paste=copy_paste, paste_proposal_share=paste_proposal_share, ema=ema)
    typer.echo(f"training on {len(train_set)} images ({train_set.n_instances} larvae), "
               f"validating on {len(val_set)}; writing {out}")
    summary = run_training(train_set, val_set, out, model_cfg=model_cfg, train_cfg=cfg, weights=weights,
                           resume=resume, trainable_backbone_layers=tl, progress=progress, log=typer.echo)
    last = summary["history"][-1] if summary["history"] else {}
    report = {"wall_s": round(summary["wall_s"], 1), "best_ap50": summary["best_ap50"], "last_val": last.get("val")}
    if "val_ema" in last:
        report["last_val_ema"] = last["val_ema"]
    typer.echo(json.dumps(report, indent=1))
