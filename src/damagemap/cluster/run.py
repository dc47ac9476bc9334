"""The Dask driver of ``damagemap run --cluster local[:N]`` / ``--scheduler ADDRESS``.

The driver (the process that runs ``damagemap run``) holds ``OUT/.lock`` as a single process
does and runs the stages with the same keys (:mod:`damagemap.pipeline`); only the heavy units
go to the workers:

1. ingest: the driver lists the folder, the workers read the photos in batches
   (``cluster.ingest_task_photos``: SHA-256, EXIF, header), and the driver places them with
   the whole flight (duplicates, name conflicts, GPS defaults) and writes ``images.geojson``;
2. the SfM of every GPS tile not yet cached, each followed by the tile's georegistration
   (a task that depends on it in Dask), and the detect parts, all submitted at once with
   Dask priorities (the tiles' SfM first, the largest first, each registration as soon as
   its SfM is done, the short detect parts last) so detect and SfM overlap on the workers
   and no long task is left for the end; the detect stage's
   function gathers the parts and writes ``detections.json`` (same key as today);
3. :func:`damagemap.pipeline.run_all` as today: ingest and detect are then up to date, the
   georeference stage finds every tile's registration stored under its key and only merges
   them (:func:`damagemap.georeference.stage.georeference`), then localize, whose partition
   cells (:mod:`damagemap.localize.cells`) run as tasks and are merged by the driver, then
   evaluate and report.

Resume: finished stages are skipped by their keys, finished tiles by their registration and
SfM cache keys; a killed worker's tasks are rescheduled by Dask (each unit writes atomically, so a half-written
unit leaves only a temporary, swept by the next stage). Workers must see ``OUT`` and the photo
folder at the same paths (a shared filesystem): checked before any task is submitted (OUT
by the lock file the driver holds in it).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from damagemap.config import ClusterSettings, IngestSettings, Settings
from damagemap.errors import ConfigError, InputError
from damagemap.progress import is_quiet, log
from damagemap.threads import available_cores
from damagemap.workdir import WorkDir, check_output_folder

if TYPE_CHECKING:
    from dask.distributed import Client, Future

    from damagemap.ingest import PhotoReader, PhotoReading
    from damagemap.localize.cells import CellInput
    from damagemap.localize.votes import Region
    from damagemap.pipeline import RunInputs, StageResult


def parse_cluster(spec: str) -> int:
    """``local`` (one worker per core) or ``local:N`` -> the number of worker processes."""
    name, _, count = spec.partition(":")
    if name != "local":
        raise ConfigError(
            f"--cluster {spec!r}: expected local or local:N (use --scheduler tcp://HOST:8786 "
            "for an existing cluster)"
        )
    if not count:
        return available_cores()
    if not count.isdigit() or int(count) < 1:
        raise ConfigError(f"--cluster {spec!r}: N must be a whole number >= 1")
    return int(count)


def dashboard_note(client: Client) -> str:
    """Where the Dask dashboard is, or why there is none."""
    if importlib.util.find_spec("bokeh") is None:
        return "not available (the Dask dashboard needs bokeh: pip install 'bokeh>=3.1')"
    link = getattr(client, "dashboard_link", None)
    return str(link) if link else "not reported by the scheduler"


@contextmanager
def connect(
    cluster: str | None, scheduler: str | None, settings: ClusterSettings
) -> Iterator[Client]:
    """A client of a new ``LocalCluster`` (``cluster``) or of a running scheduler."""
    from dask.distributed import Client, LocalCluster

    if (cluster is None) == (scheduler is None):
        raise ConfigError("give --cluster local[:N] or --scheduler ADDRESS, not both")
    if cluster is not None:
        n = parse_cluster(cluster)
        with (
            LocalCluster(
                n_workers=n,
                threads_per_worker=settings.worker_threads,
                processes=True,
                memory_limit=settings.worker_memory,
                dashboard_address=settings.dashboard_address,
            ) as local,
            Client(local) as client,
        ):
            yield client
        return
    assert scheduler is not None
    try:
        client = Client(scheduler, timeout="30s")
    except ValueError as exc:  # distributed's address parser: no port, unknown protocol
        raise InputError(
            f"--scheduler {scheduler!r} is not a Dask scheduler address ({exc}); "
            "expected e.g. tcp://HOST:8786"
        ) from None
    except (OSError, TimeoutError) as exc:
        raise InputError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from None
    with client:
        yield client


def _worker_view(root: str, images_dir: str) -> dict[str, Any]:
    """What a worker sees of the run (runs on each worker): OUT by the lock file the driver
    holds in it (an empty folder at the same path is not the shared one)."""
    import damagemap
    from damagemap.workdir import LOCK_NAME

    out = Path(root)
    return {
        "out": (out / LOCK_NAME).is_file(),
        "writable": os.access(out, os.W_OK),
        "photos": Path(images_dir).is_dir(),
        "version": damagemap.__version__,
    }


def check_workers(client: Client, work: WorkDir, images_dir: Path) -> int:
    """Every connected worker sees OUT (writable) and the photos at the driver's paths and
    runs this damagemap version; returns the number of workers."""
    import damagemap

    views = client.run(_worker_view, str(work.root), str(images_dir))
    for address, v in sorted(views.items()):
        if not (v["out"] and v["writable"] and v["photos"]):
            raise InputError(
                f"Dask worker {address} does not see {work.root} (writable, with the driver's "
                "lock file)"
                f" and {images_dir}: a cluster run needs OUT and the photos on a filesystem "
                "shared at the same paths by the driver and every worker (docs/cluster.md)"
            )
        if v["version"] != damagemap.__version__:
            raise InputError(
                f"Dask worker {address} runs damagemap {v['version']}, the driver "
                f"{damagemap.__version__}: install the same version everywhere"
            )
    if not views:
        log.warning("cluster: no worker connected yet; the tasks wait for workers")
    return len(views)


class _Tasks:
    """Submitted tasks, their results in submission order, progress on the console."""

    def __init__(self, client: Client, retries: int) -> None:
        self.client = client
        self.retries = retries
        self.futures: list[Future] = []
        self.labels: dict[Any, str] = {}
        self.results: dict[Any, dict[str, Any]] = {}
        self.errors: dict[Any, BaseException] = {}
        #: Per phase ("tasks": ingest parts, detect parts, SfM tiles and registrations;
        #: "cells": localize's cells), the perf_counter of its first submission and of its
        #: last result.
        self.spans: dict[str, list[float]] = {}
        self.phase_of: dict[Any, str] = {}

    def submit(
        self, label: str, func: Any, *args: Any, priority: int = 0, phase: str = "tasks"
    ) -> Future:
        now = time.perf_counter()
        self.spans.setdefault(phase, [now, now])
        future = self.client.submit(
            func, *args, retries=self.retries, pure=False, priority=priority
        )
        self.futures.append(future)
        self.labels[future.key] = label
        self.phase_of[future.key] = phase
        return future

    def seconds(self, phase: str) -> float:
        """From the phase's first submission to its last result (0: no task)."""
        first, last = self.spans.get(phase, (0.0, 0.0))
        return last - first

    def wait(self, futures: list[Future]) -> None:
        """Wait for ``futures`` (submitted here), reporting every task as it finishes (tasks
        done / total submitted so far); a task's error is kept for :meth:`results_of`, so
        the other tasks finish and keep their outputs."""
        from dask.distributed import KilledWorker, as_completed

        done = self.results.keys() | self.errors.keys()
        for future in as_completed([f for f in futures if f.key not in done]):
            label = self.labels[future.key]
            try:
                result = future.result()
            except KilledWorker as exc:
                self.errors[future.key] = InputError(
                    f"cluster: {label} killed its worker repeatedly ({exc}); if it ran out of "
                    "memory, raise cluster.worker_memory (workers are restarted at 95 %)"
                )
            except Exception as exc:  # the task's own error, re-raised by results_of
                self.errors[future.key] = exc
            else:
                self.results[future.key] = {"task": label, **result}
                self._report(label, result)
            self.spans[self.phase_of[future.key]][1] = time.perf_counter()

    def take(self, futures: list[Future], key: str) -> list[Any]:
        """The ``key`` payload of each of ``futures`` (waits; raises the first task error),
        removed from the kept results: the driver holds a payload (regions, photo readings,
        detect documents) once, and ``cluster.json`` records the rest of the row."""
        return [row.pop(key) for row in self.results_of(futures)]

    def results_of(self, futures: list[Future]) -> list[dict[str, Any]]:
        """The results of ``futures`` in their order (waits); raises the first task error."""
        self.wait(futures)
        for f in futures:
            if f.key in self.errors:
                raise self.errors[f.key]
        return [self.results[f.key] for f in futures]

    def _report(self, label: str, r: dict[str, Any]) -> None:
        done, total = len(self.results), len(self.futures)
        peak = r.get("peak_rss_mib")
        log.info(
            "cluster: %d/%d tasks done (%s: %.1f s wall, %.1f CPU-s, peak %s MiB)",
            done,
            total,
            label,
            r.get("wall_s", 0.0),
            r.get("cpu_s", 0.0),
            "?" if peak is None else f"{peak:.0f}",
        )


