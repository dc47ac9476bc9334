"""The real pipeline end to end through the CLI: simulate -> run (real SfM) -> evaluate.

The suite's one small simulated flight (8 photos of 600 x 400 px) and its one real run
(conftest.py: ``small_flight``, ``small_run``): detections from the simulator's true flood
masks, pycolmap SfM with small SIFT images. Nothing is replaced by a test double: this is what
``damagemap run`` does for a user. Tests that change the run work on ``small_run_copy``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyogrio
import pyproj
import pytest
import shapely
from click.testing import Result

from conftest import SmallRun
from damagemap.config import Settings
from damagemap.detect import validate_detections
from damagemap.geo import LocalFrame
from damagemap.simulate import FlightSpec, load_truth
from helpers import FAST_SFM, SMALL_FLIGHT, invoke, tree_digest, write_polygon_geojson

SPEC = FlightSpec(**SMALL_FLIGHT)  # type: ignore[arg-type]


def test_run_and_evaluate_succeed(small_run: SmallRun) -> None:
    assert small_run.run.exit_code == 0, small_run.run.output
    assert small_run.evaluate.exit_code == 0, small_run.evaluate.output
    assert "Traceback" not in small_run.run.output + small_run.evaluate.output
    assert (
        small_run.flight.damage_photos >= 4
    )  # The flight sees the flood; the test means something.


def test_most_photos_are_georeferenced(small_run: SmallRun) -> None:
    footprints = json.loads((small_run.out / "footprints.geojson").read_text())["features"]
    used = [f for f in footprints if f["properties"]["status"] == "used"]
    assert len(used) >= 6, [f["properties"]["status"] for f in footprints]  # 7 of 8 measured
    assert all(f["geometry"]["type"] in ("Polygon", "MultiPolygon") for f in used)
    report = json.loads((small_run.out / "report.json").read_text())
    evaluation = json.loads((small_run.out / "evaluation.json").read_text())
    # evaluate rewrote the report with its numbers.
    assert report["evaluation"]["cam_precision"] == evaluation["cam"]["precision"]
    assert report["counts"]


def _to_ground(h: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) through a pixel -> ground homography."""
    pts = np.column_stack([pixels, np.ones(len(pixels))]) @ np.asarray(h, float).T
    return pts[:, :2] / pts[:, 2:3]


def test_cam_estimate_with_true_masks_follows_from_the_registration(small_run: SmallRun) -> None:
    """With true masks the only error of (c) is georeferencing, so its expected precision and
    recall are derived from this run's own homographies against the simulator's true cameras:
    the test holds for whatever SfM result the run got (multi-threaded COLMAP is not
    bit-reproducible), and fails when localize or evaluate lose or misplace area.

    Each used damage photo's true-mask polygons go to the ground through this run's homography
    H (where the run puts them, union U_H) and its true camera T (where they are, union U_T).
    (c) is U_H less the regions under ``localize.min_region_area_m2`` it merges or drops, so
        precision >= 1 - area(U_H - (U_T & flood)) / area(U_H) - small,
        recall    >= area(U_H & flood & seen) / area(flood & seen) - small,
    inside the boundary, and the registration itself is at most the simulator's GPS error:
    SfM with GPS priors must not place a photo worse than 3 sigma of one GPS fix.
    """
    result = json.loads((small_run.out / "evaluation.json").read_text())
    truth = load_truth(small_run.flight.sim)
    frame = LocalFrame(truth.epsg)
    flood, boundary = truth.flood(), truth.boundary()
    detections = json.loads(small_run.flight.detections.read_text())["images"]
    rings = {e["image"]: [np.asarray(p["exterior"]) for p in e["polygons"]] for e in detections}
    ours, true, seen, shift = [], [], [], []
    for feat in json.loads((small_run.out / "footprints.geojson").read_text())["features"]:
        props = feat["properties"]
        if props["status"] != "used":
            continue
        seen.append(frame.geometry_to_local(shapely.geometry.shape(feat["geometry"])))
        h = np.asarray(props["homography"], float)
        t_h = truth.camera(props["image"]).pixel_to_ground_homography(truth.ground_elevation_m)
        for ring in rings.get(props["image"], []):
            g_ours, g_true = _to_ground(h, ring), _to_ground(t_h, ring)
            ours.append(shapely.Polygon(g_ours).buffer(0))
            true.append(shapely.Polygon(g_true).buffer(0))
            shift.append(float(np.median(np.hypot(*(g_ours - g_true).T))))
    assert len(ours) >= 4, "too few damage polygons on used photos to mean anything"
    assert np.median(shift) <= 3.0 * SPEC.gps_sigma_h_m, shift
    u_ours = shapely.union_all(ours).intersection(boundary)
    u_true = shapely.union_all(true).intersection(boundary)
    seen_flood = shapely.union_all(seen).intersection(boundary).intersection(flood)
    min_area = Settings().localize.min_region_area_m2
    parts = getattr(u_ours, "geoms", [u_ours])
    small = sum(g.area for g in parts if g.area < min_area)
    misplaced = u_ours.difference(u_true.intersection(flood)).area
    precision_floor = 1.0 - (misplaced + small) / u_ours.area
    recall_floor = (u_ours.intersection(seen_flood).area - small) / seen_flood.area
    cam = result["cam"]
    assert cam["precision"] >= precision_floor - 1e-3, (cam, precision_floor)
    assert cam["recall"] >= recall_floor - 1e-3, (cam, recall_floor)
    # The paper's order: whole footprints are far less precise than the CAM polygons.
    assert result["footprints"]["precision"] < result["cam"]["precision"]
    assert (small_run.out / "evaluation.md").is_file()
    assert (small_run.out / "figures" / "closeup.png").is_file()


