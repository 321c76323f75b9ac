"""`make_scene`: one seeded synthetic stereo pair with exact ground truth."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from ..types import StereoCalibration
from . import _kernels as _k
from .layout import Layout
from .presets import PRESETS, SceneConfig
from .render import CameraResponse, PackedScene, expose, render_view
from .rig import check_roi, default_calibration, project, roi_calibration

ACROSS_EDGE_MIN_FRACTION = 0.1   # share of the centreline off its leaf (or over a hole) for `across_leaf_edge`
OCCLUDED_MAX_VISIBLE = 0.9       # visible / unoccluded pixels below this: `occluded`
OVERLAP_GAP_MM = 0.3             # centrelines closer than r1 + r2 + this: `overlapping`


@dataclass
class Scene:
    """A rendered stereo pair and its ground truth.

    Attributes
    ----------
    left, right : (H, W) ndarray of uint8, or (H, W, 3) BGR in colour mode
    left_instances, right_instances : (H, W) ndarray of uint16
        0 background, k = larva k; only pixels where larva k is the visible surface.
    calib : StereoCalibration
        Of these images (ROI-shifted principal points when rendered with an ROI).
    gt : dict
        The ``gt.json`` schema of INTERFACES.md.
    """

    left: NDArray
    right: NDArray
    left_instances: NDArray[np.uint16]
    right_instances: NDArray[np.uint16]
    calib: StereoCalibration
    gt: dict
    config: SceneConfig = field(repr=False, default=None)
    packed: PackedScene = field(repr=False, default=None)
    stats: dict = field(default_factory=dict, repr=False)


def make_scene(config: SceneConfig = PRESETS["default"], *, calib: StereoCalibration | None = None,
               roi=None, rng: np.random.Generator | int | None = None, n_larvae: int | None = None,
               right: bool = True) -> Scene:
    """Generate and render one stereo scene.

    Parameters
    ----------
    config : SceneConfig
        A preset (``PRESETS[name]``) or a modified copy (``dataclasses.replace``).
    calib : StereoCalibration, optional
        The full-sensor rig; default `default_calibration()`.
    roi : (x, y, w, h), optional
        Render only this window of the sensor (principal points shift).
    rng : Generator or int or None
        Seed; an int is recorded as ``gt["seed"]``.
    n_larvae : int, optional
        Force the number of larvae (default: drawn, ~1 scene in 10 empty).
    right : bool
        Render the right view; False leaves ``right`` and ``right_instances``
        None (monocular benchmarks). The left view and the ground truth do
        not depend on it.

    Returns
    -------
    Scene
    """
    if not isinstance(config, SceneConfig):
        raise TypeError(f"`config` must be a SceneConfig, got {type(config).__name__}")
    if n_larvae is not None and (int(n_larvae) != n_larvae or n_larvae < 0 or n_larvae > 50):
        raise ValueError(f"`n_larvae` must be an integer in 0..50, got {n_larvae}")
    seed = int(rng) if isinstance(rng, (int, np.integer)) else None
    rng = np.random.default_rng(rng)
    full = default_calibration() if calib is None else calib
    if not isinstance(full, StereoCalibration):
        raise TypeError(f"`calib` must be a StereoCalibration, got {type(full).__name__}")
    roi = check_roi(roi, full.image_size_wh)
    cal = roi_calibration(full, roi) if roi is not None else full
    s_layout, s_marker, s_left, s_right, s_resp = rng.integers(0, 2**63 - 1, size=5)

    lay = Layout(config, cal, np.random.default_rng(s_layout))
    lay.make_leaves()
    lay.make_distractors()
    lay.make_larvae(n_larvae)
    lay.make_soil_and_light()
    if config.n_markers:
        lay.make_markers(int(config.n_markers), np.random.default_rng(s_marker))
    ps = lay.pack()

    nch = 3 if config.color else 1
    rl = render_view(ps, cal, "left", nch=nch, supersample=config.supersample)
    rr = render_view(ps, cal, "right", nch=nch, supersample=config.supersample) if right else None
    rresp = np.random.default_rng(s_resp)
    g = config.gain_jitter
    resp_l = CameraResponse(1.0 + rresp.uniform(-g, g) / 2, rresp.uniform(-1, 1) * config.offset_jitter_dn / 2)
    resp_r = CameraResponse(1.0 + rresp.uniform(-g, g) / 2, rresp.uniform(-1, 1) * config.offset_jitter_dn / 2)
    off = (roi[0], roi[1]) if roi is not None else (0, 0)
    left = expose(rl.radiance, config, resp_l, np.random.default_rng(s_left),
                  principal_point_xy=(full.left.cx, full.left.cy), sensor_size_wh=full.image_size_wh,
                  roi_offset_xy=off)
    right_img = None if rr is None else expose(
        rr.radiance, config, resp_r, np.random.default_rng(s_right),
        principal_point_xy=(full.right.cx, full.right.cy), sensor_size_wh=full.image_size_wh, roi_offset_xy=off)
    gt = _ground_truth(lay, cal, rl.instances, rl.cover_px, config, seed)
    stats = {"edge_px_left": rl.edge_px, "edge_px_right": None if rr is None else rr.edge_px,
             "n_leaves": len(lay.leaves),
             "cases": [lv.case for lv in lay.larvae], "cover_px": rl.cover_px.tolist()}
    return Scene(left, right_img, rl.instances, None if rr is None else rr.instances, cal, gt, config, ps, stats)


def _ground_truth(lay: Layout, cal: StereoCalibration, inst: NDArray, cover: NDArray, config, seed) -> dict:
    W, H = cal.image_size_wh
    counts = np.bincount(inst.ravel(), minlength=len(lay.larvae) + 1)
    larvae = []
    for k, lv in enumerate(lay.larvae):
        C, _t = lv.midpoint_and_tangent()
        sp = lv.strike_point()
        lpx = project(sp, cal, "left")[0]
        rpx = project(sp, cal, "right")[0]
        flags = []
        vis = int(counts[k + 1])
        if cover[k] > 0 and vis < OCCLUDED_MAX_VISIBLE * cover[k]:
            flags.append("occluded")
        for j, o in enumerate(lay.larvae):
            if j != k:
                d = np.min(np.linalg.norm(lv.points[:, None, :] - o.points[None, :, :], axis=2))
                if d < lv.radius_mm + o.radius_mm + OVERLAP_GAP_MM:
                    flags.append("overlapping")
                    break
        if lv.curled:
            flags.append("curled")
        xy = project(lv.points, cal, "left")
        hw = lv.radius_mm * cal.left.fx / lv.points[:, 2]
        if not lay.in_image(xy, hw).all():
            flags.append("truncated")
        lf = lay.leaves[lv.leaf_index]
        if lf.inside(lv.uv[:, 0], lv.uv[:, 1]).mean() <= 1.0 - ACROSS_EDGE_MIN_FRACTION:
            flags.append("across_leaf_edge")
        larvae.append({
            "id": k + 1,
            "strike_point_mm": [round(float(v), 6) for v in sp],
            "centreline_mid_mm": [round(float(v), 6) for v in C],
            "radius_mm": round(float(lv.radius_mm), 6),
            "length_mm": round(float(lv.length_mm), 6),
            "left_px": [round(float(v), 6) for v in lpx],
            "right_px": [round(float(v), 6) for v in rpx],
            "body_width_px": round(float(2 * lv.radius_mm * cal.left.fx / sp[2]), 6),
            "visible_px": vis,
            "flags": flags,
        })
    gt = {"larvae": larvae, "distractors": lay.distractors, "difficulty": config.name, "seed": seed}
    if lay.markers:
        gt["markers"] = []
        for mk in lay.markers:
            c = mk[0:3]
            gt["markers"].append({"centre_mm": [round(float(v), 6) for v in c],
                                  "radius_mm": round(float(mk[_k.M_RIN]), 6),
                                  "left_px": [round(float(v), 6) for v in project(c, cal, "left")[0]],
                                  "right_px": [round(float(v), 6) for v in project(c, cal, "right")[0]]})
    return gt
