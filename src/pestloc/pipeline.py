"""The locating pipeline: a stereo pair in, strike points in 3D out.

``Locator`` is built once per calibration (rectification maps, disparity
window, workspace) and reused for every pair::

    rectify (only what matching needs) -> segment -> 2D strike point
    -> constrained matching along the skeleton -> 3D arc-length midpoint
    -> depth correction (silhouette depth -> body surface) -> triangulate

No files, no printing: arrays in, dataclasses out (`Detections`);
`results.to_result_dict` turns them into the RESULT.json schema.

Depth correction
----------------
The correlation of a larva's region locks mostly onto its silhouette,
whose contour lies at the depth of the body's centreline, one body radius
behind the surface point facing the camera (the strike point). For each
target the radius is estimated from its own body width at the strike point
(``r = w_px * Z / (2 f)``), and the point is moved from the centreline
``C`` to ``C + r * u``, ``u`` pointing to the camera, orthogonal to the
body's 3D tangent (the definition of the strike point in INTERFACES.md).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from .end_checks import body_goes_on
from .errors import InputError
from .helper import default_workers
from .match_jobs import MatchJob, match_targets, strike_points
from .matching import MatchConfig, match_centroids
from .rectification import StereoRig
from .roi_matching import RoiMatcher
from .segmentation import Segmenter
from .segmentation import get as get_segmenter
from .segmentation.base import ScaleHint
from .strike import (StrikeConfig, end_cut_spans, end_width_ratios, midpoint_along, narrow_section_widths,
                     strike_point)
from .triangulation import project_points, triangulate
from .types import Instance, rigid_transform_problem

log = logging.getLogger(__name__)

BLOCKING_FLAGS = frozenset({"low_match", "outside_depth_range", "outside_workspace", "truncated",
                            "occluded", "too_small"})


# strike-point flags under which a mask's ends say nothing (no real tip, or one cut by the border)
_NO_END_TESTS = frozenset({"curled", "truncated", "too_small"})


@dataclass(frozen=True)
class LocatorConfig:
    depth_range_mm: tuple[float, float] = (400.0, 600.0)
    workspace_mm: tuple[float, float, float, float] | None = None  # XMIN XMAX YMIN YMAX; None: reference box
    workspace_size_mm: tuple[float, float] = (400.0, 260.0)          # default box, centred between the cameras
    z_tolerance_mm: float = 2.0
    spot_radius_mm: float = 1.4
    strike: StrikeConfig = field(default_factory=StrikeConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    window_margin_px: int = 4
    mask_template: bool = True              # mask-shaped templates (the body, not its shadow)
    mask_margin_px: int = 2
    core_fraction: float = 0.6              # template = body core: mask eroded by this share of the half-width
    along_weight: float = 1.0               # share of the along-body estimate in the strike point's disparity
    core_along_body: bool = True           # core match on the derivative along the body (drops lobes across it)
    core_depth_bias: float = 0.0            # core matches sit this many radii below the top surface
    along_min_score: float = 0.5            # min ZNCC of the along-body (derivative) matches
    whole_blend: bool = True                # blend the whole-mask match in by sin^2 of the body's angle to the rows
    min_matched_fraction: float = 0.65      # fewer matched path samples than this share: low_match
    cut_end_ratio: float = 1.0              # an end wider than this (share of the width) 0.15 widths in: occluded
    cut_edge_span: float = 0.75             # an end closed by a straight edge this long across the body: occluded
                                            # (0.95 and 0.7 before session 25; docs/pipeline.md)
    cut_end_on: str = "both"                # which mask's ends `_cut_end` tests where the edge refiner ran:
                                            # "unrefined" (the segmenter's), "refined", or "both"
    max_profile_rms_px: float = 0.7         # profile residuals above this RMS (not a body on a leaf): low_match
    max_refine_shift: float = 0.35          # 3D midpoint farther than this many body widths from the 2D one: keep 2D
    min_window_px: int = 15
    max_window_px: int = 81
    refine_3d: bool = True
    arc_length_3d: bool = True              # False: the 2D arc-length midpoint, the profile only for depth and slope
    local_blend: bool = True                # profile blend weights from each sample's local angle to the rows
    path_samples: int = 9
    path_inset_widths: float = 0.25         # path samples start this many body widths inside the tips
    profile_at_template_centre: bool = True  # a sample's disparity belongs where its template's body is
    profile_degree: int = 1                 # max degree of the disparity profile along the body
    profile_select: bool = True             # profile degree by leave-one-out error (see _fit_profile)
    whole_depth_model: bool = True          # whole-mask matches: composition model of their depth
    whole_surface_weight: float = 0.3       # weight of the body's top in a whole-mask match (_whole_offset_radii)
    profile_blend: bool = True              # blend silhouette matches into the profile by sin^2 (aperture)
    depth_correction: str = "radius"        # "radius" | "none"
    hole_check: bool = True
    hold_guessed_rings: bool | None = None  # a ring closed at a guess (flag `ring_guessed`) gets a lateral sigma
                                            # of its radius, so no shot: None for nir's masks only (measured:
                                            # docs/strike_point.md), True / False for every segmenter
    continuation_check: bool = False        # flag `occluded` where the body goes on past its mask's end
    max_body_length_mm: float | None = 40.0  # a longer body is flagged `too_long` and `occluded` (two larvae
                                            # under one mask); P. rapae's last instar is about 30 mm long,
                                            # the generator draws 15-35 mm; None: no limit
    max_narrow_section: float | None = None  # a mask narrower than 3/4 of its body width along this many body
                                            # widths of its path (away from the caps) is flagged
                                            # `narrow_section` and `occluded`: a thinner band (a shadow line,
                                            # a vein) joined to the body; None: no test (docs/pipeline.md)
    continuation_range: tuple[float, float] = (0.6, 2.0)   # end_checks.body_goes_on's score range
    centroid_search: bool = False           # segment the right image too; search near each pair's centroid disparity
    centroid_margin_px: float = 12.0        # half-width of that search (px of disparity)
    centroid_row_tolerance_px: float = 3.0  # a centroid pair's rows must agree this well
    centroid_fallback: bool = True          # a strike point too flat to match takes its pair's centroid disparity
    centroid_sigma_px: float = 1.0          # 1-sigma of a centroid disparity (the fallback's uncertainty)
    hole_depth_mm: float = 6.0              # a candidate this far behind its leaf is a hole
    row_search_px: int = 1
    drift_threshold_px: float = 0.5
    sigma_2d_px: float = 0.35               # 1-sigma of the 2D strike point (image plane)
    depth_model_sigma: float = 0.2          # 1-sigma of the surface-depth model, in body radii

    def __post_init__(self) -> None:
        if self.cut_end_on not in ("unrefined", "refined", "both"):
            raise ValueError(f"`cut_end_on` must be 'unrefined', 'refined' or 'both', got {self.cut_end_on!r}")
        if self.max_body_length_mm is not None and not self.max_body_length_mm > 0:
            raise ValueError(f"`max_body_length_mm` must be > 0 or None, got {self.max_body_length_mm}")
        if self.max_narrow_section is not None and not self.max_narrow_section > 0:
            raise ValueError(f"`max_narrow_section` must be > 0 or None, got {self.max_narrow_section}")
        z0, z1 = self.depth_range_mm
        if not (0 < z0 < z1 < math.inf):
            raise ValueError(f"`depth_range_mm` must satisfy 0 < min < max, got {self.depth_range_mm}")
        if self.workspace_mm is not None:
            x0, x1, y0, y1 = self.workspace_mm
            if not (x0 < x1 and y0 < y1):
                raise ValueError(f"`workspace_mm` must be XMIN < XMAX, YMIN < YMAX, got {self.workspace_mm}")
        if not (self.centroid_margin_px > 0 and self.centroid_sigma_px > 0):
            raise ValueError("`centroid_margin_px` and `centroid_sigma_px` must be > 0")
        if self.depth_correction not in ("radius", "none"):
            raise ValueError(f"depth_correction must be one of ['none', 'radius'], got {self.depth_correction!r}")
        if not 0 < self.z_tolerance_mm < math.inf:
            raise ValueError(f"`z_tolerance_mm` must be > 0, got {self.z_tolerance_mm}")
        lo, hi = self.continuation_range
        if not (0 < lo < hi):
            raise ValueError(f"`continuation_range` must satisfy 0 < lo < hi, got {self.continuation_range}")


@dataclass
class Target:
    """One located larva (see RESULT.json in INTERFACES.md)."""

    id: int
    instance: Instance
    left_px: NDArray | None = None
    right_px: NDArray | None = None
    left_rect_px: NDArray | None = None
    disparity_px: float | None = None
    xyz_mm: NDArray | None = None
    sigma_mm: NDArray | None = None
    xyz_robot_mm: NDArray | None = None
    body_width_px: float | None = None
    body_width_mm: float | None = None
    body_length_mm: float | None = None
    score: float = 1.0
    match_score: float | None = None
    fire: bool = False
    flags: list[str] = field(default_factory=list)
    path_xy: NDArray | None = None          # skeleton path in the original left image
    row_offset_px: float | None = None
    centroid_disparity_px: float | None = None  # disparity of the paired right-image instance's centroid
    wide_search: bool = False               # the search narrowed around it failed: matched over the full range


@dataclass
class Detections:
    image_size_wh: tuple[int, int]
    targets: list[Target]
    warnings: list[str]
    timings_ms: dict[str, float]
    rejected: list[Instance] = field(default_factory=list)  # candidates dropped as holes


class Locator:
    """Locate larvae in stereo pairs of one calibrated rig.

    Parameters
    ----------
    rig : StereoRig
    segmenter : str or Segmenter
        A registry name (``"nir"``, ``"hsv"``, ...) or an object with
        ``segment(image) -> list[Instance]``.
    config : LocatorConfig
    robot_from_camera : (4, 4) ndarray, optional
        Rigid transform (mm) from the left camera frame to the robot's.
    workers : int, optional
        Processes that find a frame's strike points (and cut-end tests) and
        match and triangulate its targets: 2 shares them with the helper
        process on a second core (`pestloc.helper`, `pestloc.match_jobs`;
        the same result), 1 keeps them in this one.
        Default: ``PESTLOC_WORKERS``, else 2 on a machine with two or more
        CPUs. (A `nir` segmenter has its own ``workers``.)
    """

    def __init__(self, rig: StereoRig, *, segmenter: str | Segmenter = "nir",
                 config: LocatorConfig = LocatorConfig(), robot_from_camera=None, workers: int | None = None) -> None:
        if workers is not None and not (isinstance(workers, (int, np.integer)) and workers >= 1):
            raise ValueError(f"`workers` must be a whole number >= 1, got {workers!r}")
        self.workers = default_workers() if workers is None else int(workers)
        self.rig = rig
        self.config = config
        if isinstance(segmenter, str):
            kwargs = {}
            if segmenter in ("nir", "nir-learned", "nir-thresholds", "maskrcnn"):
                kwargs["scale"] = ScaleHint(rig.calibration.left.fx, config.depth_range_mm)
            segmenter = get_segmenter(segmenter, **kwargs)
        self.segmenter = segmenter
        if config.hold_guessed_rings is None:       # measured per segmenter: on nir's masks such shots mostly
            from .segmentation.nir import NirSegmenter   # missed, on maskrcnn's they hit about as often as not
            self.hold_guessed_rings = isinstance(segmenter, NirSegmenter)   # (docs/strike_point.md)
        else:
            self.hold_guessed_rings = bool(config.hold_guessed_rings)
        self.disparity_range_px = rig.disparity_range_px(config.depth_range_mm)
        self.workspace_mm = config.workspace_mm or self._default_workspace()
        if robot_from_camera is not None:
            problem = rigid_transform_problem(robot_from_camera)
            if problem:
                raise ValueError(f"`robot_from_camera` {problem}")
            robot_from_camera = np.asarray(robot_from_camera, float)
        self.robot_from_camera = robot_from_camera
        self.matcher = RoiMatcher(rig, self.disparity_range_px, match_config=config.match,
                                  mask_margin_px=config.mask_margin_px)

    # -------------------------------------------------------------- helpers
    def _default_workspace(self) -> tuple[float, float, float, float]:
        c = self.rig.calibration
        centre = -c.R.T @ c.T / 2.0  # midway between the camera centres, left frame
        sx, sy = self.config.workspace_size_mm
        return (centre[0] - sx / 2, centre[0] + sx / 2, centre[1] - sy / 2, centre[1] + sy / 2)

    # ------------------------------------------------------------ matching
    def match_rect(self, left, right, pts_rect: NDArray, window_px: int, **kwargs):
        """Match rectified left points into the right image (see `RoiMatcher.match`)."""
        return self.matcher.match(left, right, pts_rect, window_px, **kwargs)

    # -------------------------------------------------------------- locate
    def locate(self, left: NDArray, right: NDArray, *, instances: list[Instance] | None = None,
               right_instances: list[Instance] | None = None) -> Detections:
        """Locate every larva of a stereo pair (original, distorted images).

        ``instances`` skips segmentation (e.g. ground-truth masks);
        ``right_instances`` (the right image's, segmented there when
        ``centroid_search`` is on and none are given) pairs each target with
        a right-image instance by centroid (`match_centroids`): its disparity
        narrows the template search to ``centroid_margin_px`` around it and
        is the fallback for a strike point too flat to match.
        """
        rig, cfg = self.rig, self.config
        for name, img in (("left image", left), ("right image", right)):
            if img is None or img.dtype != np.uint8 or not (img.ndim == 2 or img.ndim == 3 and img.shape[2] == 3):
                raise InputError(f"{name} must be an 8-bit grey or BGR image")
            rig.check_image(img, name)
        if left.shape != right.shape:
            raise InputError(f"left and right images differ: {left.shape} vs {right.shape}")
        timings = dict.fromkeys(("rectify", "segment", "strike", "match", "triangulate"), 0.0)
        t_start = time.perf_counter()
        grey_l = left if left.ndim == 2 else cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
        grey_r = right if right.ndim == 2 else cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)

        t = time.perf_counter()
        if instances is None:
            instances = self.segmenter.segment(left)
        timings["segment"] += _ms(t)

        if right_instances is None and cfg.centroid_search:
            t = time.perf_counter()
            right_instances = self.segmenter.segment(right)
            timings["segment"] += _ms(t)
        H, W = grey_l.shape
        instances = [c for c in (_clip_instance(i, H, W) for i in instances) if c is not None]
        t = time.perf_counter()
        d_centroid = (self._centroid_disparities(instances, [c for c in (_clip_instance(i, H, W)
                                                                          for i in right_instances) if c is not None])
                      if right_instances is not None else np.full(len(instances), np.nan))
        timings["match"] += _ms(t)
        targets: list[Target] = []
        rejected: list[Instance] = []
        row_offsets = []
        shared = _shared_pixels(instances)
        t = time.perf_counter()            # strike points and cut ends, on two processes where it pays
        strikes = strike_points(self, instances, H, W)
        timings["strike"] += _ms(t)
        for inst, d_c, sh, (sp, cut_end) in zip(instances, d_centroid, shared, strikes):
            tgt = Target(id=len(targets) + 1, instance=inst, score=float(inst.score))
            if np.isfinite(d_c):
                tgt.centroid_disparity_px = float(d_c)
            x0, y0 = inst.offset_xy
            tgt.flags.extend(sp.flags)
            if sh is not None:             # the mask shares pixels with another target's (crossing larvae
                tgt.flags.append("overlapping")  # split by `nir`, or overlapping masks of any segmenter)
            t = time.perf_counter()
            if "fragmented" in sp.flags:  # the mask is cut: the visible piece's middle is not the larva's
                tgt.flags.append("occluded")
            elif cut_end:
                tgt.flags.append("occluded")
            elif cfg.continuation_check and self._goes_on(grey_l, inst, sp):
                tgt.flags.append("occluded")       # the mask stops in the middle of the body
            if (cfg.max_narrow_section is not None and sp.path_xy is not None
                    and narrow_section_widths(inst.mask, sp.path_xy) >= cfg.max_narrow_section):
                tgt.flags.append("narrow_section")  # a thinner band runs on from the body: the path's middle
                if "occluded" not in tgt.flags:     # is not the larva's
                    tgt.flags.append("occluded")
            timings["strike"] += _ms(t)
            if not np.all(np.isfinite(sp.point_xy)):
                tgt.flags.append("no_strike_point")
                targets.append(tgt)
                continue
            if sh is not None and "occluded" not in tgt.flags:
                c, r = (int(round(v)) for v in sp.point_xy)
                if sh[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2].any():
                    tgt.flags.append("occluded")  # the strike point lies where the other body may be on top
            off = np.array([x0, y0], float)
            p2d = sp.point_xy + off
            tgt.body_width_px = float(sp.body_width_px)
            tgt.path_xy = sp.path_xy + off if sp.path_xy is not None and len(sp.path_xy) else None
            prep = self._match_prepare(tgt, grey_l, grey_r, p2d, timings)
            targets.append(MatchJob(tgt, prep, p2d, sp))
        # each target's matching and triangulation, on two processes where it pays (`match_jobs`)
        done = match_targets(self, [j for j in targets if isinstance(j, MatchJob)], grey_l, grey_r, timings)
        matched, targets = targets, []
        for item in matched:
            if isinstance(item, MatchJob):
                tgt, offsets = done.pop(0)
                row_offsets += offsets
                if tgt.xyz_mm is not None and "hole" in tgt.flags:
                    rejected.append(tgt.instance)
                    continue
                item = tgt
            item.id = len(targets) + 1
            targets.append(item)

        warnings = []
        if len(row_offsets) and float(np.median(np.abs(row_offsets))) > cfg.drift_threshold_px:
            warnings.append("calibration_drift")
        if len(targets) >= 2 and all(t.xyz_mm is None and "low_match" in t.flags for t in targets):
            warnings.append("no_match")   # not one body found in the right view inside the disparity range:
                                          # left and right swapped, or a depth range that misses the scene?
        total = _ms(t_start)
        timings["total"] = total
        return Detections(rig.image_size_wh, targets, warnings, {k: round(v, 3) for k, v in timings.items()},
                          rejected)

    def _centroid_disparities(self, left_inst: list[Instance], right_inst: list[Instance]) -> NDArray:
        """Disparity of each left instance's centroid pair in the right image (NaN: unpaired).

        Centroids of the mask pixels, rectified; pairs by `match_centroids`
        under the row and disparity constraints (along y for a vertical rig).
        """
        out = np.full(len(left_inst), np.nan)
        if not left_inst or not right_inst:
            return out
        rig = self.rig
        a = 1 if rig.vertical else 0

        def centres(insts, side):
            c = [np.argwhere(i.mask).mean(axis=0)[::-1] + i.offset_xy for i in insts]
            r = rig.rectify_points(np.array(c, float), side)
            return np.column_stack([rig.baseline_sign * r[:, a], r[:, 1 - a]])
        m = match_centroids(centres(left_inst, "left"), centres(right_inst, "right"), self.disparity_range_px,
                            row_tolerance_px=self.config.centroid_row_tolerance_px)
        return np.asarray(m.disparity_px, float)

    def _use_centroid(self, tgt: Target, reason: str) -> bool:
        """Whether a target whose strike point did not match (``reason``) falls back on its centroid pair."""
        return (self.config.centroid_fallback and tgt.centroid_disparity_px is not None
                and reason in ("low_texture", "flat_peak"))

    def _search_range(self, tgt: Target):
        """The narrowed disparity search of a target (None: the full range)."""
        d = tgt.centroid_disparity_px
        if d is None or tgt.wide_search:
            return None
        m = self.config.centroid_margin_px
        return (d - m, d + m)

    def _cut_end(self, mask, sp) -> bool:
        """An end of the body cut by a straight edge (a leaf edge lying over it), not rounded like a larva's.

        The midpoint of what is visible is then not the larva's. Two
        measures of the end (:mod:`pestloc.strike`): the width 0.15 widths
        inside the tip (``end_width_ratios`` > ``cut_end_ratio``: a square
        cut) and the span across the body of a straight edge closing the
        end (``end_cut_spans`` >= ``cut_edge_span``: a cut at any angle, whose
        width just inside the tip is small). Both thresholds are high
        because segmenter masks have blunter ends than true ones: of the 135
        ``nir`` targets on unflagged tuning larvae, 1 passes 0.95 (8 of 100
        passed 0.85) and 3 reach a span of 0.7 (masks that take in the
        shadow along one side). On the true masks of the 1405 unflagged
        larvae of the tune, report and lock seeds a span of 0.7 flags 7,
        each 1-9 % hidden under a leaf edge (the generator flags only < 90 %
        visible; docs/pipeline.md). Session 24's Mask R-CNN draws blunter
        ends still, so session 25 raised them from 0.95 and 0.7 to 1.0 and
        0.75 (a rule written first, checked on fresh seeds: `maskrcnn` 13
        more hits for 4 more misses, `nir` 2 more hits; docs/pipeline.md).
        Ends cut by the image border are ``truncated`` already.
        """
        cfg = self.config
        if sp.path_xy is None or len(sp.path_xy) < 3 or _NO_END_TESTS & set(sp.flags):
            return False
        if cfg.cut_end_ratio > 0:
            ratios = end_width_ratios(mask, sp.path_xy, sp.body_width_px)
            if np.isfinite(ratios).any() and np.nanmax(ratios) > cfg.cut_end_ratio:
                return True
        if cfg.cut_edge_span > 0:
            spans = end_cut_spans(mask, sp.path_xy, sp.body_width_px)
            if np.isfinite(spans).any() and np.nanmax(spans) >= cfg.cut_edge_span:
                return True
        return False

    def _has_cut_end(self, inst: Instance, sp, H: int, W: int) -> bool:
        """`_cut_end` on the mask and, where the edge refiner ran, on the mask the segmenter gave (`cut_end_on`).

        The refiner (trained on whole larvae, whose ends are round) rounds a
        cut end too, which hides the evidence `_cut_end` looks for: on the
        held-out seeds 1400-1509 (session 23) two of the five larvae whose
        refined masks put the strike point more than 1 mm off had been
        flagged on their unrefined masks (one cut short, one grown into a
        cast shadow) and were no longer. "both" (the default, chosen by a
        rule written before the run on the fresh seeds 1600-1709,
        docs/maskrcnn.md) flags what either mask's ends show; the unrefined
        mask is thinned again for it.
        """
        raw, on = inst.unrefined, self.config.cut_end_on
        if raw is None or on == "refined":
            return self._cut_end(inst.mask, sp)
        if on == "both" and self._cut_end(inst.mask, sp):
            return True
        sp_raw = strike_point(raw.mask, config=self.config.strike, touches_border=_touches_border(raw, H, W))
        return self._cut_end(raw.mask, sp_raw)

    def _goes_on(self, grey, inst, sp) -> bool:
        """The image shows the body going on past an end of its mask (:func:`pestloc.end_checks.body_goes_on`).

        Called only with `continuation_check` (off by default). Tuned on seeds 0-79 of
        `default` (`nir` and `maskrcnn` masks of the unflagged larvae located
        there): it flagged 7 of 90 `nir` targets, among them all 3 with a 3D
        error above 1 mm, and 3 of 102 `maskrcnn` targets, 2 of its 5; but it
        also flags 5 % of whole bodies (true masks) that end at a dark region,
        so it costs more shots than it saves (docs/pipeline.md).
        """
        if sp.path_xy is None or _NO_END_TESTS & set(sp.flags):
            return False
        return body_goes_on(grey, inst.mask, inst.offset_xy, sp.path_xy, sp.body_width_px,
                            score_range=self.config.continuation_range)

    def _window_for(self, width_px: float) -> int:
        cfg = self.config
        win = int(round(2.0 * width_px + 2 * cfg.window_margin_px))
        win = int(np.clip(win, cfg.min_window_px, cfg.max_window_px))
        return win | 1

    def _match_target(self, tgt: Target, grey_l, grey_r, p2d, sp, timings, row_offsets) -> None:
        """Match and triangulate one target (`_match_prepare`, then `_match_finish`)."""
        prep = self._match_prepare(tgt, grey_l, grey_r, p2d, timings)
        self._match_finish(tgt, prep, p2d, sp, grey_l, grey_r, timings, row_offsets)

    def _match_prepare(self, tgt: Target, grey_l, grey_r, p2d, timings) -> tuple:
        """The sample points of a target and the rectified crops of both images that its matches use.

        Returns ``(win, use_path, s_path, s_samp, pts_rect, roi)`` for `_match_finish`, which reads
        the images only through `roi` (it makes a new crop only for points outside it, which the
        crop's margins are made to prevent).
        """
        rig, cfg = self.rig, self.config
        win = self._window_for(tgt.body_width_px)
        path = tgt.path_xy
        t = time.perf_counter()
        use_path = cfg.refine_3d and path is not None and len(path) >= 4 and "curled" not in tgt.flags
        s_path = s_samp = None
        pts = [p2d]
        if use_path:
            s_path = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
            # the tips are the rounded caps, not the tube: a template there hangs half off the body and
            # its match is biased by up to a pixel, which bends the profile's ends
            inset = min(cfg.path_inset_widths * tgt.body_width_px, 0.25 * s_path[-1])
            s_samp = np.linspace(inset, s_path[-1] - inset, cfg.path_samples)
            pts.extend(np.column_stack([np.interp(s_samp, s_path, path[:, k]) for k in range(2)]))
        pts = np.asarray(pts, float)
        pts_rect = rig.rectify_points(pts, "left")
        # one rectified crop of each image serves every pass of this target (leaf probes included)
        extra = tgt.body_width_px * 0.5 + win * 0.5 + 4 if cfg.hole_check else 0.0
        roi = self.matcher.roi(grey_l, grey_r, pts_rect, win, row_search_px=cfg.row_search_px, extra_px=extra)
        timings["rectify"] += _ms(t)
        return win, use_path, s_path, s_samp, pts_rect, roi

    def _match_finish(self, tgt: Target, prep: tuple, p2d, sp, grey_l, grey_r, timings, row_offsets) -> None:
        """Match a prepared target (`_match_prepare`) and triangulate it: its 3D point, flags and fire decision."""
        rig, cfg = self.rig, self.config
        win, use_path, s_path, s_samp, pts_rect, roi = prep
        path = tgt.path_xy
        t = time.perf_counter()
        res, d, valid, sig, is_core, whole = self._match_samples(tgt, grey_l, grey_r, pts_rect, win, roi)
        if self._search_range(tgt) is not None and (
                valid.mean() < cfg.min_matched_fraction or str(res.reason[0]) == "outside_depth_range"):
            # the best match at the edge of the narrowed search, or most of the body unmatched there:
            # the centroid pair misled (masks that differ between the views); search the whole range
            tgt.wide_search = True
            res, d, valid, sig, is_core, whole = self._match_samples(tgt, grey_l, grey_r, pts_rect, win, roi)
        timings["match"] += _ms(t)

        t = time.perf_counter()
        r_px = tgt.body_width_px / 2.0
        if cfg.depth_correction == "radius":
            d = self._to_centreline(pts_rect, d, r_px, is_core)
        tgt.match_score = float(res.score[0]) if np.isfinite(res.score[0]) else None
        reason0 = str(res.reason[0])
        if cfg.row_search_px > 0 and valid[0] and np.isfinite(res.row_offset_px[0]):
            tgt.row_offset_px = float(res.row_offset_px[0])
            row_offsets.append(tgt.row_offset_px)

        p_strike, d_strike, sig_d, length_mm, tangent = p2d, float(d[0]), float(sig[0]), None, None
        fit = None
        if use_path:
            k0 = int(np.argmin(np.sum((path - p2d) ** 2, axis=1)))
            s_all = np.concatenate([[s_path[k0]], s_samp])
            if cfg.profile_at_template_centre:
                # a match measures the disparity where its template's body pixels are, on average: near a
                # tip the window hangs over the end and its body pixels sit inward of the sample point
                h = 0.5 * win
                s_all = 0.5 * (np.maximum(s_all - h, 0.0) + np.minimum(s_all + h, s_path[-1]))
            if cfg.profile_blend:
                t_m = time.perf_counter()
                d, whole = self._blend_silhouette(tgt, grey_l, grey_r, pts_rect, win, d, is_core, whole, roi,
                                                  s_at=np.concatenate([[s_path[k0]], s_samp]) if cfg.local_blend
                                                  else None, s_path=s_path)
                dt = time.perf_counter() - t_m
                timings["match"] += 1e3 * dt
                t += dt
            fit = _fit_profile(s_all[valid], d[valid], sig[valid], max_degree=cfg.profile_degree, robust=True,
                               select=cfg.profile_select)
            # the reference that tells mismatched samples from good ones follows the profile's bends
            # (a straight one would let samples cross its 1 px gate as the scene moves by a hair)
            gate = fit if cfg.profile_degree >= 2 else _fit_profile(s_all[valid], d[valid], sig[valid],
                                                                    max_degree=2, robust=True)
            if valid.mean() < cfg.min_matched_fraction or (fit is not None and fit.rms > cfg.max_profile_rms_px):
                # a third of the body finds no match in the right view (hidden there, or mismatched), or
                # the matches scatter far more than a smooth body allows: the profile would be an
                # extrapolation from a piece of the body, or noise (on 911 generated larvae: 1.4 % of
                # them, with twice the median 3D error and 3 of the 5 above 1 mm)
                if not self._use_centroid(tgt, reason0):
                    tgt.flags.append("low_match")
                    tgt.left_px = np.asarray(p2d, float)
                    timings["triangulate"] += _ms(t)
                    return
                fit = None
        if fit is not None:
            p_strike, d_strike, sig_d, length_mm, tangent, s_mid = self._refine_3d(path, s_path, fit)
            if np.hypot(*(p_strike - p2d)) > cfg.max_refine_shift * tgt.body_width_px:
                # a leaf slope moves the 3D midpoint by a fraction of the body width; more than that
                # means a broken disparity profile (part of the body mismatched): keep the 2D point
                s_mid = float(s_all[0])
                dm, sm = fit(np.array([s_mid]))
                p_strike, d_strike, sig_d, length_mm, tangent = p2d, float(dm[0]), float(sm[0]), None, None
            if not self._plausible_length(length_mm, s_path[-1], d_strike):
                fit = None  # the disparity profile is broken: keep the strike point's own match
                p_strike, d_strike, sig_d, length_mm, tangent = p2d, float(d[0]), float(sig[0]), None, None
        fallback = fit is None and not valid[0] and self._use_centroid(tgt, reason0)
        if fallback:
            # too flat to match: the greenhouse robot's estimate, the disparity of the two masks' centroids
            # (the silhouette's, at about the centreline's depth), with its own, larger uncertainty; the
            # template match did fail, so the target keeps `low_match` (fire off: a centroid pair can be
            # millimetres off where one view hides more of the body than the other)
            tgt.flags.extend(["low_match", "centroid_match"])
            p_strike, d_strike, sig_d = p2d, float(tgt.centroid_disparity_px), cfg.centroid_sigma_px
        if fit is not None:
            if cfg.core_along_body:
                t_m = time.perf_counter()
                d_strike, sig_d = self._depth_along_body(tgt, grey_l, grey_r, pts_rect, win, s_all, s_mid,
                                                         d_strike, sig_d, roi, gate, whole)
                dt = time.perf_counter() - t_m
                timings["match"] += 1e3 * dt
                t += dt  # not counted again under "triangulate"
        elif not valid[0] and not fallback:
            if reason0 != "outside_depth_range" or not np.isfinite(d[0]):
                tgt.flags.append("low_match")
                tgt.left_px = np.asarray(p2d, float)
                timings["triangulate"] += _ms(t)
                return
        if fit is None and not valid[0] and not fallback:
            tgt.flags.append("outside_depth_range" if reason0 == "outside_depth_range" else "low_match")

        p_rect = rig.rectify_points(p_strike, "left")
        C = triangulate(p_rect, [d_strike], rig)[0]  # centreline point (or the matched point, "none")
        r_mm = tgt.body_width_px * C[2] / (2.0 * rig.calibration.left.fx)
        X = C.copy()
        if cfg.depth_correction == "radius":
            u = -C / np.linalg.norm(C)
            if tangent is None and path is not None:
                tangent = self._tangent_3d(path, p_strike, d_strike)
            if tangent is not None:
                u = u - (u @ tangent) * tangent
                u /= np.linalg.norm(u)
            X = C + r_mm * u
        tgt.xyz_mm = X
        tgt.body_width_mm = float(2 * r_mm)
        if length_mm is not None:
            tgt.body_length_mm = length_mm
        elif sp.body_length_px:
            tgt.body_length_mm = float(sp.body_length_px * C[2] / rig.calibration.left.fx)
        tgt.left_px = project_points(X[None], rig, "left")[0]
        tgt.right_px = project_points(X[None], rig, "right")[0]
        tgt.left_rect_px = p_rect[0]
        Xr = X @ rig.R1.T
        tgt.disparity_px = float(rig.f_rect * rig.baseline_mm / Xr[2])
        tgt.sigma_mm = self._sigma(X, sig_d, tgt.body_width_px,
                                   sp.along_sigma_px if self.hold_guessed_rings else 0.0)
        if self.robot_from_camera is not None:
            tgt.xyz_robot_mm = self.robot_from_camera[:3, :3] @ X + self.robot_from_camera[:3, 3]
        if cfg.hole_check:
            self._hole_check(tgt, grey_l, grey_r, p_strike, path, d_strike, win, roi)
        z0, z1 = cfg.depth_range_mm
        if not (z0 <= Xr[2] <= z1) and "outside_depth_range" not in tgt.flags:
            tgt.flags.append("outside_depth_range")
        x0, x1, y0, y1 = self.workspace_mm
        if not (x0 <= X[0] <= x1 and y0 <= X[1] <= y1):
            tgt.flags.append("outside_workspace")
        if (cfg.max_body_length_mm is not None and tgt.body_length_mm is not None
                and tgt.body_length_mm > cfg.max_body_length_mm):
            tgt.flags.append("too_long")           # longer than a larva: most likely two bodies under one mask,
            if "occluded" not in tgt.flags:        # whose middle is neither's
                tgt.flags.append("occluded")
        tgt.fire = fire_decision(tgt, cfg)
        timings["triangulate"] += _ms(t)

    def _match_samples(self, tgt, grey_l, grey_r, pts_rect, win, roi=None):
        """Match the strike point and the path samples.

        First with the body's core as template (the dorsal texture, which
        lies on the surface facing the camera); samples whose core is too
        small or too flat are matched again with the whole mask (plus a
        margin), which locks onto the silhouette at the centreline's depth.
        """
        cfg = self.config
        inst = tgt.instance if cfg.mask_template else None
        rng = self._search_range(tgt)
        n = len(pts_rect)
        is_core = np.zeros(n, bool)
        res = res2 = None
        if cfg.core_fraction > 0 and inst is not None:
            erode = max(1, int(round(cfg.core_fraction * tgt.body_width_px / 2)))
            res = self._match_rows(grey_l, grey_r, pts_rect, win, instance=inst, erode_px=erode, roi=roi,
                                   disparity_range_px=rng)
            is_core = np.asarray(res.valid, bool).copy()
        if res is None or not is_core.all():
            res2 = self._match_rows(grey_l, grey_r, pts_rect, win, instance=inst, roi=roi, disparity_range_px=rng)
            res = res2 if res is None else _merge(res, res2, ~is_core)
        d = np.asarray(res.disparity_px, float).copy()
        valid = np.asarray(res.valid, bool)
        sig = np.where(np.isfinite(res.sigma_px), res.sigma_px, 0.5)
        return res, d, valid, sig, is_core, res2  # res2: the whole-mask matches, reused by _depth_along_body

    def _match_rows(self, grey_l, grey_r, pts_rect, win, **kw):
        """Match the points; only the first (the strike point) also searches the rows around its own.

        The row search is the calibration-health check (``calibration_drift``,
        one offset per target); searching 3 rows for every path sample
        would triple the work of the pass.
        """
        rs = self.config.row_search_px
        if rs <= 0 or len(pts_rect) < 2:
            return self.match_rect(grey_l, grey_r, pts_rect, win, row_search_px=rs, **kw)
        a = self.match_rect(grey_l, grey_r, pts_rect[:1], win, row_search_px=rs, **kw)
        b = self.match_rect(grey_l, grey_r, pts_rect[1:], win, row_search_px=0, **kw)
        return _concat(a, b)

    def _to_centreline(self, pts_rect, d, r_px, is_core, *, whole: bool = True):
        """Disparities of the centreline behind each sample.

        A core match sees the body surface facing the camera: the centreline
        lies one radius (plus ``core_depth_bias`` radii) farther along the
        viewing ray. A whole-mask match (``~is_core``, when ``whole``) sees
        a mix: the silhouette's edges at the centreline's depth, the margin's
        leaf one radius below it, the body's top above it
        (``_whole_offset_radii``).
        """
        rig = self.rig
        out = d.copy()
        off = np.where(is_core, 1.0 + self.config.core_depth_bias,
                       -self._whole_offset_radii(2.0 * r_px) if whole and self.config.whole_depth_model else 0.0)
        sel = (off != 0) & np.isfinite(d)
        if not sel.any():
            return out
        P = triangulate(pts_rect[sel], d[sel], rig)
        dist = np.linalg.norm(P, axis=1)
        r_mm = r_px * P[:, 2] / rig.calibration.left.fx
        scale = (dist + r_mm * off[sel]) / dist
        out[sel] = d[sel] / scale
        return out

    def _whole_offset_radii(self, width_px: float) -> float:
        """Depth of a whole-mask match behind the centreline, in body radii (a template-composition model).

        The template is the mask grown by a margin of ``m`` px: a share
        ``2m / (w + 2m)`` of it is leaf, one radius below the centreline,
        and ``w / (w + 2m)`` is body, whose top lies on average ``pi/4``
        radii above it; the body's share counts with the weight
        ``whole_surface_weight`` (its shading and texture correlate less
        than the contrast of the silhouette and the leaf). Thin bodies are
        mostly margin and come out too deep, thick ones too shallow, unless
        this is removed.
        """
        m = float(self.config.mask_margin_px)
        w = max(float(width_px), 1.0)
        return (2 * m - self.config.whole_surface_weight * (np.pi / 4) * w) / (w + 2 * m)

    def _refine_3d(self, path, s_path, fit):
        """3D arc-length midpoint of the skeleton path.

        The path is lifted to 3D with the disparity profile fitted along its
        2D arc length; the strike point is taken at half the 3D length, and
        its disparity from the same profile (which averages the noise of all
        the matched samples). With ``arc_length_3d`` off the midpoint is the
        2D one (half the image arc length), and the lifted path still gives
        its depth, the body's 3D tangent there (the slope that moves the
        surface point facing the camera along the body) and the length.
        """
        rig = self.rig
        d_path = fit(s_path)[0]
        P3 = triangulate(rig.rectify_points(path, "left"), d_path, rig)
        seg3 = np.linalg.norm(np.diff(P3, axis=0), axis=1)
        tangent = None
        if not (np.all(np.isfinite(seg3)) and seg3.sum() > 0):
            s_mid = s_path[-1] / 2
            p_mid = midpoint_along(path, np.diff(s_path))
            length = None
        else:
            w = seg3 if self.config.arc_length_3d else np.diff(s_path)
            p_mid = midpoint_along(path, w)
            cum = np.concatenate([[0.0], np.cumsum(w)])
            s_mid = float(np.interp(cum[-1] / 2, cum, s_path))
            length = float(seg3.sum())
            h = max(3.0, 0.1 * s_path[-1])
            a = np.array([np.interp(s_mid - h, s_path, P3[:, k]) for k in range(3)])
            b = np.array([np.interp(s_mid + h, s_path, P3[:, k]) for k in range(3)])
            if np.linalg.norm(b - a) > 0:
                tangent = (b - a) / np.linalg.norm(b - a)
        d_mid, sd_mid = fit(np.array([s_mid]))
        return p_mid, float(d_mid[0]), float(sd_mid[0]), length, tangent, s_mid

    def _row_alignment(self, path) -> tuple[NDArray, float]:
        """The body's end-to-end direction (rectified) and cos^2 of its angle to the epipolar lines."""
        ends = self.rig.rectify_points(path[[0, -1]], "left")
        t = ends[1] - ends[0]
        n2 = float(t @ t)
        return t, (float(t[1 if self.rig.vertical else 0] ** 2 / n2) if n2 > 0 else 1.0)

    def _local_c2(self, path, s_path, s_at, h) -> NDArray:
        """cos^2 of the path's local angle to the epipolar lines at arc lengths ``s_at`` (rectified)."""
        a = np.column_stack([np.interp(s_at - h, s_path, path[:, k]) for k in range(2)])
        b = np.column_stack([np.interp(s_at + h, s_path, path[:, k]) for k in range(2)])
        t = self.rig.rectify_points(b, "left") - self.rig.rectify_points(a, "left")
        n2 = np.sum(t * t, axis=1)
        c = t[:, 1 if self.rig.vertical else 0] ** 2 / np.where(n2 > 0, n2, 1.0)
        return np.where(n2 > 0, c, 1.0)

    def _blend_silhouette(self, tgt, grey_l, grey_r, pts_rect, win, d, is_core, whole, roi, s_at=None,
                          s_path=None):
        """Blend the whole-mask (silhouette) disparities into the core ones by sin^2 of the body's angle.

        The core's texture bands run across the body: on a body across the
        rows they lie along the epipolar lines and tell little about the
        disparity (the aperture problem), so a core profile there comes out
        too flat; the silhouette's lateral edges carry what the bands lack.
        Same weights as the strike point's own depth (``_depth_along_body``).
        Returns the blended disparities and the whole-mask matches (reused).
        """
        _, c2 = self._row_alignment(tgt.path_xy)
        if s_at is not None:
            # a bent body runs along the rows in one part and across them in another
            c2 = self._local_c2(tgt.path_xy, s_path, s_at, max(0.5 * win, 2.0))
        if np.all(c2 >= 0.95) or not is_core.any():
            return d, whole
        if whole is None or len(whole.valid) != len(pts_rect):
            whole = self.match_rect(grey_l, grey_r, pts_rect, win, instance=tgt.instance, roi=roi,
                                    disparity_range_px=self._search_range(tgt))
        dw = self._to_centreline(pts_rect, np.asarray(whole.disparity_px, float), tgt.body_width_px / 2.0,
                                 np.zeros(len(pts_rect), bool))
        both = is_core & np.asarray(whole.valid, bool) & np.isfinite(dw) & (np.abs(dw - d) <= 1.0)
        out = d.copy()
        c2 = np.broadcast_to(c2, d.shape)
        out[both] = c2[both] * d[both] + (1.0 - c2[both]) * dw[both]
        return out, whole

    def _plausible_length(self, length_mm, length_px, d) -> bool:
        """A 3D body length between its image length at that depth and twice it (slopes up to 60 deg)."""
        if length_mm is None or not length_px or not np.isfinite(d) or d <= 0:
            return True
        z = self.rig.f_rect * self.rig.baseline_mm / d
        projected = length_px * z / self.rig.calibration.left.fx
        return 0.8 * projected <= length_mm <= 2.0 * projected

    def _depth_along_body(self, tgt, grey_l, grey_r, pts_rect, win, s_all, s_mid, d_ref, sig_ref, roi=None,
                          fit_ref=None, whole=None):
        """The strike point's centreline disparity from two complementary matches, weighted by orientation.

        * The core matched on the image derivative along the body's axis: a
          specular lobe on the cuticle runs along the body and moves across
          it between the two views (a convex mirror's image lies about r/2
          behind the surface), which pulls a plain core match away from the
          camera; the derivative along the body removes the lobe and the
          cross-body shading and keeps the segment bands. The bands run
          across the body, so their disparity information (along the rows)
          scales with ``cos^2`` of the body's angle to the epipolar lines: a
          body across the rows shows bands parallel to them (aperture
          problem).
        * The whole mask (plus margin): its lateral silhouette edges lie at
          the centreline's depth (the occluding contour of a tube seen side
          on) and carry the information that the bands lack, ``sin^2`` of
          the angle; a body along the rows shows only its rounded tips,
          which sit closer to the camera than the centreline.

        Each is fitted along the body's interior (the two end samples are
        left out; samples more than 1 px from the plain core profile
        ``fit_ref`` are mismatches and dropped too) and read at ``s_mid``; the two are blended with weights
        ``cos^2`` and ``sin^2`` (see docs/pipeline.md). Falls back to
        ``d_ref`` when neither has 3 samples or both disagree with it by
        more than a pixel.
        """
        cfg = self.config
        t, c2 = self._row_alignment(tgt.path_xy)
        erode = max(1, int(round(cfg.core_fraction * tgt.body_width_px / 2)))
        inner = np.ones(len(pts_rect), bool)
        if len(pts_rect) > 4:
            inner[1] = inner[-1] = False                # the end samples: their windows still reach over the caps
        est = []
        rng = self._search_range(tgt)
        res = self.match_rect(grey_l, grey_r, pts_rect, win, instance=tgt.instance, erode_px=erode,
                              along_dir_xy=t, roi=roi, min_score=cfg.along_min_score, disparity_range_px=rng)
        ok = np.asarray(res.valid, bool) & inner
        if ok.sum() >= 3:
            d = self._to_centreline(pts_rect, np.asarray(res.disparity_px, float), tgt.body_width_px / 2.0, ok,
                                    whole=False)
            est.append((c2, d, res, ok))
        if c2 < 0.95 and cfg.whole_blend:              # a weight under 0.05 is not worth a pass
            if whole is None or len(whole.valid) != len(pts_rect):
                whole = self.match_rect(grey_l, grey_r, pts_rect, win, instance=tgt.instance, roi=roi,
                                        disparity_range_px=rng)
            okw = np.asarray(whole.valid, bool) & inner
            if okw.sum() >= 3:
                dw = self._to_centreline(pts_rect, np.asarray(whole.disparity_px, float), tgt.body_width_px / 2.0,
                                         np.zeros(len(pts_rect), bool))
                est.append((1.0 - c2, dw, whole, okw))
        ref = fit_ref(s_all)[0] if fit_ref is not None else None
        vals = []
        for wgt, d, r, ok in est:
            if ref is not None:                         # samples more than 1 px off the core profile: mismatches
                ok = ok & (np.abs(d - ref) <= 1.0)
                if ok.sum() < 3:
                    continue
            if not (s_all[ok].min() < s_mid < s_all[ok].max()):
                continue                                # matches on one side only: no extrapolation
            sig = np.where(np.isfinite(r.sigma_px), r.sigma_px, 0.5)
            fit = _fit_profile(s_all[ok], d[ok], sig[ok], max_degree=1)
            if fit is None:
                continue
            dm, sm = fit(np.array([s_mid]))
            if abs(dm[0] - d_ref) <= 1.0:
                vals.append((wgt, float(dm[0]), float(sm[0])))
        if not vals:
            return d_ref, sig_ref
        wsum = sum(v[0] for v in vals)
        if wsum <= 0:
            return d_ref, sig_ref
        d_mid = sum(w * v for w, v, _ in vals) / wsum
        sd_mid = float(np.sqrt(sum((w * s) ** 2 for w, _, s in vals))) / wsum
        a = cfg.along_weight
        return float(a * d_mid + (1 - a) * d_ref), float(np.hypot(a * sd_mid, (1 - a) * sig_ref))

    def _tangent_3d(self, path, p2d, d) -> NDArray | None:
        if path is None or len(path) < 3:
            return None
        k = int(np.argmin(np.sum((path - p2d) ** 2, axis=1)))
        a, b = path[max(k - 3, 0)], path[min(k + 3, len(path) - 1)]
        ab = self.rig.rectify_points(np.array([a, b]), "left")
        P = triangulate(ab, [d, d], self.rig)
        t = P[1] - P[0]
        n = np.linalg.norm(t)
        return t / n if n > 0 and np.isfinite(n) else None

    def _hole_check(self, tgt, grey_l, grey_r, p2d, path, d_strike, win, roi=None) -> None:
        if path is None or len(path) < 3:
            return
        k = int(np.argmin(np.sum((path - p2d) ** 2, axis=1)))
        a, b = path[max(k - 3, 0)], path[min(k + 3, len(path) - 1)]
        t = b - a
        if not np.linalg.norm(t) > 0:
            return
        t = t / np.linalg.norm(t)
        n = np.array([-t[1], t[0]])
        off = tgt.body_width_px * 0.5 + win * 0.5 + 3
        probes = np.array([p2d + n * off, p2d - n * off])
        W, H = self.rig.image_size_wh
        inside = (probes[:, 0] >= 0) & (probes[:, 0] < W) & (probes[:, 1] >= 0) & (probes[:, 1] < H)
        probes = probes[inside]
        if len(probes) == 0:
            return
        pr = self.rig.rectify_points(probes, "left")
        res = self.match_rect(grey_l, grey_r, pr, win, roi=roi)
        ok = np.asarray(res.valid, bool)
        if ok.sum() == 0:
            return
        # the deeper probe decides: a hole lies behind the leaf on both sides, while a larva on a low
        # leaf beside the edge of a higher one has the higher leaf on one side only (on 782 detections
        # of generated scenes the mean of the two probes flagged 5 larvae and 1 hole, the deeper 2 and 1)
        d_leaf = float(np.min(np.asarray(res.disparity_px)[ok]))
        fb = self.rig.f_rect * self.rig.baseline_mm
        z_leaf, z_cand = fb / d_leaf, fb / d_strike
        if z_cand - z_leaf > self.config.hole_depth_mm:
            tgt.flags.append("hole")

    def _sigma(self, X, sigma_d_px, width_px, along_px: float = 0.0) -> NDArray:
        """1-sigma per axis (mm): disparity noise, the 2D point's sigma, and the depth model.

        The depth model (surface = matched core + one radius) adds
        ``depth_model_sigma`` radii in Z, measured on generated scenes.
        `along_px` is the strike point's own 1-sigma along its path
        (`StrikePoint2D.along_sigma_px`: a ring closed at a guess).
        """
        rig = self.rig
        fb = rig.f_rect * rig.baseline_mm
        Z = X[2]
        r_mm = (width_px or 0.0) * Z / (2.0 * rig.calibration.left.fx)
        sz = float(np.hypot(Z * Z / fb * max(sigma_d_px, 0.02), self.config.depth_model_sigma * r_mm))
        s2 = float(np.hypot(max(self.config.sigma_2d_px, 0.02 * (width_px or 0)), along_px or 0.0))
        sx = np.hypot(Z / rig.fx_rect * s2, abs(X[0]) / Z * sz)
        sy = np.hypot(Z / rig.fy_rect * s2, abs(X[1]) / Z * sz)
        return np.array([sx, sy, sz])

    def locate_dict(self, left, right, *, left_image: str | None = None, right_image: str | None = None,
                    instances=None, include_masks: bool = True) -> dict:
        """`locate`, returned as a RESULT.json dict."""
        from .results import to_result_dict
        det = self.locate(left, right, instances=instances)
        return to_result_dict(det, left_image=left_image, right_image=right_image, include_masks=include_masks)


