"""Shared value types and the conventions every module follows.

Conventions (see INTERFACES.md):

- Images are ``(H, W)`` or ``(H, W, 3)`` arrays indexed ``image[row, col]``.
- Pixel points are ``(N, 2)`` float arrays in ``(x, y)`` order (x = column);
  integer values are pixel centres, as in OpenCV.
- OpenCV sizes are ``(width, height)`` and are called ``image_size_wh``.
- Lengths in 3D are millimetres; the camera frame is OpenCV's (x right,
  y down, z forward). Stereo extrinsics follow ``cv2.stereoCalibrate``:
  ``X_right = R @ X_left + T``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV distortion.

    Attributes
    ----------
    K : (3, 3) ndarray of float
        Camera matrix, pixels.
    dist : (n,) ndarray of float
        OpenCV distortion ``[k1, k2, p1, p2, k3, ...]``.
    """

    K: NDArray[np.float64]
    dist: NDArray[np.float64]

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=float)
        dist = np.asarray(self.dist, dtype=float).ravel()
        if K.shape != (3, 3):
            raise ValueError(f"`K` must have shape (3, 3), got {K.shape}")
        if not (np.isfinite(K).all() and np.isfinite(dist).all()):
            raise ValueError("`K` and `dist` must be finite (no NaN or infinity)")
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
            raise ValueError(f"`K` must be a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"`K` must have positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
        if dist.size not in (4, 5, 8, 12, 14):
            raise ValueError(f"`dist` must have 4, 5, 8, 12 or 14 terms, got {dist.size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])


@dataclass(frozen=True)
class StereoCalibration:
    """A calibrated stereo pair: two cameras and ``X_right = R @ X_left + T`` (mm)."""

    image_size_wh: tuple[int, int]
    left: Camera
    right: Camera
    R: NDArray[np.float64]
    T: NDArray[np.float64]
    rms_px: float | None = None
    rms_per_pair_px: tuple[float, ...] | None = None
    extra: dict = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        w, h = (int(v) for v in self.image_size_wh)
        if w <= 0 or h <= 0:
            raise ValueError(f"`image_size_wh` must be positive, got {self.image_size_wh}")
        R = np.asarray(self.R, dtype=float)
        T = np.asarray(self.T, dtype=float).ravel()
        if R.shape != (3, 3):
            raise ValueError(f"`R` must have shape (3, 3), got {R.shape}")
        if not (np.isfinite(R).all() and np.isfinite(T).all()):
            raise ValueError("`R` and `T` must be finite (no NaN or infinity)")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("`R` must be a rotation matrix (orthonormal, det +1)")
        if T.shape != (3,):
            raise ValueError(f"`T` must have 3 elements, got {T.shape}")
        if not np.linalg.norm(T) > 0:
            raise ValueError("`T` must be non-zero: the cameras cannot share a centre")
        object.__setattr__(self, "image_size_wh", (w, h))
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "T", T)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))


