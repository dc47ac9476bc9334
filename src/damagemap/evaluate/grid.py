"""Evaluate, step 4: the paper's sensitivity grid (Tables 1-2).

Precision of (b) and (c) for every pair of footprint filters gamma_area x gamma_aspect,
re-using the georeference (no SfM rerun): a photo counts in a cell when its status is
used / too_large / too_elongated and its area and aspect are within the cell's limits.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from shapely.geometry.base import BaseGeometry

from damagemap.config import EvaluateSettings, LocalizeSettings
from damagemap.evaluate.metrics import area_metrics
from damagemap.localize import GRID_STATUSES, LocalizeInputs, PhotoInput, project_cam_damage
from damagemap.localize.inputs import recorded_settings
from damagemap.polygons import union
from damagemap.progress import track
from damagemap.workdir import WorkDir


def sensitivity_grid(
    work: WorkDir,
    inputs: LocalizeInputs,
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
    settings: EvaluateSettings,
) -> dict[str, Any]:
    """Precision (and recall, area) of (b) and (c) for every gamma_area x gamma_aspect cell."""
    candidates = [
        p
        for p in inputs.photos
        if p.footprint_status in GRID_STATUSES
        and p.footprint is not None
        and p.homography is not None
        and p.area_km2 is not None
        and p.aspect_ratio is not None
    ]
    projection = _recorded_localize(work)
    cam_by_photo = {
        p.image: project_cam_damage(p, projection)
        for p in track([p for p in candidates if p.damage], desc="evaluate grid")
    }
    areas = sorted(set(settings.grid_area_km2))
    aspects = sorted(set(settings.grid_aspect))
    cells: list[dict[str, Any]] = []
    table: dict[str, list[list[float | None]]] = {"footprints": [], "cam": []}
    for r in aspects:
        row: dict[str, list[float | None]] = {"footprints": [], "cam": []}
        for a in areas:
            cell = _cell(candidates, cam_by_photo, a, r, reference, boundary)
            cells.append(cell)
            row["footprints"].append(cell["footprints"]["precision"])
            row["cam"].append(cell["cam"]["precision"])
        table["footprints"].append(row["footprints"])
        table["cam"].append(row["cam"])
    return {
        "max_area_km2": areas,
        "max_aspect": aspects,
        "precision": table,  # rows: max_aspect, columns: max_area_km2 (as the paper's tables)
        "cells": cells,
    }


def _recorded_localize(work: WorkDir) -> LocalizeSettings:
    """Project as the run did: its recorded localize settings (``OUT/config.toml``), with
    ``clip_to_footprint`` as the localize stage recorded it in report.json."""
    settings = recorded_settings(work)
    recorded = (
        work.read_json(work.report_json).get("localize") if work.report_json.exists() else None
    )
    if isinstance(recorded, dict) and "clip_to_footprint" in recorded:
        clip = bool(recorded["clip_to_footprint"])
        settings = dataclasses.replace(settings, clip_to_footprint=clip)
    return settings


def _cell(
    candidates: list[PhotoInput],
    cam_by_photo: dict[str, BaseGeometry],
    max_area: float,
    max_aspect: float,
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
) -> dict[str, Any]:
    """One grid cell: the photos within both limits, and the metrics of (b) and (c)."""
    chosen = [
        p
        for p in candidates
        if p.area_km2 <= max_area and p.aspect_ratio <= max_aspect  # type: ignore[operator]
    ]
    damage = [p for p in chosen if p.damage]
    seen = union([p.footprint for p in chosen])
    fp_m = area_metrics(union([p.footprint for p in damage]), reference, boundary, seen)
    cam_m = area_metrics(union([cam_by_photo[p.image] for p in damage]), reference, boundary, seen)
    return {
        "max_area_km2": max_area,
        "max_aspect": max_aspect,
        "photos": len(chosen),
        "damage_photos": len(damage),
        "footprints": {k: fp_m[k] for k in ("precision", "recall", "area_km2")},
        "cam": {k: cam_m[k] for k in ("precision", "recall", "area_km2")},
    }
