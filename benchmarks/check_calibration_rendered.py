"""Calibrate a known rig from chessboard pairs rendered by the generator (slow: ~1 min on 2 cores).

Prints the relative errors of the recovered focal lengths and baseline. The
rig is the reference rig scaled to 1152x768 so rendering stays quick; the
test suite checks the same on projected corners (tests/test_calibration.py).

    python benchmarks/check_calibration_rendered.py
"""

import time

from pestloc.calibration import Board, calibrate_stereo
from pestloc.synthetic import default_calibration, render_chessboard_pairs
from pestloc.types import Camera, StereoCalibration

SCALE = 0.375


def _scaled(cam: Camera) -> Camera:
    K = cam.K.copy()
    K[:2] *= SCALE
    K[:2, 2] = (cam.K[:2, 2] + 0.5) * SCALE - 0.5
    return Camera(K, cam.dist)


def main() -> None:
    ref = default_calibration(rng=0)
    truth = StereoCalibration((1152, 768), _scaled(ref.left), _scaled(ref.right), ref.R, ref.T)
    t0 = time.perf_counter()
    pairs = render_chessboard_pairs(truth, 15, board_wh=(9, 6), square_mm=20, rng=1)
    t1 = time.perf_counter()
    rep = calibrate_stereo([p[0] for p in pairs], [p[1] for p in pairs], Board((9, 6), 20))
    est = rep.calibration
    print(f"rendered 15 pairs in {t1 - t0:.1f} s; pairs skipped: {len(rep.skipped)}; RMS {est.rms_px:.4f} px")
    print(f"fx left  error {100 * (est.left.fx / truth.left.fx - 1):+.4f} %")
    print(f"fx right error {100 * (est.right.fx / truth.right.fx - 1):+.4f} %")
    print(f"baseline error {100 * (est.baseline_mm / truth.baseline_mm - 1):+.4f} %  (goal: within 0.05 %)")


if __name__ == "__main__":
    main()
