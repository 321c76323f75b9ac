"""Seeded synthetic NIR stereo scenes of caterpillars on cabbage leaves, with exact ground truth.

Scenes are ray cast through the true (distorted) cameras of a stereo rig;
see docs/synthetic.md.
"""

from .chessboard import ChessboardPair, render_chessboard_pairs
from .dataset import coco_annotations, write_dataset, write_scene
from .presets import PRESETS, SceneConfig, get_preset
from .rig import default_calibration, roi_calibration
from .scene import Scene, make_scene

__all__ = ["PRESETS", "ChessboardPair", "Scene", "SceneConfig", "coco_annotations", "default_calibration",
           "get_preset", "make_scene", "render_chessboard_pairs", "roi_calibration", "write_dataset",
           "write_scene"]
