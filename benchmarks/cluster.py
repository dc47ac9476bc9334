"""`damagemap run` in one process, on a Dask LocalCluster of 1 worker and of 2 workers, side
by side: wall and CPU seconds, speedup, per-task memory, identical outputs; then a
*projection* (not a measurement) of the plan for a large flight from the measured unit costs.

A simulated multi-sortie flight (``--photos``, 600 px photos, 2 sorties of 2 lines) is
rendered once into ``WORK/sim-N``; each configuration runs on its own fresh ``WORK/NAME``
folder (no shared SfM cache), with 1 thread per worker for COLMAP and torch (what makes the
runs deterministic and the 1-vs-2-worker comparison fair) and GPS tiles of ``--tile-size``
photos (the flight's tiles are the SfM units). The single-process row runs today's ``run``
path with the same settings (1 thread).

CPU seconds: this process + its reaped children (the LocalCluster's worker processes), from
``resource.getrusage``. Per task: wall, CPU seconds and the worker's peak resident memory while
it ran (``OUT/cluster.json``). Phases: ``tasks`` (the cluster's detect parts, SfM tiles and
the tiles' registrations, from the first submission to the last result) and ``driver`` (the
rest of the run in the driver: ingest, the merge of the tiles' registrations, localize,
evaluate, report).

Usage::

    nice -n 10 .venv/bin/python benchmarks/cluster.py --photos 800            # the issue's size
    nice -n 10 .venv/bin/python benchmarks/cluster.py --photos 200 --tile-size 50 \
        --detect-task-photos 50 --configs 2,1     # what ran here (see the README)

The projection (``--project-photos 100000 --project-workers 64``) scales the 1-worker run's
per-photo costs, in dedicated-core seconds (the tasks' CPU seconds; the driver phase's wall
times the CPU share the run got), to tiles of the default size (180 + 25 % overlap), the
default detect task size and as many localize cells per photo as the run had. SfM cost per
photo grows with the tile size, so it is a lower bound on the critical path, printed as such
(localize's cells bound its growth: a cell's cost depends on the photos over it, not on the
flight). It is printed twice, side by side from the same measured costs: with localize's
partition cells as tasks on the workers (this code) and, as the baseline, with them serial in
the driver, next to the figures the README recorded for the layout before (localize's whole
partition in the driver).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import resource
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from damagemap import pipeline
from damagemap.cluster.plan import UnitCosts, project_plan
from damagemap.cluster.run import run_on_cluster
from damagemap.config import Settings
from damagemap.georeference.stage import plan_flight
from damagemap.progress import configure
from damagemap.simulate import FlightSpec, simulate_flight
from damagemap.workdir import WorkDir
from speed import SMALL_SPEC  # benchmarks/ is the script's folder

#: speed.py's cheap flight (600 px photos, coarse texture), 2 sorties of 2 lines.
FLIGHT: dict[str, Any] = {**SMALL_SPEC, "lines": 2, "sorties": 2, "seed": 5}


def cpu_now() -> float:
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def settings_for(tile_size: int, detect_task_photos: int) -> Settings:
    return Settings.load(
        overrides={
            "georeference.sift_max_image_size": 600,
            "georeference.num_threads": 1,
            "georeference.tile_min_photos": tile_size,
            "georeference.tile_size": tile_size,
            "detect.num_threads": 1,
            # The shipped segmenter sees little flood in the renders: a low photo threshold
            # gives damage polygons, so localize does its real work.
            "detect.threshold": 0.01,
            "cluster.detect_task_photos": detect_task_photos,
            "localize.formats": ["gpkg"],
            "run.parallel_stages": False,
            "cluster.dashboard_address": ":0",
        }
    )


def outputs(out: Path) -> dict[str, Any]:
    def feats(name: str) -> list[str]:
        doc = json.loads((out / name).read_text(encoding="utf-8"))
        return sorted(json.dumps(f, sort_keys=True) for f in doc["features"])

    ev = json.loads((out / "evaluation.json").read_text(encoding="utf-8"))
    return {
        "footprints": feats("footprints.geojson"),
        "damage": feats("damage.geojson"),
        "detections": json.loads((out / "detections.json").read_text(encoding="utf-8")),
        "evaluation": {k: ev[k] for k in ("gps", "footprints", "cam")},
    }


def run_one(name: str, workers: int, sim: Path, work: Path, settings: Settings) -> dict[str, Any]:
    out = work / name
    shutil.rmtree(out, ignore_errors=True)
    truth = sim / "truth"
    run = pipeline.RunInputs(
        sim / "images", reference=truth / "flood.geojson", boundary=truth / "boundary.geojson"
    )
    load0 = os.getloadavg()[0]
    w0, c0 = time.perf_counter(), cpu_now()
    if workers == 0:
        results = pipeline.run_all(WorkDir(out), run, settings)
    else:
        from dask.distributed import Client, LocalCluster

        with (
            LocalCluster(
                n_workers=workers,
                threads_per_worker=1,
                processes=True,
                memory_limit=settings.cluster.worker_memory,
                dashboard_address=":0",
            ) as cluster,
            Client(cluster) as client,
        ):
            results = run_on_cluster(WorkDir(out), client, run, settings)
    wall, cpu = time.perf_counter() - w0, cpu_now() - c0
    row: dict[str, Any] = {
        "name": name,
        "workers": workers,
        "wall_s": round(wall, 1),
        "cpu_s": round(cpu, 1),
        "load_start": round(load0, 2),
        "load_end": round(os.getloadavg()[0], 2),
        "stages_s": {r.stage: round(r.seconds, 1) for r in results},
    }
    if workers:
        doc = json.loads((out / "cluster.json").read_text(encoding="utf-8"))
        row["tasks"] = doc["tasks"]
        row["tasks_s"] = results[-1].summary["tasks_s"]
        row["cells_s"] = results[-1].summary["cells_s"]
    return row


def sizes(out: Path, sim: Path) -> dict[str, float]:
    def tree(p: Path) -> int:
        return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.exists() else 0

    photos = sorted((sim / "images").glob("*.jpg"))
    return {
        "photo_bytes": sum(p.stat().st_size for p in photos) / len(photos),
        "detect_out_bytes_per_photo": (tree(out / "masks") + tree(out / "cam")) / len(photos),
        "sfm_out_bytes_per_photo": tree(out / "sfm") / len(photos),
    }


def wire_bytes(out: Path, sim: Path, settings: Settings, row: dict[str, Any]) -> float:
    """Bytes per photo of the tasks' arguments (pickled) and results, from the run's plan."""
    frame, plans = plan_flight(WorkDir(out, create=False), sim / "images", settings.georeference)
    geo = settings.georeference
    # Each tile's SfM task and its registration task (their results are a few hundred bytes).
    args = sum(
        len(pickle.dumps((str(out), str(sim), geo, 0, p)))
        + len(pickle.dumps((str(out), str(sim), geo, 0, p, None, None)))
        for p in plans
    )
    members = sum(len(p.photos) for p in plans) or 1
    det = [t for t in row["tasks"] if t["kind"] == "detect"]
    doc = (out / "detections.json").stat().st_size
    photos = sum(t["photos"] for t in det) or 1
    return args / members + doc / photos + len(pickle.dumps(settings)) * len(det) / photos


def task_table(row: dict[str, Any]) -> None:
    print(f"\n  tasks of {row['name']} (start / end s after the first task started, "
          "wall s / CPU s / peak RSS MiB of the worker):")  # fmt: skip
    tasks = sorted(row["tasks"], key=lambda t: (t["pid"], t["started_at"]))
    t0 = min(t["started_at"] for t in tasks)
    for t in tasks:
        print(
            f"    {t['task']:<40} {t.get('photos', '-'):>4} photos  {t['started_at'] - t0:>6.1f} "
            f"{t['ended_at'] - t0:>6.1f}  {t['wall_s']:>7.1f} s  "
            f"{t['cpu_s']:>7.1f} CPU-s  {t['peak_rss_mib']:>7.0f} MiB  pid {t['pid']}"
        )
    # Busy time per worker and its idle gaps inside the task phase: the load balance.
    end = max(t["ended_at"] for t in tasks)
    for pid in sorted({t["pid"] for t in tasks}):
        mine = [t for t in tasks if t["pid"] == pid]
        busy = sum(t["ended_at"] - t["started_at"] for t in mine)
        print(f"    worker pid {pid}: {len(mine)} tasks, busy {busy:.1f} s of {end - t0:.1f} s, "
              f"last task ended at {max(t['ended_at'] for t in mine) - t0:.1f} s")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--photos", type=int, default=800)
    ap.add_argument("--tile-size", type=int, default=180)
    ap.add_argument("--detect-task-photos", type=int, default=64)
    ap.add_argument("--work", type=Path, default=Path("bench-out/cluster"))
    ap.add_argument("--configs", default="single,1,2", help="single, 1, 2 (workers)")
    ap.add_argument("--project-photos", type=int, default=100_000)
    ap.add_argument("--project-workers", type=int, default=64)
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="print the tables again from WORK/rows.json (the runs' rows), running nothing",
    )
    a = ap.parse_args()
    configure(quiet=True)
    a.work.mkdir(parents=True, exist_ok=True)
    sim = a.work / f"sim-{a.photos}"
    if not (sim / "truth" / "flood.geojson").exists():
        t0, c0 = time.perf_counter(), cpu_now()
        simulate_flight(sim, FlightSpec(images=a.photos, **FLIGHT))
        print(f"simulated {a.photos} photos in {time.perf_counter() - t0:.0f} s "
              f"({cpu_now() - c0:.0f} CPU-s)")  # fmt: skip
    settings = settings_for(a.tile_size, a.detect_task_photos)
    rows: list[dict[str, Any]] = []
    saved = a.work / "rows.json"  # each run's row as soon as it ends: --report-only reads it
    if a.report_only:
        rows = json.loads(saved.read_text(encoding="utf-8"))
    for c in [] if a.report_only else a.configs.split(","):
        workers = 0 if c == "single" else int(c)
        name = "single" if workers == 0 else f"workers-{workers}"
        rows.append(run_one(name, workers, sim, a.work, settings))
        saved.write_text(json.dumps(rows), encoding="utf-8")
        print(f"  {name}: {rows[-1]['wall_s']} s wall, {rows[-1]['cpu_s']} CPU-s", flush=True)
    cpus = os.cpu_count()
    print(f"\n{a.photos} photos, tiles of {a.tile_size} (+25 %), {cpus} cores, load 1-min avg")
    print(f"{'run':<12} {'wall s':>8} {'CPU s':>8} {'speedup':>8} {'tasks s':>8} {'cells s':>8} "
          f"{'driver s':>9} {'load':>11} {'max task MiB':>13}  identical")  # fmt: skip
    base = next((r for r in rows if r["workers"] == 1), rows[0])
    ref = outputs(a.work / rows[0]["name"])
    for r in rows:
        same = outputs(a.work / r["name"]) == ref
        peak = max((t["peak_rss_mib"] for t in r.get("tasks", [])), default=None)
        tasks_s, cells_s = r.get("tasks_s"), r.get("cells_s", 0.0)
        driver = r["wall_s"] - tasks_s - cells_s if tasks_s is not None else None
        print(
            f"{r['name']:<12} {r['wall_s']:>8.1f} {r['cpu_s']:>8.1f} "
            f"{base['wall_s'] / r['wall_s']:>7.2f}x "
            f"{'-' if tasks_s is None else f'{tasks_s:.1f}':>8} "
            f"{'-' if tasks_s is None else f'{cells_s:.1f}':>8} "
            f"{'-' if driver is None else f'{driver:.1f}':>9} "
            f"{r['load_start']:>5.1f}-{r['load_end']:<5.1f} "
            f"{'-' if peak is None else f'{peak:.0f}':>13}  {'yes' if same else 'NO'}"
        )
    for r in rows:
        if r.get("tasks"):
            task_table(r)
    one = next((r for r in rows if r["workers"] == 1), None)
    if one is None:
        return
    out = a.work / one["name"]
    sfm = [t for t in one["tasks"] if t["kind"] == "sfm"]
    reg = [t for t in one["tasks"] if t["kind"] == "register"]
    det = [t for t in one["tasks"] if t["kind"] == "detect"]
    cells = [t for t in one["tasks"] if t["kind"] == "localize"]
    ingest = [t for t in one["tasks"] if t["kind"] == "ingest"]
    sfm_photos = sum(t["photos"] for t in sfm) or 1
    # A worker's memory before its first task (imports done, no model) and the growth of
    # each tile's SfM over what its worker already held (a cached detect model included).
    base_mib = min(t["rss_start_mib"] for t in one["tasks"])
    model_mib = max((t["peak_rss_mib"] for t in det), default=base_mib) - base_mib
    # Dedicated-core seconds: the tasks' own CPU seconds (one thread each), and the driver
    # phase's wall scaled by the CPU share this loaded machine gave the run.
    share = min(1.0, one["cpu_s"] / one["wall_s"])
    costs = UnitCosts(
        detect_s_per_photo=sum(t["cpu_s"] for t in det) / max(1, sum(t["photos"] for t in det)),
        sfm_s_per_photo=sum(t["cpu_s"] for t in sfm) / sfm_photos,
        driver_s_per_photo=(one["wall_s"] - one["tasks_s"] - one["cells_s"]) * share / a.photos,
        task_bytes_per_photo=wire_bytes(out, sim, settings, one),
        sfm_mib_base=base_mib + model_mib,
        sfm_mib_per_photo=max(
            ((t["peak_rss_mib"] - t["rss_start_mib"]) / t["photos"] for t in sfm), default=0.0
        ),
        register_s_per_photo=sum(t["cpu_s"] for t in reg) / max(1, sum(t["photos"] for t in reg)),
        localize_s_per_photo=sum(t["cpu_s"] for t in cells) / a.photos,
        cells_per_photo=len(cells) / a.photos,
        ingest_s_per_photo=sum(t["cpu_s"] for t in ingest) / a.photos,
        **sizes(out, sim),
    )
    print("\nregistration of each tile (measured, 1-worker run; CPU s per tile, s per photo):")
    for t in sorted(reg, key=lambda t: t["tile"] if t["tile"] is not None else -1):
        print(f"  tile {t['tile']}: {t['photos']} photos, {t['wall_s']:.2f} s wall, "
              f"{t['cpu_s']:.2f} CPU-s ({t['cpu_s'] / t['photos']:.4f} CPU-s/photo), "
              f"peak {t['peak_rss_mib']:.0f} MiB")  # fmt: skip
    plan = project_plan(a.project_photos, a.project_workers, costs)
    before = project_plan(a.project_photos, a.project_workers, costs, cells_on_workers=False)
    tile250 = costs.sfm_mib_base + 250 * costs.sfm_mib_per_photo
    print(f"\nPROJECTION: peak of a 250-photo SfM tile on a worker that also holds the detect "
          f"model: {tile250:.0f} MiB (cluster.worker_memory 4 GiB = 4096 MiB)")  # fmt: skip
    print("\nPROJECTION (not measured): the plan for", a.project_photos, "photos on",
          a.project_workers, "one-thread workers, from the 1-worker run's unit costs in "
          f"dedicated-core seconds (tasks: their CPU-s; driver: wall x CPU share {share:.2f})")  # fmt: skip
    print("  unit costs:", json.dumps({k: round(v, 4) for k, v in vars(costs).items()}))
    # The previous session's projection (README, pair r7d): localize whole in the driver.
    print(f"\n  {'hours':<38} {'README':>8} {'before':>8} {'now':>8}")
    print(f"  {'':<38} {'(prev.)':>8} {'(driver)':>8} {'(cells)':>8}")
    table = [
        ("ingest parts (parallel)", None, before["ingest_parallel_s"], plan["ingest_parallel_s"]),
        ("parallel phase (tasks)", 0.26, before["parallel_s"], plan["parallel_s"]),
        ("localize cells (parallel)", None, before["cells_parallel_s"], plan["cells_parallel_s"]),
        ("driver (serial)", 0.88, before["driver_s"], plan["driver_s"]),
        ("  of which localize's cells", None, before["localize_cells_total_s"], 0.0),
        ("critical path", 1.14, before["critical_path_s"], plan["critical_path_s"]),
    ]
    for label, old, b, n in table:
        print(f"  {label:<38} {'-' if old is None else f'~{old:.2f}':>8} "
              f"{b / 3600:>8.2f} {n / 3600:>8.2f}")  # fmt: skip
    print("  (before: the same measured costs with localize's cells serial in the driver; the "
          "README's figures: localize's whole partition in the driver, measured on other code)")  # fmt: skip
    print(json.dumps(plan, indent=1))
    (a.work / "cluster_bench.json").write_text(
        json.dumps(
            {
                "rows": rows,
                "costs": vars(costs),
                "projection": plan,
                "before": before,
                "table": table,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    sys.exit(main())
