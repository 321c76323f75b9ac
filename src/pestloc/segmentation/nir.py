"""Classical NIR segmenters: larvae are darker than the leaves at 850 nm.

`NirSegmenter` (the default) finds dark, elongated, larva-sized regions
against the local leaf brightness:

1. Gaussian smoothing (sigma ~1 px), the spray-robot paper's first step.
2. Local background by a grey closing with a square larger than the widest
   larva (a black-hat transform): thin dark bodies stand out, wide dark
   areas (soil, big shadows) do not.
3. A threshold chosen per image: Otsu's threshold of the black-hat values
   over the leaf, floored at ``min_contrast`` grey levels and at a few
   times the image's noise, so a frame without larvae stays empty.
4. Morphological opening/closing, connected components, and shape filters
   in physical units (area in mm², width in mm, elongation) using the
   focal length and the working depth range.
5. Optionally a stereo depth check (`pestloc.pipeline` does it, since it
   needs the right image): what is seen through a leaf hole lies at the
   soil's depth, below the leaf around it.

`OtsuSegmenter` is the plain baseline: global Otsu, connected components,
an area filter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from ..types import Instance
from .base import ScaleHint, instances_from_labels, to_grey


@dataclass(frozen=True)
class NirConfig:
    blur_sigma_px: float = 1.0
    background_kernel_mm: float = 7.0      # > widest body (4.5 mm) so bodies stand out
    min_contrast: float = 12.0             # grey levels below the local background
    noise_factor: float = 4.0              # threshold >= noise_factor * robust noise sigma
    hysteresis_ratio: float = 0.5          # grow seeds down to this share of the threshold
    width_mm: tuple[float, float] = (1.0, 5.5)
    length_mm: tuple[float, float] = (8.0, 45.0)
    area_mm2: tuple[float, float] = (12.0, 200.0)
    min_elongation: float = 2.2            # length / width of the component
    max_leaf_darkness: float = 0.0         # unused hook for future rules
    scale: ScaleHint = field(default_factory=ScaleHint)


def _px(mm: float, z_mm: float, f: float) -> float:
    return mm * f / z_mm


class NirSegmenter:
    """Dark elongated regions against the local leaf brightness (see module doc)."""

    def __init__(self, config: NirConfig | None = None, *, scale: ScaleHint | None = None) -> None:
        cfg = config or NirConfig()
        if scale is not None:
            from dataclasses import replace
            cfg = replace(cfg, scale=scale)
        self.config = cfg

    def segment(self, image: NDArray[np.uint8]) -> list[Instance]:
        cfg = self.config
        grey = to_grey(image)
        f = cfg.scale.focal_px
        z0, z1 = cfg.scale.depth_range_mm
        smooth = cv2.GaussianBlur(grey, (0, 0), cfg.blur_sigma_px)
        k = int(round(_px(cfg.background_kernel_mm, z0, f))) | 1
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
        background = cv2.morphologyEx(smooth, cv2.MORPH_CLOSE, kernel)
        blackhat = cv2.subtract(background, smooth)
        thr = self._threshold(blackhat, smooth)
        strong = (blackhat >= thr).astype(np.uint8)
        weak = (blackhat >= thr * cfg.hysteresis_ratio).astype(np.uint8)
        weak = cv2.morphologyEx(weak, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3)))
        n, labels, stats, _ = cv2.connectedComponentsWithStats(weak, connectivity=8)
        if n <= 1:
            return []
        has_seed = np.bincount(labels[strong > 0].ravel(), minlength=n) > 0
        keep = []
        amin = cfg.area_mm2[0] * (f / z1) ** 2
        amax = cfg.area_mm2[1] * (f / z0) ** 2
        for i in range(1, n):
            a = stats[i, cv2.CC_STAT_AREA]
            if not has_seed[i] or a < amin or a > amax:
                continue
            if self._shape_ok(labels, stats, i, f, z0, z1):
                keep.append(i)
        return [_with_score(inst, blackhat, thr) for inst in instances_from_labels(labels, keep=set(keep))]

    def _threshold(self, blackhat: NDArray, smooth: NDArray) -> float:
        cfg = self.config
        # robust noise: MAD of the Laplacian-like residual of the smoothed image
        diff = smooth[1:, 1:].astype(np.int16) - smooth[:-1, :-1].astype(np.int16)
        sub = diff[::4, ::4]
        noise = 1.4826 * float(np.median(np.abs(sub - np.median(sub)))) / np.sqrt(2)
        sample = blackhat[::4, ::4]
        otsu, _ = cv2.threshold(sample, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        return float(max(otsu, cfg.min_contrast, cfg.noise_factor * noise))

    def _shape_ok(self, labels, stats, i, f, z0, z1) -> bool:
        cfg = self.config
        x, y, w, h = stats[i, :4]
        crop = (labels[y:y + h, x:x + w] == i).astype(np.uint8)
        dist = cv2.distanceTransform(np.pad(crop, 1), cv2.DIST_L2, 5)
        width_px = 2.0 * float(np.percentile(dist[dist > 0], 95))
        area = float(stats[i, cv2.CC_STAT_AREA])
        length_px = area / max(width_px, 1.0)
        wmin, wmax = _px(cfg.width_mm[0], z1, f), _px(cfg.width_mm[1], z0, f)
        lmin, lmax = _px(cfg.length_mm[0], z1, f), _px(cfg.length_mm[1], z0, f)
        if not (wmin <= width_px <= wmax and lmin <= length_px <= lmax):
            return False
        return length_px / max(width_px, 1.0) >= cfg.min_elongation


def _with_score(inst: Instance, blackhat: NDArray, thr: float) -> Instance:
    x0, y0 = inst.offset_xy
    h, w = inst.mask.shape
    contrast = float(np.median(blackhat[y0:y0 + h, x0:x0 + w][inst.mask]))
    score = float(np.clip(contrast / (2.0 * thr), 0.0, 1.0))
    return Instance(inst.mask, inst.offset_xy, score, inst.label)


@dataclass(frozen=True)
class OtsuConfig:
    blur_sigma_px: float = 1.0
    area_px: tuple[int, int] = (150, 40000)


class OtsuSegmenter:
    """The plain baseline: global Otsu on the smoothed image, components, an area filter."""

    def __init__(self, config: OtsuConfig | None = None) -> None:
        self.config = config or OtsuConfig()

    def segment(self, image: NDArray[np.uint8]) -> list[Instance]:
        cfg = self.config
        grey = cv2.GaussianBlur(to_grey(image), (0, 0), cfg.blur_sigma_px)
        _, dark = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
        keep = {i for i in range(1, n) if cfg.area_px[0] <= stats[i, cv2.CC_STAT_AREA] <= cfg.area_px[1]}
        return instances_from_labels(labels, keep=keep)
