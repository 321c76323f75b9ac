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


def _counts(accept, labels, larva, n_gt: int, empty) -> dict:
    """Detection counts, one to one: a second accepted candidate on the same larva is a false positive.

    ``larva`` holds a unique id of each candidate's best true larva (over all images); ``empty``
    tells the candidates of images without larvae (their false positives are also counted apart).
    """
    hits = accept & labels
    tp = len(np.unique(larva[hits]))
    fp = int(np.sum(accept)) - tp
    fn = n_gt - tp
    return dict(tp=tp, fp=fp, fn=fn, precision=tp / max(tp + fp, 1), recall=tp / max(n_gt, 1),
                f1=2 * tp / max(2 * tp + fp + fn, 1), fp_on_empty_frames=int(np.sum(accept & empty)))


def kept_candidates(p, threshold: float, image, instances, nms_overlap: float | None):
    """Which candidates `nir` keeps given their probabilities `p`: at least `threshold` and, for
    ``select="best"`` (`nms_overlap` not None), not suppressed by a higher one of the same image.

    ``image`` numbers each candidate's image, ``instances`` are their (untrimmed) masks.
    """
    from ..segmentation.nir import non_max_suppression
    p = np.asarray(p, np.float64)
    image = np.asarray(image)
    accept = np.nan_to_num(p) >= threshold
    if nms_overlap is not None:
        for g in np.unique(image[accept]):
            idx = np.flatnonzero((image == g) & accept)
            kept = idx[non_max_suppression([instances[i] for i in idx], p[idx], nms_overlap)]
            accept[idx] = False
            accept[kept] = True
    return accept


