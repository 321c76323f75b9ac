"""``pestloc bench``: time and score the pipeline and its baselines on generated pairs.

Writes ``BENCH.json``, ``BENCH.md`` and ``scaling.png`` into ``--out`` and
prints the Markdown tables. Scenes are rendered once and cached as
``.npz`` under ``--cache`` (default ``~/.cache/pestloc-bench``).
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import typer

from ..benchmark import STAGE_KEYS
from ..errors import InputError

DEFAULT_CACHE = Path("~/.cache/pestloc-bench")


def _f(v, nd: int = 1, suffix: str = "") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "–"
    return f"{v:.{nd}f}{suffix}"


def _i(v) -> str:
    return "–" if v is None else str(v)


def _mmm(s: dict, nd: int = 1) -> str:
    return "–" if s.get("median") is None else f"{s['median']:.{nd}f} [{s['min']:.{nd}f}–{s['max']:.{nd}f}]"


def _kinds(hp: dict) -> str:
    """``"612 seeds, 40 targets"`` from the helper's status."""
    k = hp.get("jobs_by_kind") or {}
    return ", ".join(f"{k[n]} {w}" for n, w in (("refine", "seeds"), ("match", "targets")) if k.get(n))


def _ratio(a: dict, b: dict) -> str:
    """Median of `a` over median of `b` (``0.70x``); – where either is missing or `b` is 0."""
    if a.get("median") is None or not b.get("median"):
        return "–"
    return f"{a['median'] / b['median']:.2f}x"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out + [""]


def _acc_cells(a: dict) -> list[str]:
    e = a["errors_mm"]
    return [_i(a["n_gt"]), _i(a["tp"]), _i(a["fp"]), _f(a["f1"], 3), _f(a["hit_rate"], 3),
            _f(e["x"]["mean"], 3), _f(e["y"]["mean"], 3), _f(e["z"]["mean"], 3), _f(e["xyz"]["max"], 3)]


_ACC_HEAD = ["n gt", "tp", "fp", "F1", "hit rate", "mean abs X", "mean abs Y", "mean abs Z", "max 3D"]


