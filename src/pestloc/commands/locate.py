"""``pestloc locate``: strike points of one stereo pair, or of folders/globs of pairs."""

from __future__ import annotations

import csv
import logging
import math
import time
from dataclasses import replace
from pathlib import Path

import typer

from .. import io
from ..errors import InputError, NoImageSizeError, PestLocError
from ..progress import progress_bar

log = logging.getLogger(__name__)


def register(app: typer.Typer) -> None:
    app.command("locate")(locate)


def set_workers(locator, workers: int) -> None:
    """The processes `locator` and its segmenter use (`pestloc.helper`)."""
    locator.workers = int(workers)
    if hasattr(locator.segmenter, "workers"):
        locator.segmenter.workers = int(workers)


def build_locator(calib: Path, segmenter: str, depth_range_mm, workspace_mm, z_tolerance_mm, extrinsics,
                  centroid_search: bool = False, continuation_check: bool = False, nir_acceptance: str | None = None,
                  edge_refiner: str | None = None, max_body_length_mm: float = 40.0,
                  max_narrow_section: float | None = None, size_from: Path | None = None):
    from ..pipeline import Locator, LocatorConfig
    from ..rectification import StereoRig
    from ..segmentation import available
    if segmenter not in available():
        raise InputError(f"--segmenter must be one of {sorted(available())}, got {segmenter!r}")
    if nir_acceptance is not None and segmenter not in ("nir", "nir-learned"):   # not nir-thresholds
        raise InputError(f"--nir-acceptance is for --segmenter nir or nir-learned, not {segmenter}")
    if edge_refiner is not None and not edge_refiner.strip():
        raise InputError("--edge-refiner must be 'shipped', 'none' or a file")
    if edge_refiner is not None and segmenter not in ("maskrcnn", "nir", "nir-learned", "nir-thresholds"):
        raise InputError(f"--edge-refiner is for --segmenter maskrcnn or nir, not {segmenter}")
    try:
        cal = io.read_calibration(calib)
        size = None
    except NoImageSizeError:             # an OpenCV file without a size (stereo_calib's): the images'
        size = _opencv_size(calib, size_from)
        if size is None:
            raise
        cal = io.read_calibration(calib, image_size=size)
    if size is not None:                  # a calibration of other images shows in its principal points
        for side, cam in (("left", cal.left), ("right", cal.right)):
            if not (0 < cam.cx < size[0] and 0 < cam.cy < size[1]):
                raise InputError(f"{calib} has no image size, and its {side} principal point ({cam.cx:.0f}, "
                                 f"{cam.cy:.0f}) lies outside the {size[0]}x{size[1]} images: is it for these "
                                 "images? (add `image_size: [W, H]` to the file)")
    rig = StereoRig.from_calibration(cal)
    try:
        cfg = LocatorConfig(depth_range_mm=tuple(depth_range_mm),
                            workspace_mm=tuple(workspace_mm) if workspace_mm else None,
                            z_tolerance_mm=z_tolerance_mm, centroid_search=centroid_search,
                            continuation_check=continuation_check,
                            max_body_length_mm=max_body_length_mm if max_body_length_mm else None,
                            max_narrow_section=(LocatorConfig.max_narrow_section if max_narrow_section is None
                                                else max_narrow_section or None))
    except ValueError as e:
        raise InputError(str(e)) from None
    d_lo, d_hi = rig.disparity_range_px(cfg.depth_range_mm)
    extent = max(rig.image_size_wh)               # along the baseline, a horizontal or a vertical rig
    if not (math.isfinite(d_lo) and math.isfinite(d_hi)) or d_lo >= extent or d_hi < 1:
        raise InputError(f"--depth-range-mm {cfg.depth_range_mm[0]:g} {cfg.depth_range_mm[1]:g} gives disparities of "
                         f"{d_lo:.0f}-{d_hi:.0f} px on {rig.image_size_wh[0]}x{rig.image_size_wh[1]} images: no larva "
                         "there is seen by both cameras (is the range in mm?)")
    robot = io.read_extrinsics(extrinsics) if extrinsics else None
    seg = "nir" if segmenter == "truth" else segmenter
    choice = None if edge_refiner in (None, "none") else edge_refiner
    if nir_acceptance is not None or (edge_refiner is not None and segmenter.startswith("nir")):
        from ..segmentation.acceptance import AcceptanceModel, shipped_acceptance
        from ..segmentation.base import ScaleHint
        from ..segmentation.nir import NirConfig, NirSegmenter
        ncfg = NirConfig(edge_refiner=choice)
        if segmenter == "nir-thresholds":
            ncfg = replace(ncfg, acceptance=None)
        elif nir_acceptance is not None:
            model = shipped_acceptance() if nir_acceptance == "shipped" else AcceptanceModel.load(nir_acceptance)
            ncfg = ncfg.with_acceptance(model)
        seg = NirSegmenter(ncfg, scale=ScaleHint(rig.calibration.left.fx, cfg.depth_range_mm))
    elif edge_refiner is not None:                      # maskrcnn
        from ..segmentation.base import ScaleHint
        from ..segmentation.maskrcnn import MaskRcnnConfig, MaskRcnnSegmenter
        seg = MaskRcnnSegmenter(config=MaskRcnnConfig(edge_refiner=choice),
                                scale=ScaleHint(rig.calibration.left.fx, cfg.depth_range_mm))
    return Locator(rig, segmenter=seg, config=cfg, robot_from_camera=robot), segmenter == "truth"