def for_workers(settings: Settings) -> Settings:
    """The settings the tasks get: a model path made absolute (a worker's working folder is
    not the driver's; the file must be on the shared storage), and so a DEM path. Stage keys
    use ``settings`` (a registration's key uses the DEM's content, not its path)."""
    model, dem = settings.detect.model, settings.georeference.dem
    if model != "default":
        detect = dataclasses.replace(settings.detect, model=str(Path(model).expanduser().resolve()))
        settings = dataclasses.replace(settings, detect=detect)
    if dem:
        geo = dataclasses.replace(settings.georeference, dem=str(Path(dem).expanduser().resolve()))
        settings = dataclasses.replace(settings, georeference=geo)
    return settings


def _merge_parts(docs: list[dict[str, Any]]) -> dict[str, Any]:
    """The parts' detect documents as one ``detections.json`` (photos in run order)."""
    return {**docs[0], "images": [e for d in docs for e in d["images"]]}


def run_on_cluster(
    work: WorkDir, client: Client, run: RunInputs, settings: Settings
) -> list[StageResult]:
    """:func:`damagemap.pipeline.run_all` with the detect parts and SfM tiles on ``client``'s
    workers; the same stage keys and the same files as one process."""
    check_output_folder(work.root, run.images_dir)
    run = dataclasses.replace(run, images_dir=Path(run.images_dir).resolve())
    with work.locked():
        return _run(work, client, run, settings)


