"""Instance-segmentation datasets: COCO in, LabelMe converted, split by source.

Needs only NumPy, OpenCV and pycocotools (no torch). Conventions:

- a dataset has one category (the larva); annotations keep their COCO
  dicts, with ``category_id`` rewritten to 1;
- masks are ``(n, H, W)`` bool, decoded from polygons or RLE (compressed or
  uncompressed) with pycocotools;
- boxes are ``(n, 4)`` float32 ``[x0, y0, x1, y1]`` in pixels, pixel edges:
  ``x1 = last column + 1``, as COCO's ``x + w`` (an empty mask gives a
  zero-size box);
- every image has a *source*: the group that must stay on one side of a
  train/val split (see `source_key`).
"""

from __future__ import annotations

import base64
import binascii
import copy
import logging
import os
import re
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any, Iterable, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray
from pycocotools import mask as mask_utils

from .. import io
from ..errors import InputError

log = logging.getLogger(__name__)

#: Trailing tokens that mark an augmented copy of an image (repeatable, ``_`` or ``-`` before each).
AUG_SUFFIX_WORDS = ("aug", "augmented", "rot", "rotated", "flip", "flipped", "hflip", "vflip",
                    "mirror", "scale", "scaled", "crop", "copy", "bright", "dark", "noise", "blur")
_AUG_SUFFIX = re.compile(r"[_-](?:%s)[-+]?\d*(?:\.\d+)?$" % "|".join(AUG_SUFFIX_WORDS), re.IGNORECASE)
_SCENE_DIR = re.compile(r"^scene_\d+$")


# ------------------------------------------------------------------ sources
def source_key(file_name: str) -> str:
    """Split group of an image: its scene folder, or its stem without augmentation suffixes.

    - Generator layout (``.../scene_NNN/left.png``): the scene folder's path
      as written in `file_name` (``scene_007``), so the left and right image
      of a scene share a source.
    - Otherwise the file stem, lower-cased, with trailing augmentation tokens
      removed repeatedly: ``_`` or ``-`` followed by one of
      `AUG_SUFFIX_WORDS` and an optional number (``_aug3``, ``_rot90``,
      ``-flip``, ``_scale1.2``). Folders are ignored, so copies written to
      another folder still group with their original. A stem made only of
      such tokens is kept whole.

    >>> source_key("scene_007/left.png")
    'scene_007'
    >>> source_key("run2/scene_001/right.png")
    'run2/scene_001'
    >>> [source_key(n) for n in ("img12_aug3.png", "aug/IMG12_rot90_flip.jpg", "img12.png")]
    ['img12', 'img12', 'img12']
    >>> source_key("leaf-2024-06-01.png")
    'leaf-2024-06-01'
    """
    p = PurePosixPath(str(file_name).replace("\\", "/"))
    if _SCENE_DIR.match(p.parent.name):
        return p.parent.as_posix().lstrip("/") if not p.is_absolute() else p.parent.name
    stem = p.stem.lower()
    key = stem
    while True:
        m = _AUG_SUFFIX.search(key)
        if m is None or m.start() == 0:
            break
        key = key[:m.start()]
    return key or stem