def _concat(a, b):
    """Two MatchResults one after the other."""
    from dataclasses import fields
    return type(a)(**{f.name: np.concatenate([np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))])
                      for f in fields(a)})


def _merge(a, b, take_b):
    """Per-point choice between two MatchResults (``take_b``: from ``b``)."""
    from dataclasses import fields
    kw = {}
    for f in fields(a):
        va, vb = np.asarray(getattr(a, f.name)), np.asarray(getattr(b, f.name))
        m = take_b.reshape((-1,) + (1,) * (va.ndim - 1))
        kw[f.name] = np.where(m, vb, va)
    return type(a)(**kw)


def _fit_profile(s, d, sigma, *, max_degree: int = 2, robust: bool = False, select: bool = False):
    """Weighted polynomial fit of disparity along the arc length, with one outlier pass.

    Returns ``f(s) -> (d, sigma_d)`` or None when fewer than 3 samples.
    The degree is at most ``max_degree`` and at most ``n - 2``; ``sigma_d``
    comes from the fit's covariance, scaled up by the residuals when they
    exceed the per-sample sigmas. (Normal equations of at most 3 unknowns,
    solved directly: this runs several times per target.) ``robust``:
    first drop the samples far from the least-median line (runs of
    mismatches). ``select``: a lower degree unless the higher one predicts
    left-out samples clearly better (a quadratic through 9 noisy samples
    mostly fits their noise, which bends the profile's ends).
    """
    s, d, sigma = (np.asarray(v, float) for v in (s, d, sigma))
    ok = np.isfinite(d) & np.isfinite(s)
    s, d, sigma = s[ok], d[ok], np.maximum(sigma[ok], 0.02)
    if len(s) < 3:
        return None
    if robust:
        keep = _line_inliers(s, d)
        s, d, sigma = s[keep], d[keep], sigma[keep]
        if len(s) < 3:
            return None
    scale = max(float(np.ptp(s)), 1.0)
    centre = float(np.mean(s))

    def solve(s, d, sigma, deg=max_degree):
        deg = int(min(deg, len(s) - 2))
        A = np.vander((s - centre) / scale, deg + 1)
        W = 1.0 / sigma ** 2
        N = (A * W[:, None]).T @ A
        try:
            cov = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            cov = np.linalg.pinv(N)
        coef = cov @ ((A * W[:, None]).T @ d)
        return deg, A, W, cov, coef, d - A @ coef

    for _ in range(2):
        deg, A, W, cov, coef, resid = solve(s, d, sigma)
        mad = 1.4826 * float(np.median(np.abs(resid))) + 1e-6
        bad = np.abs(resid) > max(4 * mad, 3 * np.median(sigma))
        if not bad.any() or len(s) - bad.sum() < 3:
            break
        s, d, sigma = s[~bad], d[~bad], sigma[~bad]
    deg, A, W, cov, coef, resid = solve(s, d, sigma)
    if select:
        while deg >= 2 and len(s) >= deg + 4:
            low = solve(s, d, sigma, deg - 1)
            if _loo_error(A, W, cov, resid) < _SELECT_GAIN * _loo_error(low[1], low[2], low[3], low[5]):
                break
            deg, A, W, cov, coef, resid = low
    dof = len(s) - deg - 1
    chi2 = float(np.sum(resid ** 2 * W)) / dof if dof > 0 else 1.0
    cov = cov * max(chi2, 1.0)

    def f(x):
        B = np.vander((np.asarray(x, float) - centre) / scale, deg + 1)
        return B @ coef, np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", B, cov, B), 0.0))
    f.rms = float(np.sqrt(np.mean(resid ** 2)))   # residual RMS of the samples kept (px)
    return f


