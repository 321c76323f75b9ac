"""The 2D strike point of a larva mask: skeleton path, arc-length midpoint, body width.

Pipeline (``rule="skeleton_midpoint"``, the default):

1. Keep the largest 8-connected component of the mask (flag ``fragmented``
   when there were more), fill holes smaller than half the body width
   (segmentation pin-holes); a hole that remains makes the larva ``curled``.
2. Thin it (:func:`pestloc.skeleton.thin`).
3. Take the longest end-to-end path through the skeleton pixels (the graph
   diameter, edge lengths 1 and sqrt(2)), ordered from one end point to the
   other: this drops any branch that the thinning left.
4. Its Freeman chain code and chain length (diagonal steps sqrt(2)) are
   reported; the arc length used for the midpoint is, by default, that of the
   path smoothed with a Gaussian (sigma 2 samples), because the chain length
   over-counts by up to 8 % depending on the direction (22.5 deg runs) and a
   larva whose two halves run in different directions would get a biased
   midpoint (``arclength="freeman"`` uses the chain length instead).
5. The skeleton stops short of the body's ends by about half a body width.
   Both ends are extended along their end direction to the mask boundary
   (where the bilinearly interpolated mask crosses 0.5). For a tube with
   round ends this adds the same length r at both ends, so the midpoint stays
   that of the centreline, and the path's length is the body length tip to
   tip.
6. The point at half the arc length, interpolated between the two path
   samples around it (:func:`midpoint_along`), is moved across the body to the
   middle of the chords through it (normals to the path; their mean length
   is the body width, measured between the 0.5-crossings of the bilinear mask,
   so a run of w pixels measures w).

Other rules: ``"min_enclosing_circle"`` (centre of ``cv2.minEnclosingCircle``
of the mask pixels, as a greenhouse spray robot paper uses) and
``"centroid"`` (mean of the mask pixels); the path, length and width are
still reported (the width at the path point nearest to the rule's point).

Flags (never silent failure):

- ``curled``: the mask has a hole (the skeleton is a loop). The body path is
  then the tail, if the skeleton has one, followed by the loop traversed once
  from where the ring closes: the tail's junction, or for a bare ring the
  notch in its outer outline where the rounded head and tail meet (the
  deepest convexity defect, if at least ``min_notch_over_width`` body
  widths deep and ``min_notch_prominence`` times as deep as the next; the
  default since session 28), else, or with ``ring_closing="narrowest"``,
  the narrowest point of the ring. The strike point
  is the arc-length midpoint of that path, on the body, never in the ring's
  hole (every ``skeleton_midpoint`` result is checked to lie on the mask,
  else the nearest skeleton pixel on the mask is used).
- ``truncated``: the mask touches an image border (see ``touches_border``).
- ``too_small``: the skeleton path is shorter than
  ``min_length_over_width`` (2) body widths: the point is the centroid.
- ``fragmented``: the mask had several components; only the largest is used.

An empty mask raises ``ValueError``; a one-pixel mask returns that pixel
with ``too_small``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numba import njit
from numpy.typing import NDArray
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from .skeleton import THIN_METHODS, _as_mask, thin

__all__ = ["RULES", "StrikeConfig", "StrikePoint2D", "body_path", "chain_length", "end_cut_spans",
           "end_width_ratios", "freeman_chain_code", "midpoint_along", "narrow_section_widths", "strike_point"]

RULES = ("skeleton_midpoint", "min_enclosing_circle", "centroid")
_ARCLENGTHS = ("smoothed", "freeman")
_RING_CLOSINGS = ("notch", "narrowest")
_SIDES = ("left", "right", "top", "bottom")
_PAD = 3
SQRT2 = math.sqrt(2.0)
# Freeman codes, image axes (x right, y down): 0 = E, 1 = NE (up-right), 2 = N, ... 7 = SE.
_FREEMAN_STEPS_XY = ((1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1))


@dataclass(frozen=True)
class StrikeConfig:
    """Options of :func:`strike_point`.

    Attributes
    ----------
    rule : {"skeleton_midpoint", "min_enclosing_circle", "centroid"}
        How the strike point is chosen (module docstring).
    thinning : {"improved", "zhang_suen"}
        Thinning method, see :func:`pestloc.skeleton.thin`.
    arclength : {"smoothed", "freeman"}
        Arc length of the path: Euclidean along the Gaussian-smoothed path
        (default) or the Freeman chain length of the pixel path.
    smoothing_sigma_px : float
        Sigma of the path smoothing, in path samples (about pixels).
    extend_ends : bool
        Extend the path at both ends to the mask boundary.
    centre_across : bool
        Move the midpoint to the middle of the chords across the body.
    min_length_over_width : float
        Below this skeleton length / body width the centroid is used (``too_small``).
    min_hole_over_width : float
        Holes whose equivalent diameter is below this fraction of the body
        width are filled before thinning (segmentation pin-holes, not a curl).
    ring_closing : {"notch", "narrowest"}
        Where a bare ring (a curled larva whose head touches its tail) is
        taken to close: the deepest notch of its outer outline (at least
        ``min_notch_over_width`` body widths deep and
        ``min_notch_prominence`` times as deep as the next, else the
        narrowest point), or the narrowest point of the ring (the rule
        before session 28; docs/strike_point.md).
    min_notch_over_width : float
        The shallowest notch, in body widths, that ``"notch"`` takes.
    min_notch_prominence : float
        ... and how many times deeper than the outline's next-deepest notch it
        must be (a mask cut flat by its box has two corners of like depth).
    """

    rule: Literal["skeleton_midpoint", "min_enclosing_circle", "centroid"] = "skeleton_midpoint"
    thinning: Literal["improved", "zhang_suen"] = "improved"
    arclength: Literal["smoothed", "freeman"] = "smoothed"
    smoothing_sigma_px: float = 2.0
    extend_ends: bool = True
    centre_across: bool = True
    min_length_over_width: float = 2.0
    min_hole_over_width: float = 0.5
    ring_closing: Literal["notch", "narrowest"] = "notch"
    min_notch_over_width: float = 0.08
    min_notch_prominence: float = 2.0

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ValueError(f"rule must be one of {sorted(RULES)}, got {self.rule!r}")
        if self.thinning not in THIN_METHODS:
            raise ValueError(f"thinning must be one of {sorted(THIN_METHODS)}, got {self.thinning!r}")
        if self.arclength not in _ARCLENGTHS:
            raise ValueError(f"arclength must be one of {sorted(_ARCLENGTHS)}, got {self.arclength!r}")
        if self.ring_closing not in _RING_CLOSINGS:
            raise ValueError(f"ring_closing must be one of {sorted(_RING_CLOSINGS)}, got {self.ring_closing!r}")
        for name in ("smoothing_sigma_px", "min_length_over_width", "min_hole_over_width", "min_notch_over_width",
                     "min_notch_prominence"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"`{name}` must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class StrikePoint2D:
    """The 2D strike point of one mask, in the crop's pixel coordinates.

    Attributes
    ----------
    point_xy : (2,) ndarray of float
        Strike point ``(x, y)``; integer values are pixel centres.
    body_width_px : float
        Body width across the path at the strike point (px).
    body_length_px : float
        Length of the (end-extended) path, tip to tip (px).
    path_xy : (N, 2) ndarray of float
        Ordered body path ``(x, y)`` (smoothed skeleton path plus the end
        extensions), the one whose arc length gives the midpoint.
    arclength_px : (N,) ndarray of float
        Cumulative arc length along ``path_xy``, from 0 to ``body_length_px``.
    flags : tuple of str
        Any of ``curled``, ``ring_guessed``, ``truncated``, ``too_small``, ``fragmented``.
    skeleton : (H, W) ndarray of bool
        The thinned mask.
    chain_code : (M,) ndarray of int8
        Freeman chain code of the skeleton pixel path (before smoothing and
        extension); 0 = +x, 2 = -y (up), 4 = -x, 6 = +y.
    skeleton_length_px : float
        Chain length of that pixel path (diagonal steps sqrt(2)).
    rule : str
        The rule that produced ``point_xy`` (``"centroid"`` when ``too_small``).
    along_sigma_px : float
        1-sigma of the point along the path from how the path was found: 0,
        except for a bare ring closed at a guess (flag ``ring_guessed``): the
        ring's radius, since the point may lie anywhere round it.
    """

    point_xy: NDArray[np.float64]
    body_width_px: float
    body_length_px: float
    path_xy: NDArray[np.float64]
    arclength_px: NDArray[np.float64]
    flags: tuple[str, ...]
    skeleton: NDArray[np.bool_]
    chain_code: NDArray[np.int8]
    skeleton_length_px: float
    rule: str
    along_sigma_px: float = 0.0


# ----------------------------------------------------------------------------- chain code
def freeman_chain_code(path_xy: NDArray[np.float64]) -> NDArray[np.int8]:
    """8-direction Freeman chain code of a pixel path.

    Parameters
    ----------
    path_xy : (N, 2) array_like of int or float
        Consecutive 8-neighbour pixel centres ``(x, y)``.

    Returns
    -------
    codes : (N - 1,) ndarray of int8
        0 = +x (east), 1 = +x-y (north-east, y points down), 2 = -y, ... 7 = +x+y.

    Examples
    --------
    >>> freeman_chain_code([[0, 0], [1, 0], [2, -1], [2, 0]])
    array([0, 1, 6], dtype=int8)
    """
    p = np.asarray(path_xy, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"`path_xy` must have shape (N, 2), got {p.shape}")
    steps = np.diff(p, axis=0)
    if steps.size and not (np.all(np.isin(steps, (-1.0, 0.0, 1.0))) and np.all(np.abs(steps).sum(1) > 0)):
        raise ValueError("`path_xy` must step between 8-neighbour pixels")
    return _chain_code(steps)


def _freeman_lut() -> NDArray[np.int8]:
    lut = np.full((3, 3), -1, dtype=np.int8)
    for code, (dx, dy) in enumerate(_FREEMAN_STEPS_XY):
        lut[dx + 1, dy + 1] = code
    return lut


_FREEMAN_LUT = _freeman_lut()


def _chain_code(steps: NDArray[np.float64]) -> NDArray[np.int8]:
    """Codes of (N, 2) 8-neighbour steps ``(dx, dy)``, unchecked (a skeleton path's own steps)."""
    return _FREEMAN_LUT[steps[:, 0].astype(int) + 1, steps[:, 1].astype(int) + 1]


def chain_length(codes: NDArray[np.int8]) -> float:
    """Length of a Freeman chain: even codes count 1, odd (diagonal) codes sqrt(2).

    >>> round(chain_length([0, 1, 6]), 4)
    3.4142
    """
    c = np.asarray(codes, dtype=int)
    n_odd = int(np.count_nonzero(c % 2))
    return float(c.size - n_odd + SQRT2 * n_odd)


# ----------------------------------------------------------------------------- midpoint
def midpoint_along(path_xy: NDArray[np.float64],
                   weights_or_arclength: NDArray[np.float64]) -> NDArray[np.float64]:
    """The point at half the total length of a path, interpolated between its samples.

    Parameters
    ----------
    path_xy : (N, D) array_like of float
        Ordered path samples, e.g. ``(x, y)`` pixels or 3D points; N >= 1.
    weights_or_arclength : (N - 1,) or (N,) array_like of float
        Either per-segment lengths (``N - 1`` values >= 0, in any unit, e.g.
        the 3D lengths of the segments of a pixel path) or the cumulative arc
        length at each sample (``N`` non-decreasing values).

    Returns
    -------
    point : (D,) ndarray of float
        The path point where the cumulative length reaches half the total,
        linearly interpolated inside its segment (``path_xy[0]`` for a path
        of zero length).

    Examples
    --------
    >>> path = np.array([[0., 0.], [1., 0.], [2., 0.], [2., 5.]])
    >>> midpoint_along(path, [1., 1., 5.])
    array([2. , 1.5])
    >>> midpoint_along(path, [0., 1., 2., 7.])
    array([2. , 1.5])
    """
    p = np.asarray(path_xy, dtype=float)
    if p.ndim != 2 or p.shape[0] < 1:
        raise ValueError(f"`path_xy` must have shape (N, D) with N >= 1, got {p.shape}")
    w = np.asarray(weights_or_arclength, dtype=float).ravel()
    n = p.shape[0]
    if w.size == n - 1:
        seg = w
    elif w.size == n:
        seg = np.diff(w)
    else:
        raise ValueError(f"`weights_or_arclength` must have N-1={n - 1} segment lengths or N={n} "
                         f"cumulative lengths, got {w.size}")
    if not np.all(np.isfinite(seg)) or np.any(seg < 0):
        raise ValueError("`weights_or_arclength` must be finite segment lengths >= 0 "
                         "(or a non-decreasing cumulative arc length)")
    if n == 1 or seg.sum() <= 0:
        return p[0].copy()
    return _interp_at(p, np.concatenate([[0.0], np.cumsum(seg)]), float(seg.sum()) / 2)


def _interp_at(p: NDArray[np.float64], cum: NDArray[np.float64], s: float) -> NDArray[np.float64]:
    s = min(max(s, cum[0]), cum[-1])
    i = min(max(int(np.searchsorted(cum, s, side="right")) - 1, 0), len(cum) - 2)
    seg = cum[i + 1] - cum[i]
    f = (s - cum[i]) / seg if seg > 0 else 0.0
    return p[i] + f * (p[i + 1] - p[i])


# ----------------------------------------------------------------------------- graph
def _skeleton_graph(skel: NDArray[np.bool_]):
    rows, cols = np.nonzero(skel)
    n = rows.size
    index = -np.ones(skel.shape, dtype=np.int64)
    index[rows, cols] = np.arange(n)
    src, dst, wts = [], [], []
    for dr, dc, wt in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, SQRT2), (1, -1, SQRT2)):
        r2, c2 = rows + dr, cols + dc
        ok = (r2 < skel.shape[0]) & (c2 >= 0) & (c2 < skel.shape[1])
        j = np.full(n, -1)
        j[ok] = index[r2[ok], c2[ok]]
        keep = j >= 0
        src.append(np.arange(n)[keep])
        dst.append(j[keep])
        wts.append(np.full(int(keep.sum()), wt))
    s, d, w = (np.concatenate(x) for x in (src, dst, wts))
    g = coo_matrix((np.concatenate([w, w]), (np.concatenate([s, d]), np.concatenate([d, s]))),
                   shape=(n, n)).tocsr()
    return rows, cols, g


