"""``pestloc demo``: generate scenes, locate every larva, score against ground truth.

The numbers it prints come from synthetic scenes (``pestloc synth``), not
from field images.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from .. import io
from ..errors import InputError
from ..progress import progress_bar


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def demo(
    out: Path = typer.Option(Path("demo_out"), "--out", help="Folder for scenes, results, pictures."),
    scenes: int = typer.Option(6, "--scenes", min=1, help="Number of generated stereo pairs."),
    seed: int = typer.Option(7, "--seed", min=0),
    difficulty: str = typer.Option("default", "--difficulty", help="easy, default or hard."),
    segmenter: str = typer.Option("nir", "--segmenter"),
    full_frame: bool = typer.Option(False, "--full-frame",
                                    help="Render the whole 3072x2048 sensor (slower) instead of a 1536x1024 window."),
) -> None:
    """Generate a few synthetic stereo scenes, locate every larva, print 3D errors and a summary."""
    from ..evaluation import evaluate
    from ..pipeline import Locator
    from ..rectification import StereoRig
    from ..report import print_summary, to_markdown, write_plots
    from ..results import to_result_dict
    from ..segmentation import available
    from ..synthetic import PRESETS, write_dataset
    from .evaluate import load_scene
    from .locate import write_annotations

    if difficulty not in PRESETS:
        raise InputError(f"--difficulty must be one of {sorted(PRESETS)}, got {difficulty!r}")
    if segmenter not in available() or segmenter == "truth":
        raise InputError(f"--segmenter must be one of {sorted(set(available()) - {'truth'})}, got {segmenter!r}")
    console = Console()
    console.print("[bold]pestloc demo[/] — synthetic NIR stereo scenes with exact ground truth "
                  "(not field images)")
    roi = None if full_frame else (768, 512, 1536, 1024)
    t0 = time.perf_counter()
    scene_dirs = write_dataset(out / "scenes", n_scenes=scenes, seed=seed, config=PRESETS[difficulty], roi=roi,
                               progress=True)
    console.print(f"generated {len(scene_dirs)} pair(s) in {time.perf_counter() - t0:.1f} s "
                  f"({'3072x2048' if roi is None else f'{roi[2]}x{roi[3]} window of the 3072x2048 sensor'})")
    locators: dict[str, Locator] = {}
    truths, results, times = [], [], []
    with progress_bar("locating", len(scene_dirs)) as advance:
        for d in scene_dirs:
            key = (d / "calib.json").read_text()
            if key not in locators:
                locators[key] = Locator(StereoRig.from_calibration(io.read_calibration(d / "calib.json")),
                                        segmenter=segmenter)
            loc = locators[key]
            t = time.perf_counter()
            left, right = io.read_image(d / "left.png"), io.read_image(d / "right.png")
            decode_ms = 1e3 * (time.perf_counter() - t)
            det = loc.locate(left, right)
            res = to_result_dict(det, left_image=f"{d.name}/left.png", right_image=f"{d.name}/right.png",
                                 decode_ms=decode_ms)
            times.append(res["timings_ms"]["total"])
            io.write_json(out / "results" / f"{d.name}.json", res)
            write_annotations(out / "annotated", d.name, det, left, right)
            truths.append(load_scene(out / "scenes", d))
            results.append(res)
            advance()
    rep = evaluate(truths, results)
    _target_table(console, rep)
    print_summary(rep, console=console)
    console.print(f"processing time per pair: median {np.median(times):.1f} ms "
                  f"(min {min(times):.1f}, max {max(times):.1f}; decoding excluded)")
    io.write_json(out / "report.json", rep)
    (out / "report.md").write_text(to_markdown(rep))
    by_scene = {t.name: r for t, r in zip(truths, results)}
    write_plots(rep, out / "scenes", out / "plots", results=by_scene)
    console.print(f"wrote {out}/report.json, report.md, plots/, annotated/ and results/ "
                  "(numbers from synthetic scenes)")


def _target_table(console: Console, rep: dict) -> None:
    t = Table(title="targets (error = located - truth, mm)")
    for c in ("scene", "gt", "target", "IoU", "dX", "dY", "dZ", "3D", "fire", "flags (gt | located)"):
        t.add_column(c, justify="right" if c not in ("scene", "flags (gt | located)") else "left")
    for p in rep.get("per_target", []):
        e = p.get("error_mm")
        cells = ["-"] * 4 if e is None else [f"{v:+.2f}" for v in e] + [f"{np.linalg.norm(e):.2f}"]
        t.add_row(p.get("scene", ""), str(p.get("gt_id") or "-"), str(p.get("target_id") or "-"),
                  "-" if p.get("iou") is None else f"{p['iou']:.2f}", *cells,
                  "yes" if p.get("fire") else "no",
                  f"{','.join(p.get('flags') or [])} | {','.join(p.get('target_flags') or [])}")
    console.print(t)
