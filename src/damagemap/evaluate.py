"""Evaluate: score the three estimates against a reference flood extent.

The reference (and the optional boundary) may be any vector source GDAL reads (Shapefile,
its folder, GeoJSON, GPKG, FileGDB, ...) in any CRS: it is reprojected into the run's local
UTM frame, empty records are skipped and invalid polygons repaired with ``make_valid``.

Metrics (all areas in the local metric frame):

- **precision** (the paper's metric), inside the boundary B (everywhere without one):
  (a) GPS: share of the damage photos' GPS points inside the reference R;
  (b), (c): share of the estimated area inside R.
- Beyond the paper, measured within the area the used photos actually see (S, the union of
  the used footprints, clipped to B), because nothing outside S could have been found:
  **recall** = |E ∩ R ∩ S| / |R ∩ S|, **IoU** = |E ∩ R ∩ S| / |(E ∪ R) ∩ S| and **F1**.
  For (a), photos are the units: TP = damage photo whose GPS point is in R, FP = damage
  photo outside R, FN = photo classified as no damage whose GPS point is in R.
- The same for the regions at least k photos call damage (``votes >= k``).
- The paper's sensitivity grid (Tables 1-2): precision of (b) and (c) for every pair of
  footprint filters gamma_area x gamma_aspect, re-using the georeference (no SfM rerun): a
  photo counts in a cell when its status is used / too_large / too_elongated and its area
  and aspect are within the cell's limits.

Writes ``evaluation.json``, ``evaluation.md`` and ``figures/closeup.png`` (true and false
positive areas of (b) and (c), as in the paper's close-up appendix) and updates
``report.json``.
"""

from __future__ import annotations

import contextlib
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from pyproj import CRS
from shapely.geometry.base import BaseGeometry

from damagemap.config import EvaluateSettings
from damagemap.errors import InputError
from damagemap.geo import LocalFrame, transform_geometry
from damagemap.gis import VectorData, read_vector
from damagemap.localize import (
    EMPTY,
    GRID_STATUSES,
    _polygonal,
    load_inputs,
    project_cam_damage,
    repair,
    write_report_json,
)
from damagemap.progress import log, track
from damagemap.workdir import WorkDir


@dataclass
class Extent:
    """A reference or boundary polygon set, dissolved, in the run's local frame."""

    geometry: BaseGeometry
    path: str
    crs: str
    features: int
    empty: int
    repaired: int
    dropped_non_polygon: int

    def describe(self) -> dict[str, Any]:
        return {
            "path": self.path,
            "crs": self.crs,
            "features": self.features,
            "empty_records": self.empty,
            "repaired": self.repaired,
            "non_polygon_dropped": self.dropped_non_polygon,
            "area_km2": _km2(self.geometry),
        }


def _km2(geom: BaseGeometry | None) -> float:
    return 0.0 if geom is None or geom.is_empty else round(float(geom.area) / 1e6, 6)


def _looks_geographic(data: VectorData) -> bool:
    geoms = [g for g in data.geometries if g is not None and not g.is_empty]
    if not geoms:
        return False
    x0, y0, x1, y1 = shapely.total_bounds(geoms)
    return -180 <= x0 <= x1 <= 180 and -90 <= y0 <= y1 <= 90