def _backtrack(pred: NDArray[np.int32], a: int, b: int) -> list[int]:
    out = [b]
    while out[-1] != a:
        out.append(int(pred[out[-1]]))
    return out[::-1]


def _longest_path(g, nodes: NDArray[np.int64]) -> list[int]:
    """Graph diameter path (double sweep, exact on trees) among ``nodes``."""
    if nodes.size == 1:
        return [int(nodes[0])]
    d0 = dijkstra(g, indices=int(nodes[0]))
    a = int(nodes[np.argmax(np.where(np.isfinite(d0[nodes]), d0[nodes], -1))])
    da, pred = dijkstra(g, indices=a, return_predecessors=True)
    b = int(nodes[np.argmax(np.where(np.isfinite(da[nodes]), da[nodes], -1))])
    return _backtrack(pred, a, b)


def _curled_path(g, edt_at: NDArray[np.float64], notch_d: NDArray[np.float64] | None = None) -> list[int]:
    """Tail (if any) + loop once from where the ring closes; node ids.

    A bare ring closes at the node nearest to its outline's notch (``notch_d``: each node's distance to
    it), or without one at its narrowest node (least ``edt_at``)."""
    n = g.shape[0]
    deg = np.diff(g.indptr)
    alive = np.ones(n, dtype=bool)
    adj = [g.indices[g.indptr[i]:g.indptr[i + 1]] for i in range(n)]
    stack = [i for i in range(n) if deg[i] <= 1]
    deg = deg.copy()
    while stack:
        i = stack.pop()
        if not alive[i]:
            continue
        alive[i] = False
        for j in adj[i]:
            if alive[j]:
                deg[j] -= 1
                if deg[j] <= 1:
                    stack.append(j)
    core = np.flatnonzero(alive)
    if core.size < 3:
        return _longest_path(g, np.arange(n))
    tail: list[int] = []
    # core nodes with a pruned neighbour, in node order
    dead_nb = np.bincount(np.repeat(np.arange(n), np.diff(g.indptr)), weights=~alive[g.indices], minlength=n)
    attach = [int(i) for i in core if dead_nb[i] > 0]
    if attach:
        # The longest tree hanging off the core: its root is where the ring closes.
        tree = ~alive
        best = (-1.0, None, None)
        for root in attach:
            keep = tree.copy()
            keep[root] = True
            sub = g[keep][:, keep]
            ids = np.flatnonzero(keep)
            r = int(np.searchsorted(ids, root))
            d, pred = dijkstra(sub, indices=r, return_predecessors=True)
            d[~np.isfinite(d)] = -1
            far = int(np.argmax(d))
            if d[far] > best[0]:
                best = (d[far], root, [int(ids[k]) for k in _backtrack(pred, r, far)][::-1])
        closing = int(best[1])
        tail = best[2][:-1]
    elif notch_d is not None:
        closing = int(core[np.argmin(notch_d[core])])
    else:
        closing = int(core[np.argmin(edt_at[core])])
    sub = g[alive][:, alive]
    ids = core
    c = int(np.searchsorted(ids, closing))
    d, pred = dijkstra(sub, indices=c, return_predecessors=True)
    d[~np.isfinite(d)] = -1
    far = int(np.argmax(d))
    first = _backtrack(pred, c, far)
    blocked = np.zeros(ids.size, dtype=bool)
    blocked[first[1:-1]] = True
    keep = ~blocked
    sub2 = sub[keep][:, keep]
    ids2 = np.flatnonzero(keep)
    d2, pred2 = dijkstra(sub2, indices=int(np.searchsorted(ids2, far)), return_predecessors=True)
    c2 = int(np.searchsorted(ids2, c))
    loop = [int(ids[k]) for k in first]
    if np.isfinite(d2[c2]) and len(first) > 2:
        back = _backtrack(pred2, int(np.searchsorted(ids2, far)), c2)
        loop += [int(ids[ids2[k]]) for k in back[1:]]
    return tail + loop


