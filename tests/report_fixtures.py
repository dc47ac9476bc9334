"""A synthetic finished run folder (every file the report reads), for the report tests.

Written from the public file contracts only, so the report tests do not depend on the
simulator, SfM or the classifier. Six photos fly east over Baton Rouge; one has no GPS,
one footprint is filtered as too large and one sees the horizon (null geometry). One photo
is named ``<script>alert(1)</script>.jpg`` to test escaping.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from PIL import Image
from shapely.geometry import Point, Polygon, box

from damagemap.geo import LocalFrame, feature, write_geojson
from damagemap.workdir import WorkDir

EVIL_NAME = "<script>alert(1)</script>.jpg"
NAMES = ["IMG_0000.jpg", "IMG_0001.jpg", EVIL_NAME, "IMG_0003.jpg", "IMG_0004.jpg", "IMG_0005.jpg"]
#: footprint status per photo (None: SfM did not register it)
STATUS = ["used", "used", "used", "too_large", "horizon", "used"]
PROB = [0.91, 0.12, 0.88, 0.75, 0.6, 0.97]
W, H = 240, 160
#: Photo without GPS (listed in images.geojson with null geometry).
NO_GPS = "IMG_nogps.jpg"

#: Expected feature counts per map layer (what the map must draw).
EXPECTED_LAYERS = {
    "reference": 1,
    "boundary": 1,
    "filtered_footprints": 1,  # too_large; the horizon one has no geometry
    "used_footprints": 4,
    "damage_footprints": 2,
    "damage": 2,
    "photos": 6,
}


def _photo(path: Path, seed: int) -> None:
    rng = np.random.default_rng(seed)
    arr = (rng.random((H, W, 3)) * 80 + np.linspace(60, 170, W)[None, :, None]).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path, "JPEG", quality=85)


def make_run(root: Path, evaluated: bool = True, method: str | None = None) -> WorkDir:
    """Write a finished run under ``root/out`` (photos in ``root/images``)."""
    images_dir = root / "images"
    work = WorkDir(root / "out")
    frame = LocalFrame(32615)
    x0, y0 = frame.to_local(-91.1871, 30.4515)
    x0, y0 = float(x0), float(y0)

    image_feats, fp_feats, dets = [], [], []
    for i, name in enumerate(NAMES):
        _photo(images_dir / name, i)
        x, y = x0 + 150.0 * i, y0
        lon, lat = frame.to_wgs84(x, y)
        props: dict[str, Any] = {
            "image": name,
            "status": "ok",
            "reason": None,
            "lat": float(lat),
            "lon": float(lon),
            "alt": 300.0 + i,
            "time": f"2016-08-15T12:00:0{i}",
            "width": W,
            "height": H,
        }
        image_feats.append(feature(Point(float(lon), float(lat)), props))
        status = STATUS[i]
        quad = Polygon([(x - 60, y + 40), (x + 60, y + 40), (x + 90, y + 220), (x - 90, y + 220)])
        if status == "too_large":
            quad = shapely.affinity.scale(quad, 20, 20)
        geom = None if status == "horizon" else frame.geometry_to_wgs84(quad)
        fp_feats.append(
            feature(
                geom,
                {
                    "image": name,
                    "status": status,
                    "inlier_ratio": 0.5 + 0.05 * i,
                    "area_km2": None if geom is None else quad.area / 1e6,
                    "aspect_ratio": 1.5,
                    "homography": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]],
                    "crs": "EPSG:32615",
                    "reason": "area above 5 km2" if status == "too_large" else None,
                },
            )
        )
        polys = [
            {
                "exterior": [[20, 80], [200, 80], [220, 150], [10, 150]],
                "holes": [[[60, 100], [90, 100], [90, 120]]],
            }
        ]
        dets.append(
            {
                "image": name,
                "probability": PROB[i],
                "is_damage": PROB[i] >= 0.5,
                "width": W,
                "height": H,
                "polygons": polys if PROB[i] >= 0.5 else [],
            }
        )
        mask = np.zeros((H, W), np.uint8)
        mask[80:150, 10:220] = 255
        mask_path = work.mask_png(name)
        mask_path.parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(mask).save(mask_path)
        overlay = work.cam_overlay(name)
        overlay.parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (3 * W, H), (200, 40 + 30 * i, 40)).save(overlay, "JPEG")
    image_feats.append(
        feature(None, {"image": NO_GPS, "status": "no_gps", "reason": "no GPS tags"})
    )

    write_geojson(work.images_geojson, image_feats)
    write_geojson(work.footprints_geojson, fp_feats)
    model: dict[str, Any] = (
        {"name": "fixture"} if method is None else {"name": "fixture", "method": method}
    )
    work.write_json(work.detections_json, {"model": model, "images": dets})

    dmg = [
        feature(
            frame.geometry_to_wgs84(box(x0 - 40, y0 + 90, x0 + 60, y0 + 200)),
            {"votes": 2, "images": [NAMES[0], EVIL_NAME]},
        ),
        feature(
            frame.geometry_to_wgs84(box(x0 + 700, y0 + 90, x0 + 800, y0 + 200)),
            {"votes": 1, "images": [NAMES[5]]},
        ),
    ]
    write_geojson(work.damage_geojson, dmg)
    write_geojson(
        work.damage_footprints_geojson,
        [
            feature(
                frame.geometry_to_wgs84(box(x0 - 90, y0 + 40, x0 + 390, y0 + 220)), {"images": 3}
            ),
            feature(
                frame.geometry_to_wgs84(box(x0 + 660, y0 + 40, x0 + 840, y0 + 220)), {"images": 1}
            ),
        ],
    )
    write_geojson(
        work.damage_points_geojson,
        [
            feature(Point(*map(float, frame.to_wgs84(x0 + 150 * i, y0))), {"image": NAMES[i]})
            for i in (0, 2, 5)
        ],
    )
    work.write_json(work.report_json, {"photos": len(NAMES) + 1})
    work.write_json(work.run_json, {"images_dir": str(images_dir)})
    if evaluated:
        _write_reference(root, work, frame, x0, y0)
    return work


def _write_reference(root: Path, work: WorkDir, frame: LocalFrame, x0: float, y0: float) -> None:
    import pyogrio.raw

    ref = box(x0 - 100, y0 + 60, x0 + 500, y0 + 260)
    ref_path = root / "truth" / "flood.gpkg"
    ref_path.parent.mkdir(parents=True, exist_ok=True)
    # Stored in UTM on purpose: the map must reproject the reference to WGS84.
    pyogrio.raw.write(
        ref_path,
        geometry=np.array([shapely.to_wkb(ref)], dtype=object),
        field_data=[],
        fields=[],
        crs="EPSG:32615",
        geometry_type="Polygon",
        driver="GPKG",
    )
    bnd_path = root / "truth" / "boundary.geojson"
    write_geojson(
        bnd_path,
        [feature(frame.geometry_to_wgs84(box(x0 - 300, y0 - 100, x0 + 1100, y0 + 400)), {})],
    )
    metrics = {
        "gps": {"precision": 0.52, "recall": 0.3, "iou": 0.2, "f1": 0.38, "points": 3},
        "footprints": {"precision": 0.8, "recall": 0.7, "iou": 0.6, "f1": 0.75, "area_km2": 0.1},
        "cam": {"precision": 0.88, "recall": 0.5, "iou": 0.45, "f1": 0.64, "area_km2": 0.03},
    }
    # The evaluate stage's layout: axes, a precision table and one record per cell.
    cells = [
        {
            "max_area_km2": a,
            "max_aspect": g,
            "photos": 4,
            "damage_photos": 3,
            "footprints": {"precision": 0.86 - 0.02 * i - 0.01 * j, "recall": 0.5, "area_km2": 0.1},
            "cam": {"precision": 0.9 - 0.005 * i - 0.002 * j, "recall": 0.4, "area_km2": 0.05},
        }
        for j, g in enumerate([2.0, 3.0, 4.0])
        for i, a in enumerate([1.0, 2.5, 5.0])
    ]
    grid = {"max_area_km2": [1.0, 2.5, 5.0], "max_aspect": [2.0, 3.0, 4.0], "cells": cells}
    work.write_json(work.evaluation_json, {**metrics, "grid": grid, "settings": {}})
    # The report shows an evaluation only once the evaluate stage has finished.
    work.mark_done("evaluate", "fixture")
    run = json.loads(work.run_json.read_text())
    run.update({"reference": str(ref_path), "boundary": str(bnd_path)})
    work.write_json(work.run_json, run)
