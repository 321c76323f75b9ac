"""Tests for pestloc.skeleton.thin: templates, topology, one-pixel width, no spurs."""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from pestloc import skeleton as sk
from pestloc.skeleton import thin

_spec = importlib.util.spec_from_file_location("_tubes_for_skeleton",
                                               Path(__file__).with_name("test_strike.py"))
tubes = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(tubes)

EIGHT = np.ones((3, 3), dtype=bool)
ONLY_FIRST = np.ones(256, dtype=np.uint16)  # prefilter table: try template 0 for every code


# ----------------------------------------------------------------------------- helpers
def neighbour_count(skel: np.ndarray) -> np.ndarray:
    p = np.pad(skel, 1).astype(int)
    n = sum(np.roll(np.roll(p, dr, 0), dc, 1) for dr in (-1, 0, 1) for dc in (-1, 0, 1)) - p
    return n[1:-1, 1:-1] * skel


def blocks_2x2(skel: np.ndarray) -> np.ndarray:
    """Top-left corners (r, c) of 2x2 foreground blocks."""
    b = skel[:-1, :-1] & skel[1:, :-1] & skel[:-1, 1:] & skel[1:, 1:]
    return np.argwhere(b)


def n_holes(mask: np.ndarray) -> int:
    _, n = ndimage.label(~np.pad(mask, 1))  # 4-connected background
    return n - 1


def code_at(img: np.ndarray, r: int, c: int) -> int:
    return int(sk._code(img.astype(np.uint8), r, c))


def side_branch_lengths(skel: np.ndarray) -> list[float]:
    """Geodesic lengths of the branches that leave the longest path and end in an end point."""
    from scipy.sparse.csgraph import connected_components, dijkstra

    from pestloc.strike import _longest_path, _skeleton_graph

    rows, cols, g = _skeleton_graph(skel)
    deg = np.diff(g.indptr)
    path = _longest_path(g, np.arange(len(rows)))
    on = np.zeros(len(rows), bool)
    on[path] = True
    ids = np.flatnonzero(~on)
    if ids.size == 0:
        return []
    n, lab = connected_components(g[~on][:, ~on], directed=False)
    out = []
    for k in range(n):
        members = ids[lab == k]
        if not np.any(deg[members] == 1):
            continue
        attach = np.flatnonzero(on)[np.unique(g[members][:, on].nonzero()[1])]
        nodes = np.concatenate([attach, members])
        d = dijkstra(g[nodes][:, nodes], indices=np.arange(attach.size), min_only=True)
        out.append(float(d[np.isfinite(d)].max()))
    return out


def diagonal_line(n_pairs: int, anti: bool) -> np.ndarray:
    """A two-pixel-wide diagonal line (pairs of horizontal neighbours), "\\" or "/"."""
    m = np.zeros((n_pairs + 6, n_pairs + 7), dtype=bool)
    for k in range(n_pairs):
        c = (n_pairs - k + 2) if anti else k + 3
        m[k + 3, c] = m[k + 3, c + 1] = True
    return m


def from_template(t: np.ndarray) -> np.ndarray:
    """The template's required foreground (don't-care as background), padded by 3."""
    return np.pad(t == 1, 3)


