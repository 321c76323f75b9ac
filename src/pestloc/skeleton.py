"""Thinning of larva masks to one-pixel-wide skeletons.

Two methods:

- ``"improved"`` (default): the improved Zhang-Suen thinning of the reference
  paper, in three stages.

  1. *Smoothing iterations* (``n_smoothing`` full iterations): the usual
     Zhang-Suen (ZS) deletion conditions give candidate points, but *smooth*
     candidates, with 5 <= N(P0) <= 6 foreground 8-neighbours, are kept.
     Only convex corners and bumps of the outline (N(P0) <= 4) are peeled,
     which rounds the outline first and so suppresses the short branches
     that plain ZS grows at the ends of the skeleton.
  2. *Global iterations*: plain ZS deletion until nothing changes.
     In stages 1 and 2 a candidate is also kept when it matches one of the
     nine *retention templates* (a-h, i) over its 24-neighbourhood (5x5):
     plain ZS would delete it although removing it breaks the topology.
  3. *Two-stage corner scan*: the ZS result still has 4-connected
     "staircase" runs, pixels that form a 90-degree corner between two
     4-neighbours. Deletion templates j, k (first scan) and l, m (second
     scan) over the 8-neighbourhood remove them, in raster order with
     immediate update, so that the skeleton becomes exactly one pixel wide
     (8-connected). A last sweep deletes any pixel of a remaining 2x2 block
     that is a simple point (an addition to the paper's templates, which do
     not cover 2x2 blocks at junctions).

- ``"zhang_suen"``: plain Zhang-Suen (1984), for comparison.

Neighbour names follow Zhang-Suen: P2..P9 = N, NE, E, SE, S, SW, W, NW. In
the 8-bit neighbourhood code, bit k is P(k+2). All loops run in Numba over
the pixels on the current border only, so a 60x250 larva crop thins in well
under a millisecond.

The retention templates (5x5, P0 = ``P`` in the centre; ``1`` foreground,
``0`` background, ``.`` either):

Templates a-h keep the *end* of a two-pixel-wide diagonal line. Plain ZS
deletes such an end pixel (it has two neighbours and one 0-1 transition) in
every iteration, so a two-pixel-wide diagonal segment is eaten from both ends
until it vanishes. Each template lives on one 4x4 subdomain of the 5x5
neighbourhood, the one that points from P0 along the line (four directions),
in two variants per direction that are mirror images of each other about the
line's axis (a/b, c/d, e/f, g/h)::

    a (runs SW)   b (runs SW)   c (runs NW)   d (runs NW)
    0 0 0 0 .     0 0 0 0 .     1 1 0 0 0     1 0 0 0 0
    0 0 0 0 .     0 0 0 0 .     0 1 1 0 0     1 1 0 0 0
    0 1 P 0 .     0 0 P 0 .     0 0 P 0 0     0 1 P 0 0
    1 1 0 0 .     0 1 1 0 .     0 0 0 0 0     0 0 0 0 0
    1 0 0 0 .     1 1 0 0 .     . . . . .     . . . . .

    e (runs NE)   f (runs NE)   g (runs SE)   h (runs SE)
    . 0 0 0 1     . 0 0 1 1     . . . . .     . . . . .
    . 0 0 1 1     . 0 1 1 0     0 0 0 0 0     0 0 0 0 0
    . 0 P 1 0     . 0 P 0 0     0 0 P 0 0     0 0 P 1 0
    . 0 0 0 0     . 0 0 0 0     0 0 1 1 0     0 0 0 1 1
    . 0 0 0 0     . 0 0 0 0     0 0 0 1 1     0 0 0 0 1

(c, d / e, f / g, h are a, b turned by 90 degrees clockwise / 180 degrees /
90 degrees counter-clockwise; ``_TEMPLATES`` holds them in this order, and
the tests check each one.)

Template i keeps an isolated 2x2 square, which plain ZS deletes entirely;
it is checked in the four placements of the square around P0 (P0 at each
of its corners), on the 4x4 subdomain that holds the square and its ring::

    i (P0 top-left of the square; the other three are the turned copies)
    . . . . .
    . 0 0 0 0
    . 0 P 1 0
    . 0 1 1 0
    . 0 0 0 0

The deletion templates of stage 3 (3x3, P0 in the centre)::

    j (N-E corner)   k (S-W corner)   l (N-W corner)   m (S-E corner)
    . 1 .            . 0 0            . 1 .            0 0 .
    0 P 1            1 P 0            1 P 0            0 P 1
    0 0 .            . 1 .            . 0 0            . 1 .

Each removes a point whose two foreground 4-neighbours are perpendicular and
8-adjacent to each other, so the point is simple (removing it changes no
connectivity) and not an end point. j and k run in the first scan, l and m in
the second.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numba import njit
from numpy.typing import NDArray

__all__ = ["thin", "THIN_METHODS"]

THIN_METHODS = ("improved", "zhang_suen")

# (drow, dcol) of P2..P9 = N, NE, E, SE, S, SW, W, NW; bit k of the code is P(k+2).
_NBR = ((-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1))


def _bits(code: int) -> list[int]:
    return [(code >> k) & 1 for k in range(8)]


def _zs_tables() -> tuple[NDArray[np.bool_], NDArray[np.uint8], NDArray[np.bool_]]:
    """Zhang-Suen deletion table per sub-iteration, N(P0) and simple-point tables."""
    delete = np.zeros((2, 256), dtype=np.bool_)
    n_fg = np.zeros(256, dtype=np.uint8)
    simple = np.zeros(256, dtype=np.bool_)
    for code in range(256):
        p = _bits(code)  # p[0]=P2 (N) ... p[7]=P9 (NW)
        b = sum(p)
        a = sum(1 for k in range(8) if p[k] == 0 and p[(k + 1) % 8] == 1)
        n_fg[code] = b
        p2, p4, p6, p8 = p[0], p[2], p[4], p[6]
        common = 2 <= b <= 6 and a == 1
        delete[0, code] = common and p2 * p4 * p6 == 0 and p4 * p6 * p8 == 0
        delete[1, code] = common and p2 * p4 * p8 == 0 and p2 * p6 * p8 == 0
        simple[code] = _is_simple(p)
    return delete, n_fg, simple


def _is_simple(p: list[int]) -> bool:
    """8-connected foreground / 4-connected background simple-point test."""
    cells = {_NBR[k]: p[k] for k in range(8)}

    def components(value: int, conn8: bool) -> list[set]:
        todo = {c for c, v in cells.items() if v == value}
        comps = []
        while todo:
            stack = [todo.pop()]
            comp = set(stack)
            while stack:
                r, c = stack.pop()
                for q in list(todo):
                    dr, dc = abs(q[0] - r), abs(q[1] - c)
                    if (dr + dc == 1) or (conn8 and dr == 1 and dc == 1):
                        todo.discard(q)
                        comp.add(q)
                        stack.append(q)
            comps.append(comp)
        return comps

    fg = components(1, conn8=True)
    if len(fg) != 1:
        return False
    bg4 = [c for c in components(0, conn8=False) if c & {(-1, 0), (0, 1), (1, 0), (0, -1)}]
    return len(bg4) == 1


def _rot90(t: NDArray[np.int8], k: int) -> NDArray[np.int8]:
    # np.rot90 turns counter-clockwise as displayed (row 0 at the top).
    return np.ascontiguousarray(np.rot90(t, k))


def _parse(rows: str) -> NDArray[np.int8]:
    out = np.array([[{"1": 1, "P": 1, "0": 0, ".": -1}[ch] for ch in row.split()]
                    for row in rows.strip().splitlines()], dtype=np.int8)
    return out


# Template a: end of a two-pixel-wide diagonal line that runs to the SW, horizontal end pair.
_TEMPLATE_A = _parse("""
0 0 0 0 .
0 0 0 0 .
0 1 P 0 .
1 1 0 0 .
1 0 0 0 .
""")
# Template b: same line, vertical end pair (the mirror image of a about the line's axis).
_TEMPLATE_B = _parse("""
0 0 0 0 .
0 0 0 0 .
0 0 P 0 .
0 1 1 0 .
1 1 0 0 .
""")
# Template i: isolated 2x2 square with P0 at its top-left corner.
_TEMPLATE_I = _parse("""
. . . . .
. 0 0 0 0
. 0 P 1 0
. 0 1 1 0
. 0 0 0 0
""")


def _retention_templates() -> tuple[NDArray[np.int8], tuple[str, ...]]:
    """All retention templates as a (T, 5, 5) int8 stack (1, 0, -1 = don't care)."""
    stack, names = [], []
    # a, b turned by 0, 90, 180, 270 degrees (counter-clockwise) -> a..h.
    letters = iter("abcdefgh")
    for k in (0, 3, 2, 1):
        for base in (_TEMPLATE_A, _TEMPLATE_B):
            stack.append(_rot90(base, k))
            names.append(next(letters))
    for k in range(4):
        stack.append(_rot90(_TEMPLATE_I, k))
        names.append("i")
    return np.stack(stack).astype(np.int8), tuple(names)


def _template_prefilter(templates: NDArray[np.int8]) -> NDArray[np.uint16]:
    """For each 8-neighbour code, bitmask of templates whose inner 3x3 agrees with it."""
    out = np.zeros(256, dtype=np.uint16)
    for code in range(256):
        p = _bits(code)
        for t_idx, t in enumerate(templates):
            ok = all(t[2 + dr, 2 + dc] in (-1, p[k]) for k, (dr, dc) in enumerate(_NBR))
            if ok:
                out[code] |= np.uint16(1 << t_idx)
    return out


_ZS_DELETE, _N_FG, _SIMPLE = _zs_tables()
_TEMPLATES, _TEMPLATE_NAMES = _retention_templates()
_TEMPLATE_CODES = _template_prefilter(_TEMPLATES)


# Stage-3 deletion templates (3x3, P0 in the centre), as drawn in the module docstring.
_DELETION_TEMPLATES = {
    "j": _parse(". 1 .\n0 P 1\n0 0 ."),
    "k": _parse(". 0 0\n1 P 0\n. 1 ."),
    "l": _parse(". 1 .\n1 P 0\n. 0 0"),
    "m": _parse("0 0 .\n0 P 1\n. 1 ."),
}
_DELETION_SCAN = {"j": 1, "k": 1, "l": 2, "m": 2}


def _deletion_table() -> NDArray[np.uint8]:
    """Stage-3 table over 8-neighbour codes: 1 = j or k matches, 2 = l or m, 0 = none."""
    table = np.zeros(256, dtype=np.uint8)
    for code in range(256):
        p = _bits(code)
        for name, t in _DELETION_TEMPLATES.items():
            if all(t[1 + dr, 1 + dc] in (-1, p[k]) for k, (dr, dc) in enumerate(_NBR)):
                table[code] = _DELETION_SCAN[name]
    return table


_CORNER_SCAN = _deletion_table()


@njit(cache=True)
def _code(img, r, c):
    return (img[r - 1, c] | (img[r - 1, c + 1] << 1) | (img[r, c + 1] << 2)
            | (img[r + 1, c + 1] << 3) | (img[r + 1, c] << 4) | (img[r + 1, c - 1] << 5)
            | (img[r, c - 1] << 6) | (img[r - 1, c - 1] << 7))


@njit(cache=True)
def _retained(img, r, c, code, templates, template_codes):
    mask = template_codes[code]
    if mask == 0:
        return False
    for t in range(templates.shape[0]):
        if not (mask >> t) & 1:
            continue
        ok = True
        for i in range(5):
            for j in range(5):
                want = templates[t, i, j]
                if want >= 0 and img[r + i - 2, c + j - 2] != want:
                    ok = False
                    break
            if not ok:
                break
        if ok:
            return True
    return False


@njit(cache=True)
def _zhang_suen(img, n_smoothing, use_templates, zs_delete, n_fg, templates, template_codes,
                max_iterations=-1):
    """In-place parallel ZS thinning of a uint8 0/1 image padded by >= 2 zeros.

    Runs until an iteration (two sub-iterations) outside the smoothing stage
    deletes nothing, or ``max_iterations`` iterations (if >= 0). Returns the
    number of iterations.
    """
    h, w = img.shape
    cap = h * w
    rs = np.empty(cap, np.int32)
    cs = np.empty(cap, np.int32)
    dr = np.empty(cap, np.int32)
    dc = np.empty(cap, np.int32)
    listed = np.zeros((h, w), np.uint8)
    n = 0
    for r in range(2, h - 2):
        for c in range(2, w - 2):
            if img[r, c] and _code(img, r, c) != 255:
                rs[n] = r
                cs[n] = c
                listed[r, c] = 1
                n += 1
    iteration = 0
    while True:
        smoothing = iteration < n_smoothing
        changed = 0
        for sub in range(2):
            nd = 0
            for k in range(n):
                r = rs[k]
                c = cs[k]
                code = _code(img, r, c)
                if not zs_delete[sub, code]:
                    continue
                if smoothing and n_fg[code] >= 5:
                    continue
                if use_templates and _retained(img, r, c, code, templates, template_codes):
                    continue
                dr[nd] = r
                dc[nd] = c
                nd += 1
            if nd == 0:
                continue
            changed += nd
            for k in range(nd):
                img[dr[k], dc[k]] = 0
            # New border list: survivors plus foreground neighbours of deleted points.
            m = 0
            for k in range(n):
                r = rs[k]
                c = cs[k]
                if img[r, c]:
                    rs[m] = r
                    cs[m] = c
                    m += 1
                else:
                    listed[r, c] = 0
            for k in range(nd):
                for q in range(8):
                    rr = dr[k] + (-1, -1, 0, 1, 1, 1, 0, -1)[q]
                    cc = dc[k] + (0, 1, 1, 1, 0, -1, -1, -1)[q]
                    if img[rr, cc] and not listed[rr, cc]:
                        listed[rr, cc] = 1
                        rs[m] = rr
                        cs[m] = cc
                        m += 1
            n = m
        iteration += 1
        if (changed == 0 and not smoothing) or iteration == max_iterations:
            break
    return iteration


@njit(cache=True)
def _corner_scan(img, corner_scan, simple):
    """Stage 3: two raster scans with the j,k and l,m templates, then 2x2 clean-up.

    Deletions are immediate (sequential), so each one sees the current image;
    only the foreground pixels are visited, in raster order.
    """
    h, w = img.shape
    n = 0
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            if img[r, c]:
                n += 1
    rs = np.empty(n, np.int32)
    cs = np.empty(n, np.int32)
    n = 0
    for r in range(1, h - 1):
        for c in range(1, w - 1):
            if img[r, c]:
                rs[n] = r
                cs[n] = c
                n += 1
    total = 0
    while True:
        deleted = 0
        for scan in (1, 2):
            for k in range(n):
                r = rs[k]
                c = cs[k]
                if img[r, c] and corner_scan[_code(img, r, c)] == scan:
                    img[r, c] = 0
                    deleted += 1
        # Any 2x2 block left (junctions): delete a simple pixel of it (never an end point).
        for k in range(n):
            r = rs[k]
            c = cs[k]
            if img[r, c] and img[r, c + 1] and img[r + 1, c] and img[r + 1, c + 1]:
                for q in range(4):
                    rr = r + q // 2
                    cc = c + q % 2
                    if simple[_code(img, rr, cc)]:
                        img[rr, cc] = 0
                        deleted += 1
                        break
        total += deleted
        if deleted == 0:
            break
    return total


def _as_mask(mask: object, name: str = "mask") -> NDArray[np.bool_]:
    arr = np.asarray(mask)
    if arr.ndim != 2:
        raise ValueError(f"`{name}` must be a 2-D (H, W) array, got shape {arr.shape}")
    if arr.dtype != np.bool_:
        if not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
            raise ValueError(f"`{name}` must be bool or numeric, got dtype {arr.dtype}")
        arr = arr != 0
    return arr


def thin(mask: NDArray[np.bool_], method: Literal["improved", "zhang_suen"] = "improved", *,
         n_smoothing: int = 2) -> NDArray[np.bool_]:
    """Thin a binary mask to a one-pixel-wide skeleton.

    Parameters
    ----------
    mask : (H, W) ndarray of bool
        Foreground mask (nonzero = foreground for numeric arrays). Pixels on
        the array border are handled: the mask is padded internally.
    method : {"improved", "zhang_suen"}
        ``"improved"``: the three-stage improved Zhang-Suen thinning (module
        docstring); ``"zhang_suen"``: plain Zhang-Suen, for comparison.
    n_smoothing : int, optional
        Number of smoothing iterations (stage 1) of the improved method; 0
        skips stage 1. Ignored by ``"zhang_suen"``.

    Returns
    -------
    skeleton : (H, W) ndarray of bool
        Subset of ``mask``. For ``"improved"`` it is 8-connected, one pixel
        wide (no 2x2 block except at a junction of four diagonal branches,
        where none of the block's pixels can go without cutting a branch off)
        and has the topology of ``mask`` (components and holes).

    Examples
    --------
    >>> bar = np.zeros((9, 16), dtype=bool); bar[2:7, 1:15] = True   # 5 x 14 px
    >>> thin(bar).astype(int)[3:6]
    array([[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0],
           [0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0],
           [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]])
    >>> int(thin(bar, "zhang_suen").sum())   # the smoothing iterations shorten the ends
    9
    """
    arr = _as_mask(mask)
    if method not in THIN_METHODS:
        raise ValueError(f"method must be one of {sorted(THIN_METHODS)}, got {method!r}")
    if int(n_smoothing) != n_smoothing or n_smoothing < 0:
        raise ValueError(f"`n_smoothing` must be an integer >= 0, got {n_smoothing!r}")
    img = np.zeros((arr.shape[0] + 4, arr.shape[1] + 4), dtype=np.uint8)
    img[2:-2, 2:-2] = arr
    if not arr.any():
        return np.zeros(arr.shape, dtype=bool)
    improved = method == "improved"
    _zhang_suen(img, int(n_smoothing) if improved else 0, improved, _ZS_DELETE, _N_FG,
                _TEMPLATES, _TEMPLATE_CODES)
    if improved:
        _corner_scan(img, _CORNER_SCAN, _SIMPLE)
    return img[2:-2, 2:-2].astype(bool)
