"""Why and how localize is split for a cluster, on a finished run (read only; a copy is used).

    nice -n 10 .venv/bin/python benchmarks/localize_split.py RUN_DIR [--cell 1000]
        [--reference REF --boundary B]

Prints, for ``RUN_DIR`` (a finished ``damagemap run`` folder):

1. localize's steps, CPU seconds each (``resource.getrusage`` of this process): loading the
   inputs, projecting the damage polygons, the partition of (c) and of (b), their GeoJSON
   conversion, and the whole ``localize`` stage function (which repeats them and writes the
   files);
2. the connected components of each estimate's partition input (damage polygons and the
   footprints crossing them, linked when their bounding boxes grown by 5 cm meet): more than
   one would split the partition exactly;
3. estimate (c)'s cells of ``--cell`` metres run one after the other and on 2 threads (wall
   seconds; the same regions either way);
4. with ``--reference``: ``evaluate``'s numbers with the run's cells and with one cell of the
   whole flight (``localize.cell_size_m`` = 1e7), side by side.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import shapely
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from damagemap import localize as loc
from damagemap import pipeline
from damagemap.config import Settings
from damagemap.localize.cells import partition_cell, plan_cells
from damagemap.workdir import WorkDir

INPUTS = ("config.toml", "images.geojson", "footprints.geojson", "detections.json")
OPTIONAL = ("run.json", "georeference.json")


def cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def components(sources: list, context: list) -> tuple[int, int, int]:
    """(rings, components, largest) of the partition's input, by grown bounding boxes."""
    live = [g for g in sources if not g.is_empty and g.area > 0]
    if not live:
        return 0, 0, 0
    crossing = np.unique(shapely.STRtree(live).query(context, predicate="intersects")[0])
    rings = np.array(live + [context[i] for i in crossing.tolist()], dtype=object)
    boxes = shapely.buffer(shapely.envelope(rings), 0.05, cap_style="square", join_style="mitre")
    a, b = shapely.STRtree(boxes).query(boxes, predicate="intersects")
    n = len(rings)
    count, labels = connected_components(
        coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False
    )
    return n, count, int(np.bincount(labels).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--cell", type=float, default=1000.0)
    ap.add_argument("--reference", type=Path)
    ap.add_argument("--boundary", type=Path)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="localize-split-"))
    for name in INPUTS + OPTIONAL:
        if (a.run / name).exists():
            shutil.copy(a.run / name, tmp / name)
    work = WorkDir(tmp, create=False)
    settings = Settings.load(tmp / "config.toml")
    ls = settings.localize

    print("1. localize's steps, CPU s")
    c0 = cpu()
    inputs = loc.load_inputs(work, ls)
    used = [p for p in inputs.photos if p.used]
    damage = [p for p in used if p.damage]
    print(f"   load inputs             {cpu() - c0:8.2f}")
    c0 = cpu()
    cam = [loc.project_cam_damage(p, ls) for p in damage]
    footprints = [loc.project_footprint_damage(p) for p in damage]
    print(f"   project {len(damage):>5} photos     {cpu() - c0:8.2f}")
    context = [p.footprint for p in used if p.footprint is not None]
    for name, sources in (("(c)", cam), ("(b)", footprints)):
        c0 = cpu()
        regions = loc.partition(sources, context, ls.grid_size_m, ls.min_region_area_m2)
        c1 = cpu()
        loc.publish(regions, inputs.frame)
        print(f"   partition {name}           {c1 - c0:8.2f}  ({len(regions)} regions)")
        print(f"   GeoJSON of {name}          {cpu() - c1:8.2f}")
    c0 = cpu()
    loc.localize(work, ls)
    print(f"   whole localize stage    {cpu() - c0:8.2f}")

    print("2. connected components of the partition's input")
    for name, sources in (("(c)", cam), ("(b)", footprints)):
        rings, count, largest = components(sources, context)
        print(f"   {name}: {rings} rings, {count} component(s), the largest {largest} rings")

    print(f"3. (c)'s cells of {a.cell:g} m, serial vs 2 threads (wall s)")
    cells = plan_cells(
        cam, context, ls.grid_size_m, ls.min_region_area_m2, a.cell, ls.cell_margin_m
    )
    if cells is None:
        print("   one cell: nothing to compare")
    else:
        w0 = time.perf_counter()
        serial = [partition_cell(c) for c in cells]
        w1 = time.perf_counter()
        with ThreadPoolExecutor(2) as pool:
            threaded = list(pool.map(partition_cell, cells))
        w2 = time.perf_counter()
        same = [[(r.sources, r.seen) for r in x] for x in serial] == [
            [(r.sources, r.seen) for r in x] for x in threaded
        ]
        print(f"   {len(cells)} cells: serial {w1 - w0:.2f} s, 2 threads {w2 - w1:.2f} s, "
              f"{(w1 - w0) / (w2 - w1):.2f}x, same regions: {same}")  # fmt: skip

    if a.reference is not None:
        print("4. evaluate with the run's cells and with one cell (precision / recall / IoU, %)")
        numbers = {}
        for label, size in (("cells", ls.cell_size_m), ("one cell", 1e7)):
            copy = Path(tempfile.mkdtemp(prefix="localize-split-run-")) / "run"
            shutil.copytree(a.run, copy, symlinks=True)
            run_settings = Settings.load(copy / "config.toml")
            run_settings = dataclasses.replace(
                run_settings, localize=dataclasses.replace(run_settings.localize, cell_size_m=size)
            )
            run_work = WorkDir(copy, create=False)
            pipeline.stage_localize(run_work, run_settings, force=True)
            pipeline.stage_evaluate(run_work, run_settings, a.reference, a.boundary, force=True)
            numbers[label] = json.loads((copy / "evaluation.json").read_text(encoding="utf-8"))
        for k in ("gps", "footprints", "cam"):
            row = "   " + f"{k:<11}"
            for label, ev in numbers.items():
                values = [ev[k].get(m) for m in ("precision", "recall", "iou")]
                row += f"  {label}: " + " / ".join(
                    "-" if v is None else f"{100 * v:.2f}" for v in values
                )
            print(row)


if __name__ == "__main__":
    main()
