"""Benchmarks of the locating pipeline on generated stereo pairs: functions that return dicts.

Each ``bench_*`` function runs one section of ``pestloc bench`` and returns
a JSON-ready dict; `run_benchmark` runs the chosen sections and
`plot_scaling` draws the scaling curves (``pestloc.commands.bench`` turns the
report into Markdown tables). Scenes come from the synthetic
generator (`pestloc.synthetic`) through a `SceneCache`, which renders each
scene once and keeps it as ``.npz`` on disk (a full-resolution pair takes
10-30 s to render). All numbers here are measured on *synthetic* scenes;
the reference system's numbers (`REFERENCE`) are from real field images.

Sections
--------
stages     per-stage timings (ms, median/min/max of repeated runs after a
           warm-up) of the NIR pipeline, and of the same pipeline fed the
           ground-truth masks; accuracy of both; the reference comparison.
baselines  plain Otsu segmenter; OpenCV StereoSGBM full-frame depth read at
           the ground-truth strike points; scikit-image / OpenCV thinning
           on the pipeline's masks; torch vs ONNX Runtime when installed.
scaling    cost against the number of larvae and against image size.
memory     peak resident memory of a locate run, in a fresh subprocess.
rig        accuracy against depth and against image resolution.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np

from .evaluation import EvaluationConfig, SceneTruth, evaluate
from .io import calibration_from_dict, calibration_to_dict
from .pipeline import Locator, LocatorConfig
from .rectification import StereoRig
from .results import to_result_dict
from .segmentation.base import instances_from_labels
from .triangulation import triangulate
from .types import StereoCalibration

BENCH_FORMAT = "pestloc.bench/1"
STAGE_KEYS = ("decode", "rectify", "segment", "strike", "match", "triangulate", "total")
SECTIONS = ("stages", "baselines", "scaling", "memory", "rig")
REFERENCE_SIZE_WH = (3072, 2048)
# The reference system, on real field images (its paper): time per pair and mean/max errors.
REFERENCE = {"total_ms": 607.0, "segment_ms": 460.0, "mean_error_mm": {"x": 0.40, "y": 0.30, "z": 0.51},
             "max_error_mm": 1.16, "images": "real field images"}
_CACHE_VERSION = "v1"


@dataclass(frozen=True)
class BenchConfig:
    """What ``pestloc bench`` measures and on how many scenes.

    Attributes
    ----------
    repeats, warmup : int
        Timed runs per scene (>= 1) after ``warmup`` untimed runs (>= 0).
    n_scenes : int
        Scenes of the stages and baselines sections (>= 1).
    n_larvae : int
        Larvae per scene of the stages section (0..50).
    roi_wh : (int, int) or None
        None: full frames; else a centred window of this size (reference
        pixels; scaled with the image in the scaling section).
    larvae_counts : tuple of int
        Larvae per pair of the scaling section (each 0..50).
    scales : tuple of float
        Image-size factors of the reference resolution (each > 0).
    depth_bands_mm : tuple of (float, float)
        Working-depth bands of the rig section.
    rig_larvae : int
        Larvae per scene of the rig section (0..50).
    preset : str
        Difficulty preset of the generator.
    seed : int
    """

    repeats: int = 5
    warmup: int = 1
    n_scenes: int = 3
    n_larvae: int = 5
    roi_wh: tuple[int, int] | None = None
    larvae_counts: tuple[int, ...] = (1, 5, 20, 50)
    scales: tuple[float, ...] = (0.5, 1.0, 2.0)
    depth_bands_mm: tuple[tuple[float, float], ...] = ((300.0, 400.0), (400.0, 500.0), (500.0, 600.0),
                                                       (600.0, 700.0))
    rig_larvae: int = 10
    preset: str = "default"
    seed: int = 0

    def __post_init__(self) -> None:
        if self.repeats < 1:
            raise ValueError(f"`repeats` must be >= 1, got {self.repeats}")
        if self.warmup < 0:
            raise ValueError(f"`warmup` must be >= 0, got {self.warmup}")
        if self.n_scenes < 1:
            raise ValueError(f"`n_scenes` must be >= 1, got {self.n_scenes}")
        for name in ("n_larvae", "rig_larvae"):
            if not 0 <= getattr(self, name) <= 50:
                raise ValueError(f"`{name}` must be in 0..50, got {getattr(self, name)}")
        if any(not 0 <= n <= 50 for n in self.larvae_counts):
            raise ValueError(f"`larvae_counts` must lie in 0..50, got {self.larvae_counts}")
        if any(not s > 0 for s in self.scales):
            raise ValueError(f"`scales` must be > 0, got {self.scales}")
        if self.roi_wh is not None and (len(self.roi_wh) != 2 or min(self.roi_wh) < 32
                                        or self.roi_wh[0] > REFERENCE_SIZE_WH[0]
                                        or self.roi_wh[1] > REFERENCE_SIZE_WH[1]):
            raise ValueError(f"`roi_wh` must be (w, h) with 32 <= w <= 3072, 32 <= h <= 2048, got {self.roi_wh}")
        for lo, hi in self.depth_bands_mm:
            if not 0 < lo < hi:
                raise ValueError(f"`depth_bands_mm` must be (near, far) with 0 < near < far, got {(lo, hi)}")


QUICK = BenchConfig(repeats=2, warmup=1, n_scenes=2, roi_wh=(768, 512), larvae_counts=(1, 5, 20),
                    scales=(0.5, 1.0, 2.0), depth_bands_mm=((350.0, 450.0), (450.0, 550.0), (550.0, 650.0)),
                    rig_larvae=8)


# ------------------------------------------------------------------ scenes
@dataclass
class BenchScene:
    """A generated pair: images (original, distorted), instance map, calibration, ``gt.json`` dict."""

    name: str
    left: np.ndarray
    right: np.ndarray
    left_instances: np.ndarray
    calib: StereoCalibration
    gt: dict

    def truth(self) -> SceneTruth:
        return SceneTruth(self.name, self.gt, self.left_instances)


def scaled_calibration(scale: float) -> StereoCalibration:
    """The reference rig with K and the image size scaled by ``scale`` (same field of view)."""
    from .synthetic import default_calibration
    from .synthetic.rig import REFERENCE_FOCAL_PX
    w, h = (int(round(v * scale)) for v in REFERENCE_SIZE_WH)
    return default_calibration(0, focal_px=REFERENCE_FOCAL_PX * w / REFERENCE_SIZE_WH[0], image_size_wh=(w, h))


def centred_roi(roi_wh: tuple[int, int] | None, scale: float = 1.0) -> tuple[int, int, int, int] | None:
    """A centred ``(x, y, w, h)`` window of a ``scale``-times reference sensor, its size ``roi_wh * scale``.

    >>> centred_roi((768, 512)), centred_roi((768, 512), 0.5)
    ((1152, 768, 768, 512), (576, 384, 384, 256))
    """
    if roi_wh is None:
        return None
    W, H = (int(round(v * scale)) for v in REFERENCE_SIZE_WH)
    w, h = min(int(round(roi_wh[0] * scale)), W), min(int(round(roi_wh[1] * scale)), H)
    return ((W - w) // 2, (H - h) // 2, w, h)


class SceneCache:
    """Render generator scenes once; keep them in memory and (``folder``) as ``.npz`` files."""

    def __init__(self, folder: str | Path | None = None, *, keep_in_memory: int = 6) -> None:
        self.folder = Path(folder).expanduser() if folder is not None else None
        self.keep = int(keep_in_memory)
        self._mem: dict[str, BenchScene] = {}
        self.rendered = 0

    def get(self, *, seed: int, n_larvae: int, scale: float = 1.0, roi=None, preset: str = "default",
            depth_range_mm: tuple[float, float] | None = None) -> BenchScene:
        from .synthetic import PRESETS, make_scene
        cfg = PRESETS[preset]
        if depth_range_mm is not None:
            cfg = replace(cfg, depth_range_mm=tuple(float(v) for v in depth_range_mm))
        z0, z1 = cfg.depth_range_mm
        roi_s = "full" if roi is None else "roi" + "_".join(str(int(v)) for v in roi)
        key = f"{_CACHE_VERSION}_{preset}_x{scale:g}_{roi_s}_z{z0:g}-{z1:g}_n{n_larvae}_s{seed}"
        if key in self._mem:
            return self._mem[key]
        path = self.folder / f"{key}.npz" if self.folder is not None else None
        scene = None
        if path is not None and path.is_file():
            try:
                d = np.load(path)
                scene = BenchScene(key, d["left"], d["right"], d["left_instances"],
                                   calibration_from_dict(json.loads(str(d["calib"]))), json.loads(str(d["gt"])))
            except (OSError, ValueError, KeyError):
                scene = None  # a broken cache file: render again
        if scene is None:
            s = make_scene(cfg, calib=scaled_calibration(scale), roi=roi, rng=seed, n_larvae=n_larvae)
            scene = BenchScene(key, s.left, s.right, s.left_instances, s.calib, s.gt)
            self.rendered += 1
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(path.stem + ".tmp.npz")
                np.savez_compressed(tmp, left=s.left, right=s.right, left_instances=s.left_instances,
                                    calib=json.dumps(calibration_to_dict(s.calib)), gt=json.dumps(s.gt))
                tmp.replace(path)
        self._mem[key] = scene
        while len(self._mem) > self.keep:
            self._mem.pop(next(iter(self._mem)))
        return scene


# ------------------------------------------------------------------ timing
def _null_progress(desc: str, total: int):
    return contextlib.nullcontext(lambda n=1: None)


def summarize(values) -> dict[str, float | None]:
    """``{"median", "min", "max", "n"}`` of a list of numbers (None and NaN dropped).

    >>> summarize([3.0, 1.0, None, 2.0])
    {'median': 2.0, 'min': 1.0, 'max': 3.0, 'n': 3}
    """
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return {"median": None, "min": None, "max": None, "n": 0}
    return {"median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()), "n": int(v.size)}


def time_locate(locator: Locator, scene: BenchScene, *, repeats: int, warmup: int, gt_masks: bool = False):
    """Run ``locator`` on a scene ``warmup + repeats`` times, decoding its PNG bytes each time.

    Returns ``(runs, detections)``: one ``timings_ms`` dict per timed run
    (the keys of `STAGE_KEYS`; ``decode`` is ``cv2.imdecode`` of both PNGs)
    and the last run's `Detections`. ``gt_masks`` feeds the ground-truth
    instances instead of segmenting (``segment`` is then ~0).
    """
    png_l = cv2.imencode(".png", scene.left)[1]
    png_r = cv2.imencode(".png", scene.right)[1]
    inst = instances_from_labels(scene.left_instances) if gt_masks else None
    runs, det = [], None
    for i in range(warmup + repeats):
        t = time.perf_counter()
        left = cv2.imdecode(png_l, cv2.IMREAD_UNCHANGED)
        right = cv2.imdecode(png_r, cv2.IMREAD_UNCHANGED)
        decode_ms = 1e3 * (time.perf_counter() - t)
        det = locator.locate(left, right, instances=inst)
        if i >= warmup:
            runs.append({**det.timings_ms, "decode": decode_ms})
    return runs, det


def stage_summary(runs: list[dict]) -> dict[str, dict]:
    return {k: summarize([r.get(k) for r in runs]) for k in STAGE_KEYS}


def accuracy(scenes: list[BenchScene], dets: list) -> dict[str, Any]:
    """Detection and 3D errors (mm) of located scenes, from `pestloc.evaluation.evaluate`."""
    results = [to_result_dict(d, left_image=f"{s.name}/left.png") for s, d in zip(scenes, dets)]
    rep = evaluate([s.truth() for s in scenes], results, config=EvaluationConfig(compute_ap=False))
    return _accuracy_block(rep)


def _accuracy_block(rep: dict) -> dict[str, Any]:
    def errs(block):
        e = block.get("errors_mm", {})
        out = {ax: {"mean": e.get(ax, {}).get("mean"), "max": e.get(ax, {}).get("max")}
               for ax in ("x", "y", "z", "xyz")}
        out["n"] = e.get("n")
        return out
    def block(b):
        det = b.get("detection", {})
        return {"n_gt": det.get("n_gt"), "tp": det.get("tp"), "fp": det.get("fp"), "precision": det.get("precision"),
                "recall": det.get("recall"), "f1": det.get("f1"), "hit_rate": b.get("strike", {}).get("hit_rate"),
                "errors_mm": errs(b)}
    return {**block(rep), "unflagged": block(rep.get("unflagged", {})),
            "per_target": [{"scene": p["scene"], "gt_id": p["gt_id"], "error_mm": p["error_mm"]}
                           for p in rep["per_target"] if p["match"] == "tp"]}


ONE_PROCESS = "nir, one process"      # `run_segmenter`'s name for `nir` and the locator without the helper
                                      # process (`workers=1`)


def _locator(calib: StereoCalibration, segmenter="nir", config: LocatorConfig = LocatorConfig()) -> Locator:
    if segmenter == ONE_PROCESS:
        from .segmentation.base import ScaleHint
        from .segmentation.nir import NirSegmenter
        segmenter = NirSegmenter(scale=ScaleHint(calib.left.fx, config.depth_range_mm), workers=1)
        return Locator(StereoRig.from_calibration(calib, warn=False), segmenter=segmenter, config=config, workers=1)
    return Locator(StereoRig.from_calibration(calib, warn=False), segmenter=segmenter, config=config)


def stage_scenes(cache: SceneCache, cfg: BenchConfig) -> list[BenchScene]:
    roi = centred_roi(cfg.roi_wh)
    return [cache.get(seed=cfg.seed + i, n_larvae=cfg.n_larvae, roi=roi, preset=cfg.preset)
            for i in range(cfg.n_scenes)]


# ------------------------------------------------------------------ stages
def run_segmenter(scenes: list[BenchScene], cfg: BenchConfig, segmenter: str = "nir", *, gt_masks: bool = False,
                  memo: dict | None = None, progress=_null_progress) -> dict[str, Any]:
    """Timed locate runs of every scene: ``{"runs", "timings_ms", "accuracy", "dets"}``.

    ``memo`` (a dict) keeps the result per ``(segmenter, gt_masks)`` so that
    two sections share the same runs.
    """
    key = (segmenter, gt_masks)
    if memo is not None and key in memo:
        return memo[key]
    runs, dets = [], []
    if segmenter != ONE_PROCESS:
        from .helper import wait_until_ready
        wait_until_ready()                 # timed runs all share the frame with the helper (if it can run)
    label = "ground-truth masks" if gt_masks else f"{segmenter} segmenter"
    with progress(f"locate: {label}", len(scenes)) as advance:
        for s in scenes:
            r, d = time_locate(_locator(s.calib, segmenter), s, repeats=cfg.repeats, warmup=cfg.warmup,
                               gt_masks=gt_masks)
            runs += r
            dets.append(d)
            advance()
    res = {"runs": len(runs), "timings_ms": stage_summary(runs), "accuracy": accuracy(scenes, dets), "dets": dets}
    if memo is not None:
        memo[key] = res
    return res


def run_interleaved(scenes: list[BenchScene], cfg: BenchConfig, segmenters: tuple[str, ...], *,
                    memo: dict | None = None, progress=_null_progress) -> dict[str, dict[str, Any]]:
    """`run_segmenter` of several segmenters, taking turns run by run on each scene (fair on a machine whose
    speed drifts); kept in `memo` as `run_segmenter` keeps them."""
    if memo is not None and all((seg, False) in memo for seg in segmenters):
        return {seg: memo[(seg, False)] for seg in segmenters}
    from .helper import wait_until_ready
    wait_until_ready()
    runs: dict[str, list] = {seg: [] for seg in segmenters}
    dets: dict[str, list] = {seg: [] for seg in segmenters}
    with progress(f"locate: {', '.join(segmenters)}, taking turns", len(scenes)) as advance:
        for s in scenes:
            locs = {seg: _locator(s.calib, seg) for seg in segmenters}
            for seg, loc in locs.items():                       # warm-up
                time_locate(loc, s, repeats=0, warmup=cfg.warmup)
            last = {}
            for _ in range(cfg.repeats):
                for seg, loc in locs.items():
                    r, last[seg] = time_locate(loc, s, repeats=1, warmup=0)
                    runs[seg] += r
            for seg in segmenters:
                dets[seg].append(last[seg])
            advance()
    out = {}
    for seg in segmenters:
        out[seg] = {"runs": len(runs[seg]), "timings_ms": stage_summary(runs[seg]),
                    "accuracy": accuracy(scenes, dets[seg]), "dets": dets[seg]}
        if memo is not None:
            memo[(seg, False)] = out[seg]
    return out


def bench_stages(scenes: list[BenchScene], cfg: BenchConfig, *, memo: dict | None = None,
                 progress=_null_progress) -> dict[str, Any]:
    """Per-stage timings and accuracy of the NIR pipeline and of the pipeline on ground-truth masks."""
    out: dict[str, Any] = {"image_wh": list(scenes[0].calib.image_size_wh), "roi": centred_roi(cfg.roi_wh),
                           "n_scenes": len(scenes), "repeats": cfg.repeats, "warmup": cfg.warmup,
                           "runs": {}, "timings_ms": {}, "accuracy": {}}
    both = run_interleaved(scenes, cfg, ("nir", ONE_PROCESS), memo=memo, progress=progress)
    for label, seg, gt in (("nir", "nir", False), ("nir_one_process", ONE_PROCESS, False),
                           ("gt_masks", "nir", True)):
        r = both[seg] if not gt else run_segmenter(scenes, cfg, seg, gt_masks=gt, memo=memo, progress=progress)
        out["runs"][label] = r["runs"]
        out["timings_ms"][label] = r["timings_ms"]
        out["accuracy"][label] = _no_per_target(r["accuracy"])
    out["reference"] = reference_comparison(out)
    return out


def reference_comparison(stages: dict) -> dict[str, Any]:
    """Our medians and mean errors beside the reference's (ours / reference as ``ratio``)."""
    t = stages["timings_ms"]["nir"]
    e = stages["accuracy"]["nir"]["errors_mm"]
    rows = {"total_ms": (t["total"]["median"], REFERENCE["total_ms"]),
            "segment_ms": (t["segment"]["median"], REFERENCE["segment_ms"])}
    for ax in ("x", "y", "z"):
        rows[f"mean_error_{ax}_mm"] = (e[ax]["mean"], REFERENCE["mean_error_mm"][ax])
    maxes = [e[ax]["max"] for ax in ("x", "y", "z") if e[ax]["max"] is not None]
    rows["max_error_mm"] = (max(maxes) if maxes else None, REFERENCE["max_error_mm"])
    return {k: {"ours": a, "reference": b, "ratio": (a / b if a is not None else None)} for k, (a, b) in rows.items()}


