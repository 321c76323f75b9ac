"""3D accuracy of the pipeline on generated scenes with the true masks (`truth` segmenter).

Renders each scene once and caches it on disk (``--cache``, default
/tmp/acc_cache), then locates every larva with its ground-truth mask and
prints, on the unflagged larvae: per-axis mean/max |error|, the larvae
whose 3D error exceeds 1 mm (with their ground-truth flags, radius, depth
and leaf slope), the actual error spread over the predicted ``sigma_mm``
per axis, the signed Z error by body-radius band, the pixel-locking bins
(disparity error binned by the true disparity's fractional part) and the
strike point's image error over the true body width (also with the 2D
arc-length midpoint, ``arc_length_3d=False``).

Seed sets (scenes: ``PRESETS["default"]``, ``default_calibration(rng=0)``,
ROI 1400x1000 at (800, 500), n_larvae=3):

* ``tune``   seeds 2000-2099 (the set the methods were tuned on)
* ``report`` seeds 3000-3199 (reported, >= 300 unflagged larvae)
* ``ci``     seeds 4000-4011 (tests/test_accuracy_truth.py)
* ``lock``   seeds 6000-6599 (~900 larvae: enough per tenth of a pixel for the
  pixel-locking bins, whose means carry about 0.15 px / sqrt(n) of each
  larva's own depth error; rendering them takes ~40 min on 2 cores, once)

Usage::

    nice -n 19 .venv/bin/python benchmarks/accuracy_truth.py --set report
    nice -n 19 .venv/bin/python benchmarks/accuracy_truth.py --set report --centroid   # vs centroid matching
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

ROI = (800, 500, 1400, 1000)
N_LARVAE = 3
SEED_SETS = {
    "tune": list(range(2000, 2100)),
    "report": list(range(3000, 3200)),
    "ci": list(range(4000, 4012)),
    "lock": list(range(6000, 6600)),
}
BANDS = ((0.75, 1.25), (1.25, 1.75), (1.75, 2.25))


def calibration():
    from pestloc.synthetic import default_calibration
    from pestloc.synthetic.rig import roi_calibration
    return roi_calibration(default_calibration(rng=0), ROI)


def load_scene(seed: int, cache: Path | None):
    """(left, right, left_instances, gt) of one scene, rendered once and cached as .npz."""
    f = None if cache is None else Path(cache) / f"default_{ROI[2]}x{ROI[3]}_n{N_LARVAE}_{seed}.npz"
    if f is not None and f.exists():
        z = np.load(f)
        return z["left"], z["right"], z["left_instances"], json.loads(str(z["gt"]))
    from pestloc.synthetic import PRESETS, default_calibration, make_scene
    s = make_scene(PRESETS["default"], calib=default_calibration(rng=0), roi=ROI, rng=seed, n_larvae=N_LARVAE)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, left=s.left, right=s.right, left_instances=s.left_instances,
                            gt=json.dumps(s.gt))
        tmp.replace(f)
    return s.left, s.right, s.left_instances, s.gt


def load_right_instances(seed: int, cache: Path | None):
    """The right view's instance labels of a scene (cached apart: the main cache predates them)."""
    f = None if cache is None else Path(cache) / f"default_{ROI[2]}x{ROI[3]}_n{N_LARVAE}_{seed}_right.npz"
    if f is not None and f.exists():
        return np.load(f)["right_instances"]
    from pestloc.synthetic import PRESETS, default_calibration, make_scene
    s = make_scene(PRESETS["default"], calib=default_calibration(rng=0), roi=ROI, rng=seed, n_larvae=N_LARVAE)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, right_instances=s.right_instances)
        tmp.replace(f)
    return s.right_instances


def larva_geometry(seed: int) -> list[dict]:
    """Leaf slope (deg, leaf normal vs the left camera's axis) and layout case of each larva of a scene.

    Re-runs the generator's layout with the scene's seed (no rendering).
    """
    from pestloc.synthetic import PRESETS
    from pestloc.synthetic.layout import Layout
    cfg = PRESETS["default"]
    rng = np.random.default_rng(seed)
    s_layout = rng.integers(0, 2**63 - 1, size=5)[0]
    lay = Layout(cfg, calibration(), np.random.default_rng(s_layout))
    lay.make_leaves()
    lay.make_distractors()
    lay.make_larvae(N_LARVAE)
    out = []
    for lv in lay.larvae:
        j = len(lv.uv) // 2
        n = lay.leaves[lv.leaf_index].normal(lv.uv[j:j + 1, 0], lv.uv[j:j + 1, 1])[0]
        slope = float(np.degrees(np.arccos(min(1.0, abs(n[2]) / np.linalg.norm(n)))))
        out.append({"slope_deg": slope, "case": lv.case})
    return out