# ------------------------------------------------------------------ samples
@dataclass
class Sample:
    """One annotated image.

    Attributes
    ----------
    image_id : int
        COCO image id.
    file_name : str
        As written in the COCO file (relative to its image root).
    path : Path
        Absolute path of the image file.
    width, height : int
        Image size in pixels, as declared by the COCO file.
    annotations : list of dict
        COCO annotations of the larva category (``category_id`` 1).
    source : str
        Split group; `source_key` of `file_name` when left empty.
    """

    image_id: int
    file_name: str
    path: Path
    width: int
    height: int
    annotations: list[dict] = field(default_factory=list)
    source: str = ""

    def __post_init__(self) -> None:
        self.path = Path(self.path)
        if not self.source:
            self.source = source_key(self.file_name)

    def load_image(self) -> NDArray[np.uint8]:
        """The image as on disk: ``(H, W)`` grey or ``(H, W, 3)`` BGR uint8 (alpha dropped).

        Raises `InputError` when the file is missing or unreadable, not
        8-bit, or not `width` x `height`.
        """
        img = io.read_image(self.path)
        if img.dtype != np.uint8:
            raise InputError(f"{self.path}: expected an 8-bit image, got {img.dtype}")
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
            raise InputError(f"{self.path}: expected a grey or BGR image, got shape {img.shape}")
        if img.shape[:2] != (self.height, self.width):
            raise InputError(f"{self.path}: image is {img.shape[1]}x{img.shape[0]} px but the dataset "
                             f"says {self.width}x{self.height}")
        return img

    def _rles(self) -> list[dict]:
        return [_to_rle(a["segmentation"], self.height, self.width, f"{self.file_name} annotation {a.get('id')}")
                for a in self.annotations]

    def masks(self) -> NDArray[np.bool_]:
        """Instance masks, ``(n, H, W)`` bool, in annotation order."""
        rles = self._rles()
        if not rles:
            return np.zeros((0, self.height, self.width), dtype=bool)
        with warnings.catch_warnings():  # pycocotools' decode under numpy 2: harmless __array__ warning
            warnings.simplefilter("ignore", DeprecationWarning)
            out = mask_utils.decode(rles)
        return np.ascontiguousarray(np.moveaxis(out, -1, 0)).astype(bool)

    def boxes_xyxy(self) -> NDArray[np.float32]:
        """``(n, 4)`` float32 ``[x0, y0, x1, y1]`` of the decoded masks (pixel edges).

        Computed from the masks, not the stored ``bbox``, so it always agrees
        with `masks`.
        """
        rles = self._rles()
        if not rles:
            return np.zeros((0, 4), np.float32)
        xywh = mask_utils.toBbox(rles).reshape(-1, 4)
        return np.column_stack([xywh[:, :2], xywh[:, :2] + xywh[:, 2:]]).astype(np.float32)


def boxes_from_masks(masks: NDArray[np.bool_]) -> NDArray[np.float32]:
    """``(n, 4)`` float32 ``[x0, y0, x1, y1]`` of ``(n, H, W)`` masks, pixel edges (``x1 = last col + 1``).

    An empty mask gives ``[0, 0, 0, 0]``; drop those before training.

    >>> m = np.zeros((1, 4, 6), bool); m[0, 1:3, 2:5] = True
    >>> boxes_from_masks(m)
    array([[2., 1., 5., 3.]], dtype=float32)
    """
    masks = np.asarray(masks, dtype=bool)
    if masks.ndim != 3:
        raise ValueError(f"`masks` must have shape (n, H, W), got {masks.shape}")
    out = np.zeros((masks.shape[0], 4), np.float32)
    for i, m in enumerate(masks):
        cols = np.flatnonzero(m.any(axis=0))
        rows = np.flatnonzero(m.any(axis=1))
        if cols.size:
            out[i] = [cols[0], rows[0], cols[-1] + 1, rows[-1] + 1]
    return out


def _to_rle(seg: Any, h: int, w: int, where: str) -> dict:
    """pycocotools RLE of a polygon list or an RLE dict (compressed or not)."""
    if isinstance(seg, list):
        rles = mask_utils.frPyObjects([[float(v) for v in poly] for poly in seg], h, w)
        return mask_utils.merge(rles)
    if isinstance(seg, dict):
        if list(seg["size"]) != [h, w]:
            raise InputError(f"{where}: RLE size {list(seg['size'])} does not match the image ({h}, {w})")
        if isinstance(seg["counts"], list):
            return mask_utils.frPyObjects(seg, h, w)
        counts = seg["counts"]
        return {"size": [h, w], "counts": counts.encode("ascii") if isinstance(counts, str) else counts}
    raise InputError(f"{where}: segmentation must be polygons or RLE, got {type(seg).__name__}")


def _check_segmentation(seg: Any, where: str) -> Any:
    """Validate the shape of a COCO segmentation; returns it (flat polygon wrapped in a list)."""
    if isinstance(seg, list):
        if seg and all(isinstance(v, (int, float)) for v in seg):
            seg = [seg]
        if not seg:
            raise InputError(f"{where}: empty segmentation")
        for poly in seg:
            if not isinstance(poly, list) or not all(isinstance(v, (int, float)) for v in poly):
                raise InputError(f"{where}: polygon must be a list of numbers")
            if len(poly) < 6 or len(poly) % 2:
                raise InputError(f"{where}: polygon needs >= 3 (x, y) points, got {len(poly)} numbers")
        return seg
    if isinstance(seg, dict):
        if "size" not in seg or "counts" not in seg:
            raise InputError(f"{where}: RLE segmentation needs 'size' and 'counts'")
        if not isinstance(seg["counts"], (str, list)):
            raise InputError(f"{where}: RLE 'counts' must be a string or a list")
        return seg
    raise InputError(f"{where}: segmentation must be polygons or RLE, got {type(seg).__name__}")