def _ingest_reader(tasks: _Tasks, batch: int) -> PhotoReader:
    """Ingest's :data:`~damagemap.ingest.PhotoReader` on the workers: batches of ``batch``
    photos in folder order, their readings back in that order."""
    from damagemap.cluster.plan import ingest_task

    def read(photos: list[tuple[str, str]], settings: IngestSettings) -> list[PhotoReading]:
        futures = [
            tasks.submit(f"ingest photos {k}-{k + len(part) - 1}", ingest_task, part, settings,
                         priority=PRIORITY_REGISTER)
            for k, part in ((k, photos[k : k + batch]) for k in range(0, len(photos), batch))
        ]  # fmt: skip
        return [r for readings in tasks.take(futures, "readings") for r in readings]

    return read


#: Dask priorities (higher runs first). Without them, tasks submitted within the scheduler's
#: FIFO window (100 ms) tie and run in no set order: a long SfM tile could start last, after
#: the short detect parts, and leave the other workers idle at the end (measured: 28 s of
#: 256 s on 2 workers). So the tiles' SfM runs first, each registration as soon as its SfM
#: is done, and the detect parts (short) fill in behind. Among the tiles, more photos first
#: (the cost grows with them): the longest tasks start first, so none is left for the end.
#: (Measured: Dask hands the first tasks of each kind to workers at once, before there are
#: enough of them to queue, so the first two detect parts may still run early; the rest
#: follow the priorities.)
PRIORITY_REGISTER = 1_000_000
PRIORITY_SFM = 1_000
PRIORITY_DETECT = 0


