"""Two larvae that cross (an X): one mask in, one mask per body out.

Where one larva lies across another, a darkness threshold gives one
X-shaped region: the lower body is cut in two by the upper one, and neither
an opening nor a seam separates them (docs/segmentation.md). The shape
still tells the bodies apart, because a larva is a smooth tube: the
region's skeleton has four *arms* meeting in a small junction, and the
arms that continue each other straight through the junction belong to one
body.

`split_crossing`:

1. thins the mask (the improved Zhang-Suen of `pestloc.skeleton`) and
   finds its end points; arms shorter than ``min_arm_widths`` body widths
   (spurs of a rough outline) are dropped;
2. with 4 arms (two bodies) or 6 (three), the *junction* is the skeleton
   around the point where the arms' paths meet, reaching ``junction_widths``
   body widths past the farthest branch point near it (an acute crossing
   forks twice); each arm runs from its end point to the junction, and its
   direction there is the chord over its last ``tangent_widths`` widths;
3. every way of pairing the arms is scored by the largest turn it asks of
   a body: between one arm's direction into the junction, the straight
   link from its entry to the other arm's entry, and the other arm's
   direction out of the junction; the best pairing is kept when no body
   turns by more than ``max_bend_deg`` and the next best pairing asks at
   least ``min_margin_deg`` more;
4. each body's centre line (arm, a straight link through the junction,
   arm) claims the mask pixels within its own half width plus ``reach_px``;
   pixels claimed by no body go to the nearest one, and the junction, which
   both bodies cover in the image, stays in both masks.

It returns None for anything else (a single body, a T where a larva's end
touches another's side, a curl, a blob), so a caller can try it on every
candidate mask; `NirSegmenter` does, and keeps the split only when each body
passes its shape filters.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

from ..skeleton import thin


@dataclass(frozen=True)
class CrossingConfig:
    """Tunables of `split_crossing` (lengths in body widths, angles in degrees)."""

    min_arm_widths: float = 0.8      # shorter end branches are spurs, not arms
    junction_widths: float = 0.9     # skeleton this close to where the arms meet is the junction
    tangent_widths: float = 1.5      # an arm's direction: chord over this much of it next to the junction
    max_bend_deg: float = 35.0       # a body may bend this much through the crossing
    min_margin_deg: float = 10.0     # ... and the next best pairing must bend this much more
    reach_px: float = 1.5            # a body claims mask pixels within its half width plus this
    max_solidity: float = 0.6        # area / convex hull area above this: not tried (an X fills
                                     # ~0.3-0.5 of its hull, a straight body ~0.9)

    def __post_init__(self) -> None:
        for name in ("min_arm_widths", "junction_widths", "tangent_widths"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"`{name}` must be > 0, got {v}")
        if not 0 < self.max_bend_deg < 90 or not 0 <= self.min_margin_deg < 180:
            raise ValueError("need 0 < `max_bend_deg` < 90 and 0 <= `min_margin_deg` < 180")
        if not self.reach_px >= 0:
            raise ValueError(f"`reach_px` must be >= 0, got {self.reach_px}")
        if not 0 < self.max_solidity <= 1:
            raise ValueError(f"`max_solidity` must be in (0, 1], got {self.max_solidity}")


_RING = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.float32)
_ROW3 = np.ones((1, 3), np.uint8)
_N8 = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def _graph(skel: NDArray[np.bool_]):
    from scipy.sparse import coo_matrix
    rows, cols = np.nonzero(skel)
    index = -np.ones(skel.shape, np.int64)
    index[rows, cols] = np.arange(rows.size)
    H, W = skel.shape
    src, dst, wts = [], [], []
    for dr, dc in _N8:
        r2, c2 = rows + dr, cols + dc
        ok = (r2 >= 0) & (r2 < H) & (c2 >= 0) & (c2 < W)
        j = np.full(rows.size, -1)
        j[ok] = index[r2[ok], c2[ok]]
        keep = j >= 0
        src.append(np.flatnonzero(keep))
        dst.append(j[keep])
        wts.append(np.full(int(keep.sum()), np.hypot(dr, dc)))
    s, d, w = (np.concatenate(x) for x in (src, dst, wts))
    g = coo_matrix((w, (s, d)), shape=(rows.size, rows.size)).tocsr()
    return np.column_stack([cols, rows]).astype(float), g


def _path(pred: NDArray, a: int, b: int) -> list[int]:
    out = [b]
    while out[-1] != a:
        p = int(pred[out[-1]])
        if p < 0:
            return []
        out.append(p)
    return out[::-1]


def _unit(v: NDArray) -> NDArray:
    n = float(np.hypot(*v))
    return v / n if n > 0 else v


def split_crossing(mask: NDArray[np.bool_], config: CrossingConfig = CrossingConfig(), *,
                   width_px: float | None = None) -> list[NDArray[np.bool_]] | None:
    """The bodies of a mask of two (or three) crossing larvae, or None when it is not one.

    Parameters
    ----------
    mask : (H, W) bool
        One region (it may touch the array's edges).
    config : CrossingConfig
    width_px : float, optional
        Body width that sets the spur length and the search for branch
        points near the centre; by default twice the median inner distance
        along the skeleton. Each arm's own width (a thin larva may cross a
        thick one) is measured on the arm.

    Returns
    -------
    list of (H, W) bool, or None
        One mask per body, in the order of their first arm's end point
        (row-major); each holds the junction.

    Examples
    --------
    >>> m = np.zeros((80, 80), np.uint8)
    >>> _ = cv2.line(m, (8, 40), (72, 40), 1, 9); _ = cv2.line(m, (40, 8), (40, 72), 1, 9)
    >>> a, b = split_crossing(m.astype(bool))
    >>> [int(a[40, 10]), int(a[10, 40]), int(b[40, 10]), int(b[10, 40]), int(a[40, 40] and b[40, 40])]  # a: vertical
    [0, 1, 1, 0, 1]
    >>> split_crossing(m[:, :45].astype(bool)) is None   # a T: one body and an end, not a crossing
    True
    """
    mask = np.asarray(mask, bool)
    if mask.ndim != 2:
        raise ValueError(f"`mask` must be 2-D, got shape {mask.shape}")
    if not mask.any():
        return None
    cfg = config
    m8 = mask.view(np.uint8) if mask.flags.c_contiguous else mask.astype(np.uint8)
    # a pixel between two mask pixels of its row is no vertex of the hull: the hull of the others is
    # the same polygon, found from a few points per row instead of every pixel
    rim = cv2.subtract(m8, cv2.erode(m8, _ROW3, borderType=cv2.BORDER_CONSTANT, borderValue=0))
    hull = cv2.contourArea(cv2.convexHull(cv2.findNonZero(rim)))
    if hull > 0 and float(cv2.countNonZero(m8)) / hull > cfg.max_solidity:
        return None                                   # a convex-ish region: one body (cheap test first)
    skel = thin(mask)
    s8 = skel.view(np.uint8)
    n_nb = cv2.filter2D(s8, cv2.CV_8U, _RING, borderType=cv2.BORDER_CONSTANT)
    n_ends = cv2.countNonZero(((n_nb == 1) & skel).view(np.uint8))
    if n_ends < 4 or n_ends > 8:                      # cheap: most masks stop here
        return None
    if int(cv2.countNonZero(s8)) < 8:
        return None
    pad = np.pad(mask, 1).astype(np.uint8)
    dist = cv2.distanceTransform(pad, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)[1:-1, 1:-1]
    if width_px is None:
        width_px = 2.0 * float(np.median(dist[skel]))
    w = max(float(width_px), 2.0) if np.isfinite(width_px) else 2.0
    # drop spurs one at a time, shortest first: an end whose branch to the nearest branch point is
    # shorter than `min_arm_widths` widths (a bump of the outline near a tip makes a branch point
    # there, and pruning the bump first keeps the arm it sits on)
    for _ in range(8):
        pts, g = _graph(skel)
        deg = np.diff(g.indptr)
        ends = np.flatnonzero(deg == 1)
        junction = deg >= 3
        if len(ends) < 4 or not junction.any():
            return None
        dall, pred = dijkstra(g, indices=ends, return_predecessors=True)
        if not np.isfinite(dall[:, ends]).all():
            return None                               # more than one piece
        to_junction = np.where(junction[None, :], dall, np.inf)
        k = int(np.argmin(to_junction.min(axis=1)))
        if to_junction[k].min() >= cfg.min_arm_widths * w:
            break
        spur = _path(pred[k], int(ends[k]), int(np.argmin(to_junction[k])))
        xy = pts[spur[:-1]].astype(int)
        skel[xy[:, 1], xy[:, 0]] = False
        skel = thin(skel)                             # the corner left where the spur joined
    else:
        return None
    if len(ends) not in (4, 6):
        return None
    # the meeting point: the skeleton pixel whose distances to all arm ends are most balanced
    # (minimises the largest), i.e. the centre of the skeleton graph over the arms' ends
    centre = int(np.argmin(dall.max(axis=0)))
    dc = dijkstra(g, indices=centre)
    if not np.isfinite(dc).all():
        return None
    # the junction: every branch point near the centre, plus a margin (at an acute crossing the
    # skeleton forks twice, the forks a few widths apart, and bends towards them before)
    near = junction & (dc <= 3.0 * w)
    r_fork = float(dc[near].max(initial=0.0))
    skel_dist = dist[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    arms = []                                         # (end node, entry xy, direction into the junction, path)
    for k, e in enumerate(ends):
        path = _path(pred[k], int(e), centre)
        if len(path) < 3:
            return None
        path_d = dc[path]
        # the arm's own width (a thin larva may cross a thick one) sets its margin and its chord
        own = [p for p, dd in zip(path, path_d) if dd > r_fork + 2.0]
        w_arm = max(2.0 * float(np.median(skel_dist[own])), 2.0) if own else w
        r_j = r_fork + cfg.junction_widths * w_arm
        outside = [p for p, dd in zip(path, path_d) if dd > r_j]
        if len(outside) < 2:
            return None
        entry = outside[-1]
        s_entry = float(dall[k][entry])
        back = [p for p in outside if dall[k][p] >= s_entry - cfg.tangent_widths * w_arm]
        direction = _unit(pts[entry] - pts[back[0]])
        if not np.any(direction):
            return None
        arms.append((int(e), pts[entry], direction, outside))

    def angle(u, v) -> float:
        return float(np.degrees(np.arccos(np.clip(float(np.dot(_unit(u), _unit(v))), -1.0, 1.0))))

    def pair_cost(i: int, j: int) -> float:
        """The largest turn a body through arms i and j would take: arm i, the link, arm j."""
        _, pi, ui, _ = arms[i]
        _, pj, uj, _ = arms[j]
        link = pj - pi                                # from arm i's entry to arm j's, through the junction
        return max(angle(ui, -uj), angle(ui, link), angle(link, -uj))

    def pairings(items: list[int]):
        if not items:
            yield []
            return
        first = items[0]
        for other in items[1:]:
            rest = [x for x in items[1:] if x != other]
            for tail in pairings(rest):
                yield [(first, other)] + tail

    scored = []
    for pr in pairings(list(range(len(arms)))):
        costs = [pair_cost(i, j) for i, j in pr]
        scored.append((max(costs), pr))
    scored.sort(key=lambda t: t[0])
    best, pr = scored[0]
    if best > cfg.max_bend_deg:
        return None
    if len(scored) > 1 and scored[1][0] - best < cfg.min_margin_deg:
        return None
    # each body: its two arms' skeleton pixels and a straight link between their entries
    H, W = mask.shape
    bodies = []
    for i, j in pr:
        line = np.zeros((H, W), np.uint8)
        for k in (i, j):
            xy = pts[arms[k][3]].astype(np.int32)
            line[xy[:, 1], xy[:, 0]] = 1
        a, b = (tuple(int(round(v)) for v in arms[k][1]) for k in (i, j))
        cv2.line(line, a, b, 1, 1)
        half = float(np.median(dist[line.astype(bool) & mask])) if (line.astype(bool) & mask).any() else w / 2
        bodies.append((line, half))
    dists = np.stack([cv2.distanceTransform(1 - ln, cv2.DIST_L2, cv2.DIST_MASK_PRECISE) for ln, _ in bodies])
    claim = np.stack([dd <= half + cfg.reach_px for dd, (_, half) in zip(dists, bodies)]) & mask
    nearest = np.argmin(dists, axis=0)
    none = mask & ~claim.any(axis=0)
    out = []
    for k in range(len(bodies)):
        m = claim[k] | (none & (nearest == k))
        n_lab, lab = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
        if n_lab > 2:                                 # keep the piece on the body's own line
            on = np.bincount(lab[bodies[k][0].astype(bool) & m], minlength=n_lab)
            on[0] = 0
            m = lab == int(np.argmax(on))
        out.append(m)
    return out
