"""match_points / match_centroids: conventions, options, reasons, uncertainty, validation."""

import time

import numpy as np
import pytest

from pestloc.matching import (REASONS, MatchConfig, MatchResult, match_centroids, match_points,
                              window_mask)


def texture(rng, shape_hw, blur_px=1.0):
    """Smooth periodic random texture, std 1 (Fourier-blurred white noise)."""
    H, W = shape_hw
    F = np.fft.fft2(rng.standard_normal((H, W)))
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    F *= np.exp(-2 * (np.pi * blur_px) ** 2 * (fx**2 + fy**2))
    t = np.real(np.fft.ifft2(F))
    return t / t.std(), F


def fourier_shift(F, dx=0.0, dy=0.0):
    """Texture whose value at (y, x) is the original's at (y - dy, x - dx)."""
    H, W = F.shape
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :]
    t = np.real(np.fft.ifft2(F * np.exp(-2j * np.pi * (fx * dx + fy * dy))))
    return t / np.real(np.fft.ifft2(F)).std()


def pair(rng, d, shape_hw=(120, 900), *, blur_px=1.0, noise=1.0, contrast=40.0, dy=0.0):
    """left(y, x) = right(y + dy, x - d): the match of left (y, x) is right (y + dy, x - d)."""
    _, F = texture(rng, shape_hw, blur_px)
    right = fourier_shift(F) * contrast + 128
    left = fourier_shift(F, d, -dy) * contrast + 128
    left += rng.normal(0, noise, shape_hw)
    right += rng.normal(0, noise, shape_hw)
    return left.astype(np.float32), right.astype(np.float32)


PTS = np.array([[520.3, 47.0], [700.0, 71.6], [388.0, 60.0]])


def test_convention_positive_disparity_right_is_x_minus_d():
    rng = np.random.default_rng(1)
    left, right = pair(rng, 231.4)
    res = match_points(left, right, PTS, disparity_range_px=(209, 313), window_px=(41, 15))
    assert isinstance(res, MatchResult)
    np.testing.assert_allclose(res.disparity_px, 231.4, atol=0.03)
    np.testing.assert_allclose(res.right_xy, np.column_stack([PTS[:, 0] - res.disparity_px,
                                                              PTS[:, 1]]))
    assert res.valid.all() and list(res.reason) == ["", "", ""]
    assert res.lr_consistent.all() and np.isnan(res.row_offset_px).all()
    assert np.all(res.score > 0.95) and np.all(res.second_ratio > 2)
    assert np.all(res.sharpness > 0) and np.all(res.texture > 1000)


def test_swapped_images_find_nothing_in_positive_range():
    rng = np.random.default_rng(2)
    left, right = pair(rng, 231.4)
    res = match_points(right, left, PTS, disparity_range_px=(209, 313), window_px=(41, 15))
    assert not res.valid.any()


@pytest.mark.parametrize("method", ["zncc", "ncc", "ssd"])
def test_methods_recover_shift(method):
    rng = np.random.default_rng(3)
    left, right = pair(rng, 250.7)
    res = match_points(left, right, PTS, disparity_range_px=(209, 313), window_px=(41, 15),
                       config=MatchConfig(method=method, min_score=0.5))
    np.testing.assert_allclose(res.disparity_px, 250.7, atol=0.05)
    assert res.valid.all(), res.reason
    assert np.all(res.score <= 1.0 + 1e-6) and np.all(res.score > 0.9)


def test_zncc_invariant_to_linear_brightness_change_ssd_is_not():
    rng = np.random.default_rng(4)
    left, right = pair(rng, 250.7)
    darker = 0.5 * right + 10
    kw = dict(disparity_range_px=(209, 313), window_px=(41, 15))
    a = match_points(left, right, PTS, **kw)
    b = match_points(left, darker, PTS, **kw)
    np.testing.assert_allclose(b.score, a.score, atol=1e-4)
    np.testing.assert_allclose(b.disparity_px, a.disparity_px, atol=1e-3)
    s = match_points(left, darker, PTS, **kw, config=MatchConfig(method="ssd"))
    assert np.all(s.score < 0.5) and not s.valid.any()


