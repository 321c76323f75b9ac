"""``pestloc evaluate``: score located results against ground-truth scenes.

Reads a folder of ``scene_NNN/`` folders (``gt.json``, ``left_instances.png``
and, when the locator runs here, ``left.png``, ``right.png``,
``calib.json``), locates each scene or reads ``RESULT.json`` files written
earlier (``--results``), and writes the ``pestloc.evaluation/1`` report.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import typer

from ..errors import InputError, PestLocError
from ..evaluation import RESULT_FORMAT_PREFIX, EvaluationConfig, SceneTruth, evaluate, validate_result
from ..io import read_image, read_json, write_json

log = logging.getLogger(__name__)


# ----------------------------------------------------------------- scenes
def find_scenes(root: Path) -> list[Path]:
    """Scene folders under `root` (any folder holding ``gt.json``), sorted; `root` itself if it is one."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"scene folder not found: {root}")
    if (root / "gt.json").is_file():
        return [root]
    scenes = sorted(p.parent for p in root.rglob("gt.json") if p.is_file())
    if not scenes:
        raise InputError(f"no scenes in {root}: expected folders such as scene_000/ holding gt.json")
    return scenes


def scene_name(root: Path, scene_dir: Path) -> str:
    """The scene's name: its path relative to `root` (``scene_000``), or its folder name."""
    rel = Path(scene_dir).relative_to(root).as_posix() if Path(scene_dir) != Path(root) else ""
    return rel or Path(scene_dir).resolve().name


def load_scene(root: Path, scene_dir: Path) -> SceneTruth:
    """Read ``gt.json`` and ``left_instances.png`` of one scene (InputError when unusable)."""
    gt_path = scene_dir / "gt.json"
    gt = read_json(gt_path)
    inst_path = scene_dir / "left_instances.png"
    inst = read_image(inst_path)
    if inst.ndim != 2 or inst.dtype not in (np.uint8, np.uint16):
        raise InputError(f"{inst_path}: expected a single-channel 8- or 16-bit instance map, "
                         f"got {inst.dtype} with shape {inst.shape}")
    try:
        return SceneTruth(scene_name(root, scene_dir), gt, inst)
    except ValueError as e:
        raise InputError(f"{gt_path}: {e}") from None


# ---------------------------------------------------------------- results
def _path_parts(p: str) -> tuple[str, ...]:
    return tuple(s for s in str(p).replace("\\", "/").split("/") if s not in ("", "."))


def match_result_to_scene(left_image: str | None, names: list[str], *, fallback: str | None = None) -> int | None:
    """Index in `names` of the scene a result belongs to, or None.

    The result's ``left_image`` is matched on the scene's path relative to
    the scenes folder (``.../scene_000/left.png``, any prefix, ``/`` or
    ``\\``), then on a scene folder name anywhere in the path; `fallback`
    (the result file's own path) is tried the same way last.

    >>> match_result_to_scene("/data/run2/scene_001/left.png", ["scene_000", "scene_001"])
    1
    >>> match_result_to_scene("C:\\\\x\\\\scene_000\\\\img\\\\left.png", ["scene_000", "scene_001"])
    0
    >>> match_result_to_scene("left.png", ["scene_000"], fallback="out/scene_000.json")
    0
    """
    keyed = [(_path_parts(n), i) for i, n in enumerate(names)]
    by_name: dict[str, int | None] = {}
    for key, i in keyed:
        by_name[key[-1]] = None if key[-1] in by_name else i  # ambiguous names match nothing
    for cand, strip_last in ((left_image, True), (fallback, False)):
        if not cand:
            continue
        parts = _path_parts(cand)
        if not parts:
            continue
        # an image path names its scene by its folders; a result file may be named after it
        parent = parts[:-1] if strip_last else parts[:-1] + (Path(parts[-1]).stem,)
        hits = [(len(key), i) for key, i in keyed if 0 < len(key) <= len(parent) and parent[-len(key):] == key]
        if hits:
            return max(hits)[1]
        for part in reversed(parent):
            if by_name.get(part) is not None:
                return by_name[part]
    return None


