import warnings

import cv2
import numpy as np
import pytest

from pestloc.errors import CalibrationError
from pestloc.rectification import CalibrationWarning, StereoRig
from pestloc.triangulation import project_points, project_points_rect, triangulate
from pestloc.types import StereoCalibration

from rigs import reference_calibration


def _random_points(n, rng):
    return np.column_stack([rng.uniform(-150, 200, n), rng.uniform(-110, 120, n), rng.uniform(400, 600, n)])


@pytest.mark.parametrize("vertical", [False, True])
def test_project_rectify_triangulate_round_trip(vertical):
    rig = StereoRig.from_calibration(reference_calibration(vertical=vertical))
    assert rig.vertical == vertical
    pts = _random_points(200, np.random.default_rng(0))
    a = rig.rectify_points(project_points(pts, rig, "left"), "left")
    b = rig.rectify_points(project_points(pts, rig, "right"), "right")
    if vertical:
        np.testing.assert_allclose(a[:, 0], b[:, 0], atol=1e-5)
        d = (a[:, 1] - b[:, 1]) * rig.baseline_sign
    else:
        np.testing.assert_allclose(a[:, 1], b[:, 1], atol=1e-5)
        d = a[:, 0] - b[:, 0]
    assert np.all(d > 0)
    np.testing.assert_allclose(triangulate(a, d, rig), pts, atol=1e-3)


def test_disparity_matches_formula(ref_rig):
    pts = _random_points(50, np.random.default_rng(1))
    a = project_points_rect(pts, ref_rig, "left")
    b = project_points_rect(pts, ref_rig, "right")
    z_rect = (pts @ ref_rig.R1.T)[:, 2]
    np.testing.assert_allclose(a[:, 0] - b[:, 0], ref_rig.fx_rect * ref_rig.baseline_mm / z_rect, rtol=1e-9)
    dmin, dmax = ref_rig.disparity_range_px((400, 600))
    assert 205 < dmin < 215 and 305 < dmax < 320  # ~209-313 px for the reference rig


def test_point_maps_are_inverse(ref_rig):
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.uniform(100, 2900, 100), rng.uniform(80, 1950, 100)])
    for side in ("left", "right"):
        back = ref_rig.unrectify_points(ref_rig.rectify_points(p, side), side)
        np.testing.assert_allclose(back, p, atol=1e-6)


def test_roi_remap_equals_full_remap(ref_rig):
    rng = np.random.default_rng(3)
    img = cv2.GaussianBlur(rng.integers(0, 255, (2048, 3072), dtype=np.uint8), (0, 0), 3)
    full = ref_rig.rectify_image(img, "right")
    roi = ref_rig.rectify_roi(img, 1200, 700, 300, 90, "right")
    diff = np.abs(full[700:790, 1200:1500].astype(int) - roi.astype(int))
    assert diff.max() <= 1  # fixed-point vs float maps


def test_image_of_wrong_size_is_rejected(ref_rig):
    with pytest.raises(CalibrationError, match="3072x2048"):
        ref_rig.rectify_image(np.zeros((480, 640), np.uint8))


def test_off_axis_baseline_warns():
    c = reference_calibration()
    bad = StereoCalibration(c.image_size_wh, c.left, c.right, c.R, np.array([-49.5, 6.0, 0.0]))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        StereoRig.from_calibration(bad)
    msgs = [str(w.message) for w in caught if issubclass(w.category, CalibrationWarning)]
    assert any("off its main axis" in m for m in msgs)


def test_large_rectifying_rotation_warns():
    c = reference_calibration(rot_deg=(0.0, 7.0, 0.0))
    with pytest.warns(CalibrationWarning, match="rotates"):
        StereoRig.from_calibration(c)


def test_reference_rig_does_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        StereoRig.from_calibration(reference_calibration())


def test_bad_inputs():
    rig = StereoRig.ideal(focal_px=800, baseline_mm=60, image_size_wh=(640, 480))
    with pytest.raises(ValueError, match="shape"):
        rig.rectify_points(np.zeros((3, 3)))
    with pytest.raises(ValueError, match="side"):
        rig.rectify_points(np.zeros((1, 2)), "middle")
    with pytest.raises(ValueError, match="depth_range_mm"):
        rig.disparity_range_px((600, 400))
    with pytest.raises(ValueError, match="disparity_px"):
        triangulate(np.zeros((2, 2)), np.ones(3), rig)
    assert np.isnan(triangulate(np.zeros((1, 2)), np.array([-1.0]), rig)).all()