# ------------------------------------------------------------------ datasets
@dataclass
class CocoDataset:
    """Annotated images of one category."""

    samples: list[Sample]
    category_name: str = "larva"

    def __len__(self) -> int:
        return len(self.samples)

    @property
    def n_instances(self) -> int:
        """Number of annotations over all images."""
        return sum(len(s.annotations) for s in self.samples)

    @property
    def sources(self) -> list[str]:
        """Distinct source keys, sorted."""
        return sorted({s.source for s in self.samples})

    def subset(self, indices: Iterable[int]) -> CocoDataset:
        """A dataset of ``samples[i]`` for `indices` (same Sample objects, in that order)."""
        return CocoDataset([self.samples[int(i)] for i in indices], self.category_name)

    def to_coco(self, image_root: str | os.PathLike | None = None) -> dict:
        """A COCO dict; ``file_name`` relative to `image_root`, or absolute when it is None.

        Image and annotation ids are kept; each image also carries its
        ``source`` (read back by `load_coco`), so a moved file keeps its groups.
        """
        images = []
        for s in self.samples:
            if image_root is None:
                name = s.path.resolve().as_posix()
            else:
                try:
                    name = Path(os.path.relpath(s.path.resolve(), Path(image_root).resolve())).as_posix()
                except ValueError:  # another drive (Windows)
                    name = s.path.resolve().as_posix()
            images.append({"id": s.image_id, "file_name": name, "width": s.width, "height": s.height,
                           "source": s.source})
        anns = [copy.deepcopy(a) for s in self.samples for a in s.annotations]
        return {"info": {"description": f"pestloc dataset ({self.category_name})"},
                "images": images, "annotations": anns,
                "categories": [{"id": 1, "name": self.category_name}]}


def load_coco(json_path: str | os.PathLike, image_root: str | os.PathLike | None = None, *,
              category: str = "larva") -> CocoDataset:
    """Read a COCO instance-segmentation file.

    Parameters
    ----------
    json_path : path
        COCO JSON with ``images``, ``annotations`` and ``categories``.
    image_root : path, optional
        Folder the ``file_name`` entries are relative to (absolute ones are
        kept); default: the JSON's folder.
    category : str
        Category to keep (case-insensitive); when the file has exactly one
        category it is used whatever its name.

    Returns
    -------
    CocoDataset
        Samples in the file's image order; annotations with ``iscrowd`` set
        or of other categories are dropped.

    Raises `InputError` (one line naming the file) for bad JSON, missing
    keys, unknown image ids, bad segmentations or missing image files.
    """
    json_path = Path(json_path)
    d = io.read_json(json_path)
    root = Path(image_root) if image_root is not None else json_path.parent
    if not isinstance(d, dict):
        raise InputError(f"{json_path}: expected a COCO JSON object")
    for key in ("images", "annotations", "categories"):
        if not isinstance(d.get(key), list):
            raise InputError(f"{json_path}: missing key {key!r} (a list)" if key not in d
                             else f"{json_path}: {key!r} must be a list")
    try:
        cats = {int(c["id"]): str(c["name"]) for c in d["categories"]}
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{json_path}: every category needs an integer 'id' and a 'name'") from None
    if len(cats) == 1:
        cat_id, cat_name = next(iter(cats.items()))
    else:
        found = [(i, n) for i, n in cats.items() if n.strip().lower() == category.strip().lower()]
        if not found:
            raise InputError(f"{json_path}: no category {category!r}; the file has {sorted(cats.values())}")
        cat_id, cat_name = found[0]

    samples: dict[int, Sample] = {}
    for k, im in enumerate(d["images"]):
        try:
            image_id, file_name = int(im["id"]), str(im["file_name"])
            width, height = int(im["width"]), int(im["height"])
        except KeyError as e:
            raise InputError(f"{json_path}: image #{k} lacks key {e.args[0]!r}") from None
        except (TypeError, ValueError):
            raise InputError(f"{json_path}: image #{k}: id, width and height must be integers") from None
        if width <= 0 or height <= 0:
            raise InputError(f"{json_path}: image {image_id} has size {width}x{height}")
        if image_id in samples:
            raise InputError(f"{json_path}: duplicate image id {image_id}")
        path = Path(os.path.abspath(root / file_name.replace("\\", "/")))
        if not path.is_file():
            raise InputError(f"{json_path}: image {image_id} not found: {path}")
        src = im.get("source")
        samples[image_id] = Sample(image_id, file_name, path, width, height, [],
                                   src if isinstance(src, str) else "")

    for k, a in enumerate(d["annotations"]):
        if not isinstance(a, dict):
            raise InputError(f"{json_path}: annotation #{k} is not an object")
        where = f"{json_path}: annotation {a.get('id', '#' + str(k))}"
        for key in ("image_id", "category_id", "segmentation"):
            if key not in a:
                raise InputError(f"{where} lacks key {key!r}")
        try:
            if int(a["category_id"]) != cat_id or a.get("iscrowd", 0):
                continue
            sample = samples.get(int(a["image_id"]))
        except (TypeError, ValueError):
            raise InputError(f"{where}: image_id and category_id must be integers") from None
        if sample is None:
            raise InputError(f"{where} refers to unknown image {a['image_id']!r}")
        ann = copy.deepcopy(a)
        ann["segmentation"] = _check_segmentation(ann["segmentation"], where)
        if isinstance(ann["segmentation"], dict) and list(ann["segmentation"]["size"]) != [sample.height,
                                                                                          sample.width]:
            raise InputError(f"{where}: RLE size {ann['segmentation']['size']} does not match image "
                             f"{sample.image_id} ({sample.height}, {sample.width})")
        ann["category_id"] = 1
        sample.annotations.append(ann)
    return CocoDataset(list(samples.values()), cat_name)


