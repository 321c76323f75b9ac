"""Numba kernels of the synthetic renderer: ray casting, shading, undistortion.

Everything here is private. Scene objects are packed into float64 tables whose
column layouts are the ``L_*``, ``V_*``, ``S_*`` ... constants below; all
positions are in the left camera frame (mm). The public side is
:mod:`pestloc.synthetic.render`.

Labels written by the kernels: ``-1`` nothing hit, ``0`` soil, ``1..n`` larva
``k`` (= its instance id), ``LEAF_LABEL + i`` leaf ``i``, ``MARKER_LABEL + i``
marker ``i``, ``BOARD_LABEL + i`` chessboard ``i``.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

LEAF_LABEL = 1000
MARKER_LABEL = 100000
BOARD_LABEL = 200000

# leaf table: centre, world->local rotation (rows e_u, e_v, e_w), height field
# w = a u^2 + b v^2 + c u v, elliptic outline with harmonics, bounding sphere,
# albedo (3 channels), texture.
L_C, L_R, L_A, L_B, L_CC, L_AX, L_AY, L_H = 0, 3, 12, 13, 14, 15, 16, 17
L_NH = 5
L_BS, L_BSR, L_ALB, L_TEX, L_SEED, L_VSP, L_VCOT, L_VSIN, L_WET = 27, 30, 31, 34, 35, 36, 37, 38, 39
L_WMIN, L_WMAX = 40, 41
L_N = 42
# decal table (features painted on or cut into a leaf, a capsule in (u, v)):
# kind 0 hole, 1 dark paint, 2 shadow
D_KIND, D_U0, D_V0, D_U1, D_V1, D_HW, D_SOFT, D_STR = 0, 1, 2, 3, 4, 5, 6, 7
D_N = 8
# larva table
V_R, V_BS, V_BSR, V_ALB, V_SEED, V_SEGL, V_TEX, V_SPEC, V_LEN, V_BAND = 0, 1, 4, 5, 8, 9, 10, 11, 12, 13
V_N = 14
# centreline segment table: p0, p1, arc length at p0, dorsal unit vector, length
S_P0, S_P1, S_S0, S_ND, S_LEN = 0, 3, 6, 7, 10
S_CS, S_CR = 11, 14   # bounding sphere (incl. radius) of the chunk of CHUNK segments starting here
S_N = 15
CHUNK = 8
# marker table: centre, unit normal, inner (bright) and outer (dark plate) radius
M_C, M_NRM, M_RIN, M_ROUT, M_VIN, M_VOUT = 0, 3, 6, 7, 8, 9
M_N = 10
# chessboard table: corner of square (0, 0), axes, normal, square, squares, margin
B_O, B_EX, B_EY, B_NRM, B_SQ, B_NX, B_NY, B_MARGIN = 0, 3, 6, 9, 12, 13, 14, 15
B_N = 16
# soil plane
G_P, G_NRM, G_SEED, G_ALB, G_TEX = 0, 3, 6, 7, 10
G_N = 11
# light
LT_DIR, LT_TAN, LT_AMB, LT_DIF, LT_SHADOWS, LT_SHIN_V, LT_SHIN_L, LT_WHITE, LT_BLACK = 0, 3, 4, 5, 6, 7, 8, 9, 10
LT_N = 11


# ---------------------------------------------------------------- helpers
@njit(cache=True)
def _smoothstep(a, b, x):
    if x <= a:
        return 0.0
    if x >= b:
        return 1.0
    t = (x - a) / (b - a)
    return t * t * (3.0 - 2.0 * t)


@njit(cache=True)
def _hash(ix, iy, seed):
    h = (ix * 374761393 + iy * 668265263 + seed * 1442695041) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    h = h ^ (h >> 16)
    return h / 4294967296.0


@njit(cache=True)
def _vnoise(x, y, seed):
    fx = np.floor(x)
    fy = np.floor(y)
    ix = np.int64(fx)
    iy = np.int64(fy)
    tx = x - fx
    ty = y - fy
    ux = tx * tx * (3.0 - 2.0 * tx)
    uy = ty * ty * (3.0 - 2.0 * ty)
    a = _hash(ix, iy, seed)
    b = _hash(ix + 1, iy, seed)
    c = _hash(ix, iy + 1, seed)
    d = _hash(ix + 1, iy + 1, seed)
    return (a + (b - a) * ux) * (1.0 - uy) + (c + (d - c) * ux) * uy


@njit(cache=True)
def _fbm(x, y, seed, octaves):
    """Fractal value noise in [0, 1]."""
    s = 0.0
    amp = 0.5
    norm = 0.0
    for o in range(octaves):
        s += amp * _vnoise(x, y, seed + 7919 * o)
        norm += amp
        x = x * 2.03 + 17.3
        y = y * 2.03 - 5.1
        amp *= 0.5
    return s / norm


@njit(cache=True)
def _seg_dist2d(u, v, u0, v0, u1, v1):
    du = u1 - u0
    dv = v1 - v0
    l2 = du * du + dv * dv
    s = 0.0
    if l2 > 0.0:
        s = ((u - u0) * du + (v - v0) * dv) / l2
        s = min(max(s, 0.0), 1.0)
    x = u - (u0 + s * du)
    y = v - (v0 + s * dv)
    return np.sqrt(x * x + y * y)


# ------------------------------------------------------------ distortion
@njit(cache=True)
def _distort(x, y, k):
    """OpenCV distortion of normalised coordinates; ``k`` has 12 terms (zero padded)."""
    r2 = x * x + y * y
    r4 = r2 * r2
    radial = (1.0 + k[0] * r2 + k[1] * r4 + k[4] * r4 * r2) / (1.0 + k[5] * r2 + k[6] * r4 + k[7] * r4 * r2)
    xd = x * radial + 2.0 * k[2] * x * y + k[3] * (r2 + 2.0 * x * x) + k[8] * r2 + k[9] * r4
    yd = y * radial + k[2] * (r2 + 2.0 * y * y) + 2.0 * k[3] * x * y + k[10] * r2 + k[11] * r4
    return xd, yd


@njit(cache=True)
def _undistort(xd, yd, k):
    """Newton inverse of `_distort` to ~1e-15 (normalised units)."""
    x = xd
    y = yd
    h = 1e-7
    for _ in range(40):
        fx, fy = _distort(x, y, k)
        ex = fx - xd
        ey = fy - yd
        if abs(ex) + abs(ey) < 1e-15:
            break
        ax, ay = _distort(x + h, y, k)
        bx, by = _distort(x, y + h, k)
        j00 = (ax - fx) / h
        j10 = (ay - fy) / h
        j01 = (bx - fx) / h
        j11 = (by - fy) / h
        det = j00 * j11 - j01 * j10
        if det == 0.0:
            break
        x -= (j11 * ex - j01 * ey) / det
        y -= (-j10 * ex + j00 * ey) / det
    return x, y


@njit(parallel=True, cache=True)
def undistort_grid(H, W, fx, fy, cx, cy, skew, k):
    """Undistorted normalised coordinates of every pixel centre, ``(H, W, 2)``."""
    out = np.empty((H, W, 2))
    for r in prange(H):
        yd = (r - cy) / fy
        for c in range(W):
            xd = (c - cx - skew * yd) / fx
            x, y = _undistort(xd, yd, k)
            out[r, c, 0] = x
            out[r, c, 1] = y
    return out


# ------------------------------------------------------------ primitives
@njit(cache=True)
def _outline_sd(lf, u, v):
    """Approximate signed distance (mm, > 0 inside) to a leaf's outline."""
    ax = lf[L_AX]
    ay = lf[L_AY]
    qx = u / ax
    qy = v / ay
    rho = np.sqrt(qx * qx + qy * qy)
    c1 = 1.0
    s1 = 0.0
    if rho > 1e-12:
        c1 = qx / rho
        s1 = qy / rho
    f = 1.0
    ck = c1
    sk = s1
    for k in range(L_NH):
        f += lf[L_H + 2 * k] * ck + lf[L_H + 2 * k + 1] * sk
        ck, sk = ck * c1 - sk * s1, sk * c1 + ck * s1
    return (f - rho) * min(ax, ay)


