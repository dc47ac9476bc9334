"""Evaluate: score the three estimates against a reference flood extent.

The steps, one module each: :mod:`.extent` (the reference and boundary, any GDAL format and
CRS, into the run's local frame), :mod:`.estimates` (the run's GPKG layers),
:mod:`.metrics` (precision as in the paper; recall, IoU and F1 within the area the used
photos see; the same for the regions at least k photos call damage), :mod:`.grid` (the
paper's gamma_area x gamma_aspect sensitivity grid, re-using the georeference),
:mod:`.markdown` (``evaluation.md``) and :mod:`.figure` (``figures/closeup.png``: true and
false positive areas of (b) and (c), as in the paper's close-up appendix).

Writes ``evaluation.json``, ``evaluation.md`` and ``figures/closeup.png``; the stage runner
records the summary in ``report.json``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from damagemap.config import EvaluateSettings
from damagemap.evaluate.estimates import RunEstimates, load_estimates, regions_at_least
from damagemap.evaluate.extent import Extent, km2, load_extent, reference_distance_check
from damagemap.evaluate.figure import closeup_figure
from damagemap.evaluate.grid import sensitivity_grid
from damagemap.evaluate.markdown import evaluation_markdown, pct
from damagemap.evaluate.metrics import area_metrics, point_metrics
from damagemap.localize import estimate_c_label, load_inputs
from damagemap.progress import log
from damagemap.workdir import WorkDir

__all__ = [
    "Extent",
    "RunEstimates",
    "area_metrics",
    "closeup_figure",
    "evaluate",
    "evaluation_markdown",
    "load_estimates",
    "load_extent",
    "point_metrics",
    "reference_distance_check",
    "sensitivity_grid",
]


def evaluate(
    work: WorkDir, reference: Path | str, boundary: Path | str | None, settings: EvaluateSettings
) -> dict[str, Any]:
    """Score the run in ``work`` against ``reference`` (inside ``boundary``); write the outputs."""
    start = time.perf_counter()
    # 1. The run's estimates and the reference extent, in the run's local frame.
    run = load_estimates(work)
    ref = load_extent(reference, run.frame, "reference")
    bnd = load_extent(boundary, run.frame, "boundary") if boundary is not None else None
    b_geom = bnd.geometry if bnd is not None else None
    ref_near = run.near(ref.geometry)

    # 2. The metrics of the three estimates, of each votes level and of the gamma grid.
    result = _estimate_metrics(run, ref.geometry, ref_near, b_geom, settings)
    inputs = load_inputs(work)
    label = estimate_c_label(inputs.model)
    result["grid"] = sensitivity_grid(work, inputs, ref_near, b_geom, settings)
    precisions = [result[k]["precision"] for k in ("cam", "footprints", "gps")]
    result["paper_order_holds"] = (
        None
        if any(p is None for p in precisions)
        else bool(precisions[0] > precisions[1] > precisions[2])
    )

    # 3. What was scored against what.
    seen_b = run.seen if b_geom is None else run.seen.intersection(b_geom)
    result["reference"] = ref.describe()
    result["reference"].update(
        reference_distance_check(ref, run.photos, run.footprints, settings.far_reference_km)
    )
    result["reference"]["area_seen_km2"] = km2(ref_near.intersection(seen_b))
    result["boundary"] = bnd.describe() if bnd is not None else None
    result["seen_km2"] = km2(seen_b)
    result["local_crs"] = run.frame.crs_name
    result["settings"] = {
        "grid_area_km2": list(settings.grid_area_km2),
        "grid_aspect": list(settings.grid_aspect),
        "votes_levels": sorted(set(settings.votes_levels)),
    }

    # 4. The outputs: the close-up figure, evaluation.json and evaluation.md.
    figure = closeup_figure(work, run.fps, run.cam, ref.geometry, b_geom, result, label)
    result["figure"] = figure.relative_to(work.root).as_posix() if figure is not None else None
    work.write_json(work.evaluation_json, result)
    work.write_text(work.evaluation_md, evaluation_markdown(result, label))
    log.info(
        "evaluate: precision GPS %s, footprints %s, %s %s (%.1f s)",
        pct(result["gps"]["precision"]),
        pct(result["footprints"]["precision"]),
        label,
        pct(result["cam"]["precision"]),
        time.perf_counter() - start,
    )
    return {
        "gps_precision": result["gps"]["precision"],
        "footprints_precision": result["footprints"]["precision"],
        "cam_precision": result["cam"]["precision"],
        "footprints_recall": result["footprints"]["recall"],
        "cam_recall": result["cam"]["recall"],
        "cam_iou": result["cam"]["iou"],
        "paper_order_holds": result["paper_order_holds"],
    }


def _estimate_metrics(
    run: RunEstimates,
    reference: Any,
    ref_near: Any,
    boundary: Any,
    settings: EvaluateSettings,
) -> dict[str, Any]:
    """``gps``, ``footprints`` and ``cam`` metrics (the last two per votes level too)."""
    damage_pts = [g for g in run.points.geometries if g is not None]
    # GPS points are camera positions, possibly far from what the photos see: use the whole
    # reference for them, not the clipped one.
    gps = point_metrics(damage_pts, run.no_damage_points(), reference, boundary)
    geo_flags = run.points.columns.get("georeferenced", [0] * len(damage_pts))
    gps["precision_georeferenced"] = point_metrics(
        [g for g, f in zip(run.points.geometries, geo_flags, strict=True) if g is not None and f],
        [],
        reference,
        boundary,
    )["precision"]
    result: dict[str, Any] = {
        "gps": gps,
        "footprints": area_metrics(run.fps, ref_near, boundary, run.seen),
        "cam": area_metrics(run.cam, ref_near, boundary, run.seen),
    }
    for est, layer in (("footprints", run.fp_layer), ("cam", run.cam_layer)):
        result[est]["votes"] = {
            str(k): area_metrics(regions_at_least(layer, k), ref_near, boundary, run.seen)
            for k in sorted(set(settings.votes_levels))
        }
    return result
