"""``truth``: the oracle segmenter that returns a scene's ground-truth instances.

For evaluation only: it measures the strike point and matching stages
with perfect masks. It reads nothing from the image it is given.
"""

from __future__ import annotations

from numpy.typing import NDArray

from ..errors import InputError
from ..types import Instance
from .base import instances_from_labels


class TruthSegmenter:
    """Returns the instances of a ``left_instances.png`` label map (uint16, 0 = background)."""

    def __init__(self, instance_map: NDArray | None = None) -> None:
        self.instance_map = instance_map

    def segment(self, image: NDArray) -> list[Instance]:
        if self.instance_map is None:
            raise InputError("the truth segmenter needs the scene's instance map (left_instances.png)")
        if self.instance_map.shape != image.shape[:2]:
            raise InputError(f"instance map is {self.instance_map.shape}, image is {image.shape[:2]}")
        return instances_from_labels(self.instance_map)
