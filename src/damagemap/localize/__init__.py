"""Localize: damage polygons from pixel space to the ground, merged into three estimates.

Reads ``images.geojson`` (ingest), ``footprints.geojson`` (georeference: per-photo status,
footprint and pixel -> local homography) and ``detections.json`` (detect or any other
detector), and writes the paper's three estimates:

(a) **GPS** (``damage_points.geojson``): the GPS points of photos classified as damage;
(b) **footprints** (``damage_footprints.geojson``): the whole footprints of the *used*
    photos classified as damage (SfM + binary classification);
(c) **SfM + detector** (``damage.geojson``; "SfM + segment", "SfM + CAM" or "SfM +
    detections" after the detector, :func:`estimate_c_label`): the damage polygons of those
    photos mapped through their homographies and clipped to their footprints (with a DEM
    run: ray-cast onto the DEM through each photo's stored camera, :func:`project_dem`).

Overlapping photos are evidence. (b) and (c) are written as a partition of their union
(all polygon and footprint boundaries noded together): every region carries ``votes``
(how many damage photos cover it), ``seen`` (how many used photos see it), ``agreement``
(votes / seen) and its provenance (``images``, ``probabilities``). ``votes >= k`` selects the
regions that at least k photos call damage; the GeoPackage also holds those selections
dissolved, one layer per level in ``localize.votes_levels``.

Everything is computed in the run's local UTM frame (the ``crs`` of the footprints) and
published in WGS84 (GeoJSON) and in that UTM CRS (GeoPackage, optional FileGDB).

The steps, one module each: :mod:`.inputs` (join the three files), :mod:`.project`
(polygons to the ground), :mod:`.votes` (the partition and its votes; :mod:`.cells`: cell
by cell on a wide flight), :mod:`.layers`
(GeoJSON and GIS layers), :mod:`.summary` (the stage summary and ``report.json``).
"""

from __future__ import annotations

from typing import Any

from damagemap.config import LocalizeSettings
from damagemap.gis import write_layers
from damagemap.localize.cells import CellMapper, partition_in_cells, serial_cells
from damagemap.localize.inputs import (
    ESTIMATE_C_LABELS,
    GRID_STATUSES,
    IMPORTED_DETECTIONS_LABEL,
    STATUS_USED,
    LocalizeInputs,
    PhotoInput,
    estimate_c_label,
    load_inputs,
    local_frame_for,
)
from damagemap.localize.layers import (
    M2_PER_ACRE,
    M2_PER_HA,
    REGION_DTYPES,
    area_fields,
    gis_layers,
    layer_descriptions,
    output_crs,
    point_estimate,
    publish,
    region_estimate,
    write_estimates_geojson,
)
from damagemap.localize.project import (
    project_cam_damage,
    project_dem,
    project_footprint_damage,
    project_homography,
    visible_region,
)
from damagemap.localize.summary import localize_summary, record_stage, write_report_json
from damagemap.localize.votes import (
    GRID_SIZE_M,
    MIN_REGION_AREA_M2,
    Region,
    clean_pieces,
    dissolve_votes,
    partition,
)
from damagemap.polygons import EMPTY, repair
from damagemap.progress import log, track
from damagemap.workdir import WorkDir

__all__ = [
    "EMPTY",
    "ESTIMATE_C_LABELS",
    "GRID_SIZE_M",
    "GRID_STATUSES",
    "IMPORTED_DETECTIONS_LABEL",
    "M2_PER_ACRE",
    "M2_PER_HA",
    "MIN_REGION_AREA_M2",
    "REGION_DTYPES",
    "STATUS_USED",
    "LocalizeInputs",
    "PhotoInput",
    "Region",
    "area_fields",
    "clean_pieces",
    "dissolve_votes",
    "estimate_c_label",
    "load_inputs",
    "local_frame_for",
    "localize",
    "output_crs",
    "partition",
    "project_cam_damage",
    "project_dem",
    "project_footprint_damage",
    "project_homography",
    "record_stage",
    "repair",
    "visible_region",
    "write_report_json",
]


def localize(
    work: WorkDir, settings: LocalizeSettings, map_cells: CellMapper = serial_cells
) -> dict[str, Any]:
    """Build the three estimates and write every output; returns the stage summary.

    ``map_cells`` runs the partition's cells (default: one after the other, here; the Dask
    driver passes one that runs them as tasks): the same outputs either way."""
    # 1. One record per photo: ingest + georeference + detect, joined by image name.
    inputs = load_inputs(work, settings)
    frame, photos = inputs.frame, inputs.photos
    used = [p for p in photos if p.used]
    used_damage = [p for p in used if p.damage]
    _warn_if_empty(used, used_damage)

    # 2. Each used damage photo on the ground: its damage polygons (c) and its footprint (b).
    cam_geoms = [
        project_cam_damage(p, settings)
        for p in track(used_damage, desc="localize", total=len(used_damage))
    ]
    fp_geoms = [project_footprint_damage(p) for p in used_damage]
    context = [p.footprint for p in used if p.footprint is not None]

    # 3. The partition of each estimate into regions with votes (and seen by the used photos).
    #    Cell by cell on a wide flight (:mod:`.cells`), each cell through ``map_cells``.
    cam_regions, cam_geojson = publish(
        partition_in_cells(cam_geoms, context, settings, map_cells), frame
    )
    cam = region_estimate("damage", cam_regions, used_damage, cam_geojson)
    fp_regions, fp_geojson = publish(
        partition_in_cells(fp_geoms, context, settings, map_cells), frame
    )
    footprints = region_estimate("damage_footprints", fp_regions, used_damage, fp_geojson)
    points = point_estimate(photos, frame)  # (a): GPS points of the damage photos

    # 4. Publish: GeoJSON in WGS84, the GeoPackage (and FileGDB) in the output CRS.
    out_crs = output_crs(settings, frame)
    dissolved_m2: dict[tuple[str, int], float] = {}
    write_estimates_geojson(work, frame, settings, cam, footprints, points)
    layers, vote_areas = gis_layers(
        photos,
        frame,
        out_crs,
        layer_descriptions(inputs.model, estimate_c_label(inputs.model)),
        (cam, footprints, points),
        {id(p): g for p, g in zip(used_damage, cam_geoms, strict=True)},
        settings.votes_levels,
        dissolved_m2,
    )
    write_layers(work.gpkg, layers, out_crs, "gpkg", atomic_path=work.atomic_path)
    if "gdb" in settings.formats:
        write_layers(work.gdb, layers, out_crs, "gdb", atomic_path=work.atomic_path)

    # 5. The summary (the stage runner records it in report.json).
    summary = localize_summary(
        inputs,
        settings,
        out_crs,
        (cam.regions, footprints.regions),
        context,
        len(points.photos),
        vote_areas,
        dissolved_m2,
    )
    if inputs.unknown_images:
        log.warning(
            "localize: %d image name(s) in footprints/detections are not in images.geojson (ignored)",
            len(inputs.unknown_images),
        )
    log.info(
        "localize: %d used photos, %d classified as damage; CAM %.3f km2, footprints %.3f km2",
        len(used),
        len(used_damage),
        summary["area_km2"]["cam"],
        summary["area_km2"]["footprints"],
    )
    return summary


def _warn_if_empty(used: list[PhotoInput], used_damage: list[PhotoInput]) -> None:
    if not used:
        log.warning(
            "localize: no georeferenced photo passed the footprint filters; the estimates are empty"
        )
    elif not used_damage:
        log.warning("localize: no used photo is classified as damage; the estimates are empty")
