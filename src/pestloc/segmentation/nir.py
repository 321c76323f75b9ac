"""Classical NIR segmenters: larvae are darker than the leaves at 850 nm.

`NirSegmenter` (the default) finds dark, elongated, textured, larva-sized
regions against the local leaf brightness, in two passes:

1. Candidates at reduced resolution (``detect_scale``, 0.5 by default, so
   a full 3072x2048 frame is searched at 1536x1024): Gaussian smoothing,
   a local leaf background by a grey closing with a square wider than the
   widest body, and the *relative darkness* ``(background - image) /
   background`` (robust to vignetting and to leaves in shadow). Pixels
   whose background is darker than ``min_background`` times the bright leaf
   level (soil) are never candidates; pixels darker than ``max_darkness``
   (soil through holes) are cut out, so larvae next to soil separate.
   The threshold is chosen per image: Otsu's threshold of the relative
   darkness, floored at ``min_darkness``, with hysteresis.
2. Each candidate is refined at full resolution inside its box: the mask is
   the connected region darker than ``refine_fractions[0]`` of the
   candidate's own darkness level (a half-maximum rule, adapted per
   candidate), closed, and its small holes filled (specular stripes; a
   hole holding a disc of half the body width, the inside of a curled
   larva, stays open so the curl keeps its band shape), then opened with a
   disc of ``open_fraction`` of the body width, which cuts thin attached
   bands (leaf-edge shadows, veins) and narrow necks between larvae
   touching end to side; each big piece is a candidate of its own. An
   X-shaped mask of two crossing larvae is split into its bodies first
   (``crossing``, `pestloc.segmentation.crossing`), when each body is larva
   shaped. Two optional splits, off by default because they did not pay on the tuning
   scenes (docs/segmentation.md): ``touch_fractions`` cuts larvae lying
   side by side along a lighter seam (a watershed from darker cores), and
   ``split_steps`` raises the threshold inside low-res components too big
   for one larva (larvae joined by a shadow) instead of dropping them.
   Shape filters in
   physical units (area in mm², width in mm, length in mm, elongation) use
   the focal length and the depth range; appearance filters reject what
   the generator's distractors imitate:

   - soil or a lower leaf seen through larva-shaped holes: too dark
     (``max_median_darkness``), flat (``min_darkness_std``, unless the rim
     is darker than the centre like a lit cylinder, ``min_shading``);
   - cast shadows: too light (``min_level``) and soft-edged
     (``min_edge_sharpness``);
   - dark veins: no banded texture (``min_texture``);
   - frass and shadow-edge bands: irregular width (``max_width_cv``), too
     small or not elongated;
   - holes showing a lower leaf, slivers between overlapping leaves: no
     body cue (neither a rim darker than the centre, ``cue_min_shading``,
     nor clear banded texture, ``cue_min_texture``).

   By default (since session 20) a learned model decides instead of these
   appearance filters (``acceptance``, `pestloc.segmentation.acceptance`,
   the shipped model, which also measures the banding along each candidate,
   `pestloc.segmentation.bands`); ``acceptance=None`` (``--segmenter nir-thresholds``)
   applies the hand-set filters. With ``select="best"`` (opt-in, for a model
   fitted so) every combination of ``refine_fractions`` and
   ``open_fractions`` is refined and the accepted pieces are chosen by the
   model's probability with non-maximum suppression.

The pipeline additionally drops candidates that stereo puts behind the
leaf around them (leaf holes); this module only sees the left image.

`OtsuSegmenter` is the plain baseline: global Otsu, connected components,
an area filter. See docs/segmentation.md for the measured numbers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from ..types import Instance
from .acceptance import AcceptanceModel
from .bands import band_features
from .base import ScaleHint, instances_from_labels, to_grey
from .crossing import CrossingConfig, split_crossing
from ..helper import default_workers
from .seed_jobs import SeedJob, grow_ends, refine_seeds
from .shadow import ShadowTrimConfig, trim_cast_shadow


def check_image(image, name: str = "image") -> NDArray[np.uint8]:
    """Validate an ``(H, W)`` grey or ``(H, W, 3)`` BGR uint8 image; return it grey."""
    if not isinstance(image, np.ndarray):
        raise ValueError(f"`{name}` must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise ValueError(f"`{name}` must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"`{name}` must have shape (H, W) or (H, W, 3), got {image.shape}")
    if image.shape[0] < 8 or image.shape[1] < 8:
        raise ValueError(f"`{name}` must be at least 8x8 pixels, got {image.shape}")
    return to_grey(image)


@dataclass(frozen=True)
class NirConfig:
    """Tunables of `NirSegmenter` (units in the names; darkness is relative, 0..1).

    Tuned on generator scenes (seeds 0-39, ``default``); see docs/segmentation.md.
    """

    blur_sigma_px: float = 1.0            # Gaussian smoothing at full resolution
    detect_scale: float = 0.5             # candidate search at this image scale (0 < s <= 1)
    background_kernel_mm: float = 7.0     # closing square, > widest body (4.5 mm) at the near depth
    background_floor_dn: float = 20.0     # background never below this in the darkness ratio
    min_background: float = 0.25          # share of the bright leaf level (p90) below which = soil
    min_darkness: float = 0.2             # floor of the per-image Otsu threshold
    max_darkness: float = 0.85            # darker than this = soil through a hole: cut out
    hysteresis_ratio: float = 0.7         # weak pixels down to this share of the threshold
    prefilter_darkness: float = 0.4       # mean darkness of a low-res candidate
    refine_fractions: tuple[float, ...] = (0.5,)  # full-res mask: darker than this share of
                                          # the level; the next ones are tried when nothing passes
    open_fractions: tuple[float, ...] = (0.6,)  # opening disc / body width: cuts thin bands and necks
                                          # (0: off); the next ones are tried when nothing passes
    select: str = "first"                 # "first": the next refine / open fraction only when nothing
                                          # passes; "best": every combination, and of the accepted pieces
                                          # the highest-scoring ones that do not overlap (for a learned
                                          # acceptance, whose probability ranks them)
    nms_overlap: float = 0.3              # "best": a piece overlapping a kept, higher-scoring one by more
                                          # than this share of the smaller of the two is dropped
    min_part_fraction: float = 0.15       # a piece after the opening must keep this share of the area
    width_mm: tuple[float, float] = (1.0, 7.0)     # mask width (a cast shadow sliver widens it)
    length_mm: tuple[float, float] = (8.0, 45.0)
    area_mm2: tuple[float, float] = (10.0, 200.0)
    min_elongation: float = 3.3           # length / width (area / width²); holes, frass are rounder
    min_level: float = 0.5                # 75th percentile darkness of the candidate
    max_median_darkness: float = 0.7      # median darkness of the mask (soil is darker)
    min_darkness_std: float = 0.06        # darkness spread inside the body (soil, holes are flat)
    min_shading: float = -0.08            # rim minus centre darkness: a lit cylinder's rim is dark,
    min_darkness_std_shaded: float = 0.04  # so a flatter body passes with such shading
    min_texture: float = 0.035            # high-pass std / background inside the body (bands)
    cue_min_shading: float = -0.1         # a body cue is required: a rim as dark as a lit cylinder's,
    cue_min_texture: float = 0.06         # or clear banded texture (holes showing a lower leaf have neither)
    crossing: CrossingConfig | None = field(default_factory=CrossingConfig)  # X-shaped masks of two
                                          # crossing larvae split into bodies (segmentation/crossing.py)
    touch_fractions: tuple[float, ...] = ()  # seam split of touching larvae: core levels, e.g. (0.7, 0.85)
    touch_width_ratio: float = 0.75       # ... kept when the pieces are this much narrower than the whole
    split_step: float = 1.15              # big low-res components: threshold raised by this factor
    split_steps: int = 0                  # at most this many times (0: off, big components are dropped)
    split_refine_ratio: float = 1.0       # a split seed is refined with at least this share of its threshold
    max_width_cv: float = 0.2             # width variation along the ridge of the mask (larvae <= 0.16 on the tuning seeds)
    min_edge_sharpness: float = 0.19      # boundary gradient / contrast (shadows are soft)
    grow_ends: bool = True                # accepted masks grow on past an end where the body goes on
                                          # (`ends.grow_cut_ends`; session 23): masks cut short where the
                                          # light or the background changes along the body
    grow_reach: float = 1.5               # ... by at most this many body widths (< 10)
    grow_fraction: float = 0.5            # ... over pixels darker than this share of the body's level
    grow_gate: float = 0.6                # ... past an end whose continuation score is at least this (< 10)
    shadow_trim: ShadowTrimConfig | None = field(default_factory=ShadowTrimConfig)  # accepted masks lose
                                          # the larva's cast shadow (segmentation/shadow.py); None: off
    acceptance: AcceptanceModel | None = field(default_factory=lambda: _shipped_acceptance())
                                          # the learned acceptance of shape-passing candidates, in place of
                                          # the appearance thresholds above (segmentation/acceptance.py): the
                                          # shipped model by default (session 20), a `pestloc fit-nir` model,
                                          # or None for the hand-set thresholds (``nir-thresholds``)
    edge_refiner: str | None = None       # the learned edge refiner run on each accepted mask
                                          # (`edge_refiner.EdgeRefiner`; opt-in, session 22): "shipped" (trained
                                          # on maskrcnn's masks), an .onnx path, or None
    scale: ScaleHint = field(default_factory=ScaleHint)

    def with_acceptance(self, model: AcceptanceModel) -> NirConfig:
        """This config with a learned acceptance and the candidate settings it was fitted on.

        A model ranks the candidates of the refine / open fractions and the
        ``select`` rule it was fitted with (``model.candidates``); applied to
        another candidate set, its probabilities would mean something else.
        """
        return replace(self, acceptance=model, **model.candidates)

    def __post_init__(self) -> None:
        if not 0 < self.detect_scale <= 1:
            raise ValueError(f"`detect_scale` must be in (0, 1], got {self.detect_scale}")
        if not self.blur_sigma_px > 0:
            raise ValueError(f"`blur_sigma_px` must be > 0, got {self.blur_sigma_px}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "touch_fractions":
                if not all(0 < a < 1 for a in v):
                    raise ValueError(f"`touch_fractions` must be values in (0, 1) (or none), got {v}")
            elif f.name == "open_fractions":
                if not v or not all(0 <= a < 2 for a in v):
                    raise ValueError(f"`open_fractions` must be values in [0, 2), got {v}")
            elif f.name == "refine_fractions":
                if not v or not all(0 < a < b < 1 for a, b in zip(v, v[1:] + (0.999,))):
                    raise ValueError(f"`refine_fractions` must be increasing values in (0, 1), got {v}")
            elif isinstance(v, tuple) and not (0 < v[0] < v[1]):
                raise ValueError(f"`{f.name}` must be (low, high) with 0 < low < high, got {v}")
        if self.crossing is not None and not isinstance(self.crossing, CrossingConfig):
            raise TypeError(f"`crossing` must be a CrossingConfig or None, got {type(self.crossing).__name__}")
        if self.acceptance is not None and not isinstance(self.acceptance, AcceptanceModel):
            raise TypeError(f"`acceptance` must be an AcceptanceModel or None, got {type(self.acceptance).__name__}")
        if self.acceptance is not None:
            mine = {k: getattr(self, k) for k in self.acceptance.candidates}
            if mine != dict(self.acceptance.candidates):
                raise ValueError(f"the acceptance model was fitted on the candidates of {dict(self.acceptance.candidates)}, "
                                 f"this config makes {mine}: use `NirConfig.with_acceptance(model)` "
                                 "(or `acceptance=None` for the hand-set thresholds)")
        if not isinstance(self.grow_ends, (bool, np.bool_)):
            raise TypeError(f"`grow_ends` must be True or False, got {self.grow_ends!r}")
        for name, hi in (("grow_reach", 10.0), ("grow_fraction", 1.0), ("grow_gate", 10.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0 < v < hi):
                raise ValueError(f"`{name}` must be a number in (0, {hi:g}), got {v!r}")
        if self.shadow_trim is not None and not isinstance(self.shadow_trim, ShadowTrimConfig):
            raise TypeError(f"`shadow_trim` must be a ShadowTrimConfig or None, got {type(self.shadow_trim).__name__}")
        if not (self.split_step > 1 and self.split_steps >= 0 and 0 < self.touch_width_ratio <= 1):
            raise ValueError("need `split_step` > 1, `split_steps` >= 0, 0 < `touch_width_ratio` <= 1")
        if self.select not in ("first", "best"):
            raise ValueError(f"`select` must be 'first' or 'best', got {self.select!r}")
        if not 0 <= self.nms_overlap < 1:
            raise ValueError(f"`nms_overlap` must be in [0, 1), got {self.nms_overlap}")
        if self.edge_refiner is not None and not (isinstance(self.edge_refiner, str) and self.edge_refiner):
            raise ValueError(f"`edge_refiner` must be 'shipped', a file path or None, got {self.edge_refiner!r}")
        if not 0 < self.min_darkness < self.max_darkness <= 1:
            raise ValueError("need 0 < `min_darkness` < `max_darkness` <= 1, "
                             f"got {self.min_darkness}, {self.max_darkness}")


class NirSegmenter:
    """Dark, elongated, textured regions against the local leaf brightness (see module doc).

    Parameters
    ----------
    config : NirConfig, optional
    scale : ScaleHint, optional
        Focal length (px) and depth range (mm); replaces ``config.scale``.
    keep_all : bool
        Return every refined candidate, not only accepted ones (diagnostics);
        `last_features` lists their features, ``"ok"`` tells acceptance.
    workers : int, optional
        Processes that refine a frame's candidates: 2 shares them with a
        helper process on a second core (`pestloc.helper`; the
        same result), 1 keeps them in this one. Default: ``PESTLOC_WORKERS``,
        else 2 on a machine with two or more CPUs.

    Examples
    --------
    >>> img = np.full((200, 300), 150, np.uint8)
    >>> NirSegmenter().segment(img)
    []
    """

    def __init__(self, config: NirConfig | None = None, *, scale: ScaleHint | None = None,
                 keep_all: bool = False, workers: int | None = None) -> None:
        if workers is not None and not (isinstance(workers, (int, np.integer)) and workers >= 1):
            raise ValueError(f"`workers` must be a whole number >= 1, got {workers!r}")
        self.workers = default_workers() if workers is None else int(workers)
        cfg = config or NirConfig()
        if scale is not None:
            cfg = replace(cfg, scale=scale)
        self.config = cfg
        self.keep_all = keep_all
        self.last_features: list[dict] = []
        self.last_prefilter: list[dict] = []
        k = int(round(cfg.background_kernel_mm * cfg.scale.focal_px / cfg.scale.depth_range_mm[0]
                      * cfg.detect_scale)) | 1
        self._bg_kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
        self._bands = cfg.acceptance is not None and cfg.acceptance.uses_bands   # band features needed
        self._edge = None
        if cfg.edge_refiner is not None:
            from .edge_refiner import EdgeRefiner
            self._edge = EdgeRefiner(None if cfg.edge_refiner == "shipped" else cfg.edge_refiner)

    # ------------------------------------------------------------ public
    def candidates(self, image: NDArray[np.uint8]) -> list[tuple[Instance, dict]]:
        """Every refined candidate that passes the shape filters, accepted or not, with its features.

        The candidates are those that `segment` decides on (the same seeds
        and pieces); each mask is cast-shadow trimmed as an accepted one
        would be, and ``features["ok"]`` tells whether `segment` accepts it.
        With ``select="best"``, ``features["untrimmed"]`` is the untrimmed
        `Instance`, which the non-maximum suppression compares, and
        ``"refine_fraction"`` / ``"open_fraction"`` say which cut made it.
        This is the training data of `pestloc.segmentation.acceptance`.
        """
        out = self._segment(image, collect=True)
        return [(inst, ft) for inst, ft in zip(out, self.last_features)
                if not ft.get("shape_only") and self._shape_ok(ft)]

    def segment(self, image: NDArray[np.uint8]) -> list[Instance]:
        """Larva instances of one ``(H, W)`` grey (or BGR) uint8 image, as mask crops."""
        grey = check_image(image)           # once: `_segment` takes a grey frame as it is
        out = self._segment(grey)
        cfg = self.config
        if cfg.grow_ends and not self.keep_all:   # ends cut short grown back (`config.grow_ends`; on two
            out = grow_ends(self, grey, out)        # processes where it pays, `seed_jobs`)
        if self._edge is not None:          # the rims re-decided (`config.edge_refiner`)
            out = self._edge(grey, out)
        return out

    def _segment(self, image: NDArray[np.uint8], collect: bool = False) -> list[Instance]:
        """`segment`; with `collect`, every refined piece, the shape-passing ones trimmed (`candidates`)."""
        grey = check_image(image)
        cfg = self.config
        H, W = grey.shape
        f = cfg.scale.focal_px
        z0, z1 = cfg.scale.depth_range_mm
        ds = cfg.detect_scale
        small = grey if ds == 1 else cv2.resize(grey, (max(int(round(W * ds)), 1), max(int(round(H * ds)), 1)),
                                                interpolation=cv2.INTER_AREA)
        sm = cv2.GaussianBlur(small, (0, 0), max(cfg.blur_sigma_px * ds, 0.5))
        bg = cv2.morphologyEx(sm, cv2.MORPH_CLOSE, self._bg_kernel)
        leaf = float(_percentile(sm[::4, ::4].ravel(), 90))
        floor = max(cfg.background_floor_dn, cfg.min_background * leaf)
        # relative darkness in 1/255 steps, uint8, with OpenCV's saturating arithmetic; 0 where
        # bg < floor (bg is an integer, so bg >= floor is bg >= ceil(floor))
        d8 = cv2.divide(cv2.subtract(bg, sm), cv2.max(bg, int(np.ceil(floor))), scale=255)
        cv2.bitwise_and(d8, cv2.compare(bg, float(np.ceil(floor)), cv2.CMP_GE), dst=d8)
        thr = self._threshold(d8)
        weak = cv2.bitwise_and(cv2.inRange(d8, int(np.ceil(thr * cfg.hysteresis_ratio * 255)),
                                           int(cfg.max_darkness * 255)), 1)
        n, lab, st, lv, dv = _components(weak, d8)
        self.last_features = []
        self.last_prefilter = []
        if n <= 1:
            return []
        seeded = np.bincount(lv[dv >= int(np.ceil(thr * 255))], minlength=n) > 0
        big = (st[:, cv2.CC_STAT_AREA] >= 0.5 * cfg.area_mm2[0] * (f / z1 * ds) ** 2) & seeded
        big[0] = False
        mean_dark = np.bincount(lv, weights=dv, minlength=n) / np.maximum(st[:, 4], 1) / 255.0
        mean_dark[~big] = 0.0
        amin, amax = cfg.area_mm2[0] * (f / z1) ** 2, cfg.area_mm2[1] * (f / z0) ** 2
        lmin = cfg.length_mm[0] * f / z1
        out = []
        seeds = []                                    # (low-res box x, y, w, h; seed crop; threshold used)
        stl = st.tolist()
        seeded_l, mean_l = seeded.tolist(), mean_dark.tolist()
        for i in range(1, n):
            x, y, w, h, a = stl[i]
            a /= ds ** 2
            if a < 0.1 * amin and not self.keep_all:
                continue
            seeded_i = seeded_l[i]
            if seeded_i and a > 2.0 * amax and cfg.split_steps > 0:
                seeds += self._split_big(d8[y:y + h, x:x + w], lab[y:y + h, x:x + w] == i, (x, y),
                                         thr * cfg.hysteresis_ratio, amin * ds ** 2, amax * ds ** 2, lmin * ds)
                continue
            why = ("unseeded" if not seeded_i else "lowres_area" if not 0.5 * amin <= a <= 2.0 * amax
                   else "lowres_darkness" if mean_l[i] < cfg.prefilter_darkness
                   else "lowres_length" if max(w, h) / ds < 0.6 * lmin else None)
            if why is not None:
                if self.keep_all and a >= 0.1 * amin:
                    self.last_prefilter.append(dict(reason=why, bbox_px=(int(x / ds), int(y / ds),
                                                                         int(np.ceil(w / ds)), int(np.ceil(h / ds)))))
                continue
            seeds.append(((x, y, w, h), lab[y:y + h, x:x + w] == i, 0.0))
        jobs = [self._seed_job(grey, bg, box, seed, t_used * cfg.split_refine_ratio) for box, seed, t_used in seeds]
        for found in refine_seeds(self, jobs, thr, floor, collect):   # on two cores where it pays (`helper`)
            for inst, feat in found:
                out.append(inst)
                self.last_features.append(feat)
        if cfg.select == "best":
            out, self.last_features = self._choose(out, self.last_features, collect)
        return out

    def _choose(self, insts: list[Instance], feats: list[dict], collect: bool):
        """``select="best"``: non-maximum suppression over the accepted pieces, then their shadow trim.

        Every refine / open fraction has made its pieces of each seed (untrimmed,
        ``feat["_raw"]``); the accepted ones are ranked by score and a piece
        overlapping a kept one by more than ``nms_overlap`` of the smaller is
        dropped (``"suppressed"``). Winners are trimmed; with `collect`, every
        shape-passing piece is (its untrimmed instance in ``feat["untrimmed"]``).
        """
        cfg = self.config
        ok = [i for i, ft in enumerate(feats) if ft["ok"]]
        kept = {ok[k] for k in non_max_suppression([insts[i] for i in ok], [insts[i].score for i in ok],
                                                   cfg.nms_overlap)}
        out_i, out_f = [], []
        for i, (inst, ft) in enumerate(zip(insts, feats)):
            raw = ft.pop("_raw", None)
            if ft["ok"] and i not in kept:
                ft["ok"] = False
                ft["suppressed"] = True
            shaped = not ft.get("shape_only") and self._shape_ok(ft)
            if not (ft["ok"] or self.keep_all or collect and shaped):
                continue
            if raw is not None and (ft["ok"] or collect and shaped):
                if collect:
                    ft["untrimmed"] = inst
                inst = self._instance(*raw, ft, inst.score, trim=True)
            out_i.append(inst)
            out_f.append(ft)
        return out_i, out_f

    def _split_big(self, d8c, comp, xy, t0, amin, amax, lmin):
        """Seeds inside a low-res component too big for one larva (larvae joined by a shadow).

        The darkness threshold is raised in ``split_step`` steps inside the
        component (a component tree, as in MSER) until its pieces are larva
        sized; each such piece, darker on average than ``prefilter_darkness``
        and long enough, is a seed refined with at least that threshold.
        Areas and lengths are in low-res pixels.
        """
        cfg = self.config
        out = []
        todo = [(comp, t0)]
        while todo:
            region, t = todo.pop()
            for _ in range(cfg.split_steps):
                t *= cfg.split_step
                if t >= cfg.max_darkness:
                    break
                sub = (region & (d8c >= int(np.ceil(t * 255)))).astype(np.uint8)
                n, lab, st, _ = cv2.connectedComponentsWithStats(sub, connectivity=8)
                pieces = [j for j in range(1, n) if st[j, cv2.CC_STAT_AREA] >= 0.5 * amin]
                if not pieces:
                    break
                if len(pieces) == 1 and st[pieces[0], cv2.CC_STAT_AREA] > 2.0 * amax:
                    region = lab == pieces[0]
                    continue
                for j in pieces:
                    piece = lab == j
                    x, y, w, h = (int(v) for v in st[j, :4])
                    if st[j, cv2.CC_STAT_AREA] > 2.0 * amax:
                        todo.append((piece, t))
                    elif (max(w, h) >= 0.6 * lmin
                          and float(d8c[piece].mean()) / 255.0 >= cfg.prefilter_darkness):
                        out.append(((xy[0] + x, xy[1] + y, w, h), piece[y:y + h, x:x + w], t))
                break
        return out

    # ----------------------------------------------------------- helpers
    def _threshold(self, d8: NDArray[np.uint8]) -> float:
        """Otsu's threshold of the relative darkness (over the non-flat pixels), floored."""
        cfg = self.config
        sample = d8[::2, ::2]
        sample = sample[sample > 10]
        if sample.size < 16:
            return 1.0
        otsu = cv2.threshold(sample.reshape(1, -1), 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)[0] / 255.0
        return float(max(otsu, cfg.min_darkness))

    def _refine(self, job: SeedJob, thr: float, floor: float, collect: bool = False):
        """Accepted full-resolution (instance, features) of one low-res seed (`_seed_job`).

        ``job.box`` is the seed's low-res box, ``job.seed_lr`` its mask there.
        The mask is the region darker than ``refine_fractions[0]`` of the
        candidate's level (and than ``job.t_min``, the threshold that split it
        off a bigger component); when no piece of it passes the filters,
        the next, higher fractions are tried (lighter attached shadows and
        touching neighbours then come apart). A job holds every pixel that
        this reads, so it runs as well in the helper process (`helper`).
        """
        cfg = self.config
        t_min = job.t_min
        crop = self._crop(job, floor)
        if crop is None:
            return []
        (X0, Y0), s, bgu, d, seed = crop
        level = float(_percentile(d[seed], 75))
        f, z1 = cfg.scale.focal_px, cfg.scale.depth_range_mm[1]
        amin = cfg.area_mm2[0] * (f / z1) ** 2        # as in `_shape_checks`
        first: list = []                              # "first": the first fraction's pieces; "best": all
        best = cfg.select == "best"
        for frac in cfg.refine_fractions:
            t = max(frac * level, 0.5 * thr * cfg.hysteresis_ratio, t_min)
            n2, lab2 = cv2.connectedComponents(cv2.inRange(d, t, cfg.max_darkness), connectivity=8)
            if n2 <= 1:
                break
            on_seed = np.bincount(lab2[seed], minlength=n2)
            on_seed[0] = 0
            if on_seed.max() == 0:                    # nothing this dark touches the seed (nor at higher ones)
                break
            if best:           # every fraction: the component(s) most on the seed, as a config of that
                # fraction alone would choose (the "first" rule's later fractions take every component
                # half on the seed instead; "best" was fitted and measured with this one)
                first += self._refine_at(lab2, np.flatnonzero(on_seed == on_seed.max()), d, s, bgu,
                                         level, (X0, Y0), amin, collect, frac)
                continue
            if frac == cfg.refine_fractions[0]:
                chosen = np.flatnonzero(on_seed == on_seed.max())
            else:
                chosen = np.flatnonzero(on_seed >= np.maximum(0.5 * np.bincount(lab2.ravel(), minlength=n2), 1))
            masks: dict = {}                          # j -> (window, closed and filled mask there)
            for open_fraction in cfg.open_fractions:
                found = []
                for j in chosen:
                    if j not in masks:
                        masks[j] = self._component_mask(lab2, j)
                    (wx, wy), mask = masks[j]
                    if not (self.keep_all or collect) and cv2.countNonZero(mask.view(np.uint8)) < amin:
                        continue                      # every piece (a subset) would fail the area filter
                    win = (slice(wy, wy + mask.shape[0]), slice(wx, wx + mask.shape[1]))
                    found += self._pieces(mask, d[win], s[win], bgu[win], level, open_fraction,
                                          (X0 + wx, Y0 + wy), collect)
                if not first:
                    first = found
                if any(f["ok"] for _, f in found):
                    return found if self.keep_all or collect else [r for r in found if r[1]["ok"]]
        if best:
            return first if self.keep_all or collect else [r for r in first if r[1]["ok"]]
        return first if self.keep_all or collect else []

    def _refine_at(self, lab2, chosen, d, s, bgu, level, xy, amin, collect, frac) -> list:
        """``select="best"``: the pieces of components `chosen` of `lab2` at every open fraction, untrimmed."""
        out = []
        masks = {j: self._component_mask(lab2, j) for j in chosen}
        memos: dict = {j: {} for j in chosen}
        for open_fraction in self.config.open_fractions:
            for j, ((wx, wy), mask) in masks.items():
                if not (self.keep_all or collect) and cv2.countNonZero(mask.view(np.uint8)) < amin:
                    continue
                win = (slice(wy, wy + mask.shape[0]), slice(wx, wx + mask.shape[1]))
                out += self._pieces(mask, d[win], s[win], bgu[win], level, open_fraction,
                                    (xy[0] + wx, xy[1] + wy), collect, tag=(frac, open_fraction), memo=memos[j])
        return out

    def _seed_job(self, grey, bg, box, seed_lr, t_min: float) -> SeedJob:
        """A low-res seed and the windows of the frame (full-res `grey`, low-res `bg`) that `_refine` reads.

        The full-resolution window is the seed's box padded by half the
        widest body (and clipped to the frame); the low-res one covers it.
        The windows are views of the frame.
        """
        cfg = self.config
        H, W = grey.shape
        ds = cfg.detect_scale
        pad = int(np.ceil(cfg.width_mm[1] * cfg.scale.focal_px / cfg.scale.depth_range_mm[0] * 0.5)) + 4
        x, y, w, h = box
        X0, Y0 = max(int(x / ds) - pad, 0), max(int(y / ds) - pad, 0)
        X1, Y1 = min(int((x + w) / ds) + pad, W), min(int((y + h) / ds) + pad, H)
        lx0, ly0 = int(X0 * ds), int(Y0 * ds)
        lx1, ly1 = min(int(np.ceil(X1 * ds)) + 1, bg.shape[1]), min(int(np.ceil(Y1 * ds)) + 1, bg.shape[0])
        return SeedJob(tuple(box), seed_lr, float(t_min), (X0, Y0), grey[Y0:Y1, X0:X1], (lx0, ly0),
                       bg[ly0:ly1, lx0:lx1])

    def _crop(self, job: SeedJob, floor):
        """Full-resolution arrays of a seed job's window.

        Returns ``(X0, Y0)``, the smoothed image ``s``, the upsampled
        background ``bgu``, the relative darkness ``d`` (float32) and the
        seed mask there; None when the seed vanishes at full resolution.
        """
        cfg = self.config
        ds = cfg.detect_scale
        x, y, w, h = job.box
        (X0, Y0), (lx0, ly0) = job.xy, job.xy_lowres
        s = cv2.GaussianBlur(job.grey, (0, 0), cfg.blur_sigma_px).astype(np.float32)
        # full-res pixel u sits at low-res (u + 0.5) * ds - 0.5
        M = np.array([[ds, 0, (X0 + 0.5) * ds - 0.5 - lx0], [0, ds, (Y0 + 0.5) * ds - 0.5 - ly0]], np.float32)
        size = (job.grey.shape[1], job.grey.shape[0])
        bgu = cv2.warpAffine(job.bg.astype(np.float32), M, size,
                             flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REPLICATE)
        seed_c = np.zeros(job.bg.shape, np.uint8)
        sy, sx = y - ly0, x - lx0
        seed_lr = job.seed_lr
        seed_c[sy:sy + h, sx:sx + w] = seed_lr[:seed_c.shape[0] - sy, :seed_c.shape[1] - sx]
        seed = cv2.warpAffine(seed_c, M, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP).view(bool)
        if not seed.any():
            return None
        d = bgu - s
        d /= np.maximum(bgu, floor)
        if cv2.minMaxLoc(bgu)[0] < floor:
            d[bgu < floor] = 0
        return (X0, Y0), s, bgu, d, seed

    def _component_mask(self, lab2: NDArray[np.int32], j: int):
        """Label `j` of `lab2`, closed and its small holes filled, in a window around it.

        Returns the window's ``(x, y)`` in `lab2` and the mask there. The
        window reaches beyond the label's box by more than any later
        operation looks (closing, the opening of `_split`, the high-pass
        of `_features`), so its results equal those on the whole of
        `lab2`; it starts at even coordinates so that connected
        components (2x2 blocks) number pieces in the same order.
        """
        bx, by, bw, bh = cv2.boundingRect((lab2 == j).view(np.uint8))
        # the opening disc is < open_fraction * body width + 2, and the body fits in the box (+1 at
        # the border of lab2, where the closing may add a row)
        m = max(_HP_RADIUS + 1, int(max(self.config.open_fractions) * (min(bw, bh) + 2) / 2) + 3)
        x0, y0 = max(bx - m, 0) & ~1, max(by - m, 0) & ~1
        x1, y1 = min(bx + bw + m, lab2.shape[1]), min(by + bh + m, lab2.shape[0])
        comp = (lab2[y0:y1, x0:x1] == j).view(np.uint8)
        return (x0, y0), _fill_small_holes(cv2.morphologyEx(comp, cv2.MORPH_CLOSE, _DISC3))

    def _pieces(self, mask, d, s, bgu, level, open_fraction, xy, collect=False, tag=None, memo=None) -> list:
        """(instance, features) of each piece of a closed mask after the opening (window arrays).

        ``xy`` is the window's offset in the image. With `tag` (``select="best"``:
        the refine and open fractions, kept in the features) the pieces are not
        trimmed here: `_choose` trims the ones it keeps (``feat["_raw"]``).
        `memo`, a dict kept for one mask over several open fractions, holds
        what does not depend on the fraction (its distances, its crossing split).
        """
        cfg = self.config
        parts, pre = self._split(mask, open_fraction, memo)
        if cfg.crossing is not None:
            if memo is not None and "bodies" in memo:
                bodies = memo["bodies"]
            else:
                bodies = split_crossing(mask, cfg.crossing)
                if memo is not None:
                    memo["bodies"] = bodies
            if bodies is not None:
                split = [q for b in bodies for q in self._split(b, open_fraction)[0]]
                if all(self._shape_ok(_shape(q.view(np.uint8), level)) for q in split):
                    parts, pre = split, None
        if len(parts) == 1 and cfg.touch_fractions:
            parts = self._split_touching(parts[0], d, level)
        out = []
        for part in parts:
            feat = _features(part, d, s, bgu, level, None if self.keep_all else self._shape_ok,
                             pre if part is mask else None,     # the unsplit mask: reuse its distances
                             bands=self._bands or collect)
            feat["ok"] = self._accept(feat)
            score = feat.get("acceptance")          # the learned probability, else the darkness level's
            if score is None:
                score = float(np.clip((feat["level"] - 0.3) / 0.4, 0.0, 1.0))
            if tag is not None:
                feat["refine_fraction"], feat["open_fraction"] = tag
                feat["_raw"] = (part, d, xy)
                out.append((self._instance(part, d, xy, feat, score, trim=False), feat))
                continue
            trim = feat["ok"] or collect and not feat.get("shape_only") and self._shape_ok(feat)
            out.append((self._instance(part, d, xy, feat, score, trim=trim), feat))
        return out

    def _instance(self, part, d, xy, feat: dict, score: float, *, trim: bool) -> Instance:
        """The `Instance` of a window mask `part` at window offset `xy`, cast-shadow trimmed if `trim`."""
        if trim and self.config.shadow_trim is not None:
            part, feat["shadow_trim"] = trim_cast_shadow(part, d, self.config.shadow_trim)
        xx0, yy0, ww, hh = cv2.boundingRect(part.view(np.uint8))
        return Instance(part[yy0:yy0 + hh, xx0:xx0 + ww].copy(), (xy[0] + xx0, xy[1] + yy0), score)

    def _split_touching(self, mask: NDArray[np.bool_], d: NDArray, level: float) -> list[NDArray[np.bool_]]:
        """Split larvae lying side by side or end to end by the lighter seam between them.

        Cores darker than ``touch_fractions`` of the level are opened with a
        3x3 disc; two or more big cores become markers of a watershed of the
        darkness inside the mask. The split is kept when every piece is larva
        shaped (`_shape_ok`) and the pieces are narrower than the whole
        (ratio below ``touch_width_ratio``) or the whole fails the shape filters.
        """
        cfg = self.config
        area = float(mask.sum())
        m8 = mask.astype(np.uint8)
        for frac in cfg.touch_fractions:
            core = cv2.morphologyEx((mask & (d >= frac * level)).astype(np.uint8), cv2.MORPH_OPEN, _DISC3)
            n, lab, st, _ = cv2.connectedComponentsWithStats(core, connectivity=4)
            big = [j for j in range(1, n) if st[j, cv2.CC_STAT_AREA] >= cfg.min_part_fraction * area]
            if len(big) < 2:
                continue
            markers = np.zeros(mask.shape, np.int32)
            for k, j in enumerate(big, start=1):
                markers[lab == j] = k
            markers[~mask] = len(big) + 1
            elev = np.clip(255.0 * (1.0 - d / max(level, 1e-6)), 0, 255).astype(np.uint8)
            cv2.watershed(cv2.cvtColor(elev, cv2.COLOR_GRAY2BGR), markers)
            parts = [(markers == k) & mask for k in range(1, len(big) + 1)]
            shapes = [_shape(p.astype(np.uint8), level) for p in parts]
            if not all(self._shape_ok(f) for f in shapes):
                continue
            whole = _shape(m8, level)
            narrower = max(f["width_px"] for f in shapes) < cfg.touch_width_ratio * whole["width_px"]
            if narrower or not self._shape_ok(whole):
                return parts
        return [mask]

    def _split(self, mask: NDArray[np.bool_], open_fraction: float, memo: dict | None = None):
        """Open the mask with a disc of `open_fraction` of the body width; one part per big piece.

        Bands thinner than the body (leaf-edge shadows, veins touching the
        larva) and narrow necks (larvae touching end to side) are cut; a
        capsule-shaped body wider than the disc survives the opening intact.
        Returns the parts (``[mask]`` itself when uncut) and the mask's
        inner distance, ridge and median ridge distance (None when not
        computed), which `_features` reuses.
        """
        cfg = self.config
        m8 = mask.view(np.uint8)
        if memo is not None and "dist" in memo:
            dist, ridge = memo["dist"]
        else:
            dist = _inner_distance(m8)
            ridge = _ridge(dist)
            if memo is not None:
                memo["dist"] = dist, ridge
        if open_fraction <= 0 or not ridge.any():
            return [mask], (dist, ridge, None)
        half = float(_median(dist[ridge]))
        pre = (dist, ridge, half)
        k = int(round(open_fraction * 2.0 * half)) | 1
        if k < 3:
            return [mask], pre
        opened = cv2.morphologyEx(m8, cv2.MORPH_OPEN, _disc(k))
        n, lab = cv2.connectedComponents(opened, connectivity=8)
        min_px = cfg.min_part_fraction * float(cv2.countNonZero(m8))
        if n == 2:                                     # one piece (the usual case)
            return ([lab == 1] if cv2.countNonZero(opened) >= min_px else [mask]), pre
        sizes = np.bincount(lab.ravel(), minlength=n)
        parts = [lab == j for j in range(1, n) if sizes[j] >= min_px]
        return parts or [mask], pre

    def _shape_checks(self, ft: dict) -> dict[str, bool]:
        """Shape filters in physical units over the whole depth range, and the darkness level."""
        cfg = self.config
        f = cfg.scale.focal_px
        z0, z1 = cfg.scale.depth_range_mm
        amin, amax = cfg.area_mm2[0] * (f / z1) ** 2, cfg.area_mm2[1] * (f / z0) ** 2
        wmin, wmax = cfg.width_mm[0] * f / z1, cfg.width_mm[1] * f / z0
        lmin, lmax = cfg.length_mm[0] * f / z1, cfg.length_mm[1] * f / z0
        return {"area": amin <= ft["area_px"] <= amax, "width": wmin <= ft["width_px"] <= wmax,
                "length": lmin <= ft["length_px"] <= lmax, "elongation": ft["elongation"] >= cfg.min_elongation,
                "level": ft["level"] >= cfg.min_level}

    def _shape_ok(self, ft: dict) -> bool:
        return all(self._shape_checks(ft).values())

    def _accept(self, ft: dict) -> bool:
        """Shape filters, then the learned acceptance (or the appearance filters; module doc)."""
        return not self.failed_filters(ft)

    def _acceptance(self, ft: dict) -> float:
        """The learned larva probability of a shape-passing candidate (kept in ``ft["acceptance"]``)."""
        if "acceptance" not in ft:
            ft["acceptance"] = self.config.acceptance.score(ft, self.config.scale)
        return ft["acceptance"]

    def cascade_accepts(self, ft: dict) -> bool:
        """Whether the hand-set rule (shape and appearance thresholds, no learned model) accepts `ft`."""
        return (not ft.get("shape_only") and self._shape_ok(ft)
                and all(self._appearance_checks(ft).values()))

    def failed_filters(self, ft: dict) -> list[str]:
        """Names of the filters that features `ft` fail (empty: accepted); for diagnostics.

        With a learned model (``config.acceptance``) a shape-passing
        candidate below its threshold fails ``"acceptance"``.
        """
        cfg = self.config
        checks = self._shape_checks(ft)
        if not ft.get("shape_only"):
            if cfg.acceptance is None:
                checks.update(self._appearance_checks(ft))
            elif all(checks.values()):
                checks["acceptance"] = self._acceptance(ft) >= cfg.acceptance.threshold
        bad = [k for k, v in checks.items() if not v] + (["suppressed"] if ft.get("suppressed") else [])
        return bad or (["appearance_skipped"] if ft.get("shape_only") else [])

    def _appearance_checks(self, ft: dict) -> dict[str, bool]:
        """The hand-set appearance filters (module doc), by name."""
        cfg = self.config
        return {"median_darkness": ft["median_darkness"] <= cfg.max_median_darkness,
                "darkness_std": (ft["darkness_std"] >= cfg.min_darkness_std
                                 or (ft["shading"] >= cfg.min_shading
                                     and ft["darkness_std"] >= cfg.min_darkness_std_shaded)),
                "texture": ft["texture"] >= cfg.min_texture,
                "body_cue": ft["shading"] >= cfg.cue_min_shading or ft["texture"] >= cfg.cue_min_texture,
                "width_cv": ft["width_cv"] <= cfg.max_width_cv,
                "edge_sharpness": ft["edge_sharpness"] >= cfg.min_edge_sharpness}


