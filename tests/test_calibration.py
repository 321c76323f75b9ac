import cv2
import numpy as np
import pytest

from pestloc import io
from pestloc.calibration import Board, calibrate_stereo, calibrate_stereo_points, mono_rig
from pestloc.errors import CalibrationError
from pestloc.rectification import StereoRig
from pestloc.triangulation import project_points

from rigs import reference_calibration


def _load_pairs(d):
    L = sorted(d.glob("left*.jpg"))
    R = sorted(d.glob("right*.jpg"))
    return [cv2.imread(str(p), 0) for p in L], [cv2.imread(str(p), 0) for p in R]


def test_real_opencv_chessboards_match_reference(chessboard_dir):
    L, R = _load_pairs(chessboard_dir)
    assert len(L) == 13
    rep = calibrate_stereo(L, R, Board((9, 6), 1.0))
    c = rep.calibration
    assert 0.40 <= c.rms_px <= 0.50
    assert abs(c.left.fx - 536) < 2
    assert 3.33 <= np.linalg.norm(c.T) <= 3.35
    assert len(rep.rms_per_pair_px) == 13 and not rep.skipped
    assert c.T[0] < 0  # right camera to the right of the left one


def test_too_few_pairs_is_a_clear_error(chessboard_dir):
    L, R = _load_pairs(chessboard_dir)
    with pytest.raises(CalibrationError, match="at least 3"):
        calibrate_stereo(L[:2], R[:2], Board((9, 6), 1.0))


def test_pair_without_board_is_skipped(chessboard_dir):
    L, R = _load_pairs(chessboard_dir)
    blank = np.full_like(L[0], 128)
    rep = calibrate_stereo([blank] + L[:4], [R[0]] + R[:4], Board((9, 6), 1.0),
                           names=["blank", "a", "b", "c", "d"])
    assert rep.skipped == ("blank",) and len(rep.used) == 4


def test_mixed_sizes_is_a_clear_error(chessboard_dir):
    L, R = _load_pairs(chessboard_dir)
    with pytest.raises(CalibrationError, match="different sizes"):
        calibrate_stereo(L[:3], R[:2] + [cv2.resize(R[2], (320, 240))], Board((9, 6), 1.0))


def test_synthetic_views_recover_fx_and_baseline():
    truth = reference_calibration()
    rig = StereoRig.from_calibration(truth)
    board = Board((9, 6), 30.0)
    obj = board.object_points().astype(float)
    rng = np.random.default_rng(3)
    objs, pl, pr = [], [], []
    while len(objs) < 20:
        rvec = rng.normal(0, 0.35, 3)
        Rb = cv2.Rodrigues(rvec)[0]
        t = np.array([rng.uniform(-120, 120), rng.uniform(-80, 80), rng.uniform(400, 600)])
        pts = (obj - obj.mean(0)) @ Rb.T + t
        a, b = project_points(pts, rig, "left"), project_points(pts, rig, "right")
        if not all(((p >= 0) & (p < [3072, 2048])).all() for p in (a, b)):
            continue
        objs.append(obj)
        pl.append(a + rng.normal(0, 0.1, a.shape))
        pr.append(b + rng.normal(0, 0.1, b.shape))
    est = calibrate_stereo_points(objs, pl, pr, (3072, 2048))
    assert abs(est.left.fx / truth.left.fx - 1) < 5e-4
    assert abs(est.baseline_mm / truth.baseline_mm - 1) < 5e-4
    assert est.rms_px < 0.2


@pytest.mark.parametrize("axis", ["x", "y"])
def test_mono_rig_rectifies_along_its_axis(axis):
    cam = reference_calibration().left
    calib = mono_rig(cam, (3072, 2048), 50.0, axis)
    rig = StereoRig.from_calibration(calib)
    assert rig.vertical == (axis == "y")
    assert rig.baseline_mm == pytest.approx(50.0, rel=1e-9)
    rng = np.random.default_rng(1)
    pts = np.column_stack([rng.uniform(-100, 100, 30), rng.uniform(-80, 80, 30), rng.uniform(400, 600, 30)])
    a = rig.rectify_points(project_points(pts, rig, "left"), "left")
    b = rig.rectify_points(project_points(pts, rig, "right"), "right")
    along, across = (0, 1) if axis == "x" else (1, 0)
    np.testing.assert_allclose(a[:, across], b[:, across], atol=1e-6)  # epipolar lines along the axis
    assert np.all(a[:, along] - b[:, along] > 0)  # moved toward +axis: disparity positive


def test_mono_rig_rejects_bad_axis_and_baseline():
    cam = reference_calibration().left
    with pytest.raises(ValueError, match="axis"):
        mono_rig(cam, (3072, 2048), 50.0, "z")
    with pytest.raises(ValueError, match="baseline"):
        mono_rig(cam, (3072, 2048), 0.0, "x")


def test_board_parse():
    assert Board.parse("9x6", 25).inner_corners_wh == (9, 6)
    with pytest.raises(ValueError, match="9x6"):
        Board.parse("nine", 25)
    with pytest.raises(ValueError, match="square_mm"):
        Board((9, 6), -1)


@pytest.mark.parametrize("suffix", [".json", ".yml", ".xml"])
def test_calibration_round_trip(tmp_path, suffix):
    c = reference_calibration()
    p = tmp_path / f"calib{suffix}"
    io.write_calibration(p, c)
    back = io.read_calibration(p)
    assert back.image_size_wh == c.image_size_wh
    for a, b in ((back.left.K, c.left.K), (back.right.dist, c.right.dist), (back.R, c.R), (back.T, c.T)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12)


def test_reads_opencv_stereo_calib_two_files(tmp_path):
    c = reference_calibration()
    fs = cv2.FileStorage(str(tmp_path / "intrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    for k, v in (("M1", c.left.K), ("D1", c.left.dist), ("M2", c.right.K), ("D2", c.right.dist)):
        fs.write(k, v)
    fs.write("image_size", np.array([[3072, 2048]], np.int32))
    fs.release()
    fs = cv2.FileStorage(str(tmp_path / "extrinsics.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("R", c.R)
    fs.write("T", c.T.reshape(3, 1))
    fs.release()
    back = io.read_calibration(tmp_path / "intrinsics.yml", tmp_path / "extrinsics.yml")
    np.testing.assert_allclose(back.T, c.T)
    np.testing.assert_allclose(io.read_calibration(tmp_path / "intrinsics.yml").T, c.T)  # sibling found
    (tmp_path / "extrinsics.yml").unlink()
    with pytest.raises(CalibrationError, match="lacks R, T"):
        io.read_calibration(tmp_path / "intrinsics.yml")


@pytest.mark.parametrize("text,match", [
    ("{", "not valid JSON"),
    ('{"image_size": [10, 10]}', "missing key"),
    ('{"format": "other/1"}', "unknown format"),
    ('{"image_size": [3072, 2048], "left": {"K": [[1, 0], [0, 1]], "dist": [0, 0, 0, 0, 0]},'
     ' "right": {"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "dist": [0, 0, 0, 0, 0]},'
     ' "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "T": [-50, 0, 0]}', "shape"),
])
def test_malformed_calibration_is_a_clear_error(tmp_path, text, match):
    p = tmp_path / "bad.json"
    p.write_text(text)
    with pytest.raises(CalibrationError, match=match):
        io.read_calibration(p)