class _Submission:
    """What one cluster run submits: the SfM and registration of every tile not cached
    (:meth:`submit_tiles`) and the detect parts (:meth:`detect`, the detect stage's
    function)."""

    def __init__(self, work: WorkDir, images_dir: Path, settings: Settings, tasks: _Tasks) -> None:
        self.work = work
        self.images_dir = images_dir
        self.settings = settings
        self.tasks = tasks
        self.root, self.photos_dir = str(work.root.resolve()), str(images_dir)
        self.remote = for_workers(settings)
        self.geo = settings.georeference
        self.tiles: list[Future] = []
        self.submitted = False

    def submit_tiles(self) -> None:
        """Submit the SfM (unless cached) and the registration of every tile not yet
        registered under its key."""
        from damagemap.cluster.plan import (
            register_is_cached,
            register_task,
            sfm_is_cached,
            sfm_task,
        )
        from damagemap.georeference.stage import dem_digest, plan_flight

        # Only once the detect stage swept stale temporaries (never while tasks write).
        self.submitted = True
        work, geo, tasks = self.work, self.geo, self.tasks
        root, photos_dir = self.root, self.photos_dir
        frame, plans = plan_flight(work, self.images_dir, geo)
        if frame is None:
            return
        dem_id = dem_digest(geo.dem)  # once here, not on every worker
        for plan in plans:
            if register_is_cached(work, plan, geo, dem_id):
                continue  # registered under its key: nothing to submit for this tile
            name = "flight" if plan.tile is None else f"tile {plan.tile.index}"
            sfm = None
            if not sfm_is_cached(work, plan, geo):
                sfm = tasks.submit(
                    f"sfm {name}",
                    sfm_task,
                    root,
                    photos_dir,
                    geo,
                    frame.epsg,
                    plan,
                    priority=PRIORITY_SFM + len(plan.photos),
                )
                self.tiles.append(sfm)
            # The SfM future as an argument: Dask runs the registration after it, on a worker.
            self.tiles.append(
                tasks.submit(f"register {name}", register_task, root, photos_dir,
                             self.remote.georeference, frame.epsg, plan, dem_id, sfm,
                             priority=PRIORITY_REGISTER)
            )  # fmt: skip

    def localize_cells(self, cells: Sequence[CellInput]) -> list[list[Region]]:
        """Localize's partition cells as tasks (the :data:`CellMapper` of the localize
        stage): their regions in the cells' order; the stage merges them."""
        from damagemap.cluster.plan import localize_cell_task

        futures = [
            self.tasks.submit(f"localize {c.label} ({len(c.sources)} sources)",
                              localize_cell_task, c, priority=len(c.sources), phase="cells")
            for c in cells
        ]  # fmt: skip
        return self.tasks.take(futures, "regions")

    def detect(self) -> dict[str, Any]:
        """The detect stage on the workers: the tiles first, then the detect parts; waits
        for all of them and writes ``detections.json`` from the parts."""
        from damagemap.cluster.plan import detect_parts, detect_task
        from damagemap.detect import write_detections

        work, tasks = self.work, self.tasks
        self.submit_tiles()
        parts = [
            tasks.submit(f"detect part {k} ({len(images)} photos)", detect_task, self.root,
                         self.photos_dir, self.remote, images, priority=PRIORITY_DETECT)
            for k, images in enumerate(detect_parts(work, self.settings))
        ]  # fmt: skip
        if not parts:  # no photo to classify: what one process writes then
            from damagemap.detect import detect

            return detect(work, self.images_dir, self.settings.detect)
        tasks.wait(parts + self.tiles)  # all of them: progress counts every task
        docs = tasks.take(parts, "document")
        summary = write_detections(work, _merge_parts(docs), self.settings.detect)
        return summary


