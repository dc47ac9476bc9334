"""Report cost against flight size: CPU seconds of the report stage on finished runs, this
code side by side with another version's, and whether both wrote the same files.

    nice -n 10 .venv/bin/python benchmarks/report_scale.py RUN_DIR [RUN_DIR ...]
        [--baseline-src DIR] [--repeats N] [--work DIR] [--keep]

Each ``RUN_DIR`` is a finished ``damagemap run`` work folder (e.g. the simulated flights of
``benchmarks/speed.py --sim 200,1600 --sim-stage run``). It is copied to ``WORK`` without its
``sfm/`` folder (the report does not read it; the run folder itself is never written) and
``stage_report(..., force=True)`` runs there in a fresh process per repeat, with this
checkout's ``src`` and, with ``--baseline-src DIR``, with that version's ``src`` (e.g.
``git archive COMMIT src | tar -x -C /tmp/prev``) on its own copy. CPU = user + system of the
stage call (``resource.getrusage``; the imports are done before, as in ``damagemap run``).

The PDF's dates are frozen (``SOURCE_DATE_EPOCH`` and the date printed on its pages) so that
the two versions' files can be compared: ``map.html``, ``report.json`` and ``report.pdf``
byte for byte, every ``figures/*.png`` decoded to pixels. Medians over the repeats; the load
average is printed before and after (CPU seconds are what compare on a shared machine).
"""

from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import statistics
import tempfile
from pathlib import Path
from typing import Any

from localize_scale import run_child  # benchmarks/ is the script's folder

ROOT = Path(__file__).resolve().parents[1]
TARGET_GROWTH = 1.5
#: 2026-01-01 00:00 UTC: the PDF's CreationDate and printed date in every run.
FROZEN_EPOCH = "1767225600"

