"""Synthetic localize/evaluate inputs with known answers.

``write_synthetic_run`` writes ``images.geojson``, ``footprints.geojson`` and
``detections.json`` in their public schemas for nadir cameras whose homography is an affine
map (pixel -> UTM metres), so every expected ground polygon is known exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Point, Polygon, box

from damagemap.geo import LocalFrame, feature, write_geojson
from damagemap.ingest import PhotoRecord
from damagemap.workdir import WorkDir

#: Baton Rouge, UTM zone 15N.
EPSG = 32615
LON0, LAT0 = -91.1871, 30.4515
WIDTH, HEIGHT = 1000, 750


def frame() -> LocalFrame:
    return LocalFrame(EPSG)


def origin() -> tuple[float, float]:
    x, y = frame().to_local(LON0, LAT0)
    return float(x), float(y)


@dataclass
class SynthPhoto:
    """One nadir photo: top-left pixel at ``origin + offset`` metres, ``scale`` metres/pixel."""

    image: str
    offset: tuple[float, float] = (0.0, 0.0)
    scale: float = 0.5
    status: str = "used"
    is_damage: bool = True
    probability: float = 0.9
    #: Damage polygons in pixel coordinates: shapely polygons (holes kept).
    polygons: list[Polygon] = field(default_factory=list)
    gps: bool = True
    area_km2: float | None = None  # None = the true footprint area
    aspect_ratio: float | None = None

    def homography(self) -> np.ndarray:
        x0, y0 = origin()
        return np.array(
            [
                [self.scale, 0.0, x0 + self.offset[0]],
                [0.0, -self.scale, y0 + self.offset[1]],
                [0.0, 0.0, 1.0],
            ]
        )

    def to_local(self, geom: Any) -> Any:
        h = self.homography()
        return shapely.affinity.affine_transform(
            geom, [h[0, 0], h[0, 1], h[1, 0], h[1, 1], h[0, 2], h[1, 2]]
        )

    def footprint_local(self) -> Polygon:
        return self.to_local(box(0, 0, WIDTH, HEIGHT))  # type: ignore[no-any-return]

    def centre_lonlat(self) -> tuple[float, float]:
        c = self.footprint_local().centroid
        lon, lat = frame().to_wgs84(c.x, c.y)
        return float(lon), float(lat)


def write_synthetic_run(
    work: WorkDir,
    photos: list[SynthPhoto],
    extra_detections: list[dict[str, Any]] | None = None,
    model: dict[str, Any] | None = None,
) -> None:
    """A run folder after ingest, georeference and detect; ``model`` is detections.json's
    ``model`` (an imported detector's by default: no ``method``)."""
    fr = frame()
    feats = []
    for p in photos:
        lon, lat = p.centre_lonlat()
        rec = PhotoRecord(
            image=p.image,
            status="ok" if p.gps else "no_gps",
            lat=lat if p.gps else None,
            lon=lon if p.gps else None,
            alt=300.0,
            width=WIDTH,
            height=HEIGHT,
        )
        feats.append(feature(Point(lon, lat) if p.gps else None, rec.properties()))
    write_geojson(work.images_geojson, feats)

    fps = []
    for p in photos:
        if not p.gps or p.status == "not_registered":
            continue
        fp = p.footprint_local()
        rect = fp.minimum_rotated_rectangle
        edges = np.diff(np.asarray(rect.exterior.coords), axis=0)[:2]
        lengths = np.hypot(edges[:, 0], edges[:, 1])
        props = {
            "image": p.image,
            "status": p.status,
            "inlier_ratio": 0.8,
            "n_correspondences": 100,
            "area_km2": p.area_km2 if p.area_km2 is not None else fp.area / 1e6,
            "aspect_ratio": p.aspect_ratio
            if p.aspect_ratio is not None
            else float(lengths.max() / lengths.min()),
            "reprojection_error_px": 1.0,
            "homography": p.homography().tolist(),
            "crs": f"EPSG:{EPSG}",
        }
        fps.append(feature(None if p.status == "horizon" else fr.geometry_to_wgs84(fp), props))
    write_geojson(work.footprints_geojson, fps)

    entries: list[dict[str, Any]] = []
    for p in photos:
        polys = []
        for poly in p.polygons:
            polys.append(
                {
                    "exterior": [list(c) for c in poly.exterior.coords],
                    "holes": [[list(c) for c in ring.coords] for ring in poly.interiors],
                }
            )
        entries.append(
            {
                "image": p.image,
                "probability": p.probability,
                "is_damage": p.is_damage,
                "width": WIDTH,
                "height": HEIGHT,
                "polygons": polys,
            }
        )
    entries.extend(extra_detections or [])
    model = model if model is not None else {"name": "synthetic", "threshold": 0.5}
    work.write_json(work.detections_json, {"model": model, "images": entries})