def test_gis_outputs_and_map(small_run: SmallRun) -> None:
    layers = {name for name, _ in pyogrio.list_layers(small_run.out / "damagemap.gpkg")}
    assert {"photos", "footprints", "damage", "damage_footprints", "damage_points"} <= layers
    assert "damage_votes_ge_2" in layers
    damage = pyogrio.read_info(small_run.out / "damagemap.gpkg", layer="damage")
    assert damage["features"] > 0 and damage["crs"] == "EPSG:32615"
    geojson = json.loads((small_run.out / "damage.geojson").read_text())
    assert geojson["features"] and "votes" in geojson["features"][0]["properties"]
    html = (small_run.out / "map.html").read_text(encoding="utf-8")
    assert html.lstrip().lower().startswith("<!doctype html") and len(html) > 10_000


def test_no_temporary_files_left(small_run: SmallRun) -> None:
    leftovers = [p for p in small_run.out.rglob("*") if ".tmp" in p.name]
    assert leftovers == []


def test_rerun_skips_every_stage_and_changes_nothing(small_run: SmallRun) -> None:
    before = tree_digest(small_run.out)
    again = invoke(*small_run.run_args)
    assert again.exit_code == 0, again.output
    for stage in ("ingest", "detect", "georeference", "localize", "report"):
        assert f"{stage} (cached):" in again.stdout, again.stdout
    assert tree_digest(small_run.out) == before


def test_inputs_are_never_modified(small_run: SmallRun) -> None:
    # The run, evaluation and rerun above only read the photo folder.
    assert tree_digest(small_run.flight.sim / "images") == small_run.flight.photos


def test_default_model_detections_are_valid(small_run: SmallRun, small_run_copy: Path) -> None:
    # A copy of the finished run re-detects with the shipped model; SfM stays cached.
    out = small_run_copy
    result = invoke(*FAST_SFM, "run", small_run.flight.images, "--out", out)
    assert result.exit_code == 0, result.output
    assert "georeference (cached):" in result.stdout and "detect:" in result.stdout
    doc = json.loads((out / "detections.json").read_text())
    assert validate_detections(doc) == []
    assert doc["model"]["name"] != "truth masks"
    assert "detections" in json.loads((small_run.out / "run.json").read_text())
    # The imported detections file no longer describes this run: it is not recorded any more.
    assert "detections" not in json.loads((out / "run.json").read_text())
    names = sorted(p.name for p in (small_run.flight.sim / "images").glob("*.jpg"))
    assert sorted(e["image"] for e in doc["images"]) == names
    for e in doc["images"]:
        assert 0.0 <= e["probability"] <= 1.0
        assert (e["width"], e["height"]) == (SPEC.width, SPEC.image_height)
    assert tree_digest(small_run.flight.sim / "images") == small_run.flight.photos


def _evaluate(small_run: SmallRun, out: Path, reference: Path) -> Result:
    """``damagemap evaluate`` of ``out`` (a copy of the shared run) against ``reference``."""
    boundary = small_run.flight.sim / "truth" / "boundary.geojson"
    return invoke("evaluate", out, "--reference", reference, "--boundary", boundary)


def test_reference_in_another_crs_gives_the_same_evaluation(
    small_run: SmallRun, small_run_copy: Path, tmp_path: Path
) -> None:
    # The true flood as a GeoPackage in NAD83 / New York Long Island (US feet), far from its
    # zone but a valid projected CRS: evaluate must reproject it back.
    info, _, geoms, _ = pyogrio.raw.read(small_run.flight.sim / "truth" / "flood.geojson")
    assert info["crs"] in ("EPSG:4326", "OGC:CRS84")
    to_ftus = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:2263", always_xy=True)
    projected = [
        shapely.to_wkb(shapely.transform(shapely.from_wkb(g), to_ftus.transform, interleaved=False))
        for g in geoms
    ]
    gpkg = tmp_path / "flood_ftus.gpkg"
    pyogrio.raw.write(
        gpkg,
        np.array(projected, dtype=object),
        [np.arange(len(projected), dtype=np.int32)],
        ["id"],
        driver="GPKG",
        geometry_type="MultiPolygon",
        crs="EPSG:2263",
    )
    out = small_run_copy
    result = _evaluate(small_run, out, gpkg)
    assert result.exit_code == 0, result.output
    again = json.loads((out / "evaluation.json").read_text())
    first = json.loads((small_run.out / "evaluation.json").read_text())
    assert again["reference"]["crs"] == "EPSG:2263"
    for estimate in ("cam", "footprints"):
        for metric in ("precision", "recall"):
            assert again[estimate][metric] == pytest.approx(first[estimate][metric], abs=2e-3)


def test_reference_that_misses_the_photos_is_recorded(small_run_copy: Path, tmp_path: Path) -> None:
    ring = [[10, 50], [10.1, 50], [10.1, 50.1], [10, 50]]
    far = write_polygon_geojson(tmp_path / "far.geojson", ring)
    out = small_run_copy
    result = invoke("evaluate", out, "--reference", far)
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["cam"]["precision"] == 0.0
    assert "does not overlap" in doc["cam"]["reason"]