def _opencv_size(calib: Path, image: Path | None) -> tuple[int, int] | None:
    """``(width, height)`` of `image` for an OpenCV calibration file, which may lack the size (OpenCV's
    stereo_calib sample writes none); None for our JSON, which has it."""
    if image is None or Path(calib).suffix.lower() == ".json":
        return None
    h, w = io.read_image(image).shape[:2]  # (a missing or broken image: its own error)
    return w, h


def locate_pair(locator, left: Path, right: Path, *, truth: bool = False) -> tuple[dict, object, tuple]:
    t0 = time.perf_counter()
    L, R = io.read_image(left), io.read_image(right)
    decode_ms = 1e3 * (time.perf_counter() - t0)
    from ..segmentation.hsv import HsvSegmenter
    if isinstance(locator.segmenter, HsvSegmenter) and L.ndim != 3:
        raise InputError(f"--segmenter hsv needs colour images; {left} is grey (for NIR images use nir)")
    instances = right_instances = None
    if truth:
        from ..segmentation.truth import TruthSegmenter
        inst_path = left.with_name(left.stem.replace("left", "left_instances") + ".png") \
            if "left" in left.stem else left.with_name("left_instances.png")
        if not inst_path.is_file():
            raise InputError(f"--segmenter truth needs {inst_path}")
        instances = TruthSegmenter(io.read_image(inst_path)).segment(L)
        if locator.config.centroid_search:
            r_path = inst_path.with_name(inst_path.name.replace("left", "right"))
            if not r_path.is_file():
                raise InputError(f"--segmenter truth with --centroid-search needs {r_path}")
            right_instances = TruthSegmenter(io.read_image(r_path)).segment(R)
    from ..results import to_result_dict
    det = locator.locate(L, R, instances=instances, right_instances=right_instances)
    return to_result_dict(det, left_image=str(left), right_image=str(right), decode_ms=decode_ms), det, (L, R)


