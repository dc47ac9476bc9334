"""Localize cost against flight size: CPU seconds per photo on finished runs of several sizes.

    nice -n 10 .venv/bin/python benchmarks/localize_scale.py RUN_DIR [RUN_DIR ...]
        [--work DIR] [--src DIR] [--keep]

Each ``RUN_DIR`` is a finished ``damagemap run`` work folder (e.g. the simulated flights of
``benchmarks/speed.py --sim 200,1600 --sim-stage run``). Its inputs are copied to
``WORK/NAME`` (``config.toml``, ``images.geojson``, ``footprints.geojson``, ``detections.json``
and, when present, ``run.json`` and ``georeference.json``; the run folder itself is never
written) and the ``localize`` stage
function runs there in a fresh process (``resource.getrusage`` of that process: CPU = user +
system; peak resident memory), with this checkout's ``src`` or ``--src DIR`` (another
version's ``src``, e.g. ``git archive COMMIT src | tar -x -C /tmp/prev``).

Printed per run: photos, used damage photos, regions (estimates (c) + (b)), CPU and wall
seconds, CPU seconds per photo and peak memory; then the growth of CPU seconds per photo from
the smallest run to the largest next to the issue's 1.5x target and to the previous session's
figures (printed as baselines, they were not measured by this call), and the whole-run
projection at 1600 photos (the previous session's total with its localize replaced by this
one: a projection, not a measurement).

Outputs: each new output is compared with the one already in ``RUN_DIR`` (written by the code
that ran there): GeoJSON files byte for byte; every GeoPackage layer by feature count, bytes,
geometry after ``shapely.normalize`` (same vertices, ring start and order aside), attribute
columns, and area / symmetric-difference area / IoU of its dissolved geometry.

The machine's load average is printed before and after: CPU seconds are what count on a
shared machine, wall seconds are not comparable between loads.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

#: Inputs the localize stage reads from a run folder (the optional ones when present).
INPUTS = ("config.toml", "images.geojson", "footprints.geojson", "detections.json")
OPTIONAL_INPUTS = ("run.json", "georeference.json")
GEOJSON_OUTPUTS = ("damage.geojson", "damage_footprints.geojson", "damage_points.geojson")

#: The previous session's measurements (``docs/notes/localize_evaluate.md`` "Localize at
#: scale": this script on the same simulated 200- and 1600-photo runs, commit f944304, a
#: shared machine at load ~2.5): localize CPU seconds per run.
BASELINE_CPU = {200: 4.8, 1600: 256.5}
BASELINE_CPU_PER_PHOTO = {n: cpu / n for n, cpu in BASELINE_CPU.items()}
#: The previous session's whole 1600-photo ``damagemap run`` (README, quiet machine): total
#: CPU seconds and the part of it spent in localize (for the projection).
BASELINE_RUN_1600_CPU, BASELINE_RUN_1600_LOCALIZE_CPU = 1025.0, 227.0
TARGET_GROWTH = 1.5

_CHILD = r"""
import json, os, resource, sys, time
sys.path.insert(0, sys.argv[1])
from damagemap.config import Settings
from damagemap.localize import localize
from damagemap.workdir import WorkDir
import damagemap
work = WorkDir(sys.argv[2])
settings = Settings.load(os.path.join(sys.argv[2], "config.toml")).localize
t0 = time.perf_counter()
summary = localize(work, settings)
wall = time.perf_counter() - t0
usage = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({
    "code": os.path.dirname(damagemap.__file__),
    "wall_s": wall,
    "cpu_s": usage.ru_utime + usage.ru_stime,
    "peak_rss_mb": usage.ru_maxrss / 1024,
    "photos": summary["photos"],
    "used_damage": summary["used_damage"],
    "cam_regions": summary["cam_regions"],
    "footprint_regions": summary["footprint_regions"],
}))
"""


def run_localize(run_dir: Path, work: Path, src: Path) -> dict[str, Any]:
    """Copy the inputs of ``run_dir`` to ``work`` and run the localize stage there."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for name in INPUTS:
        if not (run_dir / name).exists():
            raise SystemExit(f"{run_dir} is not a finished run folder: {name} is missing")
        shutil.copy2(run_dir / name, work / name)
    for name in OPTIONAL_INPUTS:
        if (run_dir / name).exists():
            shutil.copy2(run_dir / name, work / name)
    return run_child(_CHILD, src, work, f"localize on {run_dir}")


