"""Stage order, caching and resume for ``damagemap run`` and the single-stage commands.

Every stage is a plain function ``stage(work, ...) -> dict`` (a JSON-able summary) living in
the module named after the method's part. :func:`run_stage` wraps it: it computes the stage
key (its settings + inputs + the keys of the stages it depends on), skips the stage when a
completion marker with the same key exists, and otherwise runs it and writes the marker last,
so a process killed mid-stage simply redoes that stage on the next run.
"""

from __future__ import annotations

import contextvars
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from damagemap.config import Settings, hash_jsonable
from damagemap.digest import file_digest, vector_digest
from damagemap.errors import ConfigError, InputError
from damagemap.progress import log
from damagemap.threads import available_cores, map_in_threads
from damagemap.workdir import WorkDir, check_output_folder

if TYPE_CHECKING:
    from damagemap.ingest import PhotoReader
    from damagemap.localize.cells import CellMapper

#: Set in the threads of :func:`_run_side_by_side`: the stages there skip their own sweep
#: of stale temporaries (done once before they start), which would delete each other's files.
_SIDE_BY_SIDE: contextvars.ContextVar[bool] = contextvars.ContextVar(
    "damagemap_side_by_side", default=False
)


@dataclass
class StageResult:
    stage: str
    skipped: bool
    summary: dict[str, Any]
    seconds: float


def run_stage(
    work: WorkDir,
    stage: str,
    own_key: Any,
    func: Callable[[], dict[str, Any]],
    force: bool = False,
) -> StageResult:
    """Run ``func`` unless ``stage`` already finished with the same key.

    Holds the folder's lock throughout (re-entrant: the CLI already holds it for the whole
    command), so the stale-temporary sweep below never deletes another command's files.
    """
    with work.locked():
        return _run_stage(work, stage, own_key, func, force)


def _run_stage(
    work: WorkDir,
    stage: str,
    own_key: Any,
    func: Callable[[], dict[str, Any]],
    force: bool,
) -> StageResult:
    key = work.stage_key(stage, hash_jsonable(own_key))
    if force:
        work.invalidate(stage)
    elif work.is_done(stage, key):
        marker = work.marker(stage) or {}
        log.info("%s: up to date, skipped (use --force %s to redo)", stage, stage)
        return StageResult(stage, True, marker.get("summary", {}), 0.0)
    # Downstream results are stale once this stage reruns.
    work.invalidate(stage)
    # A process killed mid-write (SIGKILL, power loss) left its temporaries: remove them
    # (side by side with another stage, _run_side_by_side did it before both started).
    for stale in [] if _SIDE_BY_SIDE.get() else work.remove_stale_temporaries():
        log.info("%s: removed %s left by an interrupted run", stage, stale)
    start = time.perf_counter()
    summary = func()
    seconds = time.perf_counter() - start
    if stage == "localize":
        # Only the runner invalidates outputs: evaluate's scored the previous estimates, so
        # they go, but only now that every new output is written (a failed localize, e.g. a
        # full disk, leaves the previous run's files intact).
        for stale in (work.evaluation_json, work.evaluation_md, work.closeup_png):
            if stale.exists():
                log.info("localize: removing %s (it scored the previous estimates)", stale.name)
                stale.unlink()
    if stage in ("localize", "evaluate"):
        from damagemap.localize import record_stage

        record_stage(work, stage, summary, seconds)  # report.json has this one writer
    work.mark_done(stage, key, {**summary, "seconds": round(seconds, 3)})
    return StageResult(stage, False, summary, seconds)


def folder_signature(
    images_dir: Path, extensions: list[str], recursive: bool = True, exclude: Path | None = None
) -> list[list[Any]]:
    """What keys ingest: every entry ingest lists, with its size, mtime_ns, ctime_ns and inode.

    Uses the same scan as ingest (:func:`damagemap.ingest.scan_folder`), so files ingest
    leaves out (hidden ones, an output folder inside the photo folder, whose CAM overlays
    change every run) do not redo the stage. ctime_ns catches a photo re-tagged in place
    with its mtime set back (``exiftool -P``); the inode catches one replaced by a rename.
    """
    from damagemap.ingest import scan_folder

    return [e.signature() for e in scan_folder(images_dir, extensions, recursive, exclude)]


def record_inputs(work: WorkDir, settings: Settings, **inputs: Any) -> None:
    """Write ``config.toml`` (settings used) and merge ``run.json`` (input paths)."""
    current = work.read_json_object(work.run_json) if work.run_json.exists() else {}
    work.write_text(work.config_toml, settings.to_toml())
    current.update(
        {k: (str(v) if isinstance(v, Path) else v) for k, v in inputs.items() if v is not None}
    )
    work.write_json(work.run_json, current)