@njit(cache=True)
def _hole_sd(decals, i0, i1, u, v):
    m = 1e30
    for j in range(i0, i1):
        if decals[j, D_KIND] == 0.0:
            d = _seg_dist2d(u, v, decals[j, D_U0], decals[j, D_V0], decals[j, D_U1], decals[j, D_V1]) \
                - decals[j, D_HW]
            if d < m:
                m = d
    return m


@njit(cache=True)
def _leaf_roots(lf, ox, oy, oz, dx, dy, dz):
    """Ray parameters where the ray meets the leaf's height field (sorted; -1 = none)."""
    x = ox - lf[0]
    y = oy - lf[1]
    z = oz - lf[2]
    ou = lf[3] * x + lf[4] * y + lf[5] * z
    ov = lf[6] * x + lf[7] * y + lf[8] * z
    ow = lf[9] * x + lf[10] * y + lf[11] * z
    du = lf[3] * dx + lf[4] * dy + lf[5] * dz
    dv = lf[6] * dx + lf[7] * dy + lf[8] * dz
    dw = lf[9] * dx + lf[10] * dy + lf[11] * dz
    a = lf[L_A]
    b = lf[L_B]
    c = lf[L_CC]
    A = a * du * du + b * dv * dv + c * du * dv
    B = 2.0 * a * ou * du + 2.0 * b * ov * dv + c * (ou * dv + ov * du) - dw
    C = a * ou * ou + b * ov * ov + c * ou * ov - ow
    t0 = -1.0
    t1 = -1.0
    if abs(A) < 1e-14:
        if B != 0.0:
            t0 = -C / B
    else:
        disc = B * B - 4.0 * A * C
        if disc >= 0.0:
            sq = np.sqrt(disc)
            q = -0.5 * (B + sq) if B >= 0.0 else -0.5 * (B - sq)
            if q != 0.0:
                r0 = q / A
                r1 = C / q
                t0 = min(r0, r1)
                t1 = max(r0, r1)
    return t0, t1, ou, ov, du, dv


