"""The partition cell by cell (``localize.cell_size_m``) against the partition of the whole
flight (the baseline), side by side on a finished run: CPU, wall, peak memory, and how much
the regions differ.

    nice -n 10 .venv/bin/python benchmarks/localize_cells.py RUN_DIR \
        [--cells whole,4000,2000,1000] [--margin 100] [--work DIR]

``RUN_DIR`` is a finished ``damagemap run`` folder (e.g. a simulated flight of
``benchmarks/speed.py --sim 1600 --sim-stage run``); it is only read. For each configuration
a fresh process loads the run's inputs as ``localize`` does, projects the damage polygons and
partitions estimates (c) and (b) (``whole``: :func:`damagemap.localize.votes.partition` of the
whole flight; a number: :func:`damagemap.localize.cells.partition_in_cells` with cells of that
side), timing only the partition (``resource.getrusage`` CPU of the process around it; its
peak resident memory), and pickles the regions. Then, against ``whole``: the regions, the
area with >= k votes for k = 1, 2, 3 and the IoU of those areas, the area whose votes or seen
count differ (symmetric difference summed over the (votes, seen) classes), and the cells.
Every configuration is one run: quote the CPU seconds with the load average printed.
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import shapely

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import dataclasses, pickle, resource, sys, time
from pathlib import Path
from damagemap.config import Settings
from damagemap.localize import load_inputs, project_cam_damage, project_footprint_damage
from damagemap.localize.cells import partition_in_cells, plan_cells
from damagemap.localize.votes import partition
from damagemap.workdir import WorkDir

run, config, margin, out = Path(sys.argv[1]), sys.argv[2], float(sys.argv[3]), sys.argv[4]
settings = Settings.load(run / "config.toml").localize
inputs = load_inputs(WorkDir(run), settings)
used = [p for p in inputs.photos if p.used]
damage = [p for p in used if p.damage]
sources = {
    "c": [project_cam_damage(p, settings) for p in damage],
    "b": [project_footprint_damage(p) for p in damage],
}
context = [p.footprint for p in used if p.footprint is not None]
grid, min_area = settings.grid_size_m, settings.min_region_area_m2

def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime

result = {"photos": len(inputs.photos), "damage": len(damage)}
for name, srcs in sources.items():
    c0, w0 = cpu(), time.perf_counter()
    if config == "whole":
        regions, cells = partition(srcs, context, grid, min_area), 1
    else:
        size = float(config)
        cell_settings = dataclasses.replace(settings, cell_size_m=size, cell_margin_m=margin)
        regions = partition_in_cells(srcs, context, cell_settings)
        plan = plan_cells(srcs, context, grid, min_area, size, margin)
        cells = 1 if plan is None else len(plan)
    result[name] = {
        "cpu_s": cpu() - c0,
        "wall_s": time.perf_counter() - w0,
        "cells": cells,
        "regions": [(r.geometry.wkb, r.sources, r.seen) for r in regions],
    }
result["peak_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
with open(out, "wb") as f:
    pickle.dump(result, f)
"""


def run_config(run: Path, config: str, margin: float, work: Path) -> dict[str, Any]:
    out = work / f"{config}.pkl"
    env = {**os.environ, "PYTHONPATH": str(ROOT / "src")}
    # The plan's own cost (plan_cells is called again for the count) is small next to the
    # partition; it is included in the cells' CPU seconds, so they are not flattered.
    subprocess.run(
        [sys.executable, "-c", CHILD, str(run), config, str(margin), str(out)], check=True, env=env
    )
    with open(out, "rb") as f:
        result: dict[str, Any] = pickle.load(f)
    return result


def areas_by_votes(regions: list[tuple[bytes, tuple[int, ...], int]]) -> dict[int, Any]:
    geoms: dict[int, list[Any]] = {}
    for wkb, sources, _seen in regions:
        for k in (1, 2, 3):
            if len(sources) >= k:
                geoms.setdefault(k, []).append(shapely.from_wkb(wkb))
    return {k: shapely.union_all(v, grid_size=0.01) for k, v in geoms.items()}


def class_difference(a: list[Any], b: list[Any]) -> float:
    """Area (m2) where the two partitions give a different (votes, seen): the symmetric
    difference of each class's ground, summed, halved (a moved area counts once)."""

    def classes(regions: list[Any]) -> dict[tuple[int, int], Any]:
        out: dict[tuple[int, int], list[Any]] = {}
        for wkb, sources, seen in regions:
            out.setdefault((len(sources), seen), []).append(shapely.from_wkb(wkb))
        return {k: shapely.union_all(v, grid_size=0.01) for k, v in out.items()}

    ca, cb = classes(a), classes(b)
    total = 0.0
    for key in ca.keys() | cb.keys():
        ga, gb = ca.get(key), cb.get(key)
        if ga is None or gb is None:
            total += (ga or gb).area
        else:
            total += shapely.symmetric_difference(ga, gb, grid_size=0.01).area
    return total / 2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--cells", default="whole,4000,2000,1000")
    ap.add_argument("--margin", type=float, default=100.0)
    ap.add_argument("--work", type=Path, default=None)
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="localize-cells-"))
    work.mkdir(parents=True, exist_ok=True)
    configs = a.cells.split(",")
    if configs[0] != "whole":
        configs = ["whole", *configs]
    print(f"run {a.run}; margin {a.margin:g} m; load average before {os.getloadavg()[0]:.2f}")
    results = {c: run_config(a.run, c, a.margin, work) for c in configs}
    base = results["whole"]
    print(f"photos {base['photos']}, used damage photos {base['damage']}")
    header = (
        f"{'est':<4}{'cells':>9}{'n':>5}{'regions':>9}{'CPU s':>8}{'wall s':>8}{'peak MiB':>10}"
        f"{'vs whole':>9}{'>=1 km2':>9}{'IoU>=1':>12}{'IoU>=2':>12}{'IoU>=3':>12}"
        f"{'class diff m2':>14}"
    )
    print(header)
    for name in ("c", "b"):
        base_areas = areas_by_votes(base[name]["regions"])
        for config in configs:
            r = results[config][name]
            areas = areas_by_votes(r["regions"])
            ious = []
            for k in (1, 2, 3):
                ga, gb = base_areas.get(k), areas.get(k)
                if ga is None or gb is None:
                    ious.append("-")
                    continue
                inter = shapely.intersection(ga, gb, grid_size=0.01).area
                union = shapely.union(ga, gb, grid_size=0.01).area
                ious.append(f"{inter / union:.9f}" if union else "-")
            diff = (
                0.0 if config == "whole" else class_difference(base[name]["regions"], r["regions"])
            )
            ratio = base[name]["cpu_s"] / r["cpu_s"] if r["cpu_s"] else float("nan")
            a1 = areas.get(1)
            print(
                f"{name:<4}{config:>9}{r['cells']:>5}{len(r['regions']):>9}{r['cpu_s']:>8.1f}"
                f"{r['wall_s']:>8.1f}{results[config]['peak_mib']:>10.0f}{ratio:>8.2f}x"
                f"{(a1.area / 1e6 if a1 is not None else 0):>9.3f}"
                f"{ious[0]:>12}{ious[1]:>12}{ious[2]:>12}{diff:>14.1f}"
            )
    print("(peak MiB: the process's, both estimates; vs whole: the whole-flight partition's "
          "CPU s over this row's)")  # fmt: skip
    print(f"load average after {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
