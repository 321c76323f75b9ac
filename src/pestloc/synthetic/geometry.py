"""Scene objects as 3D geometry: leaves (height fields), larvae (tubes), decals, soil.

All positions are in the left camera frame (mm). `SceneGeometry` collects the
objects and packs them into the float tables the kernels read
(:mod:`pestloc.synthetic._kernels` documents the layouts).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from . import _kernels as _k

GREY = {"leaf": (0.62,) * 3, "larva": (0.27,) * 3, "soil": (0.12,) * 3}
BGR = {"leaf": (0.16, 0.50, 0.22), "larva": (0.07, 0.09, 0.60), "soil": (0.09, 0.13, 0.19)}


def leaf_frame(normal, heading_rad: float) -> NDArray[np.float64]:
    """Rows ``e_u, e_v, e_w``: a right-handed frame with ``e_w`` = normal and ``e_u`` at `heading_rad`."""
    n = np.asarray(normal, float)
    n = n / np.linalg.norm(n)
    ref = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = ref - (ref @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    eu = np.cos(heading_rad) * e1 + np.sin(heading_rad) * e2
    ev = np.cross(n, eu)
    return np.vstack([eu, ev, n])


@dataclass
class Leaf:
    centre: NDArray[np.float64]
    frame: NDArray[np.float64]          # rows e_u, e_v, e_w (w toward the camera)
    curvature: tuple[float, float, float]
    axes_mm: tuple[float, float]
    harmonics: NDArray[np.float64]      # (2 * L_NH,)
    albedo: tuple[float, float, float]
    texture: float
    seed: int
    vein_spacing_mm: float
    vein_angle_rad: float
    wet: float
    decals: list = field(default_factory=list)   # rows of D_N floats

    def height(self, u, v):
        a, b, c = self.curvature
        return a * u * u + b * v * v + c * u * v

    def point(self, u, v) -> NDArray[np.float64]:
        """Surface points for arrays of (u, v), ``(N, 3)``."""
        u = np.atleast_1d(np.asarray(u, float))
        v = np.atleast_1d(np.asarray(v, float))
        w = self.height(u, v)
        return self.centre + np.outer(u, self.frame[0]) + np.outer(v, self.frame[1]) + np.outer(w, self.frame[2])

    def normal(self, u, v) -> NDArray[np.float64]:
        """Unit normals (camera side), ``(N, 3)``."""
        u = np.atleast_1d(np.asarray(u, float))
        v = np.atleast_1d(np.asarray(v, float))
        a, b, c = self.curvature
        nl = np.column_stack([-(2 * a * u + c * v), -(2 * b * v + c * u), np.ones_like(u)])
        nl /= np.linalg.norm(nl, axis=1, keepdims=True)
        return nl @ self.frame

    def outline_factor(self, theta) -> NDArray[np.float64]:
        theta = np.asarray(theta, float)
        f = np.ones_like(theta)
        for k in range(_k.L_NH):
            f += self.harmonics[2 * k] * np.cos((k + 1) * theta) + self.harmonics[2 * k + 1] * np.sin((k + 1) * theta)
        return f

    def outline_uv(self, theta) -> NDArray[np.float64]:
        theta = np.asarray(theta, float)
        f = self.outline_factor(theta)
        return np.column_stack([self.axes_mm[0] * f * np.cos(theta), self.axes_mm[1] * f * np.sin(theta)])

    def row(self) -> NDArray[np.float64]:
        """The kernel table row (cached until the leaf changes)."""
        key = (self.centre.tobytes(), tuple(self.curvature), len(self.decals))
        cached = getattr(self, "_row_cache", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        r = self._row()
        self._row_cache = (key, r)
        return r

    def _row(self) -> NDArray[np.float64]:
        r = np.zeros(_k.L_N)
        r[_k.L_C:_k.L_C + 3] = self.centre
        r[_k.L_R:_k.L_R + 9] = self.frame.ravel()
        r[_k.L_A], r[_k.L_B], r[_k.L_CC] = self.curvature
        r[_k.L_AX], r[_k.L_AY] = self.axes_mm
        r[_k.L_H:_k.L_H + 2 * _k.L_NH] = self.harmonics
        pts = self.sample_points()
        bc = pts.mean(axis=0)
        r[_k.L_BS:_k.L_BS + 3] = bc
        r[_k.L_BSR] = np.linalg.norm(pts - bc, axis=1).max() * 1.02 + 1.0
        r[_k.L_ALB:_k.L_ALB + 3] = self.albedo
        r[_k.L_TEX] = self.texture
        r[_k.L_SEED] = self.seed
        r[_k.L_VSP] = self.vein_spacing_mm
        r[_k.L_VCOT] = 1.0 / np.tan(self.vein_angle_rad)
        r[_k.L_VSIN] = np.sin(self.vein_angle_rad)
        r[_k.L_WET] = self.wet
        w = (pts - self.centre) @ self.frame[2]
        r[_k.L_WMIN] = w.min() - 0.5 - 0.02 * np.ptp(w)
        r[_k.L_WMAX] = w.max() + 0.5 + 0.02 * np.ptp(w)
        return r

    def sample_points(self, n: int = 96) -> NDArray[np.float64]:
        """Points on the outline and inside it (for bounds), ``(M, 3)``."""
        th = np.linspace(0, 2 * np.pi, n, endpoint=False)
        uv = [self.outline_uv(th)]
        for s in (0.35, 0.7):
            uv.append(self.outline_uv(th[::4]) * s)
        uv.append(np.zeros((1, 2)))
        uv = np.vstack(uv)
        return self.point(uv[:, 0], uv[:, 1])

    def inside(self, u, v) -> NDArray[np.bool_]:
        """Inside the outline and not in a hole."""
        row = self.row_light()
        u = np.atleast_1d(u)
        v = np.atleast_1d(v)
        dec = self.decal_table()
        return np.array([_k._outline_sd(row, a, b) > 0 and _k._hole_sd(dec, 0, len(dec), a, b) > 0
                         for a, b in zip(u, v)])

    def row_light(self) -> NDArray[np.float64]:
        r = np.zeros(_k.L_N)
        r[_k.L_AX], r[_k.L_AY] = self.axes_mm
        r[_k.L_H:_k.L_H + 2 * _k.L_NH] = self.harmonics
        return r

    def decal_table(self) -> NDArray[np.float64]:
        return np.array(self.decals, float).reshape(-1, _k.D_N)


@dataclass
class Larva:
    points: NDArray[np.float64]         # (n, 3) centreline vertices
    radius_mm: float
    albedo: tuple[float, float, float]
    seed: int
    texture: float
    specular: float
    leaf_index: int
    uv: NDArray[np.float64]             # (n, 2) centreline on its leaf
    curled: bool = False
    case: str = "normal"

    @property
    def arc(self) -> NDArray[np.float64]:
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points, axis=0), axis=1))])

    @property
    def centreline_length_mm(self) -> float:
        return float(self.arc[-1])

    @property
    def length_mm(self) -> float:
        """Tip-to-tip body length: centreline plus the two rounded ends."""
        return self.centreline_length_mm + 2 * self.radius_mm

    def midpoint_and_tangent(self):
        arc = self.arc
        half = arc[-1] / 2
        j = int(np.clip(np.searchsorted(arc, half) - 1, 0, len(arc) - 2))
        seg = self.points[j + 1] - self.points[j]
        ln = np.linalg.norm(seg)
        C = self.points[j] + (half - arc[j]) / ln * seg
        return C, seg / ln

    def strike_point(self) -> NDArray[np.float64]:
        """``C + r u``: the body surface facing the left camera at the arc-length midpoint."""
        C, t = self.midpoint_and_tangent()
        w = -C
        u = w - (w @ t) * t
        return C + self.radius_mm * u / np.linalg.norm(u)

    def tables(self, normals: NDArray[np.float64]):
        """(larva row, segment rows); `normals` (n, 3) are the leaf normals under the vertices."""
        p = self.points
        arc = self.arc
        seg = np.zeros((len(p) - 1, _k.S_N))
        d = np.diff(p, axis=0)
        ln = np.linalg.norm(d, axis=1)
        t = d / ln[:, None]
        nm = 0.5 * (normals[:-1] + normals[1:])
        nd = nm - np.sum(nm * t, axis=1, keepdims=True) * t
        nd /= np.linalg.norm(nd, axis=1, keepdims=True)
        seg[:, _k.S_P0:_k.S_P0 + 3] = p[:-1]
        seg[:, _k.S_P1:_k.S_P1 + 3] = p[1:]
        seg[:, _k.S_S0] = arc[:-1]
        seg[:, _k.S_ND:_k.S_ND + 3] = nd
        seg[:, _k.S_LEN] = ln
        for c0 in range(0, len(seg), _k.CHUNK):
            q = p[c0:min(c0 + _k.CHUNK, len(seg)) + 1]
            cc = 0.5 * (q.min(axis=0) + q.max(axis=0))
            seg[c0, _k.S_CS:_k.S_CS + 3] = cc
            seg[c0, _k.S_CR] = np.linalg.norm(q - cc, axis=1).max() + self.radius_mm
        row = np.zeros(_k.V_N)
        row[_k.V_R] = self.radius_mm
        bc = p.mean(axis=0)
        row[_k.V_BS:_k.V_BS + 3] = bc
        row[_k.V_BSR] = np.linalg.norm(p - bc, axis=1).max()
        row[_k.V_ALB:_k.V_ALB + 3] = self.albedo
        row[_k.V_SEED] = self.seed
        row[_k.V_SEGL] = self.length_mm / 13.0
        row[_k.V_TEX] = self.texture
        row[_k.V_SPEC] = self.specular
        row[_k.V_LEN] = arc[-1]
        row[_k.V_BAND] = 0.25
        return row, seg


def centreline_uv(rng: np.random.Generator, length_mm: float, mid_uv, heading_rad: float, *,
                  curl_rad: float | None = None, n: int | None = None) -> NDArray[np.float64]:
    """A smooth planar curve of `length_mm` whose arc-length midpoint is `mid_uv`, ``(n, 2)``."""
    if n is None:
        n = int(np.clip(round(length_mm / 0.5), 24, 80)) // 2 * 2 + 1
    s = np.linspace(0.0, length_mm, n)
    if curl_rad is not None:
        kappa = np.full(n, curl_rad / length_mm)
    else:
        k0 = rng.normal(0.0, 0.5 / length_mm)
        k1 = rng.normal(0.0, 0.9 / length_mm)
        ph = rng.uniform(0, 2 * np.pi)
        kappa = k0 + k1 * np.sin(2 * np.pi * s / length_mm + ph)
    ds = s[1] - s[0]
    head = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    head += heading_rad - head[n // 2]
    step = np.column_stack([np.cos(head), np.sin(head)])
    pts = np.vstack([[0.0, 0.0], np.cumsum(0.5 * (step[1:] + step[:-1]) * ds, axis=0)])
    return pts - pts[n // 2] + np.asarray(mid_uv, float)
