"""Writing scenes and datasets: the INTERFACES.md folder layout plus COCO and chessboards."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from pycocotools import mask as mask_utils

from .. import io
from ..errors import InputError
from ..types import StereoCalibration
from .chessboard import render_chessboard_pairs
from .presets import PRESETS, SceneConfig
from .rig import check_roi, default_calibration, roi_calibration
from .scene import Scene, make_scene

SCENE_FILES = ("left.png", "right.png", "left_instances.png", "right_instances.png", "calib.json", "gt.json")


def write_scene(folder: str | os.PathLike, scene: Scene) -> list[Path]:
    """Write the six files of one scene into `folder` (created); returns their paths.

    A scene rendered without its right view (``make_scene(right=False)``)
    gets four files: no ``right.png`` and ``right_instances.png``.
    """
    folder = Path(folder)
    left, right, left_inst, right_inst, calib, gt = (folder / n for n in SCENE_FILES)
    io.write_image(left, scene.left)
    io.write_image(left_inst, scene.left_instances.astype(np.uint16))
    written = [left, left_inst]
    if scene.right is not None:
        io.write_image(right, scene.right)
        io.write_image(right_inst, scene.right_instances.astype(np.uint16))
        written = [left, right, left_inst, right_inst]
    io.write_calibration(calib, scene.calib)
    io.write_json(gt, scene.gt)
    return written + [calib, gt]


def coco_annotations(instances: np.ndarray, image_id: int, first_ann_id: int) -> list[dict]:
    """COCO instance annotations (RLE masks) of one uint16 instance map."""
    anns = []
    ids = np.unique(instances)
    for k in ids[ids > 0]:
        m = np.asfortranarray((instances == k).astype(np.uint8))
        rle = mask_utils.encode(m)
        rle["counts"] = rle["counts"].decode("ascii")
        x, y, w, h = (float(v) for v in mask_utils.toBbox(rle))
        anns.append({"id": first_ann_id + len(anns), "image_id": image_id, "category_id": 1,
                     "segmentation": {"size": [int(v) for v in rle["size"]], "counts": rle["counts"]},
                     "area": float(mask_utils.area(rle)), "bbox": [x, y, w, h], "iscrowd": 0,
                     "gt_id": int(k)})
    return anns


def _check_out_dir(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create output folder {out_dir}: {e.strerror}") from None
    if not out_dir.is_dir() or not os.access(out_dir, os.W_OK | os.X_OK):
        raise InputError(f"output folder {out_dir} is not writable")


def write_dataset(out_dir: str | os.PathLike, *, n_scenes: int, seed: int = 0,
                  config: SceneConfig = PRESETS["default"], calib: StereoCalibration | None = None,
                  roi=None, chessboards: int = 0, board_wh: tuple[int, int] = (9, 6), square_mm: float = 30.0,
                  n_larvae: int | None = None, progress: bool = True, right: bool = True) -> list[Path]:
    """Write `n_scenes` scenes ``scene_NNN/``, ``coco_left.json`` and optional chessboard pairs.

    Scene ``i`` uses ``np.random.default_rng([seed, i])``: it does not depend
    on `n_scenes`, and the same seed gives the same bytes.

    `n_larvae` forces the number of larvae in every scene; ``right=False``
    renders only the left view (a training set for a segmenter needs no more). Raises
    `InputError` for bad counts, an unusable ROI or an unwritable folder.

    Returns
    -------
    list of Path
        The scene folders.
    """
    if int(n_scenes) != n_scenes or n_scenes < 0:
        raise InputError(f"number of scenes must be a non-negative integer, got {n_scenes}")
    if int(chessboards) != chessboards or chessboards < 0:
        raise InputError(f"number of chessboard pairs must be a non-negative integer, got {chessboards}")
    if int(seed) != seed or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed}")
    out_dir = Path(out_dir)
    full = default_calibration() if calib is None else calib
    try:
        roi = check_roi(roi, full.image_size_wh)
    except ValueError as e:
        raise InputError(str(e)) from None
    _check_out_dir(out_dir)
    width = max(3, len(str(max(int(n_scenes) - 1, 0))))
    folders: list[Path] = []
    images, anns = [], []
    bar = None
    if progress and n_scenes:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
        bar = Progress(TextColumn("synth"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
        bar.start()
        task = bar.add_task("scenes", total=int(n_scenes))
    try:
        for i in range(int(n_scenes)):
            scene = make_scene(config, calib=full, roi=roi, rng=np.random.default_rng([int(seed), i]),
                               n_larvae=n_larvae, right=right)
            scene.gt["seed"] = int(seed)
            name = f"scene_{i:0{width}d}"
            write_scene(out_dir / name, scene)
            folders.append(out_dir / name)
            H, W = scene.left_instances.shape
            images.append({"id": i + 1, "file_name": f"{name}/left.png", "width": W, "height": H})
            anns.extend(coco_annotations(scene.left_instances, i + 1, len(anns) + 1))
            if bar is not None:
                bar.advance(task)
    finally:
        if bar is not None:
            bar.stop()
    io.write_json(out_dir / "coco_left.json",
                  {"info": {"description": f"pestloc synthetic ({config.name}, seed {int(seed)})"},
                   "images": images, "annotations": anns,
                   "categories": [{"id": 1, "name": "larva", "supercategory": "insect"}]})
    if chessboards:
        cal = roi_calibration(full, roi) if roi is not None else full
        try:
            pairs = render_chessboard_pairs(cal, int(chessboards), board_wh=board_wh, square_mm=square_mm,
                                            rng=np.random.default_rng([int(seed), 1_000_003]))
        except ValueError as e:
            raise InputError(str(e)) from None
        cb = out_dir / "chessboards"
        for j, p in enumerate(pairs):
            io.write_image(cb / f"left_{j:02d}.png", p[0])
            io.write_image(cb / f"right_{j:02d}.png", p[1])
        io.write_calibration(cb / "calib.json", cal)
        io.write_json(cb / "boards.json", {"board_wh": list(board_wh), "square_mm": float(square_mm),
                                           "corners_mm": [p.corners_mm.round(6).tolist() for p in pairs]})
    return folders
