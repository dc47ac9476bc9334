"""Units of work of a distributed run, and the functions a Dask worker runs for them.

Each unit is a pure function of its inputs (the run folder's ingest outputs, the photos, the
settings) whose outputs go atomically under ``OUT/`` (a temporary beside the target, then a
rename), exactly where the single-process stage puts them:

- **detect part** (:func:`detect_parts`, :func:`detect_task`): whole inference batches of
  about ``cluster.detect_task_photos`` photos in run order; writes their ``masks/`` and
  ``cam/`` files and returns their part of ``detections.json`` (the driver merges the parts
  in order and writes the file). The model is loaded once per worker process
  (:func:`worker_model`), not per task.
- **SfM tile** (:func:`sfm_task`): features, matches and mapping of one GPS tile
  (:func:`damagemap.georeference.stage.plan_flight`) under its own cache keys in
  ``OUT/sfm/``.
- **registration of a tile** (:func:`register_task`, a Dask dependency of the tile's SfM
  task): upright + GPS fit of the tile's models, per-photo homographies and footprint
  filters (and the DEM) into ``OUT/sfm/register-KEY/``
  (:func:`damagemap.georeference.stage.georegister_unit`, the function a single process runs
  for every unit too); the driver's georeference stage only merges the tiles' results.

A task returns only small JSON-able results (the detect document of its photos, the tile's
cache or registration key) and its cost: wall and CPU seconds and the worker process's peak resident memory
while it ran (:func:`measured`). :func:`project_plan` turns measured per-unit costs into a plan
for a larger flight (a projection, not a measurement).
"""

from __future__ import annotations

import math
import os
import resource
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from damagemap.config import (
    ClusterSettings,
    DetectSettings,
    GeoreferenceSettings,
    IngestSettings,
    Settings,
)
from damagemap.georeference.stage import UnitPlan
from damagemap.workdir import SFM_MANIFEST, WorkDir

if TYPE_CHECKING:
    from damagemap.localize.cells import CellInput

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
_MIB = 1024 * 1024


def _rss_bytes() -> int | None:
    """Resident memory of this process now (Linux ``/proc``; None elsewhere)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as fh:
            return int(fh.read().split()[1]) * _PAGE
    except (OSError, ValueError, IndexError):
        return None


def _maxrss_mib() -> float:
    """Peak resident memory of this process since it started (``getrusage``)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024 / (1024 if sys.platform == "darwin" else 1)  # bytes on macOS, KiB else


@contextmanager
def measured(interval_s: float = 0.05) -> Iterator[dict[str, Any]]:
    """Cost of the enclosed task: wall and CPU seconds, and the peak resident memory of the
    worker process while it ran (sampled every ``interval_s``; it includes what the process
    already held, e.g. a cached model), plus the process's lifetime peak (``getrusage``)."""
    start_rss = _rss_bytes()
    stats: dict[str, Any] = {"rss_start_mib": round(start_rss / _MIB, 1) if start_rss else None}
    peak = [start_rss or 0]
    stop = threading.Event()

    def sample() -> None:
        while not stop.wait(interval_s):
            peak[0] = max(peak[0], _rss_bytes() or 0)

    sampler = threading.Thread(target=sample, name="damagemap-rss", daemon=True)
    sampler.start()
    w0, c0 = time.perf_counter(), time.process_time()
    # Wall-clock instants (the workers' clocks): a timeline of the run, e.g. idle workers.
    stats["started_at"] = round(time.time(), 3)
    try:
        yield stats
    finally:
        stop.set()
        sampler.join()
        peak[0] = max(peak[0], _rss_bytes() or 0)
        stats["wall_s"] = round(time.perf_counter() - w0, 3)
        stats["ended_at"] = round(time.time(), 3)
        stats["cpu_s"] = round(time.process_time() - c0, 3)
        stats["peak_rss_mib"] = round(peak[0] / _MIB, 1) if peak[0] else None
        stats["process_maxrss_mib"] = round(_maxrss_mib(), 1)
        stats["pid"] = os.getpid()