def fit_nir(
    data: list[Path] = typer.Argument(..., help="COCO instance files or `pestloc synth` folders (images with no "
                                                "annotation are empty frames: negatives)."),
    out: Path = typer.Option(..., "--out", help="Model JSON to write (for `pestloc locate --nir-acceptance`)."),
    calib: Path = typer.Option(None, "--calib", help="Calibration of the camera that took DATA (its focal length); "
                                                     "default: the generator's rig, fx 2500 px."),
    depth_range_mm: tuple[float, float] = typer.Option(
        (400.0, 600.0), "--depth-range-mm",
        help="NEAR FAR, mm, of DATA's camera; sizes are read in mm at its middle: locate with the same range."),
    threshold: float = typer.Option(0.5, "--threshold", help="Larva probability at which the model accepts "
                                                             "a candidate (stored in the model; the shipped "
                                                             "model's since session 24, 0.7 before)."),
    lam: float = typer.Option(3e-4, "--lam", help="L2 weight of the coefficients."),
    degree: int = typer.Option(2, "--degree", help="1: the features; 2: also their pairwise products."),
    folds: int = typer.Option(5, "--folds", help="Cross-validation folds over source images (0: none; at most "
                                                 "one per source image)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the fold split."),
    select: str = typer.Option("first", "--select", help="first: nir's own candidates (the shipped model's); "
                                                         "best: candidates of several refine and open fractions, "
                                                         "the accepted ones chosen by probability (non-maximum "
                                                         "suppression; docs/segmentation.md)."),
    features: str = typer.Option("bands", "--features", help="bands: the ten base features and the banding "
                                                             "along the body (periodicity, amplitude; the "
                                                             "shipped model's since session 24; "
                                                             "docs/segmentation.md); base: the ten alone (about "
                                                             "1 ms less per candidate in `nir`). The bands are "
                                                             "measured while collecting either way."),
) -> None:
    """Fit which `nir` candidates are larvae (a logistic regression) and report it against the hand-set rule."""
    from ..io import read_calibration
    from ..learn.data import load_coco, merge_datasets
    from ..segmentation.acceptance import (ALL_FEATURES, BASE_FEATURES, FIRST_CANDIDATES, BEST_CANDIDATES,
                                           cross_validate, fit_acceptance, label_candidates)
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
    if select not in ("best", "first"):
        raise InputError(f"--select must be best or first, got {select!r}")
    if features not in ("bands", "base"):
        raise InputError(f"--features must be bands or base, got {features!r}")
    names = ALL_FEATURES if features == "bands" else BASE_FEATURES
    if out.is_dir() or not out.parent.is_dir():
        raise InputError(f"cannot write {out}: " + ("it is a folder" if out.is_dir() else "no such folder"))
    sets = [load_coco(coco_path(d)) for d in data]
    ds = sets[0] if len(sets) == 1 else merge_datasets(sets, names=[f"d{k}" for k in range(len(sets))])
    if not len(ds):
        raise InputError("the data holds no images")
    fx = read_calibration(calib).left.fx if calib is not None else 2500.0
    cands_cfg = dict(BEST_CANDIDATES if select == "best" else FIRST_CANDIDATES)
    seg = NirSegmenter(NirConfig(acceptance=None, **cands_cfg), scale=ScaleHint(fx, tuple(depth_range_mm)))
    own = FIRST_CANDIDATES                   # the hand-set rule is reported on nir's own candidates
    Bs, ys, cas, larva, groups, nirs, untrimmed, image, empty = [], [], [], [], [], [], [], [], []
    n_gt = n_empty = 0
    with progress_bar("candidates", len(ds)) as advance:
        for s in ds.samples:
            masks = s.masks()
            masks = masks[masks.any(axis=(1, 2))]
            cands = seg.candidates(s.load_image())
            B, y, _, c, k = label_candidates(seg, cands, masks, features=names)
            Bs.append(B)
            ys.append(y)
            cas.append(c)
            larva.append(np.where(k >= 0, k + n_gt, -1))
            groups += [s.source] * len(y)
            image += [len(Bs)] * len(y)
            empty += [not len(masks)] * len(y)
            n_empty += not len(masks)
            nirs += [ft.get("refine_fraction", own["refine_fractions"][0]) == own["refine_fractions"][0]
                     and ft.get("open_fraction", own["open_fractions"][0]) == own["open_fractions"][0]
                     for _, ft in cands]
            untrimmed += [ft.get("untrimmed", inst) for inst, ft in cands]
            n_gt += len(masks)
            advance()
    B, y, cascade, groups = np.concatenate(Bs), np.concatenate(ys), np.concatenate(cas), np.asarray(groups)
    larva, nirs, image, empty = np.concatenate(larva), np.asarray(nirs, bool), np.asarray(image), np.asarray(empty, bool)
    if y.all() or not y.any():
        raise InputError(f"{len(y)} candidates, {int(y.sum())} of them larvae: need both to fit")
    kw = dict(degree=degree, lam=lam, threshold=threshold, features=names)
    report = {"images": len(ds), "empty_frames": n_empty, "larvae": n_gt, "candidates": int(len(y)),
              "larva_candidates": int(y.sum()),
              "larvae_with_a_candidate": int(len(np.unique(larva[y]))),
              "hand_set_rule": _counts(cascade & nirs, y, larva, n_gt, empty)}

    def chosen(p):
        return kept_candidates(p, threshold, image, untrimmed, seg.config.nms_overlap if select == "best" else None)
    k = min(folds, len(np.unique(groups)))
    if folds and k < 2:
        typer.echo("cross-validation skipped: the data has one source image", err=True)
        k = 0
    if k:
        p = cross_validate(B, y, groups, folds=k, seed=seed, **kw)
        report["cross_validated"] = _counts(chosen(p), y, larva, n_gt, empty)
    argv = sys.argv[1:]
    model = fit_acceptance(B, y, meta={
        "command": "pestloc " + " ".join(argv) if "fit-nir" in argv else "pestloc fit-nir",
        "data": [str(d) for d in data], "focal_px": fx, "depth_range_mm": list(depth_range_mm), "lam": lam,
        "folds": k, "seed": seed, "date": datetime.date.today().isoformat(), "report": report},
        candidates=cands_cfg, **kw)
    try:
        model.save(out)
    except OSError as e:
        raise InputError(f"cannot write {out}: {e.strerror or e}") from None
    typer.echo(f"{len(ds)} images, {n_gt} larvae, {len(y)} shape-passing candidates ({int(y.sum())} larvae; "
               f"{report['larvae_with_a_candidate']} larvae have one)")
    typer.echo(f"{'rule (one detection per larva)':<32}{'TP':>6}{'FP':>6}{'FN':>6}{'precision':>11}{'recall':>8}"
               f"{'F1':>7}{f'FP on {n_empty} empty frames':>27}")
    rows = [("hand-set thresholds", report["hand_set_rule"])]
    if "cross_validated" in report:
        rows.append((f"learned, {k}-fold CV", report["cross_validated"]))
    for name, r in rows:
        typer.echo(f"{name:<32}{r['tp']:>6}{r['fp']:>6}{r['fn']:>6}{r['precision']:>11.3f}{r['recall']:>8.3f}{r['f1']:>7.3f}"
                   f"{r['fp_on_empty_frames']:>27}")
    typer.echo(f"wrote {out}")
