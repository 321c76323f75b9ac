"""Thinning benchmark: pestloc (improved, plain Zhang-Suen) vs scikit-image and OpenCV.

Same larva crops for every method:

- ``larva``: silhouettes of random 3D tubes (radius 0.75-2.25 mm, length
  15-35 mm, on planes tilted up to 35 deg at 400-600 mm, fx = 2500 px), so
  6-28 px wide, crops about 40-250 px on a side (the generator of
  ``tests/test_strike.py``);
- ``larva_noisy``: the same crops with a ragged outline (blurred, plus
  correlated noise, thresholded at 0.5; largest component), like a
  segmentation mask;
- ``bar60x250``: straight-ish tubes 6-28 px wide along x in 60x250 px crops;
- ``crop320``: curved tubes 28 px wide in 320x320 px crops.

For each method: median time per crop (best of ``--repeat`` runs on each
crop), and what it leaves besides the main skeleton path (the longest
end-to-end path): *branches* (side branches that end in an end point) and
*spurs* (those shorter than the local body width, 2 x the distance transform
at the point where they leave the path), summed over the crops, plus how many
crops still hold a 2x2 block; then the time of the whole ``strike_point``
(default config) per crop, for scale. Times exclude the first (JIT) call.

Run: ``.venv/bin/python benchmarks/bench_thinning.py [--n 40] [--repeat 7]``
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import time
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage
from skimage.morphology import skeletonize

from pestloc.skeleton import thin
from pestloc.strike import strike_point

ROOT = Path(__file__).resolve().parents[1]


def _load_generators():
    spec = importlib.util.spec_from_file_location("_pestloc_test_strike", ROOT / "tests" / "test_strike.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _bar_crop(gen, rng, width_px: float) -> np.ndarray:
    """A gently curved tube along x in a 60 x 250 crop."""
    mask, _ = gen.render_tube_2d(rng, width_px, 250 - width_px - 8, max_turn_deg=25)
    # Turn the tube's main axis onto x, then pad / cut to 60 x 250.
    rows, cols = np.nonzero(mask)
    if np.ptp(rows) > np.ptp(cols):
        mask = mask.T
    out = np.zeros((60, 250), dtype=bool)
    h, w = min(mask.shape[0], 60), min(mask.shape[1], 250)
    r0 = (mask.shape[0] - h) // 2
    c0 = (mask.shape[1] - w) // 2
    out[(60 - h) // 2:(60 - h) // 2 + h, (250 - w) // 2:(250 - w) // 2 + w] = mask[r0:r0 + h, c0:c0 + w]
    return out


def _crop320(gen, rng) -> np.ndarray:
    for _ in range(50):
        mask, _ = gen.render_tube_2d(rng, 28, 330, max_turn_deg=200)
        if mask.shape[0] <= 320 and mask.shape[1] <= 320:
            out = np.zeros((320, 320), dtype=bool)
            out[:mask.shape[0], :mask.shape[1]] = mask
            return out
    raise RuntimeError("could not fit a tube into 320x320")


def _noisy(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The mask with a ragged outline (correlated noise, ~0.17 std, added to a blurred copy)."""
    soft = cv2.GaussianBlur(mask.astype(float), (0, 0), 1.0)
    soft += ndimage.gaussian_filter(rng.normal(0.0, 0.6, mask.shape), 1.0)
    noisy = soft > 0.5
    lab, n = ndimage.label(noisy, np.ones((3, 3)))
    if n > 1:
        noisy = lab == 1 + int(np.argmax(np.bincount(lab.ravel())[1:]))
    return noisy