@njit(cache=True)
def _slab_miss(lf, ox, oy, oz, dx, dy, dz, tmin, tmax):
    """True when the ray cannot meet the leaf's slab ``wmin <= w <= wmax`` within (tmin, tmax)."""
    ow = lf[9] * (ox - lf[0]) + lf[10] * (oy - lf[1]) + lf[11] * (oz - lf[2])
    dw = lf[9] * dx + lf[10] * dy + lf[11] * dz
    if dw == 0.0:
        return ow < lf[L_WMIN] or ow > lf[L_WMAX]
    ta = (lf[L_WMIN] - ow) / dw
    tb = (lf[L_WMAX] - ow) / dw
    return min(ta, tb) > tmax or max(ta, tb) < tmin


@njit(cache=True)
def _leaf_hit(lf, decals, i0, i1, ox, oy, oz, dx, dy, dz, tmin, tmax):
    if _slab_miss(lf, ox, oy, oz, dx, dy, dz, tmin, tmax):
        return -1.0, 0.0, 0.0
    t0, t1, ou, ov, du, dv = _leaf_roots(lf, ox, oy, oz, dx, dy, dz)
    for t in (t0, t1):
        if t > tmin and t < tmax:
            u = ou + t * du
            v = ov + t * dv
            if _outline_sd(lf, u, v) > 0.0 and _hole_sd(decals, i0, i1, u, v) > 0.0:
                return t, u, v
    return -1.0, 0.0, 0.0


@njit(cache=True)
def _capsule_hit(ox, oy, oz, dx, dy, dz, sg, r):
    """Nearest entry of a ray (unit d) into the capsule of segment row `sg`."""
    bax = sg[3] - sg[0]
    bay = sg[4] - sg[1]
    baz = sg[5] - sg[2]
    oax = ox - sg[0]
    oay = oy - sg[1]
    oaz = oz - sg[2]
    baba = bax * bax + bay * bay + baz * baz
    bard = bax * dx + bay * dy + baz * dz
    baoa = bax * oax + bay * oay + baz * oaz
    rdoa = dx * oax + dy * oay + dz * oaz
    oaoa = oax * oax + oay * oay + oaz * oaz
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    h = b * b - a * c
    y = 0.0
    if a > 1e-12 * baba:
        if h < 0.0:
            return -1.0
        t = (-b - np.sqrt(h)) / a
        y = baoa + t * bard
        if y > 0.0 and y < baba:
            return t
    elif rdoa * bard < 0.0:
        y = -1.0
    else:
        y = baba + 1.0
    # end caps
    if y <= 0.0:
        ocx, ocy, ocz = oax, oay, oaz
    else:
        ocx = ox - sg[3]
        ocy = oy - sg[4]
        ocz = oz - sg[5]
    b2 = dx * ocx + dy * ocy + dz * ocz
    c2 = ocx * ocx + ocy * ocy + ocz * ocz - r * r
    h2 = b2 * b2 - c2
    if h2 > 0.0:
        t = -b2 - np.sqrt(h2)
        if t > 0.0:
            return t
    return -1.0