def locate(
    left: str = typer.Argument(..., help="Left image, or a folder / quoted glob of left images."),
    right: str = typer.Argument(..., help="Right image, or a folder / quoted glob of right images."),
    calib: Path = typer.Option(..., "--calib", help="Calibration JSON (or OpenCV YAML)."),
    out: Path = typer.Option(..., "--out", help="RESULT.json for one pair; a folder for many."),
    segmenter: str = typer.Option("nir", "--segmenter", help="nir (default: learned acceptance of its candidates), "
                                  "nir-thresholds (nir with its hand-set thresholds, the default before "
                                  "session 20), maskrcnn, otsu, hsv or truth (the scene's left_instances.png); "
                                  "nir-learned is nir."),
    depth_range_mm: tuple[float, float] = typer.Option(
        (400.0, 600.0), "--depth-range-mm",
        help="ZMIN ZMAX, mm: where larvae can lie. It bounds the disparity search, and the segmenters' size "
             "limits come from it, so keep it as tight as the rig allows (a range far wider than the scene's "
             "can let a crossing pair through as one oversized candidate, which is then rejected)."),
    workspace_mm: tuple[float, float, float, float] = typer.Option(
        None, "--workspace-mm", help="XMIN XMAX YMIN YMAX in the left camera frame, mm."),
    z_tolerance_mm: float = typer.Option(2.0, "--z-tolerance-mm", help="Laser depth of focus, mm."),
    extrinsics: Path = typer.Option(None, "--extrinsics", help="ROBOT_FROM_CAMERA.json (4x4, mm)."),
    csv_out: Path = typer.Option(None, "--csv", help="Also write the targets as CSV."),
    annotate: Path = typer.Option(None, "--annotate", help="Write annotated images into this folder."),
    centroid_search: bool = typer.Option(
        False, "--centroid-search",
        help="Segment the right image too: pair the instances by centroid, search near each pair's "
             "disparity, and fall back on it where a template is too flat (flag centroid_match)."),
    continuation_check: bool = typer.Option(
        False, "--continuation-check",
        help="Do not fire where the image shows the body going on past its mask's end (flag occluded): "
             "fewer wrong shots, fewer shots (docs/pipeline.md)."),
    nir_acceptance: str = typer.Option(
        None, "--nir-acceptance",
        help="Accept nir candidates by this learned model: a `pestloc fit-nir` JSON, or 'shipped' (the default "
             "model, fitted on generator scenes; a file named so: ./shipped)."),
    edge_refiner: str = typer.Option(
        None, "--edge-refiner",
        help="The learned edge refiner of maskrcnn's or nir's masks: a `pestloc train-refiner` .onnx, "
             "'shipped' or 'none' (default: none; docs/maskrcnn.md)."),
    max_body_length_mm: float = typer.Option(
        40.0, "--max-body-length-mm",
        help="Do not fire at a body longer than this (flags too_long, occluded): most likely two larvae under "
             "one mask. P. rapae's last instar is about 30 mm long; 0: no limit."),
    max_narrow_section: float = typer.Option(
        None, "--max-narrow-section",
        help="Do not fire where the mask is narrower than 3/4 of the body along this many body widths of its "
             "path (flags narrow_section, occluded): a shadow band or vein joined to the body. Default: the "
             "pipeline's (docs/pipeline.md); 0: no test."),
    workers: int = typer.Option(
        None, "--workers", min=1,
        help="Processes per pair: 2 shares the candidates and targets with a helper process on a second core "
             "(the same result). Default: 1 for one pair (the helper would not be ready in time), else "
             "PESTLOC_WORKERS or 2 with two or more CPUs."),
) -> None:
    """Locate every larva of a stereo pair and write RESULT.json (INTERFACES.md schema)."""
    lp, rp = Path(left), Path(right)
    # a file is one image, even if its name holds glob characters ("left[1].png")
    is_batch = [(any(c in spec for c in "*?[") and not p.is_file()) or p.is_dir()
                for spec, p in ((left, lp), (right, rp))]
    many = any(is_batch)
    first = next(iter(io.list_images(left)), None) if is_batch[0] else lp
    locator, truth = build_locator(calib, segmenter, depth_range_mm, workspace_mm, z_tolerance_mm, extrinsics,
                                   centroid_search, continuation_check, nir_acceptance, edge_refiner,
                                   max_body_length_mm, max_narrow_section, size_from=first)
    if workers is not None or not many:
        set_workers(locator, workers or 1)
    if csv_out is not None and csv_out.is_dir():
        raise InputError(f"--csv {csv_out} is a folder; give a file name")
    if not many:
        if out.is_dir():
            raise InputError(f"--out {out} is a folder; for one pair give a file name (RESULT.json)")
        result, det, imgs = locate_pair(locator, lp, rp, truth=truth)
        io.write_json(out, result)
        if csv_out:
            write_csv(csv_out, [result])
        if annotate:
            write_annotations(annotate, lp.stem, det, *imgs)
        if "no_match" in result["warnings"]:
            typer.echo(f"warning: none of the {len(result['targets'])} larvae was found in the right image inside "
                       f"the disparity range of --depth-range-mm {depth_range_mm[0]:g} {depth_range_mm[1]:g}: are "
                       "LEFT and RIGHT swapped, or is the range wrong?", err=True)
        n = len(result["targets"])
        typer.echo(f"{n} target(s), {sum(t['fire'] for t in result['targets'])} to fire, "
                   f"{result['timings_ms']['total']:.1f} ms -> {out}", err=True)
        return
    lefts, rights = io.list_images(left), io.list_images(right)
    for side, spec, found in (("left", left, lefts), ("right", right, rights)):
        if not found:
            raise InputError(f"no {side} images found for {spec!r} (no such file or folder, and no file matches it "
                             "as a pattern)")
    if len(lefts) != len(rights):
        raise InputError(f"{len(lefts)} left images but {len(rights)} right images")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} is a file; for many pairs give a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot make the folder {out}: {e.strerror or e}") from None
    names = _result_names(lefts)
    pairs, results, failed = [], [], 0
    with progress_bar("locating", len(lefts)) as advance:
        for a, b, name in zip(lefts, rights, names):
            entry = {"left_image": str(a), "right_image": str(b), "result": None, "error": None}
            try:
                result, det, imgs = locate_pair(locator, a, b, truth=truth)
                io.write_json(out / name, result)
                entry["result"] = name
                results.append(result)
                if annotate:                   # named as the result (scene_NNN/left.png: scene_NNN_left)
                    write_annotations(annotate, Path(name).stem, det, *imgs)
            except PestLocError as e:
                entry["error"] = str(e).splitlines()[0]
                failed += 1
            except Exception as e:  # keep going past a pair that breaks anything else
                log.exception("pair %s failed", a)
                entry["error"] = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                failed += 1
            pairs.append(entry)
            advance()
    io.write_json(out / "summary.json", {"format": "pestloc.batch/1", "pairs": pairs})
    unmatched = sum("no_match" in r["warnings"] for r in results)
    if unmatched:
        typer.echo(f"warning: in {unmatched} pair(s) none of the larvae was found in the right image inside the "
                   "disparity range (warning no_match): are LEFT and RIGHT swapped, or is --depth-range-mm wrong?",
                   err=True)
    if csv_out:
        write_csv(csv_out, results)
    typer.echo(f"{len(pairs) - failed} pair(s) located, {failed} failed -> {out}", err=True)
    if failed:
        raise typer.Exit(1)


