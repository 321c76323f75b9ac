"""Shared fixtures: an asymmetric reference rig and the real chessboard data."""

from __future__ import annotations

from pathlib import Path

import pytest

from pestloc.rectification import StereoRig
from pestloc.types import StereoCalibration

from rigs import reference_calibration

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def ref_calib() -> StereoCalibration:
    return reference_calibration()


@pytest.fixture(scope="session")
def ref_rig(ref_calib) -> StereoRig:
    return StereoRig.from_calibration(ref_calib)


@pytest.fixture(scope="session")
def chessboard_dir() -> Path:
    return DATA / "opencv_stereo_chessboard"
