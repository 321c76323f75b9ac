"""Segmentation backends behind one small protocol, selected by name.

>>> sorted(available())
['hsv', 'maskrcnn', 'nir', 'nir-learned', 'nir-thresholds', 'otsu', 'truth']
"""

from __future__ import annotations

import importlib

from .base import ScaleHint, Segmenter

_BACKENDS = {
    "nir": "pestloc.segmentation.nir:NirSegmenter",
    "nir-learned": "pestloc.segmentation.nir:learned_nir",
    "nir-thresholds": "pestloc.segmentation.nir:threshold_nir",
    "otsu": "pestloc.segmentation.nir:OtsuSegmenter",
    "hsv": "pestloc.segmentation.hsv:HsvSegmenter",
    "truth": "pestloc.segmentation.truth:TruthSegmenter",
    "maskrcnn": "pestloc.segmentation.maskrcnn:MaskRcnnSegmenter",
}


def available() -> list[str]:
    return list(_BACKENDS)


def get(name: str, **kwargs) -> Segmenter:
    """Build a segmenter by name (``kwargs`` go to its constructor)."""
    if name not in _BACKENDS:
        raise ValueError(f"segmenter must be one of {sorted(_BACKENDS)}, got {name!r}")
    mod, cls = _BACKENDS[name].split(":")
    return getattr(importlib.import_module(mod), cls)(**kwargs)


__all__ = ["ScaleHint", "Segmenter", "available", "get"]