def forget_inputs(work: WorkDir, *keys: str) -> None:
    """Remove inputs from ``run.json`` that no longer describe the run."""
    if not work.run_json.exists():
        return
    current = work.read_json_object(work.run_json)
    if any(k in current for k in keys):
        work.write_json(work.run_json, {k: v for k, v in current.items() if k not in keys})


def recorded_images_dir(work: WorkDir) -> Path:
    """The photo folder a previous stage of this run used."""
    if work.run_json.exists():
        value = work.read_json_object(work.run_json).get("images_dir")
        if isinstance(value, str) and value:
            return Path(value)
    raise InputError(
        f"{work.root} has no recorded photo folder: run 'damagemap run IMAGES_DIR --out {work.root}' first"
    )


# -- the stages ---------------------------------------------------------------------------


def stage_ingest(
    work: WorkDir,
    images_dir: Path,
    settings: Settings,
    ladi_metadata: Path | None = None,
    force: bool = False,
    require_gps: bool = True,
    reader: PhotoReader | None = None,
) -> StageResult:
    """``reader`` reads the photos elsewhere (the Dask driver): same key, same outputs."""
    from damagemap import ingest

    images_dir = Path(images_dir).resolve()
    if not images_dir.is_dir():
        raise InputError(f"photo folder not found: {images_dir}")
    # Outputs never go among the photos, nor into a folder that is not a damagemap run.
    check_output_folder(work.root, images_dir)
    if ladi_metadata is None and work.run_json.exists():
        # Commands without --ladi-metadata (detect, georeference, a plain rerun) keep the CSV
        # this run was ingested with; otherwise its key changes and the photos lose their GPS.
        recorded = work.read_json_object(work.run_json).get("ladi_metadata")
        if isinstance(recorded, str) and recorded:
            if not Path(recorded).is_file():
                raise InputError(
                    f"this run's LADI metadata {recorded} is gone: give --ladi-metadata"
                )
            ladi_metadata = Path(recorded)
    ladi_metadata = Path(ladi_metadata).resolve() if ladi_metadata is not None else None
    record_inputs(work, settings, images_dir=images_dir, ladi_metadata=ladi_metadata)
    own: dict[str, Any] = {
        "settings": settings.section_hash("ingest"),
        "folder": str(images_dir),
        # Every listed entry with size, mtime_ns, ctime_ns and inode (content changes).
        "files": folder_signature(
            images_dir, settings.ingest.extensions, settings.ingest.recursive, work.root
        ),
        "ladi": file_digest(ladi_metadata) if ladi_metadata else None,
    }
    if not require_gps:
        # `detect` alone accepts photos without GPS; a later `run` must re-check them.
        own["require_gps"] = False
    return run_stage(
        work,
        "ingest",
        own,
        lambda: ingest.ingest(
            images_dir,
            work,
            settings.ingest,
            ladi_metadata=ladi_metadata,
            require_gps=require_gps,
            reader=reader,
        ),
        force,
    )


def stage_georeference(
    work: WorkDir, images_dir: Path, settings: Settings, force: bool = False
) -> StageResult:
    from damagemap.georeference import georeference

    own: dict[str, Any] = {"settings": settings.section_hash("georeference")}
    dem = settings.georeference.dem
    if dem and Path(dem).is_file():
        # A DEM edited in place changes the footprints: its content keys the stage, not its
        # path, with its sidecars (a .tfw world file or .aux.xml moves it).
        own["dem"] = vector_digest(Path(dem))
    return run_stage(
        work,
        "georeference",
        own,
        lambda: georeference(work, Path(images_dir), settings.georeference),
        force,
    )