def to_markdown(rep: dict) -> str:
    """The BENCH.md text: one table per measured section."""
    L: list[str] = ["# pestloc benchmark", ""]
    m = rep["machine"]
    L += [f"Synthetic generator pairs (preset `{rep['config']['preset']}`), not real images. "
          f"Python {m['python']}, OpenCV {m['opencv']} ({m['opencv_threads']} threads), {m['cpus']} CPUs"
          + (f", load average {m['loadavg_start'][0]:.1f} at the start and {m['loadavg_end'][0]:.1f} at the end"
             if m.get("loadavg_start") and m.get("loadavg_end") else "") + ". "
          f"Wall time {rep['wall_s']:.0f} s, {rep['scenes_rendered']} scenes rendered (others from the cache)."
          + (" **Quick run: small counts and centred ROI scenes**, not full frames." if rep["quick"] else ""), ""]
    st = rep.get("stages")
    if st:
        w, h = st["image_wh"]
        where = f"centred ROI {w}x{h} of the 3072x2048 sensor" if st["roi"] else f"full frames {w}x{h}"
        L += [f"## Stages (ms per pair; median [min–max] of {st['runs']['nir']} runs: {st['n_scenes']} scenes x "
              f"{st['repeats']} repeats after {st['warmup']} warm-up; {where})", ""]
        one = st["timings_ms"].get("nir_one_process")
        rows = [[k, _mmm(st["timings_ms"]["nir"][k])] + ([_mmm(one[k]), _ratio(st["timings_ms"]["nir"][k], one[k])]
                                                         if one else []) + [_mmm(st["timings_ms"]["gt_masks"][k])]
                for k in STAGE_KEYS]
        L += _table(["stage", "NIR pipeline"] + (["NIR, one process", "ratio"] if one else [])
                    + ["ground-truth masks (no segmentation)"], rows)
        hp = m.get("helper") or {}
        L += ["`total` excludes `decode` (cv2.imdecode of both PNGs). `rectify` is the point rectification; "
              "the ROI remaps are inside `match`. The pipelines share each frame's `nir` candidates and "
              "targets with a helper process on the second core (`pestloc.helper`: "
              + (f"it did {hp['jobs']} jobs in this run, {_kinds(hp)}" if hp.get("jobs") else
                 "**not used in this run**")
              + "); `NIR, one process` is the NIR pipeline with `workers=1` (the same targets), and `ratio` the "
              "NIR pipeline's median over it (the two take turns, run by run). With the helper, `match` and `triangulate` are the wall time of "
              "the matching, split between the two in proportion to their time in the jobs.", ""]
        L += ["### Accuracy (mm, matched targets; strike hit = 3D error within 1.4 mm)", ""]
        rows = []
        for k, v in st["accuracy"].items():
            rows += [[k + ", all larvae"] + _acc_cells(v), [k + ", unflagged larvae"] + _acc_cells(v["unflagged"])]
        L += _table(["run"] + _ACC_HEAD, rows)
        L += ["Unflagged: ground truth without `occluded`, `overlapping`, `curled`, `truncated`, `across_leaf_edge` "
              "(fp counts only in the all-larvae rows).", ""]
        L += ["### Against the reference system", ""]
        names = {"total_ms": "time per pair (ms)", "segment_ms": "segmentation (ms)",
                 "mean_error_x_mm": "mean error X (mm)",
                 "mean_error_y_mm": "mean error Y (mm)", "mean_error_z_mm": "mean error Z (mm)",
                 "max_error_mm": "max error, any axis (mm)"}
        rows = [[names[k], _f(v["ours"], 3 if "error" in k else 1), _f(v["reference"], 2 if "error" in k else 0),
                 _f(v["ratio"], 2, "x")] for k, v in st["reference"].items()]
        L += _table(["", "ours (synthetic" + (", ROI" if st["roi"] else "") + ")", "reference (real field images)",
                     "ours / reference"], rows)
    b = rep.get("baselines")
    if b:
        L += ["## Baselines", ""]
        seg = b["segmenters"]
        ours_t = seg["nir"]["timings_ms"]["total"]["median"]
        rows = []
        for k, v in seg.items():
            t = v["timings_ms"]
            rows.append([k + (" (ours)" if k == "nir" else ""), _mmm(t["segment"]), _mmm(t["total"]),
                         _f(t["total"]["median"] / ours_t if ours_t else None, 2, "x")] + _acc_cells(v["accuracy"]))
        L += _table(["segmenter", "segment ms", "total ms", "total vs ours"] + _ACC_HEAD, rows)
        sg = b["sgbm"]
        if "skipped" in sg:
            L += [f"SGBM: skipped ({sg['skipped']}).", ""]
        else:
            t_sgbm = (sg["rectify_full_ms"]["median"] or 0) + (sg["sgbm_ms"]["median"] or 0)
            same = sg["ours_on_sgbm_valid_errors_mm"]
            rows = [["OpenCV StereoSGBM, full frame, at the true strike point", f"{t_sgbm:.0f}",
                     _f(t_sgbm / sg["ours_total_ms"] if sg["ours_total_ms"] else None, 1, "x"),
                     f"{sg['sgbm_errors_mm']['n']}/{sg['n_gt']}", _f(sg["sgbm_errors_mm"]["z"]["mean"], 3),
                     _f(sg["sgbm_errors_mm"]["z"]["max"], 3)],
                    ["ours (NIR pipeline), located strike points", _f(sg["ours_total_ms"], 0), "1.0x",
                     f"{sg['ours_errors_mm']['n']}/{sg['n_gt']}", _f(sg["ours_errors_mm"]["z"]["mean"], 3),
                     _f(sg["ours_errors_mm"]["z"]["max"], 3)],
                    ["ours, on the larvae SGBM has a depth for", "", "",
                     f"{same['n']}", _f(same["z"]["mean"], 3), _f(same["z"]["max"], 3)]]
            L += _table(["depth at the strike point", "ms per pair", "vs ours", "located", "mean abs Z err",
                         "max abs Z err"], rows)
            L += [f"SGBM time = full-frame rectification ({_f(sg['rectify_full_ms']['median'], 0)} ms) + "
                  f"StereoSGBM 3-way ({_f(sg['sgbm_ms']['median'], 0)} ms); it is given the true 2D strike point.", ""]
        th = b["thinning"]
        if th.get("methods"):
            L += [f"Thinning, the same {th['n_masks']} masks (the NIR segmenter's; median {th['median_mask_px']} px), "
                  f"best of repeats per mask:", ""]
            L += _table(["method", "median ms per mask", "sum ms", "vs ours"],
                        [[k, _f(v["median_ms_per_mask"], 3), _f(v["sum_ms"], 1), _f(v["ratio_to_ours"], 2, "x")]
                         for k, v in th["methods"].items()])
        le = b["learned"]
        if "skipped" in le:
            L += [f"Learned segmenter, torch vs ONNX Runtime: skipped ({le['skipped']}).", ""]
        else:
            L += ["Learned segmenter: " + ", ".join(
                f"{k}: {_f(v['segment_ms'], 0)} ms" if isinstance(v, dict) and "segment_ms" in v
                else f"{k}: {v}" for k, v in le.items()), ""]
    sc = rep.get("scaling")
    if sc:
        roi = sc.get("roi_wh")
        L += ["## Scaling" + (f" (centred ROI {roi[0]}x{roi[1]} at 1x, scaled with the image)" if roi else ""), ""]
        L += ["Cost against larvae per pair (median ms):", ""]
        keys = ("segment", "strike", "match", "triangulate", "total")
        L += _table(["larvae asked", "larvae in view", "targets found", *keys],
                    [[str(r["n_larvae"]), str(r["n_gt"]), str(r["n_targets"])]
                     + [_f(r["timings_ms"][k]["median"]) for k in keys] for r in sc["larvae"]])
        L += ["Cost against image size (K and size scaled; median ms):", ""]
        L += _table(["scale", "image", "Mpx", "targets", "decode", "segment", "strike", "match", "total",
                     "total ms/Mpx"],
                    [[f"{r['scale']:g}x", f"{r['image_wh'][0]}x{r['image_wh'][1]}", _f(r["megapixels"], 2),
                      str(r["n_targets"])] + [_f(r["timings_ms"][k]["median"]) for k in
                     ("decode", "segment", "strike", "match", "total")]
                     + [_f(r["timings_ms"]["total"]["median"] / r["megapixels"] if r["timings_ms"]["total"]["median"]
                           else None)] for r in sc["size"]])
        L += ["Plot: `scaling.png`.", ""]
    me = rep.get("memory")
    if me:
        L += ["## Memory (fresh process, one pair)", ""]
        if "error" in me:
            L += [f"failed: {me['error']}", ""]
        else:
            L += _table(["image", "resident after setup", "peak, first locate", "peak, a later locate",
                         "locate increment", "tracemalloc peak of a locate", "process peak", "images"],
                        [[f"{me['image_wh'][0]}x{me['image_wh'][1]}", _f(me["setup_rss_mb"], 0),
                          _f(me["first_locate_peak_rss_mb"], 0), _f(me["locate_peak_rss_mb"], 0),
                          _f(me["locate_increment_mb"], 0), _f(me["tracemalloc_peak_mb"], 0),
                          _f(me["peak_rss_mb"], 0), _f(me["image_mb"], 1)]])
            L += [f"MB. Peaks: `{me.get('peak_source')}`"
                  + (", reset before each locate" if me.get("peak_resettable") else "")
                  + "; the first locate also loads the JIT kernels; most of the resident memory is the "
                  "interpreter and its libraries.", ""]
    rg = rep.get("rig")
    if rg:
        L += ["## Rig design (reference rig: f = 2500 px at 3072x2048, B = 49.5 mm)", ""]
        L += ["Accuracy against working depth (one scene per band, the locator's depth range set to the band):", ""]
        L += _table(["depth band (mm)", "disparity (px)", "dZ per px (mm)", "dXY per px (mm)"] + _ACC_HEAD,
                    [[f"{r['band_mm'][0]:g}–{r['band_mm'][1]:g}", _f(r["disparity_px"]), _f(r["dz_per_px_mm"], 2),
                      _f(r["dxy_per_px_mm"], 3)] + _acc_cells(r["accuracy"]) for r in rg["depth"]])
        L += ["Accuracy against image resolution (same field of view, 400–600 mm):", ""]
        L += _table(["scale", "image", "f (px)", "dZ per px at 500 mm", "dXY per px at 500 mm"] + _ACC_HEAD,
                    [[f"{r['scale']:g}x", f"{r['image_wh'][0]}x{r['image_wh'][1]}", _f(r["focal_px"], 0),
                      _f(r["dz_per_px_mm_at_500"], 2), _f(r["dxy_per_px_mm_at_500"], 3)] + _acc_cells(r["accuracy"])
                     for r in rg["resolution"]])
    return "\n".join(L)