# --------------------------------------------------------------- baselines
def bench_baselines(scenes: list[BenchScene], cfg: BenchConfig, *, memo: dict | None = None,
                    progress=_null_progress) -> dict[str, Any]:
    """Otsu segmenter, SGBM depth at the strike points, thinning methods, learned segmenter."""
    out: dict[str, Any] = {}
    per = {seg: run_segmenter(scenes, cfg, seg, memo=memo, progress=progress) for seg in ("nir", "otsu", "maskrcnn")}
    out["segmenters"] = {k: {"timings_ms": v["timings_ms"], "accuracy": _no_per_target(v["accuracy"])}
                         for k, v in per.items()}
    out["sgbm"] = bench_sgbm(scenes, per["nir"]["accuracy"], cfg, progress=progress)
    out["sgbm"]["ours_total_ms"] = per["nir"]["timings_ms"]["total"]["median"]
    masks = [inst.mask for d in per["nir"]["dets"] for inst in [t.instance for t in d.targets] + d.rejected]
    out["thinning"] = bench_thinning(masks, repeats=cfg.repeats, progress=progress)
    out["learned"] = bench_learned(scenes[0])
    return out


def _no_per_target(acc: dict) -> dict:
    return {k: v for k, v in acc.items() if k != "per_target"}


def sgbm_matcher(rig: StereoRig, depth_range_mm=(400.0, 600.0), *, block_px: int = 5):
    """A StereoSGBM whose disparity search covers ``rig.disparity_range_px(depth_range_mm)``."""
    dmin, dmax = rig.disparity_range_px(depth_range_mm)
    m0 = int(np.floor(dmin)) - 2
    nd = int(np.ceil((np.ceil(dmax) + 2 - m0) / 16.0)) * 16
    return cv2.StereoSGBM_create(minDisparity=m0, numDisparities=nd, blockSize=block_px,
                                 P1=8 * block_px ** 2, P2=32 * block_px ** 2, disp12MaxDiff=1,
                                 uniquenessRatio=5, speckleWindowSize=100, speckleRange=2,
                                 mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY), m0