def _result_names(lefts: list[Path]) -> list[str]:
    """``<left image stem>.json``; ``<parent>_<stem>.json`` where stems repeat (scene_NNN/left.png)."""
    stems = [p.stem for p in lefts]
    return [f"{p.parent.name}_{p.stem}.json" if stems.count(p.stem) > 1 else f"{p.stem}.json" for p in lefts]


def write_csv(path: Path, results: list[dict]) -> None:
    try:
        _write_csv(path, results)
    except OSError as e:
        raise InputError(f"cannot write {path}: {e.strerror or e}") from None


def _write_csv(path: Path, results: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = ["left_image", "id", "x_mm", "y_mm", "z_mm", "sigma_x_mm", "sigma_y_mm", "sigma_z_mm",
            "left_x_px", "left_y_px", "right_x_px", "right_y_px", "disparity_px", "body_width_mm",
            "body_length_mm", "score", "match_score", "fire", "flags"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in results:
            for t in r["targets"]:
                xyz = t["xyz_mm"] or [None] * 3
                sig = t["sigma_mm"] or [None] * 3
                lp = t["left_px"] or [None] * 2
                rp = t["right_px"] or [None] * 2
                w.writerow([r["left_image"], t["id"], *xyz, *sig, *lp, *rp, t["disparity_px"], t["body_width_mm"],
                            t["body_length_mm"], t["score"], t["match_score"], int(t["fire"]), ";".join(t["flags"])])


def write_annotations(folder: Path, stem: str, det, left, right) -> None:
    from .. import viz
    io.write_image(Path(folder) / f"{stem}_left_annotated.png", viz.annotate_left(left, det))
    io.write_image(Path(folder) / f"{stem}_right_annotated.png", viz.annotate_right(right, det))

