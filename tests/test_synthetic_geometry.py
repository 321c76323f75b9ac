"""Synthetic rendering checked from the pixels: rays, chessboard corners, marker centroids, stereo texture."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from pestloc import io
from pestloc.rectification import StereoRig
from pestloc.synthetic import PRESETS, default_calibration, make_scene, render_chessboard_pairs, write_scene
from pestloc.synthetic.rig import ray_grid, roi_calibration
from pestloc.triangulation import project_points

ROI = (1000, 500, 800, 600)


def test_ray_grid_reprojects_to_pixel_centres():
    full = default_calibration()
    # windows at the sensor's corners (strongest distortion) and its centre
    for roi in [(0, 0, 320, 240), (2752, 1808, 320, 240), (1400, 900, 64, 48)]:
        calib = roi_calibration(full, roi)
        for cam in (calib.left, calib.right):
            g = ray_grid(cam, calib.image_size_wh)
            H, W = g.shape[:2]
            rr, cc = np.meshgrid(np.r_[0, 1, H // 3, H - 1], np.r_[0, 7, W // 2, W - 1], indexing="ij")
            pts = np.column_stack([g[rr, cc, 0].ravel(), g[rr, cc, 1].ravel(), np.ones(rr.size)])
            xy, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
            err = np.abs(xy.reshape(-1, 2) - np.column_stack([cc.ravel(), rr.ravel()]))
            assert err.max() < 1e-7


def test_chessboard_corners_match_the_written_calibration(tmp_path):
    calib = roi_calibration(default_calibration(), ROI)
    pairs = render_chessboard_pairs(calib, 3, board_wh=(9, 6), square_mm=8.0, rng=1)
    io.write_calibration(tmp_path / "calib.json", calib)
    rig = StereoRig.from_calibration(io.read_calibration(tmp_path / "calib.json"))
    sq = []
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    for pair in pairs:
        for side, img in zip(("left", "right"), pair):
            assert img.shape == (ROI[3], ROI[2])
            ok, c = cv2.findChessboardCorners(img, (9, 6))
            assert ok, f"board not found in the {side} view"
            c = cv2.cornerSubPix(img, c, (11, 11), (-1, -1), crit).reshape(-1, 2)
            truth = project_points(pair.corners_mm, rig, side)
            # the detector may start from either end of the (9 x 6) board
            e = min(np.sum((c - truth) ** 2, axis=1).mean(), np.sum((c[::-1] - truth) ** 2, axis=1).mean())
            sq.append(e)
    rms = float(np.sqrt(np.mean(sq)))
    print(f"chessboard corner RMS {rms:.4f} px")
    assert rms < 0.05


def test_marker_centroids_match_their_projections(tmp_path):
    cfg = replace(PRESETS["easy"], n_markers=14)
    errs = []
    for seed in (1, 2):
        s = make_scene(cfg, roi=(900, 600, 640, 480), rng=seed, n_larvae=0)
        write_scene(tmp_path / f"s{seed}", s)
        rig = StereoRig.from_calibration(io.read_calibration(tmp_path / f"s{seed}" / "calib.json"))
        for m in s.gt["markers"]:
            c = np.array(m["centre_mm"])
            for side, img in (("left", s.left), ("right", s.right)):
                x, y = project_points(c, rig, side)[0]
                r_plate = 2.5 * m["radius_mm"] * rig.calibration.left.fx / c[2]
                h = int(np.ceil(r_plate))
                xi, yi = int(round(x)), int(round(y))
                if xi - h < 0 or yi - h < 0 or xi + h >= img.shape[1] or yi + h >= img.shape[0]:
                    continue
                win = img[yi - h:yi + h + 1, xi - h:xi + h + 1].astype(float)
                yy, xx = np.mgrid[yi - h:yi + h + 1, xi - h:xi + h + 1]
                rad = np.hypot(xx - x, yy - y)
                ring = (rad > 0.65 * r_plate) & (rad < 0.85 * r_plate)
                if win[ring].max() > 25:  # plate partly hidden in this view (e.g. behind a leaf)
                    continue
                w = np.clip(win - np.median(win[ring]), 0, None) * (rad <= 0.85 * r_plate)  # minus the plate
                errs.append(np.hypot((w * xx).sum() / w.sum() - x, (w * yy).sum() / w.sum() - y))
    errs = np.array(errs)
    print(f"marker centroid error: max {errs.max():.4f} px, RMS {np.sqrt(np.mean(errs ** 2)):.4f} px "
          f"over {errs.size} views")
    assert errs.size >= 25
    assert errs.max() < 0.05


def test_larva_texture_matches_across_views():
    """The body texture is attached to the 3D surface: NCC along the rectified row peaks at the true disparity."""
    s = make_scene(PRESETS["easy"], roi=(1216, 784, 640, 480), rng=21, n_larvae=3)
    rig = StereoRig.from_calibration(s.calib)
    L = rig.rectify_image(s.left, "left")
    R = rig.rectify_image(s.right, "right")
    checked = 0
    for g in s.gt["larvae"]:
        if g["flags"]:
            continue
        pl = rig.rectify_points(np.array([g["left_px"]]), "left")[0]
        pr = rig.rectify_points(np.array([g["right_px"]]), "right")[0]
        x, y = int(round(pl[0])), int(round(pl[1]))
        d_true = pl[0] - pr[0]
        h = max(5, int(g["body_width_px"] * 0.4))
        if not (h + 40 <= x < L.shape[1] - h - 1 and h <= y < L.shape[0] - h - 1 and x - d_true - h - 40 > 0):
            continue
        patch = L[y - h:y + h + 1, x - h:x + h + 1].astype(float)
        patch = (patch - patch.mean()) / patch.std()
        scores = []
        ds = np.arange(int(d_true) - 20, int(d_true) + 21)
        for d in ds:
            xr = int(round(x - d))
            q = R[y - h:y + h + 1, xr - h:xr + h + 1].astype(float)
            q = (q - q.mean()) / (q.std() + 1e-9)
            scores.append((patch * q).mean())
        scores = np.array(scores)
        k = int(np.argmax(scores))
        assert scores[k] > 0.9
        assert abs(ds[k] - d_true) <= 1.0
        checked += 1
    assert checked >= 1


@pytest.mark.parametrize("vertical", [False, True])
def test_right_view_is_rendered_through_the_right_camera(vertical):
    """Rectified rows (columns for a vertical rig) of the strike point agree: same 3D scene, both cameras."""
    calib = default_calibration(vertical=vertical)
    s = make_scene(PRESETS["easy"], calib=calib, roi=(1216, 784, 640, 480), rng=4, n_larvae=2)
    rig = StereoRig.from_calibration(s.calib)
    for g in s.gt["larvae"]:
        pl = rig.rectify_points(np.array([g["left_px"]]), "left")[0]
        pr = rig.rectify_points(np.array([g["right_px"]]), "right")[0]
        axis = 0 if vertical else 1
        assert abs(pl[axis] - pr[axis]) < 1e-3
        if not g["flags"]:
            xr, yr = np.rint(g["right_px"]).astype(int)
            assert s.right_instances[yr, xr] == g["id"]