def sample_disparity(disp16: np.ndarray, points_xy: np.ndarray, min_disparity: int) -> np.ndarray:
    """Bilinear disparity (px) of an SGBM map (int16, 1/16 px) at points; NaN where invalid."""
    H, W = disp16.shape
    out = np.full(len(points_xy), np.nan)
    for i, (x, y) in enumerate(np.asarray(points_xy, float)):
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        if not (0 <= x0 < W - 1 and 0 <= y0 < H - 1):
            continue
        q = disp16[y0:y0 + 2, x0:x0 + 2].astype(float) / 16.0
        if np.all(q >= min_disparity):
            fx, fy = x - x0, y - y0
            out[i] = (q[0, 0] * (1 - fx) * (1 - fy) + q[0, 1] * fx * (1 - fy)
                      + q[1, 0] * (1 - fx) * fy + q[1, 1] * fx * fy)
        else:
            v = disp16[int(round(y)), int(round(x))] / 16.0
            out[i] = v if v >= min_disparity else np.nan
    return out


def bench_sgbm(scenes: list[BenchScene], ours: dict, cfg: BenchConfig, *, progress=_null_progress) -> dict:
    """OpenCV StereoSGBM on the rectified full frame, read at the *ground-truth* strike points."""
    our_err = {(p["scene"], p["gt_id"]): p["error_mm"] for p in ours["per_target"] if p["error_mm"] is not None}
    errs_sgbm, errs_ours_same, t_rect, t_sgbm, n_gt = [], [], [], [], 0
    skipped = None
    with progress("baselines: SGBM", len(scenes)) as advance:
        for s in scenes:
            rig = StereoRig.from_calibration(s.calib, warn=False)
            if rig.vertical or rig.baseline_sign < 0:
                skipped = "SGBM needs a horizontal rig with the right camera at +x"
                break
            t = time.perf_counter()
            L, R = rig.rectify_image(s.left, "left"), rig.rectify_image(s.right, "right")
            t_rect.append(1e3 * (time.perf_counter() - t))
            matcher, m0 = sgbm_matcher(rig)
            t = time.perf_counter()
            D = matcher.compute(L, R)
            t_sgbm.append(1e3 * (time.perf_counter() - t))
            larvae = s.gt["larvae"]
            n_gt += len(larvae)
            if not larvae:
                advance()
                continue
            px = np.array([lv["left_px"] for lv in larvae], float)
            p_rect = rig.rectify_points(px, "left")
            d = sample_disparity(D, p_rect, m0)
            X = triangulate(p_rect, d, rig)
            for lv, x in zip(larvae, X):
                if np.all(np.isfinite(x)):
                    errs_sgbm.append(x - np.asarray(lv["strike_point_mm"], float))
                    e = our_err.get((s.name, lv["id"]))
                    if e is not None:
                        errs_ours_same.append(np.asarray(e, float))
            advance()
    if skipped:
        return {"skipped": skipped}
    es = np.array(errs_sgbm, float).reshape(-1, 3)
    eo = np.array([p["error_mm"] for p in ours["per_target"] if p["error_mm"] is not None], float).reshape(-1, 3)
    ec = np.array(errs_ours_same, float).reshape(-1, 3)

    def st(e):
        return {ax: {"mean": float(np.mean(np.abs(e[:, k]))) if len(e) else None,
                     "max": float(np.max(np.abs(e[:, k]))) if len(e) else None}
                for k, ax in enumerate("xyz")} | {"n": int(len(e))}
    return {"n_gt": n_gt, "note": "SGBM disparity read at the ground-truth strike point (given the true 2D point)",
            "rectify_full_ms": summarize(t_rect), "sgbm_ms": summarize(t_sgbm),
            "sgbm_errors_mm": st(es), "ours_errors_mm": st(eo), "ours_on_sgbm_valid_errors_mm": st(ec)}


