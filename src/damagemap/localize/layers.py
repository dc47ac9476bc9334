"""Localize, step 4: publish the three estimates as GeoJSON (WGS84) and GIS layers.

The GeoJSON files carry the regions in WGS84; the GeoPackage (and optional FileGDB) holds
the same regions in the run's UTM zone or ``localize.crs``, plus the ``photos`` and
``footprints`` layers and one dissolved layer per ``localize.votes_levels`` level.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError
from shapely.geometry import Point
from shapely.geometry.base import BaseGeometry

from damagemap.config import LocalizeSettings
from damagemap.errors import ConfigError
from damagemap.geo import (
    LocalFrame,
    feature,
    geojson_feature,
    geometries_to_geojson,
    write_geojson,
)
from damagemap.gis import Layer
from damagemap.localize.inputs import PhotoInput
from damagemap.localize.votes import Region, dissolve_levels
from damagemap.polygons import repair
from damagemap.progress import log
from damagemap.statuses import STATUS_OK
from damagemap.workdir import WorkDir

#: Column types of the region layers (used for the schema of an empty layer).
REGION_DTYPES = {
    "region": "int32",
    "votes": "int32",
    "seen": "int32",
    "agreement": "float64",
    "images": "object",
    "probabilities": "object",
    "max_probability": "float64",
    "mean_probability": "float64",
    "area_m2": "float64",
    "area_ha": "float64",
    "area_acres": "float64",
    "area_km2": "float64",
}
POINT_COLUMNS = ("image", "probability", "georeferenced", "footprint_status")

#: Square metres per hectare and per international acre (4046.8564224 m2).
M2_PER_HA = 10_000.0
M2_PER_ACRE = 4046.8564224

#: What estimate (c)'s polygons are, per detector method (``detections.json`` ``model.method``).
_POLYGONS_OF = {"cam": "CAM damage polygons", "segment": "segmentation mask polygons"}


def layer_descriptions(model: dict[str, Any], label: str) -> dict[str, str]:
    """``gpkg_contents.description`` of each layer (and its style's), for the detector in
    ``model`` whose estimate (c) is called ``label``."""
    polygons = _POLYGONS_OF.get(str(model.get("method")), "detected damage polygons")
    return {
        "photos": "One point per photo at its GPS position: ingest and georeference status, "
        "damage probability and decision, CAM area on the ground",
        "footprints": "Ground footprint of every registered photo with its filter status "
        "(used, low_inliers, horizon, too_large, too_elongated)",
        "damage": f"Estimate (c) {label}: {polygons} mapped through the homographies, "
        "partitioned into regions with votes (damage photos covering it) and seen (used photos)",
        "damage_footprints": "Estimate (b) SfM + binary classification: footprints of the used "
        "damage photos, partitioned into regions with votes and seen",
        "damage_points": "Estimate (a): GPS points of the photos classified as damage",
    }


def area_fields(area_m2: float) -> dict[str, float]:
    """``area_m2``, ``area_ha``, ``area_acres`` and ``area_km2`` (kept for compatibility)."""
    return {
        "area_m2": round(area_m2, 2),
        "area_ha": round(area_m2 / M2_PER_HA, 6),
        "area_acres": round(area_m2 / M2_PER_ACRE, 6),
        "area_km2": round(area_m2 / 1e6, 8),
    }


@dataclass
class RegionEstimate:
    """Estimate (b) or (c): its regions and their published properties."""

    regions: list[Region]
    properties: list[dict[str, Any]]
    layer: Layer
    #: The regions' WGS84 GeoJSON geometries (:func:`publish`), when already converted.
    geojson: list[dict[str, Any] | None] | None = None


def region_estimate(
    name: str,
    regions: list[Region],
    photos: Sequence[PhotoInput],
    geojson: list[dict[str, Any] | None] | None = None,
) -> RegionEstimate:
    """The regions' properties (provenance, votes, areas) and their GIS layer ``name``
    (``geojson``: their GeoJSON geometries from :func:`publish`, reused when writing)."""
    # Each photo's probability rounded once, not once per region it is a source of.
    rounded = [None if p.probability is None else round(p.probability, 4) for p in photos]
    props = [_region_properties(r, photos, i + 1, rounded) for i, r in enumerate(regions)]
    columns = {key: [p[key] for p in props] for key in REGION_DTYPES}
    layer = Layer(name, "MultiPolygon", [r.geometry for r in regions], columns, REGION_DTYPES)
    return RegionEstimate(regions, props, layer, geojson)


def _region_properties(
    region: Region, photos: Sequence[PhotoInput], rid: int, rounded: Sequence[float | None]
) -> dict[str, Any]:
    probs = [photos[i].probability for i in region.sources]
    known = [p for p in probs if p is not None]
    seen = max(region.seen, len(region.sources))
    return {
        "region": rid,
        "votes": len(region.sources),
        "seen": seen,
        "agreement": round(len(region.sources) / seen, 4),
        "images": [photos[i].image for i in region.sources],
        "probabilities": [rounded[i] for i in region.sources],
        "max_probability": round(max(known), 4) if known else None,
        "mean_probability": round(sum(known) / len(known), 4) if known else None,
        **area_fields(float(region.geometry.area)),
    }


@dataclass
class PointEstimate:
    """Estimate (a): the GPS points of the damage photos."""

    photos: list[PhotoInput]
    properties: list[dict[str, Any]]
    wgs84: list[BaseGeometry]
    local: list[BaseGeometry]


def point_estimate(photos: Sequence[PhotoInput], frame: LocalFrame) -> PointEstimate:
    """GPS points of every located photo classified as damage (georeferenced or not, as in
    the paper's baseline); ``georeferenced`` says which ones (b) and (c) also use."""
    chosen = [
        p
        for p in photos
        if p.damage and p.ingest_status == STATUS_OK and p.lon is not None and p.lat is not None
    ]
    props = [
        {
            "image": p.image,
            "probability": None if p.probability is None else round(p.probability, 4),
            "georeferenced": p.used,
            "footprint_status": p.footprint_status,
        }
        for p in chosen
    ]
    wgs = [Point(p.lon, p.lat) for p in chosen]
    return PointEstimate(chosen, props, wgs, [frame.geometry_to_local(g) for g in wgs])


def publish(
    regions: list[Region], frame: LocalFrame
) -> tuple[list[Region], list[dict[str, Any] | None]]:
    """The regions whose WGS84 GeoJSON geometry is not null (never publish an empty feature),
    and their GeoJSON geometries (converted once: the GeoJSON writer reuses them through
    :func:`region_estimate`)."""
    kept: list[Region] = []
    geojson: list[dict[str, Any] | None] = []
    converted = geometries_to_geojson(frame.geometries_to_wgs84([r.geometry for r in regions]))
    for r, gj in zip(regions, converted, strict=True):
        if gj is None:
            log.warning(
                "localize: dropping a region of %.3g m2 that vanishes at GeoJSON precision",
                r.geometry.area,
            )
            continue
        kept.append(r)
        geojson.append(gj)
    return kept, geojson


def write_estimates_geojson(
    work: WorkDir,
    frame: LocalFrame,
    settings: LocalizeSettings,
    cam: RegionEstimate,
    footprints: RegionEstimate,
    points: PointEstimate,
) -> None:
    """``damage.geojson``, ``damage_footprints.geojson`` and ``damage_points.geojson`` (WGS84)."""
    extra = {
        "local_crs": frame.crs_name,
        "votes_levels": list(settings.votes_levels),
        "min_region_area_m2": settings.min_region_area_m2,
    }
    for path, est, name in (
        (work.damage_geojson, cam, "sfm+cam"),
        (work.damage_footprints_geojson, footprints, "sfm+footprints"),
    ):
        geojson = est.geojson
        if geojson is None:
            geojson = geometries_to_geojson(
                frame.geometries_to_wgs84([r.geometry for r in est.regions])
            )
        feats = [geojson_feature(g, pr) for g, pr in zip(geojson, est.properties, strict=True)]
        write_geojson(path, feats, {**extra, "estimate": name})
    write_geojson(
        work.damage_points_geojson,
        [feature(g, pr) for g, pr in zip(points.wgs84, points.properties, strict=True)],
        {"local_crs": frame.crs_name, "estimate": "gps"},
    )


def gis_layers(
    photos: Sequence[PhotoInput],
    frame: LocalFrame,
    out_crs: CRS,
    descriptions: dict[str, str],
    estimates: tuple[RegionEstimate, RegionEstimate, PointEstimate],
    cam_by_photo: dict[int, BaseGeometry],
    levels: Sequence[int],
    dissolved_m2: dict[tuple[str, int], float] | None = None,
) -> tuple[list[Layer], dict[str, dict[str, float]]]:
    """Every GPKG layer, reprojected to ``out_crs``, and the area of each votes level (km2).

    ``dissolved_m2``, when given, receives the unrounded area (m2) of each dissolved level
    by ``(estimate, k)`` (so the summary need not dissolve the regions again)."""
    cam, footprints, points = estimates
    layers = [
        photos_layer(photos, frame, cam_by_photo),
        footprints_layer(photos),
        cam.layer,
        footprints.layer,
        Layer(
            "damage_points",
            "Point",
            list(points.local),
            {k: [pr[k] for pr in points.properties] for k in POINT_COLUMNS},
        ),
    ]
    vote_layers, vote_areas = votes_layers(
        cam.regions, footprints.regions, levels, descriptions, dissolved_m2
    )
    layers += vote_layers
    to_out = reprojector(frame, out_crs)
    for layer in layers:
        layer.description = layer.description or descriptions.get(layer.name, "")
        layer.geometries = [None if g is None else to_out(g) for g in layer.geometries]
    return layers, vote_areas


def votes_layers(
    cam_regions: Sequence[Region],
    fp_regions: Sequence[Region],
    levels: Sequence[int],
    descriptions: dict[str, str],
    dissolved_m2: dict[tuple[str, int], float] | None = None,
) -> tuple[list[Layer], dict[str, dict[str, float]]]:
    """``damage_votes_ge_K`` and ``damage_footprints_votes_ge_K``: each level dissolved."""
    layers: list[Layer] = []
    vote_areas: dict[str, dict[str, float]] = {"cam": {}, "footprints": {}}
    by_level = {
        "cam": dissolve_levels(cam_regions, levels),
        "footprints": dissolve_levels(fp_regions, levels),
    }
    for k in sorted(set(levels)):
        for est, prefix in (("cam", "damage"), ("footprints", "damage_footprints")):
            dissolved = by_level[est][k]
            if dissolved_m2 is not None:
                dissolved_m2[(est, k)] = float(dissolved.area)
            vote_areas[est][str(k)] = round(dissolved.area / 1e6, 6)
            present = not dissolved.is_empty
            areas = area_fields(float(dissolved.area))
            layers.append(
                Layer(
                    f"{prefix}_votes_ge_{k}",
                    "MultiPolygon",
                    [dissolved] if present else [],
                    {
                        "votes_min": [k] if present else [],
                        **{name: [value] if present else [] for name, value in areas.items()},
                    },
                    {"votes_min": "int32", **dict.fromkeys(area_fields(0.0), "float64")},
                    description=(
                        f"{descriptions[prefix].split(':')[0]}: the ground at least {k}"
                        f" damage photo(s) agree on (votes >= {k}), dissolved into one feature"
                    ),
                )
            )
    return layers, vote_areas


def photos_layer(
    photos: Sequence[PhotoInput], frame: LocalFrame, cam: dict[int, BaseGeometry]
) -> Layer:
    """The GPKG ``photos`` layer: one record per photo file ingest listed, usable or not.

    Every ingest status but ``ignored`` has a record (``status`` says which; a point only for
    ``ok`` photos, else a null geometry), so the layer lists the same photos as the report's
    counts. Entries ingest ``ignored`` (not photos: other extensions, hidden files, folders
    not searched) are not written: the layer's contract is one record per photo, and they
    stay listed with their reason in ``images.geojson`` (counted in ``report.json`` as
    ``counts.ingest.ignored``). ``photos`` here comes from
    :func:`damagemap.localize.inputs.load_inputs`, which leaves them out.
    """
    geoms: list[BaseGeometry | None] = []
    cols: dict[str, list[Any]] = {
        k: []
        for k in (
            "image",
            "status",
            "footprint_status",
            "used",
            "probability",
            "is_damage",
            "n_polygons",
            "cam_area_m2",
            "cam_area_km2",
            "problems",
        )
    }
    for p in photos:
        located = p.lon is not None and p.lat is not None and p.ingest_status == STATUS_OK
        geoms.append(frame.geometry_to_local(Point(p.lon, p.lat)) if located else None)
        cols["image"].append(p.image)
        cols["status"].append(p.ingest_status)
        cols["footprint_status"].append(p.footprint_status or p.sfm_status)
        cols["used"].append(p.used)
        cols["probability"].append(p.probability)
        cols["is_damage"].append(p.is_damage)
        cols["n_polygons"].append(len(p.pixel_polygons))
        g = cam.get(id(p))
        cols["cam_area_m2"].append(None if g is None else round(g.area, 2))
        cols["cam_area_km2"].append(None if g is None else round(g.area / 1e6, 6))
        cols["problems"].append("; ".join(p.problems) or None)
    return Layer("photos", "Point", geoms, cols)


def footprints_layer(photos: Sequence[PhotoInput]) -> Layer:
    """The GPKG ``footprints`` layer: every registered photo's footprint and filter status."""
    listed = [p for p in photos if p.footprint_status is not None]

    def area(p: PhotoInput, unit: float, digits: int) -> float | None:
        return None if p.footprint is None else round(p.footprint.area / unit, digits)

    return Layer(
        "footprints",
        "MultiPolygon",
        [p.footprint for p in listed],
        {
            "image": [p.image for p in listed],
            "status": [p.footprint_status for p in listed],
            "area_m2": [area(p, 1.0, 2) for p in listed],
            "area_ha": [area(p, M2_PER_HA, 6) for p in listed],
            "area_acres": [area(p, M2_PER_ACRE, 6) for p in listed],
            "area_km2": [p.area_km2 for p in listed],
            "aspect_ratio": [p.aspect_ratio for p in listed],
            "inlier_ratio": [p.inlier_ratio for p in listed],
            "is_damage": [p.is_damage for p in listed],
            "probability": [p.probability for p in listed],
        },
    )


def output_crs(settings: LocalizeSettings, frame: LocalFrame) -> CRS:
    """The CRS of the GIS outputs: ``localize.crs`` or the run's UTM zone."""
    if settings.crs is None:
        return frame.crs
    try:
        return CRS.from_user_input(settings.crs)
    except CRSError:
        raise ConfigError(f"localize.crs: unknown CRS {settings.crs!r}") from None


def crs_label(crs: CRS) -> str:
    """``AUTHORITY:CODE`` of ``crs`` (its PROJ string when it has none)."""
    code = crs.to_authority()
    return f"{code[0]}:{code[1]}" if code else crs.to_string()


def reprojector(frame: LocalFrame, target: CRS) -> Callable[[BaseGeometry], BaseGeometry]:
    """A function taking local-frame geometries to ``target`` (identity for the frame itself)."""
    if target.equals(frame.crs):
        return lambda g: g
    tr = Transformer.from_crs(frame.crs, target, always_xy=True)

    def fn(geom: BaseGeometry) -> BaseGeometry:
        out = shapely.transform(geom, lambda xy: np.column_stack(tr.transform(xy[:, 0], xy[:, 1])))
        return out if out.is_valid else repair(out)

    return fn