def load_results(results_dir: Path, names: list[str]) -> tuple[dict[int, dict], list[str]]:
    """RESULT.json dicts found under `results_dir`, keyed by scene index; plus warnings."""
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise InputError(f"results folder not found: {results_dir}")
    found: dict[int, tuple[dict, Path]] = {}
    warnings: list[str] = []
    n_results = 0
    for path in sorted(results_dir.rglob("*.json")):
        try:
            d = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError):
            warnings.append(f"{path}: not readable JSON, skipped")
            continue
        if not isinstance(d, dict) or not str(d.get("format", "")).startswith(RESULT_FORMAT_PREFIX):
            continue
        n_results += 1
        try:
            validate_result(d, name=str(path))
        except ValueError as e:
            raise InputError(str(e)) from None
        idx = match_result_to_scene(d.get("left_image"), names,
                                    fallback=path.relative_to(results_dir).as_posix())
        if idx is None:
            warnings.append(f"{path}: left_image {d.get('left_image')!r} matches no scene, skipped")
            continue
        if idx in found:
            raise InputError(f"two results for {names[idx]}: {found[idx][1]} and {path}")
        found[idx] = (d, path)
    if n_results == 0:
        raise InputError(f"no RESULT.json files (format {RESULT_FORMAT_PREFIX}1) in {results_dir}")
    if not found:
        raise InputError(f"none of the {n_results} results in {results_dir} matches a scene")
    return {i: d for i, (d, _) in found.items()}, warnings


# ----------------------------------------------------------------- locate
def _canonical(d: Any) -> str:
    return json.dumps(d, sort_keys=True)


class _LocatorBuildError(InputError):
    """The locator itself cannot be built (bad segmenter name ...): stops the whole run."""


class _LocatorCache:
    """One Locator per distinct calibration (scenes from one rig share it)."""

    def __init__(self, segmenter: str) -> None:
        try:
            from ..pipeline import Locator, LocatorConfig
        except ImportError as e:
            raise InputError(f"the locator is not available ({e}); score saved results with --results") from None
        self._Locator, self._Config = Locator, LocatorConfig
        self.segmenter = segmenter
        self._cache: dict[str, Any] = {}

    def get(self, calib_path: Path) -> Any:
        from ..io import read_calibration
        from ..rectification import StereoRig
        key = _canonical(read_json(calib_path))
        if key not in self._cache:
            rig = StereoRig.from_calibration(read_calibration(calib_path))
            try:
                self._cache[key] = self._Locator(rig, segmenter=self.segmenter, config=self._Config())
            except ValueError as e:  # e.g. an unknown segmenter name
                raise _LocatorBuildError(f"cannot build the locator: {e}") from None
        return self._cache[key]


def locate_scenes(root: Path, scene_dirs: list[Path], names: list[str], *, segmenter: str,
                  calib_per_scene: bool, truths: list[SceneTruth] | None = None,
                  progress=None, ranked: dict[int, list[dict]] | None = None) -> tuple[dict[int, dict], list[str]]:
    """Run the locator on every scene; returns results by scene index and warnings.

    With ``segmenter="truth"`` the ground-truth instances (from `truths`)
    are handed to the locator, so only the strike and matching stages are
    measured. A segmenter that can keep its scored detections below the
    operating threshold (``keep_ranked``: `maskrcnn`) puts them into
    `ranked` (scene index -> detections with ``mask_rle`` and ``score``),
    for COCO's AP.
    """
    cache = _LocatorCache(segmenter)
    warnings: list[str] = []
    shared = None
    if not calib_per_scene:
        shared = root / "calib.json" if (root / "calib.json").is_file() else scene_dirs[0] / "calib.json"
        shared_key = _canonical(read_json(shared))
        differ = [n for d, n in zip(scene_dirs, names)
                  if (d / "calib.json").is_file() and _canonical(read_json(d / "calib.json")) != shared_key]
        if differ:
            warnings.append(f"{len(differ)} scene(s) have a calib.json that differs from {shared} "
                            f"(first: {differ[0]}); pass --calib-per-scene to use them")
    results: dict[int, dict] = {}
    errors: list[str] = []
    for i, (d, name) in enumerate(zip(scene_dirs, names)):
        try:
            loc = cache.get(shared if shared is not None else d / "calib.json")
            left, right = read_image(d / "left.png"), read_image(d / "right.png")
            kwargs = {}
            if segmenter == "truth" and truths is not None:
                from ..segmentation.base import instances_from_labels
                kwargs["instances"] = instances_from_labels(truths[i].left_instances)
            seg = getattr(loc, "segmenter", None)
            # a locator that also segments the right image (centroid search) would leave that image's list
            rank = (ranked is not None and hasattr(seg, "keep_ranked")
                    and not getattr(getattr(loc, "config", None), "centroid_search", False))
            if rank:
                seg.keep_ranked = True
            results[i] = loc.locate_dict(left, right, left_image=f"{name}/left.png",
                                         right_image=f"{name}/right.png", **kwargs)
            if rank:
                from ..results import instance_to_rle
                hw = left.shape[:2]
                ranked[i] = [{"mask_rle": instance_to_rle(r, hw), "score": float(r.score)} for r in seg.last_ranked]
        except _LocatorBuildError:
            raise
        except PestLocError as e:
            errors.append(f"{name}: not located ({e}); its larvae count as missed")
        if progress is not None:
            progress()
    if not results:
        raise InputError(f"no scene could be located; {errors[0]}")
    return results, warnings + errors