def test_mask_shaped_template_follows_the_larva_not_the_background():
    rng = np.random.default_rng(5)
    H, W, d_bg, d_obj = 120, 900, 215.0, 262.3
    left, right = pair(rng, d_bg, (H, W))
    obj_l, obj_r = pair(rng, d_obj, (H, W))
    yy, xx = np.mgrid[:H, :W]
    cx, cy = 600, 60
    body_l = ((xx - cx) / 30.0) ** 2 + ((yy - cy) / 6.0) ** 2 <= 1
    body_r = ((xx - (cx - d_obj)) / 30.0) ** 2 + ((yy - cy) / 6.0) ** 2 <= 1
    left[body_l], right[body_r] = obj_l[body_l], obj_r[body_r]
    w, h = 81, 25
    mask = body_l[cy - h // 2:cy + h // 2 + 1, cx - w // 2:cx + w // 2 + 1]
    np.testing.assert_array_equal(window_mask(body_l, (cx + 0.4, cy - 0.3), (w, h)), mask)
    assert mask.mean() < 0.4                              # mostly background in the window
    kw = dict(disparity_range_px=(200, 300), window_px=(w, h))
    plain = match_points(left, right, [[cx, cy]], **kw)
    masked = match_points(left, right, [[cx, cy]], **kw, template_masks=[mask])
    assert abs(masked.disparity_px[0] - d_obj) < 0.1
    assert abs(plain.disparity_px[0] - d_obj) > 5        # the background wins without a mask
    for method in ("ncc", "ssd"):
        m = match_points(left, right, [[cx, cy]], **kw, template_masks=[mask],
                         config=MatchConfig(method=method))
        assert abs(m.disparity_px[0] - d_obj) < 0.1, method
    assert masked.texture[0] > 1000


def test_reason_codes():
    rng = np.random.default_rng(6)
    left, right = pair(rng, 244.0, (120, 900))
    left[:, 350:460] = 128.0                              # flat: no texture
    pts = [[-3.0, 50.0], [np.nan, 50.0], [600.0, 3.0], [400.0, 60.0], [700.0, 60.0],
           [226.0, 60.0], [600.0, 60.0]]
    res = match_points(left, right, pts, disparity_range_px=(209, 242), window_px=(41, 15))
    assert list(res.reason[:4]) == ["out_of_image", "out_of_image", "near_border", "low_texture"]
    assert res.reason[4] == "outside_depth_range"         # true d = 244 > dmax = 242
    assert abs(res.disparity_px[4] - 244) < 0.1           # still measured (search margin)
    assert res.reason[5] == "near_border"                 # x - dmin - w/2 < 0: nothing to search
    assert np.isnan(res.disparity_px[:3]).all() and not res.valid[:6].any()
    ok = match_points(left, right, pts[6:], disparity_range_px=(209, 250), window_px=(41, 15))
    assert ok.valid[0] and abs(ok.disparity_px[0] - 244) < 0.05
    # a true disparity exactly at the range end is inside (the margin lets the peak be seen)
    edge = match_points(left, right, pts[6:], disparity_range_px=(244, 300), window_px=(41, 15))
    assert edge.valid[0], edge.reason
    assert set(res.reason) <= set(REASONS)


def test_ambiguous_periodic_texture():
    x = np.arange(900.0)
    rng = np.random.default_rng(7)
    right = 128 + 40 * np.sin(2 * np.pi * x / 37.0) + rng.normal(0, 1, (80, 900))
    left = 128 + 40 * np.sin(2 * np.pi * (x - 250) / 37.0) + rng.normal(0, 1, (80, 900))
    res = match_points(left, right, [[600.0, 40.0]], disparity_range_px=(209, 313),
                       window_px=(41, 15))
    assert res.second_ratio[0] < 1.15 and res.reason[0] == "ambiguous"


def test_lr_inconsistent_when_the_right_patch_prefers_another_left_place():
    rng = np.random.default_rng(8)
    H, W = 80, 900
    left = rng.normal(128, 3, (H, W))
    right = rng.normal(128, 3, (H, W))
    p = texture(rng, (15, 41))[0] * 40
    xr, x1, x2, y = 300, 550, 580, 40                     # d1 = 250, d2 = 280
    right[y - 7:y + 8, xr - 20:xr + 21] += p
    left[y - 7:y + 8, x2 - 20:x2 + 21] += p               # exact copy
    left[y - 7:y + 8, x1 - 20:x1 + 21] += 0.8 * p + texture(rng, (15, 41))[0] * 20
    res = match_points(left, right, [[x1, y]], disparity_range_px=(209, 313), window_px=(41, 15),
                       config=MatchConfig(min_score=0.5))
    assert abs(res.disparity_px[0] - 250) < 0.5
    assert not res.lr_consistent[0] and res.reason[0] == "lr_inconsistent"


def test_sigma_predicts_actual_spread_within_factor_1p5():
    rng = np.random.default_rng(9)
    for noise, win in [(6.0, (61, 21)), (3.0, (41, 15))]:
        errors, sigmas = [], []
        xs = np.arange(400.0, 880.0, 40.0)
        pts = np.column_stack([xs, np.full(xs.size, 40.0)])
        for _ in range(40):
            d = 220 + rng.uniform(0, 60)
            left, right = pair(rng, d, (80, 900), noise=noise)
            res = match_points(left, right, pts, disparity_range_px=(209, 313), window_px=win)
            assert res.valid.all(), res.reason
            errors.append(res.disparity_px - d)
            sigmas.append(res.sigma_px)
        spread = np.std(np.concatenate(errors))
        predicted = np.median(np.concatenate(sigmas))
        print(f"\nnoise {noise} window {win}: predicted {predicted:.4f} px, actual {spread:.4f} px,"
              f" ratio {predicted / spread:.2f}")
        assert 1 / 1.5 < predicted / spread < 1.5
    # a known noise level gives the same answer as the estimate from the peak score
    res_known = match_points(left, right, pts, disparity_range_px=(209, 313), window_px=win,
                             config=MatchConfig(noise_sigma=noise * np.sqrt(1.0)))
    ratio = np.median(res_known.sigma_px / res.sigma_px)
    assert 0.67 < ratio < 1.5


def test_row_search_measures_vertical_misalignment():
    rng = np.random.default_rng(10)
    left, right = pair(rng, 240.2, dy=0.8)
    kw = dict(disparity_range_px=(209, 313), window_px=(41, 15))
    res = match_points(left, right, PTS, **kw, config=MatchConfig(row_search_px=2))
    assert np.all(np.abs(res.row_offset_px - 0.8) < 0.2), res.row_offset_px
    np.testing.assert_allclose(res.right_xy[:, 1], PTS[:, 1] + res.row_offset_px)
    aligned = match_points(*pair(rng, 240.2), PTS, **kw, config=MatchConfig(row_search_px=2))
    assert np.all(np.abs(aligned.row_offset_px) < 0.2)
    np.testing.assert_allclose(aligned.disparity_px, 240.2, atol=0.05)


def test_per_point_ranges_and_colour_input():
    rng = np.random.default_rng(11)
    left, right = pair(rng, 250.0)
    rgb_l = np.repeat(np.clip(left, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    rgb_r = np.repeat(np.clip(right, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    ranges = [[240, 260], [209, 313], [100, 200]]
    res = match_points(rgb_l, rgb_r, PTS, disparity_range_px=ranges, window_px=(41, 15))
    np.testing.assert_allclose(res.disparity_px[:2], 250.0, atol=0.05)
    assert res.valid[:2].all() and not res.valid[2]


def test_validation_errors():
    img = np.zeros((50, 80), np.uint8)
    kw = dict(disparity_range_px=(10, 20), window_px=7)
    with pytest.raises(ValueError, match="same shape"):
        match_points(img, img[:, :70], [[40, 25]], **kw)
    with pytest.raises(ValueError, match="points_xy"):
        match_points(img, img, [40, 25], **kw)
    with pytest.raises(ValueError, match="dmin < dmax"):
        match_points(img, img, [[40, 25]], disparity_range_px=(20, 10), window_px=7)
    with pytest.raises(ValueError, match="disparity_range_px"):
        match_points(img, img, [[40, 25]], disparity_range_px=(10, np.inf), window_px=7)
    for bad in (8, (7, 4), 0, (7,)):
        with pytest.raises(ValueError, match="window_px"):
            match_points(img, img, [[40, 25]], disparity_range_px=(10, 20), window_px=bad)
    with pytest.raises(ValueError, match="template_masks"):
        match_points(img, img, [[40, 25]], **kw, template_masks=[np.ones((7, 5), bool)])
    with pytest.raises(ValueError, match="template_masks"):
        match_points(img, img, [[40, 25]], **kw, template_masks=[])
    with pytest.raises(ValueError, match="2D grey"):
        match_points(np.zeros((5, 5, 5, 5)), np.zeros((5, 5, 5, 5)), [[2, 2]], **kw)
    with pytest.raises(ValueError, match="method must be one of"):
        MatchConfig(method="sad")
    with pytest.raises(ValueError, match="subpixel must be one of"):
        MatchConfig(subpixel="gauss")
    with pytest.raises(ValueError, match="row_search_px"):
        MatchConfig(row_search_px=-1)
    with pytest.raises(ValueError, match="noise_sigma"):
        MatchConfig(noise_sigma=0.0)
    empty = match_points(img, img, np.zeros((0, 2)), **kw)
    assert empty.disparity_px.shape == (0,) and empty.reason.shape == (0,)


def test_speed_per_target_full_resolution():
    rng = np.random.default_rng(12)
    _, F = texture(rng, (256, 3072), 1.2)
    right = np.clip(np.real(np.fft.ifft2(F)) / np.real(np.fft.ifft2(F)).std() * 40 + 128, 0, 255)
    big_r = np.zeros((2048, 3072), np.uint8)
    big_l = np.zeros((2048, 3072), np.uint8)
    big_r[900:1156] = right.astype(np.uint8)
    big_l[900:1156] = np.roll(right, 260, axis=1).astype(np.uint8)
    pts = np.column_stack([rng.uniform(500, 3000, 50), rng.uniform(960, 1100, 50)])
    kw = dict(disparity_range_px=(209, 313), window_px=(121, 41))
    match_points(big_l, big_r, pts[:2], **kw)
    best = np.inf
    for _ in range(3):          # CPU time of this (single-threaded) process: robust to load
        t0 = time.process_time()
        res = match_points(big_l, big_r, pts, **kw)
        best = min(best, time.process_time() - t0)
    print(f"\n{best / len(pts) * 1e3:.3f} ms CPU per target (121x41 window, 105 disparities)")
    assert res.valid.all()
    assert best / len(pts) < 1.5e-3          # goal 0.5 ms; slack for a shared CI machine


def test_match_centroids_one_to_one_under_constraints():
    left = [[900, 100], [1200, 400], [1500, 100.5], [2000, 900]]
    right = [[640, 100.4], [1245, 100.2], [950, 401.0], [1990, 905]]
    m = match_centroids(left, right, (209, 313), row_tolerance_px=3)
    assert m.right_index.tolist() == [0, 2, 1, -1]
    np.testing.assert_allclose(m.disparity_px[:3], [260, 250, 255])
    assert np.isnan(m.disparity_px[3]) and np.isnan(m.row_diff_px[3])
    np.testing.assert_allclose(m.row_diff_px[:3], [0.4, 1.0, -0.3])
    none = match_centroids(left, np.zeros((0, 2)), (209, 313))
    assert (none.right_index == -1).all()
    with pytest.raises(ValueError, match="row_tolerance_px"):
        match_centroids(left, right, (209, 313), row_tolerance_px=-1)
    with pytest.raises(ValueError, match="dmin < dmax"):
        match_centroids(left, right, (313, 209))


def test_window_mask_at_border_and_validation():
    m = np.ones((20, 30), bool)
    out = window_mask(m, (1.0, 18.0), (7, 5))
    assert out.shape == (5, 7)
    np.testing.assert_array_equal(out[:, :2], False)      # columns -2, -1: outside
    np.testing.assert_array_equal(out[4:, :], False)      # row 20: outside
    assert out[:4, 2:].all()
    assert not window_mask(m, (100.0, 100.0), 5).any()
    with pytest.raises(ValueError, match="mask"):
        window_mask(np.ones(5, bool), (1, 1), 3)
    with pytest.raises(ValueError, match="window_px"):
        window_mask(m, (1, 1), 4)


def test_best_poly_falls_back_to_parabola_where_half_pixel_strip_leaves_image():
    rng = np.random.default_rng(13)
    left, right = pair(rng, 250.3)
    pts = [[273.0, 60.0]]                  # right window starts at column 3: no room for 8 taps
    kw = dict(disparity_range_px=(209, 313), window_px=(41, 15))
    bp = match_points(left, right, pts, **kw)
    pb = match_points(left, right, pts, **kw, config=MatchConfig(subpixel="parabola"))
    assert bp.valid[0] and abs(bp.disparity_px[0] - 250.3) < 0.1
    assert bp.disparity_px[0] == pytest.approx(pb.disparity_px[0], abs=1e-9)
