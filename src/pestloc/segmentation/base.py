"""The segmenter protocol: an image in, instances out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from ..types import Instance


@runtime_checkable
class Segmenter(Protocol):
    """Anything with ``segment(image) -> list[Instance]``.

    ``image`` is the original (unrectified) left image, ``(H, W)`` grey or
    ``(H, W, 3)`` BGR uint8. Instances carry their mask as a crop of that
    image (`Instance.offset_xy`).
    """

    def segment(self, image: NDArray[np.uint8]) -> list[Instance]: ...


@dataclass(frozen=True)
class ScaleHint:
    """What a segmenter may know of the imaging scale to filter shapes in mm.

    ``focal_px`` and ``depth_range_mm`` turn mm into px: a length L at depth
    Z spans ``L * focal_px / Z`` pixels.
    """

    focal_px: float = 2500.0
    depth_range_mm: tuple[float, float] = (400.0, 600.0)

    def px_range(self, length_mm_range: tuple[float, float]) -> tuple[float, float]:
        """Pixel span of a length range over the whole depth range."""
        lo, hi = length_mm_range
        z0, z1 = self.depth_range_mm
        return lo * self.focal_px / z1, hi * self.focal_px / z0


def to_grey(image: NDArray) -> NDArray[np.uint8]:
    import cv2
    if image.ndim == 2:
        return image
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    raise ValueError(f"`image` must be (H, W) or (H, W, 3), got {image.shape}")


def instances_from_labels(labels: NDArray, *, score: float = 1.0, pad_px: int = 1,
                          keep=None) -> list[Instance]:
    """One `Instance` per label of a label image (0 = background), as padded crops.

    ``keep`` optionally lists the labels to return (default: all present).
    """
    from scipy import ndimage
    H, W = labels.shape
    out = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None or (keep is not None and k not in keep):
            continue
        y0, x0 = max(sl[0].start - pad_px, 0), max(sl[1].start - pad_px, 0)
        y1, x1 = min(sl[0].stop + pad_px, H), min(sl[1].stop + pad_px, W)
        out.append(Instance(labels[y0:y1, x0:x1] == k, (x0, y0), float(score)))
    return out
