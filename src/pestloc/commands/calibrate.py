"""``pestloc calibrate``: stereo (or one moved camera) calibration from chessboards."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from .. import io
from ..calibration import Board, calibrate_mono, calibrate_stereo, mono_rig
from ..errors import InputError
from ..progress import progress_bar

log = logging.getLogger(__name__)


def register(app: typer.Typer) -> None:
    app.command("calibrate")(calibrate)


def calibrate(
    left: str = typer.Option(..., "--left", help="Left images: a folder or a quoted glob."),
    right: str = typer.Option(None, "--right", help="Right images (not with --mono)."),
    board: str = typer.Option("9x6", help="Inner corners, columns x rows."),
    square_mm: float = typer.Option(30.0, "--square-mm", help="Side of one square, mm."),
    out: Path = typer.Option(..., "--out", help="Calibration JSON (or .yml/.xml for OpenCV YAML)."),
    yaml_out: Path = typer.Option(None, "--yaml", help="Also write OpenCV FileStorage YAML here."),
    mono: bool = typer.Option(False, "--mono", help="One camera moved by a known baseline."),
    baseline_mm: float = typer.Option(None, "--baseline-mm",
                                      help="--mono: distance the camera moved, mm (negative: the other way)."),
    baseline_axis: str = typer.Option("x", "--baseline-axis",
                                      help="--mono: x (moved to image right) or y (moved to image down)."),
) -> None:
    """Calibrate a stereo rig from chessboard pairs (Zhang's method) and write CALIB.json."""
    try:
        brd = Board.parse(board, square_mm)
    except ValueError as e:
        raise InputError(str(e)) from None
    console = Console(stderr=True)
    lefts = io.list_images(left)
    if not lefts:
        raise InputError(f"no images found for --left {left!r}")
    if mono:
        if baseline_mm is None:
            raise InputError("--mono needs --baseline-mm")
        if baseline_axis not in ("x", "y"):
            raise InputError(f"--baseline-axis must be x or y, got {baseline_axis!r}")
        imgs = [io.read_image(p) for p in lefts]
        with progress_bar("finding corners", len(imgs)) as advance:
            cam, rms, used, skipped = calibrate_mono(imgs, brd, names=[p.name for p in lefts], progress=advance)
        for s in skipped:
            console.print(f"[yellow]warning:[/] board not found in {s}: skipped")
        h, w = imgs[0].shape[:2]
        try:
            calib = mono_rig(cam, (w, h), baseline_mm, baseline_axis, rms_px=rms)
        except ValueError as e:
            raise InputError(str(e)) from None
        _summary(console, calib, used, skipped, per_pair=None)
    else:
        if right is None:
            raise InputError("--right is required (or use --mono)")
        rights = io.list_images(right)
        if len(rights) != len(lefts):
            raise InputError(f"{len(lefts)} left images but {len(rights)} right images")
        L = [io.read_image(p) for p in lefts]
        R = [io.read_image(p) for p in rights]
        names = [f"{a.name}/{b.name}" for a, b in zip(lefts, rights)]
        with progress_bar("finding corners", len(L)) as advance:
            rep = calibrate_stereo(L, R, brd, names=names, progress=advance)
        # (each skipped pair is logged once by `calibration`, naming the image(s) without a board)
        calib = rep.calibration
        _summary(console, calib, list(rep.used), list(rep.skipped), per_pair=rep.rms_per_pair_px)
    io.write_calibration(out, calib)
    if yaml_out is not None:
        io.write_calibration(yaml_out, calib)
    console.print(f"wrote {out}" + (f" and {yaml_out}" if yaml_out else ""))


def _summary(console: Console, calib, used, skipped, per_pair) -> None:
    from ..rectification import StereoRig
    t = Table(title="calibration", show_header=True)
    t.add_column("")
    t.add_column("left", justify="right")
    t.add_column("right", justify="right")
    for key in ("fx", "fy", "cx", "cy"):
        t.add_row(key, f"{getattr(calib.left, key):.2f}", f"{getattr(calib.right, key):.2f}")
    console.print(t)
    console.print(f"pairs used {len(used)}, skipped {len(skipped)}; RMS reprojection "
                  f"{calib.rms_px:.3f} px" if calib.rms_px is not None else "")
    console.print(f"baseline {calib.baseline_mm:.3f} mm, T = {np.round(calib.T, 4).tolist()}, "
                  f"rotation between cameras {StereoRig.rotation_deg(calib.R):.3f} deg")
    if per_pair:
        worst = sorted(zip(per_pair, used), reverse=True)[:3]
        console.print("worst pairs: " + ", ".join(f"{n} ({e:.3f} px)" for e, n in worst))
