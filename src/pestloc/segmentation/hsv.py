"""``hsv``: colour segmentation for coloured targets (the greenhouse spray robot's method).

The colour model is a set of hue ranges in degrees (0-360, as the paper
gives them: red targets are 0-30 and 350-360) with saturation and value
floors, since grey and black pixels have hue 0 and would otherwise count
as red. OpenCV's 8-bit hue runs 0-180, so degrees are halved: the
paper's red (0-30 and 350-360 degrees) is 0-15 and 175-180.

The floors are set for the generator's colour scenes: soil is brownish
(hue about 24 degrees, saturation about 135/255), so the saturation floor
(160) sits between soil and the red larvae (about 225/255); the value floor
(30) keeps near-black pixels out while larvae in cast shadow stay in.
Measured numbers are in docs/segmentation.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from ..types import Instance
from .base import instances_from_labels


@dataclass(frozen=True)
class HsvConfig:
    hue_ranges_deg: tuple[tuple[float, float], ...] = ((0.0, 30.0), (350.0, 360.0))
    min_saturation: int = 160         # 0-255
    min_value: int = 30               # 0-255
    blur_sigma_px: float = 1.0
    area_px: tuple[int, int] = (60, 200000)
    open_px: int = 3

    def __post_init__(self) -> None:
        if not self.hue_ranges_deg:
            raise ValueError("`hue_ranges_deg` needs at least one (lo, hi) hue range in degrees")
        for name in ("min_saturation", "min_value"):
            v = getattr(self, name)
            if not 0 <= v <= 255:
                raise ValueError(f"`{name}` must be in 0..255, got {v}")
        for lo, hi in self.hue_ranges_deg:
            if not (0 <= lo < hi <= 360):
                raise ValueError(f"hue ranges must satisfy 0 <= lo < hi <= 360 degrees, got {(lo, hi)}")


class HsvSegmenter:
    """Pixels inside the hue ranges with enough saturation and value, as components."""

    def __init__(self, config: HsvConfig | None = None) -> None:
        self.config = config or HsvConfig()

    def color_mask(self, image: NDArray[np.uint8]) -> NDArray[np.uint8]:
        cfg = self.config
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise ValueError("`image` must be a uint8 numpy array")
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"the hsv segmenter needs a BGR colour `image` (H, W, 3), got shape {image.shape}")
        img = cv2.GaussianBlur(image, (0, 0), cfg.blur_sigma_px) if cfg.blur_sigma_px > 0 else image
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        mask = np.zeros(image.shape[:2], np.uint8)
        for lo, hi in cfg.hue_ranges_deg:
            h_lo, h_hi = int(np.floor(lo / 2)), int(min(np.ceil(hi / 2), 180))
            mask |= cv2.inRange(hsv, (h_lo, cfg.min_saturation, cfg.min_value), (h_hi, 255, 255))
        if cfg.open_px > 1:
            mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN,
                                    cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (cfg.open_px,) * 2))
        return mask

    def segment(self, image: NDArray[np.uint8]) -> list[Instance]:
        cfg = self.config
        mask = self.color_mask(image)
        n, labels, stats, _ = cv2.connectedComponentsWithStats((mask > 0).astype(np.uint8), connectivity=8)
        keep = {i for i in range(1, n) if cfg.area_px[0] <= stats[i, cv2.CC_STAT_AREA] <= cfg.area_px[1]}
        return instances_from_labels(labels, keep=keep)