def bench_thinning(masks: list[np.ndarray], *, repeats: int = 3, progress=_null_progress) -> dict[str, Any]:
    """Per-mask time (ms) of pestloc's thinning against scikit-image and OpenCV on the same masks."""
    from skimage.morphology import skeletonize

    from .skeleton import thin
    masks = [np.ascontiguousarray(m, bool) for m in masks if m.any()]
    methods: dict[str, Callable] = {
        "pestloc improved (ours)": lambda m: thin(m, "improved"),
        "pestloc zhang_suen": lambda m: thin(m, "zhang_suen"),
        "skimage skeletonize": lambda m: skeletonize(m),
    }
    if hasattr(cv2, "ximgproc"):
        methods["cv2.ximgproc ZHANGSUEN"] = lambda m: cv2.ximgproc.thinning(
            m.astype(np.uint8) * 255, thinningType=cv2.ximgproc.THINNING_ZHANGSUEN)
        methods["cv2.ximgproc GUOHALL"] = lambda m: cv2.ximgproc.thinning(
            m.astype(np.uint8) * 255, thinningType=cv2.ximgproc.THINNING_GUOHALL)
    out: dict[str, Any] = {"n_masks": len(masks),
                           "median_mask_px": int(np.median([m.sum() for m in masks])) if masks else 0,
                           "methods": {}}
    if not masks:
        out["skipped"] = "no masks"
        return out
    with progress("baselines: thinning", len(methods)) as advance:
        for name, fn in methods.items():
            fn(masks[0])  # warm-up (JIT)
            per = []
            for m in masks:
                best = np.inf
                for _ in range(repeats):
                    t = time.perf_counter()
                    fn(m)
                    best = min(best, time.perf_counter() - t)
                per.append(1e3 * best)
            out["methods"][name] = {"median_ms_per_mask": float(np.median(per)), "sum_ms": float(np.sum(per))}
            advance()
    ref = out["methods"]["pestloc improved (ours)"]["sum_ms"]
    for v in out["methods"].values():
        v["ratio_to_ours"] = v["sum_ms"] / ref if ref > 0 else None
    return out