def load_extent(path: str | Path, frame: LocalFrame, what: str) -> Extent:
    """Read a polygon layer in any format/CRS into one valid polygonal geometry (local frame)."""
    data = read_vector(path, what=what)
    crs = data.crs
    if crs is None:
        if _looks_geographic(data):
            log.warning(
                "%s %s has no CRS; its coordinates look like lon/lat, assuming WGS84", what, path
            )
            crs = CRS.from_epsg(4326)
        else:
            raise InputError(
                f"{what} {path} has no coordinate reference system (add a .prj or reproject it)"
            )
    empty = repaired = non_polygon = 0
    parts: list[BaseGeometry] = []
    for geom in data.geometries:
        if geom is None or geom.is_empty:
            empty += 1
            continue
        if geom.geom_type not in ("Polygon", "MultiPolygon", "GeometryCollection"):
            non_polygon += 1
            continue
        if not geom.is_valid:
            repaired += 1
            geom = repair(geom)
        poly = _polygonal(geom)
        if poly.is_empty:
            non_polygon += 1
            continue
        parts.append(poly)
    if not parts:
        kinds = "only empty records" if empty and not non_polygon else "no polygons"
        raise InputError(f"{what} {path} has {kinds} ({len(data.geometries)} records)")
    merged = shapely.union_all(parts)
    try:
        local = transform_geometry(merged, crs, frame.crs)
    except Exception as exc:  # pyproj raises several types for coordinates outside its CRS
        raise InputError(
            f"{what} {path} cannot be reprojected from {crs.to_string()} to {frame.crs_name}: "
            f"{exc} (wrong CRS in its .prj?)"
        ) from None
    coords = shapely.get_coordinates(local)
    if len(coords) and not np.isfinite(coords).all():
        bad = int((~np.isfinite(coords)).any(axis=1).sum())
        raise InputError(
            f"{what} {path}: {bad} of {len(coords)} vertices do not reproject from "
            f"{crs.to_string()} to {frame.crs_name} (not finite): its CRS is probably wrong "
            "(or it lies outside that CRS's area)"
        )
    if not local.is_valid:
        local = repair(local)
    local = _polygonal(local)
    if local.is_empty or not local.area > 0:
        raise InputError(
            f"{what} {path} is empty once reprojected to {frame.crs_name} (zero area): "
            "check its CRS and geometries"
        )
    if non_polygon:
        log.warning("%s %s: %d non-polygon record(s) ignored", what, path, non_polygon)
    name = crs.to_string() if crs.to_epsg() is None else f"EPSG:{crs.to_epsg()}"
    return Extent(local, str(path), name, len(data.geometries), empty, repaired, non_polygon)


def reference_distance_check(
    ref: Extent, photos: VectorData, footprints: VectorData, far_km: float
) -> dict[str, Any]:
    """How far the reference lies from what the run covers (GPS points and footprints).

    A reference that overlaps none of it and lies more than ``far_km`` away is almost always
    a CRS mistake (a .prj that does not match the coordinates, swapped lon/lat, feet taken
    for metres): logged as a warning and flagged ``likely_crs_mistake`` in evaluation.json.
    """
    covered = [g for g in (*photos.geometries, *footprints.geometries) if g is not None]
    covered = [g for g in covered if not g.is_empty]
    if not covered:
        return {"distance_to_photos_km": None, "likely_crs_mistake": False}
    extent = shapely.union_all(covered).envelope
    distance_km = float(ref.geometry.distance(extent)) / 1000.0
    far = not ref.geometry.intersects(extent) and distance_km > far_km
    if far:
        log.warning(
            "reference %s lies %.0f km from the photos and overlaps none of them: "
            "likely a CRS mistake (its .prj or lon/lat order?); %s says %s",
            ref.path,
            distance_km,
            ref.path,
            ref.crs,
        )
    return {"distance_to_photos_km": round(distance_km, 3), "likely_crs_mistake": far}


# -- metrics ----------------------------------------------------------------------------------


def _ratio(num: float, den: float) -> float | None:
    return None if den <= 0 else round(num / den, 6)


