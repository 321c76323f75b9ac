"""Scene configuration: one frozen dataclass and the named difficulty presets."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np


@dataclass(frozen=True)
class SceneConfig:
    """Everything that shapes a synthetic scene (units in the names).

    Rates ``p_*`` are probabilities per larva; ``n_*`` are mean counts per
    scene (Poisson) unless noted. See docs/synthetic.md for the presets.
    """

    name: str = "default"
    # geometry
    depth_range_mm: tuple[float, float] = (400.0, 600.0)
    soil_gap_mm: tuple[float, float] = (60.0, 160.0)      # soil behind the farthest depth
    leaf_radius_mm: tuple[float, float] = (70.0, 160.0)
    leaf_coverage: float = 1.2                            # leaf area / view footprint
    max_slope_deg: float = 35.0
    holes_per_leaf: float = 1.5
    # larvae
    p_empty: float = 0.1
    max_larvae: int = 5
    body_width_mm: tuple[float, float] = (1.5, 4.5)       # diameter
    body_length_mm: tuple[float, float] = (15.0, 35.0)    # tip to tip
    leaf_albedo: float = 0.62
    larva_albedo: float = 0.27
    larva_texture: float = 0.22
    leaf_texture: float = 0.06
    # hard cases (per larva)
    p_overlap: float = 0.08
    p_curled: float = 0.06
    p_under_leaf: float = 0.08
    p_truncated: float = 0.06
    p_across_edge: float = 0.06
    # distractors (mean count per scene)
    n_feeding_holes: float = 1.0
    n_dark_veins: float = 1.0
    n_frass: float = 1.0
    n_shadows: float = 0.8
    # light
    shadows: bool = True
    light_angle_deg: tuple[float, float] = (20.0, 40.0)   # off the optical axis
    light_softness_deg: float = 2.5                       # angular radius of the source
    ambient: float = 0.3
    specular_larva: float = 0.2
    specular_leaf: float = 0.15
    # imaging
    exposure: float = 1.0
    blur_px: float = 0.7                                  # Gaussian sigma
    read_noise_dn: float = 1.5
    shot_noise_dn: float = 0.25                           # DN per electron: var = DN * this
    vignetting: float = 0.25                              # relative fall-off at the sensor corner
    gain_jitter: float = 0.05                             # right/left gain differ by up to this
    offset_jitter_dn: float = 4.0
    jpeg_quality: int = 0                                 # 0 = PNG only, else a JPEG round trip
    supersample: int = 4                                  # n x n rays in edge pixels
    color: bool = False                                   # BGR, red larvae
    n_markers: int = 0                                    # bright discs for geometry checks
    marker_radius_mm: tuple[float, float] = (0.8, 1.4)

    def __post_init__(self) -> None:
        z0, z1 = (float(v) for v in self.depth_range_mm)
        if not (z0 > 0 and z1 > z0):
            raise ValueError(f"`depth_range_mm` must satisfy 0 < near < far (in front of the camera), "
                             f"got {self.depth_range_mm}")
        object.__setattr__(self, "depth_range_mm", (z0, z1))
        for name in ("soil_gap_mm", "leaf_radius_mm", "body_width_mm", "body_length_mm", "light_angle_deg",
                     "marker_radius_mm"):
            lo, hi = (float(v) for v in getattr(self, name))
            if not (0 <= lo <= hi):
                raise ValueError(f"`{name}` must be (low, high) with 0 <= low <= high, got {getattr(self, name)}")
            object.__setattr__(self, name, (lo, hi))
        if self.leaf_radius_mm[0] <= 0 or self.body_width_mm[0] <= 0:
            raise ValueError("`leaf_radius_mm` and `body_width_mm` must be > 0")
        if self.body_length_mm[0] <= self.body_width_mm[1]:
            raise ValueError("`body_length_mm` must exceed `body_width_mm`")
        for f in fields(self):
            v = getattr(self, f.name)
            if not all(np.isfinite(x) for x in (v if isinstance(v, tuple) else (v,))
                       if isinstance(x, (int, float)) and not isinstance(x, bool)):
                raise ValueError(f"`{f.name}` must be finite, got {v}")
            if f.name.startswith("p_") and not 0 <= v <= 1:
                raise ValueError(f"`{f.name}` must be in [0, 1], got {v}")
            if (f.name.startswith("n_") or f.name in ("blur_px", "read_noise_dn", "shot_noise_dn", "vignetting",
                                                       "gain_jitter", "offset_jitter_dn", "holes_per_leaf",
                                                       "leaf_coverage", "exposure")) and v < 0:
                raise ValueError(f"`{f.name}` must be >= 0, got {v}")
            if f.name in ("leaf_albedo", "larva_albedo", "larva_texture", "leaf_texture", "ambient",
                          "specular_larva", "specular_leaf") and not 0 <= v <= 1:
                raise ValueError(f"`{f.name}` must be in [0, 1], got {v}")
            if (f.name.startswith("n_") or f.name == "max_larvae") and v > 50:
                raise ValueError(f"`{f.name}` must be at most 50, got {v}")
        if not 0 <= self.light_softness_deg < 45:
            raise ValueError(f"`light_softness_deg` must be in [0, 45), got {self.light_softness_deg}")
        if self.max_larvae < 0:
            raise ValueError(f"`max_larvae` must be >= 0, got {self.max_larvae}")
        if not 0 <= self.jpeg_quality <= 100:
            raise ValueError(f"`jpeg_quality` must be 0 (off) or 1..100, got {self.jpeg_quality}")
        if not 1 <= self.supersample <= 16:
            raise ValueError(f"`supersample` must be in 1..16, got {self.supersample}")
        if not 0 <= self.max_slope_deg < 80:
            raise ValueError(f"`max_slope_deg` must be in [0, 80), got {self.max_slope_deg}")


PRESETS: dict[str, SceneConfig] = {
    "easy": SceneConfig(
        name="easy", holes_per_leaf=0.0, leaf_coverage=1.6,
        p_overlap=0.0, p_curled=0.0, p_under_leaf=0.0, p_truncated=0.0, p_across_edge=0.0,
        n_feeding_holes=0.0, n_dark_veins=0.0, n_frass=0.0, n_shadows=0.0,
        shadows=False, specular_larva=0.08, specular_leaf=0.0,
        blur_px=0.5, read_noise_dn=0.0, shot_noise_dn=0.0, vignetting=0.0, gain_jitter=0.0,
        offset_jitter_dn=0.0),
    "default": SceneConfig(),
    "hard": SceneConfig(
        name="hard", holes_per_leaf=3.0, leaf_coverage=1.2, larva_albedo=0.36, larva_texture=0.25,
        leaf_texture=0.10,
        p_overlap=0.18, p_curled=0.15, p_under_leaf=0.18, p_truncated=0.12, p_across_edge=0.15,
        n_feeding_holes=2.5, n_dark_veins=2.5, n_frass=2.0, n_shadows=2.0,
        light_angle_deg=(30.0, 50.0), light_softness_deg=1.5, ambient=0.22,
        specular_larva=0.35, specular_leaf=0.3,
        blur_px=1.1, read_noise_dn=3.0, shot_noise_dn=0.5, vignetting=0.4, gain_jitter=0.12,
        offset_jitter_dn=8.0, jpeg_quality=85),
}


def get_preset(name: str, **overrides) -> SceneConfig:
    """A preset by name, with fields replaced (``dataclasses.replace``)."""
    if name not in PRESETS:
        raise ValueError(f"difficulty must be one of {sorted(PRESETS)}, got {name!r}")
    return replace(PRESETS[name], **overrides)