def bench_learned(scene: BenchScene, checkpoint: str | None = None) -> dict[str, Any]:
    """torch vs ONNX Runtime for the learned segmenter on one frame (torch only with a checkpoint).

    The shipped model is an ONNX file; its torch checkpoint is not part of
    the package, so the torch side runs only when ``checkpoint`` (a
    ``pestloc train`` checkpoint) is given, e.g. by benchmarks/bench_maskrcnn.py.
    """
    from .segmentation.base import ScaleHint
    from .segmentation.maskrcnn import MaskRcnnSegmenter
    fx = scene.calib.left.fx
    scale = ScaleHint(fx, (400.0, 600.0))
    makers = {"onnx": lambda: MaskRcnnSegmenter(scale=scale)}
    if checkpoint is not None and importlib.util.find_spec("torch") is not None:
        def _torch():
            from .learn.model import TorchRunner, load_checkpoint
            model, mcfg, _ = load_checkpoint(checkpoint)
            return MaskRcnnSegmenter(runner=TorchRunner(model, mcfg), in_channels=mcfg.in_channels, scale=scale)
        makers["torch"] = _torch
    out: dict[str, Any] = {}
    for runtime, make in makers.items():
        try:
            seg = make()
            seg.segment(scene.left)
            t = time.perf_counter()
            seg.segment(scene.left)
            out[runtime] = {"segment_ms": 1e3 * (time.perf_counter() - t)}
        except Exception as e:  # no model file, a broken install
            out[runtime] = {"skipped": f"{type(e).__name__}: {e}"[:200]}
    if "torch" not in makers:
        out["torch"] = {"skipped": "no torch checkpoint given (benchmarks/bench_maskrcnn.py --checkpoint)"}
    if "segment_ms" in out.get("torch", {}) and "segment_ms" in out.get("onnx", {}):
        out["ratio_onnx_to_torch"] = out["onnx"]["segment_ms"] / out["torch"]["segment_ms"]
    return out