def non_max_suppression(instances: list[Instance], scores, max_overlap: float) -> list[int]:
    """Indices of `instances` kept, highest score first: each overlaps no kept one by more than `max_overlap`.

    The overlap of two masks is their intersection over the smaller one's
    area. Ties keep the earlier instance.

    >>> a = Instance(np.ones((4, 4), bool), (0, 0), 0.9)
    >>> b = Instance(np.ones((4, 4), bool), (2, 0), 0.8)     # half of it on `a`
    >>> non_max_suppression([a, b], [0.9, 0.8], 0.3), non_max_suppression([a, b], [0.9, 0.8], 0.5)
    ([0], [0, 1])
    """
    order = sorted(range(len(instances)), key=lambda i: -float(scores[i]))
    areas = [int(np.count_nonzero(m.mask)) for m in instances]
    kept: list[int] = []
    for i in order:
        a = instances[i]
        (ax, ay), (ah, aw) = a.offset_xy, a.mask.shape
        for k in kept:
            b = instances[k]
            (bx, by), (bh, bw) = b.offset_xy, b.mask.shape
            x0, y0, x1, y1 = max(ax, bx), max(ay, by), min(ax + aw, bx + bw), min(ay + ah, by + bh)
            if x1 <= x0 or y1 <= y0:
                continue
            inter = np.count_nonzero(a.mask[y0 - ay:y1 - ay, x0 - ax:x1 - ax] & b.mask[y0 - by:y1 - by, x0 - bx:x1 - bx])
            if inter > max_overlap * max(min(areas[i], areas[k]), 1):
                break
        else:
            kept.append(i)
    return kept


