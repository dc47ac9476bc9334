"""Localize, step 5: the stage summary, and ``report.json`` (counts and timings of the run).

``report.json`` has one writer, the stage runner (:func:`damagemap.pipeline.run_stage`):
when localize or evaluate finishes it calls :func:`record_stage`, which re-reads the counts
from the stage outputs and the timings from the stage markers, so the file is consistent
with whatever is on disk (a resumed run reports the time each stage took when it ran).
"""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import shapely
from pyproj import CRS
from shapely.geometry.base import BaseGeometry

from damagemap.config import LocalizeSettings
from damagemap.errors import InputError
from damagemap.geo import read_geojson
from damagemap.ingest import load_photos
from damagemap.localize.inputs import LocalizeInputs, PhotoInput, photo_problems
from damagemap.localize.layers import M2_PER_ACRE, M2_PER_HA, crs_label
from damagemap.localize.votes import Region, dissolve_votes
from damagemap.polygons import EMPTY
from damagemap.statuses import NOT_REGISTERED, STATUS_IGNORED, STATUS_OK
from damagemap.workdir import STAGES, WorkDir

#: The stages whose results report.json records (the others only through their counts).
REPORTED_STAGES = ("localize", "evaluate")


def localize_summary(
    inputs: LocalizeInputs,
    settings: LocalizeSettings,
    out_crs: CRS,
    regions: tuple[Sequence[Region], Sequence[Region]],
    context: Sequence[BaseGeometry],
    gps_points: int,
    vote_areas: dict[str, dict[str, float]],
    dissolved_m2: Mapping[tuple[str, int], float] | None = None,
) -> dict[str, Any]:
    """The localize stage's summary: photo counts, areas of the estimates, settings.

    ``dissolved_m2``: the areas (m2) of the dissolved votes levels already computed by
    :func:`damagemap.localize.layers.gis_layers`, by ``(estimate, k)``; level 1 of each
    estimate is dissolved here when it is not there."""
    photos = inputs.photos
    used = [p for p in photos if p.used]
    cam_regions, fp_regions = regions
    known = dissolved_m2 or {}
    areas = {
        "cam": known[("cam", 1)] if ("cam", 1) in known else dissolve_votes(cam_regions, 1).area,
        "footprints": (
            known[("footprints", 1)]
            if ("footprints", 1) in known
            else dissolve_votes(fp_regions, 1).area
        ),
        "seen": (shapely.union_all(context) if context else EMPTY).area,
    }
    summary: dict[str, Any] = {
        "local_crs": inputs.frame.crs_name,
        "output_crs": crs_label(out_crs),
        "min_region_area_m2": settings.min_region_area_m2,
        # Photo files (every ingest status but ignored), as ingest's summary counts them.
        "photos": len(photos),
        "ignored": len(inputs.ignored),
        "usable": sum(1 for p in photos if p.ingest_status == STATUS_OK),
        "footprint_status": dict(sorted(_footprint_counts(photos).items())),
        "detected": sum(1 for p in photos if p.is_damage is not None),
        "damage_photos": sum(1 for p in photos if p.damage),
        "used": len(used),
        "used_damage": sum(1 for p in used if p.damage),
        "gps_points": gps_points,
        "cam_regions": len(cam_regions),
        "footprint_regions": len(fp_regions),
        "area_km2": {k: round(a / 1e6, 6) for k, a in areas.items()},
        "area_ha": {k: round(a / M2_PER_HA, 4) for k, a in areas.items()},
        "area_acres": {k: round(a / M2_PER_ACRE, 4) for k, a in areas.items()},
        "votes_area_km2": vote_areas,
        "formats": ["geojson", "gpkg"] + (["gdb"] if "gdb" in settings.formats else []),
        "clip_to_footprint": settings.clip_to_footprint,
    }
    if inputs.unknown_images:
        summary["unknown_images"] = len(inputs.unknown_images)
    if any(p.problems for p in photos):
        summary["photos_with_problems"] = sum(1 for p in photos if p.problems)
    return summary


def _footprint_counts(photos: Sequence[PhotoInput]) -> Counter[str]:
    return Counter(
        p.footprint_status or p.sfm_status or NOT_REGISTERED
        for p in photos
        if p.ingest_status == STATUS_OK
    )


def record_stage(work: WorkDir, stage: str, summary: dict[str, Any], seconds: float) -> None:
    """Update ``report.json`` once ``stage`` produced its outputs (the stage runner's call)."""
    if stage == "localize":
        try:
            problems = photo_problems(work)
        except InputError:  # inputs gone or damaged since the stage read them
            problems = {}
        write_report_json(
            work, localize_summary={**summary, "problems": problems}, localize_seconds=seconds
        )
    elif stage == "evaluate":
        write_report_json(work, evaluation_summary=summary, evaluate_seconds=seconds)