def stage_detect(
    work: WorkDir,
    images_dir: Path,
    settings: Settings,
    detections: Path | None = None,
    force: bool = False,
    detector: Callable[[], dict[str, Any]] | None = None,
) -> StageResult:
    """Run the classifier, or take a ``detections.json`` from any other detector.

    ``detector`` runs the classifier instead of :func:`damagemap.detect.detect` in this
    process (the Dask driver of :mod:`damagemap.cluster`): same key, same outputs."""
    from damagemap import detect

    if detections is not None:
        detections = Path(detections).resolve()
        if not detections.is_file():
            raise InputError(f"detections file not found: {detections}")
        record_inputs(work, settings, detections=detections)
        own: dict[str, Any] = {"detections": file_digest(detections)}
        return run_stage(
            work,
            "detect",
            own,
            lambda: detect.import_detections(work, detections, images_dir),
            force,
        )
    model_path = detect.resolve_model_path(settings.detect.model, settings.detect.method)
    # The weights and the sidecar .json (threshold, normalisation, classes): editing either
    # redoes detect.
    sidecar = model_path.with_suffix(".json")
    own = {
        "settings": settings.section_hash("detect"),
        "model": file_digest(model_path),
        "model_json": file_digest(sidecar) if sidecar.is_file() else None,
    }
    # The classifier replaces any detections file an earlier run of this folder imported.
    forget_inputs(work, "detections")
    return run_stage(
        work,
        "detect",
        own,
        detector or (lambda: detect.detect(work, Path(images_dir), settings.detect)),
        force,
    )


def stage_localize(
    work: WorkDir,
    settings: Settings,
    force: bool = False,
    map_cells: CellMapper | None = None,
) -> StageResult:
    """``map_cells`` runs the partition's cells elsewhere (the Dask driver of
    :mod:`damagemap.cluster`): same key, same outputs."""
    from damagemap import localize
    from damagemap.localize.cells import serial_cells

    own = {"settings": settings.section_hash("localize")}
    return run_stage(
        work,
        "localize",
        own,
        lambda: localize.localize(work, settings.localize, map_cells or serial_cells),
        force,
    )


def stage_evaluate(
    work: WorkDir,
    settings: Settings,
    reference: Path,
    boundary: Path | None = None,
    force: bool = False,
) -> StageResult:
    from damagemap import evaluate

    if work.marker("localize") is None:
        # Checked before anything is written: OUT may be any folder (even the photo folder).
        raise InputError(
            f"{work.root} holds no finished run: run 'damagemap run IMAGES_DIR --out {work.root}'"
            " before evaluating"
        )
    reference = Path(reference).resolve()
    own = {
        "settings": settings.section_hash("evaluate"),
        "reference": vector_digest(reference),
        "boundary": vector_digest(Path(boundary)) if boundary else None,
    }
    # config.toml records the settings the run's stages used: only evaluate's change here.
    settings_to_record = settings
    if work.config_toml.exists():
        try:
            settings_to_record = Settings.load(work.config_toml)
            settings_to_record.evaluate = settings.evaluate
        except ConfigError:  # A damaged record: replace it with the current settings.
            settings_to_record = settings

    def evaluate_and_record() -> dict[str, Any]:
        summary = evaluate.evaluate(work, reference, boundary, settings.evaluate)
        # Recorded once evaluation.json matches them (a reference that fails is not recorded).
        record_inputs(
            work,
            settings_to_record,
            reference=reference,
            boundary=Path(boundary).resolve() if boundary else None,
        )
        return summary

    return run_stage(work, "evaluate", own, evaluate_and_record, force)


def stage_report(work: WorkDir, settings: Settings, force: bool = False) -> StageResult:
    from damagemap import report

    evaluated = work.marker("evaluate")
    own = {"evaluated": (evaluated or {}).get("key")}
    return run_stage(work, "report", own, lambda: report.write_report(work), force)


@dataclass(frozen=True)
class RunInputs:
    """What one ``damagemap run`` reads besides OUT and its settings (the command's
    arguments): one value for the single-process runner and the cluster driver."""

    #: The photo folder.
    images_dir: Path
    #: Another detector's ``detections.json``, imported instead of running the model.
    detections: Path | None = None
    #: A LADI metadata CSV giving GPS to photos that lack it (matched by file name).
    ladi_metadata: Path | None = None
    #: A reference flood extent: the run ends with ``evaluate`` against it.
    reference: Path | None = None
    #: The evaluation boundary (the surveyed area) with ``reference``.
    boundary: Path | None = None
    #: Stages rerun even when their outputs are up to date.
    force: frozenset[str] = frozenset()


def run_all(
    work: WorkDir, run: RunInputs, settings: Settings, *, map_cells: CellMapper | None = None
) -> list[StageResult]:
    """ingest -> detect, georeference -> localize -> (evaluate) -> report.

    Checks OUT (:func:`damagemap.workdir.check_output_folder`) and holds its lock for the
    whole run, so a second command on the same folder stops at once, deleting nothing.
    ``map_cells``: see :func:`stage_localize`.
    """
    check_output_folder(work.root, run.images_dir)
    with work.locked():
        return _run_all(work, run, settings, map_cells)