# ----------------------------------------------------------------- scaling
def bench_scaling(cache: SceneCache, cfg: BenchConfig, *, progress=_null_progress) -> dict[str, Any]:
    """Cost of a locate run against larvae per pair and against image size (median ms per stage)."""
    out: dict[str, Any] = {"roi_wh": list(cfg.roi_wh) if cfg.roi_wh else None, "larvae": [], "size": []}
    roi = centred_roi(cfg.roi_wh)
    with progress("scaling: larvae", len(cfg.larvae_counts)) as advance:
        for n in cfg.larvae_counts:
            s = cache.get(seed=cfg.seed, n_larvae=n, roi=roi, preset=cfg.preset)
            runs, det = time_locate(_locator(s.calib), s, repeats=cfg.repeats, warmup=cfg.warmup)
            out["larvae"].append({"n_larvae": n, "n_gt": len(s.gt["larvae"]), "n_targets": len(det.targets),
                                  "timings_ms": stage_summary(runs)})
            advance()
    with progress("scaling: image size", len(cfg.scales)) as advance:
        for k in cfg.scales:
            s = cache.get(seed=cfg.seed, n_larvae=cfg.rig_larvae, scale=k, roi=centred_roi(cfg.roi_wh, k),
                          preset=cfg.preset)
            runs, det = time_locate(_locator(s.calib), s, repeats=cfg.repeats, warmup=cfg.warmup)
            w, h = s.calib.image_size_wh
            out["size"].append({"scale": k, "image_wh": [w, h], "megapixels": w * h / 1e6,
                                "n_targets": len(det.targets), "timings_ms": stage_summary(runs),
                                "accuracy": _no_per_target(accuracy([s], [det]))})
            advance()
    return out