# ----------------------------------------------------------------------------- templates
@pytest.mark.parametrize("idx", range(8), ids=list("abcdefgh"))
def test_retention_template_keeps_diagonal_line_end(idx):
    t = sk._TEMPLATES[idx]
    img = from_template(t)
    r = c = 5  # P0 at the template centre
    code = code_at(img, r, c)
    # Plain ZS would delete P0 (in at least one sub-iteration) ...
    assert sk._ZS_DELETE[:, code].any()
    # ... and this template (no other a-h one) keeps it.
    assert sk._TEMPLATE_CODES[code] >> idx & 1
    assert sk._retained(img.astype(np.uint8), r, c, code, sk._TEMPLATES[idx:idx + 1], ONLY_FIRST)
    assert sk._retained(img.astype(np.uint8), r, c, code, sk._TEMPLATES, sk._TEMPLATE_CODES)
    # A foreground pixel where the template wants background breaks the match.
    zeros = np.argwhere(t == 0)
    rr, cc = zeros[len(zeros) // 2] + 3
    spoiled = img.copy()
    spoiled[rr, cc] = True
    assert not sk._retained(spoiled.astype(np.uint8), r, c, code_at(spoiled, r, c),
                            sk._TEMPLATES[idx:idx + 1], ONLY_FIRST)


def test_docstring_diagrams_are_the_templates():
    lines = sk.__doc__.splitlines()
    grids = []
    for k, line in enumerate(lines):
        if line.strip().startswith("a (runs SW)") or line.strip().startswith("e (runs NE)"):
            rows = [lines[k + 1 + i].split() for i in range(5)]
            for t in range(4):
                grids.append(sk._parse("\n".join(" ".join(r[5 * t:5 * t + 5]) for r in rows)))
    assert len(grids) == 8
    for idx, g in enumerate(grids):
        np.testing.assert_array_equal(g, sk._TEMPLATES[idx], err_msg="abcdefgh"[idx])
    k = next(i for i, line in enumerate(lines) if line.strip().startswith("j (N-E corner)"))
    rows = [lines[k + 1 + i].split() for i in range(3)]
    for t, name in enumerate("jklm"):
        np.testing.assert_array_equal(sk._parse("\n".join(" ".join(r[3 * t:3 * t + 3]) for r in rows)),
                                      sk._DELETION_TEMPLATES[name], err_msg=name)
    k = next(i for i, line in enumerate(lines) if line.strip().startswith("i (P0 top-left"))
    np.testing.assert_array_equal(sk._parse("\n".join(lines[k + 1:k + 6])), sk._TEMPLATES[8])


@pytest.mark.parametrize("anti", [False, True], ids=["backslash", "slash"])
def test_two_pixel_diagonal_line_survives(anti):
    m = diagonal_line(12, anti)
    plain = thin(m, "zhang_suen")
    ours = thin(m)
    assert plain.sum() <= 4  # plain ZS eats the line from both ends
    assert ours.sum() >= 12  # the retention templates keep all of it ...
    rows, cols = np.nonzero(ours)
    assert np.ptp(rows) >= 10 and np.ptp(cols) >= 10
    assert len(blocks_2x2(ours)) == 0  # ... and stage 3 makes it one pixel wide
    assert ndimage.label(ours, EIGHT)[1] == 1


@pytest.mark.parametrize("placement", range(4))
def test_retention_template_i_keeps_2x2_square(placement):
    t = sk._TEMPLATES[8 + placement]
    img = from_template(t)
    code = code_at(img, 5, 5)
    assert sk._ZS_DELETE[:, code].any()
    assert sk._retained(img.astype(np.uint8), 5, 5, code, sk._TEMPLATES, sk._TEMPLATE_CODES)
    square = np.zeros((6, 7), dtype=bool)
    square[2:4, 3:5] = True
    assert thin(square, "zhang_suen").sum() == 0  # plain ZS deletes the square
    kept = thin(square)
    assert kept.sum() == 2 and ndimage.label(kept, EIGHT)[1] == 1 and len(blocks_2x2(kept)) == 0


# (name, corner pixel, first arm direction, second arm direction) as (drow, dcol).
CORNERS = [("j", (-1, 0), (0, 1)), ("k", (1, 0), (0, -1)), ("l", (-1, 0), (0, -1)), ("m", (1, 0), (0, 1))]


@pytest.mark.parametrize("name,arm1,arm2", CORNERS, ids=[c[0] for c in CORNERS])
def test_deletion_template_removes_corner(name, arm1, arm2):
    m = np.zeros((15, 15), dtype=bool)
    r0 = c0 = 7
    m[r0, c0] = True
    for k in range(1, 6):
        m[r0 + k * arm1[0], c0 + k * arm1[1]] = True
        m[r0 + k * arm2[0], c0 + k * arm2[1]] = True
    code = code_at(m, r0, c0)
    assert sk._CORNER_SCAN[code] == (1 if name in "jk" else 2)
    img = m.astype(np.uint8)
    sk._corner_scan(img, sk._CORNER_SCAN, sk._SIMPLE)
    out = img.astype(bool)
    assert not out[r0, c0]  # the corner goes ...
    assert out.sum() == m.sum() - 1 and ndimage.label(out, EIGHT)[1] == 1  # ... nothing else
    counts = neighbour_count(out)[out]
    assert sorted(counts)[:2] == [1, 1] and np.all(counts <= 2)


def test_smoothing_keeps_smooth_points():
    rect = np.zeros((16, 24), dtype=bool)
    rect[3:13, 3:21] = True
    img_s = np.pad(rect, 2).astype(np.uint8)
    img_p = img_s.copy()
    args = (sk._ZS_DELETE, sk._N_FG, sk._TEMPLATES, sk._TEMPLATE_CODES)
    sk._zhang_suen(img_s, 1, True, *args, 1)   # one smoothing iteration
    sk._zhang_suen(img_p, 0, False, *args, 1)  # one plain ZS iteration
    smooth, plain = img_s[2:-2, 2:-2].astype(bool), img_p[2:-2, 2:-2].astype(bool)
    # A point on the straight top edge has N(P0) = 5: a ZS candidate, kept when smoothing.
    code = code_at(rect, 3, 10)
    assert sk._N_FG[code] == 5 and sk._ZS_DELETE[1, code]
    assert smooth[3, 10] and not plain[3, 10]
    # The convex corner (N(P0) = 3) goes in both.
    assert not smooth[3, 3] and not plain[3, 3]
    assert smooth.sum() > plain.sum() + 20


def test_smoothing_suppresses_spurs_on_ragged_masks():
    rng = np.random.default_rng(11)
    counts = {0: 0, 2: 0}
    for _ in range(25):
        m = tubes.make_projected_tube(rng)["mask"]
        soft = ndimage.gaussian_filter(m.astype(float), 1.0)
        soft += ndimage.gaussian_filter(rng.normal(0.0, 0.6, m.shape), 1.0)
        lab, n = ndimage.label(soft > 0.5, EIGHT)
        m = lab == 1 + np.argmax(np.bincount(lab.ravel())[1:])
        width = 2 * ndimage.distance_transform_edt(m).max()
        for n_smooth in counts:
            counts[n_smooth] += sum(b < width for b in side_branch_lengths(thin(m, n_smoothing=n_smooth)))
    assert counts[2] < counts[0]


# ----------------------------------------------------------------------------- properties
@pytest.mark.parametrize("seed", range(12))
def test_tubes_one_pixel_wide_unbranched_no_spurs(seed):
    rng = np.random.default_rng(seed)
    width = float(np.linspace(6, 40, 12)[seed])
    mask, _ = tubes.render_tube_2d(rng, width, rng.uniform(4, 10) * width)
    skel = thin(mask)
    assert not np.any(skel & ~mask)
    assert len(blocks_2x2(skel)) == 0
    assert ndimage.label(skel, EIGHT)[1] == 1
    counts = neighbour_count(skel)[skel]
    assert np.sum(counts == 1) == 2  # two end points ...
    assert np.all(counts[counts != 1] == 2)  # ... and every interior pixel has two neighbours
    assert side_branch_lengths(skel) == []


def test_plain_zhang_suen_option_differs():
    mask, _ = tubes.render_tube_2d(3, 12, 80)
    plain = thin(mask, "zhang_suen")
    assert ndimage.label(plain, EIGHT)[1] == 1
    counts = neighbour_count(plain)[plain]
    assert np.any(counts >= 3)  # 4-connected staircases: plain ZS is not one pixel wide
    assert not np.any(neighbour_count(thin(mask))[thin(mask)] >= 3)


def random_blobs(seed: int, shape: tuple[int, int], sigma: float, fill: float) -> np.ndarray:
    rng = np.random.default_rng(seed)
    f = ndimage.gaussian_filter(rng.normal(size=shape), sigma)
    return f > np.quantile(f, 1 - fill)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), h=st.integers(8, 60), w=st.integers(8, 80),
       sigma=st.floats(1.0, 5.0), fill=st.floats(0.1, 0.7))