def _components(mask01: NDArray[np.uint8], values: NDArray[np.uint8]):
    """``cv2.connectedComponentsWithStats`` of a sparse 0/1 mask, 8-connected, faster.

    OpenCV's statistics pass over every pixel (14 ms on a 1536x1024 mask
    with 4 % on, against 2.5 ms for the labels alone); here they come from
    the on pixels only. Returns ``n, labels, stats`` (x, y, w, h, area per
    label as OpenCV's; row 0, the background, left zero), and the labels
    and `values` of the on pixels in raster order.
    """
    n, lab = cv2.connectedComponents(mask01, connectivity=8)
    st = np.zeros((n, 5), np.int32)
    if n <= 1:
        return n, lab, st, np.zeros(0, np.int32), np.zeros(0, values.dtype)
    on = mask01.view(bool)
    lv, dv = lab[on], values[on]
    xy = cv2.findNonZero(mask01).reshape(-1, 2)        # raster order, as lab[on]
    x0, y0 = np.full(n, mask01.shape[1], np.int32), np.full(n, mask01.shape[0], np.int32)
    x1, y1 = np.full(n, -1, np.int32), np.full(n, -1, np.int32)
    np.minimum.at(x0, lv, xy[:, 0])
    np.maximum.at(x1, lv, xy[:, 0])
    np.minimum.at(y0, lv, xy[:, 1])
    np.maximum.at(y1, lv, xy[:, 1])
    st[1:, 0], st[1:, 1] = x0[1:], y0[1:]
    st[1:, 2], st[1:, 3] = x1[1:] - x0[1:] + 1, y1[1:] - y0[1:] + 1
    st[:, 4] = np.bincount(lv, minlength=n)
    st[0, 4] = 0
    return n, lab, st, lv, dv


