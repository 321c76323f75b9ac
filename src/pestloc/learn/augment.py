"""On-the-fly augmentation of an image and its instance masks (NumPy + OpenCV, no torch).

One random affine (rotation, scale, flips about the image centre) warps the
image (linear, ``BORDER_REFLECT_101``) and the masks (as float, threshold
0.5) identically; photometric changes (brightness, contrast, noise) touch
the image only. Apply it after the train/val split, to training images only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the random augmentation; every draw is uniform.

    Attributes
    ----------
    rotation_deg : float
        Rotation angle drawn in ``[-rotation_deg, rotation_deg]``, degrees.
    scale : (float, float)
        Zoom factor range, drawn log-uniformly (``(0.8, 1.25)`` is symmetric).
    hflip, vflip : float
        Probabilities of a horizontal / vertical flip.
    brightness : float
        Additive offset in ``[-brightness, brightness] * 255`` DN.
    contrast : float
        Gain in ``[1 - contrast, 1 + contrast]`` around the image mean.
    noise_dn : (float, float)
        Range of the Gaussian noise sigma, DN.
    p_geometric : float
        Probability of applying the geometric part (rotation, scale and
        flips) at all; otherwise the geometry is the identity.
    """

    rotation_deg: float = 180.0
    scale: tuple[float, float] = (0.8, 1.25)
    hflip: float = 0.5
    vflip: float = 0.5
    brightness: float = 0.15
    contrast: float = 0.2
    noise_dn: tuple[float, float] = (0.0, 4.0)
    p_geometric: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("scale", "noise_dn"):
                try:
                    lo, hi = (float(x) for x in v)
                except (TypeError, ValueError):
                    raise ValueError(f"`{f.name}` must be a pair (low, high), got {v!r}") from None
                if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                    raise ValueError(f"`{f.name}` must be finite with low <= high, got {v!r}")
                if f.name == "scale" and lo <= 0:
                    raise ValueError(f"`scale` must be > 0, got {v!r}")
                if f.name == "noise_dn" and lo < 0:
                    raise ValueError(f"`noise_dn` must be >= 0, got {v!r}")
                object.__setattr__(self, f.name, (lo, hi))
                continue
            try:
                x = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"`{f.name}` must be a number, got {v!r}") from None
            hi = {"rotation_deg": 360.0, "contrast": 0.999999}.get(f.name, 1.0)
            if not (math.isfinite(x) and 0.0 <= x <= hi):
                raise ValueError(f"`{f.name}` must be in [0, {hi:g}], got {v!r}")
            object.__setattr__(self, f.name, x)

    @classmethod
    def identity(cls) -> AugmentConfig:
        """A config that changes nothing (useful for validation data and tests)."""
        return cls(rotation_deg=0.0, scale=(1.0, 1.0), hflip=0.0, vflip=0.0, brightness=0.0,
                   contrast=0.0, noise_dn=(0.0, 0.0), p_geometric=0.0)


def random_affine(rng: np.random.Generator, config: AugmentConfig,
                  size_wh: tuple[int, int]) -> NDArray[np.float64]:
    """Draw the ``(2, 3)`` affine ``out_from_in`` of one augmentation, for ``cv2.warpAffine``.

    Rotation (counter-clockwise on screen for positive angles, as
    ``cv2.getRotationMatrix2D``), scale and flips are about the pixel-centre
    image centre ``((W - 1) / 2, (H - 1) / 2)``, so a pure flip maps pixels
    onto pixels. Always consumes the same number of draws from `rng`.

    >>> cfg = AugmentConfig(rotation_deg=0, scale=(1, 1), hflip=1, vflip=0)
    >>> random_affine(np.random.default_rng(0), cfg, (5, 3))
    array([[-1.,  0.,  4.],
           [ 0.,  1.,  0.]])
    """
    rng = np.random.default_rng(rng)
    w, h = (int(v) for v in size_wh)
    if w <= 0 or h <= 0:
        raise ValueError(f"`size_wh` must be positive, got {size_wh!r}")
    u = rng.random(5)
    if u[4] >= config.p_geometric:
        return np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    angle = np.deg2rad((2 * u[0] - 1) * config.rotation_deg)
    lo, hi = np.log(config.scale[0]), np.log(config.scale[1])
    s = float(np.exp(lo + u[1] * (hi - lo)))
    fx = -1.0 if u[2] < config.hflip else 1.0
    fy = -1.0 if u[3] < config.vflip else 1.0
    c, si = np.cos(angle) * s, np.sin(angle) * s
    A = np.array([[c, si], [-si, c]]) @ np.diag([fx, fy])
    A[np.abs(A) < 1e-12] = 0.0
    centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    return np.column_stack([A, centre - A @ centre])