_SELECT_GAIN = 0.6   # the higher degree must cut the leave-one-out error by 20 %


def _loo_error(A, W, cov, resid) -> float:
    """Weighted mean squared leave-one-out residual of a weighted least-squares fit (hat-matrix form)."""
    h = np.einsum("ij,jk,ik->i", A, cov, A) * W
    e = resid / np.maximum(1.0 - h, 1e-6)
    return float(np.sum(W * e ** 2) / np.sum(W))


def _line_inliers(s, d, *, min_threshold_px: float = 1.5) -> NDArray[np.bool_]:
    """Samples consistent with the least-median-of-squares line through two of them.

    A least-squares fit is pulled by a run of mismatched samples (a piece
    of the body matched to the wrong place) enough that its residuals no
    longer single them out; the line with the smallest median residual
    over all sample pairs is not, as long as most samples are right.
    """
    n = len(s)
    if n < 5:
        return np.ones(n, bool)
    i, j = np.triu_indices(n, 1)
    ds = s[j] - s[i]
    ok = np.abs(ds) > 1e-9
    i, j, ds = i[ok], j[ok], ds[ok]
    if not len(i):
        return np.ones(n, bool)
    slope = (d[j] - d[i]) / ds
    r = np.abs(d[None, :] - (d[i][:, None] + slope[:, None] * (s[None, :] - s[i][:, None])))
    med = np.median(r, axis=1)
    k = int(np.argmin(med))
    thr = max(3.0 * 1.4826 * float(med[k]), min_threshold_px)
    return r[k] <= thr


