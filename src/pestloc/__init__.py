"""pestloc: locate caterpillars in calibrated NIR stereo pairs for a laser or spray robot."""

from .errors import CalibrationError, InputError, PestLocError
from .matching import MatchConfig, MatchResult, match_centroids, match_points, window_mask
from .rectification import StereoRig
from .triangulation import project_points, triangulate
from .types import Camera, Instance, StereoCalibration

__version__ = "0.1.0"

__all__ = ["CalibrationError", "Camera", "InputError", "Instance", "MatchConfig", "MatchResult", "PestLocError",
           "match_centroids", "match_points", "window_mask",
           "StereoCalibration", "StereoRig", "project_points", "triangulate", "__version__"]