def area_metrics(
    estimate: BaseGeometry,
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
    seen: BaseGeometry,
) -> dict[str, Any]:
    """Precision inside the boundary; recall, IoU and F1 within the seen area (see module doc)."""
    est_b = estimate if boundary is None else estimate.intersection(boundary)
    seen_b = seen if boundary is None else seen.intersection(boundary)
    area = est_b.area
    tp = est_b.intersection(reference).area if area > 0 else 0.0
    ref_s = reference.intersection(seen_b)
    est_s = est_b.intersection(seen_b) if area > 0 else EMPTY
    tp_s = est_s.intersection(reference).area if not est_s.is_empty else 0.0
    ref_area = ref_s.area
    out: dict[str, Any] = {
        "precision": _ratio(tp, area),
        "recall": _ratio(tp_s, ref_area),
        "iou": _ratio(tp_s, est_s.area + ref_area - tp_s),
        "f1": _ratio(2 * tp_s, est_s.area + ref_area),
        "area_km2": round(area / 1e6, 6),
        "true_positive_km2": round(tp / 1e6, 6),
        "false_positive_km2": round((area - tp) / 1e6, 6),
        "reference_seen_km2": round(ref_area / 1e6, 6),
        "false_negative_km2": round((ref_area - tp_s) / 1e6, 6),
    }
    reasons = []
    if area <= 0:
        reasons.append("empty estimate inside the boundary: precision undefined")
    if ref_area <= 0:
        reasons.append(
            "the reference does not overlap the area the used photos see: recall undefined"
        )
    if reasons:
        out["reason"] = "; ".join(reasons)
    return out


def point_metrics(
    damage_points: list[BaseGeometry],
    other_points: list[BaseGeometry],
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
) -> dict[str, Any]:
    """Estimate (a): photos as units, GPS point inside the reference or not."""

    def inside(points: list[BaseGeometry], region: BaseGeometry) -> np.ndarray:
        if not points:
            return np.zeros(0, dtype=bool)
        return np.asarray(shapely.intersects(region, np.array(points, dtype=object)), dtype=bool)

    if boundary is not None:
        damage_points = [
            p for p, ok in zip(damage_points, inside(damage_points, boundary), strict=True) if ok
        ]
        other_points = [
            p for p, ok in zip(other_points, inside(other_points, boundary), strict=True) if ok
        ]
    tp = int(inside(damage_points, reference).sum())
    fp = len(damage_points) - tp
    fn = int(inside(other_points, reference).sum())
    out: dict[str, Any] = {
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "iou": _ratio(tp, tp + fp + fn),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn),
        "points": len(damage_points),
        "true_positive": tp,
        "false_positive": fp,
        "false_negative": fn,
    }
    if not damage_points:
        out["reason"] = "no damage photo with a GPS point inside the boundary: precision undefined"
    return out


# -- reading the run's outputs -------------------------------------------------------------------


def _layer(work: WorkDir, name: str, frame: LocalFrame | None = None) -> VectorData:
    """A GPKG layer, reprojected to the run's local ``frame`` when written in another CRS
    (``localize.crs``): metrics and areas are always computed in the UTM frame."""
    if not work.gpkg.exists():
        raise InputError(f"{work.gpkg} not found: run 'damagemap run' (localize) before evaluating")
    data = read_vector(work.gpkg, layer=name, what=f"layer {name} of")
    if frame is not None and data.crs is not None and not data.crs.equals(frame.crs):
        data.geometries = [
            None if g is None else transform_geometry(g, data.crs, frame.crs)
            for g in data.geometries
        ]
        data.crs = frame.crs
    return data


def _run_frame(work: WorkDir, gpkg_crs: Any) -> LocalFrame:
    """The local UTM frame the run computed in (report.json), else the GPKG's CRS."""
    recorded = None
    if work.report_json.exists():
        with contextlib.suppress(InputError):
            report = work.read_json(work.report_json)
            loc = report.get("localize") if isinstance(report, dict) else None
            recorded = loc.get("local_crs") if isinstance(loc, dict) else None
    if isinstance(recorded, str) and recorded.upper().startswith("EPSG:"):
        with contextlib.suppress(ValueError):
            return LocalFrame(int(recorded[5:]))
    epsg = gpkg_crs.to_epsg()
    if epsg is None:
        raise InputError(f"{work.gpkg}: local CRS is not an EPSG code; rerun localize")
    return LocalFrame(epsg)