def _sections(text: str) -> tuple[str, ...]:
    from ..benchmark import SECTIONS
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    bad = [s for s in names if s not in SECTIONS]
    if bad or not names:
        raise InputError(f"--sections must be a comma-separated subset of {','.join(SECTIONS)}, got {text!r}")
    return names


def register(app: typer.Typer) -> None:
    @app.command("bench")
    def bench(
        quick: bool = typer.Option(False, "--quick", help="Small counts and ROI scenes (well under 2 minutes)."),
        repeats: int = typer.Option(None, "--repeats", min=1, help="Timed runs per scene (after one warm-up)."),
        scenes: int = typer.Option(None, "--scenes", min=1, help="Scenes of the stages and baselines sections."),
        out: Path = typer.Option(Path("bench_out"), "--out", help="Folder for BENCH.json, BENCH.md, plots."),
        cache: Path = typer.Option(DEFAULT_CACHE, "--cache", help="Folder caching the rendered scenes (.npz)."),
        sections: str = typer.Option("stages,baselines,scaling,memory,rig", "--sections",
                                     help="Comma-separated: stages,baselines,scaling,memory,rig."),
    ) -> None:
        """Time each stage on full-resolution generator pairs, against baselines; scaling, memory, rig design."""
        from .. import benchmark as bm
        from ..progress import progress_bar

        chosen = _sections(sections)
        cfg = bm.QUICK if quick else bm.BenchConfig()
        if repeats is not None:
            cfg = replace(cfg, repeats=repeats)
        if scenes is not None:
            cfg = replace(cfg, n_scenes=scenes)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise InputError(f"cannot create --out {out}: {e}") from None
        report = bm.run_benchmark(cfg, bm.SceneCache(cache), sections=chosen, quick=quick,
                                  progress=progress_bar)
        report = bm.to_json_ready(report)
        (out / "BENCH.json").write_text(json.dumps(report, indent=1) + "\n")
        if "scaling" in report:
            fig = bm.plot_scaling(report["scaling"])
            fig.savefig(out / "scaling.png")
        md = to_markdown(report)
        (out / "BENCH.md").write_text(md + "\n")
        typer.echo(md)
        typer.echo(f"wrote {out / 'BENCH.json'}, {out / 'BENCH.md'}"
                   + (f", {out / 'scaling.png'}" if "scaling" in report else ""))