def _run(work: WorkDir, client: Client, run: RunInputs, settings: Settings) -> list[StageResult]:
    from damagemap import pipeline

    start = time.perf_counter()
    images_dir, force = run.images_dir, run.force
    pipeline.check_reference_early(run.reference, run.boundary)  # as run_all: before the work
    workers = check_workers(client, work, images_dir)
    log.info("cluster: %d workers, dashboard %s", workers, dashboard_note(client))
    tasks = _Tasks(client, settings.cluster.retries)
    ingest = pipeline.stage_ingest(
        work, images_dir, settings, run.ladi_metadata, "ingest" in force,
        reader=_ingest_reader(tasks, settings.cluster.ingest_task_photos),
    )  # fmt: skip
    submission = _Submission(work, images_dir, settings, tasks)
    detect = pipeline.stage_detect(
        work,
        images_dir,
        settings,
        run.detections,
        "detect" in force,
        detector=submission.detect if run.detections is None else None,
    )
    if not submission.submitted:  # detect was up to date (or imported): the tiles alone
        submission.submit_tiles()
    tasks.results_of(submission.tiles)
    results = pipeline.run_all(
        work,
        dataclasses.replace(run, force=force - {"ingest", "detect"}),
        settings,
        map_cells=submission.localize_cells,
    )
    # This command ran ingest and detect (run_all found them up to date).
    results = [{"ingest": ingest, "detect": detect}.get(r.stage, r) for r in results]
    cluster = _record(work, tasks, workers, client, time.perf_counter() - start)
    results.append(pipeline.StageResult("cluster", False, cluster, cluster["seconds"]))
    return results


def _record(
    work: WorkDir, tasks: _Tasks, workers: int, client: Client, seconds: float
) -> dict[str, Any]:
    """Write ``OUT/cluster.json`` (every task: where, cost, peak memory); return a summary."""
    rows = [{k: v for k, v in r.items() if k != "timings"} for r in tasks.results.values()]
    peaks = [r["peak_rss_mib"] for r in rows if r.get("peak_rss_mib") is not None]
    # Each phase from its first submission to its last result; the rest is the driver's.
    phase, cells = tasks.seconds("tasks"), tasks.seconds("cells")
    doc = {
        "workers": workers,
        "scheduler": getattr(client.scheduler, "address", None),
        "dashboard": dashboard_note(client),
        "seconds": round(seconds, 2),
        "tasks_s": round(phase, 2),
        "cells_s": round(cells, 2),
        "tasks": rows,
    }
    work.write_json(work.cluster_json, doc)
    summary = {
        "workers": workers,
        "tasks": len(rows),
        "sfm_tiles": sum(r["kind"] == "sfm" for r in rows),
        "register_tiles": sum(r["kind"] == "register" for r in rows),
        "detect_parts": sum(r["kind"] == "detect" for r in rows),
        "localize_cells": sum(r["kind"] == "localize" for r in rows),
        "ingest_parts": sum(r["kind"] == "ingest" for r in rows),
        "task_peak_rss_mib_max": max(peaks) if peaks else None,
        "task_wall_s_max": max((r["wall_s"] for r in rows), default=None),
        "dashboard": doc["dashboard"],
        "tasks_s": round(phase, 2),
        "cells_s": round(cells, 2),
        "seconds": round(seconds, 2),
    }
    if not is_quiet():
        log.info("cluster: tasks recorded in %s", work.cluster_json)
    return summary
