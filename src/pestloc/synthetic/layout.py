"""Random scene layout: leaves, holes, distractors, larvae and their hard cases, soil, light."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..types import StereoCalibration
from . import _kernels as _k
from .geometry import BGR, GREY, Larva, Leaf, centreline_uv, leaf_frame
from .render import PackedScene
from .rig import dist12, project, ray_grid


class Layout:
    """Builds one scene's objects; `pack()` gives the kernel tables."""

    def __init__(self, cfg, calib: StereoCalibration, rng: np.random.Generator):
        self.cfg = cfg
        self.calib = calib
        self.rng = rng
        self.colors = BGR if cfg.color else GREY
        self.leaves: list[Leaf] = []
        self.larvae: list[Larva] = []
        self.distractors: list[dict] = []
        self.markers: list[NDArray] = []
        self.boards: list[NDArray] = []
        W, H = calib.image_size_wh
        self.W, self.H = W, H
        g = ray_grid(calib.left, (W, H))
        self.xn_range = (float(g[..., 0].min()), float(g[..., 0].max()))
        self.yn_range = (float(g[..., 1].min()), float(g[..., 1].max()))
        self.soil = np.zeros(_k.G_N)
        self.k12 = dist12(calib.left)
        self.light = np.zeros(_k.LT_N)

    # ------------------------------------------------------------ queries
    def pixel_ray(self, xy) -> NDArray[np.float64]:
        """Unit ray (left frame) through a left-image pixel, by the true distortion model."""
        cam = self.calib.left
        yd = (float(xy[1]) - cam.cy) / cam.fy
        xd = (float(xy[0]) - cam.cx - cam.K[0, 1] * yd) / cam.fx
        x, y = _k._undistort(xd, yd, self.k12)
        d = np.array([x, y, 1.0])
        return d / np.linalg.norm(d)

    def top_leaf(self, d, exclude=()):
        """Nearest leaf hit along the left-camera ray `d`: (index, t, u, v) or None."""
        best = None
        for i, lf in enumerate(self.leaves):
            if i in exclude:
                continue
            dec = lf.decal_table()
            t, u, v = _k._leaf_hit(lf.row(), dec, 0, dec.shape[0], 0.0, 0.0, 0.0, d[0], d[1], d[2], 1e-6, 1e30)
            if t > 0 and (best is None or t < best[1]):
                best = (i, t, u, v)
        return best

    def random_pixel(self, margin_px: float = 0.0):
        m = min(margin_px, 0.45 * min(self.W, self.H))
        return np.array([self.rng.uniform(m, self.W - 1 - m), self.rng.uniform(m, self.H - 1 - m)])

    def in_image(self, xy, margin_px=0.0) -> NDArray[np.bool_]:
        xy = np.atleast_2d(xy)
        m = np.broadcast_to(margin_px, (xy.shape[0],))
        return ((xy[:, 0] >= -0.5 + m) & (xy[:, 0] <= self.W - 0.5 - m)
                & (xy[:, 1] >= -0.5 + m) & (xy[:, 1] <= self.H - 0.5 - m))

    # ------------------------------------------------------------- leaves
    def add_leaf(self, centre, normal, *, radius_mm=None, curvature=None, heading=None) -> int:
        cfg, rng = self.cfg, self.rng
        R = rng.uniform(*cfg.leaf_radius_mm) if radius_mm is None else radius_mm
        axes = (R, R * rng.uniform(0.6, 0.9))
        if curvature is None:
            curvature = (rng.uniform(-1, 1) * 0.11 / R, rng.uniform(-1, 1) * 0.11 / R, rng.uniform(-1, 1) * 0.03 / R)
        h = rng.normal(0, 1, 2 * _k.L_NH) * np.repeat(0.09 / np.arange(1, _k.L_NH + 1), 2)
        h *= min(1.0, 0.55 / np.abs(h).sum())
        alb = np.array(self.colors["leaf"]) * (cfg.leaf_albedo / 0.62) * rng.uniform(0.9, 1.1)
        leaf = Leaf(np.asarray(centre, float), leaf_frame(normal, rng.uniform(0, 2 * np.pi) if heading is None
                                                          else heading),
                    tuple(curvature), axes, h, tuple(alb), cfg.leaf_texture, int(rng.integers(1, 2**30)),
                    rng.uniform(14, 24), np.radians(rng.uniform(45, 65)), cfg.specular_leaf)
        self.leaves.append(leaf)
        return len(self.leaves) - 1

    def random_normal(self, max_tilt_deg):
        tilt = np.radians(self.rng.uniform(0, max_tilt_deg))
        az = self.rng.uniform(0, 2 * np.pi)
        return np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), -np.cos(tilt)])

    def make_leaves(self):
        cfg, rng = self.cfg, self.rng
        z0, z1 = cfg.depth_range_mm
        zm = 0.5 * (z0 + z1)
        Rm = float(np.mean(cfg.leaf_radius_mm))
        e = 0.6 * Rm / zm
        ex = e + abs(self.calib.T[0]) / z0
        ey = e + abs(self.calib.T[1]) / z0
        xa, xb = self.xn_range[0] - ex, self.xn_range[1] + ex
        ya, yb = self.yn_range[0] - ey, self.yn_range[1] + ey
        area = (xb - xa) * (yb - ya) * zm * zm
        n = int(np.clip(rng.poisson(cfg.leaf_coverage * area / (np.pi * Rm * Rm * 0.8)), 2, 40))
        tilt = max(cfg.max_slope_deg - 12.0, 0.0)
        for _ in range(n):
            z = rng.uniform(z0, z1)
            c = np.array([rng.uniform(xa, xb) * z, rng.uniform(ya, yb) * z, z])
            i = self.add_leaf(c, self.random_normal(tilt))
            lf = self.leaves[i]
            for _h in range(rng.poisson(cfg.holes_per_leaf)):
                uv = self._uv_inside(lf, 0.85)
                r = rng.uniform(1.5, 7.0)
                if rng.uniform() < 0.4:  # an irregular hole of a few discs
                    for _j in range(rng.integers(2, 5)):
                        o = uv + rng.normal(0, r * 0.6, 2)
                        lf.decals.append([0, o[0], o[1], o[0], o[1], r * rng.uniform(0.4, 0.8), 0, 0])
                else:
                    lf.decals.append([0, uv[0], uv[1], uv[0], uv[1], r, 0, 0])

    def _uv_inside(self, lf: Leaf, scale: float):
        th = self.rng.uniform(0, 2 * np.pi)
        return lf.outline_uv(np.array([th]))[0] * scale * np.sqrt(self.rng.uniform())

    # --------------------------------------------------------- distractors
    def visible_leaf_point(self, margin_px=20.0, tries=40):
        for _ in range(tries):
            xy = self.random_pixel(margin_px)
            hit = self.top_leaf(self.pixel_ray(xy))
            if hit is not None:
                return hit
        return None

    def add_decal_distractor(self, kind: str):
        rng = self.rng
        hit = self.visible_leaf_point()
        if hit is None:
            return
        i, _t, u, v = hit
        lf = self.leaves[i]
        ang = rng.uniform(0, 2 * np.pi)
        dirv = np.array([np.cos(ang), np.sin(ang)])
        rows = []
        if kind == "larva_shaped_hole":
            L = rng.uniform(*self.cfg.body_length_mm)
            hw = rng.uniform(*self.cfg.body_width_mm) / 2
            a, b = np.array([u, v]) - dirv * (L / 2 - hw), np.array([u, v]) + dirv * (L / 2 - hw)
            bend = rng.normal(0, 0.25)
            m = 0.5 * (a + b) + np.array([-dirv[1], dirv[0]]) * bend * L * 0.25
            rows = [[0, *a, *m, hw, 0, 0], [0, *m, *b, hw, 0, 0]]
        elif kind == "dark_vein":
            L = rng.uniform(12, 35)
            hw = rng.uniform(0.6, 1.5)
            a, b = np.array([u, v]) - dirv * L / 2, np.array([u, v]) + dirv * L / 2
            rows = [[1, *a, *b, hw, 0.35, rng.uniform(0.45, 0.7)]]
        elif kind == "frass":
            for _ in range(rng.integers(3, 9)):
                o = np.array([u, v]) + rng.normal(0, 2.5, 2)
                e = o + rng.normal(0, 0.5, 2)
                rows.append([1, *o, *e, rng.uniform(0.4, 0.9), 0.15, rng.uniform(0.6, 0.85)])
        elif kind == "shadow":
            L = rng.uniform(15, 40)
            hw = rng.uniform(1.2, 3.0)
            a, b = np.array([u, v]) - dirv * L / 2, np.array([u, v]) + dirv * L / 2
            rows = [[2, *a, *b, hw, rng.uniform(0.6, 1.4), rng.uniform(0.5, 0.75)]]
        lf.decals.extend(rows)
        pts = []
        for r in rows:
            for s in np.linspace(0, 1, 5):
                c = np.array(r[1:3]) * (1 - s) + np.array(r[3:5]) * s
                for a2 in np.linspace(0, 2 * np.pi, 8, endpoint=False):
                    q = c + r[5] * np.array([np.cos(a2), np.sin(a2)])
                    pts.append(q)
        pts = np.array(pts)
        xy = project(lf.point(pts[:, 0], pts[:, 1]), self.calib, "left")
        bb = self._clip_bbox(xy)
        if bb is not None:
            self.distractors.append({"kind": kind, "bbox_px": bb})

    def _clip_bbox(self, xy):
        x0 = max(int(np.floor(xy[:, 0].min() + 0.5)), 0)
        y0 = max(int(np.floor(xy[:, 1].min() + 0.5)), 0)
        x1 = min(int(np.floor(xy[:, 0].max() + 0.5)), self.W - 1)
        y1 = min(int(np.floor(xy[:, 1].max() + 0.5)), self.H - 1)
        if x1 < x0 or y1 < y0:
            return None
        return [x0, y0, x1 - x0 + 1, y1 - y0 + 1]

    def make_distractors(self):
        cfg, rng = self.cfg, self.rng
        for kind, mean in (("larva_shaped_hole", cfg.n_feeding_holes), ("dark_vein", cfg.n_dark_veins),
                           ("frass", cfg.n_frass), ("shadow", cfg.n_shadows)):
            for _ in range(rng.poisson(mean)):
                self.add_decal_distractor(kind)

    # -------------------------------------------------------------- larvae
    def _lift(self, lf: Leaf, uv, r, bump=None):
        n = lf.normal(uv[:, 0], uv[:, 1])
        h = r + (0.0 if bump is None else bump)
        return lf.point(uv[:, 0], uv[:, 1]) + n * np.reshape(h, (-1, 1)), n

    def _make_larva(self, leaf_index, mid_uv, heading, r, L, *, curl=None, bump_from=None, case="normal"):
        rng = self.rng
        lf = self.leaves[leaf_index]
        Lc = L - 2 * r
        uv = centreline_uv(rng, Lc, mid_uv, heading, curl_rad=curl)
        bump = None
        if bump_from is not None:
            other = self.larvae[bump_from]
            d = np.min(np.linalg.norm(uv[:, None, :] - other.uv[None, :, :], axis=2), axis=1)
            bump = (2 * other.radius_mm + 0.15) * np.exp(-0.6 * (d / (other.radius_mm + r)) ** 2)
        pts, _n = self._lift(lf, uv, r, bump)
        alb = np.array(self.colors["larva"]) * (self.cfg.larva_albedo / 0.27) * rng.uniform(0.85, 1.15)
        return Larva(pts, r, tuple(alb), int(rng.integers(1, 2**30)), self.cfg.larva_texture,
                     self.cfg.specular_larva, leaf_index, uv, curled=curl is not None, case=case)

    def _body_size(self):
        rng, cfg = self.rng, self.cfg
        t = rng.uniform()
        w0, w1 = cfg.body_width_mm
        l0, l1 = cfg.body_length_mm
        width = np.clip(w0 + (w1 - w0) * np.clip(t + rng.normal(0, 0.12), 0, 1), w0, w1)
        length = np.clip(l0 + (l1 - l0) * np.clip(t + rng.normal(0, 0.12), 0, 1), l0, l1)
        return width / 2, max(length, width * 3)

    def _ok(self, lv: Larva, *, allow_truncated=False, partner=None) -> bool:
        z0, z1 = self.cfg.depth_range_mm
        sp = lv.strike_point()
        if not z0 <= sp[2] <= z1:
            return False
        xy = project(lv.points, self.calib, "left")
        hw = lv.radius_mm * self.calib.left.fx / lv.points[:, 2]
        if not self.in_image(project(sp, self.calib, "left"), 2.0)[0]:
            return False
        if not allow_truncated and not self.in_image(xy, hw + 2.0).all():
            return False
        # usable for stereo: the strike point (and, unless truncated, the body) in the right image too
        xyr = project(lv.points, self.calib, "right")
        if not self.in_image(project(sp, self.calib, "right"), 2.0)[0]:
            return False
        if not allow_truncated and not self.in_image(xyr, hw + 2.0).all():
            return False
        for j, o in enumerate(self.larvae):
            if j == partner:
                continue
            d = np.min(np.linalg.norm(lv.points[:, None, :] - o.points[None, :, :], axis=2))
            if d < lv.radius_mm + o.radius_mm + 1.0:
                return False
        return True

    def add_larva(self, case: str, tries: int = 60) -> bool:
        rng = self.rng
        r, L = self._body_size()
        for attempt in range(tries):
            curl = None
            partner = None
            if case == "overlapping" and self.larvae:
                partner = int(rng.integers(len(self.larvae)))
                A = self.larvae[partner]
                if A.curled:
                    partner = None
            if case == "overlapping" and partner is not None:
                A = self.larvae[partner]
                n = len(A.uv)
                j = int(rng.uniform(0.25, 0.75) * (n - 1))
                tA = A.uv[min(j + 1, n - 1)] - A.uv[max(j - 1, 0)]
                hA = np.arctan2(tA[1], tA[0])
                heading = hA + rng.choice([-1, 1]) * np.radians(rng.uniform(35, 90))
                off = rng.uniform(-0.3, 0.3) * (L - 2 * r)
                mid = A.uv[j] - off * np.array([np.cos(heading), np.sin(heading)])
                lv = self._make_larva(A.leaf_index, mid, heading, r, L, bump_from=partner, case=case)
                if self._ok(lv, allow_truncated=True, partner=partner):
                    self.larvae.append(lv)
                    return True
                continue
            if case == "across_leaf_edge":
                lv = self._try_across(r, L, made_leaf=attempt >= tries // 3)
                if lv is None:
                    continue
                self.larvae.append(lv)
                return True
            truncated = case == "truncated"
            if truncated:
                side = rng.integers(4)
                f = self.calib.left.fx
                dpx = rng.uniform(0.1, 0.4) * L * f / np.mean(self.cfg.depth_range_mm)
                xy = self.random_pixel(10.0)
                if side == 0:
                    xy[0] = dpx
                elif side == 1:
                    xy[0] = self.W - 1 - dpx
                elif side == 2:
                    xy[1] = dpx
                else:
                    xy[1] = self.H - 1 - dpx
                xy = np.clip(xy, 3, [self.W - 4, self.H - 4])
            else:
                xy = self.random_pixel(0.3 * L * self.calib.left.fx / self.cfg.depth_range_mm[1])
            hit = self.top_leaf(self.pixel_ray(xy))
            if hit is None:
                continue
            i, _t, u, v = hit
            if case == "curled":
                curl = rng.choice([-1, 1]) * min(np.radians(rng.uniform(290, 340)), (L - 2 * r) / (1.25 * r))
                if abs(curl) < np.radians(270):
                    continue
            heading = rng.uniform(0, 2 * np.pi)
            lv = self._make_larva(i, (u, v), heading, r, L, curl=curl, case=case)
            if not self._ok(lv, allow_truncated=truncated):
                continue
            if truncated:
                hw = lv.radius_mm * self.calib.left.fx / lv.points[:, 2]
                if self.in_image(project(lv.points, self.calib, "left"), -hw).all():
                    continue
            self.larvae.append(lv)
            if case == "under_leaf":
                self._cover(lv)
            return True
        return False

    def _try_across(self, r, L, made_leaf: bool):
        rng = self.rng
        hit = self.visible_leaf_point(margin_px=10.0, tries=5)
        if hit is None:
            return None
        i, _t, u, v = hit
        lf = self.leaves[i]
        n_before = len(self.leaves)
        if made_leaf:
            # no usable edge in view: lay a smaller leaf just above this one, its edge here
            i = self._edge_leaf(lf, u, v, r)
            lf = self.leaves[i]
            u, v = lf.outline_uv(np.array([0.0]))[0]
        elif _k._outline_sd(lf.row(), u, v) > 0.5 * L:
            return None  # too far from this leaf's edge
        th = np.arctan2(v / lf.axes_mm[1], u / lf.axes_mm[0])
        edge = lf.outline_uv(np.array([th]))[0]
        outward = np.array([np.cos(th) / lf.axes_mm[0], np.sin(th) / lf.axes_mm[1]])
        outward /= np.linalg.norm(outward)
        mid = edge - outward * rng.uniform(0.0, 0.2) * L
        heading = np.arctan2(outward[1], outward[0]) + np.radians(rng.uniform(-30, 30))
        lv = self._make_larva(i, mid, heading, r, L, case="across_leaf_edge")
        top = self.top_leaf(self.pixel_ray(project(lv.strike_point(), self.calib, "left")[0]))
        if top is None or top[0] != i or not self._ok(lv) or lf.inside(lv.uv[:, 0], lv.uv[:, 1]).mean() > 0.75:
            del self.leaves[n_before:]
            return None
        return lv

    def _edge_leaf(self, lf: Leaf, u, v, r) -> int:
        """A leaf parallel to `lf` at (u, v), a few mm above it, whose outline passes there."""
        rng = self.rng
        n = lf.normal([u], [v])[0]
        P = lf.point([u], [v])[0] + n * rng.uniform(2 * r + 2.0, 2 * r + 8.0)
        R = rng.uniform(40, 90)
        i = self.add_leaf(P, n, radius_mm=R, curvature=(0.0, 0.0, 0.0), heading=rng.uniform(0, 2 * np.pi))
        new = self.leaves[i]
        new.centre = P - new.outline_factor(np.array([0.0]))[0] * new.axes_mm[0] * new.frame[0]
        return i

    def _cover(self, lv: Larva):
        rng = self.rng
        lf = self.leaves[lv.leaf_index]
        C, t = lv.midpoint_and_tangent()
        j = len(lv.uv) // 2
        n = lf.normal(lv.uv[j:j + 1, 0], lv.uv[j:j + 1, 1])[0]
        base = lf.point(lv.uv[j:j + 1, 0], lv.uv[j:j + 1, 1])[0]
        t = t - (t @ n) * n
        t /= np.linalg.norm(t)
        Rc = rng.uniform(30, 60)
        gap = 2 * lv.radius_mm + rng.uniform(2.0, 8.0)
        e1 = leaf_frame(n, 0.0)
        heading = np.arctan2(t @ e1[1], t @ e1[0])
        i = self.add_leaf(base, n, radius_mm=Rc, curvature=(0.0, 0.0, 0.0), heading=heading)
        cov = self.leaves[i]
        edge = cov.outline_factor(np.array([np.pi]))[0] * cov.axes_mm[0]
        delta = rng.uniform(-0.05, 0.3) * lv.centreline_length_mm
        cov.centre = base + gap * n + (edge + delta) * cov.frame[0]
        cov.curvature = (rng.uniform(-1, 1) * 0.05 / Rc, rng.uniform(-1, 1) * 0.05 / Rc, 0.0)

    def make_larvae(self, n_larvae: int | None):
        cfg, rng = self.cfg, self.rng
        if n_larvae is None:
            n_larvae = 0 if (rng.uniform() < cfg.p_empty or cfg.max_larvae == 0) else int(
                rng.integers(1, cfg.max_larvae + 1))
        cases = ["overlapping", "curled", "under_leaf", "truncated", "across_leaf_edge"]
        rates = np.array([cfg.p_overlap, cfg.p_curled, cfg.p_under_leaf, cfg.p_truncated, cfg.p_across_edge])
        for _ in range(n_larvae):
            u = rng.uniform()
            c = np.searchsorted(np.cumsum(rates), u, side="right")
            case = cases[c] if c < len(cases) else "normal"
            if case == "overlapping" and not self.larvae:
                case = "normal"
            if not self.add_larva(case) and case != "normal":
                self.add_larva("normal")

    # ---------------------------------------------------------- soil/light
    def make_soil_and_light(self):
        cfg, rng = self.cfg, self.rng
        z = cfg.depth_range_mm[1] + rng.uniform(*cfg.soil_gap_mm)
        self.soil[_k.G_P:_k.G_P + 3] = [0.0, 0.0, z]
        self.soil[_k.G_NRM:_k.G_NRM + 3] = self.random_normal(10.0)
        self.soil[_k.G_SEED] = rng.integers(1, 2**30)
        self.soil[_k.G_ALB:_k.G_ALB + 3] = np.array(self.colors["soil"]) * rng.uniform(0.8, 1.2)
        self.soil[_k.G_TEX] = 0.45
        a = np.radians(rng.uniform(*cfg.light_angle_deg))
        az = rng.uniform(0, 2 * np.pi)
        self.light[0:3] = [np.sin(a) * np.cos(az), np.sin(a) * np.sin(az), -np.cos(a)]
        self.light[_k.LT_TAN] = np.tan(np.radians(cfg.light_softness_deg))
        self.light[_k.LT_AMB] = cfg.ambient
        self.light[_k.LT_DIF] = 1.0 - cfg.ambient
        self.light[_k.LT_SHADOWS] = 1.0 if cfg.shadows else 0.0
        self.light[_k.LT_SHIN_V] = 30.0
        self.light[_k.LT_SHIN_L] = 60.0
        self.light[_k.LT_WHITE] = 0.85
        self.light[_k.LT_BLACK] = 0.06

    # -------------------------------------------------------------- markers
    def make_markers(self, n: int, rng: np.random.Generator):
        placed = []
        for _ in range(n * 20):
            if len(placed) >= n:
                break
            xy = np.array([rng.uniform(30, self.W - 31), rng.uniform(30, self.H - 31)])
            d = self.pixel_ray(xy)
            hit = self.top_leaf(d)
            t = hit[1] if hit is not None else self.cfg.depth_range_mm[1] / d[2]
            r_in = rng.uniform(*self.cfg.marker_radius_mm)
            r_out = 2.5 * r_in
            c = d * (t - 3.0 - r_out * 0.5)
            rpx = r_out * self.calib.left.fx / c[2]
            if rpx > 0.4 * min(self.W, self.H) or any(np.hypot(*(xy - q)) < rq + rpx + 4 for q, rq in placed):
                continue
            row = np.zeros(_k.M_N)
            row[0:3] = c
            row[3:6] = -d
            row[_k.M_RIN] = r_in
            row[_k.M_ROUT] = r_out
            row[_k.M_VIN] = 0.95
            row[_k.M_VOUT] = 0.02
            self.markers.append(row)
            placed.append((xy, rpx))

    # ----------------------------------------------------------------- pack
    def pack(self) -> PackedScene:
        # front leaves first: the slab test then culls most leaves behind the first hit
        order = np.argsort([lf.centre[2] for lf in self.leaves], kind="stable")
        leaves = np.array([self.leaves[i].row() for i in order]).reshape(-1, _k.L_N)
        decs = [self.leaves[i].decal_table() for i in order]
        dstart = np.concatenate([[0], np.cumsum([len(d) for d in decs])]).astype(np.int64)
        decals = np.vstack(decs) if decs else np.zeros((0, _k.D_N))
        rows, segs = [], []
        for lv in self.larvae:
            n = self.leaves[lv.leaf_index].normal(lv.uv[:, 0], lv.uv[:, 1])
            r, s = lv.tables(n)
            rows.append(r)
            segs.append(s)
        sstart = np.concatenate([[0], np.cumsum([len(s) for s in segs])]).astype(np.int64)
        return PackedScene(
            leaves=leaves, decals=decals.reshape(-1, _k.D_N).astype(float), dstart=dstart,
            larvae=np.array(rows, float).reshape(-1, _k.V_N),
            segs=(np.vstack(segs) if segs else np.zeros((0, _k.S_N))).astype(float), sstart=sstart,
            markers=np.array(self.markers, float).reshape(-1, _k.M_N),
            boards=np.array(self.boards, float).reshape(-1, _k.B_N),
            soil=self.soil.copy(), light=self.light.copy(),
            leaf_points=[self.leaves[i].sample_points() for i in order],
            larva_radius=np.array([lv.radius_mm for lv in self.larvae], float))
