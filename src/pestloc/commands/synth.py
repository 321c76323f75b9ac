"""``pestloc synth``: write a seeded synthetic stereo dataset with ground truth."""

from __future__ import annotations

import math
import typing
from dataclasses import fields, replace
from pathlib import Path

import typer

from .. import io
from ..errors import CalibrationError, InputError


def register(app: typer.Typer) -> None:
    app.command("synth")(synth)


def _parse_board(board: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in board.lower().split("x"))
    except ValueError:
        raise InputError(f"--board must look like 9x6, got {board!r}") from None
    if w < 2 or h < 2:
        raise InputError(f"--board needs at least 2x2 inner corners, got {board!r}")
    return w, h


def _parse_settings(items: list[str], cfg) -> dict:
    """``KEY=VALUE`` strings as `SceneConfig` field overrides, typed as the dataclass declares them.

    A pair field takes two comma-separated numbers (``body_width_mm=2,4``);
    a flag takes true/false/1/0. Numbers must be finite; a key given twice is
    an error. Range checks are `SceneConfig`'s own.
    """
    hints = typing.get_type_hints(type(cfg))
    types = {f.name: hints[f.name] for f in fields(cfg) if f.name != "name"}
    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key, text = key.strip(), text.strip()
        if not sep or not key or not text:
            raise InputError(f"--set takes KEY=VALUE, got {item!r}")
        if key not in types:
            raise InputError(f"--set: no scene setting {key!r}; one of: {', '.join(sorted(types))}")
        if key in out:
            raise InputError(f"--set {key} given twice")
        kind = typing.get_origin(types[key]) or types[key]
        try:
            if kind is tuple:
                value = tuple(float(v) for v in text.split(","))
                if len(value) != len(getattr(cfg, key)) or not all(math.isfinite(v) for v in value):
                    raise ValueError
            elif kind is bool:
                if text.lower() not in ("true", "false", "1", "0"):
                    raise ValueError
                value = text.lower() in ("true", "1")
            elif kind is int:
                value = int(text)
            else:
                value = float(text)
                if not math.isfinite(value):
                    raise ValueError
        except ValueError:
            want = {tuple: "two finite numbers LOW,HIGH", bool: "true or false", int: "an integer"}.get(
                kind, "a finite number")
            raise InputError(f"--set {key}: expected {want}, got {text!r}") from None
        out[key] = value
    return out


def synth(
    out: Path = typer.Option(..., "--out", help="Output folder (created)."),
    scenes: int = typer.Option(10, "--scenes", help="Number of stereo scenes."),
    seed: int = typer.Option(0, "--seed", help="Dataset seed; scene i uses default_rng(\\[seed, i])."),
    difficulty: str = typer.Option("default", "--difficulty", help="easy, default or hard."),
    roi: tuple[int, int, int, int] = typer.Option(None, "--roi", help="Sensor window X Y W H (pixels)."),
    chessboards: int = typer.Option(0, "--chessboards", help="Also render K stereo chessboard pairs."),
    board: str = typer.Option("9x6", "--board", help="Chessboard inner corners, columns x rows."),
    square_mm: float = typer.Option(30.0, "--square-mm", help="Chessboard square side, mm."),
    color: bool = typer.Option(False, "--color", help="BGR images with red larvae (for an HSV segmenter)."),
    rig: Path = typer.Option(None, "--rig", help="Calibration JSON/YAML of the rig to render with."),
    baseline_mm: float = typer.Option(None, "--baseline-mm", help="Reference rig with this baseline, mm."),
    focal_px: float = typer.Option(None, "--focal-px", help="Reference rig with this focal length, px."),
    vertical: bool = typer.Option(False, "--vertical", help="Reference rig with the second camera below."),
    depth_range_mm: tuple[float, float] = typer.Option(None, "--depth-range-mm",
                                                       help="Leaf/larva depths NEAR FAR, mm."),
    larvae: int = typer.Option(None, "--larvae", help="This many larvae per scene (fewer where the leaves leave no room for one)."),
    markers: int = typer.Option(0, "--markers", help="Bright disc markers per scene (geometry checks)."),
    jpeg: int = typer.Option(None, "--jpeg", help="JPEG round-trip quality (0 = off)."),
    left_only: bool = typer.Option(False, "--left-only", help="Render only the left view (segmenter training data)."),
    settings: list[str] = typer.Option(None, "--set", metavar="KEY=VALUE",
                                       help="Change one setting of the preset (repeatable), e.g. "
                                            "p_overlap=0.5 or body_width_mm=2,4 (docs/synthetic.md)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Show a progress bar."),
) -> None:
    """Render seeded synthetic NIR stereo scenes (images, instance maps, calib.json, gt.json, COCO)."""
    from ..synthetic import PRESETS, default_calibration, write_dataset

    if scenes < 0:
        raise InputError(f"--scenes must be >= 0, got {scenes}")
    if chessboards < 0:
        raise InputError(f"--chessboards must be >= 0, got {chessboards}")
    if seed < 0:
        raise InputError(f"--seed must be >= 0, got {seed}")
    if difficulty not in PRESETS:
        raise InputError(f"--difficulty must be one of {sorted(PRESETS)}, got {difficulty!r}")
    if larvae is not None and not 0 <= larvae <= 50:
        raise InputError(f"--larvae must be in 0..50, got {larvae}")
    if markers < 0:
        raise InputError(f"--markers must be >= 0, got {markers}")
    board_wh = _parse_board(board)
    if not square_mm > 0:
        raise InputError(f"--square-mm must be > 0, got {square_mm}")
    overrides: dict = {"color": color, "n_markers": markers}
    if depth_range_mm is not None:
        overrides["depth_range_mm"] = tuple(depth_range_mm)
    if jpeg is not None:
        overrides["jpeg_quality"] = jpeg
    extra = _parse_settings(settings or [], PRESETS[difficulty])
    given = {"color": ("--color", color), "n_markers": ("--markers", markers != 0),
             "depth_range_mm": ("--depth-range-mm", depth_range_mm is not None),
             "jpeg_quality": ("--jpeg", jpeg is not None)}
    for key in extra:
        option, used = given.get(key, ("", False))
        if used:
            raise InputError(f"--set {key} and {option} both given: use one")
    overrides.update(extra)
    try:
        cfg = replace(PRESETS[difficulty], **overrides)
    except ValueError as e:
        raise InputError(f"impossible scene settings: {e}") from None
    if rig is not None:
        if baseline_mm is not None or focal_px is not None or vertical:
            raise InputError("--rig cannot be combined with --baseline-mm, --focal-px or --vertical")
        try:
            calib = io.read_calibration(rig)
        except CalibrationError as e:
            raise InputError(str(e)) from None
    else:
        try:
            calib = default_calibration(0, vertical=vertical,
                                        **({"baseline_mm": baseline_mm} if baseline_mm is not None else {}),
                                        **({"focal_px": focal_px} if focal_px is not None else {}))
        except ValueError as e:
            raise InputError(f"impossible rig: {e}") from None
    try:
        folders = write_dataset(out, n_scenes=scenes, seed=seed, config=cfg, calib=calib, roi=roi,
                                chessboards=chessboards, board_wh=board_wh, square_mm=square_mm,
                                n_larvae=larvae, progress=progress, right=not left_only)
    except ValueError as e:  # e.g. a rig file with a distortion model the renderer cannot invert
        raise InputError(f"cannot render with these settings: {e}") from None
    typer.echo(f"wrote {len(folders)} scenes to {out}" + (f" and {chessboards} chessboard pairs" if chessboards
                                                          else ""))
