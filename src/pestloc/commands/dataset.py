"""``pestloc dataset``: prepare Mask R-CNN training data (LabelMe -> COCO, merge, split, info).

``split`` writes ``train.json`` and ``val.json`` whose ``file_name`` entries
are relative to the output folder (absolute only where no relative path
exists, e.g. another drive), so the files load with the default image root.
"""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import typer

from ..errors import InputError
from ..learn.data import CocoDataset, labelme_to_coco, load_coco, merge_datasets, split_by_source, write_coco

log = logging.getLogger(__name__)

dataset_app = typer.Typer(no_args_is_help=True, add_completion=False,
                          help="Prepare training data for the learned segmenter: LabelMe -> COCO, merge, split, info.")


def register(app: typer.Typer) -> None:
    app.add_typer(dataset_app, name="dataset")


@dataset_app.command("labelme2coco")
def labelme2coco(
    folder: Path = typer.Argument(..., help="Folder of LabelMe JSON files (searched recursively)."),
    out: Path = typer.Option(..., "--out", help="COCO JSON to write."),
    label: str = typer.Option("larva", "--label", help="LabelMe label to keep (case-insensitive)."),
) -> None:
    """Convert LabelMe polygons/rectangles into one COCO instance-segmentation file."""
    coco = labelme_to_coco(folder, label=label, out=out)
    skipped = coco["info"].get("skipped_shapes", {})
    msg = f"wrote {out}: {len(coco['images'])} images, {len(coco['annotations'])} instances of {label!r}"
    if skipped:
        msg += "; skipped " + ", ".join(f"{n} {t}" for t, n in skipped.items()) + " shapes"
    typer.echo(msg)


@dataset_app.command("split")
def split(
    coco_json: Path = typer.Argument(..., help="COCO JSON to split."),
    out_dir: Path = typer.Option(..., "--out-dir", help="Folder for train.json and val.json (created)."),
    val: float = typer.Option(0.2, "--val", help="Share of images in val, in (0, 1)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the source shuffle."),
) -> None:
    """Split by source (scene folder / image stem without augmentation suffix): no source on both sides."""
    if not 0.0 < val < 1.0:
        raise InputError(f"--val must be in (0, 1), got {val}")
    ds = load_coco(coco_json)
    train, valid = split_by_source(ds, val_fraction=val, seed=seed)
    for name, part in (("train", train), ("val", valid)):
        write_coco(part.to_coco(image_root=out_dir), out_dir / f"{name}.json")
        typer.echo(f"{name}: {len(part)} images, {part.n_instances} instances, {len(part.sources)} sources "
                   f"-> {out_dir / (name + '.json')}")
    if not len(valid):
        typer.echo("warning: only one source, val is empty", err=True)


@dataset_app.command("merge")
def merge(
    inputs: list[Path] = typer.Argument(..., help="COCO JSON files, or folders holding coco_left.json, train.json "
                                                  "or coco.json (as `pestloc train` takes them)."),
    out: Path = typer.Option(..., "--out", help="COCO JSON to write (file names relative to its folder)."),
) -> None:
    """Join several COCO files into one, e.g. `default` and `hard` generator sets; scenes keep their own groups."""
    from .train import coco_path

    paths = [coco_path(p, "COCO file") for p in inputs]
    seen: dict[Path, Path] = {}
    for p, given in zip(paths, inputs):
        r = p.resolve()
        if r in seen:
            raise InputError(f"{given}: the same COCO file as {seen[r]} (each scene would be in two split groups)")
        seen[r] = given
    names: list[str] = []
    for p in paths:                               # the folder's name, made unique
        base = p.parent.name or "d"
        name, k = base, 1
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    sets = [load_coco(p) for p in paths]
    cats = sorted({ds.category_name for ds in sets})
    if len(cats) > 1:
        typer.echo(f"warning: categories {cats} joined as {sets[0].category_name!r}", err=True)
    merged = merge_datasets(sets, names=names)
    write_coco(merged.to_coco(image_root=out.parent), out)
    typer.echo(f"wrote {out}: {len(merged)} images, {merged.n_instances} instances, {len(merged.sources)} sources "
               f"from {len(paths)} files")


def mask_size_px(mask: np.ndarray) -> tuple[float, float]:
    """``(width_px, length_px)`` of one mask: largest inscribed disc diameter, long side of the min-area rectangle.

    >>> m = np.zeros((20, 40), bool); m[5:10, 3:33] = True
    >>> mask_size_px(m)
    (5.0, 30.0)
    """
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        return 0.0, 0.0
    crop = np.pad(mask[rows.min():rows.max() + 1, cols.min():cols.max() + 1], 1).astype(np.uint8)
    dist = cv2.distanceTransform(crop, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    width = max(1.0, 2.0 * float(dist.max()) - 1.0)
    pts = np.column_stack([cols, rows]).astype(np.float32)
    (_, _), (w, h), _ = cv2.minAreaRect(pts)
    return round(width, 2), round(float(max(w, h)) + 1.0, 2)


def _stats(ds: CocoDataset) -> dict[str, float]:
    widths, lengths, areas = [], [], []
    for s in ds.samples:
        for m in s.masks():
            w, ln = mask_size_px(m)
            widths.append(w)
            lengths.append(ln)
            areas.append(float(m.sum()))
    med = (lambda v: float(np.median(v)) if v else float("nan"))
    return {"width": med(widths), "length": med(lengths), "area": med(areas),
            "width_min": min(widths, default=float("nan")), "width_max": max(widths, default=float("nan")),
            "length_min": min(lengths, default=float("nan")), "length_max": max(lengths, default=float("nan"))}


@dataset_app.command("info")
def info(coco_json: Path = typer.Argument(..., help="COCO JSON to summarise.")) -> None:
    """Print images, instances, sources and mask sizes (px) of a COCO file."""
    from rich.console import Console
    from rich.table import Table

    ds = load_coco(coco_json)
    st = _stats(ds)
    sizes = sorted({(s.width, s.height) for s in ds.samples})
    t = Table(title=f"dataset {coco_json}", title_justify="left")
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_row("category", ds.category_name)
    t.add_row("images", str(len(ds)))
    t.add_row("instances", str(ds.n_instances))
    t.add_row("images without instances", str(sum(1 for s in ds.samples if not s.annotations)))
    t.add_row("sources", str(len(ds.sources)))
    t.add_row("image sizes (W x H)", ", ".join(f"{w}x{h}" for w, h in sizes[:4]) + (" ..." if len(sizes) > 4 else ""))
    t.add_row("median mask width (px)", f"{st['width']:.1f}  [{st['width_min']:.1f}, {st['width_max']:.1f}]")
    t.add_row("median mask length (px)", f"{st['length']:.1f}  [{st['length_min']:.1f}, {st['length_max']:.1f}]")
    t.add_row("median mask area (px)", f"{st['area']:.0f}")
    Console().print(t)