def _union(geoms: list[BaseGeometry | None]) -> BaseGeometry:
    parts = [g for g in geoms if g is not None and not g.is_empty]
    return shapely.union_all(parts) if parts else EMPTY


def _regions_at_least(data: VectorData, k: int) -> BaseGeometry:
    votes = data.columns.get("votes", [1] * len(data.geometries))
    return _union(
        [g for g, v in zip(data.geometries, votes, strict=True) if v is not None and v >= k]
    )


# -- the stage ----------------------------------------------------------------------------


def evaluate(
    work: WorkDir, reference: Path | str, boundary: Path | str | None, settings: EvaluateSettings
) -> dict[str, Any]:
    """Score the run in ``work`` against ``reference`` (inside ``boundary``); write the outputs."""
    start = time.perf_counter()
    photos_layer = _layer(work, "photos")
    if photos_layer.crs is None:
        raise InputError(f"{work.gpkg} has no CRS; rerun localize")
    frame = _run_frame(work, photos_layer.crs)
    photos_layer = _layer(work, "photos", frame)

    ref = load_extent(reference, frame, "reference")
    bnd = load_extent(boundary, frame, "boundary") if boundary is not None else None
    b_geom = bnd.geometry if bnd is not None else None

    footprints = _layer(work, "footprints", frame)
    statuses = footprints.columns.get("status", [])
    seen = _union([g for g, s in zip(footprints.geometries, statuses, strict=True) if s == "used"])
    cam_layer = _layer(work, "damage", frame)
    fp_layer = _layer(work, "damage_footprints", frame)
    cam = _regions_at_least(cam_layer, 1)
    fps = _regions_at_least(fp_layer, 1)

    # The reference only matters near the photos: clip it once (the real EBR layer has ~98,000
    # vertices and every metric intersects it).
    extent = shapely.union_all(
        [g for g in (seen, cam, fps, _candidate_extent(footprints)) if not g.is_empty]
    )
    if extent.is_empty:
        ref_near = ref.geometry
    else:
        x0, y0, x1, y1 = extent.bounds
        ref_near = _polygonal(shapely.clip_by_rect(ref.geometry, x0 - 1, y0 - 1, x1 + 1, y1 + 1))

    points = _layer(work, "damage_points", frame)
    is_damage = photos_layer.columns.get("is_damage", [])
    status = photos_layer.columns.get("status", [])
    others = [
        g
        for g, d, s in zip(photos_layer.geometries, is_damage, status, strict=True)
        if g is not None
        and s == "ok"
        and d is not None
        and not (isinstance(d, float) and math.isnan(d))
        and int(d) == 0
    ]
    damage_pts = [g for g in points.geometries if g is not None]
    # GPS points are camera positions, possibly far from what the photos see: use the whole
    # reference for them, not the clipped one.
    gps = point_metrics(damage_pts, others, ref.geometry, b_geom)
    geo_flags = points.columns.get("georeferenced", [0] * len(damage_pts))
    gps["precision_georeferenced"] = point_metrics(
        [g for g, f in zip(points.geometries, geo_flags, strict=True) if g is not None and f],
        [],
        ref.geometry,
        b_geom,
    )["precision"]

    result: dict[str, Any] = {
        "gps": gps,
        "footprints": area_metrics(fps, ref_near, b_geom, seen),
        "cam": area_metrics(cam, ref_near, b_geom, seen),
    }
    for est, layer in (("footprints", fp_layer), ("cam", cam_layer)):
        result[est]["votes"] = {
            str(k): area_metrics(_regions_at_least(layer, k), ref_near, b_geom, seen)
            for k in sorted(set(settings.votes_levels))
        }
    result["grid"] = sensitivity_grid(work, ref_near, b_geom, settings)
    precisions = [result[k]["precision"] for k in ("cam", "footprints", "gps")]
    result["paper_order_holds"] = (
        None
        if any(p is None for p in precisions)
        else bool(precisions[0] > precisions[1] > precisions[2])
    )
    result["reference"] = ref.describe()
    result["reference"].update(
        reference_distance_check(ref, photos_layer, footprints, settings.far_reference_km)
    )
    result["reference"]["area_seen_km2"] = _km2(
        ref_near.intersection(seen if b_geom is None else seen.intersection(b_geom))
    )
    result["boundary"] = bnd.describe() if bnd is not None else None
    result["seen_km2"] = _km2(seen if b_geom is None else seen.intersection(b_geom))
    result["local_crs"] = frame.crs_name
    result["settings"] = {
        "grid_area_km2": list(settings.grid_area_km2),
        "grid_aspect": list(settings.grid_aspect),
        "votes_levels": sorted(set(settings.votes_levels)),
    }
    figure = closeup_figure(work, fps, cam, ref.geometry, b_geom, result)
    result["figure"] = figure.relative_to(work.root).as_posix() if figure is not None else None

    work.write_json(work.evaluation_json, result)
    work.write_text(work.evaluation_md, evaluation_markdown(result))
    summary = {
        "gps_precision": gps["precision"],
        "footprints_precision": result["footprints"]["precision"],
        "cam_precision": result["cam"]["precision"],
        "footprints_recall": result["footprints"]["recall"],
        "cam_recall": result["cam"]["recall"],
        "cam_iou": result["cam"]["iou"],
        "paper_order_holds": result["paper_order_holds"],
    }
    write_report_json(
        work, evaluation_summary=summary, evaluate_seconds=time.perf_counter() - start
    )
    log.info(
        "evaluate: precision GPS %s, footprints %s, CAM %s",
        _pct(gps["precision"]),
        _pct(result["footprints"]["precision"]),
        _pct(result["cam"]["precision"]),
    )
    return summary