def plot_scaling(scaling: dict):
    """A matplotlib Figure (Agg) of median stage times against larvae and against megapixels."""
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    fig = Figure(figsize=(10, 4), dpi=100)
    axes = fig.subplots(1, 2)
    for ax, rows, xkey, xlabel in ((axes[0], scaling["larvae"], "n_larvae", "larvae per pair"),
                                   (axes[1], scaling["size"], "megapixels", "image size (megapixels per view)")):
        x = [r[xkey] for r in rows]
        for key in ("total", "segment", "strike", "match", "triangulate", "decode"):
            y = [r["timings_ms"][key]["median"] for r in rows]
            ax.plot(x, y, marker="o", label=key)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("median ms per pair")
        ax.grid(True, alpha=0.3)
    axes[0].set_title("cost vs larvae per pair")
    axes[1].set_title("cost vs image size")
    axes[1].legend(fontsize=8)
    roi = scaling.get("roi_wh")
    fig.suptitle("pestloc locate, synthetic pairs" + (f" (centred ROI {roi[0]}x{roi[1]} at 1x)" if roi else ""))
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------ memory
_MEMORY_CHILD = r"""
import json, resource, sys, time, tracemalloc
import numpy as np
def ru_mb():
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 2**20 if sys.platform == "darwin" else r / 1024
def status_mb(key):
    try:
        for line in open("/proc/self/status"):
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None
def peak_mb():  # VmHWM: this process image's own peak (ru_maxrss keeps the parent's peak across exec)
    v = status_mb("VmHWM")
    return v if v is not None else ru_mb()
def reset_peak():
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False
from pestloc.io import calibration_from_dict
from pestloc.pipeline import Locator
from pestloc.rectification import StereoRig
d = np.load(sys.argv[1])
left, right = d["left"], d["right"]
calib = calibration_from_dict(json.loads(str(d["calib"])))
loc = Locator(StereoRig.from_calibration(calib, warn=False), segmenter=sys.argv[2])
out = {"setup_rss_mb": status_mb("VmRSS"), "setup_peak_rss_mb": peak_mb(), "peak_source":
       "VmHWM" if status_mb("VmHWM") is not None else "ru_maxrss"}
resettable = reset_peak()
t = time.perf_counter(); det = loc.locate(left, right); out["first_locate_ms"] = 1e3 * (time.perf_counter() - t)
out["first_locate_peak_rss_mb"] = peak_mb()
before = status_mb("VmRSS")
resettable = reset_peak() and resettable
t = time.perf_counter(); det = loc.locate(left, right); out["locate_ms"] = 1e3 * (time.perf_counter() - t)
out["locate_peak_rss_mb"] = peak_mb()
out["locate_increment_mb"] = (out["locate_peak_rss_mb"] - before) if resettable and before is not None else None
tracemalloc.start()
det = loc.locate(left, right)
out["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
tracemalloc.stop()
out["peak_resettable"] = resettable
out["peak_rss_mb"] = peak_mb() if not resettable else max(out["setup_peak_rss_mb"], out["first_locate_peak_rss_mb"],
                                                           out["locate_peak_rss_mb"])
out["n_targets"] = len(det.targets)
out["image_mb"] = (left.nbytes + right.nbytes) / 2**20
print(json.dumps(out))
"""


def bench_memory(scene: BenchScene, *, segmenter: str = "nir", timeout_s: float = 600.0) -> dict[str, Any]:
    """Peak resident memory of a fresh process that locates one pair (MB).

    The child loads the pair and builds the `Locator` (``setup_rss_mb``,
    ``setup_peak_rss_mb``), locates once (``first_locate_peak_rss_mb``: also
    loads the JIT kernels), once more (``locate_peak_rss_mb``;
    ``locate_increment_mb`` = that peak - the resident memory just before),
    and once under ``tracemalloc`` (``tracemalloc_peak_mb``: the Python and
    NumPy allocations of one locate). Peaks are Linux's ``VmHWM``, reset
    before each locate through ``/proc/self/clear_refs``; elsewhere
    ``ru_maxrss`` (``peak_source``), which only gives the process's peak.
    """
    with tempfile.TemporaryDirectory(prefix="pestloc-bench-mem-") as tmp:
        path = Path(tmp) / "pair.npz"
        np.savez(path, left=scene.left, right=scene.right, calib=json.dumps(calibration_to_dict(scene.calib)))
        proc = subprocess.run([sys.executable, "-c", _MEMORY_CHILD, str(path), segmenter], capture_output=True,
                              text=True, timeout=timeout_s)
    if proc.returncode != 0:
        return {"error": (proc.stderr.strip().splitlines() or ["child failed"])[-1][:300]}
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    out["image_wh"] = list(scene.calib.image_size_wh)
    out["segmenter"] = segmenter
    return out


