"""Copy-paste augmentation: larvae cut from training images pasted into other crops, often across a larva.

Most larvae the shipped network loses lie in crossing pairs (docs/maskrcnn.md,
"Where the shipped model loses larvae"), and the generator's training scenes
hold few of them. Pasting isolated larvae (with their true masks) into a
training crop, across a larva already there more often than not, gives the
network many crossings per epoch; the larva underneath loses the pasted
pixels from its mask, as a generator scene would label it.

The paste keeps the look of the image it lands in: the donor's pixels are
carried over as a share of the leaf level around the donor (relative
darkness), times the leaf level around the place it lands, so a larva pasted
into a shadow is as dark as one rendered there; a soft cast shadow (the body
shifted a few pixels, blurred, darkening what lies under it) goes down first.
NumPy and OpenCV only, no torch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np
from numpy.typing import NDArray


def check_share(name: str, v) -> None:
    """Raise unless `v` is a real number (not a bool) in [0, 1]."""
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not 0.0 <= v <= 1.0:
        raise ValueError(f"`{name}` must be a number in [0, 1], got {v!r}")


@dataclass(frozen=True)
class PasteConfig:
    """Draw ranges of one copy-paste; every draw is uniform unless noted.

    Attributes
    ----------
    max_pasted : int
        1 to `max_pasted` larvae are pasted into a crop.
    p_cross : float
        Probability that a pasted larva is placed across a larva of the image
        (one of its mask pixels on one of the other's, which may lie in the
        margin that a later centre crop cuts off); otherwise, and always when
        the image holds no larva, its centre lands uniformly in `centre_box`.
    scale : (float, float)
        Size factor of the donor, drawn log-uniformly.
    shadow : (float, float)
        Factor k of the cast shadow: the image is multiplied by 1 - k times
        the shifted, blurred alpha of the body (0: no shadow), so a thin
        body's shadow darkens by less than k. Each paste draws its own
        direction (the generator lights a scene from one).
    shadow_offset_px : (float, float)
        Length of the shadow's shift, pixels, in a random direction.
    """

    max_pasted: int = 2
    p_cross: float = 0.7
    scale: tuple[float, float] = (0.8, 1.25)
    shadow: tuple[float, float] = (0.0, 0.35)
    shadow_offset_px: tuple[float, float] = (2.0, 8.0)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "max_pasted":
                if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= 10:
                    raise ValueError(f"`max_pasted` must be an integer in [1, 10], got {v!r}")
                continue
            if f.name == "p_cross":
                check_share("p_cross", v)
                continue
            try:
                lo, hi = (float(x) for x in v)
            except (TypeError, ValueError):
                raise ValueError(f"`{f.name}` must be a pair (low, high), got {v!r}") from None
            top = {"shadow": 1.0, "scale": 4.0, "shadow_offset_px": 50.0}[f.name]
            bottom_ok = lo > 0 if f.name == "scale" else lo >= 0
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi <= top and bottom_ok):
                raise ValueError(f"`{f.name}` must be a pair with {'0 <' if f.name == 'scale' else '0 <='} "
                                 f"low <= high <= {top:g}, got {v!r}")
            object.__setattr__(self, f.name, (lo, hi))


@dataclass(frozen=True)
class Donor:
    """One larva to paste: a grey patch around it, its mask there, and the leaf level around it."""

    image: NDArray[np.uint8]
    mask: NDArray[np.bool_]
    level: float


def _checked(image, masks) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    image = np.asarray(image)
    masks = np.asarray(masks, bool)
    if image.dtype != np.uint8 or image.ndim != 2:
        raise ValueError(f"`image` must be (H, W) uint8 grey, got {image.dtype} {image.shape}")
    if masks.ndim != 3 or masks.shape[1:] != image.shape:
        raise ValueError(f"`masks` must have shape (n, {image.shape[0]}, {image.shape[1]}), got {masks.shape}")
    return image, masks


def _ring(mask: NDArray[np.bool_], inner: int, outer: int) -> NDArray[np.bool_]:
    m = mask.astype(np.uint8)
    big = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * outer + 1, 2 * outer + 1)))
    small = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * inner + 1, 2 * inner + 1)))
    return (big > 0) & (small == 0)


def donors_from(image: NDArray[np.uint8], masks: NDArray[np.bool_], *, min_area: int = 80,
                margin: int = 10) -> list[Donor]:
    """The larvae of one grey image fit to paste elsewhere.

    A donor is a single connected mask of at least `min_area` pixels whose box
    (plus `margin`) lies inside the image and which no other larva comes
    within 3 px of (so the patch shows one larva, not a pair), with at least
    20 leaf pixels 3-8 px around it whose median (the donor's leaf level) is
    at least 10 DN.
    """
    image, masks = _checked(image, masks)
    H, W = image.shape
    out: list[Donor] = []
    union = masks.sum(axis=0) if len(masks) else np.zeros((H, W), np.int64)
    k3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    for m in masks:
        if int(m.sum()) < min_area:
            continue
        ys, xs = np.nonzero(m)
        x0, x1, y0, y1 = xs.min() - margin, xs.max() + margin + 1, ys.min() - margin, ys.max() + margin + 1
        if x0 < 0 or y0 < 0 or x1 > W or y1 > H:
            continue
        mm = m[y0:y1, x0:x1]
        if cv2.connectedComponents(mm.astype(np.uint8), connectivity=8)[0] != 2:
            continue
        others = (union[y0:y1, x0:x1] - mm) > 0
        if (cv2.dilate(mm.astype(np.uint8), k3) > 0)[others].any():
            continue
        patch = image[y0:y1, x0:x1]
        ring = _ring(mm, 3, 8) & ~others
        if ring.sum() < 20:
            continue
        level = float(np.median(patch[ring]))
        if level < 10:
            continue
        out.append(Donor(patch.copy(), mm.copy(), level))
    return out


def _warp_donor(d: Donor, rng: np.random.Generator, cfg: PasteConfig) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """The donor rotated, scaled and maybe flipped: (relative darkness, alpha) on a canvas that holds it."""
    h, w = d.mask.shape
    angle = rng.uniform(0.0, 360.0)
    lo, hi = np.log(cfg.scale[0]), np.log(cfg.scale[1])
    s = float(np.exp(rng.uniform(lo, hi)))
    flip = rng.random() < 0.5
    c, si = math.cos(math.radians(angle)) * s, math.sin(math.radians(angle)) * s
    A = np.array([[c, si], [-si, c]]) @ np.diag([-1.0 if flip else 1.0, 1.0])
    corners = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]], float) - [(w - 1) / 2, (h - 1) / 2]
    ext = np.abs(corners @ A.T).max(axis=0)
    cw, ch = int(math.ceil(2 * ext[0])) + 3, int(math.ceil(2 * ext[1])) + 3
    M = np.column_stack([A, np.array([(cw - 1) / 2, (ch - 1) / 2]) - A @ [(w - 1) / 2, (h - 1) / 2]])
    rel = cv2.warpAffine(d.image.astype(np.float32) / np.float32(d.level), M, (cw, ch), flags=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)
    alpha = cv2.warpAffine(d.mask.astype(np.float32), M, (cw, ch), flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return rel, alpha


def paste_larvae(image: NDArray[np.uint8], masks: NDArray[np.bool_], donors: list[Donor],
                 rng: np.random.Generator, config: PasteConfig = PasteConfig(), *,
                 centre_box: tuple[int, int, int, int] | None = None
                 ) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Paste 1 to ``config.max_pasted`` donors into a grey image; the masks follow.

    Parameters
    ----------
    image : (H, W) ndarray of uint8
    masks : (n, H, W) ndarray of bool
        The image's instances; each loses the pixels a pasted larva covers.
    donors : list of Donor
        Larvae to draw from (`donors_from`); with none, nothing changes.
    rng : np.random.Generator
    config : PasteConfig
    centre_box : (x0, y0, x1, y1), optional
        Where a larva placed off any other may land (its centre); default the
        whole image.

    Returns
    -------
    image : (H, W) ndarray of uint8
    masks : (m, H, W) ndarray of bool
        The input instances, occluded, then one per pasted larva that lies
        in the image. An input instance may be left empty (drop those).
    """
    image, masks = _checked(image, masks)
    if not donors:
        return image, masks
    H, W = image.shape
    cx0, cy0, cx1, cy1 = centre_box or (0, 0, W, H)
    img = image.astype(np.float32)
    out = [m.copy() for m in masks]
    for _ in range(int(rng.integers(1, config.max_pasted + 1))):
        d = donors[int(rng.integers(len(donors)))]
        rel, alpha = _warp_donor(d, rng, config)
        ch, cw = alpha.shape
        ay, ax = np.nonzero(alpha >= 0.5)
        if len(ay) == 0:
            continue
        present = [m for m in out if m.any()]
        if present and rng.random() < config.p_cross:
            ty, tx = np.nonzero(present[int(rng.integers(len(present)))])
            j, k = int(rng.integers(len(ty))), int(rng.integers(len(ay)))
            oy, ox = int(ty[j]) - int(ay[k]), int(tx[j]) - int(ax[k])
        else:
            oy = int(rng.integers(cy0, max(cy1, cy0 + 1))) - ch // 2
            ox = int(rng.integers(cx0, max(cx1, cx0 + 1))) - cw // 2
        # the canvas at (ox, oy) clipped to the image
        sx0, sy0 = max(0, -ox), max(0, -oy)
        dx0, dy0 = max(0, ox), max(0, oy)
        dx1, dy1 = min(W, ox + cw), min(H, oy + ch)
        if dx1 <= dx0 or dy1 <= dy0:
            continue
        a = np.zeros((H, W), np.float32)
        r = np.ones((H, W), np.float32)
        a[dy0:dy1, dx0:dx1] = alpha[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
        r[dy0:dy1, dx0:dx1] = rel[sy0:sy0 + dy1 - dy0, sx0:sx0 + dx1 - dx0]
        new = a >= 0.5
        if not new.any():
            continue
        taken = np.zeros((H, W), bool)
        for m in out:
            taken |= m
        ring = _ring(new, 3, 8) & ~taken
        level = float(np.median(img[ring])) if ring.sum() >= 20 else float(np.median(img))
        k = rng.uniform(*config.shadow)
        if k > 0:
            t = rng.uniform(0.0, 2 * math.pi)
            dist = rng.uniform(*config.shadow_offset_px)
            S = np.float32([[1, 0, dist * math.cos(t)], [0, 1, dist * math.sin(t)]])
            sh = cv2.GaussianBlur(cv2.warpAffine(a, S, (W, H)), (0, 0), 2.0)
            img *= 1.0 - np.float32(k) * sh
        body = np.float32(level) * r
        img = img * (1.0 - a) + body * a
        out = [m & ~new for m in out]
        out.append(new)
    res = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return res, (np.stack(out) if out else np.zeros((0, H, W), bool))