@njit(cache=True)
def _simple_path(skel):
    """(row, col) pixels of a skeleton that is one simple path (no branch, loop or second
    component), ordered as the double sweep of :func:`_longest_path` orders them; (0, 2) if it
    is not one. A larva's skeleton mostly is: walking it skips the sparse graph and Dijkstra."""
    H, W = skel.shape
    none = np.zeros((0, 2), np.int64)
    n = 0
    n_end = 0
    r0 = c0 = rf = cf = -1
    for r in range(H):
        for c in range(W):
            if not skel[r, c]:
                continue
            if n == 0:
                rf, cf = r, c  # raster-first pixel: node 0 of the graph, the first sweep's source
            n += 1
            deg = 0
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    rr, cc = r + dr, c + dc
                    if (dr or dc) and 0 <= rr < H and 0 <= cc < W and skel[rr, cc]:
                        deg += 1
            if deg == 0 or deg > 2:
                return none
            if deg == 1:
                n_end += 1
                if n_end == 1:
                    r0, c0 = r, c  # the end point first in raster order (lower node id)
    if n_end != 2:
        return none
    out = np.empty((n, 2), np.int64)
    pr, pc, r, c = -1, -1, r0, c0
    for i in range(n):
        out[i, 0], out[i, 1] = r, c
        if i == n - 1:
            break
        found = False
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                rr, cc = r + dr, c + dc
                if ((dr or dc) and 0 <= rr < H and 0 <= cc < W and skel[rr, cc]
                        and not (rr == pr and cc == pc)):
                    nr, nc = rr, cc
                    found = True
        if not found:
            return none  # reached the other end early: a second component
        pr, pc, r, c = r, c, nr, nc
    # Double sweep: from the raster-first pixel the farther end (the lower node id on a tie,
    # distances summed outward as Dijkstra sums them) is where the path starts.
    k = 0
    while out[k, 0] != rf or out[k, 1] != cf:
        k += 1
    d_lo = 0.0
    for i in range(k, 0, -1):
        d_lo += 1.0 if out[i, 0] == out[i - 1, 0] or out[i, 1] == out[i - 1, 1] else SQRT2
    d_hi = 0.0
    for i in range(k, n - 1):
        d_hi += 1.0 if out[i, 0] == out[i + 1, 0] or out[i, 1] == out[i + 1, 1] else SQRT2
    return out[::-1].copy() if d_hi > d_lo else out