def _warp_masks(masks: NDArray[np.bool_], M: NDArray[np.float64], size_wh: tuple[int, int]) -> NDArray[np.bool_]:
    n = masks.shape[0]
    if n == 0:
        return masks.copy()
    chunks = []
    for i in range(0, n, 256):  # OpenCV allows at most 512 channels
        stack = np.moveaxis(masks[i:i + 256], 0, -1).astype(np.float32)
        chunks.append(cv2.warpAffine(stack, M, size_wh, flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REFLECT_101).reshape(size_wh[1], size_wh[0], -1))
    warped = np.concatenate(chunks, axis=-1)
    valid = cv2.warpAffine(np.ones(size_wh[::-1], np.float32), M, size_wh, flags=cv2.INTER_LINEAR,
                           borderMode=cv2.BORDER_CONSTANT, borderValue=0) >= 0.5
    warped = np.moveaxis(warped, -1, 0) >= 0.5
    out = [m & valid for m in warped]
    for m in warped:  # mirrored copies the reflected border shows: extra instances
        outside = (m & ~valid).astype(np.uint8)
        if not outside.any():
            continue
        k, labels = cv2.connectedComponents(outside, connectivity=8)
        out.extend(labels == j for j in range(1, k))
    return np.stack(out)


def _photometric(image: NDArray[np.uint8], rng: np.random.Generator, config: AugmentConfig) -> NDArray[np.uint8]:
    u = rng.random(3)
    offset = (2 * u[0] - 1) * config.brightness * 255.0
    gain = 1.0 + (2 * u[1] - 1) * config.contrast
    sigma = config.noise_dn[0] + u[2] * (config.noise_dn[1] - config.noise_dn[0])
    if offset == 0.0 and gain == 1.0 and sigma == 0.0:
        return image
    img = image.astype(np.float32)
    mean = float(img.mean())
    img = (img - mean) * np.float32(gain) + np.float32(mean + offset)
    if sigma > 0:
        img += rng.normal(0.0, sigma, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def augment(image: NDArray[np.uint8], masks: NDArray[np.bool_], rng: np.random.Generator | int | None,
            config: AugmentConfig = AugmentConfig()) -> tuple[NDArray[np.uint8], NDArray[np.bool_]]:
    """Randomly warp an image and its instance masks together, then change the image's photometry.

    Parameters
    ----------
    image : (H, W[, 3]) ndarray of uint8
        Grey or BGR image.
    masks : (n, H, W) ndarray of bool
        Instance masks of `image`.
    rng : np.random.Generator or int or None
        Source of randomness; the same seed gives the same output.
    config : AugmentConfig
        Ranges of the draws.

    Returns
    -------
    image : (H, W[, 3]) ndarray of uint8
        Same size as the input.
    masks : (m, H, W) ndarray of bool
        ``masks[:n]`` are the input instances warped (possibly empty: drop
        those); with ``BORDER_REFLECT_101`` the border can show mirrored
        copies of larvae, and each such copy is appended as an extra
        instance (``m >= n``), so no visible larva is left unlabelled.

    Notes
    -----
    The geometry comes from `random_affine` (drawn first), the photometry
    after it; an identity draw leaves the image and masks unchanged.
    """
    image = np.asarray(image)
    masks = np.asarray(masks)
    if image.dtype != np.uint8 or not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"`image` must be (H, W) or (H, W, 3) uint8, got {image.dtype} {image.shape}")
    if masks.ndim != 3 or masks.shape[1:] != image.shape[:2]:
        raise ValueError(f"`masks` must have shape (n, {image.shape[0]}, {image.shape[1]}), got {masks.shape}")
    masks = masks.astype(bool, copy=False)
    rng = np.random.default_rng(rng)
    h, w = image.shape[:2]
    M = random_affine(rng, config, (w, h))
    if not np.array_equal(M, np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])):
        image = cv2.warpAffine(image, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        masks = _warp_masks(masks, M, (w, h))
    else:
        masks = masks.copy()
    return _photometric(image, rng, config), masks