def test_random_blobs_topology(seed, h, w, sigma, fill):
    mask = random_blobs(seed, (h, w), sigma, fill)
    skel = thin(mask)
    assert not np.any(skel & ~mask)
    lab, n = ndimage.label(mask, EIGHT)
    for k in range(1, n + 1):
        comp = lab == k
        part = skel & comp
        assert part.any(), "a mask component lost its skeleton"
        assert ndimage.label(part, EIGHT)[1] == 1
        assert n_holes(part) == n_holes(comp)
    # No 2x2 block, except where every pixel of it is needed (junction of diagonal branches).
    p = np.pad(skel, 1).astype(np.uint8)
    for r, c in blocks_2x2(skel):
        for dr in (0, 1):
            for dc in (0, 1):
                assert not sk._SIMPLE[sk._code(p, r + dr + 1, c + dc + 1)]


def test_diagonal_cross_keeps_its_unremovable_block():
    x = np.zeros((12, 12), dtype=bool)
    for k in range(12):
        x[k, k] = x[k, 11 - k] = True
    x[5:7, 5:7] = True
    skel = thin(x)
    assert ndimage.label(skel, EIGHT)[1] == 1
    assert np.sum(neighbour_count(skel)[skel] == 1) == 4  # all four arms kept


# ----------------------------------------------------------------------------- API
def test_validation():
    with pytest.raises(ValueError, match="2-D"):
        thin(np.zeros((3, 4, 2), bool))
    with pytest.raises(ValueError, match="method"):
        thin(np.zeros((3, 4), bool), method="guo_hall")
    with pytest.raises(ValueError, match="n_smoothing"):
        thin(np.zeros((3, 4), bool), n_smoothing=-1)
    with pytest.raises(ValueError, match="dtype"):
        thin(np.zeros((3, 4), dtype=object))
    assert not thin(np.zeros((5, 6), bool)).any()
    one = np.zeros((5, 6), dtype=np.uint8)
    one[0, 5] = 1  # on the array border
    assert thin(one)[0, 5] and thin(one).sum() == 1


def test_speed_typical_crop():
    """Median well under 2 ms on a larva crop (bound 10 ms: shared CI cores)."""
    mask, _ = tubes.render_tube_2d(1, 24, 200, max_turn_deg=20)
    thin(mask)
    times = []
    for _ in range(15):
        t0 = time.perf_counter()
        thin(mask)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.010
