"""Benchmark: pestloc.match_points against what a user would otherwise do.

On the same rectified 3072x2048 pair, for the same target points:

  ours   match_points: ZNCC, mask-shaped template, constrained disparity range,
         best_poly subpixel, confidence and LR check included
  (a)    cv2.StereoSGBM on the full frame, disparity read at the points
  (b)    cv2.StereoSGBM on a row band (and column span) around each target only
  (c)    cv2.matchTemplate(TM_CCOEFF_NORMED), same window, whole row, no constraint:
         c-int = integer argmax, c-par = plus a 3-point parabola

Prints time per target, ratio against ours, the disparity error and the depth error it
makes (Z = f_rect B / d) at the true points.

Without arguments it builds its own exactly warped synthetic pair (textured
background plane plus larva-like elliptical patches, each at its own known
fractional disparity, Fourier-shifted so the ground truth is exact, with a gain
and offset between the cameras and sensor noise). ``--scenes DIR`` instead
reads generator scenes (``scene_*/left.png, right.png, calib.json, gt.json``,
see /work/shared/INTERFACES.md), rectifies them with the scene's calibration
and takes the ground-truth disparity from ``gt.json``'s ``left_px``/``right_px`` (the
strike point); windows are sized like the pipeline's (2 body widths + 8 px, square) and
"ours" uses the body core (instance mask eroded by a quarter body width; the whole-body
mask is shown too: its silhouette pulls the disparity towards the body axis's).

    .venv/bin/python benchmarks/bench_matching.py [--targets 24] [--seed 0] [--scenes DIR]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from pestloc.matching import MatchConfig, match_points

IMAGE_WH = (3072, 2048)
FX_RECT, BASELINE_MM = 2528.0, 49.5
DRANGE = (FX_RECT * BASELINE_MM / 600.0, FX_RECT * BASELINE_MM / 400.0)   # ~208.6 .. 312.8
WINDOW = (121, 41)                     # (w, h): a horizontal larva, body width ~25 px + margin


def _texture(rng, shape_hw, blur_px):
    H, W = shape_hw
    F = np.fft.fft2(rng.standard_normal((H, W)))
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    F *= np.exp(-2 * (np.pi * blur_px) ** 2 * (fx**2 + fy**2))
    return F / np.real(np.fft.ifft2(F)).std()


def _shift(F, dx):
    fx = np.fft.fftfreq(F.shape[1])[None, :]
    return np.real(np.fft.ifft2(F * np.exp(-2j * np.pi * fx * dx)))


def synthetic_pair(n_targets: int, seed: int):
    """Rectified pair with exact disparities; returns left, right, points, masks, d_true."""
    rng = np.random.default_rng(seed)
    W, H = IMAGE_WH
    d_bg = DRANGE[0] + 4.37                                  # background leaf at ~590 mm
    Fbg = _texture(rng, (H, W), 1.3)
    left = _shift(Fbg, d_bg) * 25 + 110
    right = _shift(Fbg, 0.0) * 25 + 110
    pts, masks, d_true = [], [], []
    w, h = WINDOW
    a_px, b_px, edge_px = 52.0, 13.0, 1.5                    # body half-length/-width, soft edge
    mw, mh = w // 2 + 8, h // 2 + 8                          # local region half-size
    uu, vv = np.meshgrid(np.arange(-mw, mw + 1.0), np.arange(-mh, mh + 1.0))
    ph, pw = 64, 512                                         # local periodic patch texture
    cy, cx = ph // 2, pw // 2
    src = (slice(cy - mh, cy + mh + 1), slice(cx - mw, cx + mw + 1))

    def alpha(du):                                           # soft ellipse; du = x - centre
        r = np.hypot((du) / a_px, vv / b_px)
        return np.clip(0.5 - (r - 1) * b_px / edge_px, 0, 1)

    for k in range(n_targets):
        d = rng.uniform(DRANGE[0] + 12, DRANGE[1] - 4)
        x = int(rng.uniform(400 + 60, W - 100))
        y = int(60 + (H - 120) * (k + 0.5) / n_targets)
        di = int(np.floor(d))
        Fp = _texture(rng, (ph, pw), 1.0)
        pl = (_shift(Fp, 0.0) * 35 + 150)[src]               # larva brighter than the leaf
        pr = (_shift(Fp, -(d - di)) * 35 + 150)[src]         # right(x) = left(x + d)
        al, ar = alpha(uu), alpha(uu - (d - di))             # right edge moved by d exactly
        sl = (slice(y - mh, y + mh + 1), slice(x - mw, x + mw + 1))
        sr = (slice(y - mh, y + mh + 1), slice(x - di - mw, x - di + mw + 1))
        left[sl] = (1 - al) * left[sl] + al * pl
        right[sr] = (1 - ar) * right[sr] + ar * pr
        pts.append((float(x), float(y)))
        masks.append(al[8:8 + h, 8:8 + w] > 0.5)
        d_true.append(d)
    right = 0.92 * right + 6                                 # camera gain/offset difference
    left += rng.normal(0, 2.0, left.shape)
    right += rng.normal(0, 2.0, right.shape)
    to8 = lambda a: np.clip(np.rint(a), 0, 255).astype(np.uint8)   # noqa: E731
    return to8(left), to8(right), np.array(pts), masks, np.array(d_true)


def _scene_window(body_width_px: float) -> tuple[int, int]:
    """Square window as the pipeline sizes it: 2 body widths + 2 x 4 px, odd, 15..81."""
    win = int(np.clip(round(2.0 * body_width_px + 8), 15, 81)) | 1
    return win, win


def scene_pairs(folder: Path):
    """Yield benchmark cases from generator scenes (all larvae with a visible mask)."""
    from pestloc.io import read_calibration, read_image, read_json
    from pestloc.matching import window_mask
    from pestloc.rectification import StereoRig
    from pestloc.triangulation import project_points_rect
    for sd in sorted(p for p in folder.iterdir() if (p / "gt.json").exists()):
        rig = StereoRig.from_calibration(read_calibration(sd / "calib.json"), warn=False)
        left = read_image(sd / "left.png", flags=cv2.IMREAD_GRAYSCALE)
        right = read_image(sd / "right.png", flags=cv2.IMREAD_GRAYSCALE)
        lr, rr = rig.rectify_image(left, "left"), rig.rectify_image(right, "right")
        inst = read_image(sd / "left_instances.png", flags=cv2.IMREAD_UNCHANGED)
        inst_r = rig.rectify_image(inst, "left", interpolation=cv2.INTER_NEAREST)
        larvae = read_json(sd / "gt.json")["larvae"]
        if not larvae:
            continue
        pl = rig.rectify_points(np.array([g["left_px"] for g in larvae], float), "left")
        pr = rig.rectify_points(np.array([g["right_px"] for g in larvae], float), "right")
        windows, masks, masks_full = [], [], []
        for g, p in zip(larvae, pl):
            wh = _scene_window(g["body_width_px"])
            m = window_mask(inst_r == g["id"], p, wh)
            # body core: eroded by a quarter of the body width, away from the silhouette,
            # whose disparity is the body axis's, not the strike point's
            e = max(int(round(0.25 * g["body_width_px"])), 1)
            core = cv2.erode(m.astype(np.uint8),
                             cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * e + 1,) * 2)) > 0
            windows.append(wh)
            masks.append(core if core.sum() >= 20 else (m if m.sum() >= 20 else None))
            masks_full.append(m if m.sum() >= 20 else None)
        n_clean = sum(not g.get("flags") for g in larvae)
        axis = np.array([g["centreline_mid_mm"] for g in larvae], float)
        d_axis = (project_points_rect(axis, rig, "left")[:, 0]
                  - project_points_rect(axis, rig, "right")[:, 0])
        yield dict(name=f"{sd.name} ({n_clean} unflagged): ", left=lr, right=rr, pts=pl,
                   flags=[",".join(g.get("flags", [])) for g in larvae], d_axis=d_axis,
                   masks=masks, masks_full=masks_full, windows=windows,
                   d_true=pl[:, 0] - pr[:, 0], fb=rig.f_rect * rig.baseline_mm,
                   drange=rig.disparity_range_px((400.0, 600.0)))


def run_ours(case, cfg=MatchConfig(), use_masks="masks"):
    left, right, pts = case["left"], case["right"], case["pts"]
    masks = case[use_masks] if use_masks else [None] * len(pts)
    windows = [tuple(w) for w in case["windows"]]
    groups = {wh: [i for i, v in enumerate(windows) if v == wh] for wh in set(windows)}
    for wh, idx in groups.items():                               # warm-up (numba)
        match_points(left, right, pts[idx[:1]], disparity_range_px=case["drange"], window_px=wh,
                     template_masks=[masks[idx[0]]], config=cfg)
    d = np.full(len(pts), np.nan)
    valid, reasons, sigma = np.zeros(len(pts), bool), [""] * len(pts), np.full(len(pts), np.nan)
    t0 = time.perf_counter()
    for wh, idx in groups.items():
        res = match_points(left, right, pts[idx], disparity_range_px=case["drange"], window_px=wh,
                           template_masks=[masks[i] for i in idx], config=cfg)
        d[idx], valid[idx], sigma[idx] = res.disparity_px, res.valid, res.sigma_px
        for i, r in zip(idx, res.reason):
            reasons[i] = str(r)
    return time.perf_counter() - t0, d, (valid, reasons, sigma)


def _sgbm(min_d, num_d, block=7):
    return cv2.StereoSGBM_create(minDisparity=min_d, numDisparities=num_d, blockSize=block,
                                 P1=8 * block * block, P2=32 * block * block, uniquenessRatio=5,
                                 speckleWindowSize=0, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def _sgbm_params(drange):
    min_d = int(np.floor(drange[0]))
    num_d = int(np.ceil((drange[1] - min_d) / 16.0)) * 16
    return min_d, num_d


def run_sgbm_full(case):
    left, right, pts = case["left"], case["right"], case["pts"]
    min_d, num_d = _sgbm_params(case["drange"])
    t0 = time.perf_counter()
    disp = _sgbm(min_d, num_d).compute(left, right).astype(np.float32) / 16.0
    xi = np.clip(np.rint(pts[:, 0]).astype(int), 0, disp.shape[1] - 1)
    yi = np.clip(np.rint(pts[:, 1]).astype(int), 0, disp.shape[0] - 1)
    inside = (xi == np.rint(pts[:, 0])) & (yi == np.rint(pts[:, 1]))
    d = disp[yi, xi]
    return time.perf_counter() - t0, np.where((d >= min_d) & inside, d, np.nan)


def run_sgbm_bands(case):
    left, right, pts = case["left"], case["right"], case["pts"]
    min_d, num_d = _sgbm_params(case["drange"])
    sg = _sgbm(min_d, num_d)
    out = []
    t0 = time.perf_counter()
    for (x, y), (_, h) in zip(pts, case["windows"]):
        xi, yi = int(np.rint(x)), int(np.rint(y))
        if not (0 <= xi < left.shape[1] and 0 <= yi < left.shape[0]):
            out.append(np.nan)
            continue
        y0, y1 = max(yi - h, 0), min(yi + h + 1, left.shape[0])
        x0, x1 = max(xi - min_d - num_d - 64, 0), min(xi + 64, left.shape[1])
        disp = sg.compute(left[y0:y1, x0:x1], right[y0:y1, x0:x1]).astype(np.float32) / 16.0
        d = disp[yi - y0, xi - x0]
        out.append(d if d >= min_d else np.nan)
    return time.perf_counter() - t0, np.array(out)


def run_template_whole_row(case):
    left, right, pts = case["left"], case["right"], case["pts"]
    d_int, d_par = [], []
    t0 = time.perf_counter()
    for (x, y), (w, h) in zip(pts, case["windows"]):
        xi, yi = int(np.rint(x)), int(np.rint(y))
        if not (w // 2 <= xi < left.shape[1] - w // 2 and h // 2 <= yi < left.shape[0] - h // 2):
            d_int.append(np.nan)
            d_par.append(np.nan)
            continue
        tpl = left[yi - h // 2:yi + h // 2 + 1, xi - w // 2:xi + w // 2 + 1]
        strip = right[yi - h // 2:yi + h // 2 + 1]
        r = cv2.matchTemplate(strip, tpl, cv2.TM_CCOEFF_NORMED)[0]
        k = int(np.argmax(r))
        off = 0.0
        if 0 < k < r.size - 1:
            den = r[k - 1] - 2 * r[k] + r[k + 1]
            off = 0.5 * (r[k - 1] - r[k + 1]) / den if den < 0 else 0.0
        d_int.append(xi - (k + w // 2))
        d_par.append(xi - (k + off + w // 2))
    return time.perf_counter() - t0, np.array(d_int, float), np.array(d_par)


def _err_stats(d, d_true, fb):
    """Median and RMS |disparity error| (px) and median |Z error| (mm, Z = fb / d) of the points
    within 3 px; the count of the others (or NaN)."""
    e = d - d_true
    good = np.isfinite(e) & (np.abs(e) < 3)
    med = np.median(np.abs(e[good])) if good.any() else np.nan
    rms = np.sqrt(np.mean(e[good] ** 2)) if good.any() else np.nan
    dz = np.median(np.abs(fb / d[good] - fb / d_true[good])) if good.any() else np.nan
    return med, rms, dz, int(np.sum(~good))


def _best_of(repeats, fn, *args, **kw):
    """Run ``fn`` ``repeats`` times; return the result of the fastest (wall) run and its
    process CPU time (all threads: OpenCV's SGBM and matchTemplate may use several)."""
    best, best_cpu = None, None
    for _ in range(repeats):
        c0 = time.process_time()
        r = fn(*args, **kw)
        cpu = time.process_time() - c0
        if best is None or r[0] < best[0]:
            best, best_cpu = r, cpu
    return best, best_cpu


def benchmark(case, repeats=3):
    n = len(case["pts"])
    rows = []
    (t, d, (valid, reasons, sigma)), cpu = _best_of(repeats, run_ours, case)
    rows.append(("ours (match_points)", t, cpu, d))
    if "masks_full" in case:
        (t, d, _), cpu = _best_of(repeats, run_ours, case, use_masks="masks_full")
        rows.append(("ours, whole-body mask", t, cpu, d))
    (t, d, _), cpu = _best_of(repeats, run_ours, case, use_masks=None)
    rows.append(("ours, rectangular window", t, cpu, d))
    (t, d, _), cpu = _best_of(repeats, run_ours, case, MatchConfig(subpixel="parabola"))
    rows.append(("ours, 3-point parabola", t, cpu, d))
    (t, d), cpu = _best_of(repeats, run_sgbm_full, case)
    rows.append(("(a) SGBM full frame", t, cpu, d))
    (t, d), cpu = _best_of(repeats, run_sgbm_bands, case)
    rows.append(("(b) SGBM row bands", t, cpu, d))
    (t, di, dp), cpu = _best_of(repeats, run_template_whole_row, case)
    rows.append(("(c) matchTemplate row, int", t, cpu, di))
    rows.append(("(c) matchTemplate row, parab", t, cpu, dp))
    t_ours = rows[0][1]
    left, lo, hi = case["left"], *case["drange"]
    wins = sorted(set(map(tuple, case["windows"])))
    print(f"\n{case['name']}{n} targets, image {left.shape[1]}x{left.shape[0]}, "
          f"window(s) {wins if len(wins) < 4 else f'{len(wins)} sizes'}, "
          f"disparity {lo:.1f}..{hi:.1f} px")
    print(f"{'method':30s} {'ms/target':>10s} {'cpu ms':>8s} {'x ours':>8s} {'median|e|':>10s} "
          f"{'rms|e|':>8s} {'med|dZ|mm':>10s} {'>=3px/nan':>9s}")
    for name, t, cpu, d in rows:
        med, rms, dz, bad = _err_stats(d, case["d_true"], case["fb"])
        print(f"{name:30s} {t / n * 1e3:10.3f} {cpu / n * 1e3:8.3f} {t / t_ours:8.1f} {med:10.3f} "
              f"{rms:8.3f} {dz:10.3f} {bad:9d}")
    e_valid = np.abs(rows[0][3] - case["d_true"])[valid]
    if "flags" in case:
        for i, f in enumerate(case["flags"]):
            dt, da = case["d_true"][i], case["d_axis"][i]
            print(f"  target {i}: d_strike {dt:8.3f} (axis {da - dt:+.3f}): error vs strike point: "
                  f"ours {rows[0][3][i] - dt:+.3f}, SGBM {rows[-4][3][i] - dt:+.3f}; "
                  f"{reasons[i] or 'valid'} {f}")
    print(f"(wall: fastest of {repeats} runs; cpu: process CPU time of that run, all threads)")
    print(f"ours: {valid.sum()}/{n} valid (median |e| on valid "
          f"{np.median(e_valid) if valid.any() else np.nan:.3f} px), reasons "
          f"{sorted(set(reasons) - {''})}, median sigma_px {np.nanmedian(sigma):.4f}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=24)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--scenes", type=Path, default=None, help="folder of generator scenes")
    args = ap.parse_args(argv)
    print(f"OpenCV {cv2.__version__}, {cv2.getNumThreads()} threads")
    if args.scenes is None:
        left, right, pts, masks, d_true = synthetic_pair(args.targets, args.seed)
        cases = [dict(name="synthetic pair: ", left=left, right=right, pts=pts, masks=masks, fb=FX_RECT * BASELINE_MM,
                      windows=[WINDOW] * len(pts), d_true=d_true, drange=DRANGE)]
    else:
        cases = scene_pairs(args.scenes)
    for case in cases:
        benchmark(case, args.repeats)


if __name__ == "__main__":
    main()