_HP_RADIUS = 12                                  # of the sigma-3 float Gaussian of `_features` (25 taps)
_DISC3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (3, 3))
_SQUARE3 = np.ones((3, 3), np.uint8)


def _median(v: NDArray[np.float32]) -> np.float32:
    """``np.median`` of a 1-D float32 array, bit for bit, at half its overhead (it runs ~5x per candidate)."""
    k = v.size // 2
    if v.size == 0:
        return np.median(v)                           # nan, with numpy's warning
    if v.size % 2:
        return np.partition(v, k)[k]
    p = np.partition(v, (k - 1, k))
    return (p[k - 1] + p[k]) * np.float32(0.5)      # np.mean of two float32: their float32 sum, halved


def _percentile(v: NDArray, q: float):
    """``np.percentile(v, q)`` (its default, linear method) of a 1-D float or integer array: the same value.

    The same bits and dtype (tested), up to the sign of a zero; integer
    input gives a Python float where NumPy gives a float64 of the same value.

    NumPy's own spends most of its time on bookkeeping for the general
    case; this one partitions and interpolates as it does.
    """
    n = v.size
    if n == 0 or not 0 <= q <= 100 or v.dtype.kind not in "fiu":
        return np.percentile(v, q)                    # numpy's result or error
    vi = (n - 1) * (q / 100)
    lo = math.floor(vi)
    hi = min(lo + 1, n - 1)
    flt = v.dtype.kind == "f"
    p = np.partition(v, sorted({lo, hi, n - 1}) if flt else sorted({lo, hi}))
    if flt and np.isnan(p[-1]):                       # NaNs sort last: numpy's NaN
        return np.percentile(v, q)
    a, b = p[lo], p[hi]
    g = vi - lo                                       # a weak Python float, as in numpy's `_lerp`
    if not flt:
        a, b = float(a), float(b)
    d = b - a
    return a + d * g if g < 0.5 else b - d * (1 - g)


