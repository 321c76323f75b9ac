"""Render an evaluation report: terminal tables (rich), Markdown, PNG plots.

Reused by ``pestloc evaluate`` and the demo. Plots use matplotlib's
object API (`matplotlib.figure.Figure`, Agg canvas): no pyplot, no global
backend switch, safe on headless machines.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["print_summary", "summary_tables", "to_markdown", "write_plots"]

_AXES = ("x", "y", "z", "xy_plane", "xyz")


def _f(v: Any, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f} %"


def _get(d: dict | None, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def summary_tables(report: dict) -> list[tuple[str, list[str], list[list[str]]]]:
    """The summary as ``(title, header, rows)`` tables of strings (shared by rich and Markdown)."""
    un = report.get("unflagged") or {}
    tables = []
    rows = []
    for label, blk in (("all", report), ("unflagged", un)):
        d = blk.get("detection") or {}
        rows.append([label] + [_f(d.get(k)) for k in ("n_gt", "tp", "fp", "fn", "precision", "recall", "f1")])
    iou = _get(report, "detection", "iou_threshold")
    tables.append((f"Detection (mask IoU >= {_f(iou, 2)})",
                   ["larvae", "n_gt", "tp", "fp", "fn", "precision", "recall", "f1"], rows))

    rows = []
    for ax in _AXES:
        a, u = _get(report, "errors_mm", ax) or {}, _get(un, "errors_mm", ax) or {}
        rows.append([ax] + [_f(a.get(k)) for k in ("mean", "max", "rmse")]
                    + [_f(u.get(k)) for k in ("mean", "max", "rmse")])
    n_all, n_un = _get(report, "errors_mm", "n"), _get(un, "errors_mm", "n")
    tables.append((f"3D error, located - truth (mm; |err|; n = {_f(n_all)} all, {_f(n_un)} unflagged)",
                   ["axis", "mean", "max", "rmse", "unflagged mean", "unflagged max", "unflagged rmse"], rows))

    seg = report.get("segmentation") or {}
    spot = _get(report, "strike", "spot_diameter_mm")
    rows = [["hit rate (spot " + _f(spot, 1) + " mm)", _pct(_get(report, "strike", "hit_rate")),
             _pct(_get(un, "strike", "hit_rate"))],
            ["fire=true: on larvae / hits / on FPs",
             f"{_f(_get(report, 'strike', 'fired'))} / {_f(_get(report, 'strike', 'fired_hits'))} / "
             f"{_f(_get(report, 'strike', 'fired_fp'))}",
             f"{_f(_get(un, 'strike', 'fired'))} / {_f(_get(un, 'strike', 'fired_hits'))}"],
            ["Z MAPE", _f(_get(report, "errors_mm", "z", "mape_pct"), 3) + " %",
             _f(_get(un, "errors_mm", "z", "mape_pct"), 3) + " %"],
            ["X err / body width (mean, max)",
             f"{_f(_get(report, 'errors_over_body_width', 'x', 'mean'))}, "
             f"{_f(_get(report, 'errors_over_body_width', 'x', 'max'))}",
             f"{_f(_get(un, 'errors_over_body_width', 'x', 'mean'))}, "
             f"{_f(_get(un, 'errors_over_body_width', 'x', 'max'))}"],
            ["Y err / body width (mean, max)",
             f"{_f(_get(report, 'errors_over_body_width', 'y', 'mean'))}, "
             f"{_f(_get(report, 'errors_over_body_width', 'y', 'max'))}",
             f"{_f(_get(un, 'errors_over_body_width', 'y', 'mean'))}, "
             f"{_f(_get(un, 'errors_over_body_width', 'y', 'max'))}"]]
    for band, v in (report.get("z_bias_by_radius_mm") or {}).items():
        rows.append([f"Z bias, radius {band} mm", _f(v), _f(_get(un, "z_bias_by_radius_mm", band))])
    ranking = {"ranked": " (all scored detections)", "targets": " (targets only)"}.get(seg.get("ranking"), "")
    rows.append(["mask AP / AP50 / AP75" + ranking, " / ".join(_f(seg.get(k)) for k in ("ap", "ap50", "ap75"))
                 if report.get("segmentation") else "–", ""])
    rows.append([f"FP per empty frame ({_f(report.get('empty_frames'))} frames)",
                 _f(report.get("fp_per_empty_frame")), ""])
    for kind, n in (report.get("fp_on_distractors") or {}).items():
        rows.append([f"FP on distractor '{kind}'", _f(n), ""])
    tables.append((f"Strike and segmentation ({report.get('scenes')} scenes)", ["metric", "all", "unflagged"], rows))

    rows = []
    for group, blocks in (("flag", report.get("by_flag") or {}), ("depth mm", report.get("by_depth_mm") or {})):
        for key, blk in blocks.items():
            rows.append([f"{group} {key}", _f(_get(blk, "detection", "n_gt")), _pct(_get(blk, "detection", "recall")),
                         _pct(_get(blk, "strike", "hit_rate")), _f(_get(blk, "errors_mm", "xyz", "mean")),
                         _f(_get(blk, "errors_mm", "xyz", "max")), _f(_get(blk, "errors_mm", "z", "mean"))])
    if rows:
        tables.append(("Subsets (by ground-truth flag and strike depth)",
                       ["subset", "n_gt", "recall", "hit rate", "xyz mean", "xyz max", "|z| mean"], rows))
    return tables


def print_summary(report_dict: dict, console=None) -> None:
    """Print the summary tables of an evaluation report to a rich console (stdout by default)."""
    from rich.console import Console
    from rich.table import Table

    console = console or Console()
    for title, header, rows in summary_tables(report_dict):
        table = Table(title=title, title_justify="left")
        for i, h in enumerate(header):
            table.add_column(h, justify="left" if i == 0 else "right")
        for r in rows:
            table.add_row(*r)
        console.print(table)


def to_markdown(report_dict: dict) -> str:
    """The same summary tables as Markdown.

    >>> md = to_markdown({"format": "pestloc.evaluation/1", "scenes": 0})
    >>> md.splitlines()[0]
    '# pestloc evaluation'
    """
    out = ["# pestloc evaluation", "", f"Scenes: {report_dict.get('scenes')}", ""]
    for title, header, rows in summary_tables(report_dict):
        out += [f"## {title}", "", "| " + " | ".join(c.replace("|", "\\|") for c in header) + " |",
                "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
        out += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
        out.append("")
    for w in report_dict.get("warnings") or []:
        out.append(f"- warning: {w}")
    return "\n".join(out).rstrip() + "\n"


# ------------------------------------------------------------------ plots
def _scene_dir(scenes_dir: Path, scene: str) -> Path:
    d = scenes_dir / scene
    return d if d.is_dir() else scenes_dir


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    return path


def write_plots(report_dict: dict, scenes_dir, out_dir, *, results: dict[str, dict] | None = None,
                n_worst: int = 6) -> list[Path]:
    """Write PNG plots of an evaluation report; returns the files written.

    ``errors_vs_depth.png`` (per-axis error against ground-truth Z),
    ``error_histograms.png`` and ``worst_cases.png`` (crops of ``left.png``
    around the largest 3D errors: ground-truth mask outline in green, the
    detected mask in red when `results` (RESULT.json dicts by scene name)
    are given, ground-truth point ``x`` green, located point ``+`` red).
    Nothing is written when no matched target has a 3D result.
    """
    from matplotlib.figure import Figure

    from .io import read_image

    scenes_dir, out_dir = Path(scenes_dir), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tps = [t for t in report_dict.get("per_target", []) if t.get("error_mm") is not None]
    if not tps:
        return []
    err = np.array([t["error_mm"] for t in tps], float)
    z = np.array([t["gt_xyz_mm"][2] for t in tps], float)
    flagged = np.array([bool(t.get("flags")) for t in tps])
    written = []

    fig = Figure(figsize=(11, 3.4), layout="constrained")
    for k, ax in enumerate(fig.subplots(1, 3, sharex=True)):
        ax.axhline(0, color="0.6", lw=0.8)
        ax.scatter(z[~flagged], err[~flagged, k], s=10, label="unflagged")
        ax.scatter(z[flagged], err[flagged, k], s=10, marker="^", label="flagged")
        ax.set_xlabel("true strike Z (mm)")
        ax.set_ylabel(f"d{'XYZ'[k]} located - truth (mm)")
    ax.legend(fontsize=8)
    written.append(_save(fig, out_dir / "errors_vs_depth.png"))

    fig = Figure(figsize=(11, 3.4), layout="constrained")
    for k, ax in enumerate(fig.subplots(1, 3)):
        ax.hist(err[:, k], bins=max(5, min(40, len(err) // 3)), color=f"C{k}")
        ax.set_xlabel(f"d{'XYZ'[k]} (mm)")
        ax.set_ylabel("targets")
    written.append(_save(fig, out_dir / "error_histograms.png"))

    order = np.argsort(-np.linalg.norm(err, axis=1))[:n_worst]
    fig = Figure(figsize=(3.2 * len(order), 3.6), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(order)))
    for ax, i in zip(axes, order):
        _worst_panel(ax, tps[i], _scene_dir(scenes_dir, tps[i]["scene"]), results, read_image)
    written.append(_save(fig, out_dir / "worst_cases.png"))
    return written


def _worst_panel(ax, t: dict, scene_dir: Path, results: dict[str, dict] | None, read_image) -> None:
    from .errors import PestLocError

    ax.set_axis_off()
    e = np.asarray(t["error_mm"])
    ax.set_title(f"{t['scene']} #{t['gt_id']}: {np.linalg.norm(e):.2f} mm\n"
                 f"d = [{e[0]:+.2f}, {e[1]:+.2f}, {e[2]:+.2f}]", fontsize=8)
    try:
        img = read_image(scene_dir / "left.png")
        inst = read_image(scene_dir / "left_instances.png")
    except PestLocError as exc:
        ax.text(0.5, 0.5, f"no image:\n{exc}", ha="center", va="center", fontsize=7, wrap=True)
        return
    gt_mask = inst == t["gt_id"]
    rows, cols = np.nonzero(gt_mask)
    if rows.size == 0:
        return
    pad = max(15, int(0.3 * max(np.ptp(rows), np.ptp(cols))))
    y0, y1 = max(rows.min() - pad, 0), min(rows.max() + pad + 1, img.shape[0])
    x0, x1 = max(cols.min() - pad, 0), min(cols.max() + pad + 1, img.shape[1])
    crop = img[y0:y1, x0:x1]
    ext = (x0 - 0.5, x1 - 0.5, y1 - 0.5, y0 - 0.5)
    ax.imshow(crop[..., ::-1] if crop.ndim == 3 else crop, cmap="gray", extent=ext)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    ax.contour(xx, yy, gt_mask[y0:y1, x0:x1].astype(float), levels=[0.5], colors="lime", linewidths=1.2)
    det = _target_mask(results, t, img.shape[:2])
    if det is not None and det[y0:y1, x0:x1].any():
        ax.contour(xx, yy, det[y0:y1, x0:x1].astype(float), levels=[0.5], colors="red",
                   linewidths=1.2, linestyles="dashed")
    if t.get("gt_left_px"):
        ax.plot(*t["gt_left_px"], "x", color="lime", ms=8, mew=1.5)
    if t.get("left_px"):
        ax.plot(*t["left_px"], "+", color="red", ms=9, mew=1.5)
    ax.set_xlim(ext[0], ext[1])
    ax.set_ylim(ext[2], ext[3])


def _target_mask(results: dict[str, dict] | None, t: dict, shape_hw) -> np.ndarray | None:
    if not results or t["scene"] not in results:
        return None
    from .evaluation import decode_rle, target_rle

    targets = results[t["scene"]].get("targets", [])
    for i, tg in enumerate(targets):
        if tg.get("id", i + 1) == t["target_id"] and tg.get("mask_rle") is not None:
            try:
                return decode_rle(target_rle(tg, tuple(shape_hw), "target"))
            except ValueError:
                return None
    return None