@dataclass(frozen=True)
class Instance:
    """One segmented object, its mask stored as a crop.

    Attributes
    ----------
    mask : (h, w) ndarray of bool
        The instance inside its box.
    offset_xy : (int, int)
        Column and row of ``mask[0, 0]`` in the full image.
    score : float
        Segmenter confidence in [0, 1].
    label : str
        Class name.
    unrefined : Instance, optional
        The instance as the segmenter gave it before a rim refinement
        (`segmentation.edge_refiner`), kept so that checks of the mask's
        shape can also see what the refinement smoothed away.
    """

    mask: NDArray[np.bool_]
    offset_xy: tuple[int, int]
    score: float = 1.0
    label: str = "larva"
    unrefined: "Instance | None" = field(default=None, repr=False, compare=False)

    @property
    def bbox_xywh(self) -> tuple[int, int, int, int]:
        """Tight box ``[x, y, w, h]`` of the mask in full-image pixels."""
        rows = np.flatnonzero(self.mask.any(axis=1))
        cols = np.flatnonzero(self.mask.any(axis=0))
        if rows.size == 0:
            return (int(self.offset_xy[0]), int(self.offset_xy[1]), 0, 0)
        x0, y0 = self.offset_xy
        return (int(x0 + cols[0]), int(y0 + rows[0]),
                int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1))

    def in_window(self, x0: int, y0: int, h: int, w: int) -> NDArray[np.bool_]:
        """The mask placed in the image window of top-left ``(x0, y0)`` and size ``(h, w)`` (False outside it)."""
        out = np.zeros((h, w), bool)
        ix, iy = self.offset_xy
        ih, iw = self.mask.shape
        xa, ya, xb, yb = max(x0, ix), max(y0, iy), min(x0 + w, ix + iw), min(y0 + h, iy + ih)
        if xa < xb and ya < yb:
            out[ya - y0:yb - y0, xa - x0:xb - x0] = self.mask[ya - iy:yb - iy, xa - ix:xb - ix]
        return out

    @property
    def area_px(self) -> int:
        return int(np.count_nonzero(self.mask))

    def iou(self, other: "Instance") -> float:
        """Mask IoU with another instance, both placed in the full image (0 when both are empty)."""
        ax, ay = self.offset_xy
        bx, by = other.offset_xy
        ah, aw = self.mask.shape
        bh, bw = other.mask.shape
        x0, y0 = max(ax, bx), max(ay, by)                  # the boxes' intersection
        x1, y1 = min(ax + aw, bx + bw), min(ay + ah, by + bh)
        inter = 0
        if x1 > x0 and y1 > y0:
            inter = int(np.count_nonzero(self.mask[y0 - ay:y1 - ay, x0 - ax:x1 - ax]
                                         & other.mask[y0 - by:y1 - by, x0 - bx:x1 - bx]))
        union = self.area_px + other.area_px - inter
        return inter / union if union else 0.0

    def full_mask(self, image_shape_hw: tuple[int, int]) -> NDArray[np.bool_]:
        """The mask pasted into a full ``(H, W)`` image (clipped at the borders)."""
        H, W = image_shape_hw
        out = np.zeros((H, W), dtype=bool)
        x0, y0 = self.offset_xy
        h, w = self.mask.shape
        xa, ya = max(x0, 0), max(y0, 0)
        xb, yb = min(x0 + w, W), min(y0 + h, H)
        if xa < xb and ya < yb:
            out[ya:yb, xa:xb] = self.mask[ya - y0:yb - y0, xa - x0:xb - x0]
        return out

    def majority_label(self, labels: NDArray[np.integer]) -> int:
        """The nonzero id of an instance map (``labels``, full image) under most of the mask; 0 if none.

        >>> lab = np.zeros((4, 6), np.int32); lab[1:3, 1:5] = 7
        >>> Instance(np.ones((2, 3), bool), (2, 1)).majority_label(lab)
        7
        """
        x0, y0 = self.offset_xy
        h, w = self.mask.shape
        ids = labels[y0:y0 + h, x0:x0 + w][self.mask]
        ids = ids[ids > 0]
        return int(np.bincount(ids).argmax()) if ids.size else 0

    @staticmethod
    def from_full_mask(mask: NDArray[np.bool_], *, score: float = 1.0, label: str = "larva",
                       pad_px: int = 0) -> "Instance":
        """Crop a full-image mask to its box (plus ``pad_px``, clipped)."""
        mask = np.asarray(mask, dtype=bool)
        rows = np.flatnonzero(mask.any(axis=1))
        cols = np.flatnonzero(mask.any(axis=0))
        if rows.size == 0:
            raise ValueError("`mask` is empty")
        y0 = max(int(rows[0]) - pad_px, 0)
        y1 = min(int(rows[-1]) + pad_px + 1, mask.shape[0])
        x0 = max(int(cols[0]) - pad_px, 0)
        x1 = min(int(cols[-1]) + pad_px + 1, mask.shape[1])
        return Instance(mask[y0:y1, x0:x1].copy(), (x0, y0), float(score), label)


def rigid_transform_problem(M) -> str | None:
    """What keeps `M` from being a 4x4 rigid transform (finite, bottom row 0 0 0 1, a proper rotation to
    1e-6), or None."""
    M = np.asarray(M, dtype=float)
    if M.shape != (4, 4) or not np.isfinite(M).all():
        return "must be a 4x4 transform of finite numbers"
    R = M[:3, :3]
    if not np.allclose(M[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        off = float(np.abs(R @ R.T - np.eye(3)).max())
        return (f"must be a 4x4 rigid transform (bottom row 0 0 0 1, a rotation with R R^T = I to 1e-6: off by "
                f"{off:.1e}; write it with more digits)")
    return None