@lru_cache(maxsize=64)
def _disc(k: int) -> NDArray[np.uint8]:
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


def _pad1(m8: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return cv2.copyMakeBorder(m8, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=0)


def _inner_distance(m8: NDArray[np.uint8], mask_size: int = 5) -> NDArray[np.float32]:
    """L2 (chamfer) distance of mask pixels to the background, the image border counting as background."""
    return cv2.distanceTransform(_pad1(m8), cv2.DIST_L2, mask_size)[1:-1, 1:-1]


def _ridge(dist: NDArray[np.float32]) -> NDArray[np.bool_]:
    """Local maxima of the inner distance deeper than 1 px: the mask's medial ridge."""
    return (dist >= cv2.dilate(dist, _SQUARE3)) & (dist > 1.0)


def _fill_small_holes(m8: NDArray[np.uint8]) -> NDArray[np.bool_]:
    """Fill the holes of a mask (specular stripes along the back) but not wide ones.

    A hole that holds a disc of half the body width (the inside of a curled
    larva's ring) stays open, so a curl keeps its band shape.
    """
    ff = _pad1(m8)
    cv2.floodFill(ff, None, (0, 0), 2)
    if cv2.countNonZero(ff) == ff.size:                    # no hole: ff is 1 (mask) or 2 (outside)
        return m8.astype(bool)
    filled = ff[1:-1, 1:-1] != 2
    holes = filled & (m8 == 0)
    dist = _inner_distance(m8, 3)
    half = float(dist.max())                               # about half the body width
    hd = _inner_distance(holes.view(np.uint8), 3)
    if hd.max() < 0.5 * half:
        return filled
    n, lab = cv2.connectedComponents(holes.view(np.uint8), connectivity=4)
    wide = np.zeros(n, bool)
    wide[np.unique(lab[hd >= 0.5 * half])] = True
    wide[0] = False
    return filled & ~wide[lab]


def _shape(m8: NDArray[np.uint8], level: float, dist: NDArray[np.float32] | None = None) -> dict:
    """Area, width (4 x mean inner distance: a long band of width w has mean distance w / 4),
    length and elongation of a mask in pixels; ``_dist`` is its distance transform (`dist`, if given)."""
    area = float(cv2.countNonZero(m8))
    if dist is None:
        dist = _inner_distance(m8)
    width = 4.0 * float(dist[m8 > 0].mean()) if area else 0.0
    return dict(area_px=area, width_px=width, length_px=area / max(width, 1.0),
                elongation=area / max(width, 1.0) ** 2, level=level, _dist=dist)


def _features(mask: NDArray[np.bool_], d: NDArray, s: NDArray, bgu: NDArray, level: float,
              shape_ok=None, pre=None, *, bands: bool = False) -> dict:
    """Shape and appearance features of one full-resolution candidate mask (pixels).

    ``shape_ok(features) -> bool``, when given, is called on the shape
    features first; appearance features are skipped (``shape_only``) if it
    fails. ``pre``, when given, is the mask's ``(inner distance, ridge,
    median ridge distance or None)`` (`NirSegmenter._split`). With `bands`,
    also the banding along the body (`pestloc.segmentation.bands`):
    ``band_periodicity`` and ``band_amplitude``, the latter over the
    candidate's contrast (background times level).
    The arrays may be any window holding the mask at least `_HP_RADIUS` + 1
    pixels from its edges (or touching only the edges of the whole image).
    """
    m8 = mask.view(np.uint8)
    shape = _shape(m8, level, None if pre is None else pre[0])
    dist = shape.pop("_dist")
    if shape_ok is not None and not shape_ok(shape):
        return dict(shape, shape_only=True)
    ridge = _ridge(dist) if pre is None else pre[1]
    wv = 2.0 * dist[ridge]
    core = dist > 2.0
    n_core = cv2.countNonZero(core.view(np.uint8))
    inner = d[core] if n_core > 10 else d[mask]
    bgl = max(float(_median(bgu[mask])), 1.0)
    texture = float(np.std(s[core] - cv2.GaussianBlur(s, (0, 0), 3.0)[core]) / bgl) if n_core > 10 else 0.0
    edge = cv2.subtract(m8, cv2.erode(m8, _SQUARE3)).view(bool)
    gm = np.hypot(cv2.Sobel(s, cv2.CV_32F, 1, 0)[edge], cv2.Sobel(s, cv2.CV_32F, 0, 1)[edge]) / 8.0
    sharp = float(_median(gm) / max(bgl * float(_median(inner)), 1.0))
    wcv = float(np.std(wv) / max(np.mean(wv), 1e-6)) if wv.size > 3 else 1.0
    if pre is not None and pre[2] is not None:
        half = pre[2]
    else:
        half = float(_median(dist[ridge])) if wv.size else 1.0
    rim = mask & (dist <= max(1.5, 0.35 * half))
    centre = dist >= max(1.5, 0.6 * half)
    shading = (float(d[rim].mean() - d[centre].mean())
               if cv2.countNonZero(rim.view(np.uint8)) and cv2.countNonZero(centre.view(np.uint8)) else 0.0)
    out = dict(shape, median_darkness=float(_median(d[mask])), darkness_std=float(np.std(inner)),
               texture=texture, edge_sharpness=sharp, width_cv=wcv, shading=shading)
    if bands:
        periodicity, amplitude = band_features(mask, s)
        out.update(band_periodicity=periodicity, band_amplitude=amplitude / max(bgl * level, 1.0))
    return out


def _shipped_acceptance() -> AcceptanceModel:
    from .acceptance import shipped_acceptance
    return shipped_acceptance()


def learned_nir(config: NirConfig | None = None, *, scale: ScaleHint | None = None,
                keep_all: bool = False) -> NirSegmenter:
    """`NirSegmenter` with a learned acceptance (``--segmenter nir-learned``, the same as ``nir`` since session 20).

    A `config` that has its own ``acceptance`` keeps it (and its candidate
    settings); one without gets the shipped model's (`NirConfig.with_acceptance`).
    """
    cfg = config or NirConfig()
    if cfg.acceptance is None:
        cfg = cfg.with_acceptance(_shipped_acceptance())
    return NirSegmenter(cfg, scale=scale, keep_all=keep_all)


def threshold_nir(config: NirConfig | None = None, *, scale: ScaleHint | None = None,
                  keep_all: bool = False) -> NirSegmenter:
    """`NirSegmenter` with the hand-set appearance thresholds (``--segmenter nir-thresholds``; the default before
    session 20): `config` with ``acceptance=None``."""
    return NirSegmenter(replace(config or NirConfig(), acceptance=None), scale=scale, keep_all=keep_all)


@dataclass(frozen=True)
class OtsuConfig:
    blur_sigma_px: float = 1.0
    area_px: tuple[int, int] = (150, 40000)


class OtsuSegmenter:
    """The plain baseline: global Otsu on the smoothed image, components, an area filter."""

    def __init__(self, config: OtsuConfig | None = None) -> None:
        self.config = config or OtsuConfig()

    def segment(self, image: NDArray[np.uint8]) -> list[Instance]:
        cfg = self.config
        grey = cv2.GaussianBlur(check_image(image), (0, 0), cfg.blur_sigma_px)
        _, dark = cv2.threshold(grey, 0, 1, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(dark, connectivity=8)
        keep = {i for i in range(1, n) if cfg.area_px[0] <= stats[i, cv2.CC_STAT_AREA] <= cfg.area_px[1]}
        return instances_from_labels(labels, keep=keep)