def write_coco(coco_dict: dict, path: str | os.PathLike) -> None:
    """Write a COCO dict as indented JSON (folders created)."""
    for key in ("images", "annotations", "categories"):
        if key not in coco_dict:
            raise ValueError(f"`coco_dict` lacks key {key!r}")
    io.write_json(path, coco_dict)


def merge_datasets(datasets: Sequence[CocoDataset], names: Sequence[str] | None = None) -> CocoDataset:
    """One dataset of several, with fresh image and annotation ids.

    A generator scene's source is its folder as written in the COCO file
    (``scene_007``), so two `pestloc synth` folders both have a
    ``scene_000``: those sources are qualified with the dataset's name
    (``names[k]``, default ``"d{k}"``) so that different scenes never share
    a split group. Sources of other images (file stems without augmentation
    suffixes) are kept as they are: copies of one photograph in two files
    still stay on one side of a split.

    >>> a = CocoDataset([Sample(1, "scene_000/left.png", Path("/a/scene_000/left.png"), 8, 8)])
    >>> b = CocoDataset([Sample(1, "scene_000/left.png", Path("/b/scene_000/left.png"), 8, 8),
    ...                  Sample(2, "img3_rot90.png", Path("/b/img3_rot90.png"), 8, 8)])
    >>> m = merge_datasets([a, b], names=["default", "hard"])
    >>> [(s.image_id, s.source) for s in m.samples]
    [(1, 'default/scene_000'), (2, 'hard/scene_000'), (3, 'img3')]
    """
    if not datasets:
        raise ValueError("`datasets` is empty")
    if names is None:
        names = [f"d{k}" for k in range(len(datasets))]
    if len(names) != len(datasets):
        raise ValueError(f"{len(names)} names for {len(datasets)} datasets")
    if len(set(names)) != len(names):
        raise ValueError(f"dataset names must differ, got {list(names)}")
    samples: list[Sample] = []
    ann_id = 0
    for name, ds in zip(names, datasets):
        for s in ds.samples:
            image_id = len(samples) + 1
            anns = []
            for a in s.annotations:
                ann_id += 1
                anns.append({**copy.deepcopy(a), "id": ann_id, "image_id": image_id})
            scene = _SCENE_DIR.match(PurePosixPath(s.file_name.replace("\\", "/")).parent.name)
            source = f"{name}/{s.source}" if scene and s.source == source_key(s.file_name) else s.source
            samples.append(Sample(image_id, s.file_name, s.path, s.width, s.height, anns, source))
    return CocoDataset(samples, datasets[0].category_name)


