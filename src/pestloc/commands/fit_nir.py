"""``pestloc fit-nir``: fit the `nir` segmenter's learned acceptance to labelled images."""

from __future__ import annotations

import datetime
import sys
from pathlib import Path

import numpy as np
import typer

from ..errors import InputError
from ..progress import progress_bar


def register(app: typer.Typer) -> None:
    app.command("fit-nir")(fit_nir)


def _counts(accept, labels, larva, n_gt: int) -> dict:
    """Detection counts, one to one: a second accepted candidate on the same larva is a false positive.

    ``larva`` holds a unique id of each candidate's best true larva (over all images).
    """
    hits = accept & labels
    tp = len(np.unique(larva[hits]))
    fp = int(np.sum(accept)) - tp
    fn = n_gt - tp
    return dict(tp=tp, fp=fp, fn=fn, precision=tp / max(tp + fp, 1), recall=tp / max(n_gt, 1),
                f1=2 * tp / max(2 * tp + fp + fn, 1))


def fit_nir(
    data: list[Path] = typer.Argument(..., help="COCO instance files or `pestloc synth` folders (images with no "
                                                "annotation are empty frames: negatives)."),
    out: Path = typer.Option(..., "--out", help="Model JSON to write (for `pestloc locate --nir-acceptance`)."),
    calib: Path = typer.Option(None, "--calib", help="Calibration of the camera that took DATA (its focal length); "
                                                     "default: the generator's rig, fx 2500 px."),
    depth_range_mm: tuple[float, float] = typer.Option(
        (400.0, 600.0), "--depth-range-mm",
        help="NEAR FAR, mm, of DATA's camera; sizes are read in mm at its middle: locate with the same range."),
    threshold: float = typer.Option(0.7, "--threshold", help="Larva probability at which the model accepts "
                                                             "a candidate (stored in the model)."),
    lam: float = typer.Option(3e-4, "--lam", help="L2 weight of the coefficients."),
    degree: int = typer.Option(2, "--degree", help="1: the features; 2: also their pairwise products."),
    folds: int = typer.Option(5, "--folds", help="Cross-validation folds over source images (0: none; at most "
                                                 "one per source image)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the fold split."),
) -> None:
    """Fit which `nir` candidates are larvae (a logistic regression) and report it against the hand-set rule."""
    from ..io import read_calibration
    from ..learn.data import load_coco, merge_datasets
    from ..segmentation.acceptance import candidate_rows, cross_validate, fit_acceptance
    from ..segmentation.base import ScaleHint
    from ..segmentation.nir import NirConfig, NirSegmenter
    from .train import coco_path

    if not 0 < threshold < 1:
        raise InputError(f"--threshold must be in (0, 1), got {threshold}")
    if not lam > 0:
        raise InputError(f"--lam must be > 0, got {lam}")
    if degree not in (1, 2):
        raise InputError(f"--degree must be 1 or 2, got {degree}")
    if not 0 < depth_range_mm[0] < depth_range_mm[1]:
        raise InputError(f"--depth-range-mm must be NEAR FAR with 0 < NEAR < FAR, got {depth_range_mm}")
    if folds < 0 or folds == 1:
        raise InputError(f"--folds must be 0 (no cross-validation) or at least 2, got {folds}")
    if out.is_dir() or not out.parent.is_dir():
        raise InputError(f"cannot write {out}: " + ("it is a folder" if out.is_dir() else "no such folder"))
    sets = [load_coco(coco_path(d)) for d in data]
    ds = sets[0] if len(sets) == 1 else merge_datasets(sets, names=[f"d{k}" for k in range(len(sets))])
    if not len(ds):
        raise InputError("the data holds no images")
    fx = read_calibration(calib).left.fx if calib is not None else 2500.0
    seg = NirSegmenter(NirConfig(acceptance=None), scale=ScaleHint(fx, tuple(depth_range_mm)))
    Bs, ys, cas, larva, groups = [], [], [], [], []
    n_gt = 0
    with progress_bar("candidates", len(ds)) as advance:
        for s in ds.samples:
            masks = s.masks()
            masks = masks[masks.any(axis=(1, 2))]
            B, y, _, c, k = candidate_rows(seg, s.load_image(), masks)
            Bs.append(B)
            ys.append(y)
            cas.append(c)
            larva.append(np.where(k >= 0, k + n_gt, -1))
            groups += [s.source] * len(y)
            n_gt += len(masks)
            advance()
    B, y, cascade, groups = np.concatenate(Bs), np.concatenate(ys), np.concatenate(cas), np.asarray(groups)
    larva = np.concatenate(larva)
    if y.all() or not y.any():
        raise InputError(f"{len(y)} candidates, {int(y.sum())} of them larvae: need both to fit")
    kw = dict(degree=degree, lam=lam, threshold=threshold)
    report = {"images": len(ds), "larvae": n_gt, "candidates": int(len(y)), "larva_candidates": int(y.sum()),
              "hand_set_rule": _counts(cascade, y, larva, n_gt)}
    k = min(folds, len(np.unique(groups)))
    if folds and k < 2:
        typer.echo("cross-validation skipped: the data has one source image", err=True)
        k = 0
    if k:
        p = cross_validate(B, y, groups, folds=k, seed=seed, **kw)
        report["cross_validated"] = _counts(np.nan_to_num(p) >= threshold, y, larva, n_gt)
    argv = sys.argv[1:]
    model = fit_acceptance(B, y, meta={
        "command": "pestloc " + " ".join(argv) if "fit-nir" in argv else "pestloc fit-nir",
        "data": [str(d) for d in data], "focal_px": fx, "depth_range_mm": list(depth_range_mm), "lam": lam,
        "folds": k, "seed": seed, "date": datetime.date.today().isoformat(), "report": report}, **kw)
    try:
        model.save(out)
    except OSError as e:
        raise InputError(f"cannot write {out}: {e.strerror or e}") from None
    typer.echo(f"{len(ds)} images, {n_gt} larvae, {len(y)} shape-passing candidates ({int(y.sum())} larvae)")
    typer.echo(f"{'rule (one detection per larva)':<32}{'TP':>6}{'FP':>6}{'FN':>6}{'precision':>11}{'recall':>8}"
               f"{'F1':>7}")
    rows = [("hand-set thresholds", report["hand_set_rule"])]
    if "cross_validated" in report:
        rows.append((f"learned, {k}-fold CV", report["cross_validated"]))
    for name, r in rows:
        typer.echo(f"{name:<32}{r['tp']:>6}{r['fp']:>6}{r['fn']:>6}{r['precision']:>11.3f}{r['recall']:>8.3f}{r['f1']:>7.3f}")
    typer.echo(f"wrote {out}")