def _candidate_extent(footprints: VectorData) -> BaseGeometry:
    statuses = footprints.columns.get("status", [])
    return _union(
        [g for g, s in zip(footprints.geometries, statuses, strict=True) if s in GRID_STATUSES]
    )


def sensitivity_grid(
    work: WorkDir,
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
    settings: EvaluateSettings,
) -> dict[str, Any]:
    """Precision (and recall, area) of (b) and (c) for every gamma_area x gamma_aspect cell."""
    inputs = load_inputs(work)
    candidates = [
        p
        for p in inputs.photos
        if p.footprint_status in GRID_STATUSES
        and p.footprint is not None
        and p.homography is not None
        and p.area_km2 is not None
        and p.aspect_ratio is not None
    ]
    # Project as the run did (localize.clip_to_footprint, recorded in report.json).
    clip = True
    if work.report_json.exists():
        recorded = work.read_json(work.report_json).get("localize", {})
        clip = bool(recorded.get("clip_to_footprint", True)) if isinstance(recorded, dict) else True
    cam_by_photo = {
        p.image: project_cam_damage(p, clip)
        for p in track([p for p in candidates if p.damage], desc="evaluate grid")
    }
    areas = sorted(set(settings.grid_area_km2))
    aspects = sorted(set(settings.grid_aspect))
    cells: list[dict[str, Any]] = []
    table: dict[str, list[list[float | None]]] = {"footprints": [], "cam": []}
    for r in aspects:
        row: dict[str, list[float | None]] = {"footprints": [], "cam": []}
        for a in areas:
            chosen = [p for p in candidates if p.area_km2 <= a and p.aspect_ratio <= r]  # type: ignore[operator]
            damage = [p for p in chosen if p.damage]
            seen = _union([p.footprint for p in chosen])
            fp_m = area_metrics(_union([p.footprint for p in damage]), reference, boundary, seen)
            cam_m = area_metrics(
                _union([cam_by_photo[p.image] for p in damage]), reference, boundary, seen
            )
            cells.append(
                {
                    "max_area_km2": a,
                    "max_aspect": r,
                    "photos": len(chosen),
                    "damage_photos": len(damage),
                    "footprints": {k: fp_m[k] for k in ("precision", "recall", "area_km2")},
                    "cam": {k: cam_m[k] for k in ("precision", "recall", "area_km2")},
                }
            )
            row["footprints"].append(fp_m["precision"])
            row["cam"].append(cam_m["precision"])
        table["footprints"].append(row["footprints"])
        table["cam"].append(row["cam"])
    return {
        "max_area_km2": areas,
        "max_aspect": aspects,
        "precision": table,  # rows: max_aspect, columns: max_area_km2 (as the paper's tables)
        "cells": cells,
    }


