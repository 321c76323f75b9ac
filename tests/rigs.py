"""Test rigs shared by several test modules."""

import cv2
import numpy as np

from pestloc.types import Camera, StereoCalibration


def reference_calibration(*, vertical: bool = False, rot_deg=(0.2, -0.3, 0.15)) -> StereoCalibration:
    """The reference rig (3072x2048, fx 2500, cx != cy, real distortion) rotated by tenths of a degree."""
    K1 = np.array([[2500.0, 0, 1589.6], [0, 2502.0, 1034.15], [0, 0, 1]])
    K2 = np.array([[2498.0, 0, 1609.84], [0, 2499.5, 1051.87], [0, 0, 1]])
    d1 = np.array([-0.08754, 0.162294, 0.00021, -0.000656, 0.000185])
    d2 = np.array([-0.086044, 0.155954, -0.000308, -0.000562, 0.000337])
    R = cv2.Rodrigues(np.radians(np.array(rot_deg)))[0]
    T = np.array([0.4, -49.5, 0.3]) if vertical else np.array([-49.5, 0.35, -0.2])
    return StereoCalibration((3072, 2048), Camera(K1, d1), Camera(K2, d2), R, T)