def run_child(code: str, src: Path, work: Path, what: str, **env: str) -> dict[str, Any]:
    """``code`` in a fresh Python with ``src`` first on the path (argv: src, work); the JSON
    object its last line of output prints. Also used by ``report_scale.py``."""
    proc = subprocess.run(
        [sys.executable, "-c", code, str(src), str(work)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(src), **env},
        check=False,
    )
    if proc.returncode != 0:
        raise SystemExit(f"{what} failed:\n{proc.stderr[-3000:]}")
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def compare_outputs(old: Path, new: Path) -> list[str]:
    """Lines describing how the outputs in ``new`` differ from those in ``old``."""
    import numpy as np
    import pyogrio
    import shapely
    from pyogrio.raw import read

    lines = []
    for name in GEOJSON_OUTPUTS:
        if not (old / name).exists():
            lines.append(f"  {name}: no reference in {old}")
            continue
        same = filecmp.cmp(old / name, new / name, shallow=False)
        lines.append(f"  {name}: {'byte-identical' if same else 'DIFFERENT bytes'}")
    gpkg_old, gpkg_new = old / "damagemap.gpkg", new / "damagemap.gpkg"
    if not gpkg_old.exists():
        return [*lines, f"  damagemap.gpkg: no reference in {old}"]
    names_old = [str(n) for n, _ in pyogrio.list_layers(str(gpkg_old))]
    names_new = [str(n) for n, _ in pyogrio.list_layers(str(gpkg_new))]
    if names_old != names_new:
        lines.append(f"  damagemap.gpkg: layers differ: {names_old} vs {names_new}")
    for name in [n for n in names_old if n in names_new]:
        meta_a, _, wkb_a, cols_a = read(str(gpkg_old), layer=name)
        meta_b, _, wkb_b, cols_b = read(str(gpkg_new), layer=name)
        fields = [
            f
            for f, x, y in zip(meta_a["fields"], cols_a, cols_b, strict=False)
            if not (
                list(x) == list(y)
                if x.dtype.kind == "O"
                else np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
            )
        ]
        if list(meta_a["fields"]) != list(meta_b["fields"]):
            fields.append("(column list)")
        if wkb_a is None or wkb_b is None:
            same_rows = len(cols_a[0]) == len(cols_b[0]) if len(cols_a) else True
            lines.append(
                f"  gpkg {name}: no geometry; rows {'same' if same_rows else 'DIFFER'}; "
                f"columns differing: {fields or 'none'}"
            )
            continue
        n_a, n_b = len(wkb_a), len(wkb_b)
        if n_a != n_b:
            lines.append(f"  gpkg {name}: feature count DIFFERS {n_a} vs {n_b}")
            continue
        same_bytes = sum(
            (x is None and y is None) or (x is not None and y is not None and bytes(x) == bytes(y))
            for x, y in zip(wkb_a, wkb_b, strict=True)
        )
        ga, gb = shapely.from_wkb(wkb_a), shapely.from_wkb(wkb_b)
        present = ~(shapely.is_missing(ga) | shapely.is_missing(gb))
        norm = int(
            np.sum(
                shapely.equals_exact(
                    shapely.normalize(ga[present]), shapely.normalize(gb[present]), 0
                )
            )
        ) + int(np.sum(~present))
        text = (
            f"  gpkg {name}: {n_a} features, {same_bytes} byte-identical, {norm} equal normalized"
        )
        if shapely.get_type_id(ga[present]).max(initial=0) >= 3:  # polygons: areas
            ua = shapely.union_all(ga[present], grid_size=0.01)
            ub = shapely.union_all(gb[present], grid_size=0.01)
            union = shapely.union(ua, ub).area
            iou = shapely.intersection(ua, ub).area / union if union else 1.0
            sym = shapely.symmetric_difference(ua, ub).area
            text += (
                f"; area {ua.area:.4f} vs {ub.area:.4f} m2, sym. diff {sym:.3g} m2, IoU {iou:.9f}"
            )
        lines.append(text + f"; columns differing: {fields or 'none'}")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished run folders")
    parser.add_argument("--work", type=Path, help="where the copies go (default: a temp dir)")
    parser.add_argument("--src", type=Path, default=ROOT / "src", help="damagemap src to run")
    parser.add_argument("--keep", action="store_true", help="keep the copies")
    parser.add_argument(
        "--no-compare", action="store_true", help="skip comparing outputs with RUN_DIR's"
    )
    args = parser.parse_args(argv)
    base = args.work or Path(tempfile.mkdtemp(prefix="localize_scale-"))
    print(f"code: {args.src.resolve()}  load average before: {os.getloadavg()}")
    rows = []
    for i, run in enumerate(args.runs):
        work = base / f"{i}-{run.resolve().name}"
        r = run_localize(run.resolve(), work, args.src.resolve())
        r["run"], r["work"] = str(run), work
        r["cpu_per_photo"] = r["cpu_s"] / max(r["photos"], 1)
        rows.append(r)
        print(
            f"{run}: {r['photos']} photos, {r['used_damage']} used damage, "
            f"{r['cam_regions']} + {r['footprint_regions']} regions, CPU {r['cpu_s']:.1f} s, "
            f"wall {r['wall_s']:.1f} s, {r['cpu_per_photo']:.4f} CPU-s/photo, "
            f"peak RSS {r['peak_rss_mb']:.0f} MB",
            flush=True,
        )
        if not args.no_compare:
            print("\n".join(compare_outputs(run.resolve(), work)), flush=True)
    print(f"load average after: {os.getloadavg()}")
    print()
    print("| photos | damage photos | regions (c)+(b) | CPU s | wall s | CPU s/photo | peak MB |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['photos']} | {r['used_damage']} | {r['cam_regions']} + "
            f"{r['footprint_regions']} | {r['cpu_s']:.1f} | {r['wall_s']:.1f} | "
            f"{r['cpu_per_photo']:.4f} | {r['peak_rss_mb']:.0f} |"
        )
    rows.sort(key=lambda r: r["photos"])
    small, large = rows[0], rows[-1]
    if large["photos"] > small["photos"]:
        growth = large["cpu_per_photo"] / small["cpu_per_photo"]
        base_growth = BASELINE_CPU_PER_PHOTO[1600] / BASELINE_CPU_PER_PHOTO[200]
        print(
            f"\nCPU s/photo growth {small['photos']} -> {large['photos']} photos: {growth:.2f}x"
            f" (target <= {TARGET_GROWTH}x; baseline, previous session, 200 -> 1600: "
            f"{BASELINE_CPU_PER_PHOTO[200]:.3f} -> {BASELINE_CPU_PER_PHOTO[1600]:.3f} CPU s/photo"
            f" = {base_growth:.1f}x)"
        )
    print(
        "baseline localize CPU s (previous session, not measured by this call): "
        + ", ".join(f"{n} photos {cpu:.1f}" for n, cpu in BASELINE_CPU.items())
    )
    if large["photos"] >= 1500:
        projected = BASELINE_RUN_1600_CPU - BASELINE_RUN_1600_LOCALIZE_CPU + large["cpu_s"]
        print(
            f"PROJECTION (not measured): whole 1600-photo run = {BASELINE_RUN_1600_CPU:.0f} CPU s"
            f" (previous session) - {BASELINE_RUN_1600_LOCALIZE_CPU:.0f} (its localize) + "
            f"{large['cpu_s']:.0f} (this localize) = {projected:.0f} CPU s"
        )
    if not args.keep and args.work is None:
        shutil.rmtree(base, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
