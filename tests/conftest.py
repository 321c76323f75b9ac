"""Shared fixtures: an asymmetric reference rig and the real chessboard data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests draw the same examples on every run (CI must not fail on an example drawn by chance);
# `HYPOTHESIS_PROFILE=explore` draws new ones, to look for bugs (a failure found so is kept as an @example).
settings.register_profile("ci", derandomize=True, database=None)
settings.register_profile("explore", max_examples=300)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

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