def _worker_console() -> None:
    """No progress bars on a worker (its stderr is a log, or the driver's terminal for a
    LocalCluster); warnings and errors still go to the worker's log."""
    from damagemap.progress import configure, is_quiet

    if not is_quiet():
        configure(quiet=True)


# -- detect ------------------------------------------------------------------------------------


def detect_parts(work: WorkDir, settings: Settings) -> list[list[str]]:
    """The photos of each detect task: detect's own photo list in its order, cut only between
    the inference batches a single process forms (so every batch, and so every probability,
    is the same), about ``cluster.detect_task_photos`` photos per task."""
    from damagemap.classify.modelfile import load_meta
    from damagemap.detect import detect_long_side, inference_groups, resolve_model_path
    from damagemap.ingest import classifiable_photos

    photos = classifiable_photos(work)
    if not photos:
        return []
    if not all(p.width and p.height for p in photos):
        # Sizes from ingest are what the grouping needs; without them (an older run folder)
        # one task does it all, which is still exactly one process's detect.
        return [[p.image for p in photos]]
    meta = load_meta(resolve_model_path(settings.detect.model, settings.detect.method))
    sizes = [(int(p.width or 0), int(p.height or 0)) for p in photos]
    groups = inference_groups(
        sizes, detect_long_side(settings.detect, meta), settings.detect.batch_size
    )
    parts: list[list[str]] = [[]]
    start = 0
    for count in groups:
        if len(parts[-1]) >= settings.cluster.detect_task_photos:
            parts.append([])
        parts[-1].extend(p.image for p in photos[start : start + count])
        start += count
    return parts


_MODEL_LOCK = threading.Lock()
#: The models this worker process loaded, by (file, size, mtime, device).
_MODELS: dict[tuple[str, int, int, str], tuple[Any, Any]] = {}


def worker_model(settings: DetectSettings) -> tuple[tuple[Any, Any], bool]:
    """The detect model of this worker process, loaded on its first task only; returns
    ``((model, meta), loaded_now)``. A model file replaced in place is loaded again."""
    from damagemap.classify.modelfile import load_model
    from damagemap.classify.train import resolve_device
    from damagemap.detect import resolve_model_path

    path = resolve_model_path(settings.model, settings.method)
    device = resolve_device(settings.device)
    st = path.stat()
    key = (str(path), st.st_size, st.st_mtime_ns, str(device))
    with _MODEL_LOCK:
        if key in _MODELS:
            return _MODELS[key], False
        _MODELS.clear()  # One model per worker: a new file replaces the old one.
        _MODELS[key] = load_model(path, device)
        return _MODELS[key], True


def detect_task(
    root: str, images_dir: str, settings: Settings, images: list[str]
) -> dict[str, Any]:
    """One detect part on a worker (see :func:`detect_parts`)."""
    from damagemap.detect import DetectPart, detect

    _worker_console()
    with measured() as stats:
        model, loaded = worker_model(settings.detect)
        out = detect(
            WorkDir(root, create=False),
            Path(images_dir),
            settings.detect,
            DetectPart(images, model),
        )
    return {
        "kind": "detect",
        "photos": len(images),
        "document": out["document"],
        "model_loaded": loaded,
        **stats,
    }


# -- ingest ----------------------------------------------------------------------------------


def ingest_task(photos: list[tuple[str, str]], settings: IngestSettings) -> dict[str, Any]:
    """One batch of ingest's photos read on a worker (SHA-256, EXIF, header): the records go
    back to the driver, which places them with the whole flight and writes
    ``images.geojson``."""
    from damagemap.ingest import read_photos

    _worker_console()
    with measured() as stats:
        readings = read_photos(photos, settings)
    return {"kind": "ingest", "photos": len(photos), "readings": readings, **stats}


# -- localize cells ----------------------------------------------------------------------------