def _match_gt(t, labels, gts):
    return gts.get(t.instance.majority_label(labels))


def evaluate(seeds, *, cache: Path | None = Path("/tmp/acc_cache"), config=None, progress: bool = False,
             centroid: bool = False) -> dict:
    """Locate every larva of the scenes with its true mask; per-larva records of the unflagged ones.

    ``centroid``: also pass the right view's true instances (centroid pairs), and count a target
    located by the centroid fallback (``low_match`` + ``centroid_match``) as located.
    """
    from pestloc.pipeline import BLOCKING_FLAGS, Locator, LocatorConfig
    from pestloc.rectification import StereoRig
    from pestloc.segmentation.base import instances_from_labels
    rig = StereoRig.from_calibration(calibration())
    loc = Locator(rig, segmenter="nir", config=config or LocatorConfig())
    fb = rig.f_rect * rig.baseline_mm
    rows, pipeline_flagged, n_gt_unflagged = [], [], 0
    t_loc = 0.0
    for k, seed in enumerate(seeds):
        left, right, labels, gt = load_scene(seed, cache)
        gts = {g["id"]: g for g in gt["larvae"]}
        n_gt_unflagged += sum(not g["flags"] for g in gt["larvae"])
        right_inst = instances_from_labels(load_right_instances(seed, cache)) if centroid else None
        t0 = time.perf_counter()
        det = loc.locate(left, right, instances=instances_from_labels(labels), right_instances=right_inst)
        t_loc += time.perf_counter() - t0
        for t in det.targets:
            g = _match_gt(t, labels, gts)
            if g is None or g["flags"]:
                continue
            blocking = BLOCKING_FLAGS & set(t.flags)
            if centroid and "centroid_match" in t.flags:
                blocking = blocking - {"low_match"}
            if t.xyz_mm is None or blocking:
                # not located, or located with a flag that says not to trust it (fire is off)
                pipeline_flagged.append({"seed": seed, "id": g["id"], "flags": list(t.flags)})
                continue
            X = np.asarray(g["strike_point_mm"], float)
            d_true = fb / float((X @ rig.R1.T)[2])
            rows.append({
                "seed": seed, "id": g["id"], "err": np.asarray(t.xyz_mm) - X,
                "sigma": np.asarray(t.sigma_mm, float), "radius": g["radius_mm"], "z": X[2],
                "d_true": d_true, "d_err": float(t.disparity_px) - d_true,
                "img": (np.asarray(t.left_px) - g["left_px"]) / g["body_width_px"],
                "flags": list(t.flags), "width_px": g["body_width_px"],
            })
        if progress and (k + 1) % 20 == 0:
            print(f"  {k + 1}/{len(seeds)} scenes", file=sys.stderr, flush=True)
    return {"rows": rows, "pipeline_flagged": pipeline_flagged, "n_gt_unflagged": n_gt_unflagged,
            "locate_s": t_loc, "n_scenes": len(seeds)}


def summarise(ev: dict) -> dict:
    """The statistics the issue's goals are stated in."""
    rows = ev["rows"]
    E = np.array([r["err"] for r in rows]).reshape(-1, 3)
    S = np.array([r["sigma"] for r in rows]).reshape(-1, 3)
    n3 = np.linalg.norm(E, axis=1)
    rad = np.array([r["radius"] for r in rows])
    frac = np.array([r["d_true"] % 1.0 for r in rows])
    de = np.array([r["d_err"] for r in rows])
    img = np.abs(np.array([r["img"] for r in rows]).reshape(-1, 2))
    bands = []
    for lo, hi in BANDS:
        m = (rad >= lo) & (rad < hi) if hi < BANDS[-1][1] else (rad >= lo) & (rad <= hi)
        bands.append((lo, hi, int(m.sum()), float(E[m, 2].mean()) if m.any() else float("nan")))
    bins = []
    for b in range(10):
        m = (frac >= b / 10) & (frac < (b + 1) / 10)
        bins.append((int(m.sum()), float(de[m].mean()) if m.any() else float("nan")))
    return {
        "n": len(rows), "n_gt_unflagged": ev["n_gt_unflagged"], "n_not_located": len(ev["pipeline_flagged"]),
        "flag_counts": dict(Counter(f for r in ev["pipeline_flagged"] for f in r["flags"])),
        "mean_abs": np.abs(E).mean(axis=0), "max_abs": np.abs(E).max(axis=0), "mean_signed": E.mean(axis=0),
        "max_3d": float(n3.max()), "n_over_1mm": int((n3 > 1.0).sum()),
        "over_1mm": [dict(r, err3=float(e)) for r, e in zip(rows, n3) if e > 1.0],
        # actual spread over prediction: RMS of the normalised errors, and std(err) / RMS(sigma)
        "sigma_ratio": np.sqrt(np.mean((E / S) ** 2, axis=0)),
        "spread_over_sigma": E.std(axis=0) / np.sqrt(np.mean(S ** 2, axis=0)),
        "bands": bands, "lock_bins": bins, "d_err_mean": float(de.mean()),
        "img_mean": img.mean(axis=0), "img_max": img.max(axis=0),
        "ms_per_scene": 1e3 * ev["locate_s"] / max(ev["n_scenes"], 1),
    }