def _run_all(
    work: WorkDir, run: RunInputs, settings: Settings, map_cells: CellMapper | None
) -> list[StageResult]:
    force, images_dir = run.force, run.images_dir
    check_reference_early(run.reference, run.boundary)
    results = [stage_ingest(work, images_dir, settings, run.ladi_metadata, "ingest" in force)]
    # detect and georeference only read the photos and ingest's outputs: side by side when
    # the cores allow (run.parallel_stages), one after the other otherwise. Same keys, same
    # outputs, same order of results.
    results.extend(
        _run_side_by_side(
            work,
            [
                (
                    "detect",
                    lambda: stage_detect(
                        work, images_dir, settings, run.detections, "detect" in force
                    ),
                ),
                (
                    "georeference",
                    lambda: stage_georeference(work, images_dir, settings, "georeference" in force),
                ),
            ],
            _parallel_stages(settings.run.parallel_stages),
        )
    )
    results.append(stage_localize(work, settings, "localize" in force, map_cells))
    if run.reference is not None:
        results.append(
            stage_evaluate(work, settings, run.reference, run.boundary, "evaluate" in force)
        )
    results.append(stage_report(work, settings, "report" in force))
    return results


def check_reference_early(reference: Path | None, boundary: Path | None) -> None:
    """A reference or boundary evaluate cannot use (unreadable, no CRS, no polygons) fails
    now, not after hours of SfM. Any frame will do for the check: WGS84."""
    if reference is None:
        return
    from damagemap.evaluate import load_extent
    from damagemap.geo import LocalFrame

    load_extent(reference, LocalFrame(4326), "reference")
    if boundary is not None:
        load_extent(boundary, LocalFrame(4326), "boundary")


def _idle_cores() -> int:
    """Cores this process may use minus the 1-minute load average, rounded (>= 0)."""
    cores = available_cores()
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = 0.0
    return max(0, int(cores - load + 0.5))


def _parallel_stages(setting: bool | str) -> bool:
    """``run.parallel_stages``: true / false, or "auto" = at least 2 idle cores."""
    if isinstance(setting, bool):
        return setting
    return _idle_cores() >= 2


def _run_side_by_side(
    work: WorkDir, jobs: list[tuple[str, Callable[[], StageResult]]], parallel: bool
) -> list[StageResult]:
    """Run independent stages, in threads when ``parallel``; results in the order given.

    Threads (:func:`damagemap.threads.map_in_threads`), not processes: the heavy parts
    (torch, COLMAP) release the GIL, the folder lock is this process's (re-entrant across its
    threads), and an error arrives as the stage's own exception. The stale-temporary sweep a
    stage does before it runs would delete the other stage's files in progress, so it is done
    once here, before both start, and skipped inside. A stage that fails does not stop the
    other: that one finishes and writes its marker (its results are kept for the rerun), then
    the error of the first failed stage in the order given is raised (the CLI prints it as one
    line); another one is logged as a warning. Ctrl-C stops at once (daemon threads; the
    temporaries and missing markers left are what any interrupted run leaves, and the rerun
    cleans them up and resumes).
    """
    if not parallel or len(jobs) < 2:
        return [job() for _, job in jobs]
    from tqdm.contrib.logging import logging_redirect_tqdm

    for stale in work.remove_stale_temporaries():
        log.info("run: removed %s left by an interrupted run", stale)
    names = [name for name, _ in jobs]
    log.info("run: %s side by side", " and ".join(names))
    failed: dict[int, BaseException] = {}

    def on_failure(i: int, exc: BaseException, unfinished: list[int]) -> None:
        failed[i] = exc
        if len(failed) == 1 and unfinished:
            log.info(
                "run: %s failed; %s goes on so that its results are kept (Ctrl-C stops now)",
                names[i],
                " and ".join(names[k] for k in unfinished),
            )

    def run_job(job: Callable[[], StageResult]) -> StageResult:
        _SIDE_BY_SIDE.set(True)  # In this thread's own context copy only.
        return job()

    # Log lines are printed above the progress bars instead of through them.
    with logging_redirect_tqdm(loggers=[log]):
        try:
            return map_in_threads(
                run_job, [job for _, job in jobs], len(jobs), labels=names, on_failure=on_failure
            )
        except KeyboardInterrupt:
            raise  # Ctrl-C: the process ends now; no account of the stages' errors
        except BaseException as exc:
            for k in sorted(failed):
                if failed[k] is not exc:
                    log.warning("%s also failed: %s", names[k], failed[k])
            raise