@njit(cache=True)
def _sphere_miss(px, py, pz, lx, ly, lz, cx, cy, cz, R):
    """True when the half-line p + t l (t > 0) misses the sphere."""
    wx = cx - px
    wy = cy - py
    wz = cz - pz
    tc = wx * lx + wy * ly + wz * lz
    w2 = wx * wx + wy * wy + wz * wz
    if tc < 0.0 and w2 > R * R:
        return True
    return w2 - tc * tc > R * R


# ---------------------------------------------------------------- shadows
@njit(cache=True)
def _shadow(px, py, pz, sc, skip_leaf, skip_larva):
    """Visibility of the light from a point, in [0, 1], with soft penumbrae."""
    leaves, decals, dstart, larvae, segs, sstart, markers, boards, soil, light = sc
    lx = light[0]
    ly = light[1]
    lz = light[2]
    tana = light[LT_TAN]
    vis = 1.0
    for i in range(leaves.shape[0]):
        if i == skip_leaf:
            continue
        lf = leaves[i]
        if _sphere_miss(px, py, pz, lx, ly, lz, lf[L_BS], lf[L_BS + 1], lf[L_BS + 2], lf[L_BSR]):
            continue
        if _slab_miss(lf, px, py, pz, lx, ly, lz, 1e-3, 1e30):
            continue
        t0, t1, ou, ov, du, dv = _leaf_roots(lf, px, py, pz, lx, ly, lz)
        for t in (t0, t1):
            if t > 1e-3:
                w = max(t * tana, 0.05)
                u = ou + t * du
                v = ov + t * dv
                sd = _outline_sd(lf, u, v)
                if sd < -w:
                    continue
                occ = _smoothstep(-w, w, sd) * _smoothstep(-w, w, _hole_sd(decals, dstart[i], dstart[i + 1], u, v))
                vis *= 1.0 - occ
        if vis < 1e-4:
            return 0.0
    for k in range(larvae.shape[0]):
        if k == skip_larva:
            continue
        r = larvae[k, V_R]
        if _sphere_miss(px, py, pz, lx, ly, lz, larvae[k, V_BS], larvae[k, V_BS + 1], larvae[k, V_BS + 2],
                        larvae[k, V_BSR] + r + 2.0):
            continue
        occmax = 0.0
        skip = False
        for j in range(sstart[k], sstart[k + 1]):
            sg = segs[j]
            if (j - sstart[k]) % CHUNK == 0:
                wx = sg[S_CS] - px
                wy = sg[S_CS + 1] - py
                wz = sg[S_CS + 2] - pz
                tc = wx * lx + wy * ly + wz * lz
                reff = sg[S_CR] + max(tc, 0.0) * tana + 0.06
                skip = (tc < -reff) or (wx * wx + wy * wy + wz * wz - tc * tc > reff * reff)
            if skip:
                continue
            ex = sg[3] - sg[0]
            ey = sg[4] - sg[1]
            ez = sg[5] - sg[2]
            wx = px - sg[0]
            wy = py - sg[1]
            wz = pz - sg[2]
            b = lx * ex + ly * ey + lz * ez
            c = ex * ex + ey * ey + ez * ez
            d = lx * wx + ly * wy + lz * wz
            e = ex * wx + ey * wy + ez * wz
            den = c - b * b
            s = (e - b * d) / den if den > 1e-12 else 0.0
            s = min(max(s, 0.0), 1.0)
            qx = sg[0] + s * ex - px
            qy = sg[1] + s * ey - py
            qz = sg[2] + s * ez - pz
            t = max(qx * lx + qy * ly + qz * lz, 0.0)
            s = ((px + t * lx - sg[0]) * ex + (py + t * ly - sg[1]) * ey + (pz + t * lz - sg[2]) * ez) / c
            s = min(max(s, 0.0), 1.0)
            qx = sg[0] + s * ex - px
            qy = sg[1] + s * ey - py
            qz = sg[2] + s * ez - pz
            t = max(qx * lx + qy * ly + qz * lz, 0.0)
            gx = px + t * lx - qx - px
            gy = py + t * ly - qy - py
            gz = pz + t * lz - qz - pz
            dist = np.sqrt(gx * gx + gy * gy + gz * gz)
            w = max(t * tana, 0.05)
            occ = 1.0 - _smoothstep(r - w, r + w, dist)
            if t < 1e-3:
                occ = 0.0
            if occ > occmax:
                occmax = occ
        vis *= 1.0 - occmax
        if vis < 1e-4:
            return 0.0
    return vis


