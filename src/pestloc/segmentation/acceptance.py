"""A learned acceptance rule for `nir` candidates: which refined candidates are larvae.

The hand-set rule of `NirSegmenter` is a cascade of thresholds, one per
feature (docs/segmentation.md). Its features separate larvae from the
generator's distractors only together: a larva in a cast shadow is as flat as
soil seen through a hole, but its width is regular and its edge sharp.
`AcceptanceModel` is an L2-regularised logistic regression over the same
features and their pairwise products, fitted on labelled scenes (a candidate
is a larva when its mask has IoU >= 0.5 with a true one); `NirSegmenter`
accepts a candidate that passes the physical shape filters (area, width,
length, elongation, darkness level) when the model's probability reaches its
``threshold``. The probability is also the instance's score. The shipped
model is `NirSegmenter`'s default since session 20 (``acceptance=None``: the
hand-set cascade). A model records the candidate settings it was fitted on
(``candidates``: the refine and open fractions and ``select``), which
`NirConfig.with_acceptance` applies.

Features (`BASE_FEATURES`), per candidate: log area (mm²) and log width (mm)
at the middle of the depth range, log elongation, darkness level, median
darkness, darkness spread, log texture, edge sharpness, width variation and
shading. Lengths are converted to millimetres with the focal length, so a
model fitted for one camera carries over to another focal length. A model
may also use the banding along the body (`BAND_FEATURES`, session 21:
`pestloc.segmentation.bands`): the periodicity of the darkness along the
centre line and the log of its amplitude over the candidate's contrast.
A model lists the features it uses (``features``, `ALL_FEATURES` order);
the shipped one (since session 24) uses all twelve and accepts at 0.5.

`fit_acceptance` fits one (SciPy's L-BFGS-B on the exact loss and gradient);
`candidate_rows` labels a segmenter's candidates against true masks, and
`pestloc fit-nir` does both from COCO files (docs/segmentation.md). The model
shipped in ``pestloc/data/nir_acceptance.json`` was fitted on generator
scenes; its ``meta`` says how.

>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> X = rng.normal(size=(400, len(BASE_FEATURES)))
>>> y = (X[:, 3] + 0.5 * X[:, 4] > 0)
>>> m = fit_acceptance(X, y, threshold=0.5)
>>> float(np.mean((m.probability(X) >= 0.5) == y)) > 0.95
True
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import InputError
from .base import ScaleHint

BASE_FEATURES = ("log_area_mm2", "log_width_mm", "log_elongation", "level", "median_darkness",
                 "darkness_std", "log_texture", "edge_sharpness", "width_cv", "shading")
BAND_FEATURES = ("band_periodicity", "log_band_amplitude")   # NirSegmenter computes them when a model uses them
ALL_FEATURES = BASE_FEATURES + BAND_FEATURES
_FORMAT = "pestloc.nir_acceptance/1"
# the candidate settings of `NirConfig` a model is fitted on and applied with (`NirConfig.with_acceptance`)
CANDIDATE_KEYS = ("refine_fractions", "open_fractions", "select")
FIRST_CANDIDATES = MappingProxyType({"refine_fractions": (0.5,), "open_fractions": (0.6,), "select": "first"})
                                          # files without "candidates" (session 19's) were fitted on these,
                                          # NirConfig's defaults
BEST_CANDIDATES = MappingProxyType({"refine_fractions": (0.4, 0.5), "open_fractions": (0.0, 0.6), "select": "best"})
_TEXTURE_FLOOR = 1e-3


def base_features(features: list[dict], scale: ScaleHint,
                  names: tuple[str, ...] = BASE_FEATURES) -> NDArray[np.float64]:
    """``(N, len(names))`` features `names` (of `ALL_FEATURES`) of `NirSegmenter` feature dicts.

    The dicts need their appearance features, and ``band_periodicity`` and
    ``band_amplitude`` for `BAND_FEATURES`.
    """
    mm = 0.5 * (scale.depth_range_mm[0] + scale.depth_range_mm[1]) / scale.focal_px   # mm per px
    get = {"log_area_mm2": lambda f: np.log(max(f["area_px"], 1.0) * mm ** 2),
           "log_width_mm": lambda f: np.log(max(f["width_px"], 1e-3) * mm),
           "log_elongation": lambda f: np.log(max(f["elongation"], 1e-3)),
           "log_texture": lambda f: np.log(max(f["texture"], 0.0) + _TEXTURE_FLOOR),
           "log_band_amplitude": lambda f: np.log(max(f["band_amplitude"], 0.0) + _TEXTURE_FLOOR)}
    cols = [get.get(k, lambda f, k=k: f[k]) for k in names]
    return np.asarray([[c(f) for c in cols] for f in features], np.float64).reshape(-1, len(names))


def _check_features(names) -> tuple[str, ...]:
    names = tuple(names)
    if not names or len(set(names)) != len(names) or [k for k in ALL_FEATURES if k in names] != list(names):
        raise ValueError(f"`features` must be distinct names of {ALL_FEATURES}, in that order, got {names!r}")
    return names


def _expand(Bs: NDArray[np.float64], degree: int) -> NDArray[np.float64]:
    """Standardised base features, and for degree 2 their pairwise products (squares included)."""
    if degree == 1:
        return Bs
    iu = np.triu_indices(Bs.shape[1])
    return np.column_stack([Bs, (Bs[:, :, None] * Bs[:, None, :])[:, iu[0], iu[1]]])


@dataclass(frozen=True)
class AcceptanceModel:
    """Logistic regression over `BASE_FEATURES` (standardised) and, for ``degree`` 2, their products.

    ``probability(B) = sigmoid(((expand((B - base_mean) / base_std) - mean) / std) @ coef + intercept)``.
    """

    base_mean: tuple[float, ...]
    base_std: tuple[float, ...]
    mean: tuple[float, ...]
    std: tuple[float, ...]
    coef: tuple[float, ...]
    intercept: float
    threshold: float = 0.7
    degree: int = 2
    meta: dict = field(default_factory=dict, compare=False)
    candidates: Mapping = field(default_factory=lambda: dict(FIRST_CANDIDATES), hash=False)
    features: tuple[str, ...] = BASE_FEATURES

    def __post_init__(self) -> None:
        object.__setattr__(self, "features", _check_features(self.features))
        c = self.candidates
        try:
            if set(c) != set(CANDIDATE_KEYS):
                raise KeyError
            c = {"refine_fractions": tuple(float(v) for v in c["refine_fractions"]),
                 "open_fractions": tuple(float(v) for v in c["open_fractions"]), "select": str(c["select"])}
        except (KeyError, TypeError, ValueError):
            raise ValueError(f"`candidates` must give exactly {', '.join(CANDIDATE_KEYS)}, got {c!r}") from None
        rf, of = c["refine_fractions"], c["open_fractions"]
        if (c["select"] not in ("first", "best") or not rf or not of
                or not all(0 < a < b < 1 for a, b in zip(rf, rf[1:] + (0.999,))) or not all(0 <= a < 2 for a in of)):
            raise ValueError("`candidates` must give increasing refine fractions in (0, 1), open fractions in "
                             f"[0, 2) and a select of 'first' or 'best', got {c!r}")
        object.__setattr__(self, "candidates", MappingProxyType(c))     # read-only: models are shared
        nb = len(self.features)
        n = nb if self.degree == 1 else nb + nb * (nb + 1) // 2
        if self.degree not in (1, 2):
            raise ValueError(f"`degree` must be 1 or 2, got {self.degree}")
        if len(self.base_mean) != nb or len(self.base_std) != nb:
            raise ValueError(f"`base_mean` and `base_std` need {nb} values")
        if not (len(self.mean) == len(self.std) == len(self.coef) == n):
            raise ValueError(f"`mean`, `std` and `coef` need {n} values for degree {self.degree}")
        vals = np.array([*self.base_mean, *self.base_std, *self.mean, *self.std, *self.coef, self.intercept])
        if not np.all(np.isfinite(vals)) or min(self.base_std) <= 0 or min(self.std) <= 0:
            raise ValueError("model values must be finite, with positive spreads")
        if not 0 < self.threshold < 1:
            raise ValueError(f"`threshold` must be in (0, 1), got {self.threshold}")
        # arrays for `probability`, made once: it runs for every shape-passing candidate
        object.__setattr__(self, "_arrays", tuple(np.asarray(v, np.float64) for v in (
            self.base_mean, self.base_std, self.mean, self.std, self.coef)))

    def __reduce__(self):
        """Pickled as its dict (`to_dict`; the read-only ``candidates`` mapping does not pickle)."""
        return (_from_dict, (self.to_dict(),))

    @property
    def uses_bands(self) -> bool:
        """Whether the model needs the band features (`NirSegmenter` computes them only then)."""
        return any(k in BAND_FEATURES for k in self.features)

    def probability(self, B: NDArray) -> NDArray[np.float64]:
        """Larva probability of each row of features ``(N, len(features))``."""
        bm, bs, qm, qs, w = self._arrays
        B = np.asarray(B, np.float64).reshape(-1, len(self.features))
        Q = _expand((B - bm) / bs, self.degree)
        t = ((Q - qm) / qs) @ w + self.intercept
        return 0.5 * (1.0 + np.tanh(0.5 * t))          # the sigmoid, without overflow

    def score(self, feature: dict, scale: ScaleHint) -> float:
        """Larva probability of one candidate's feature dict."""
        return float(self.probability(base_features([feature], scale, self.features))[0])

    # ---------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        return {"format": _FORMAT, "features": list(self.features), "degree": self.degree,
                "threshold": self.threshold, "base_mean": list(self.base_mean), "base_std": list(self.base_std),
                "mean": list(self.mean), "std": list(self.std), "coef": list(self.coef),
                "intercept": self.intercept,
                "candidates": {k: list(v) if isinstance(v, tuple) else v for k, v in self.candidates.items()},
                "meta": self.meta}

    @classmethod
    def from_dict(cls, d: Any, *, name: str = "acceptance model") -> AcceptanceModel:
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise InputError(f"{name}: not a pestloc nir acceptance model (format {_FORMAT!r})")
        feats = d.get("features")
        if not isinstance(feats, list) or not all(isinstance(k, str) for k in feats):
            raise InputError(f"{name}: malformed model (features {feats!r})")
        try:
            feats = _check_features(feats)
        except ValueError:
            raise InputError(f"{name}: features {feats} must be a non-empty list of distinct names of this "
                             f"version's {list(ALL_FEATURES)}, in that order") from None
        if d.get("degree") not in (1, 2):
            raise InputError(f"{name}: malformed model (degree {d.get('degree')!r}, expected 1 or 2)")
        try:
            return cls(tuple(map(float, d["base_mean"])), tuple(map(float, d["base_std"])),
                       tuple(map(float, d["mean"])), tuple(map(float, d["std"])), tuple(map(float, d["coef"])),
                       float(d["intercept"]), float(d["threshold"]), int(d["degree"]), dict(d.get("meta") or {}),
                       d["candidates"] if "candidates" in d else dict(FIRST_CANDIDATES), feats)
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{name}: malformed model ({type(e).__name__}: {e})") from None

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> AcceptanceModel:
        """Read a model written by `save` (InputError, one line, when it cannot be used)."""
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except FileNotFoundError:
            raise InputError(f"{p}: no such acceptance model file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise InputError(f"{p}: unreadable acceptance model ({type(e).__name__})") from None
        return cls.from_dict(d, name=str(p))


def _from_dict(d: dict) -> AcceptanceModel:
    return AcceptanceModel.from_dict(d)


@lru_cache(maxsize=1)
def shipped_acceptance() -> AcceptanceModel:
    """The model that ships with pestloc (fitted on generator scenes; its ``meta`` says how)."""
    text = resources.files("pestloc").joinpath("data/nir_acceptance.json").read_text()
    return AcceptanceModel.from_dict(json.loads(text), name="pestloc/data/nir_acceptance.json")


def fit_acceptance(B: NDArray, labels: NDArray, *, degree: int = 2, lam: float = 3e-4,
                   threshold: float = 0.7, meta: dict | None = None,
                   candidates: dict | None = None, features: tuple[str, ...] = BASE_FEATURES) -> AcceptanceModel:
    """Fit an `AcceptanceModel` to features ``(N, len(features))`` and bool labels (larva or not).

    Minimises the mean logistic loss plus ``lam`` times the squared norm of
    the coefficients (the intercept is not penalised), on standardised
    features. ``meta`` is kept in the model, with whether the optimiser
    converged (``converged``, ``iterations``); ``candidates`` records the
    candidate settings the rows came from (default `FIRST_CANDIDATES`).
    """
    from scipy.optimize import minimize
    features = _check_features(features)
    B = np.asarray(B, np.float64).reshape(-1, len(features))
    y = np.asarray(labels, bool).ravel().astype(np.float64)
    if len(y) != len(B):
        raise ValueError(f"{len(B)} feature rows but {len(y)} labels")
    if not np.all(np.isfinite(B)):
        raise ValueError("features must be finite")
    if y.min(initial=1.0) == y.max(initial=0.0):
        raise ValueError("need both larvae and non-larvae among the candidates to fit a model")
    if not lam > 0:
        raise ValueError(f"`lam` must be > 0, got {lam}")
    bm, bs = B.mean(axis=0), B.std(axis=0)
    bs = np.where(bs > 1e-12, bs, 1.0)
    Q = _expand((B - bm) / bs, degree)
    qm, qs = Q.mean(axis=0), Q.std(axis=0)
    qs = np.where(qs > 1e-12, qs, 1.0)
    A = (Q - qm) / qs
    n = len(y)

    def loss(w):
        t = A @ w[:-1] + w[-1]
        p = 0.5 * (1.0 + np.tanh(0.5 * t))
        value = np.mean(np.logaddexp(0.0, t) - y * t) + lam * np.dot(w[:-1], w[:-1])
        g = np.append(A.T @ (p - y) / n + 2.0 * lam * w[:-1], np.mean(p - y))
        return value, g

    res = minimize(loss, np.zeros(A.shape[1] + 1), jac=True, method="L-BFGS-B", options={"maxiter": 2000})
    w = res.x
    info = {**(meta or {}), "converged": bool(res.success), "iterations": int(res.nit)}
    return AcceptanceModel(tuple(bm), tuple(bs), tuple(qm), tuple(qs), tuple(w[:-1]), float(w[-1]),
                           threshold, degree, info, dict(candidates or FIRST_CANDIDATES), features)


def candidate_rows(segmenter, image: NDArray[np.uint8], masks: NDArray[np.bool_], *, min_iou: float = 0.5,
                   features: tuple[str, ...] = BASE_FEATURES):
    """Label a `NirSegmenter`'s candidates of one image against its true masks.

    Returns ``(B, labels, best_iou, cascade, match)``: `features`
    ``(N, len(features))`` of every candidate that passes the shape filters, whether it
    matches a true mask (IoU >= `min_iou`, its mask cast-shadow trimmed as
    an accepted one would be), its best IoU, whether the hand-set rule
    accepts it, and the index of the best true mask (-1: none overlaps).
    ``masks`` is ``(n, H, W)`` bool (n may be 0: an empty frame).
    """
    return label_candidates(segmenter, segmenter.candidates(image), masks, min_iou=min_iou, features=features)


def label_candidates(segmenter, cands: list, masks: NDArray[np.bool_], *, min_iou: float = 0.5,
                     features: tuple[str, ...] = BASE_FEATURES):
    """`candidate_rows` for candidates already made (``segmenter.candidates(image)``)."""
    masks = np.asarray(masks, bool)
    if masks.ndim != 3:
        raise ValueError(f"`masks` must be (n, H, W), got shape {masks.shape}")
    areas = masks.sum(axis=(1, 2))
    ious, match = [], []
    for inst, _ in cands:
        x0, y0 = inst.offset_xy
        h, w = inst.mask.shape
        best, k = 0.0, -1
        if len(masks):
            inter = masks[:, y0:y0 + h, x0:x0 + w][:, inst.mask].sum(axis=1)
            iou = inter / np.maximum(areas + int(inst.mask.sum()) - inter, 1)
            k = int(np.argmax(iou))
            best = float(iou[k])
            k = k if best > 0 else -1
        ious.append(best)
        match.append(k)
    feats = [f for _, f in cands]
    B = base_features(feats, segmenter.config.scale, features)
    ious = np.asarray(ious, np.float64)
    cascade = np.array([segmenter.cascade_accepts(f) for f in feats], bool)
    return B, ious >= min_iou, ious, cascade, np.asarray(match, np.int64)


def cross_validate(B: NDArray, labels: NDArray, groups: NDArray, *, folds: int = 5, seed: int = 0,
                   **fit_kwargs) -> NDArray[np.float64]:
    """Out-of-fold larva probabilities: groups (source images) split into `folds`, seeded.

    Each fold's rows are scored by a model fitted on the other folds
    (`fit_acceptance` with ``fit_kwargs``); a fold whose other folds hold
    only one class gets NaN.
    """
    B = np.asarray(B, np.float64)
    y = np.asarray(labels, bool)
    g = np.asarray(groups)
    if not len(B) == len(y) == len(g):
        raise ValueError(f"{len(B)} feature rows, {len(y)} labels and {len(g)} groups")
    uniq = np.unique(g)
    if not 2 <= folds <= len(uniq):
        raise ValueError(f"`folds` must be in 2..{len(uniq)} (the number of groups), got {folds}")
    order = np.random.default_rng(seed).permutation(len(uniq))
    p = np.full(len(y), np.nan)
    for part in np.array_split(uniq[order], folds):
        test = np.isin(g, part)
        train = ~test
        if test.any() and y[train].any() and not y[train].all():
            p[test] = fit_acceptance(B[train], y[train], **fit_kwargs).probability(B[test])
    return p
