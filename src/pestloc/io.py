"""File I/O: the only module that reads or writes files.

Calibrations (our JSON, OpenCV FileStorage YAML/XML), images, results.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .errors import CalibrationError, InputError, NoImageSizeError
from .types import Camera, StereoCalibration, rigid_transform_problem

CALIB_FORMAT = "pestloc.stereo-calibration/1"


# ------------------------------------------------------------ calibration
def calibration_to_dict(calib: StereoCalibration) -> dict[str, Any]:
    d: dict[str, Any] = {
        "format": CALIB_FORMAT,
        "image_size": list(calib.image_size_wh),
        "left": {"K": calib.left.K.tolist(), "dist": calib.left.dist.tolist()},
        "right": {"K": calib.right.K.tolist(), "dist": calib.right.dist.tolist()},
        "R": calib.R.tolist(),
        "T": calib.T.tolist(),
        "units": "mm",
    }
    if calib.rms_px is not None:
        d["rms_px"] = float(calib.rms_px)
    if calib.rms_per_pair_px is not None:
        d["rms_per_pair_px"] = [float(v) for v in calib.rms_per_pair_px]
    for k, v in calib.extra.items():
        d.setdefault(k, v)
    return d


def calibration_from_dict(d: dict[str, Any], *, source: str = "calibration") -> StereoCalibration:
    try:
        fmt = d.get("format", CALIB_FORMAT)
        if not str(fmt).startswith("pestloc.stereo-calibration/"):
            raise CalibrationError(f"{source}: unknown format {fmt!r}")
        known = {"format", "image_size", "left", "right", "R", "T", "units", "rms_px", "rms_per_pair_px"}
        extra = {k: v for k, v in d.items() if k not in known}
        if d.get("units", "mm") != "mm":
            raise CalibrationError(f"{source}: units must be 'mm', got {d.get('units')!r}")
        rms_pp = d.get("rms_per_pair_px")
        size = d["image_size"]
        if (not isinstance(size, (list, tuple)) or len(size) != 2
                or not all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
                           and np.isfinite(v) and float(v).is_integer() and v > 0 for v in size)):
            raise CalibrationError(f"{source}: image_size must be [width, height] in whole pixels, got {size!r}")
        for side in ("left", "right"):
            if not isinstance(d[side], dict):
                raise CalibrationError(f"{source}: {side!r} must be an object with K and dist")
        rms = d.get("rms_px")
        if rms is not None and (isinstance(rms, bool) or not isinstance(rms, (int, float)) or not np.isfinite(rms)):
            raise CalibrationError(f"{source}: rms_px must be a number or null, got {rms!r}")
        return StereoCalibration(
            image_size_wh=tuple(int(v) for v in size),
            left=Camera(np.array(d["left"]["K"], float), np.array(d["left"]["dist"], float)),
            right=Camera(np.array(d["right"]["K"], float), np.array(d["right"]["dist"], float)),
            R=np.array(d["R"], float), T=np.array(d["T"], float),
            rms_px=d.get("rms_px"), rms_per_pair_px=tuple(rms_pp) if rms_pp is not None else None,
            extra=extra)
    except CalibrationError:
        raise
    except KeyError as e:
        raise CalibrationError(f"{source}: missing key {e.args[0]!r}") from None
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{source}: {e}") from None


def read_calibration(path: str | os.PathLike, extrinsics: str | os.PathLike | None = None, *,
                     image_size: tuple[int, int] | None = None) -> StereoCalibration:
    """Read a calibration: our JSON, or OpenCV YAML/XML (``M1 D1 M2 D2 R T``).

    OpenCV's stereo_calib sample writes intrinsics and extrinsics to two
    files; pass the second as `extrinsics`, or give one file holding all six.
    It writes no image size: an OpenCV file without ``image_size`` takes
    `image_size` (``(width, height)`` of the images it is used with) if given.
    """
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"calibration file not found: {path}")
    if path.suffix.lower() == ".json":
        try:
            d = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise CalibrationError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(d, dict):
            raise CalibrationError(f"{path}: expected a JSON object")
        return calibration_from_dict(d, source=str(path))
    return _read_opencv_calibration(path, Path(extrinsics) if extrinsics else None, image_size)


def _read_opencv_calibration(path: Path, extrinsics: Path | None,
                             image_size: tuple[int, int] | None = None) -> StereoCalibration:
    nodes: dict[str, np.ndarray] = {}
    size = None
    for p in [path] + ([extrinsics] if extrinsics else []):
        if not p.is_file():
            raise CalibrationError(f"calibration file not found: {p}")
        try:
            fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
        except cv2.error as e:
            raise CalibrationError(f"{p}: not an OpenCV FileStorage file ({str(e).strip()[:80]})") from None
        if not fs.isOpened():
            raise CalibrationError(f"{p}: cannot be read as OpenCV YAML/XML")
        for key in ("M1", "D1", "M2", "D2", "R", "T"):
            n = fs.getNode(key)
            if not n.empty():
                nodes[key] = n.mat()
        for key in ("image_size", "imageSize"):
            n = fs.getNode(key)
            if not n.empty():
                m = n.mat()
                size = tuple(int(v) for v in (m.ravel() if m is not None else [n.at(0).real(), n.at(1).real()]))
        fs.release()
    if extrinsics is None and ("R" not in nodes or "T" not in nodes):
        sibling = path.with_name("extrinsics" + path.suffix)
        if sibling.is_file() and sibling != path:
            return _read_opencv_calibration(path, sibling, image_size)
    missing = [k for k in ("M1", "D1", "M2", "D2", "R", "T") if k not in nodes]
    if missing:
        raise CalibrationError(f"{path}: OpenCV calibration lacks {', '.join(missing)} "
                               "(pass the extrinsics file too)")
    if size is None and image_size is not None:
        size = tuple(int(v) for v in image_size)
    if size is None:
        raise NoImageSizeError(f"{path}: OpenCV calibration has no image_size; pestloc needs it "
                               "(add `image_size: [W, H]`, or give the images it is for)")
    try:
        return StereoCalibration(size, Camera(nodes["M1"], nodes["D1"].ravel()),
                                 Camera(nodes["M2"], nodes["D2"].ravel()), nodes["R"], nodes["T"].ravel())
    except ValueError as e:
        raise CalibrationError(f"{path}: {e}") from None


def write_calibration(path: str | os.PathLike, calib: StereoCalibration) -> None:
    """Write our JSON (``.json``) or OpenCV YAML (``.yml``/``.yaml``/``.xml``)."""
    path = Path(path)
    _ensure_parent(path)
    if path.suffix.lower() == ".json":
        path.write_text(json.dumps(calibration_to_dict(calib), indent=2) + "\n")
        return
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    if not fs.isOpened():
        raise InputError(f"cannot write {path}")
    fs.write("image_size", np.array(calib.image_size_wh, dtype=np.int32).reshape(1, 2))
    fs.write("M1", calib.left.K)
    fs.write("D1", calib.left.dist.reshape(1, -1))
    fs.write("M2", calib.right.K)
    fs.write("D2", calib.right.dist.reshape(1, -1))
    fs.write("R", calib.R)
    fs.write("T", calib.T.reshape(3, 1))
    if calib.rms_px is not None:
        fs.write("rms_px", float(calib.rms_px))
    fs.release()


def _ensure_parent(path: Path) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create folder {path.parent}: {e.strerror}") from None
    if not os.access(path.parent, os.W_OK):
        raise InputError(f"folder {path.parent} is not writable")


# ------------------------------------------------------------------ images
def read_image(path: str | os.PathLike, *, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Read an 8-bit grey or BGR image (or a 16-bit instance map) with clear errors."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"image not found: {path}")
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        raise InputError(f"image file is empty: {path}")
    img = cv2.imdecode(data, flags)
    if img is None:
        raise InputError(f"cannot decode image (corrupt or unsupported): {path}")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def write_image(path: str | os.PathLike, image: np.ndarray) -> None:
    path = Path(path)
    _ensure_parent(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image)
    if not ok:
        raise InputError(f"cannot encode image {path}")
    buf.tofile(str(path))


def write_json(path: str | os.PathLike, obj: Any) -> None:
    path = Path(path)
    _ensure_parent(path)
    text = json.dumps(obj, indent=2, default=_json_default) + "\n"
    try:
        path.write_text(text)
    except OSError as e:
        raise InputError(f"cannot write {path}: {e.strerror or e}") from None


def read_json(path: str | os.PathLike) -> Any:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"file not found: {path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: not valid JSON ({e})") from None


def _json_default(o: Any) -> Any:
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return None if not np.isfinite(o) else float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")


def list_images(spec: str | os.PathLike) -> list[Path]:
    """Images named by a folder, a glob pattern or a single file, sorted by name."""
    import glob as _glob
    p = Path(spec)
    if p.is_dir():
        files = [f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file()]
    elif p.is_file():
        files = [p]
    else:
        files = [Path(f) for f in _glob.glob(str(spec)) if Path(f).is_file()]
    return sorted(files, key=lambda f: (f.name, str(f)) if p.is_dir() else (str(f.parent), f.name))


def read_extrinsics(path: str | os.PathLike) -> np.ndarray:
    """ROBOT_FROM_CAMERA.json -> (4, 4) rigid transform in mm."""
    d = read_json(path)
    if not isinstance(d, dict) or d.get("format") != "pestloc.extrinsics/1":
        raise InputError(f"{path}: expected format 'pestloc.extrinsics/1'")
    if d.get("units", "mm") != "mm":
        raise InputError(f"{path}: units must be 'mm'")
    try:
        M = np.array(d["robot_from_camera"], dtype=float)
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{path}: needs robot_from_camera as a 4x4 list") from None
    problem = rigid_transform_problem(M)
    if problem:
        raise InputError(f"{path}: robot_from_camera {problem}")
    return M


def open_onnx(path: str | os.PathLike, *, what: str, needed_by: str, threads: int | None = None):
    """An ONNX Runtime CPU session of `path` and its custom metadata (str -> str).

    `what` names the file in errors ("model", "edge refiner"), `needed_by`
    the feature that needs onnxruntime. Raises `InputError` (one line) when
    onnxruntime is missing, the file does not exist or cannot be loaded.
    """
    try:
        import onnxruntime as ort
    except ImportError:  # pragma: no cover - depends on the install
        raise InputError(f"{needed_by} needs onnxruntime: pip install onnxruntime") from None
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} file {path} does not exist")
    so = ort.SessionOptions()
    if threads:
        so.intra_op_num_threads = int(threads)
    so.log_severity_level = 3
    try:
        session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        raise InputError(f"cannot load {what} {path}: {str(e).splitlines()[0][:200]}") from None
    return session, dict(session.get_modelmeta().custom_metadata_map)
