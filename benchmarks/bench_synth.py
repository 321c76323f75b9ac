"""Timing of the synthetic scene generator: seconds per stereo pair, full resolution and ROI.

Run: ``.venv/bin/python benchmarks/bench_synth.py [--pairs 3] [--threads 2]``.
Not a test: numbers depend on the machine (set --threads to the cores you
want to measure with; the target is <= 15 s per full 3072x2048 pair on 2 cores).
"""

from __future__ import annotations

import argparse
import os
import time


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3, help="pairs timed per row")
    ap.add_argument("--threads", type=int, default=None, help="numba threads (default: all)")
    args = ap.parse_args()
    import numba

    if args.threads:
        numba.set_num_threads(args.threads)
    from pestloc.synthetic import PRESETS, make_scene

    t = time.perf_counter()
    make_scene(PRESETS["default"], roi=(1400, 900, 64, 48), rng=0, n_larvae=1)
    warm = time.perf_counter() - t
    rows = [("full 3072x2048", None), ("ROI 640x480", (1216, 784, 640, 480)), ("ROI 320x240", (1400, 900, 320, 240))]
    print(f"numba threads: {numba.get_num_threads()}, os cpus: {os.cpu_count()}; "
          f"first call (compile or load cache): {warm:.1f} s")
    print(f"{'difficulty':<10} {'images':<16} {'first s':>8} {'mean s/pair':>12} {'min s/pair':>11} {'cpu s/pair':>11}")
    for name in ("easy", "default", "hard"):
        for label, roi in rows:
            t = time.perf_counter()
            make_scene(PRESETS[name], roi=roi, rng=1000, n_larvae=5)  # first: builds the ray grids
            first = time.perf_counter() - t
            walls, cpus = [], []
            for i in range(args.pairs):
                t, c = time.perf_counter(), time.process_time()
                make_scene(PRESETS[name], roi=roi, rng=i, n_larvae=5)
                walls.append(time.perf_counter() - t)
                cpus.append(time.process_time() - c)
            print(f"{name:<10} {label:<16} {first:8.2f} {sum(walls) / len(walls):12.2f} {min(walls):11.2f} "
                  f"{sum(cpus) / len(cpus):11.2f}", flush=True)


if __name__ == "__main__":
    main()