# ---------------------------------------------------------------- command
def run_evaluate(scenes_dir: Path, *, out: Path, results_dir: Path | None = None, segmenter: str = "nir",
                 calib_per_scene: bool = False, markdown: Path | None = None, plots: Path | None = None,
                 iou_threshold: float = 0.5, console=None) -> dict:
    """Everything ``pestloc evaluate`` does; returns the report dict."""
    from rich.console import Console

    from .. import report as report_mod
    from ..progress import progress_bar

    console = console or Console()
    if results_dir is not None and not Path(results_dir).is_dir():
        raise InputError(f"results folder not found: {results_dir}")
    scene_dirs = find_scenes(scenes_dir)
    names = [scene_name(scenes_dir, d) for d in scene_dirs]
    try:
        config = EvaluationConfig(iou_threshold=iou_threshold)
    except ValueError as e:
        raise InputError(str(e)) from None
    truths = []
    with progress_bar("reading ground truth", len(scene_dirs)) as advance:
        for d in scene_dirs:
            truths.append(load_scene(scenes_dir, d))
            advance()
    ranked: dict[int, list[dict]] = {}
    if results_dir is not None:
        results, warnings = load_results(results_dir, names)
    else:
        with progress_bar(f"locating ({segmenter})", len(scene_dirs)) as advance:
            results, warnings = locate_scenes(scenes_dir, scene_dirs, names, segmenter=segmenter,
                                              calib_per_scene=calib_per_scene, truths=truths,
                                              progress=advance, ranked=ranked)
    missing = [n for i, n in enumerate(names) if i not in results]
    if results_dir is not None and missing:
        warnings.append(f"{len(missing)} scene(s) have no result (first: {missing[0]}); "
                        "their larvae count as missed")
    try:
        # AP over every scored detection when the segmenter kept them (COCO's protocol), else over the targets
        rank = [ranked.get(i, []) for i in range(len(names))] if ranked else None
        rep = evaluate(truths, [results.get(i) for i in range(len(names))], config=config, ranked=rank)
    except ValueError as e:
        raise InputError(str(e)) from None
    rep["source"] = {"scenes_dir": str(scenes_dir), "results_dir": str(results_dir) if results_dir else None,
                     "segmenter": None if results_dir is not None else segmenter,
                     "calibration": None if results_dir is not None else
                     ("per_scene" if calib_per_scene else "shared")}
    rep["missing_results"] = missing
    rep["warnings"] = warnings
    write_json(out, rep)
    for w in warnings:
        console.print(f"[yellow]warning:[/yellow] {w}", highlight=False)
    report_mod.print_summary(rep, console=console)
    if markdown is not None:
        try:
            markdown.parent.mkdir(parents=True, exist_ok=True)
            markdown.write_text(report_mod.to_markdown(rep))
        except OSError as e:
            raise InputError(f"cannot write {markdown}: {e.strerror}") from None
    if plots is not None:
        by_scene = {names[i]: r for i, r in results.items()}
        try:
            written = report_mod.write_plots(rep, scenes_dir, plots, results=by_scene)
        except OSError as e:
            raise InputError(f"cannot write plots to {plots}: {e.strerror}") from None
        console.print(f"plots: {', '.join(str(p) for p in written) or 'none (no matched targets)'}",
                      highlight=False)
    console.print(f"report: {out}", highlight=False)
    return rep


def register(app: typer.Typer) -> None:
    @app.command("evaluate")
    def evaluate_cmd(
        scenes_dir: Path = typer.Argument(..., metavar="DIR", help="Folder of scene_NNN/ folders (gt.json ...)."),
        segmenter: str = typer.Option("nir", "--segmenter", help="Segmenter when the locator runs here."),
        results: Path = typer.Option(None, "--results", metavar="RESULTS_DIR",
                                     help="Score RESULT.json files written earlier instead of locating."),
        calib_per_scene: bool = typer.Option(False, "--calib-per-scene",
                                             help="Locate each scene with its own calib.json (default: "
                                                  "DIR/calib.json, else the first scene's, for all)."),
        out: Path = typer.Option(..., "--out", metavar="REPORT.json", help="Evaluation report (JSON)."),
        markdown: Path = typer.Option(None, "--markdown", metavar="REPORT.md", help="Also write Markdown."),
        plots: Path = typer.Option(None, "--plots", metavar="DIR", help="Also write PNG plots here."),
        iou_threshold: float = typer.Option(0.5, "--iou-threshold", help="Mask IoU to match a larva."),
    ) -> None:
        """Score located strike points against ground truth (detection, mm errors, hit rate, AP)."""
        run_evaluate(scenes_dir, out=out, results_dir=results, segmenter=segmenter,
                     calib_per_scene=calib_per_scene, markdown=markdown, plots=plots,
                     iou_threshold=iou_threshold)
