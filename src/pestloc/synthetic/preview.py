"""Contact sheets: 1:1 crops around larvae of a few generated scenes (for the docs)."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from .presets import SceneConfig
from .scene import make_scene


def contact_sheet(config: SceneConfig, seeds, *, roi=(1024, 640, 1024, 768), crop_wh=(320, 240),
                  columns: int = 2, outline: bool = True) -> NDArray[np.uint8]:
    """Tile 1:1 crops (left images) centred on a larva of each scene.

    Parameters
    ----------
    config : SceneConfig
    seeds : iterable of int
        One scene (and one crop) per seed.
    roi : (x, y, w, h)
        Sensor window rendered for each scene.
    crop_wh : (int, int)
        Crop size, pixels (the real scale of the images).
    outline : bool
        Draw the ground-truth instance outlines (green) and strike points (red) on a copy.

    Returns
    -------
    (H, W, 3) ndarray of uint8
        Crops with their flags written under them.
    """
    cw, ch = crop_wh
    tiles = []
    for seed in seeds:
        s = make_scene(config, roi=roi, rng=int(seed), right=False)
        img = s.left if s.left.ndim == 3 else cv2.cvtColor(s.left, cv2.COLOR_GRAY2BGR)
        H, W = img.shape[:2]
        larvae = s.gt["larvae"]
        if larvae:
            x, y = larvae[0]["left_px"]
        else:
            x, y = W / 2, H / 2
        x0 = int(np.clip(round(x - cw / 2), 0, W - cw))
        y0 = int(np.clip(round(y - ch / 2), 0, H - ch))
        crop = img[y0:y0 + ch, x0:x0 + cw].copy()
        if outline:
            inst = s.left_instances[y0:y0 + ch, x0:x0 + cw]
            edges = (cv2.morphologyEx((inst > 0).astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3))) > 0)
            side = crop.copy()
            side[edges] = (0, 200, 0)
            for g in larvae:
                px, py = g["left_px"][0] - x0, g["left_px"][1] - y0
                if 0 <= px < cw and 0 <= py < ch:
                    cv2.circle(side, (int(round(px)), int(round(py))), 2, (0, 0, 255), -1)
            crop = np.hstack([crop, side])
        flags = sorted({f for g in larvae for f in g["flags"]})
        text = f"seed {seed}: {len(larvae)} larvae" + (f" [{', '.join(flags)}]" if flags else "")
        bar = np.full((18, crop.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, text, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        tiles.append(np.vstack([crop, bar]))
    while len(tiles) % columns:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.hstack(tiles[i:i + columns]) for i in range(0, len(tiles), columns)]
    return np.vstack(rows)