# ------------------------------------------------------------------ trace
@njit(cache=True)
def _trace(ox, oy, oz, dx, dy, dz, xn, yn, foot, sc, cb, nch, col, anyhit):
    """Cast one ray; writes the colour to `col`; returns (label, depth along ray, texture edge)."""
    leaves, decals, dstart, larvae, segs, sstart, markers, boards, soil, light = sc
    lbb, vbb, sbb, mbb, bbb = cb
    best = 1e30
    kind = -1
    idx = -1
    sub = -1
    bu = 0.0
    bv = 0.0
    for i in range(leaves.shape[0]):
        if xn < lbb[i, 0] or xn > lbb[i, 1] or yn < lbb[i, 2] or yn > lbb[i, 3]:
            continue
        t, u, v = _leaf_hit(leaves[i], decals, dstart[i], dstart[i + 1], ox, oy, oz, dx, dy, dz, 1e-6, best)
        if t > 0.0:
            best = t
            kind = 1
            idx = i
            bu = u
            bv = v
    for k in range(larvae.shape[0]):
        if xn < vbb[k, 0] or xn > vbb[k, 1] or yn < vbb[k, 2] or yn > vbb[k, 3]:
            continue
        r = larvae[k, V_R]
        for j in range(sstart[k], sstart[k + 1]):
            if xn < sbb[j, 0] or xn > sbb[j, 1] or yn < sbb[j, 2] or yn > sbb[j, 3]:
                continue
            t = _capsule_hit(ox, oy, oz, dx, dy, dz, segs[j], r)
            if t > 0.0:
                anyhit[k] = 1
                if t < best:
                    best = t
                    kind = 2
                    idx = k
                    sub = j
    for i in range(markers.shape[0]):
        if xn < mbb[i, 0] or xn > mbb[i, 1] or yn < mbb[i, 2] or yn > mbb[i, 3]:
            continue
        mk = markers[i]
        den = dx * mk[3] + dy * mk[4] + dz * mk[5]
        if den == 0.0:
            continue
        t = ((mk[0] - ox) * mk[3] + (mk[1] - oy) * mk[4] + (mk[2] - oz) * mk[5]) / den
        if t > 0.0 and t < best:
            qx = ox + t * dx - mk[0]
            qy = oy + t * dy - mk[1]
            qz = oz + t * dz - mk[2]
            rho = np.sqrt(qx * qx + qy * qy + qz * qz)
            if rho < mk[M_ROUT]:
                best = t
                kind = 3
                idx = i
                bu = rho
                bv = abs(den)
    for i in range(boards.shape[0]):
        if xn < bbb[i, 0] or xn > bbb[i, 1] or yn < bbb[i, 2] or yn > bbb[i, 3]:
            continue
        bd = boards[i]
        den = dx * bd[9] + dy * bd[10] + dz * bd[11]
        if den == 0.0:
            continue
        t = ((bd[0] - ox) * bd[9] + (bd[1] - oy) * bd[10] + (bd[2] - oz) * bd[11]) / den
        if t > 0.0 and t < best:
            qx = ox + t * dx - bd[0]
            qy = oy + t * dy - bd[1]
            qz = oz + t * dz - bd[2]
            x = qx * bd[3] + qy * bd[4] + qz * bd[5]
            y = qx * bd[6] + qy * bd[7] + qz * bd[8]
            m = bd[B_MARGIN]
            if -m <= x <= bd[B_SQ] * bd[B_NX] + m and -m <= y <= bd[B_SQ] * bd[B_NY] + m:
                best = t
                kind = 4
                idx = i
                bu = x
                bv = y
    # soil plane
    den = dx * soil[3] + dy * soil[4] + dz * soil[5]
    if den != 0.0:
        t = ((soil[0] - ox) * soil[3] + (soil[1] - oy) * soil[4] + (soil[2] - oz) * soil[5]) / den
        if t > 0.0 and t < best:
            best = t
            kind = 0
    for ch in range(nch):
        col[ch] = 0.0
    if kind < 0:
        return -1, 1e30, 0
    px = ox + best * dx
    py = oy + best * dy
    pz = oz + best * dz
    lx = light[0]
    ly = light[1]
    lz = light[2]
    # per-kind material: normal N, albedo a0..a2, texture factor m, light factor lm,
    # specular ks ** shin, emissive value (>= 0: no shading)
    Nx = 0.0
    Ny = 0.0
    Nz = -1.0
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    m = 1.0
    lm = 1.0
    ks = 0.0
    shin = 1.0
    emis = -1.0
    cast = light[LT_SHADOWS] > 0.0
    skip_leaf = -1
    skip_larva = -1
    label = 0
    texedge = 0
    if kind == 1:
        lf = leaves[idx]
        u = bu
        v = bv
        nu = -(2.0 * lf[L_A] * u + lf[L_CC] * v)
        nv = -(2.0 * lf[L_B] * v + lf[L_CC] * u)
        nn = np.sqrt(nu * nu + nv * nv + 1.0)
        nu /= nn
        nv /= nn
        nw = 1.0 / nn
        Nx = lf[3] * nu + lf[6] * nv + lf[9] * nw
        Ny = lf[4] * nu + lf[7] * nv + lf[10] * nw
        Nz = lf[5] * nu + lf[8] * nv + lf[11] * nw
        seed = np.int64(lf[L_SEED])
        m = 1.0 + lf[L_TEX] * (2.0 * _fbm(u / 4.0, v / 4.0, seed, 3) - 1.0)
        m *= 1.0 + 0.5 * lf[L_TEX] * (2.0 * _vnoise(u / 0.7, v / 0.7, seed + 3) - 1.0)
        av = abs(v)
        mid = np.exp(-(v * v) / 1.69) * _smoothstep(-lf[L_AX], -0.6 * lf[L_AX], u)
        q = u - av * lf[L_VCOT]
        f = q / lf[L_VSP]
        f = f - np.floor(f + 0.5)
        dl = abs(f) * lf[L_VSP] * lf[L_VSIN]
        lat = np.exp(-(dl * dl) / 0.2025) * _smoothstep(1.5, 5.0, av)
        m *= 1.0 + 0.10 * mid + 0.07 * lat
        for j in range(dstart[idx], dstart[idx + 1]):
            kd = decals[j, D_KIND]
            if kd == 0.0:
                continue
            dd = _seg_dist2d(u, v, decals[j, D_U0], decals[j, D_V0], decals[j, D_U1], decals[j, D_V1]) \
                - decals[j, D_HW]
            sf = decals[j, D_SOFT]
            inside = 1.0 - _smoothstep(-sf, sf, dd)
            if kd == 1.0:
                m *= 1.0 - decals[j, D_STR] * inside
            else:
                lm *= 1.0 - decals[j, D_STR] * inside
        if lf[L_WET] > 0.0:
            ks = lf[L_WET] * _smoothstep(0.55, 0.7, _fbm(u / 9.0, v / 9.0, seed + 17, 2))
        shin = light[LT_SHIN_L]
        a0 = lf[L_ALB]
        a1 = lf[L_ALB + 1]
        a2 = lf[L_ALB + 2]
        skip_leaf = idx
        label = LEAF_LABEL + idx
    elif kind == 2:
        lv = larvae[idx]
        sg = segs[sub]
        r = lv[V_R]
        ex = sg[3] - sg[0]
        ey = sg[4] - sg[1]
        ez = sg[5] - sg[2]
        el = sg[S_LEN]
        tau = ((px - sg[0]) * ex + (py - sg[1]) * ey + (pz - sg[2]) * ez) / (el * el)
        tau = min(max(tau, 0.0), 1.0)
        Nx = px - (sg[0] + tau * ex)
        Ny = py - (sg[1] + tau * ey)
        Nz = pz - (sg[2] + tau * ez)
        nn = np.sqrt(Nx * Nx + Ny * Ny + Nz * Nz)
        Nx /= nn
        Ny /= nn
        Nz /= nn
        s = sg[S_S0] + tau * el
        tx = ex / el
        ty = ey / el
        tz = ez / el
        ndx = sg[7]
        ndy = sg[8]
        ndz = sg[9]
        bx = ty * ndz - tz * ndy
        by = tz * ndx - tx * ndz
        bz = tx * ndy - ty * ndx
        phi = np.arctan2(Nx * bx + Ny * by + Nz * bz, Nx * ndx + Ny * ndy + Nz * ndz)
        seed = np.int64(lv[V_SEED])
        segl = lv[V_SEGL]
        fr = s / segl
        fr = fr - np.floor(fr)
        m = 1.0 - lv[V_BAND] * np.exp(-(fr - 0.5) * (fr - 0.5) / 0.0081)
        w = r * phi
        m *= 1.0 + lv[V_TEX] * (2.0 * _fbm(s / 0.45, w / 0.45, seed, 3) - 1.0)
        m *= 1.0 + 0.25 * np.exp(-phi * phi / 0.0169)
        ap = abs(phi)
        m *= 1.0 + 0.15 * np.exp(-(ap - 1.45) * (ap - 1.45) / 0.0144)
        ds_ = (fr - 0.5) * segl
        dp_ = r * (ap - 1.2)
        m *= 1.0 - 0.5 * np.exp(-(ds_ * ds_ + dp_ * dp_) / (0.09 * r * r))
        ln = lv[V_LEN]
        m *= 0.85 + 0.15 * _smoothstep(0.0, 2.0 * r, min(s, ln - s))
        ks = lv[V_SPEC]
        shin = light[LT_SHIN_V]
        a0 = lv[V_ALB]
        a1 = lv[V_ALB + 1]
        a2 = lv[V_ALB + 2]
        skip_larva = idx
        label = idx + 1
    elif kind == 3:
        mk = markers[idx]
        fp = best * foot / max(bv, 0.2)
        if abs(bu - mk[M_RIN]) < 1.5 * fp:
            texedge = 1
        emis = mk[M_VIN] if bu < mk[M_RIN] else mk[M_VOUT]
        label = MARKER_LABEL + idx
    elif kind == 4:
        bd = boards[idx]
        sq = bd[B_SQ]
        x = bu / sq
        y = bv / sq
        Nx = bd[9]
        Ny = bd[10]
        Nz = bd[11]
        cosi = abs(dx * Nx + dy * Ny + dz * Nz)
        fp = best * foot / max(cosi, 0.2) / sq
        val = light[LT_WHITE]
        if 0.0 <= x <= bd[B_NX] and 0.0 <= y <= bd[B_NY]:
            if (np.int64(np.floor(x)) + np.int64(np.floor(y))) % 2 == 0:
                val = light[LT_BLACK]
        if -1.5 * fp <= x <= bd[B_NX] + 1.5 * fp and -1.5 * fp <= y <= bd[B_NY] + 1.5 * fp:
            if abs(x - np.floor(x + 0.5)) < 1.5 * fp or abs(y - np.floor(y + 0.5)) < 1.5 * fp:
                texedge = 1
        a0 = val
        a1 = val
        a2 = val
        cast = False
        label = BOARD_LABEL + idx
    else:
        Nx = soil[3]
        Ny = soil[4]
        Nz = soil[5]
        seed = np.int64(soil[G_SEED])
        g = _fbm(px / 5.0, py / 5.0, seed, 4)
        fine = 2.0 * _vnoise(px / 0.8, py / 0.8, seed + 1) - 1.0
        m = 1.0 + soil[G_TEX] * (2.0 * g - 1.0) + 0.6 * soil[G_TEX] * fine
        m = max(m, 0.05)
        a0 = soil[G_ALB]
        a1 = soil[G_ALB + 1]
        a2 = soil[G_ALB + 2]
    if emis >= 0.0:
        for ch in range(nch):
            col[ch] = emis
        return label, best, texedge
    if Nx * dx + Ny * dy + Nz * dz > 0.0:  # face the viewer
        Nx = -Nx
        Ny = -Ny
        Nz = -Nz
    ndl = max(Nx * lx + Ny * ly + Nz * lz, 0.0)
    vis = 1.0
    if cast and ndl > 0.0:
        vis = _shadow(px + 1e-3 * Nx, py + 1e-3 * Ny, pz + 1e-3 * Nz, sc, skip_leaf, skip_larva)
    sp = 0.0
    if ks > 0.0 and ndl > 0.0:
        hx = lx - dx
        hy = ly - dy
        hz = lz - dz
        hn = np.sqrt(hx * hx + hy * hy + hz * hz)
        sp = ks * max((Nx * hx + Ny * hy + Nz * hz) / hn, 0.0) ** shin
    shade = light[LT_AMB] + light[LT_DIF] * ndl * vis * lm
    col[0] = a0 * m * shade + sp * vis * lm
    if nch > 1:
        col[1] = a1 * m * shade + sp * vis * lm
        col[2] = a2 * m * shade + sp * vis * lm
    return label, best, texedge