_CHILD = r"""
import datetime, json, os, resource, sys, types
sys.path.insert(0, sys.argv[1])
import damagemap
from damagemap.config import Settings
from damagemap.pipeline import stage_report
from damagemap.workdir import WorkDir
import damagemap.report, damagemap.report.figures, damagemap.report.pdf as pdf


class Frozen(datetime.datetime):
    @classmethod
    def now(cls, tz=None):
        return datetime.datetime(2026, 1, 1, tzinfo=tz)


if hasattr(pdf, "_dt"):  # the date printed on the pages
    pdf._dt = types.SimpleNamespace(datetime=Frozen, UTC=datetime.UTC)
work = WorkDir(sys.argv[2])
settings = Settings.load(work.config_toml)
def cpu():
    u = resource.getrusage(resource.RUSAGE_SELF)
    return u.ru_utime + u.ru_stime
c0 = cpu()
stage_report(work, settings, force=True)
c1 = cpu()
images = json.loads((work.root / "images.geojson").read_text())["features"]
print(json.dumps({"code": os.path.dirname(damagemap.__file__), "cpu_s": c1 - c0,
                  "photos": len(images),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def copy_run(run: Path, work: Path) -> None:
    """``run`` without its SfM caches, to ``work`` (replaced)."""
    if not (run / "config.toml").exists():
        raise SystemExit(f"{run} is not a finished run folder: config.toml is missing")
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(run, work, symlinks=True, ignore=shutil.ignore_patterns("sfm"))


def run_report(work: Path, src: Path) -> dict[str, Any]:
    return run_child(_CHILD, src, work, f"report in {work}", SOURCE_DATE_EPOCH=FROZEN_EPOCH)


def compare_outputs(a: Path, b: Path) -> list[str]:
    """How the report outputs in ``b`` differ from those in ``a``."""
    import numpy as np
    from PIL import Image

    lines = []
    for name in ("map.html", "report.json", "report.pdf"):
        same = filecmp.cmp(a / name, b / name, shallow=False)
        lines.append(f"  {name}: {'byte-identical' if same else 'DIFFERENT bytes'}")
    figs_a = sorted(p.name for p in (a / "figures").glob("*.png"))
    figs_b = sorted(p.name for p in (b / "figures").glob("*.png"))
    if figs_a != figs_b:
        lines.append(f"  figures: names differ: {figs_a} vs {figs_b}")
    same_px = [
        n
        for n in figs_a
        if n in figs_b
        and np.array_equal(
            np.asarray(Image.open(a / "figures" / n)), np.asarray(Image.open(b / "figures" / n))
        )
    ]
    lines.append(f"  figures: {len(same_px)} of {len(figs_a)} PNGs pixel-identical")
    return lines


#: What the report stage writes (kept per version for the comparison).
OUTPUTS = ("map.html", "report.json", "report.pdf", "figures")


def measure(run: Path, work: Path, src: Path, repeats: int, keep: Path) -> dict[str, Any]:
    """Report CPU of ``src`` on a fresh copy of ``run`` at ``work`` (the same path for every
    version: the page's title and the PDF name the folder); its outputs are kept in ``keep``."""
    copy_run(run, work)
    results = [run_report(work, src) for _ in range(repeats)]
    shutil.rmtree(keep, ignore_errors=True)
    keep.mkdir(parents=True)
    for name in OUTPUTS:
        (shutil.copytree if (work / name).is_dir() else shutil.copy2)(work / name, keep / name)
    cpus = [r["cpu_s"] for r in results]
    return {**results[-1], "cpu_s": statistics.median(cpus), "cpu_runs": cpus}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished run folders")
    parser.add_argument("--baseline-src", type=Path, help="another version's src, run too")
    parser.add_argument("--repeats", type=int, default=3, help="runs per version and folder")
    parser.add_argument("--work", type=Path, help="where the copies go (default: a temp dir)")
    parser.add_argument("--keep", action="store_true", help="keep the copies")
    args = parser.parse_args(argv)
    base = args.work or Path(tempfile.mkdtemp(prefix="report_scale-"))
    versions = {"this": (ROOT / "src").resolve()}
    if args.baseline_src is not None:
        versions["baseline"] = args.baseline_src.resolve()
    print(f"load average before: {os.getloadavg()}")
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    for i, run in enumerate(args.runs):
        for tag, src in versions.items():
            name = f"{i}-{run.resolve().name}"
            r = measure(run.resolve(), base / name, src, args.repeats, base / "kept" / tag / name)
            rows.setdefault(str(run), {})[tag] = r
            runs = ", ".join(f"{c:.1f}" for c in r["cpu_runs"])
            print(
                f"{run} [{tag}: {r['code']}]: {r['photos']} photos, CPU median "
                f"{r['cpu_s']:.1f} s ({runs}), peak RSS {r['peak_rss_mb']:.0f} MB",
                flush=True,
            )
        if "baseline" in versions:
            kept = base / "kept"
            print("\n".join(compare_outputs(kept / "baseline" / name, kept / "this" / name)))
    print(f"load average after: {os.getloadavg()}\n")
    print("| photos | " + " | ".join(f"{t} CPU s" for t in versions) + " | CPU s/photo (this) |")
    print("|---:|" + "---:|" * (len(versions) + 1))
    for by_tag in rows.values():
        n = by_tag["this"]["photos"]
        cells = " | ".join(f"{by_tag[t]['cpu_s']:.1f}" for t in versions)
        print(f"| {n} | {cells} | {by_tag['this']['cpu_s'] / n:.4f} |")
    ordered = sorted(rows.values(), key=lambda t: t["this"]["photos"])
    small, large = ordered[0], ordered[-1]
    if large["this"]["photos"] > small["this"]["photos"]:
        for tag in versions:
            per = [t[tag]["cpu_s"] / t[tag]["photos"] for t in (small, large)]
            print(
                f"CPU s/photo growth ({tag}): {per[1] / per[0]:.2f}x (target <= {TARGET_GROWTH}x)"
            )
    if not args.keep and args.work is None:
        shutil.rmtree(base, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