# -- outputs --------------------------------------------------------------------------------------


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}%"


def evaluation_markdown(result: dict[str, Any]) -> str:
    """``evaluation.md``: the three estimates side by side, the vote levels and the gamma grid."""
    gps, fps, cam = result["gps"], result["footprints"], result["cam"]
    lines = [
        "# Evaluation",
        "",
        f"Reference: `{result['reference']['path']}` ({result['reference']['crs']}, "
        f"{result['reference']['area_km2']:.3f} km2; {result['reference']['empty_records']} empty records, "
        f"{result['reference']['repaired']} repaired)."
        + (
            f" Boundary: `{result['boundary']['path']}`."
            if result["boundary"]
            else " No boundary (all estimates count)."
        ),
        f"Area the used photos see: {result['seen_km2']:.3f} km2, of which {result['reference']['area_seen_km2']:.3f} km2 is in the reference.",
        "",
        "| estimate | precision | recall | IoU | F1 | size |",
        "|---|---:|---:|---:|---:|---:|",
        f"| (a) GPS points | {_pct(gps['precision'])} | {_pct(gps['recall'])} | {_pct(gps['iou'])} | {_pct(gps['f1'])} | {gps['points']} points |",
        f"| (b) footprints (SfM + classification) | {_pct(fps['precision'])} | {_pct(fps['recall'])} | {_pct(fps['iou'])} | {_pct(fps['f1'])} | {fps['area_km2']:.3f} km2 |",
        f"| (c) SfM + CAM | {_pct(cam['precision'])} | {_pct(cam['recall'])} | {_pct(cam['iou'])} | {_pct(cam['f1'])} | {cam['area_km2']:.3f} km2 |",
        "",
        "Precision as in the paper (inside the boundary); recall, IoU and F1 within the area the "
        "used photos see. For GPS, photos are the units (FN = no-damage photo inside the reference).",
    ]
    order = result.get("paper_order_holds")
    lines += [
        "",
        f"Paper's order (CAM > footprints > GPS precision): {'holds' if order else ('undefined' if order is None else 'does NOT hold')}.",
    ]
    levels = sorted({k for est in (fps, cam) for k in est.get("votes", {})}, key=int)
    if levels:
        lines += [
            "",
            "## Regions seen as damage by at least k photos",
            "",
            "| k | estimate | precision | recall | IoU | area |",
            "|---:|---|---:|---:|---:|---:|",
        ]
        for k in levels:
            for name, est in (("footprints", fps), ("CAM", cam)):
                m = est["votes"][k]
                lines.append(
                    f"| {k} | {name} | {_pct(m['precision'])} | {_pct(m['recall'])} | {_pct(m['iou'])} | {m['area_km2']:.3f} km2 |"
                )
    grid = result["grid"]
    for key, title in (("footprints", "SfM + binary classification"), ("cam", "SfM + CAM")):
        lines += [
            "",
            f"## Precision grid: {title}",
            "",
            "rows: max aspect ratio (gamma_aspect); columns: max footprint area (gamma_area, km2)",
            "",
        ]
        lines.append(
            "| aspect \\ area | " + " | ".join(f"{a:g}" for a in grid["max_area_km2"]) + " |"
        )
        lines.append("|---|" + "---:|" * len(grid["max_area_km2"]))
        for r, row in zip(grid["max_aspect"], grid["precision"][key], strict=True):
            lines.append(f"| {r:g} | " + " | ".join(_pct(v) for v in row) + " |")
    if result.get("figure"):
        lines += ["", f"![close-up of true and false positives]({result['figure']})"]
    return "\n".join(lines) + "\n"