def fire_decision(tgt: Target, cfg: LocatorConfig) -> bool:
    """INTERFACES.md's rule: located, no blocking flag, uncertainty inside the strike tolerance."""
    if tgt.xyz_mm is None or tgt.sigma_mm is None or not np.all(np.isfinite(tgt.xyz_mm)):
        return False
    if BLOCKING_FLAGS.intersection(tgt.flags):
        return False
    sx, sy, sz = tgt.sigma_mm
    width = np.inf if tgt.body_width_mm is None else tgt.body_width_mm
    lateral_ok = 2 * np.hypot(sx, sy) <= min(cfg.spot_radius_mm, width / 2)
    return bool(lateral_ok and 2 * sz <= cfg.z_tolerance_mm)


def _shared_pixels(instances: list[Instance]) -> list[NDArray[np.bool_] | None]:
    """Per instance, its mask pixels that another instance's mask holds too (in its own crop); None if none.

    >>> a = Instance(np.ones((3, 6), bool), (0, 0)); b = Instance(np.ones((6, 2), bool), (4, 0))
    >>> [None if m is None else int(m.sum()) for m in _shared_pixels([a, b, Instance(np.ones((2, 2), bool), (9, 9))])]
    [6, 6, None]
    """
    out: list[NDArray[np.bool_] | None] = [None] * len(instances)
    boxes = [(i.offset_xy[0], i.offset_xy[1], i.offset_xy[0] + i.mask.shape[1], i.offset_xy[1] + i.mask.shape[0])
             for i in instances]
    for a in range(len(instances)):
        for b in range(a + 1, len(instances)):
            x0, y0 = max(boxes[a][0], boxes[b][0]), max(boxes[a][1], boxes[b][1])
            x1, y1 = min(boxes[a][2], boxes[b][2]), min(boxes[a][3], boxes[b][3])
            if x1 <= x0 or y1 <= y0:
                continue
            (ax, ay), (bx, by) = instances[a].offset_xy, instances[b].offset_xy
            both = (instances[a].mask[y0 - ay:y1 - ay, x0 - ax:x1 - ax]
                    & instances[b].mask[y0 - by:y1 - by, x0 - bx:x1 - bx])
            if not both.any():
                continue
            for k, (kx, ky) in ((a, (ax, ay)), (b, (bx, by))):
                if out[k] is None:
                    out[k] = np.zeros(instances[k].mask.shape, bool)
                out[k][y0 - ky:y1 - ky, x0 - kx:x1 - kx] |= both
    return out