# --------------------------------------------------------------------- rig
def bench_rig(cache: SceneCache, cfg: BenchConfig, *, scaling: dict | None = None,
              progress=_null_progress) -> dict[str, Any]:
    """Accuracy of the reference rig against working depth and against image resolution.

    Depth: one scene of ``rig_larvae`` larvae per band, located with the
    depth range set to that band. Beside the measured errors, the
    geometry's own sensitivity: ``dz_per_px_mm`` = Z^2 / (f B), the depth
    change of a one-pixel disparity error, and ``dxy_per_px_mm`` = Z / f.
    Resolution: the scaling section's size scenes (reused when given).
    """
    out: dict[str, Any] = {"depth": [], "resolution": []}
    with progress("rig: depth", len(cfg.depth_bands_mm)) as advance:
        for lo, hi in cfg.depth_bands_mm:
            s = cache.get(seed=cfg.seed + 100, n_larvae=cfg.rig_larvae, roi=centred_roi(cfg.roi_wh),
                          preset=cfg.preset, depth_range_mm=(lo, hi))
            loc = _locator(s.calib, config=LocatorConfig(depth_range_mm=(lo * 0.95, hi * 1.05)))
            det = loc.locate(s.left, s.right)
            z = 0.5 * (lo + hi)
            fb = loc.rig.f_rect * loc.rig.baseline_mm
            out["depth"].append({"band_mm": [lo, hi], "disparity_px": fb / z, "dz_per_px_mm": z * z / fb,
                                 "dxy_per_px_mm": z / loc.rig.fx_rect,
                                 "accuracy": _no_per_target(accuracy([s], [det]))})
            advance()
    if scaling is not None and scaling.get("size"):
        rows = scaling["size"]
    else:
        rows = []
        for k in cfg.scales:
            s = cache.get(seed=cfg.seed, n_larvae=cfg.rig_larvae, scale=k, roi=centred_roi(cfg.roi_wh, k),
                          preset=cfg.preset)
            det = _locator(s.calib).locate(s.left, s.right)
            rows.append({"scale": k, "image_wh": list(s.calib.image_size_wh),
                         "accuracy": _no_per_target(accuracy([s], [det]))})
    B = scaled_calibration(1.0).baseline_mm
    for r in rows:
        f = scaled_calibration(r["scale"]).left.fx
        out["resolution"].append({"scale": r["scale"], "image_wh": r["image_wh"], "focal_px": f,
                                  "dz_per_px_mm_at_500": 500.0 ** 2 / (f * B), "dxy_per_px_mm_at_500": 500.0 / f,
                                  "accuracy": r["accuracy"]})
    return out


# ------------------------------------------------------------------ report
def run_benchmark(cfg: BenchConfig, cache: SceneCache, *, sections=SECTIONS, progress=_null_progress,
                  quick: bool = False) -> dict[str, Any]:
    """Run the chosen sections; returns the BENCH.json dict."""
    bad = [s for s in sections if s not in SECTIONS]
    if bad:
        raise ValueError(f"sections must be among {list(SECTIONS)}, got {bad}")
    import os
    import platform
    t0 = time.perf_counter()
    rep: dict[str, Any] = {"format": BENCH_FORMAT, "synthetic": True, "quick": quick,
                           "config": {k: v for k, v in cfg.__dict__.items()},
                           "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                                       "opencv": cv2.__version__, "opencv_threads": cv2.getNumThreads(),
                                       "numpy": np.__version__, "platform": platform.platform(),
                                       "loadavg_start": list(os.getloadavg()) if hasattr(os, "getloadavg") else None},
                           "reference": REFERENCE}
    scenes = stage_scenes(cache, cfg) if ("stages" in sections or "baselines" in sections
                                          or "memory" in sections) else []
    memo: dict = {}
    if "stages" in sections:
        rep["stages"] = bench_stages(scenes, cfg, memo=memo, progress=progress)
    if "baselines" in sections:
        rep["baselines"] = bench_baselines(scenes, cfg, memo=memo, progress=progress)
    if "scaling" in sections:
        rep["scaling"] = bench_scaling(cache, cfg, progress=progress)
    if "memory" in sections:
        rep["memory"] = bench_memory(scenes[0])
    if "rig" in sections:
        rep["rig"] = bench_rig(cache, cfg, scaling=rep.get("scaling"), progress=progress)
    rep["machine"]["loadavg_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    from .helper import status
    rep["machine"]["helper"] = status()
    rep["scenes_rendered"] = cache.rendered
    rep["wall_s"] = time.perf_counter() - t0
    return rep


def to_json_ready(obj):
    """Drop private / non-JSON values (Detections, arrays) from a report."""
    if isinstance(obj, dict):
        return {str(k): to_json_ready(v) for k, v in obj.items() if k != "dets"}
    if isinstance(obj, (list, tuple)):
        return [to_json_ready(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.ndarray):
        return to_json_ready(obj.tolist())
    return obj