def report(s: dict, *, geometry: bool = True) -> str:
    f3 = lambda v: " / ".join(f"{x:.3f}" for x in v)  # noqa: E731
    out = [f"unflagged larvae located: {s['n']} (ground truth unflagged: {s['n_gt_unflagged']}, "
           f"not located or flagged by the pipeline: {s['n_not_located']} {s['flag_counts']})",
           f"mean |dX| / |dY| / |dZ| mm : {f3(s['mean_abs'])}",
           f"max  |dX| / |dY| / |dZ| mm : {f3(s['max_abs'])}",
           f"signed mean X / Y / Z mm   : {f3(s['mean_signed'])}",
           f"3D error > 1 mm            : {s['n_over_1mm']} (max {s['max_3d']:.3f} mm)",
           f"RMS(err/sigma) X / Y / Z   : {f3(s['sigma_ratio'])}",
           f"std(err)/RMS(sigma) X/Y/Z  : {f3(s['spread_over_sigma'])}",
           "signed Z error by radius band: " + ", ".join(
               f"{lo:.2f}-{hi:.2f} mm: {m:+.3f} (n={n})" for lo, hi, n, m in s["bands"]),
           "pixel locking, disparity error by frac(true d) (10 bins), px:",
           "  " + " ".join(f"{m:+.3f}" for _, m in s["lock_bins"]),
           "  n: " + " ".join(f"{n:d}" for n, _ in s["lock_bins"]) +
           f"   max |bin| {max(abs(m) for _, m in s['lock_bins']):.3f}, overall mean {s['d_err_mean']:+.3f}",
           f"strike point / body width, x / y: mean {s['img_mean'][0]:.3f} / {s['img_mean'][1]:.3f}, "
           f"max {s['img_max'][0]:.3f} / {s['img_max'][1]:.3f}",
           f"locate time (ROI {ROI[2]}x{ROI[3]}): {s['ms_per_scene']:.1f} ms/scene"]
    for r in s["over_1mm"]:
        extra = ""
        if geometry:
            g = larva_geometry(r["seed"])[r["id"] - 1]
            extra = f" slope {g['slope_deg']:.1f} deg, case {g['case']}"
        out.append(f"  > 1 mm: seed {r['seed']} larva {r['id']}: |e| {r['err3']:.2f} mm, e = "
                   f"{np.round(r['err'], 2).tolist()}, r {r['radius']:.2f} mm, Z {r['z']:.0f} mm, "
                   f"width {r['width_px']:.1f} px, d_err {r['d_err']:+.2f} px, flags {r['flags']}{extra}")
    return "\n".join(out)


SWEEP_ROI = (1216, 784, 640, 480)


def locking_sweep(seeds, *, n_steps: int = 10, step_mm: float = 0.02) -> dict:
    """Pixel-locking on a baseline sweep: the same one-larva scene seen with 10 baselines 0.02 mm apart.

    The true disparity moves by about 0.1 px per step, through every tenth
    of a pixel, while the scene stays the same. Each larva's mean error over
    its sweep (its systematic depth error, independent of the fractional
    part) is subtracted; the bin means of what is left are the locking.
    Larvae with ground-truth flags are skipped.
    """
    from pestloc.pipeline import Locator
    from pestloc.rectification import StereoRig
    from pestloc.segmentation.base import instances_from_labels
    from pestloc.synthetic import PRESETS, default_calibration, make_scene
    frac, dev, raw, used = [], [], [], []
    for seed in seeds:
        rows = []
        for k in range(n_steps):
            c = default_calibration(rng=0, baseline_mm=49.5 + k * step_mm)
            sc = make_scene(PRESETS["default"], calib=c, roi=SWEEP_ROI, rng=seed, n_larvae=1)
            if not sc.gt["larvae"] or sc.gt["larvae"][0]["flags"]:
                break
            g = sc.gt["larvae"][0]
            rig = StereoRig.from_calibration(sc.calib)
            det = Locator(rig, segmenter="nir").locate(sc.left, sc.right,
                                                      instances=instances_from_labels(sc.left_instances))
            if len(det.targets) != 1 or det.targets[0].disparity_px is None:
                break
            X = np.asarray(g["strike_point_mm"], float)
            d_true = rig.f_rect * rig.baseline_mm / float((X @ rig.R1.T)[2])
            rows.append((d_true, det.targets[0].disparity_px - d_true))
        if len(rows) < n_steps:
            continue
        r = np.array(rows)
        used.append(seed)
        frac.append(r[:, 0] % 1.0)
        raw.append(r[:, 1])
        dev.append(r[:, 1] - r[:, 1].mean())
    frac, dev, raw = (np.concatenate(v) if v else np.zeros(0) for v in (frac, dev, raw))
    b = np.minimum((frac * 10).astype(int), 9)
    bins = [(int((b == i).sum()), float(dev[b == i].mean()) if (b == i).any() else float("nan")) for i in range(10)]
    return {"seeds": used, "bins": bins, "raw_mean": float(raw.mean()) if raw.size else float("nan")}