def _body_path(skel: NDArray[np.bool_], edt: NDArray[np.float32],
               curled: bool, notch_xy: NDArray[np.float64] | None = None) -> tuple[NDArray[np.float64], bool]:
    """Ordered ``(x, y)`` pixels of the body path through ``skel`` and whether it is a bare
    ring (curled, no tail; it closes nearest to `notch_xy` if given). A simple path is walked;
    anything else goes through the graph."""
    if not curled:
        rc = _simple_path(skel)
        if rc.shape[0]:
            return rc[:, ::-1].astype(float), False
    rows, cols, g = _skeleton_graph(skel)
    _, comp = connected_components(g, directed=False)
    biggest = np.flatnonzero(comp == np.argmax(np.bincount(comp)))
    if curled:
        sub = g[biggest][:, biggest]
        notch_d = (None if notch_xy is None
                   else np.hypot(cols[biggest] - notch_xy[0], rows[biggest] - notch_xy[1]))
        order = [int(biggest[k]) for k in _curled_path(sub, edt[rows, cols].astype(float)[biggest], notch_d)]
    else:
        order = _longest_path(g, biggest)
    pix = np.column_stack([cols[order], rows[order]]).astype(float)
    closed = curled and len(order) > 2 and abs(pix[0] - pix[-1]).max() <= 1 and not _has_tail(order, g)
    return pix, bool(closed)


# ----------------------------------------------------------------------------- geometry
@njit(cache=True)
def _bilinear(f, x: float, y: float) -> float:
    """``map_coordinates(f, [[y], [x]], order=1, mode="constant")`` of a float32 image."""
    H, W = f.shape
    if not (0.0 <= y <= H - 1 and 0.0 <= x <= W - 1):
        return 0.0
    r, c = int(math.floor(y)), int(math.floor(x))
    fy, fx = y - r, x - c
    v = f[r, c] * (1.0 - fy) * (1.0 - fx)
    if c + 1 < W:
        v += f[r, c + 1] * (1.0 - fy) * fx
    if r + 1 < H:
        v += f[r + 1, c] * fy * (1.0 - fx)
        if c + 1 < W:
            v += f[r + 1, c + 1] * fy * fx
    return v


@njit(cache=True)
def _march(f, origins, dirs, t, step):
    """Ray march of :func:`_exit_distance`, stopping at the first sample below 0.5 (the
    samples are float32, as map_coordinates returns them for a float32 image)."""
    out = np.zeros(origins.shape[0])
    half, eps, step32 = np.float32(0.5), np.float32(1e-9), np.float32(step)
    for i in range(origins.shape[0]):
        ox, oy, dx, dy = origins[i, 0], origins[i, 1], dirs[i, 0], dirs[i, 1]
        v0 = np.float32(_bilinear(f, ox + t[0] * dx, oy + t[0] * dy))
        if v0 < half:
            continue  # starts off the mask: 0
        for k in range(1, t.shape[0]):
            v1 = np.float32(_bilinear(f, ox + t[k] * dx, oy + t[k] * dy))
            if v1 < half or k == t.shape[0] - 1:
                break
            v0 = v1
        frac = (v0 - half) / max(v0 - v1, eps) if v0 - v1 > eps else np.float32(0.0)
        frac = min(max(frac, np.float32(0.0)), np.float32(1.0))
        out[i] = t[k - 1] + frac * step32
    return out


