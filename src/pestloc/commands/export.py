"""``pestloc export``: write the ONNX model of a trained checkpoint (needs the ``torch`` extra)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..errors import InputError


def register(app: typer.Typer) -> None:
    app.command("export")(export)


def export(
    checkpoint: Path = typer.Argument(..., help="A best.pt or last.pt written by `pestloc train`."),
    out: Path = typer.Option(..., "--out", help="ONNX file to write."),
    check: Path = typer.Option(None, "--check", help="COCO file or `pestloc synth` folder: compare torch and "
                                                     "ONNX Runtime detections on its images."),
    check_images: int = typer.Option(10, "--check-images", help="Images of --check to use."),
) -> None:
    """Export to ONNX for the `maskrcnn` segmenter (ONNX Runtime, no torch at inference)."""
    try:
        import onnx  # noqa: F401
        import torch  # noqa: F401
    except ImportError:
        raise InputError("pestloc export needs PyTorch and onnx: pip install 'pestloc[torch]'") from None
    from ..learn.export import compare_torch_onnx, export_onnx

    if not checkpoint.is_file():
        raise InputError(f"checkpoint not found: {checkpoint}")
    path = export_onnx(checkpoint, out)
    typer.echo(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    if check is not None:
        from ..learn.data import load_coco
        from .train import coco_path

        ds = load_coco(coco_path(check))
        imgs = [s.load_image() for s in ds.samples[:max(check_images, 1)]]
        typer.echo(json.dumps(compare_torch_onnx(checkpoint, path, imgs), indent=1))
