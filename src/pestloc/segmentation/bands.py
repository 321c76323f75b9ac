"""The banding along a body: how periodic, and how strong, the darkness is along its centre line.

A caterpillar's body is a row of segments (*Pieris rapae*: 13 behind the
head), each ringed by a darker fold, so the image along its centre line
rises and falls with a period of a few percent of the body length. The
shapes that a 2D mask alone confuses with a larva (a larva-shaped cast
shadow, soil through a hole, a dark vein or stain) have no such rhythm.

`band_features` samples the image along the body path of a mask (its
thinned centre line, `pestloc.strike.body_path`), averaged over three lines
a quarter of the body width apart, away from the ends (`END_FRACTION` of the
length at each end); removes the slow trend (a moving mean over
`TREND_FRACTION` of the length: shading, a leaf edge); and returns

- the *periodicity*: the largest normalised autocorrelation of that profile
  at lags of `LAG_FRACTIONS` of the body length (segments from 8 to 25
  per body), about 0.75 for the generator's larvae and 0.15 for what else
  passes `nir`'s shape filters (docs/segmentation.md). The profile's energy
  is floored at `NOISE_FLOOR` grey levels (rms), so a nearly flat profile
  (a noise-free render, where the thinned path's staircase alone would
  make a faint rhythm) is not periodic;
- the *amplitude*: the profile's standard deviation, in the image's units.

Both are 0 for a path shorter than `MIN_LENGTH_PX`. They are features of
`pestloc.segmentation.acceptance` (``band_periodicity``,
``log_band_amplitude``).

>>> s = np.full((40, 220), 200.0, np.float32)
>>> mask = np.zeros(s.shape, bool); mask[14:26, 10:210] = True
>>> x = np.arange(220)
>>> s[mask] = (120 - 25 * np.exp(-((x % 15) - 7.0) ** 2 / 4.0))[None, :].repeat(40, 0)[mask]
>>> per, amp = band_features(mask, s)
>>> per > 0.8, amp > 5
(True, True)
>>> band_features(mask, np.where(mask, 110.0, 200.0).astype(np.float32))[0] < 0.2  # smooth: no bands
True
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from ..strike import body_path

END_FRACTION = 0.15          # the profile leaves out this share of the length at each end
TREND_FRACTION = 0.15        # moving-mean window of the trend, share of the length
LAG_FRACTIONS = (0.04, 0.12)  # autocorrelation lags, shares of the length
MIN_LENGTH_PX = 20.0
NOISE_FLOOR = 0.25           # rms grey levels added to the profile's energy in the periodicity


def band_features(mask: NDArray[np.bool_], image: NDArray[np.float32]) -> tuple[float, float]:
    """Periodicity (at most 1) and amplitude (image units) of the banding along a body mask.

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        One body; `image` is the same window (a smoothed grey image, or a darkness map).
    image : (H, W) ndarray of float32

    Returns
    -------
    periodicity, amplitude : float
        See the module docstring; ``(0.0, 0.0)`` for a too short path. The
        periodicity is clipped at 1 (the lag correction ``n / (n - k)`` can
        push clean rings slightly past it).
    """
    mask = np.asarray(mask, bool)
    path, cum = body_path(mask)
    if len(path) < 3 or cum[-1] < MIN_LENGTH_PX:
        return 0.0, 0.0
    length = float(cum[-1])
    ss = np.arange(END_FRACTION * length, (1.0 - END_FRACTION) * length, 1.0)
    px, py = np.interp(ss, cum, path[:, 0]), np.interp(ss, cum, path[:, 1])
    tx, ty = np.gradient(px), np.gradient(py)
    norm = np.hypot(tx, ty) + 1e-9
    tx, ty = tx / norm, ty / norm
    edt = cv2.distanceTransform(np.pad(mask.view(np.uint8), 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    inside = np.clip(np.rint(py).astype(int), 0, mask.shape[0] - 1), np.clip(np.rint(px).astype(int), 0,
                                                                              mask.shape[1] - 1)
    quarter = 0.5 * float(np.median(edt[inside]))     # a quarter of the body width
    profile = np.zeros(len(ss))
    for off in (-quarter, 0.0, quarter):
        profile += cv2.remap(image, (px - ty * off).astype(np.float32).reshape(1, -1),
                             (py + tx * off).astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE).ravel()
    profile /= 3.0
    win = max(int(round(TREND_FRACTION * length)) | 1, 3)
    trend = np.convolve(np.pad(profile, win // 2, mode="edge"), np.ones(win) / win, mode="valid")
    r = profile - trend
    r -= r.mean()
    n = len(r)
    energy = float(r @ r)
    lags = [k for k in range(max(int(LAG_FRACTIONS[0] * length), 2), int(LAG_FRACTIONS[1] * length) + 1)
            if k < n - 2]
    if not lags:
        return 0.0, float(np.std(r))
    energy += n * NOISE_FLOOR ** 2
    periodicity = max(float(r[:-k] @ r[k:]) / energy * n / (n - k) for k in lags)
    return min(periodicity, 1.0), float(np.std(r))