def _exit_distance(f: NDArray[np.float32], origins: NDArray[np.float64], dirs: NDArray[np.float64],
                   max_t: float, step: float = 0.1) -> NDArray[np.float64]:
    """Distance along each ray (in ``step`` samples of the bilinear float32 mask ``f``) to where
    it first drops below 0.5, interpolated between the samples around the crossing."""
    t = np.arange(0.0, max_t + step, step)
    return _march(f, np.ascontiguousarray(origins, dtype=float), np.ascontiguousarray(dirs, dtype=float),
                  t, step)


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = float(np.hypot(v[0], v[1]))
    return v / n if n > 0 else np.array([1.0, 0.0])


def _interp_many(path: NDArray[np.float64], cum: NDArray[np.float64],
                 s: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.column_stack([np.interp(s, cum, path[:, k]) for k in range(path.shape[1])])


def _cross_chords(sample: NDArray[np.float32], path, cum, s_mid: float, width0: float):
    """Mean lateral offset (along the normal at s_mid), mean width of 9 chords over +-w/2,
    and that normal. The chords are normal to the path (tangent over +-w/2)."""
    h = max(1.0, width0 / 2)
    s = s_mid + np.linspace(-h, h, 9)
    s = s[(s >= cum[0]) & (s <= cum[-1]) | (s == s_mid)]
    m = len(s)
    q = _interp_many(path, cum, np.concatenate([s, s + h, s - h]))  # one np.interp per axis
    p, t = q[:m], q[m:2 * m] - q[2 * m:]
    norm = np.hypot(t[:, 0], t[:, 1])
    t = np.where(norm[:, None] > 0, t / np.maximum(norm, 1e-12)[:, None], [1.0, 0.0])
    nrm = np.column_stack([-t[:, 1], t[:, 0]])
    dist = _exit_distance(sample, np.concatenate([p, p]), np.concatenate([nrm, -nrm]), 2 * width0 + 6)
    d_pos, d_neg = dist[:len(s)], dist[len(s):]
    n_mid = nrm[int(np.argmin(np.abs(s - s_mid)))]
    return float(np.mean((d_pos - d_neg) / 2)), float(np.mean(d_pos + d_neg)), n_mid


def _border_touch(mask: NDArray[np.bool_], touches_border) -> bool:
    if isinstance(touches_border, (bool, np.bool_)):
        sides = _SIDES if touches_border else ()
    else:
        sides = tuple(touches_border)
        bad = [s for s in sides if s not in _SIDES]
        if bad:
            raise ValueError(f"`touches_border` sides must be among {list(_SIDES)}, got {bad}")
    edge = {"left": mask[:, 0], "right": mask[:, -1], "top": mask[0, :], "bottom": mask[-1, :]}
    return any(edge[s].any() for s in sides)


# ----------------------------------------------------------------------------- main
def strike_point(mask_crop: NDArray[np.bool_], config: StrikeConfig = StrikeConfig(), *,
                 touches_border: bool | Iterable[str] = False) -> StrikePoint2D:
    """Strike point, body path, width and length of one larva mask.

    Parameters
    ----------
    mask_crop : (H, W) ndarray of bool
        The larva's mask, a (tight or padded) crop; nonzero = larva.
    config : StrikeConfig
        Rule, thinning method and options.
    touches_border : bool or iterable of {"left", "right", "top", "bottom"}
        Which sides of the crop lie on the image border (``True``: all four).
        A mask with pixels on such a side is cut by the image: ``truncated``.

    Returns
    -------
    StrikePoint2D
        In the crop's pixel coordinates (pixel centres are integers).

    Raises
    ------
    ValueError
        If ``mask_crop`` is not 2-D or has no foreground pixel.

    Examples
    --------
    >>> mask = np.zeros((12, 40), dtype=bool); mask[3:9, 4:34] = True   # 6 x 30 px bar
    >>> sp = strike_point(mask)
    >>> sp.point_xy.round(2), round(sp.body_width_px, 2), round(sp.body_length_px, 1), sp.flags
    (array([18.5,  5.5]), 6.0, 30.0, ())
    """
    mask = _as_mask(mask_crop, "mask_crop")
    if not isinstance(config, StrikeConfig):
        raise TypeError(f"`config` must be a StrikeConfig, got {type(config).__name__}")
    if not mask.any():
        raise ValueError("`mask_crop` is empty: no foreground pixel")
    flags: list[str] = []
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n_lab > 2:
        flags.append("fragmented")
        mask = labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    if _border_touch(mask, touches_border):
        flags.append("truncated")

    pm = np.zeros((mask.shape[0] + 2 * _PAD, mask.shape[1] + 2 * _PAD), dtype=bool)
    pm[_PAD:-_PAD, _PAD:-_PAD] = mask  # np.pad costs more than the rest of this block
    pm_in = pm
    edt = cv2.distanceTransform(pm.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    width0 = max(2.0 * float(edt.max()) - 1.0, 1.0)
    # Holes: fill pin-holes, keep real ones (curled larva).
    n_bg, bg_lab, bg_stats, _ = cv2.connectedComponentsWithStats((~pm).astype(np.uint8), connectivity=4)
    curled = False
    min_hole_area = math.pi / 4 * (config.min_hole_over_width * width0) ** 2
    for k in range(1, n_bg):
        if bg_lab[0, 0] == k:
            continue
        if bg_stats[k, cv2.CC_STAT_AREA] < min_hole_area:
            pm = pm | (bg_lab == k)
        else:
            curled = True
    if curled:
        flags.append("curled")

    skel_p = thin(pm, config.thinning)
    notch = (_outline_notch(pm, config.min_notch_over_width * width0, config.min_notch_prominence)
             if curled and config.ring_closing == "notch" else None)
    pix, closed = _body_path(skel_p, edt, curled, notch)  # padded frame
    codes = _chain_code(np.diff(pix, axis=0))
    skel_len = chain_length(codes)

    # Arc length: smoothed path (default) or Freeman chain.
    if config.arclength == "smoothed" and len(pix) >= 3 and config.smoothing_sigma_px > 0:
        sigma = min(config.smoothing_sigma_px, max(0.5, width0 / 2))  # thin bodies: less
        path = ndimage.gaussian_filter1d(pix, sigma, axis=0, mode="wrap" if closed else "nearest")
    else:
        path = pix.copy()
    sample = pm.astype(np.float32)  # the bilinear mask whose 0.5-crossings are the body's outline
    if config.extend_ends and len(path) >= 2:
        path = _extend_ends(path, sample, width0, extend_start=not curled or not closed,
                            extend_end=not curled)
    seg = np.hypot(*np.diff(path, axis=0).T) if len(path) > 1 else np.zeros(0)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])

    rule = config.rule
    if skel_len < config.min_length_over_width * width0 and not curled:
        flags.append("too_small")
        rule = "centroid"
    if rule == "skeleton_midpoint":
        s_mid = total / 2
        point = _interp_at(path, cum, s_mid) if len(path) >= 2 else path[0].copy()
    else:
        mask_pts = np.column_stack(np.nonzero(pm)[::-1]).astype(float)
        if rule == "centroid":
            point = mask_pts.mean(axis=0)
        else:
            (cx, cy), _ = cv2.minEnclosingCircle(mask_pts.astype(np.float32))
            point = np.array([cx, cy], dtype=float)
        s_mid = float(cum[np.argmin(np.hypot(*(path - point).T))]) if len(path) >= 2 else 0.0
    if len(path) >= 2:
        offset, width, n_mid = _cross_chords(sample, path, cum, s_mid, width0)
        if rule == "skeleton_midpoint" and config.centre_across and n_mid is not None:
            point = point + offset * n_mid
    else:
        width = _small_width(sample, pm, point, width0)
    if not (np.isfinite(width) and width > 0):
        width = width0                  # every chord missed the mask (a ragged ring): the inscribed width
    if rule == "skeleton_midpoint" and not _on_mask(pm_in, point):
        # Only on ragged bodies about a pixel wide (smoothing) or at a filled pin-hole can
        # the point miss the mask: take the nearest skeleton pixel on the mask as given.
        on = pm_in[pix[:, 1].astype(int), pix[:, 0].astype(int)]
        cand = pix[on] if on.any() else pix
        point = cand[int(np.argmin(np.hypot(*(cand - point).T)))].copy()
    skel = skel_p[_PAD:-_PAD, _PAD:-_PAD]
    along = 0.0
    if closed and notch is None:            # a bare ring closed at its narrowest place: a guess
        flags.append("ring_guessed")
        if rule == "skeleton_midpoint":
            along = total / (2 * math.pi)   # the point may lie anywhere round the ring
    return StrikePoint2D(point_xy=np.asarray(point, float) - _PAD, body_width_px=float(width),
                         body_length_px=total, path_xy=path - _PAD, arclength_px=cum,
                         flags=tuple(flags), skeleton=skel, chain_code=codes,
                         skeleton_length_px=skel_len, rule=rule, along_sigma_px=float(along))