def crops(n: int, seed: int = 0) -> dict[str, list[np.ndarray]]:
    gen = _load_generators()
    rng = np.random.default_rng(seed)
    larva = [gen.make_projected_tube(rng)["mask"] for _ in range(n)]
    return {
        "larva": larva,
        "larva_noisy": [_noisy(m, rng) for m in larva],
        "bar60x250": [_bar_crop(gen, rng, w) for w in np.linspace(6, 28, n)],
        "crop320": [_crop320(gen, rng) for _ in range(max(n // 4, 3))],
    }


METHODS = {
    "pestloc improved": lambda m: thin(m, "improved"),
    "pestloc zhang_suen": lambda m: thin(m, "zhang_suen"),
    "skimage skeletonize": lambda m: skeletonize(m),
    "cv2 ximgproc ZS": lambda m: cv2.ximgproc.thinning(m.view(np.uint8) * 255,
                                                       thinningType=cv2.ximgproc.THINNING_ZHANGSUEN) > 0,
}


def side_branches(skel: np.ndarray, mask: np.ndarray) -> tuple[int, int]:
    """(branches, spurs) of a skeleton off its longest end-to-end path."""
    from pestloc.strike import _longest_path, _skeleton_graph  # private helpers, same graph as the product
    from scipy.sparse.csgraph import connected_components, dijkstra

    if skel.sum() < 2:
        return 0, 0
    rows, cols, g = _skeleton_graph(skel)
    deg = np.diff(g.indptr)
    _, comp = connected_components(g, directed=False)
    main = np.flatnonzero(comp == np.argmax(np.bincount(comp)))
    path = _longest_path(g, main)
    on_path = np.zeros(len(rows), dtype=bool)
    on_path[path] = True
    edt = ndimage.distance_transform_edt(np.pad(mask, 1))[1:-1, 1:-1]
    rest = g[~on_path][:, ~on_path]
    ids = np.flatnonzero(~on_path)
    if ids.size == 0:
        return 0, 0
    n_side, lab = connected_components(rest, directed=False)
    branches = spurs = 0
    for k in range(n_side):
        members = ids[lab == k]
        if not np.any(deg[members] == 1):
            continue  # e.g. a staircase corner pixel that the path cut across, not a branch
        branches += 1
        touching = np.unique(g[members][:, on_path].nonzero()[1])
        attach = np.flatnonzero(on_path)[touching]
        local_width = 2 * float(edt[rows[attach], cols[attach]].max())
        nodes = np.concatenate([attach, members])
        d = dijkstra(g[nodes][:, nodes], indices=np.arange(attach.size), min_only=True)
        if float(d[np.isfinite(d)].max()) < local_width:
            spurs += 1
    return branches, spurs


def time_method(fn, masks: list[np.ndarray], repeat: int) -> float:
    fn(masks[0])  # warm-up (JIT compile / caches)
    per_crop = []
    for m in masks:
        best = np.inf
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn(m)
            best = min(best, time.perf_counter() - t0)
        per_crop.append(best)
    return 1000 * float(np.median(per_crop))


def has_block(skel: np.ndarray) -> bool:
    return bool(np.any(skel[:-1, :-1] & skel[1:, :-1] & skel[:-1, 1:] & skel[1:, 1:]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=40, help="crops per set")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    sets = crops(args.n, args.seed)
    print(f"cv2 threads: {cv2.getNumThreads()}, os.cpu_count(): {os.cpu_count()}")
    for name, masks in sets.items():
        shapes = np.array([m.shape for m in masks])
        print(f"\n[{name}] {len(masks)} crops, median size {int(np.median(shapes[:, 0]))}x"
              f"{int(np.median(shapes[:, 1]))} px (HxW)")
        print(f"{'method':22s} {'median ms':>10s} {'vs skimage':>11s} {'branches':>9s} {'spurs':>6s} "
              f"{'2x2 crops':>10s}")
        rows = []
        for mname, fn in METHODS.items():
            ms = time_method(fn, masks, args.repeat)
            b = s = blocks = 0
            for m in masks:
                sk = fn(m)
                bb, ss = side_branches(sk, m)
                b += bb
                s += ss
                blocks += has_block(sk)
            rows.append((mname, ms, b, s, blocks))
        ref = next(r[1] for r in rows if r[0].startswith("skimage"))
        for mname, ms, b, s, blocks in rows:
            print(f"{mname:22s} {ms:10.3f} {ms / ref:10.2f}x {b:9d} {s:6d} {blocks:10d}")
        print(f"{'strike_point (all)':22s} {time_method(strike_point, masks, args.repeat):10.3f}   "
              "(thinning + path + ends + width, default StrikeConfig)")


if __name__ == "__main__":
    main()