def _draw(ax: Any, geom: BaseGeometry, **kwargs: Any) -> None:
    """Fill a (multi)polygon with holes on a matplotlib axis (coordinates in km)."""
    from matplotlib.patches import PathPatch
    from matplotlib.path import Path as MplPath

    for poly in shapely.get_parts(_polygonal(geom)):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        rings = [np.asarray(poly.exterior.coords)] + [np.asarray(r.coords) for r in poly.interiors]
        verts = np.concatenate(rings) / 1000.0
        codes = np.concatenate(
            [
                [MplPath.MOVETO] + [MplPath.LINETO] * (len(r) - 2) + [MplPath.CLOSEPOLY]
                for r in rings
            ]
        )
        ax.add_patch(PathPatch(MplPath(verts, codes), **kwargs))


def closeup_figure(
    work: WorkDir,
    footprints: BaseGeometry,
    cam: BaseGeometry,
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
    result: dict[str, Any],
) -> Path | None:
    """``figures/closeup.png``: true (dark blue) and false (red) positives of (b) and (c)."""
    if footprints.is_empty and cam.is_empty:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    extent = footprints if not footprints.is_empty else cam
    x0, y0, x1, y1 = extent.bounds
    size = max(x1 - x0, y1 - y0)
    if size > 6000:
        # A parish-wide run: zoom on the largest CAM region, as the paper's close-up does.
        parts = list(shapely.get_parts(cam if not cam.is_empty else footprints))
        centre = max(parts, key=lambda g: g.area).centroid
        x0, y0, x1, y1 = centre.x - 2000, centre.y - 2000, centre.x + 2000, centre.y + 2000
    pad = 0.05 * max(x1 - x0, y1 - y0, 1.0)
    x0, y0, x1, y1 = x0 - pad, y0 - pad, x1 + pad, y1 + pad

    def clip(g: BaseGeometry) -> BaseGeometry:
        return _polygonal(shapely.clip_by_rect(g, x0, y0, x1, y1))

    ref_c = clip(reference)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5), constrained_layout=True)
    for ax, (name, key, est) in zip(
        axes,
        (
            ("Image footprints (SfM + classification)", "footprints", footprints),
            ("SfM + CAM", "cam", cam),
        ),
        strict=True,
    ):
        est_c = clip(est if boundary is None else est.intersection(boundary))
        _draw(ax, ref_c, facecolor="#d9d9d9", edgecolor="#8c8c8c", linewidth=0.5)
        _draw(ax, est_c.intersection(ref_c), facecolor="#08306b", edgecolor="none")
        _draw(ax, est_c.difference(ref_c), facecolor="#d7301f", edgecolor="none")
        if boundary is not None:
            _draw(
                ax,
                clip(boundary),
                facecolor="none",
                edgecolor="black",
                linewidth=0.8,
                linestyle="--",
            )
        ax.set_xlim(x0 / 1000, x1 / 1000)
        ax.set_ylim(y0 / 1000, y1 / 1000)
        ax.set_aspect("equal")
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.set_title(f"{name}\nprecision {_pct(result[key]['precision'])}", fontsize=10)
        ax.set_xlabel(f"easting (km, {result['local_crs']})")
        ax.set_ylabel("northing (km)")
    axes[1].legend(
        handles=[
            Patch(facecolor="#08306b", label="true positive (in reference)"),
            Patch(facecolor="#d7301f", label="false positive"),
            Patch(facecolor="#d9d9d9", edgecolor="#8c8c8c", label="reference extent"),
        ],
        loc="lower right",
        fontsize=8,
    )
    target = work.figures_dir / "closeup.png"
    with work.atomic_path(target) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return target