def centroid_table(seeds, cache) -> str:
    """Centroid matching against template matching, on the same larvae (true masks in both views).

    * templates: the pipeline as it is (left masks only);
    * templates + centroid pairs: each search narrowed to the margin around its pair's centroid disparity;
    * centroids only: every template forced too flat (``min_texture`` = 1e9), so every target takes
      its pair's centroid disparity (the pipeline's fallback).
    """
    from pestloc.matching import MatchConfig
    from pestloc.pipeline import LocatorConfig
    runs = [("templates (ours)", dict(), False),
            ("templates + centroid pairs", dict(), True),
            ("centroids only", dict(match=MatchConfig(min_texture=1e9)), True)]
    out = [f"seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} scenes), true masks in both views, unflagged larvae",
           f"{'method':28s} {'located':>9s} {'|dX|':>7s} {'|dY|':>7s} {'|dZ|':>7s} {'max 3D':>7s} "
           f"{'>1 mm':>6s} {'ms/scene':>9s}"]
    for name, kw, centroid in runs:
        s = summarise(evaluate(seeds, cache=cache, config=LocatorConfig(**kw), centroid=centroid))
        out.append(f"{name:28s} {s['n']:4d}/{s['n_gt_unflagged']:<4d} " +
                   " ".join(f"{v:7.3f}" for v in s["mean_abs"]) +
                   f" {s['max_3d']:7.2f} {s['n_over_1mm']:6d} {s['ms_per_scene']:9.1f}")
    out.append("(mm; ms/scene: locate() on the 1400x1000 ROI, segmentation skipped: true masks)")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", default="report", choices=sorted(SEED_SETS))
    ap.add_argument("--seeds", type=int, nargs=2, metavar=("FIRST", "STOP"), help="range(FIRST, STOP) instead")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/acc_cache"))
    ap.add_argument("--sweep", type=int, nargs=2, metavar=("FIRST", "STOP"),
                    help="only the pixel-locking baseline sweep, on the one-larva scenes of range(FIRST, STOP)")
    ap.add_argument("--centroid", action="store_true",
                    help="compare centroid matching (the greenhouse robot's) with template matching")
    args = ap.parse_args(argv)
    if args.sweep:
        r = locking_sweep(range(*args.sweep))
        print(f"baseline sweep (ROI {SWEEP_ROI}, 10 baselines 49.5 + 0.02 k mm), larvae of seeds {r['seeds']}:")
        print("  error minus each larva's mean, by frac(true d), px: " +
              " ".join(f"{m:+.3f}" for _, m in r["bins"]))
        print("  n: " + " ".join(str(n) for n, _ in r["bins"]) +
              f"   max |bin| {max(abs(m) for _, m in r['bins']):.3f}")
        return 0
    seeds = list(range(*args.seeds)) if args.seeds else SEED_SETS[args.set]
    if args.centroid:
        print(centroid_table(seeds, args.cache))
        return 0
    ev = evaluate(seeds, cache=args.cache, progress=True)
    print(f"seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} scenes, default preset, n_larvae={N_LARVAE}, "
          f"ROI {ROI}, true masks)")
    print(report(summarise(ev)))
    from pestloc.pipeline import LocatorConfig
    s2 = summarise(evaluate(seeds, cache=args.cache, config=LocatorConfig(arc_length_3d=False)))
    print(f"strike point / body width with the 2D arc-length midpoint (arc_length_3d=False; issue #4), x / y: "
          f"mean {s2['img_mean'][0]:.3f} / {s2['img_mean'][1]:.3f}, max {s2['img_max'][0]:.3f} / "
          f"{s2['img_max'][1]:.3f} ({s2['n']} located)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
