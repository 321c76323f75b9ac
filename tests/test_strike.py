"""Tests for pestloc.strike: path, midpoint, width, rules, flags, 2D accuracy.

The synthetic larvae here are tubes (all points within ``r`` of a smooth
centreline, so a capsule with round ends) rendered as masks:

- ``render_tube_2d``: a tube drawn in the image plane (supersampled x4,
  thresholded at 0.5 coverage).
- ``make_projected_tube``: a 3D tube on a tilted plane at 400-600 mm seen by
  a pinhole camera (fx = 2500 px). Its silhouette is the union of the
  silhouettes of the spheres of radius r centred on the centreline; each of
  these is the conic where the sphere's tangent cone meets the image plane,
  drawn as an exact ellipse on a supersampled canvas. The ground truth is
  the projection of ``C + r u`` (INTERFACES.md).

``benchmarks/bench_thinning.py`` and ``tests/test_skeleton.py`` load these
generators from this file.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from pestloc.strike import StrikeConfig, StrikePoint2D, freeman_chain_code, midpoint_along, strike_point

FX_PX = 2500.0
K_LEFT = np.array([[FX_PX, 0.0, 1589.6], [0.0, FX_PX, 1034.15], [0.0, 0.0, 1.0]])
IMAGE_SIZE_WH = (3072, 2048)
SUPERSAMPLE = 4


# ----------------------------------------------------------------------------- generators
def _plane_curve(rng: np.random.Generator, length: float, kappa_max: float,
                 n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random smooth plane curve parametrised by arc length: (s (n,), xy (n, 2))."""
    s = np.linspace(0.0, length, n)
    a0, a1, a2 = rng.uniform(-1.0, 1.0, 3)
    norm = abs(a0) + abs(a1) + abs(a2)
    scale = kappa_max * rng.uniform(0.0, 1.0) / max(norm, 1e-9)
    ph1, ph2 = rng.uniform(0.0, 2 * np.pi, 2)
    kappa = scale * (a0 + a1 * np.cos(2 * np.pi * s / length + ph1)
                     + a2 * np.cos(4 * np.pi * s / length + ph2))
    ds = s[1] - s[0]
    heading = rng.uniform(0.0, 2 * np.pi) + np.concatenate(
        [[0.0], np.cumsum((kappa[1:] + kappa[:-1]) / 2 * ds)])
    d = np.column_stack([np.cos(heading), np.sin(heading)])
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum((d[1:] + d[:-1]) / 2 * ds, axis=0)])
    return s, xy