def write_report_json(
    work: WorkDir,
    localize_summary: dict[str, Any] | None = None,
    localize_seconds: float | None = None,
    evaluation_summary: dict[str, Any] | None = None,
    evaluate_seconds: float | None = None,
) -> dict[str, Any]:
    """Create or update ``OUT/report.json``: counts per stage and status, areas, timings.

    ``counts.ingest`` has the images.geojson entries per status and ``photos``, the photo
    files (every status but ``ignored``: those entries are not photos). A new localize
    summary replaces the ``localize`` section and drops an older ``evaluation`` (it scored
    other polygons); without one, both are kept.
    """
    current: dict[str, Any] = {}
    if work.report_json.exists():
        try:
            loaded = work.read_json(work.report_json)
            current = loaded if isinstance(loaded, dict) else {}
        except InputError:
            current = {}
    counts = _output_counts(work)
    timings = _timings(work)
    if localize_seconds is not None:
        timings["localize"] = round(localize_seconds, 3)
    if evaluate_seconds is not None:
        timings["evaluate"] = round(evaluate_seconds, 3)
    report: dict[str, Any] = {"counts": counts, "timings_s": timings}
    # Georeference sub-steps (extract, match, map, register): wall and CPU seconds, "cached"
    # when reused (then the cost when it ran), from its stage marker.
    geo = (work.marker("georeference") or {}).get("summary")
    if isinstance(geo, dict) and isinstance(geo.get("timings"), dict):
        report["substeps_s"] = {"georeference": geo["timings"]}
    if localize_summary is not None:
        report["localize"] = localize_summary
        counts["localize"] = {
            k: localize_summary[k]
            for k in ("used", "used_damage", "gps_points", "cam_regions", "footprint_regions")
            if k in localize_summary
        }
        report["areas_km2"] = localize_summary.get("area_km2", {})
    else:
        for key in ("localize", "areas_km2"):
            if key in current:
                report[key] = current[key]
        if "localize" in current.get("counts", {}):
            counts["localize"] = current["counts"]["localize"]
    if evaluation_summary is not None:
        report["evaluation"] = evaluation_summary
    elif "evaluation" in current and localize_summary is None:
        # A fresh localize makes an older evaluation stale; otherwise keep it.
        report["evaluation"] = current["evaluation"]
    work.write_json(work.report_json, report)
    return report


def _output_counts(work: WorkDir) -> dict[str, Any]:
    """Entries per status of images.geojson and footprints.geojson, detections per decision."""
    counts: dict[str, Any] = {}
    if work.images_geojson.exists():
        with contextlib.suppress(InputError):
            statuses = Counter(p.status for p in load_photos(work))
            # Entries per status, plus "photos": the photo files, every status but "ignored"
            # (those are not photos; counted under "ignored" only), as ingest counts them.
            counts["ingest"] = dict(sorted(statuses.items()))
            counts["ingest"]["photos"] = sum(statuses.values()) - statuses[STATUS_IGNORED]
    if work.footprints_geojson.exists():
        with contextlib.suppress(InputError):
            counts["georeference"] = dict(
                sorted(
                    Counter(
                        str((f.get("properties") or {}).get("status"))
                        for f in read_geojson(work.footprints_geojson)
                    ).items()
                )
            )
    if work.detections_json.exists():
        with contextlib.suppress(InputError, AttributeError):
            counts["detect"] = _detect_counts(work.read_json(work.detections_json))
    return counts


def _detect_counts(det: Any) -> dict[str, Any]:
    entries = [e for e in det.get("images", []) if isinstance(e, dict)]
    counts: dict[str, Any] = {
        "damage": sum(1 for e in entries if e.get("is_damage") is True),
        "no_damage": sum(1 for e in entries if e.get("is_damage") is False),
        "photos": len(entries),
    }
    # Usable photos an imported detections.json does not list (counted as no damage).
    missing = det.get("missing_images")
    missing = [str(m) for m in missing] if isinstance(missing, list) else []
    counts["detections_missing"] = len(missing)
    if missing:
        counts["detections_missing_images"] = missing
    return counts


def _timings(work: WorkDir) -> dict[str, float]:
    timings: dict[str, float] = {}
    for stage in STAGES:
        marker = work.marker(stage)
        if marker and isinstance(marker.get("summary"), dict) and "seconds" in marker["summary"]:
            timings[stage] = float(marker["summary"]["seconds"])
    return timings
