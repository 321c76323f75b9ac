"""Run every benchmark and collect the output into benchmarks/RESULTS.md (``make bench``).

Runs the scripts ``benchmarks/bench_*.py`` that exist (thinning, matching,
synthetic generator, segmentation, and any other ``bench_*.py``) and then
``pestloc bench``, each in its own process, and writes their output, exit
status and wall time into ``benchmarks/RESULTS.md``. ``pestloc bench``
also leaves BENCH.json, BENCH.md and scaling.png in ``--out``.

    .venv/bin/python benchmarks/run_all.py [--quick] [--only thinning,bench] [--out bench_out]
        [--cache DIR] [--timeout 1800]

``--quick`` passes small counts to every script (and ``--quick`` to
``pestloc bench``); numbers from it are for smoke-testing, not for quoting.
All numbers are machine-dependent: the header records CPUs and load.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
ORDER = ("thinning", "matching", "synth", "segmentation")  # known scripts first, then the others
QUICK_ARGS = {"thinning": ["--n", "10", "--repeat", "3"], "matching": ["--targets", "8", "--repeats", "1"],
              "synth": ["--pairs", "1"], "segmentation": ["--seeds", "1000", "1010", "--empty", "10", "--colour", "5"],
              "training": ["--scenes", "2", "--iters", "4", "--rounds", "1"]}
FULL_ARGS = {"segmentation": ["--stereo", "--maskrcnn", "shipped", "--edge-refiner", "shipped", "--ap"]}   # the README's segmentation table


def scripts() -> list[tuple[str, Path]]:
    found = {p.stem[len("bench_"):]: p for p in sorted(HERE.glob("bench_*.py"))}
    names = [n for n in ORDER if n in found] + sorted(n for n in found if n not in ORDER)
    return [(n, found[n]) for n in names]


def run(cmd: list[str], timeout_s: float) -> tuple[int | None, str, float]:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=timeout_s, env=env)
        rc, text = p.returncode, p.stdout + (("\n[stderr]\n" + p.stderr) if p.stderr.strip() else "")
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        rc, text = None, out + f"\n[timed out after {timeout_s:.0f} s]"
    return rc, text.rstrip(), time.perf_counter() - t


def _split_sections(text: str) -> tuple[str, list[tuple[str, str]]]:
    """(header, [(label, section text)]) of a RESULTS.md: sections start at ``## `` lines outside code fences."""
    header: list[str] = []
    secs: list[tuple[str, list[str]]] = []
    fenced = False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        if not fenced and line.startswith("## "):
            secs.append((line[3:].strip(), [line]))
        elif secs:
            secs[-1][1].append(line)
        else:
            header.append(line)
    return "\n".join(header).strip("\n"), [(k, "\n".join(v).strip("\n")) for k, v in secs]


def merge_sections(old: str, sections: dict[str, list[str]], note: str) -> str:
    """`old` RESULTS.md text with its ``## label`` sections replaced by `sections` (new ones appended).

    The header (everything before the first section) is kept, with `note` added as its last
    paragraph; an earlier note of a partial run is dropped when this run re-ran all of its
    sections. Each section's first line says when it was run.
    """
    header, kept = _split_sections(old)
    paras = []
    for para in header.split("\n\n"):
        m = re.match(r"The sections (.+?) were re-run on ", para.strip())
        if m and set(m.group(1).split(", ")) <= set(sections):
            continue                       # every section it speaks of is replaced now
        paras.append(para.strip("\n"))
    out = ["\n\n".join(p for p in paras if p), "", note, ""]
    done = set()
    for label, chunk in kept:
        if label in sections:
            out.append("\n".join(sections[label]).strip("\n"))
            done.add(label)
        else:
            out.append(chunk)
        out.append("")
    for label, sec in sections.items():
        if label not in done:
            out += ["\n".join(sec).strip("\n"), ""]
    return "\n".join(out).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small counts everywhere")
    ap.add_argument("--only", default=None,
                    help="comma-separated subset of the script names (thinning, matching, ...) and 'bench'")
    ap.add_argument("--out", type=Path, default=ROOT / "bench_out", help="pestloc bench --out")
    ap.add_argument("--cache", type=Path, default=None, help="pestloc bench --cache")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per script")
    ap.add_argument("--results", type=Path, default=HERE / "RESULTS.md")
    args = ap.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None

    jobs = []
    for name, path in scripts():
        if only is None or name in only:
            jobs.append((f"benchmarks/{path.name}", [sys.executable, str(path)]
                         + (QUICK_ARGS.get(name, []) if args.quick else FULL_ARGS.get(name, []))))
    if only is None or "bench" in only:
        cmd = [sys.executable, "-m", "pestloc.cli", "bench", "--out", str(args.out)]
        cmd += ["--quick"] if args.quick else []
        cmd += ["--cache", str(args.cache)] if args.cache else []
        jobs.append(("pestloc bench", cmd))

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    stamp = f"{dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC"
    lines = ["# Benchmark results", "",
             f"Generated by `benchmarks/run_all.py{' --quick' if args.quick else ''}` on "
             f"{stamp}; Python {platform.python_version()}, "
             f"{os.cpu_count()} CPUs" + (f", load average {load[0]:.1f} at the start" if load else "")
             + ". Numbers depend on the machine and its load; the scenes are synthetic.", ""]
    failed = 0
    sections: dict[str, list[str]] = {}
    for label, cmd in jobs:
        print(f"== {label}: {' '.join(Path(c).name if i == 0 else c for i, c in enumerate(cmd))}", flush=True)
        rc, text, wall = run(cmd, args.timeout)
        failed += rc != 0
        status = "timed out" if rc is None else f"exit {rc}"
        print(f"   {status}, {wall:.0f} s", flush=True)
        shown = " ".join([Path(cmd[0]).name] + [c if not c.startswith(str(ROOT)) else
                                                 os.path.relpath(c, ROOT) for c in cmd[1:]])
        sec = [f"## {label}", "", f"`{shown}`: {status}, {wall:.0f} s wall, {stamp}"
               + (" (`--quick`: small counts, not for quoting)" if args.quick else "") + ".", ""]
        md = args.out / "BENCH.md"
        if label == "pestloc bench" and rc == 0 and md.is_file():
            body = md.read_text().split("\n", 1)[1].lstrip()   # drop its own title
            sec += [body.replace("\n### ", "\n#### ").replace("\n## ", "\n### "), ""]
        else:
            sec += ["```", text, "```", ""]
        sections[label] = sec
    if only is not None and args.results.is_file():
        # a partial run replaces its own sections of the existing file and keeps the others
        note = (f"The sections {', '.join(sections) or '(none)'} were re-run on {stamp} (`run_all.py"
                + (" --quick" if args.quick else "") + f" --only {args.only}`"
                + (f", load average {load[0]:.1f} at the start" if load else "")
                + "); each section's first line gives the date of its own run.")
        text = merge_sections(args.results.read_text(), sections, note)
    else:
        text = "\n".join(lines + [x for sec in sections.values() for x in sec]) + "\n"
    args.results.write_text(text)
    print(f"wrote {args.results}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
