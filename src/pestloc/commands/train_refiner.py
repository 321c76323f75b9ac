"""``pestloc train-refiner``: train the `maskrcnn` segmenter's learned edge refiner on annotated images."""

from __future__ import annotations

import datetime
import json
import platform
import time
from pathlib import Path

import typer

from ..errors import InputError
from ..progress import progress_bar


def register(app: typer.Typer) -> None:
    app.command("train-refiner")(train_refiner_cmd)


def train_refiner_cmd(
    data: list[Path] = typer.Argument(..., help="COCO instance files or `pestloc synth` folders, best images the "
                                                "Mask R-CNN model was not trained on."),
    out: Path = typer.Option(..., "--out", help="The refiner .onnx to write (for `pestloc locate --edge-refiner`)."),
    model: Path = typer.Option(None, "--model", help="The Mask R-CNN .onnx whose masks are refined; default: the "
                                                     "shipped one."),
    calib: Path = typer.Option(None, "--calib", help="Calibration of the camera that took DATA (its focal length); "
                                                     "default: the generator's rig, fx 2500 px."),
    depth_range_mm: tuple[float, float] = typer.Option((400.0, 600.0), "--depth-range-mm", help="NEAR FAR, mm."),
    iterations: int = typer.Option(3000, "--iterations", help="Training steps of --batch-size patches."),
    batch_size: int = typer.Option(32, "--batch-size"),
    band_px: int = typer.Option(2, "--band-px", help="How close to a mask's rim (px) a pixel may change."),
    lr: float = typer.Option(3e-3, "--lr", help="Adam's learning rate (cosine decay to 0)."),
    seed: int = typer.Option(0, "--seed"),
    threads: int = typer.Option(None, "--threads", help="torch and ONNX Runtime threads."),
) -> None:
    """Train a small convolutional net that re-decides each Mask R-CNN mask's rim on the image (docs/maskrcnn.md)."""
    from ..io import read_calibration
    from ..learn.data import load_coco, merge_datasets
    from ..learn.edge_refine import RefinerTrainConfig, collect_windows, export_refiner, train_refiner
    from ..segmentation.base import ScaleHint
    from ..segmentation.maskrcnn import MaskRcnnConfig, MaskRcnnSegmenter
    from .train import coco_path

    if not 1 <= band_px <= 6:
        raise InputError(f"--band-px must be 1..6, got {band_px}")
    if not 0 < depth_range_mm[0] < depth_range_mm[1]:
        raise InputError(f"--depth-range-mm must be NEAR FAR with 0 < NEAR < FAR, got {depth_range_mm}")
    if out.suffix.lower() != ".onnx":
        raise InputError(f"--out must name an .onnx file, got {out}")
    if out.is_dir() or not out.parent.is_dir():
        raise InputError(f"cannot write {out}: " + ("it is a folder" if out.is_dir() else "no such folder"))
    try:
        cfg = RefinerTrainConfig(iterations=iterations, batch_size=batch_size, lr=lr, seed=seed, threads=threads)
    except ValueError as e:
        raise InputError(str(e)) from None
    try:
        import torch  # noqa: F401
    except ImportError:  # pragma: no cover - depends on the install
        raise InputError("training needs torch: pip install 'pestloc[torch]'") from None
    sets = [load_coco(coco_path(d)) for d in data]
    ds = sets[0] if len(sets) == 1 else merge_datasets(sets, names=[f"d{k}" for k in range(len(sets))])
    if not ds.n_instances:
        raise InputError("the data holds no annotated larva")
    fx = read_calibration(calib).left.fx if calib is not None else 2500.0
    seg = MaskRcnnSegmenter(model, config=MaskRcnnConfig(edge_refiner=None),
                            scale=ScaleHint(fx, tuple(depth_range_mm)), threads=threads)
    t0 = time.perf_counter()
    with progress_bar("masks", len(ds)) as advance:
        windows = collect_windows(ds.samples, seg.segment, band_px=band_px, progress=advance)
    collect_s = time.perf_counter() - t0
    typer.echo(f"{len(windows)} masks matched to a true larva in {len(ds)} images ({collect_s:.0f} s)", err=True)
    with progress_bar("training", cfg.iterations) as advance:
        net, log = train_refiner(windows, cfg, progress=lambda i, loss: advance())
    log.update(mask_model=str(model) if model else "shipped", data=[str(d) for d in data], collect_s=round(collect_s, 1),
               created=datetime.datetime.now().isoformat(timespec="seconds"), machine=platform.processor() or platform.machine())
    export_refiner(net, out, log)
    out.with_suffix(".json").write_text(json.dumps(log, indent=2) + "\n")
    typer.echo(f"trained on {log['windows']} masks ({log['band_pixels']} rim pixels) in {log['seconds']:.0f} s, "
               f"final loss {log['loss']:.4f} -> {out}", err=True)
