"""Evaluate, step 2: the run's estimates as localize published them (GeoPackage layers).

Metrics and areas are always computed in the run's local UTM frame: layers written in
another CRS (``localize.crs``) are reprojected back.
"""

from __future__ import annotations

import contextlib
import math
import re
from dataclasses import dataclass
from typing import Any

import shapely
from shapely.geometry.base import BaseGeometry

from damagemap.errors import InputError
from damagemap.geo import CRS_KEY, LocalFrame, transform_geometry
from damagemap.gis import VectorData, read_vector
from damagemap.polygons import polygonal, union
from damagemap.statuses import GRID_STATUSES, STATUS_OK, STATUS_USED
from damagemap.workdir import WorkDir


@dataclass
class RunEstimates:
    """The three estimates of a run, what its photos see, in its local frame."""

    frame: LocalFrame
    photos: VectorData
    footprints: VectorData
    #: Union of the used photos' footprints.
    seen: BaseGeometry
    #: Region layers of (c) and (b), and their unions (votes >= 1).
    cam_layer: VectorData
    fp_layer: VectorData
    cam: BaseGeometry
    fps: BaseGeometry
    #: Estimate (a).
    points: VectorData

    def near(self, reference: BaseGeometry) -> BaseGeometry:
        """``reference`` clipped to the bounding box of what the run covers.

        The reference only matters near the photos: it is clipped once (the real EBR layer
        has ~98,000 vertices and every metric intersects it).
        """
        extent = shapely.union_all(
            [
                g
                for g in (self.seen, self.cam, self.fps, candidate_extent(self.footprints))
                if not g.is_empty
            ]
        )
        if extent.is_empty:
            return reference
        x0, y0, x1, y1 = extent.bounds
        return polygonal(shapely.clip_by_rect(reference, x0 - 1, y0 - 1, x1 + 1, y1 + 1))

    def no_damage_points(self) -> list[BaseGeometry]:
        """GPS points of the usable photos classified as no damage (GPS false negatives)."""
        is_damage = self.photos.columns.get("is_damage", [])
        status = self.photos.columns.get("status", [])
        return [
            g
            for g, d, s in zip(self.photos.geometries, is_damage, status, strict=True)
            if g is not None
            and s == STATUS_OK
            and d is not None
            and not (isinstance(d, float) and math.isnan(d))
            and int(d) == 0
        ]


def load_estimates(work: WorkDir) -> RunEstimates:
    """Read the run's GPKG layers into its local frame."""
    photos = run_layer(work, "photos")
    if photos.crs is None:
        raise InputError(f"{work.gpkg} has no CRS; rerun localize")
    frame = run_frame(work, photos.crs)
    photos = run_layer(work, "photos", frame)
    footprints = run_layer(work, "footprints", frame)
    statuses = footprints.columns.get("status", [])
    seen = union(
        [g for g, s in zip(footprints.geometries, statuses, strict=True) if s == STATUS_USED]
    )
    cam_layer = run_layer(work, "damage", frame)
    fp_layer = run_layer(work, "damage_footprints", frame)
    return RunEstimates(
        frame,
        photos,
        footprints,
        seen,
        cam_layer,
        fp_layer,
        regions_at_least(cam_layer, 1),
        regions_at_least(fp_layer, 1),
        run_layer(work, "damage_points", frame),
    )


def run_layer(work: WorkDir, name: str, frame: LocalFrame | None = None) -> VectorData:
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


def run_frame(work: WorkDir, gpkg_crs: Any) -> LocalFrame:
    """The local UTM frame the run computed in (report.json, else the ``local_crs`` member
    at the head of damage.geojson), else the GPKG's CRS."""
    recorded = None
    if work.report_json.exists():
        with contextlib.suppress(InputError):
            report = work.read_json(work.report_json)
            loc = report.get("localize") if isinstance(report, dict) else None
            recorded = loc.get("local_crs") if isinstance(loc, dict) else None
    if recorded is None and work.damage_geojson.exists():
        with open(work.damage_geojson, encoding="utf-8", errors="replace") as fh:
            head = re.search(rf'"{CRS_KEY}":\s*"([^"]+)"', fh.read(4096).split('"features"')[0])
        recorded = head.group(1) if head else None
    if isinstance(recorded, str) and recorded.upper().startswith("EPSG:"):
        with contextlib.suppress(ValueError):
            return LocalFrame(int(recorded[5:]))
    epsg = gpkg_crs.to_epsg()
    if epsg is None:
        raise InputError(f"{work.gpkg}: local CRS is not an EPSG code; rerun localize")
    return LocalFrame(epsg)


def regions_at_least(data: VectorData, k: int) -> BaseGeometry:
    """The union of a region layer's regions with ``votes >= k``."""
    votes = data.columns.get("votes", [1] * len(data.geometries))
    return union(
        [g for g, v in zip(data.geometries, votes, strict=True) if v is not None and v >= k]
    )


def candidate_extent(footprints: VectorData) -> BaseGeometry:
    """The footprints the gamma grid may re-admit (used, too large, too elongated)."""
    statuses = footprints.columns.get("status", [])
    return union(
        [g for g, s in zip(footprints.geometries, statuses, strict=True) if s in GRID_STATUSES]
    )