def body_path(mask_crop: NDArray[np.bool_], *, smoothing_sigma_px: float = 2.0,
              thinning: str = "improved") -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The ordered centre line of a body mask, without the rest of `strike_point`.

    The mask is thinned (:func:`pestloc.skeleton.thin`) and its longest
    end-to-end skeleton path is taken, as `strike_point` takes it for an
    uncurled body (no hole filling, no end extension), then smoothed with
    a Gaussian of `smoothing_sigma_px` samples (at most half the body width).
    A ring (a curled body) is not walked round: the path is the skeleton's
    longest end-to-end path, part of the ring.

    Parameters
    ----------
    mask_crop : (H, W) ndarray of bool
        The body's mask; it may touch the crop's edges.

    Returns
    -------
    path_xy : (N, 2) ndarray of float
        ``(x, y)`` in the crop's pixel coordinates, from one end to the other;
        ``(0, 2)`` when the mask is empty.
    arclength_px : (N,) ndarray of float
        Cumulative arc length along ``path_xy``.

    Examples
    --------
    >>> mask = np.zeros((12, 40), dtype=bool); mask[3:9, 4:34] = True
    >>> path, cum = body_path(mask)
    >>> bool(np.all(abs(path[:, 1] - 5.5) <= 0.5)), bool(12 < cum[-1] < 30)    # along the bar, short of its ends
    (True, True)
    """
    mask = _as_mask(mask_crop, "mask_crop")
    if not mask.any():
        return np.zeros((0, 2)), np.zeros(0)
    pm = np.zeros((mask.shape[0] + 2 * _PAD, mask.shape[1] + 2 * _PAD), dtype=bool)
    pm[_PAD:-_PAD, _PAD:-_PAD] = mask
    edt = cv2.distanceTransform(pm.view(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    skel = thin(pm, thinning)
    if not skel.any():
        return np.zeros((0, 2)), np.zeros(0)
    pix, _ = _body_path(skel, edt, False)
    sigma = min(smoothing_sigma_px, max(0.5, float(edt.max()) - 0.5))
    path = ndimage.gaussian_filter1d(pix, sigma, axis=0, mode="nearest") if len(pix) >= 3 and sigma > 0 else pix
    seg = np.hypot(*np.diff(path, axis=0).T) if len(path) > 1 else np.zeros(0)
    return path - _PAD, np.concatenate([[0.0], np.cumsum(seg)])


def end_width_ratios(mask_crop: NDArray[np.bool_], path_xy: NDArray[np.float64], width_px: float, *,
                     depth: float = 0.15) -> tuple[float, float]:
    """Width across the body ``depth`` body widths inside each end of the path, over the body width.

    A larva's ends are rounded: ``depth`` = 0.15 widths inside the tip, a
    hemispherical cap is ``2 sqrt(0.3 - 0.09)`` = 0.71 widths wide. An end
    cut straight by something lying over it (a leaf edge) is still about
    one width wide there. ``path_xy`` is the (end-extended) path of
    :func:`strike_point`, in the crop's coordinates.

    Examples
    --------
    >>> import cv2
    >>> capsule = np.zeros((30, 90), np.uint8); _ = cv2.line(capsule, (15, 15), (75, 15), 1, 12)
    >>> sp = strike_point(capsule.astype(bool))
    >>> [round(r, 1) for r in end_width_ratios(capsule.astype(bool), sp.path_xy, sp.body_width_px)]
    [0.6, 0.6]
    >>> bar = np.zeros((30, 90), bool); bar[9:21, 10:80] = True             # flat ends
    >>> sp = strike_point(bar)
    >>> [round(r, 1) for r in end_width_ratios(bar, sp.path_xy, sp.body_width_px)]
    [1.0, 1.0]
    """
    path = np.asarray(path_xy, float) + _PAD
    if len(path) < 3 or not width_px > 0:
        return (float("nan"), float("nan"))
    f = np.zeros((mask_crop.shape[0] + 2 * _PAD, mask_crop.shape[1] + 2 * _PAD), np.float32)
    f[_PAD:-_PAD, _PAD:-_PAD] = mask_crop
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    a = min(depth * width_px, 0.25 * cum[-1])
    out = []
    for s_in, step in ((a, 1.0), (cum[-1] - a, -1.0)):
        q = _interp_at(path, cum, s_in)
        t = _unit(_interp_at(path, cum, s_in + step) - q)
        n = np.array([-t[1], t[0]])
        d = _exit_distance(f, np.array([q, q]), np.array([n, -n]), 2 * width_px + 6)
        out.append(float(d.sum()) / width_px)
    return (out[0], out[1])


def narrow_section_widths(mask_crop: NDArray[np.bool_], path_xy: NDArray[np.float64], *,
                          fraction: float = 0.75, cap: float = 0.75) -> float:
    """Longest stretch of the body path along which the mask is narrow, in body widths.

    The mask's width along the path is twice its distance transform at
    each 1 px sample; the body's width is the 80th percentile of that
    profile. A larva is about equally wide from one end to the other but
    for its rounded caps, so samples within ``cap`` body widths of either
    tip are left out; the longest run of the others narrower than
    ``fraction`` of the body's width is returned over that width. A mask
    that runs on along a thinner band touching the body (a shadow line, a
    vein, a leaf edge's shadow) has a long narrow stretch, and the midpoint
    of its path is not the larva's (docs/pipeline.md, "Flags from each
    target's own evidence").
    ``path_xy`` is the mask's body path (`strike_point` or `body_path`), in
    the crop's coordinates; 0.0 for a path too short to say.

    Examples
    --------
    >>> import cv2
    >>> capsule = np.zeros((40, 150), np.uint8); _ = cv2.line(capsule, (15, 20), (95, 20), 1, 16)
    >>> round(narrow_section_widths(capsule.astype(bool), strike_point(capsule.astype(bool)).path_xy), 1)
    0.0
    >>> _ = cv2.line(capsule, (95, 20), (140, 20), 1, 8)                # a band half as wide runs on
    >>> round(narrow_section_widths(capsule.astype(bool), strike_point(capsule.astype(bool)).path_xy), 1)
    1.9
    """
    path = np.asarray(path_xy, float)
    mask = _as_mask(mask_crop, "mask_crop")
    if len(path) < 3 or not mask.any():
        return 0.0
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    ss = np.arange(0.0, cum[-1], 1.0)
    pts = np.rint(_interp_many(path, cum, ss)).astype(int)
    xs, ys = np.clip(pts[:, 0], 0, mask.shape[1] - 1), np.clip(pts[:, 1], 0, mask.shape[0] - 1)
    edt = cv2.distanceTransform(np.pad(mask.view(np.uint8), 1), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    width = 2.0 * edt[ys, xs]
    ref = float(np.percentile(width, 80)) if len(width) else 0.0
    if not ref > 0:
        return 0.0
    narrow = (width < fraction * ref) & (ss >= cap * ref) & (ss <= cum[-1] - cap * ref)
    if not narrow.any():
        return 0.0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], narrow.view(np.int8), [0]])))
    return float(np.max(edges[1::2] - edges[::2])) / ref


def end_cut_spans(mask_crop: NDArray[np.bool_], path_xy: NDArray[np.float64], width_px: float, *,
                  tolerance_px: float = 0.6, min_angle_deg: float = 30.0, max_turn_deg: float = 20.0,
                  reach: float = 1.5) -> tuple[float, float]:
    """Span across the body of the longest straight edge that closes each end of the mask, in body widths.

    A larva's end is a rounded cap: a straight piece of its outline (within
    ``tolerance_px``) is a chord of about ``2 sqrt(2 r tol)``, a third to a
    half of the width. An end cut by a leaf edge lying over it is closed by
    a straight line from one side of the body to the other, at any angle:
    its span across the body is about one width. The outline is simplified
    by Douglas-Peucker (``cv2.approxPolyDP``, ``tolerance_px``); an edge
    counts when it runs at least ``min_angle_deg`` off the body's axis (not
    a side) and lies within ``reach`` widths of the tip; consecutive such
    edges turning by less than ``max_turn_deg`` count as one (the
    simplification may split a digitised oblique line). Unlike
    :func:`end_width_ratios`, which measures the width just inside the tip,
    this sees oblique cuts, whose width there is small.

    Examples
    --------
    >>> import cv2
    >>> capsule = np.zeros((30, 90), np.uint8); _ = cv2.line(capsule, (15, 15), (75, 15), 1, 12)
    >>> sp = strike_point(capsule.astype(bool))
    >>> [round(v, 1) for v in end_cut_spans(capsule.astype(bool), sp.path_xy, sp.body_width_px)]
    [0.2, 0.2]
    >>> cut = capsule.astype(bool) & (np.arange(90)[None, :] < 60 + 0.5 * np.arange(30)[:, None])  # oblique
    >>> sp = strike_point(cut)
    >>> sorted(round(v, 1) for v in end_cut_spans(cut, sp.path_xy, sp.body_width_px))
    [0.2, 0.9]
    >>> [round(v, 1) for v in end_width_ratios(cut, sp.path_xy, sp.body_width_px)]  # not seen there
    [0.7, 0.6]
    """
    path = np.asarray(path_xy, float)
    if len(path) < 3 or not width_px > 0:
        return (float("nan"), float("nan"))
    cs, _ = cv2.findContours(np.pad(mask_crop.astype(np.uint8), 1), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return (float("nan"), float("nan"))
    outline = max(cs, key=len)[:, 0, :].astype(np.float64) - 1.0
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    # the body's axis 1-2 widths inside the tip: the skeleton's last stretch bends toward a cut's acute
    # corner; farther in, a curved body's axis no longer points at its end (an S-shaped larva's side
    # would then pass for a cut)
    near, far = min(width_px, 0.3 * cum[-1]), min(2.0 * width_px, 0.5 * cum[-1])
    cos_max = math.cos(math.radians(min_angle_deg))
    cos_half = math.cos(math.radians(0.5 * min_angle_deg))
    cos_turn = math.cos(math.radians(max_turn_deg))
    out = []
    for tip, s_near, s_far in ((path[0], near, far), (path[-1], cum[-1] - near, cum[-1] - far)):
        axis = _unit(_interp_at(path, cum, s_near) - _interp_at(path, cum, s_far))
        across = np.array([-axis[1], axis[0]])
        # start the outline at its point farthest from this tip, so that no edge of the end is split there
        k0 = int(np.argmax(np.sum((outline - tip) ** 2, axis=1)))
        poly = cv2.approxPolyDP(np.roll(outline, -k0, axis=0).astype(np.float32)[:, None, :],
                                tolerance_px, True)[:, 0, :].astype(np.float64)
        e = np.diff(poly, axis=0)               # open chain: the closing edge is far from this tip
        length = np.hypot(*e.T)
        ok = (length > 1e-9) & (np.abs(e @ axis) <= cos_half * np.maximum(length, 1e-9)) & \
            (np.minimum((poly[:-1] - tip) @ axis, (poly[1:] - tip) @ axis) >= -reach * width_px)
        # runs of edges that turn by less than max_turn_deg count as one (a digitised oblique line is a
        # staircase that Douglas-Peucker may split into pieces a few degrees apart; a cap's edges turn by
        # 45 degrees or more); a run must run min_angle_deg off the axis as a whole
        best, run = 0.0, np.zeros(2)
        for i in range(len(e)):
            if not ok[i]:
                run = np.zeros(2)
                continue
            if i > 0 and ok[i - 1] and e[i] @ e[i - 1] < cos_turn * length[i] * length[i - 1]:
                run = np.zeros(2)
            run = run + e[i]
            if abs(float(run @ axis)) <= cos_max * float(np.hypot(*run)):
                best = max(best, abs(float(run @ across)))
        out.append(best / width_px)
    return (out[0], out[1])


def _on_mask(mask: NDArray[np.bool_], point_xy) -> bool:
    """The pixel holding the point is on the mask; a point on a pixel edge needs both pixels there.

    (Rounding a tie picks either side, depending on the convention and on the
    padding offset, so a point between a body pixel and a gap is not on the body.)
    """
    xs, ys = ({math.floor(v + 0.5), math.ceil(v - 0.5)} for v in map(float, point_xy))
    H, W = mask.shape
    return all(0 <= y < H and 0 <= x < W and mask[y, x] for x in xs for y in ys)


def _outline_notch(mask: NDArray[np.bool_], min_depth_px: float,
                   min_prominence: float = 1.0) -> NDArray[np.float64] | None:
    """``(x, y)`` of the deepest notch in the outer outline of `mask` (its deepest convexity defect), or
    None if none is `min_depth_px` deep and `min_prominence` times as deep as the next one. On a ring
    whose head touches its tail, the two rounded ends leave such a notch where they meet."""
    cnts, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cnts:
        return None
    c = max(cnts, key=len)
    if len(c) < 8:
        return None
    try:
        hull = cv2.convexHull(c, returnPoints=False)
        defects = cv2.convexityDefects(c, hull)
    except cv2.error:                      # a hull that is not monotonic (a self-touching outline)
        return None
    if defects is None or not len(defects):
        return None
    defects = defects.reshape(-1, 4)       # (start, end, farthest point, depth * 256)
    depth = np.sort(defects[:, 3])[::-1] / 256.0
    if depth[0] < max(min_depth_px, 1.0) or (len(depth) > 1 and depth[0] < min_prominence * depth[1]):
        return None
    return c[defects[int(np.argmax(defects[:, 3])), 2], 0].astype(float)


def _has_tail(order: list[int], g) -> bool:
    deg = np.diff(g.indptr)
    return bool(deg[order[0]] == 1)


def _extend_ends(path, sample: NDArray[np.float32], width0: float, *, extend_start: bool, extend_end: bool):
    seg = np.hypot(*np.diff(path, axis=0).T)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    back = float(np.clip(width0 / 2, 2.0, max(total / 4, 1e-6)))
    out = [path]
    ends = []
    for at_start in (True, False):
        if not (extend_start if at_start else extend_end):
            ends.append(None)
            continue
        if total <= 0:
            ends.append(None)
            continue
        p_end = path[0] if at_start else path[-1]
        p_in = _interp_at(path, cum, back if at_start else total - back)
        d = _unit(p_end - p_in)
        t = _exit_distance(sample, p_end[None], d[None], width0 + 6)[0]
        ends.append(p_end + t * d if t > 1e-3 else None)
    if ends[0] is not None:
        out.insert(0, ends[0][None])
    if ends[1] is not None:
        out.append(ends[1][None])
    return np.concatenate(out, axis=0)


def _small_width(sample: NDArray[np.float32], pm: NDArray[np.bool_], point, width0: float) -> float:
    pts = np.column_stack(np.nonzero(pm)[::-1]).astype(float)
    if len(pts) >= 3:
        _, vec = np.linalg.eigh(np.cov(pts.T))
        nrm = vec[:, 0]  # minor axis: across the body
    else:
        nrm = np.array([0.0, 1.0])
    p = np.asarray(point, float)
    dist = _exit_distance(sample, np.array([p, p]), np.array([nrm, -nrm]), 2 * width0 + 6)
    return float(dist.sum())