def render_tube_2d(rng: np.random.Generator | int | None, width_px: float, length_px: float,
                   *, max_turn_deg: float = 120.0, margin_px: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A tube of the given width around a random smooth plane curve, as a tight bool crop.

    Returns ``(mask (H, W) bool, centreline_xy (n, 2))`` in crop pixels.
    """
    rng = np.random.default_rng(rng)
    r = width_px / 2
    kappa_max = min(1.0 / (2.5 * r), math.radians(max_turn_deg) / length_px)
    _, xy = _plane_curve(rng, length_px, kappa_max, max(int(length_px * 4), 50))
    lo = xy.min(axis=0) - r - margin_px
    xy = xy - np.floor(lo)
    w, h = (np.ceil(xy.max(axis=0) + r + margin_px)).astype(int) + 1
    ss = SUPERSAMPLE
    canvas = np.full((h * ss, w * ss), 255, np.uint8)
    pts = np.round(((xy + 0.5) * ss - 0.5) * 16).astype(np.int32)
    cv2.polylines(canvas, [pts.reshape(-1, 1, 2)], False, 0, 1, cv2.LINE_8, shift=4)
    dist = cv2.distanceTransform(canvas, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    inside = (dist < r * ss).astype(np.float32)
    coverage = cv2.resize(inside, (w, h), interpolation=cv2.INTER_AREA)
    return coverage >= 0.5, xy


def _sphere_ellipses(centres_mm: np.ndarray, r_mm: float, A: np.ndarray) -> list:
    """Image ellipses (RotatedRect tuples) of spheres seen from the origin, in canvas pixels.

    ``A`` (3, 3) maps canvas pixel homogeneous coordinates to image pixels.
    """
    K_inv = np.linalg.inv(K_LEFT)
    H = K_inv @ A
    out = []
    for P in centres_mm:
        d2 = P @ P
        a = P / math.sqrt(d2)
        M = np.outer(a, a) - (1.0 - r_mm * r_mm / d2) * np.eye(3)
        Mc = H.T @ M @ H
        Q, b, c = Mc[:2, :2], Mc[:2, 2], Mc[2, 2]
        Q_inv = np.linalg.inv(Q)
        u0 = -Q_inv @ b
        k = c - b @ Q_inv @ b
        lam, vec = np.linalg.eigh(-Q)
        axes = np.sqrt(k / lam)
        angle = math.degrees(math.atan2(vec[1, 0], vec[0, 0]))
        # cv2's filled ellipse also covers the pixels its outline touches, i.e. it is about
        # half a canvas pixel too large all round: shrink the semi-axes by 0.5 to compensate
        # (area within 0.5 % of pi a b for the sizes here).
        axes = np.maximum(axes - 0.5, 0.5)
        out.append(((float(u0[0]), float(u0[1])), (float(2 * axes[0]), float(2 * axes[1])), angle))
    return out


def make_projected_tube(rng: np.random.Generator | int | None, *, max_tilt_deg: float = 35.0,
                        radius_mm: tuple[float, float] = (0.75, 2.25),
                        length_mm: tuple[float, float] = (15.0, 35.0),
                        depth_mm: tuple[float, float] = (400.0, 600.0),
                        centre_xy_px: tuple[float, float] | None = None) -> dict:
    """A random 3D tube on a tilted plane, its silhouette crop and its true strike point.

    Returns a dict with ``mask`` (H, W) bool crop, ``origin_xy`` (crop origin
    in image pixels), ``strike_xy`` (projection of ``C + r u`` in crop
    pixels), ``body_width_px`` (2 r fx / Z at the strike point), ``radius_mm``,
    ``length_mm``, ``tilt_deg``, ``centreline_mm`` (n, 3). The body's
    midpoint is at image pixel ``centre_xy_px`` (default: random).
    """
    rng = np.random.default_rng(rng)
    r = rng.uniform(*radius_mm)
    length = rng.uniform(*length_mm)
    n = int(length / (r / 8)) + 1
    s, xy = _plane_curve(rng, length, min(1.0 / (2.5 * r), math.radians(150) / length), n)
    # Plane through the body: normal tilted from the optical axis by up to max_tilt_deg.
    tilt = math.radians(rng.uniform(0.0, max_tilt_deg))
    az = rng.uniform(0.0, 2 * np.pi)
    normal = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
    e1 = np.cross(normal, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    mid = n // 2  # s[mid] == length / 2 (n odd) or close to it: interpolate exactly below
    xy_mid = np.array([np.interp(length / 2, s, xy[:, 0]), np.interp(length / 2, s, xy[:, 1])])
    z0 = rng.uniform(*depth_mm)
    w_img, h_img = IMAGE_SIZE_WH
    u0 = rng.uniform(250, w_img - 250)
    v0 = rng.uniform(250, h_img - 250)
    if centre_xy_px is not None:  # else anywhere in the image, 250 px from its borders
        u0, v0 = centre_xy_px
    C = np.array([(u0 - K_LEFT[0, 2]) * z0 / FX_PX, (v0 - K_LEFT[1, 2]) * z0 / FX_PX, z0])
    pts = C + (xy - xy_mid)[:, :1] * e1 + (xy - xy_mid)[:, 1:] * e2
    del mid
    # Tangent at the midpoint (heading derivative of the plane curve).
    ds = 1e-3 * length
    p_a = np.array([np.interp(length / 2 - ds, s, xy[:, 0]), np.interp(length / 2 - ds, s, xy[:, 1])])
    p_b = np.array([np.interp(length / 2 + ds, s, xy[:, 0]), np.interp(length / 2 + ds, s, xy[:, 1])])
    t2 = (p_b - p_a) / np.linalg.norm(p_b - p_a)
    t = t2[0] * e1 + t2[1] * e2
    u = -C - (-C @ t) * t
    u /= np.linalg.norm(u)
    S = C + r * u
    proj = (K_LEFT @ pts.T).T
    proj_xy = proj[:, :2] / proj[:, 2:]
    r_px_max = r * FX_PX / pts[:, 2].min() * 1.2
    lo = np.floor(proj_xy.min(axis=0) - r_px_max - 3).astype(int)
    hi = np.ceil(proj_xy.max(axis=0) + r_px_max + 3).astype(int)
    w, h = hi - lo + 1
    ss = SUPERSAMPLE
    A = np.array([[1 / ss, 0, 0.5 / ss - 0.5 + lo[0]], [0, 1 / ss, 0.5 / ss - 0.5 + lo[1]], [0, 0, 1]])
    canvas = np.zeros((h * ss, w * ss), np.uint8)
    for box in _sphere_ellipses(pts, r, A):
        cv2.ellipse(canvas, box, 255, -1, cv2.LINE_8)
    coverage = cv2.resize(canvas.astype(np.float32) / 255.0, (int(w), int(h)), interpolation=cv2.INTER_AREA)
    s_img = K_LEFT @ S
    return {"mask": coverage >= 0.5, "origin_xy": lo.astype(float),
            "strike_xy": s_img[:2] / s_img[2] - lo, "body_width_px": 2 * r * FX_PX / S[2],
            "radius_mm": r, "length_mm": length, "tilt_deg": math.degrees(tilt), "centreline_mm": pts}


def render_bar(width_px: float, length_px: float, angle_deg: float, *,
               ss: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Anti-aliased analytic rectangle (flat ends) thresholded at 0.5; returns (mask, centre_xy)."""
    th = math.radians(angle_deg)
    t = np.array([math.cos(th), math.sin(th)])
    n = np.array([-t[1], t[0]])
    half = np.abs(t) * length_px / 2 + np.abs(n) * width_px / 2
    w, h = (np.ceil(2 * half) + 8).astype(int)
    centre = np.array([w / 2 + 0.3, h / 2 - 0.2])
    ys, xs = np.mgrid[0:h * ss, 0:w * ss]
    x = (xs + 0.5) / ss - 0.5 - centre[0]
    y = (ys + 0.5) / ss - 0.5 - centre[1]
    inside = (np.abs(x * t[0] + y * t[1]) <= length_px / 2) & (np.abs(x * n[0] + y * n[1]) <= width_px / 2)
    return inside.reshape(h, ss, w, ss).mean(axis=(1, 3)) >= 0.5, centre


def render_ring(radius_px: float, width_px: float, *, narrow_at_deg: float | None = None,
                tail_px: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A curled larva: an annulus, optionally pinched at one angle (where head meets tail)
    or with a straight tail hanging down from angle 0 ("6" shape). Returns (mask, centre_xy)."""
    h = int(2 * radius_px + width_px + 10 + tail_px)
    w = int(2 * radius_px + width_px + 10)
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = w / 2 + 0.3, radius_px + width_px / 2 + 5.2
    r = np.hypot(xx - cx, yy - cy)
    ang = np.degrees(np.arctan2(yy - cy, xx - cx)) % 360
    half = np.full(r.shape, width_px / 2)
    if narrow_at_deg is not None:
        d = np.abs((ang - narrow_at_deg + 180) % 360 - 180)
        half *= 1 - 0.45 * np.exp(-(d / 12) ** 2)
    mask = np.abs(r - radius_px) < half
    if tail_px:
        mask |= (np.abs(xx - (cx + radius_px)) < width_px / 2) & (yy > cy) & (yy < cy + radius_px + tail_px)
    return mask, np.array([cx, cy])


def ndimage_holes(mask: np.ndarray) -> int:
    from scipy import ndimage
    return ndimage.label(~np.pad(mask, 1))[1] - 1


def inside(mask: np.ndarray, point_xy: np.ndarray) -> bool:
    x, y = np.round(point_xy).astype(int)
    return bool(0 <= y < mask.shape[0] and 0 <= x < mask.shape[1] and mask[y, x])


# ----------------------------------------------------------------------------- chain code, midpoint
def test_freeman_chain_code_and_length():
    path = np.array([[0, 0], [1, 0], [2, -1], [2, -2], [1, -3], [0, -3], [-1, -2], [-1, -1], [0, 0]])
    codes = freeman_chain_code(path)
    np.testing.assert_array_equal(codes, [0, 1, 2, 3, 4, 5, 6, 7])
    from pestloc.strike import chain_length
    assert chain_length(codes) == pytest.approx(4 + 4 * math.sqrt(2))
    with pytest.raises(ValueError, match="8-neighbour"):
        freeman_chain_code([[0, 0], [2, 0]])
    with pytest.raises(ValueError, match="8-neighbour"):
        freeman_chain_code([[0, 0], [0, 0]])
    with pytest.raises(ValueError, match="shape"):
        freeman_chain_code(np.zeros((3, 3)))


def test_midpoint_along_segment_lengths_and_cumulative():
    path = np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [10.0, 3.0]])
    seg = np.array([4.0, 3.0, 6.0])  # total 13, half 6.5: 2.5 into the second segment
    np.testing.assert_allclose(midpoint_along(path, seg), [4.0, 2.5])
    np.testing.assert_allclose(midpoint_along(path, np.concatenate([[0.0], np.cumsum(seg)])), [4.0, 2.5])
    # Other weights (e.g. 3D segment lengths) move the point accordingly.
    np.testing.assert_allclose(midpoint_along(path, [1.0, 1.0, 10.0]), [6.4, 3.0])  # 4 of 10 into the last
    # 3D paths work too.
    p3 = np.column_stack([path, [0.0, 1.0, 2.0, 3.0]])
    np.testing.assert_allclose(midpoint_along(p3, seg), [4.0, 2.5, 1.0 + 2.5 / 3])
    np.testing.assert_allclose(midpoint_along(path[:1], []), path[0])
    np.testing.assert_allclose(midpoint_along(path, [0.0, 0.0, 0.0]), path[0])
    with pytest.raises(ValueError, match="N-1=3"):
        midpoint_along(path, [1.0, 2.0])
    with pytest.raises(ValueError, match=">= 0"):
        midpoint_along(path, [1.0, -2.0, 1.0])
    with pytest.raises(ValueError, match=">= 0"):
        midpoint_along(path, [1.0, np.nan, 1.0])
    with pytest.raises(ValueError, match="shape"):
        midpoint_along(np.zeros((0, 2)), [])


# ----------------------------------------------------------------------------- width, length
@pytest.mark.parametrize("width", np.linspace(6, 28, 12))
def test_width_on_rendered_bars(width):
    rng = np.random.default_rng(int(width * 10))
    for angle in rng.uniform(0, 180, 3):
        mask, centre = render_bar(width, 6 * width, angle)
        sp = strike_point(mask)
        assert abs(sp.body_width_px - width) < 0.5
        assert np.hypot(*(sp.point_xy - centre)) < 0.06 * width
        assert sp.body_length_px == pytest.approx(6 * width, abs=max(2.5, 0.04 * width * 6))
        assert sp.flags == ()


def test_width_is_run_length_on_axis_aligned_bars():
    for w in range(6, 29):  # even and odd runs: w pixels measure w, not 2*edt - 1
        mask = np.zeros((w + 6, 8 * w), dtype=bool)
        mask[3:3 + w, 3:-3] = True
        sp = strike_point(mask)
        assert sp.body_width_px == pytest.approx(w, abs=0.05)
        np.testing.assert_allclose(sp.point_xy, [(8 * w - 1) / 2, 3 + (w - 1) / 2], atol=0.05)


def test_straight_tube_length_tip_to_tip():
    for width, length in ((6, 60), (14, 120), (28, 200)):
        mask, centre_xy = render_tube_2d(0, width, length, max_turn_deg=0)
        sp = strike_point(mask)
        assert sp.body_length_px == pytest.approx(length + width, abs=1.5)
        np.testing.assert_allclose(sp.point_xy, centre_xy[len(centre_xy) // 2], atol=0.6)


def test_path_is_ordered_with_its_arclength():
    mask, _ = render_tube_2d(4, 10, 120)
    sp = strike_point(mask)
    assert sp.path_xy.shape == (sp.arclength_px.size, 2)
    steps = np.hypot(*np.diff(sp.path_xy, axis=0).T)
    assert np.all(steps[1:-1] < 1.6)  # neighbouring skeleton samples (ends: extensions)
    np.testing.assert_allclose(np.diff(sp.arclength_px), steps)
    assert sp.arclength_px[0] == 0 and sp.arclength_px[-1] == pytest.approx(sp.body_length_px)
    # The strike point is the path midpoint moved across the body by < 1 px.
    mid = midpoint_along(sp.path_xy, sp.arclength_px)
    assert np.hypot(*(mid - sp.point_xy)) < 1.0
    # Chain code of the skeleton pixel path and its length; the body is 120 + 10 px tip to tip.
    from pestloc.strike import chain_length
    assert sp.chain_code.size > 50 and sp.skeleton_length_px == pytest.approx(chain_length(sp.chain_code))
    assert sp.body_length_px == pytest.approx(130, abs=2.0)
    assert sp.skeleton.shape == mask.shape and not np.any(sp.skeleton & ~mask)


# ----------------------------------------------------------------------------- invariance
@pytest.mark.parametrize("seed", range(6))
def test_midpoint_invariant_under_rotations_and_flips(seed):
    mask, _ = render_tube_2d(seed, 6 + 4 * seed, 90 + 20 * seed)
    h, w = mask.shape
    ref = strike_point(mask).point_xy
    to_orig = {  # transformed mask, map from its (x, y) back to the original (x, y)
        "rot90": (np.rot90(mask, 1), lambda p: np.array([w - 1 - p[1], p[0]])),
        "rot180": (np.rot90(mask, 2), lambda p: np.array([w - 1 - p[0], h - 1 - p[1]])),
        "rot270": (np.rot90(mask, 3), lambda p: np.array([p[1], h - 1 - p[0]])),
        "fliplr": (mask[:, ::-1], lambda p: np.array([w - 1 - p[0], p[1]])),
        "flipud": (mask[::-1], lambda p: np.array([p[0], h - 1 - p[1]])),
        "transpose": (mask.T, lambda p: np.array([p[1], p[0]])),
    }
    for name, (m, back) in to_orig.items():
        p = back(strike_point(m).point_xy)
        assert np.hypot(*(p - ref)) < 0.5, name


# ----------------------------------------------------------------------------- rules
def test_rules():
    mask, _ = render_tube_2d(7, 10, 140, max_turn_deg=150)
    pts = np.column_stack(np.nonzero(mask)[::-1]).astype(float)
    sp_c = strike_point(mask, StrikeConfig(rule="centroid"))
    np.testing.assert_allclose(sp_c.point_xy, pts.mean(axis=0), atol=1e-9)
    sp_m = strike_point(mask, StrikeConfig(rule="min_enclosing_circle"))
    (cx, cy), _ = cv2.minEnclosingCircle(pts.astype(np.float32))
    np.testing.assert_allclose(sp_m.point_xy, [cx, cy], atol=1e-3)
    sp_s = strike_point(mask)
    assert sp_s.rule == "skeleton_midpoint" and sp_c.rule == "centroid"
    assert inside(mask, sp_s.point_xy)
    for sp in (sp_c, sp_m):  # same path and length whatever the rule
        assert sp.body_length_px == pytest.approx(sp_s.body_length_px)
        assert sp.body_width_px == pytest.approx(10, abs=1.0)
    with pytest.raises(ValueError, match="rule must be one of"):
        StrikeConfig(rule="tip")
    with pytest.raises(ValueError, match="thinning must be one of"):
        StrikeConfig(thinning="guo_hall")
    with pytest.raises(ValueError, match="smoothing_sigma_px"):
        StrikeConfig(smoothing_sigma_px=-1.0)
    with pytest.raises(TypeError, match="StrikeConfig"):
        strike_point(mask, {"rule": "centroid"})


def test_zhang_suen_and_freeman_options_agree():
    mask, _ = render_tube_2d(9, 12, 150)
    ref = strike_point(mask).point_xy
    for cfg in (StrikeConfig(thinning="zhang_suen"), StrikeConfig(arclength="freeman")):
        sp = strike_point(mask, cfg)
        assert np.hypot(*(sp.point_xy - ref)) < 0.15 * 12
    assert strike_point(mask, StrikeConfig(arclength="freeman")).body_length_px > \
        strike_point(mask).body_length_px  # the chain length over-counts


# ----------------------------------------------------------------------------- flags
@pytest.mark.parametrize("kwargs", [dict(radius_px=20, width_px=8),
                                    dict(radius_px=25, width_px=10, narrow_at_deg=90),
                                    dict(radius_px=30, width_px=14, narrow_at_deg=200),
                                    dict(radius_px=20, width_px=8, tail_px=30)])
def test_curled_point_on_the_body(kwargs):
    mask, centre = render_ring(**kwargs)
    sp = strike_point(mask)
    assert "curled" in sp.flags and "too_small" not in sp.flags
    assert inside(mask, sp.point_xy)
    if not kwargs.get("tail_px"):  # the reference's rule lands in the ring's hole
        assert not inside(mask, strike_point(mask, StrikeConfig(rule="min_enclosing_circle")).point_xy)
    assert sp.body_width_px == pytest.approx(kwargs["width_px"], abs=1.0)
    if "narrow_at_deg" in kwargs:  # the ring closes at the pinch: the point is opposite it
        ang = math.degrees(math.atan2(sp.point_xy[1] - centre[1], sp.point_xy[0] - centre[0]))
        opposite = kwargs["narrow_at_deg"] + 180
        assert abs((ang - opposite + 180) % 360 - 180) < 15


def render_closed_ring(radius_px: float, width_px: float, junction_deg: float,
                       inner_pinch_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """A curled larva whose rounded head and tail meet at `junction_deg`: discs of the body's width swept
    along the circle from just past the junction round to just before it, so the two end caps overlap and
    leave a notch in the outline. At `inner_pinch_deg` the ring is narrower from the inside only (a mask
    whose inner rim bulges), so that there the ring is narrowest but its outer outline stays round."""
    h = w = int(2 * radius_px + width_px + 10)
    yy, xx = np.mgrid[0:h, 0:w]
    cx, cy = w / 2 + 0.3, h / 2 + 0.2
    mask = np.zeros((h, w), bool)
    gap = math.degrees(1.5 * width_px / 2 / radius_px)          # the caps' centres 1.5 half-widths apart
    for a in np.arange(junction_deg + gap / 2, junction_deg + 360 - gap / 2 + 1e-9, 1.0):
        px, py = cx + radius_px * math.cos(math.radians(a)), cy + radius_px * math.sin(math.radians(a))
        mask |= np.hypot(xx - px, yy - py) <= width_px / 2
    r = np.hypot(xx - cx, yy - cy)
    ang = np.degrees(np.arctan2(yy - cy, xx - cx)) % 360
    d = np.abs((ang - inner_pinch_deg + 180) % 360 - 180)
    mask &= r >= radius_px - width_px / 2 + 0.45 * width_px * np.exp(-(d / 10) ** 2)
    return mask, np.array([cx, cy])


@pytest.mark.parametrize("junction_deg, pinch_deg", [(0, 120), (75, 250), (200, 330)])
def test_a_closed_ring_closes_at_the_notch_between_head_and_tail(junction_deg, pinch_deg):
    """The point is opposite the notch where head and tail meet (the default, ``ring_closing="notch"``), not
    opposite the ring's narrowest place (``"narrowest"``, the rule before)."""
    mask, centre = render_closed_ring(32, 18, junction_deg, pinch_deg)
    assert ndimage_holes(mask) == 1

    def angle(sp):
        return math.degrees(math.atan2(sp.point_xy[1] - centre[1], sp.point_xy[0] - centre[0]))

    def off(a, b):
        return abs((a - b + 180) % 360 - 180)
    sp = strike_point(mask)
    assert "curled" in sp.flags and inside(mask, sp.point_xy)
    assert off(angle(sp), junction_deg + 180) < 15
    old = strike_point(mask, StrikeConfig(ring_closing="narrowest"))   # opposite the pinch
    assert off(angle(old), pinch_deg + 180) < 15
    # no notch deep enough: the narrowest place decides
    assert strike_point(mask, StrikeConfig(ring_closing="notch", min_notch_over_width=0.5)).point_xy == \
        pytest.approx(old.point_xy)


def test_a_notch_that_is_not_the_deepest_by_far_is_not_taken():
    """A second notch as deep as the first (a mask cut by its box has two corners alike): no notch is trusted,
    and the ring closes at its narrowest place."""
    mask, centre = render_closed_ring(32, 18, 0, 120)
    a = math.radians(210)                        # a disc bitten out of the outer rim, 3.5 px deep (the junction: 3)
    yy, xx = np.mgrid[0:mask.shape[0], 0:mask.shape[1]]
    bitten = mask & (np.hypot(xx - (centre[0] + 45 * math.cos(a)), yy - (centre[1] + 45 * math.sin(a))) > 7.5)
    narrowest = StrikeConfig(ring_closing="narrowest")
    assert strike_point(bitten).point_xy == pytest.approx(strike_point(bitten, narrowest).point_xy)
    # the junction's notch alone is taken (it is at least twice as deep as any other)
    assert strike_point(mask).point_xy != pytest.approx(strike_point(mask, narrowest).point_xy)
    # without the prominence test the bite is taken for the junction: the point lands opposite it
    sp = strike_point(bitten, StrikeConfig(min_notch_prominence=1.0))
    ang = math.degrees(math.atan2(sp.point_xy[1] - centre[1], sp.point_xy[0] - centre[0]))
    assert abs((ang - 30 + 180) % 360 - 180) < 15


def test_a_ring_closed_at_a_guess_says_so():
    """A bare ring with no notch closes at its narrowest place: flagged `ring_guessed`, with an along-path sigma of
    the ring's radius; a ring closed at its notch, or a ring with a tail, is not."""
    bare, _ = render_ring(radius_px=20, width_px=8)
    sp = strike_point(bare)
    assert "ring_guessed" in sp.flags and sp.along_sigma_px == pytest.approx(20, rel=0.15)
    notched, _ = render_closed_ring(32, 18, 75, 250)
    tailed, _ = render_ring(radius_px=20, width_px=8, tail_px=30)
    for mask in (notched, tailed):
        sp = strike_point(mask)
        assert "curled" in sp.flags and "ring_guessed" not in sp.flags and sp.along_sigma_px == 0.0


def test_ring_closing_options_are_checked():
    with pytest.raises(ValueError, match="ring_closing"):
        StrikeConfig(ring_closing="widest")
    with pytest.raises(ValueError, match="min_notch_over_width"):
        StrikeConfig(min_notch_over_width=-1.0)
    with pytest.raises(ValueError, match="min_notch_prominence"):
        StrikeConfig(min_notch_prominence=float("nan"))


def test_pinhole_is_not_a_curl():
    mask, _ = render_tube_2d(2, 14, 120)
    x, y = np.round(strike_point(mask).point_xy).astype(int)
    holed = mask.copy()
    holed[y - 1:y + 1, x - 1:x + 1] = False  # a 2x2 px segmentation hole in mid-body
    assert ndimage_holes(holed) == 1
    sp = strike_point(holed)
    assert sp.flags == ()
    assert inside(holed, sp.point_xy)
    body = np.zeros((26, 110), dtype=bool)
    body[3:23, 5:105] = True  # 20 px wide
    body[8:18, 40:70] = False  # a 10 x 30 px hole: a ring, not a pin-hole
    sp = strike_point(body)
    assert sp.flags == ("curled",) and inside(body, sp.point_xy)


def test_truncated():
    mask = np.zeros((20, 60), dtype=bool)
    mask[5:13, 0:50] = True  # touches the crop's left side
    assert strike_point(mask).flags == ()
    assert strike_point(mask, touches_border=True).flags == ("truncated",)
    assert strike_point(mask, touches_border=["left"]).flags == ("truncated",)
    assert strike_point(mask, touches_border=("right", "top")).flags == ()
    padded = np.pad(mask, 2)
    assert strike_point(padded, touches_border=True).flags == ()  # padding: not at the border
    with pytest.raises(ValueError, match="touches_border"):
        strike_point(mask, touches_border=["west"])


def test_too_small_and_tiny_masks():
    blob = np.zeros((12, 14), dtype=bool)
    yy, xx = np.mgrid[0:12, 0:14]
    blob[((xx - 6.6) / 5) ** 2 + ((yy - 5.2) / 3.5) ** 2 <= 1] = True  # 10 x 7 px ellipse
    sp = strike_point(blob)
    assert "too_small" in sp.flags and sp.rule == "centroid"
    np.testing.assert_allclose(sp.point_xy, np.argwhere(blob)[:, ::-1].mean(axis=0))
    for shape, pix in (((1, 1), [(0, 0)]), ((5, 7), [(2, 3)]), ((5, 7), [(2, 3), (2, 4)])):
        m = np.zeros(shape, dtype=bool)
        for r, c in pix:
            m[r, c] = True
        sp = strike_point(m)
        assert "too_small" in sp.flags
        np.testing.assert_allclose(sp.point_xy, np.mean([(c, r) for r, c in pix], axis=0))
        assert 0.5 <= sp.body_width_px <= 1.5
    with pytest.raises(ValueError, match="empty"):
        strike_point(np.zeros((4, 5), dtype=bool))
    with pytest.raises(ValueError, match="2-D"):
        strike_point(np.ones((4, 5, 3), dtype=bool))


def test_fragmented_uses_largest_component():
    mask, _ = render_tube_2d(5, 10, 100)
    ref = strike_point(mask)
    noisy = np.pad(mask, ((0, 0), (0, 8)))
    noisy[1:3, -3:-1] = True  # a speck
    sp = strike_point(noisy)
    assert sp.flags == ("fragmented",)
    np.testing.assert_allclose(sp.point_xy, ref.point_xy, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), h=st.integers(3, 50), w=st.integers(3, 70),
       sigma=st.floats(1.0, 4.0), fill=st.floats(0.05, 0.6))
@example(seed=287, h=3, w=56, sigma=2.0, fill=0.34375)   # midpoint on the edge of a one-pixel gap
@example(seed=2147, h=19, w=19, sigma=1.0, fill=0.25)   # a ragged ring: every chord missed the mask
def test_random_blobs_never_crash(seed, h, w, sigma, fill):
    from scipy import ndimage
    rng = np.random.default_rng(seed)
    f = ndimage.gaussian_filter(rng.normal(size=(h, w)), sigma)
    mask = f > np.quantile(f, 1 - fill)
    sp = strike_point(mask)
    assert isinstance(sp, StrikePoint2D)
    assert np.all(np.isfinite(sp.point_xy)) and np.isfinite(sp.body_width_px) and sp.body_width_px > 0
    assert -0.5 <= sp.point_xy[0] <= w - 0.5 and -0.5 <= sp.point_xy[1] <= h - 0.5
    assert np.all(np.diff(sp.arclength_px) >= 0)
    if sp.rule == "skeleton_midpoint":  # curled or not, the point is on the body
        assert inside(mask, sp.point_xy)
    from pestloc.strike import end_cut_spans, end_width_ratios
    for v in end_cut_spans(mask, sp.path_xy, sp.body_width_px) + end_width_ratios(mask, sp.path_xy,
                                                                                  sp.body_width_px):
        assert np.isnan(v) or v >= 0


# ----------------------------------------------------------------------------- fast paths
def _graph_path(skel: np.ndarray) -> np.ndarray:
    """(row, col) of the double-sweep longest path of the sparse graph (the general code)."""
    from scipy.sparse.csgraph import connected_components

    from pestloc.strike import _longest_path, _skeleton_graph
    rows, cols, g = _skeleton_graph(skel)
    _, comp = connected_components(g, directed=False)
    order = _longest_path(g, np.flatnonzero(comp == np.argmax(np.bincount(comp))))
    return np.column_stack([rows[order], cols[order]])


def _path_skeleton(rc: list[tuple[int, int]], shape=(12, 12)) -> np.ndarray:
    skel = np.zeros(shape, dtype=bool)
    skel[tuple(np.array(rc).T)] = True
    return skel


@pytest.mark.parametrize("rc", [
    [(5, 2), (5, 3), (5, 4), (5, 5), (5, 6)],                        # straight: tie from the end
    [(5, 2), (5, 3), (4, 4), (5, 5), (5, 6)],                        # raster-first in the middle, tie
    [(6, 1), (5, 2), (4, 3), (4, 4), (5, 5), (6, 6), (7, 7), (8, 7)],  # no tie, farther end second
    [(2, 2), (3, 3)], [(2, 2), (2, 3)],                              # two pixels
    [(8, 1), (7, 2), (6, 3), (5, 4), (4, 4), (3, 4), (2, 5), (1, 6)],
])
def test_simple_path_walk_matches_graph_double_sweep(rc):
    from pestloc.strike import _simple_path
    skel = _path_skeleton(rc)
    for k in range(4):  # all turns and a flip: ties and raster order change
        for s in (np.rot90(skel, k), np.rot90(skel, k)[::-1]):
            s = np.ascontiguousarray(s)
            np.testing.assert_array_equal(_simple_path(s), _graph_path(s))


def test_simple_path_refuses_branches_loops_and_pieces():
    from pestloc.strike import _simple_path
    branch = _path_skeleton([(5, 2), (5, 3), (5, 4), (5, 5), (4, 4), (3, 4)])
    loop = _path_skeleton([(3, 3), (3, 4), (4, 5), (5, 4), (5, 3), (4, 2)])
    pieces = _path_skeleton([(2, 2), (2, 3), (2, 4), (8, 2), (8, 3)])
    single = _path_skeleton([(4, 4)])
    for skel in (branch, loop, pieces, single):
        assert _simple_path(skel).shape == (0, 2)


def test_simple_path_on_thinned_tubes_matches_graph():
    from pestloc.skeleton import thin
    from pestloc.strike import _simple_path
    rng = np.random.default_rng(3)
    n_simple = 0
    for _ in range(25):
        mask, _ = render_tube_2d(rng, rng.uniform(4, 20), rng.uniform(30, 120))
        skel = thin(np.pad(mask, 3))
        rc = _simple_path(skel)
        if rc.shape[0]:
            n_simple += 1
            np.testing.assert_array_equal(rc, _graph_path(skel))
    assert n_simple >= 15


def test_exit_distance_matches_map_coordinates():
    """The ray march samples the mask as ``map_coordinates(order=1)`` of the float32 mask did."""
    from scipy import ndimage

    from pestloc.strike import _exit_distance
    rng = np.random.default_rng(5)
    mask, _ = render_tube_2d(rng, 12, 80)
    f = np.pad(mask, 3).astype(np.float32)
    ys, xs = np.nonzero(f)
    i = rng.integers(0, xs.size, 200)
    origins = np.column_stack([xs[i], ys[i]]) + rng.uniform(-0.7, 0.7, (200, 2))
    ang = rng.uniform(0, 2 * np.pi, 200)
    dirs = np.column_stack([np.cos(ang), np.sin(ang)])
    step, max_t = 0.1, 30.0
    t = np.arange(0.0, max_t + step, step)
    pts = origins[:, None, :] + t[None, :, None] * dirs[:, None, :]
    v = ndimage.map_coordinates(f, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1,
                                mode="constant", cval=0.0).reshape(pts.shape[:-1])
    below = v < 0.5
    first = np.where(below.any(axis=1), below.argmax(axis=1), len(t) - 1)
    k = np.maximum(first, 1)
    v0, v1 = v[np.arange(len(k)), k - 1], v[np.arange(len(k)), k]
    frac = np.where(v0 - v1 > 1e-9, (v0 - 0.5) / np.maximum(v0 - v1, 1e-9), 0.0)
    ref = np.where(first == 0, 0.0, t[k - 1] + np.clip(frac, 0, 1) * step)
    np.testing.assert_array_equal(_exit_distance(f, origins, dirs, max_t, step), ref)


# ----------------------------------------------------------------------------- 2D accuracy
def _accuracy(n_tubes: int, seed: int, **tube_kwargs) -> dict[str, np.ndarray]:
    """Per-tube errors / true body width, (n, 2) in (x, y), for three comparisons.

    - ``stage``: our 2D point vs what a 2D method can see, the image arc-length
      midpoint of the projected centreline;
    - ``strike``: our 2D point vs the projection of the true strike point C + r u;
    - ``lifted``: the strike point after lifting our path to 3D (depth per
      path point from the ground truth, as stereo would give it), taking the 3D
      arc-length midpoint with ``midpoint_along`` and adding r u (r from our
      width), projected, vs the projection of C + r u.
    - ``unavoidable``: the 2D-visible midpoint vs the projection of C + r u.
    """
    rng = np.random.default_rng(seed)
    k_inv = np.linalg.inv(K_LEFT)
    out: dict[str, list] = {"stage": [], "strike": [], "lifted": [], "unavoidable": []}
    for _ in range(n_tubes):
        sc = make_projected_tube(rng, **tube_kwargs)
        w = sc["body_width_px"]
        P = sc["centreline_mm"]
        pr = (K_LEFT @ P.T).T
        cl_xy = pr[:, :2] / pr[:, 2:] - sc["origin_xy"]
        mid_2d = midpoint_along(cl_xy, np.hypot(*np.diff(cl_xy, axis=0).T))
        sp = strike_point(sc["mask"])
        # Lift: depth of the nearest centreline sample for each path point.
        nearest = np.argmin(np.linalg.norm(sp.path_xy[:, None] - cl_xy[None], axis=2), axis=1)
        img_xy = sp.path_xy + sc["origin_xy"]
        X = (k_inv @ np.column_stack([img_xy, np.ones(len(img_xy))]).T).T * P[nearest, 2:3]
        seg_mm = np.linalg.norm(np.diff(X, axis=0), axis=1)
        across = sp.point_xy - midpoint_along(sp.path_xy, sp.arclength_px)  # 2D centring offset
        c_xy = midpoint_along(img_xy, seg_mm) + across
        C = k_inv @ np.array([*c_xy, 1.0])
        C *= midpoint_along(X, seg_mm)[2] / C[2]
        cum = np.concatenate([[0.0], np.cumsum(seg_mm)])
        t = _interp_path(X, cum, cum[-1] / 2 + 1.0) - _interp_path(X, cum, cum[-1] / 2 - 1.0)
        t /= np.linalg.norm(t)
        u = -C - (-C @ t) * t
        S = C + sp.body_width_px * C[2] / (2 * FX_PX) * u / np.linalg.norm(u)
        s_xy = (K_LEFT @ S)[:2] / S[2] - sc["origin_xy"]
        out["stage"].append((sp.point_xy - mid_2d) / w)
        out["strike"].append((sp.point_xy - sc["strike_xy"]) / w)
        out["lifted"].append((s_xy - sc["strike_xy"]) / w)
        out["unavoidable"].append((mid_2d - sc["strike_xy"]) / w)
    return {k: np.abs(np.array(v)) for k, v in out.items()}


def _interp_path(X: np.ndarray, cum: np.ndarray, s: float) -> np.ndarray:
    return np.array([np.interp(s, cum, X[:, k]) for k in range(X.shape[1])])


def _check_accuracy(err: dict[str, np.ndarray]) -> None:
    # The 2D stage finds the visible midpoint far inside the reference's error budget.
    assert np.all(err["stage"].mean(axis=0) <= 0.03) and np.all(err["stage"].max(axis=0) <= 0.09)
    # With depth per path point, the strike point meets the reference's numbers
    # (x / y: mean <= 0.09 / 0.07, max <= 0.23 / 0.16 body widths).
    assert err["lifted"].mean(axis=0)[0] <= 0.09 and err["lifted"].mean(axis=0)[1] <= 0.07
    assert err["lifted"].max(axis=0)[0] <= 0.23 and err["lifted"].max(axis=0)[1] <= 0.16
    # The 2D point alone is off C + r u by what no 2D method can see (the surface
    # point facing the camera lies along the body from the visible midpoint when
    # the body is seen obliquely) plus at most the stage's own small error.
    assert np.all(err["strike"] <= err["unavoidable"] + 0.09)


def test_projected_tube_generator_on_axis():
    """Fronto-parallel tubes on the optical axis: the silhouette is 2 r fx / Z wide and
    the true strike point projects onto the middle of the body."""
    rng = np.random.default_rng(5)
    for _ in range(5):
        sc = make_projected_tube(rng, max_tilt_deg=0.0, centre_xy_px=(K_LEFT[0, 2], K_LEFT[1, 2]))
        assert inside(sc["mask"], sc["strike_xy"])
        sp = strike_point(sc["mask"])
        assert sp.body_width_px == pytest.approx(sc["body_width_px"], abs=0.4)
        assert np.hypot(*(sp.point_xy - sc["strike_xy"])) < 0.06 * sc["body_width_px"]
        assert sp.body_length_px == pytest.approx(
            (sc["length_mm"] + 2 * sc["radius_mm"]) * FX_PX / sc["centreline_mm"][0, 2], rel=0.02)


def test_accuracy_projected_tubes_fast():
    _check_accuracy(_accuracy(40, seed=123))


@pytest.mark.slow
def test_accuracy_projected_tubes_300():
    err = _accuracy(300, seed=2024)
    _check_accuracy(err)


def _horizontal_body(shape_hw, x0, x1, thickness):
    """A capsule mask along the middle row from column x0 to x1 (rounded ends, as cv2.line draws)."""
    import cv2
    m = np.zeros(shape_hw, np.uint8)
    cv2.line(m, (x0, shape_hw[0] // 2), (x1, shape_hw[0] // 2), 1, thickness)
    return m.astype(bool)


def _right_left(values, path_xy):
    """Per-end values of a horizontal body, as (right end, left end) whichever end its path starts at."""
    return (values[0], values[1]) if path_xy[0, 0] > path_xy[-1, 0] else (values[1], values[0])


@pytest.mark.parametrize("thickness", [8, 14, 24])
def test_end_width_ratios_tell_a_cut_end_from_a_rounded_one(thickness):
    """A capsule's rounded ends are narrow 0.15 widths in; an end cut straight (a leaf edge over it) is not."""
    from pestloc.strike import end_width_ratios
    m = _horizontal_body((60, 200), 30, 170, thickness)
    sp = strike_point(m)
    r = end_width_ratios(m, sp.path_xy, sp.body_width_px)
    assert max(r) < 0.8, r
    m[:, 150:] = False                               # cut the right end straight
    sp = strike_point(m)
    r = end_width_ratios(m, sp.path_xy, sp.body_width_px)
    right, left = _right_left(r, sp.path_xy)
    assert right > 0.9 and left < 0.8, r


@pytest.mark.parametrize("thickness", [8, 14, 24])
@pytest.mark.parametrize("angle_deg", [0, 20, 35, 45])
def test_end_cut_spans_see_an_oblique_cut(thickness, angle_deg):
    """A straight edge closing an end across the body (a leaf edge at any angle) spans about one width;
    a rounded cap's straightest piece spans well under it. Oblique cuts escape the width test."""
    from pestloc.strike import end_cut_spans
    m = _horizontal_body((80, 240), 30, 200, thickness)
    sp = strike_point(m)
    spans = end_cut_spans(m, sp.path_xy, sp.body_width_px)
    assert max(spans) < 0.6, spans
    yy, xx = np.mgrid[:80, :240]
    m &= (xx - 160) < np.tan(np.radians(angle_deg)) * (yy - 40)   # cut the right end along a tilted line
    sp = strike_point(m)
    spans = end_cut_spans(m, sp.path_xy, sp.body_width_px)
    right, left = _right_left(spans, sp.path_xy)
    assert right > 0.75 and left < 0.6, spans


def test_end_cut_spans_degenerate_input():
    from pestloc.strike import end_cut_spans
    m = np.zeros((20, 20), bool)
    m[5:15, 5:15] = True
    assert all(np.isnan(end_cut_spans(m, np.zeros((2, 2)), 5.0)))
    assert all(np.isnan(end_cut_spans(m, np.array([[5.0, 10], [10, 10], [14, 10]]), 0.0)))