# ------------------------------------------------------------------ split
def split_by_source(dataset: CocoDataset, val_fraction: float = 0.2,
                    seed: int = 0) -> tuple[CocoDataset, CocoDataset]:
    """Seeded train/val split that never puts one source on both sides.

    Sources (sorted, then shuffled with ``default_rng(seed)``) are added to
    val while that brings its image count closer to ``val_fraction * n``.
    With >= 2 sources val and train are both non-empty; with one source
    everything goes to train. The result does not depend on sample order.

    Returns
    -------
    train, val : CocoDataset
        Samples keep the dataset's order within each side.
    """
    val_fraction = float(val_fraction)
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"`val_fraction` must be in (0, 1), got {val_fraction}")
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(dataset.samples):
        groups.setdefault(s.source, []).append(i)
    keys = sorted(groups)
    order = [keys[j] for j in np.random.default_rng(seed).permutation(len(keys))]
    target = val_fraction * len(dataset)
    val_keys: list[str] = []
    count = 0
    for k in order:
        size = len(groups[k])
        if abs(count + size - target) < abs(count - target):
            val_keys.append(k)
            count += size
    if len(keys) >= 2:
        if not val_keys:
            val_keys.append(min(order, key=lambda k: len(groups[k])))
        elif len(val_keys) == len(keys):
            val_keys.pop()
    val_set = set(val_keys)
    train_idx = [i for i, s in enumerate(dataset.samples) if s.source not in val_set]
    val_idx = [i for i, s in enumerate(dataset.samples) if s.source in val_set]
    return dataset.subset(train_idx), dataset.subset(val_idx)


# ------------------------------------------------------------------ LabelMe
def _is_labelme(d: Any) -> bool:
    return isinstance(d, dict) and isinstance(d.get("shapes"), list)


def _image_suffix(data: bytes) -> str:
    if data.startswith(b"\x89PNG"):
        return ".png"
    if data.startswith(b"\xff\xd8"):
        return ".jpg"
    if data[:2] in (b"II", b"MM"):
        return ".tif"
    if data.startswith(b"BM"):
        return ".bmp"
    return ".png"


def _labelme_image(jpath: Path, d: dict, folder: Path, out: Path | None) -> tuple[Path, tuple[int, int]]:
    """Path of the image of one LabelMe file (embedded data written beside `out`) and its (H, W)."""
    rel = str(d.get("imagePath") or "").replace("\\", "/")
    path = (jpath.parent / rel) if rel else None
    if path is not None and path.is_file():
        img = io.read_image(path)
        return path, img.shape[:2]
    if not d.get("imageData"):
        raise InputError(f"{jpath}: image {rel or '(no imagePath)'} not found and no embedded imageData")
    try:
        data = base64.b64decode(d["imageData"], validate=False)
    except (binascii.Error, TypeError, ValueError):
        raise InputError(f"{jpath}: imageData is not valid base64") from None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{jpath}: embedded imageData cannot be decoded as an image")
    if out is None:
        raise InputError(f"{jpath}: image {rel or '(no imagePath)'} not found; pass `out` so the embedded "
                         "imageData can be written beside it")
    name = PurePosixPath(rel).name if rel else jpath.stem + _image_suffix(data)
    dest = out.parent / jpath.parent.relative_to(folder) / name
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_bytes(data)
    return dest, img.shape[:2]