def _touches_border(inst: Instance, H: int, W: int) -> bool:
    """The mask reaches the image's edge."""
    x0, y0 = inst.offset_xy
    h, w = inst.mask.shape
    return bool(inst.mask[0].any() and y0 == 0 or inst.mask[-1].any() and y0 + h >= H
                or inst.mask[:, 0].any() and x0 == 0 or inst.mask[:, -1].any() and x0 + w >= W)


def _clip_instance(inst: Instance, H: int, W: int) -> Instance | None:
    """The instance cut to the image (None when nothing of it is inside); its `unrefined` cut too."""
    raw = None if inst.unrefined is None else _clip_instance(inst.unrefined, H, W)
    x0, y0 = inst.offset_xy
    h, w = inst.mask.shape
    if x0 >= 0 and y0 >= 0 and x0 + w <= W and y0 + h <= H:
        if not inst.mask.any():
            return None
        return inst if raw is inst.unrefined else Instance(inst.mask, inst.offset_xy, inst.score, inst.label,
                                                           unrefined=raw)
    xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
    if xa >= xb or ya >= yb:
        return None
    m = inst.mask[ya - y0:yb - y0, xa - x0:xb - x0]
    return Instance(m, (xa, ya), inst.score, inst.label, unrefined=raw) if m.any() else None


def _ms(t0: float) -> float:
    return 1e3 * (time.perf_counter() - t0)