# ---------------------------------------------------------------- passes
@njit(parallel=True, cache=True)
def render_pixels(primary, grid, rows, cols, nsub, fx, fy, cx, cy, skew, k, ox, oy, oz, M, foot, sc, cb, nch,
                  out_col, out_lab, out_dep, out_tex, out_inst, cover):
    """Cast the rays of an image.

    ``primary``: one ray per pixel centre of every row (from `grid`), writing
    colour, label, depth and texture-edge flag; ``cover[r, k]`` counts the
    pixels of row r whose ray meets larva k at all (occluded or not).
    Otherwise: re-render the listed pixels (`rows`, `cols`) with nsub x nsub
    rays through the distortion model; instance = the larva covering at
    least half of the samples. One `_trace` call site keeps compilation short.
    """
    nv = sc[3].shape[0]
    H = grid.shape[0]
    W = grid.shape[1]
    n_items = H if primary else rows.shape[0]
    ns = 1 if primary else nsub
    inv = 1.0 / (ns * ns)
    for q in prange(n_items):
        col = np.zeros(3)
        acc = np.zeros(3)
        anyhit = np.zeros(max(nv, 1), np.uint8)
        counts = np.zeros(nv + 1, np.int64)
        r = np.int64(q)
        if not primary:
            r = rows[q]
        n_px = W if primary else 1
        for p in range(n_px):
            c = np.int64(p)
            if not primary:
                c = cols[q]
            for ch in range(3):
                acc[ch] = 0.0
            for kk in range(nv + 1):
                counts[kk] = 0
            for kk in range(nv):
                anyhit[kk] = 0
            lab = -1
            t = 0.0
            te = 0
            for i in range(ns):
                for j in range(ns):
                    if primary:
                        xn = grid[r, c, 0]
                        yn = grid[r, c, 1]
                    else:
                        yd = (r - 0.5 + (i + 0.5) / ns - cy) / fy
                        xd = (c - 0.5 + (j + 0.5) / ns - cx - skew * yd) / fx
                        xn, yn = _undistort(xd, yd, k)
                    dx = M[0, 0] * xn + M[0, 1] * yn + M[0, 2]
                    dy = M[1, 0] * xn + M[1, 1] * yn + M[1, 2]
                    dz = M[2, 0] * xn + M[2, 1] * yn + M[2, 2]
                    dn = np.sqrt(dx * dx + dy * dy + dz * dz)
                    lab, t, te = _trace(ox, oy, oz, dx / dn, dy / dn, dz / dn, xn, yn, foot, sc, cb, nch, col,
                                        anyhit)
                    for ch in range(nch):
                        acc[ch] += col[ch]
                    if 1 <= lab <= nv:
                        counts[lab] += 1
            for ch in range(nch):
                out_col[r, c, ch] = acc[ch] * inv
            if primary:
                out_lab[r, c] = lab
                out_dep[r, c] = t
                out_tex[r, c] = te
                for kk in range(nv):
                    cover[r, kk] += anyhit[kk]
            else:
                best = 0
                bc = 0
                for kk in range(1, nv + 1):
                    if counts[kk] > bc:
                        bc = counts[kk]
                        best = kk
                out_inst[r, c] = best if 2 * bc >= ns * ns else 0