def localize_cell_task(cell: CellInput) -> dict[str, Any]:
    """One cell of localize's partition on a worker (:mod:`damagemap.localize.cells`); its
    regions go back to the driver, which merges the cells."""
    from damagemap.localize.cells import partition_cell

    _worker_console()
    with measured() as stats:
        regions = partition_cell(cell)
    return {
        "kind": "localize",
        "cell": list(cell.index),
        "sources": len(cell.sources),
        "region_count": len(regions),
        "regions": regions,
        **stats,
    }


# -- SfM tiles ---------------------------------------------------------------------------------


def _unit_row(kind: str, plan: UnitPlan) -> dict[str, Any]:
    """The start of a tile task's row in ``cluster.json``: its kind, tile and photos."""
    return {
        "kind": kind,
        "tile": plan.tile.index if plan.tile is not None else None,
        "photos": len(plan.photos),
    }


def _unit_task(kind: str, plan: UnitPlan, run: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """A tile task's ``cluster.json`` row on a worker: the unit, what ``run()`` returns, and
    the task's cost (:func:`measured`). A failing mapper is reported, not raised: the
    driver's georeference stage retries that unit and records the error as a single
    process does."""
    from damagemap.georeference.sfm import MapperError

    _worker_console()
    result = _unit_row(kind, plan)
    with measured() as stats:
        try:
            result.update(run())
        except MapperError as exc:
            result["mapper_error"] = str(exc)
    return {**result, **stats}


def sfm_task(
    root: str, images_dir: str, settings: GeoreferenceSettings, epsg: int, plan: UnitPlan
) -> dict[str, Any]:
    """One SfM unit (a GPS tile, or the whole flight) on a worker: its features, matches and
    mapping cached under its own keys in ``OUT/sfm/`` (a failing mapper: see
    :func:`_unit_task`)."""
    from damagemap.geo import LocalFrame
    from damagemap.georeference.sfm import run_sfm

    def run() -> dict[str, Any]:
        sfm = run_sfm(
            WorkDir(root, create=False), Path(images_dir), plan.photos, LocalFrame(epsg), settings
        )
        return {
            "key": sfm.key,
            "cached": sfm.cached,
            "models": [r.num_reg_images() for r in sfm.reconstructions],
            "timings": sfm.timings,
        }

    return _unit_task("sfm", plan, run)


def sfm_is_cached(work: WorkDir, plan: UnitPlan, settings: GeoreferenceSettings) -> bool:
    """Whether the unit's mapping is already in the cache (its task can be skipped)."""
    import json

    from damagemap.georeference.sfm import sfm_key

    key = sfm_key(plan.photos, settings)
    manifest = work.sfm_cache_dir(key) / SFM_MANIFEST
    try:
        return bool(json.loads(manifest.read_text(encoding="utf-8")).get("key") == key)
    except (OSError, ValueError):
        return False


def register_task(
    root: str,
    images_dir: str,
    settings: GeoreferenceSettings,
    epsg: int,
    plan: UnitPlan,
    dem_id: str | None,
    sfm: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The georegistration of one SfM unit on a worker, after its SfM (``sfm``: the result of
    the unit's :func:`sfm_task`, which makes it a Dask dependency; None when the SfM was
    cached before the run). Written to ``OUT/sfm/register-KEY/`` (a failing mapper: see
    :func:`_unit_task`)."""
    from damagemap.geo import LocalFrame
    from damagemap.georeference.stage import georegister_unit

    def run() -> dict[str, Any]:
        if sfm is not None and sfm.get("mapper_error"):
            return {"mapper_error": sfm["mapper_error"]}  # nothing to register
        reg = georegister_unit(
            WorkDir(root, create=False),
            Path(images_dir),
            plan,
            LocalFrame(epsg),
            settings,
            dem_id=dem_id,
        )
        return {
            "key": reg.key,
            "cached": reg.cached,
            "models": len(reg.doc["models"]),
            "registered": sum(1 for p in reg.doc["photos"].values() if p["model"] is not None),
        }

    return _unit_task("register", plan, run)


def register_is_cached(
    work: WorkDir, plan: UnitPlan, settings: GeoreferenceSettings, dem_id: str | None
) -> bool:
    """Whether the unit's registration is already stored (its tasks can be skipped). Its
    folder is renamed into place whole, so the file's presence is enough here (a damaged one
    is recomputed by the driver's stage, which reads it)."""
    from damagemap.georeference.stage import REGISTRATION_JSON, registration_key

    key = registration_key(plan, settings, dem_id)
    return (work.sfm_register_dir(key) / REGISTRATION_JSON).is_file()


# -- projection --------------------------------------------------------------------------------


@dataclass
class UnitCosts:
    """Measured costs the projection scales (per photo unless named otherwise)."""

    #: Detect task wall seconds per photo (one worker thread).
    detect_s_per_photo: float
    #: SfM task wall seconds per photo of a tile (members, overlap included).
    sfm_s_per_photo: float
    #: Driver seconds per photo outside the tasks (ingest, the merge of the tiles'
    #: registrations, localize, evaluate, report).
    driver_s_per_photo: float
    #: Bytes a task's arguments and result take on the wire, per photo.
    task_bytes_per_photo: float
    #: Bytes read from the shared storage per photo (the photo file).
    photo_bytes: float
    #: Bytes written under OUT per photo by detect (masks, overlays) and by SfM (cache).
    detect_out_bytes_per_photo: float
    sfm_out_bytes_per_photo: float
    #: Peak worker memory (MiB) of an SfM tile: what the worker holds before it (imports, a
    #: cached detect model) and the growth per photo of the tile.
    sfm_mib_base: float
    sfm_mib_per_photo: float
    #: Registration task (upright + GPS fit, homographies, footprints of one tile) CPU
    #: seconds per photo of a tile (members, overlap included).
    register_s_per_photo: float = 0.0
    #: Localize's partition cells (both estimates): CPU seconds per photo of the flight, and
    #: cells per photo (a cell's cost depends on the photos over it, not on the flight).
    localize_s_per_photo: float = 0.0
    cells_per_photo: float = 0.0
    #: Ingest task (read a photo: SHA-256, EXIF, header) CPU seconds per photo.
    ingest_s_per_photo: float = 0.0


def project_plan(
    photos: int,
    workers: int,
    costs: UnitCosts,
    tile_size: int = GeoreferenceSettings.tile_size,
    tile_overlap: float = GeoreferenceSettings.tile_overlap,
    detect_task_photos: int = ClusterSettings.detect_task_photos,
    register_on_workers: bool = True,
    cells_on_workers: bool = True,
    ingest_task_photos: int = ClusterSettings.ingest_task_photos,
) -> dict[str, Any]:
    """A projected plan (not a measurement) for ``photos`` on ``workers`` one-thread workers:
    tasks, data moved per task, and the critical path, from measured per-unit costs.

    Ingest's parts come first (the flight's plan needs the photos). Tiles: ``ceil(photos /
    tile_size)`` cores of equal size, each + ``tile_overlap`` members; workers take the
    longest tasks first (each tile's SfM, its registration right after it, then detect
    parts); the makespan is at least the longest task and the total work over the workers.
    Localize's cells are a further parallel phase, the driver's serial part follows.
    ``register_on_workers`` / ``cells_on_workers`` False: run by the driver (layouts before)."""
    tiles = math.ceil(photos / tile_size)
    tile_photos = round(photos / tiles * (1 + tile_overlap))
    parts = math.ceil(photos / detect_task_photos)
    part_photos = photos / parts
    sfm_task_s = tile_photos * costs.sfm_s_per_photo
    register_task_s = tile_photos * costs.register_s_per_photo
    detect_task_s = part_photos * costs.detect_s_per_photo
    tile_s = sfm_task_s + (register_task_s if register_on_workers else 0.0)
    work_s = tiles * tile_s + parts * detect_task_s
    # Longest-processing-time-first list scheduling: tiles dealt round-robin first.
    loads = [0.0] * workers
    for t in [tile_s] * tiles + [detect_task_s] * parts:
        k = loads.index(min(loads))
        loads[k] += t
    parallel_s = max(loads)
    register_s = tiles * register_task_s
    ingest_parts = math.ceil(photos / ingest_task_photos) if costs.ingest_s_per_photo else 0
    ingest = _rounds(ingest_parts, photos * costs.ingest_s_per_photo, workers, True)
    cell_count = math.ceil(photos * costs.cells_per_photo) if costs.localize_s_per_photo else 0
    cells = _rounds(cell_count, photos * costs.localize_s_per_photo, workers, cells_on_workers)
    driver_s = photos * costs.driver_s_per_photo + cells["driver_s"]
    driver_s += 0.0 if register_on_workers else register_s
    registers = tiles if register_on_workers else 0
    critical_s = ingest["parallel_s"] + parallel_s + cells["parallel_s"] + driver_s
    return {
        "projection": True,
        "photos": photos,
        "workers": workers,
        "register_on_workers": register_on_workers,
        "cells_on_workers": cells_on_workers,
        "tasks": {
            "ingest_parts": ingest_parts,
            "sfm_tiles": tiles,
            "register_tiles": registers,
            "detect_parts": parts,
            "localize_cells": cells["tasks"],
            "total": ingest_parts + tiles + registers + parts + cells["tasks"],
        },
        "ingest_part": {
            "photos": round(photos / ingest_parts, 1) if ingest_parts else 0,
            "seconds": ingest["task_s"],
            "read_bytes": round(photos / max(1, ingest_parts) * costs.photo_bytes),
        },
        "ingest_parallel_s": ingest["parallel_s"],
        "localize_cell": {"seconds": cells["task_s"]},
        "localize_cells_total_s": cells["total_s"],
        "cells_parallel_s": cells["parallel_s"],
        "register_tile": {"photos": tile_photos, "seconds": round(register_task_s, 1)},
        "register_total_s": round(register_s, 1),
        "sfm_tile": _unit(tile_photos, sfm_task_s, costs, costs.sfm_out_bytes_per_photo)
        | {"peak_mib": round(costs.sfm_mib_base + tile_photos * costs.sfm_mib_per_photo)},
        "detect_part": _unit(part_photos, detect_task_s, costs, costs.detect_out_bytes_per_photo),
        "work_s": round(work_s, 1),
        "lower_bound_s": round(max(work_s / workers, tile_s), 1),
        "parallel_s": round(parallel_s, 1),
        "driver_s": round(driver_s, 1),
        "critical_path_s": round(critical_s, 1),
        "utilisation": round(work_s / (workers * parallel_s), 3) if parallel_s else None,
    }


def _unit(photos: float, seconds: float, costs: UnitCosts, out_per_photo: float) -> dict[str, Any]:
    """A projected task's size: photos, seconds, bytes on the wire, read and written."""
    return {
        "photos": round(photos, 1),
        "seconds": round(seconds, 1),
        "wire_bytes": round(photos * costs.task_bytes_per_photo),
        "read_bytes": round(photos * costs.photo_bytes),
        "written_bytes": round(photos * out_per_photo),
    }


def _rounds(tasks: int, total_s: float, workers: int, on_workers: bool) -> dict[str, Any]:
    """A phase of ``tasks`` equal tasks: dealt to the workers in rounds (``on_workers``), or
    run one after the other by the driver (``driver_s``; no task)."""
    task_s = total_s / tasks if tasks else 0.0
    return {
        "tasks": tasks if on_workers else 0,
        "task_s": round(task_s, 1),
        "total_s": round(total_s, 1),
        "parallel_s": round(math.ceil(tasks / workers) * task_s, 1) if on_workers else 0.0,
        "driver_s": 0.0 if on_workers else total_s,
    }