def _shape_polygon(shape: dict, jpath: Path, k: int) -> list[float] | None:
    """Flat ``[x0, y0, x1, y1, ...]`` of a polygon or rectangle shape; None for other types."""
    kind = shape.get("shape_type") or "polygon"
    try:
        pts = np.asarray(shape.get("points", []), dtype=float).reshape(-1, 2)
    except (TypeError, ValueError):
        raise InputError(f"{jpath}: shape {k} has malformed points") from None
    if kind == "rectangle":
        if len(pts) != 2:
            raise InputError(f"{jpath}: shape {k} is a rectangle with {len(pts)} points; need 2")
        (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
        pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
    elif kind != "polygon":
        return None
    if len(pts) < 3:
        raise InputError(f"{jpath}: shape {k} ({shape.get('label')!r}) is a polygon with {len(pts)} "
                         "points; need >= 3")
    if not np.isfinite(pts).all():
        raise InputError(f"{jpath}: shape {k} has non-finite points")
    return pts.ravel().tolist()


def labelme_to_coco(folder: str | os.PathLike, *, label: str = "larva",
                    out: str | os.PathLike | None = None) -> dict:
    """Convert a folder of LabelMe JSON files into one COCO dict (and write it to `out`).

    Every ``*.json`` under `folder` holding a ``shapes`` list is read (others
    are ignored, so the COCO output may sit in the same folder). Shapes
    whose label equals `label` (case-insensitive) become instances:
    ``polygon`` (the default when ``shape_type`` is missing) as is,
    ``rectangle`` as its 4 corners; shapes sharing a ``group_id`` form one
    instance. Other shape types are skipped and counted (a log warning and
    ``info["skipped_shapes"]``). ``area`` and ``bbox`` come from the polygon
    rasterised by pycocotools; instances that rasterise to nothing are
    dropped. Images with no instance are kept (negatives).

    The image is ``imagePath`` relative to the JSON; when that file is
    missing the embedded ``imageData`` is written beside `out` (same
    relative layout). ``file_name`` is relative to ``out``'s folder, or to
    `folder` when `out` is None.

    Raises `InputError` for a folder without LabelMe files, a polygon with
    fewer than 3 points, or an image that cannot be found.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"LabelMe folder not found: {folder}")
    outp = Path(out) if out is not None else None
    files = []
    for jpath in sorted(folder.rglob("*.json")):
        if outp is not None and jpath.resolve() == outp.resolve():
            continue
        try:
            d = io.read_json(jpath)
        except InputError:
            log.warning("%s: not valid JSON, skipped", jpath)
            continue
        if _is_labelme(d):
            files.append((jpath, d))
    if not files:
        raise InputError(f"{folder}: no LabelMe JSON files (*.json with a 'shapes' list)")
    root = outp.parent if outp is not None else folder
    want = label.strip().lower()
    images, anns = [], []
    skipped: Counter[str] = Counter()
    n_empty = 0
    for image_id, (jpath, d) in enumerate(files, start=1):
        path, (h, w) = _labelme_image(jpath, d, folder, outp)
        decl = (d.get("imageHeight"), d.get("imageWidth"))
        if None not in decl and decl != (h, w):
            raise InputError(f"{jpath}: imageWidth x imageHeight {decl[1]}x{decl[0]} differ from the image "
                             f"({w}x{h})")
        try:
            name = Path(os.path.relpath(path.resolve(), root.resolve())).as_posix()
        except ValueError:
            name = path.resolve().as_posix()
        images.append({"id": image_id, "file_name": name, "width": int(w), "height": int(h)})
        instances: dict[Any, list[list[float]]] = {}
        for k, shape in enumerate(d["shapes"]):
            if not isinstance(shape, dict):
                raise InputError(f"{jpath}: shape {k} is not an object")
            if str(shape.get("label", "")).strip().lower() != want:
                continue
            poly = _shape_polygon(shape, jpath, k)
            if poly is None:
                skipped[str(shape.get("shape_type"))] += 1
                continue
            gid = shape.get("group_id")
            instances.setdefault(("g", gid) if gid is not None else ("s", k), []).append(poly)
        for polys in instances.values():
            rle = mask_utils.merge(mask_utils.frPyObjects(polys, h, w))
            area = float(mask_utils.area(rle))
            if area == 0:
                n_empty += 1
                continue
            anns.append({"id": len(anns) + 1, "image_id": image_id, "category_id": 1,
                         "segmentation": [[round(v, 3) for v in p] for p in polys], "area": area,
                         "bbox": [float(v) for v in mask_utils.toBbox(rle)], "iscrowd": 0})
    if skipped:
        log.warning("skipped %d LabelMe shapes of unsupported types: %s", sum(skipped.values()),
                    ", ".join(f"{n} {t}" for t, n in sorted(skipped.items())))
    if n_empty:
        log.warning("dropped %d instances whose polygons cover no pixel", n_empty)
    coco = {"info": {"description": f"pestloc: converted from LabelMe ({folder})",
                     "skipped_shapes": dict(sorted(skipped.items())), "empty_instances": n_empty},
            "images": images, "annotations": anns, "categories": [{"id": 1, "name": label}]}
    if outp is not None:
        write_coco(coco, outp)
    return coco
