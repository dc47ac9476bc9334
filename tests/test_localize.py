"""Localize on synthetic nadir cameras whose ground polygons are known exactly."""

from __future__ import annotations

import json

import numpy as np
import pyogrio
import pytest
import shapely
from shapely.geometry import Polygon, box

from damagemap import pipeline
from damagemap.config import LocalizeSettings, Settings
from damagemap.errors import InputError
from damagemap.gis import read_vector
from damagemap.localize import (
    PhotoInput,
    localize,
    partition,
    project_cam_damage,
    project_homography,
)
from damagemap.workdir import WorkDir
from localize_fixtures import WIDTH, SynthPhoto, frame, origin, write_synthetic_run

HOLED = Polygon(
    [(0, 0), (500, 0), (500, 750), (0, 750)], [[(100, 100), (200, 100), (200, 200), (100, 200)]]
)


def _photos() -> list[SynthPhoto]:
    return [
        # Left half of A, with a 50 m x 50 m hole: 250 x 375 m - 2500 m2.
        SynthPhoto("a.jpg", polygons=[HOLED]),
        # Top half of B; B is shifted 250 m east, so it overlaps A's footprint by half.
        SynthPhoto("b.jpg", offset=(250.0, 0.0), polygons=[box(0, 0, WIDTH, 375)]),
        # Overlaps both A and B's damage; classified as damage: votes 2 where it meets them.
        SynthPhoto("c.jpg", offset=(100.0, 0.0), polygons=[box(0, 0, 400, 100)], probability=0.7),
        # Not damage: its polygons must be ignored, but it still "sees" the ground.
        SynthPhoto(
            "d.jpg",
            offset=(0.0, -150.0),
            is_damage=False,
            probability=0.2,
            polygons=[box(0, 0, 50, 50)],
        ),
        # Filtered by the footprint area filter: not in (b) or (c), still a GPS point.
        SynthPhoto(
            "e.jpg",
            offset=(5000.0, 0.0),
            status="too_large",
            polygons=[box(0, 0, 100, 100)],
            area_km2=7.0,
        ),
    ]


def _localize_stage(work: WorkDir, settings: LocalizeSettings) -> dict:
    """localize through the stage runner, which also records it in report.json."""
    return pipeline.stage_localize(work, Settings(localize=settings), force=True).summary


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[WorkDir, dict]:
    """One localize run shared by the read-only tests of this module."""
    work = WorkDir(tmp_path_factory.mktemp("localize") / "out")
    write_synthetic_run(work, _photos())
    summary = _localize_stage(work, LocalizeSettings(formats=["gpkg", "gdb"]))
    return work, summary


def _features(path) -> list[dict]:
    return json.loads(path.read_text())["features"]


def _local(feat: dict) -> shapely.Geometry:
    return frame().geometry_to_local(shapely.geometry.shape(feat["geometry"]))


def test_cam_areas_and_holes_are_exact(run: tuple[WorkDir, dict]) -> None:
    work, summary = run
    x0, y0 = origin()
    a = box(x0, y0 - 375, x0 + 250, y0).difference(box(x0 + 50, y0 - 100, x0 + 100, y0 - 50))
    b = box(x0 + 250, y0 - 187.5, x0 + 750, y0)
    c = box(x0 + 100, y0 - 50, x0 + 300, y0)
    expected = shapely.union_all([a, b, c])
    got = shapely.union_all([_local(f) for f in _features(work.damage_geojson)])
    assert got.symmetric_difference(expected).area < 20.0  # m2: 1 cm GeoJSON rounding only
    assert summary["area_km2"]["cam"] == pytest.approx(expected.area / 1e6, abs=1e-5)
    # The hole survives the projection.
    assert not got.contains(shapely.Point(x0 + 75, y0 - 75))


def test_votes_and_provenance(run: tuple[WorkDir, dict]) -> None:
    work, summary = run
    x0, y0 = origin()
    feats = _features(work.damage_geojson)
    # Where C meets A's damage (x 100..250) and B's damage (x 250..300), two photos agree.
    two = shapely.union_all([_local(f) for f in feats if f["properties"]["votes"] >= 2])
    expected_two = box(x0 + 100, y0 - 50, x0 + 300, y0)
    assert two.symmetric_difference(expected_two).area < 10.0
    assert summary["votes_area_km2"]["cam"]["2"] == pytest.approx(expected_two.area / 1e6, abs=1e-5)
    for f in feats:
        props = f["properties"]
        assert props["votes"] == len(props["images"]) == len(props["probabilities"])
        assert props["seen"] >= props["votes"]
        assert "d.jpg" not in props["images"] and "e.jpg" not in props["images"]
    ac = [f["properties"] for f in feats if f["properties"]["images"] == ["a.jpg", "c.jpg"]]
    assert ac and ac[0]["probabilities"] == [0.9, 0.7] and ac[0]["max_probability"] == 0.9
    # D (no damage) also sees part of the A/C overlap: seen counts it, agreement drops.
    assert any(p["seen"] > p["votes"] for p in (f["properties"] for f in feats))


def test_footprints_and_points(run: tuple[WorkDir, dict]) -> None:
    work, summary = run
    x0, y0 = origin()
    fps = shapely.union_all([_local(f) for f in _features(work.damage_footprints_geojson)])
    expected = box(x0, y0 - 375, x0 + 750, y0)  # A, B and C footprints (D is not damage)
    assert fps.symmetric_difference(expected).area < 20.0
    points = _features(work.damage_points_geojson)
    assert sorted(p["properties"]["image"] for p in points) == ["a.jpg", "b.jpg", "c.jpg", "e.jpg"]
    assert {p["properties"]["image"]: p["properties"]["georeferenced"] for p in points}[
        "e.jpg"
    ] is False
    assert summary["used"] == 4 and summary["used_damage"] == 3
    assert summary["footprint_status"] == {"too_large": 1, "used": 4}


def test_gpkg_and_filegdb_layers(run: tuple[WorkDir, dict]) -> None:
    work, _ = run
    for path in (work.gpkg, work.gdb):
        names = {str(n) for n, _t in pyogrio.list_layers(path)}
        assert {"photos", "footprints", "damage", "damage_footprints", "damage_points"} <= names
        assert "damage_votes_ge_2" in names
        damage = read_vector(path, layer="damage")
        assert damage.crs is not None and damage.crs.to_epsg() == 32615
        assert sorted(damage.columns["votes"], reverse=True) == damage.columns["votes"]
        photos = read_vector(path, layer="photos")
        assert len(photos.geometries) == 5
    report = json.loads(work.report_json.read_text())
    assert report["counts"]["ingest"] == {"ok": 5, "photos": 5}
    assert report["counts"]["georeference"] == {"too_large": 1, "used": 4}
    assert report["counts"]["detect"]["damage"] == 4
    assert report["areas_km2"]["cam"] > 0 and "localize" in report["timings_s"]


def _add_entries(work: WorkDir, entries: list[tuple[str, str, str]]) -> None:
    """Append (image, status, reason) entries without geometry to images.geojson."""
    from damagemap.geo import feature, write_geojson
    from damagemap.ingest import PhotoRecord

    feats = _features(work.images_geojson)
    for image, status, reason in entries:
        feats.append(
            feature(None, PhotoRecord(image=image, status=status, reason=reason).properties())
        )
    write_geojson(work.images_geojson, feats)


#: Folder entries ingest lists besides the photos: two not photos, one unreadable photo.
NOT_PHOTOS = [
    ("notes.txt", "ignored", "not a photo (.txt; see ingest.extensions)"),
    ("raw/", "ignored", "a sub-folder, not searched (ingest.recursive = false)"),
    ("pipe.jpg", "unreadable", "not a regular file: a named pipe (FIFO); not opened"),
]


def test_ignored_entries_are_not_counted_as_photos(tmp_path) -> None:
    """ignored entries (not photos) are counted apart; unreadable photos stay photos."""
    work = WorkDir(tmp_path / "out")
    write_synthetic_run(work, _photos())
    _add_entries(work, NOT_PHOTOS)
    summary = _localize_stage(work, LocalizeSettings())
    assert summary["photos"] == 6 and summary["ignored"] == 2 and summary["usable"] == 5
    report = json.loads(work.report_json.read_text())
    assert report["counts"]["ingest"] == {"ignored": 2, "ok": 5, "unreadable": 1, "photos": 6}
    assert report["localize"]["photos"] == 6 and report["localize"]["ignored"] == 2
    assert "unknown_images" not in summary
    # The estimates are those of the five photos alone.
    points = _features(work.damage_points_geojson)
    assert sorted(p["properties"]["image"] for p in points) == ["a.jpg", "b.jpg", "c.jpg", "e.jpg"]


def test_report_json_has_one_writer_the_stage_runner(tmp_path) -> None:
    """localize() writes its outputs only; the stage runner records it in report.json
    (with each photo's problems), once every output is written."""
    work = WorkDir(tmp_path / "out")
    write_synthetic_run(
        work, _photos(), extra_detections=[{"image": "a.jpg", "probability": "high"}]
    )
    localize(work, LocalizeSettings())
    assert work.gpkg.exists() and not work.report_json.exists()
    summary = _localize_stage(work, LocalizeSettings())
    report = json.loads(work.report_json.read_text())
    assert {k: v for k, v in report["localize"].items() if k != "problems"} == summary
    assert report["localize"]["problems"] == {
        "a.jpg": ["detection has neither is_damage nor probability"]
    }
    assert report["timings_s"]["localize"] == work.marker("localize")["summary"]["seconds"]


def test_rerun_is_byte_identical(run: tuple[WorkDir, dict]) -> None:
    work, _ = run
    before = {
        p: p.read_bytes()
        for p in (work.damage_geojson, work.damage_footprints_geojson, work.damage_points_geojson)
    }
    localize(work, LocalizeSettings())
    assert all(p.read_bytes() == b for p, b in before.items())


def test_horizon_crossing_photo_is_cut_at_the_horizon() -> None:
    # A pitched camera: w = y/600 - 1 vanishes at y = 600 (the horizon line), inside the
    # photo; rows below it see the ground, rows above it would map behind the camera.
    h = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0 / 600.0, -1.0]])
    photo = PhotoInput(image="h.jpg", ingest_status="ok", width=1000, height=750, homography=h)
    photo.footprint_status = "used"
    photo.pixel_polygons = [box(0, 0, 1000, 750)]
    ground = project_cam_damage(photo, LocalizeSettings(clip_to_footprint=False))
    assert not ground.is_empty and ground.is_valid
    # Only the pixels on the ground side (y > 600 where w = y/600 - 1 > 0) are kept.
    visible = project_homography(h, box(0, 601, 1000, 750))
    assert ground.contains(visible.buffer(-1e-3))
    assert np.all(np.isfinite(shapely.get_coordinates(ground)))


def test_partition_counts() -> None:
    a, b = box(0, 0, 10, 10), box(5, 0, 15, 10)
    regions = partition([a, b], context=[box(0, 0, 20, 10)])
    by_votes = {len(r.sources): r.geometry.area for r in regions if len(r.sources) == 2}
    assert by_votes == {2: pytest.approx(50.0)}
    assert sum(r.geometry.area for r in regions) == pytest.approx(150.0)
    assert all(r.seen == 1 for r in regions)
    assert partition([]) == [] and partition([shapely.Polygon()]) == []


def test_bad_detections_are_recorded_not_raised(work: WorkDir) -> None:
    photos = _photos()[:2]
    bad = [{"image": "unknown.jpg", "probability": 0.9, "is_damage": True, "polygons": []}]
    write_synthetic_run(work, photos, extra_detections=bad)
    det = json.loads(work.detections_json.read_text())
    det["images"][0]["polygons"].append({"exterior": [[0, 0], [1, 1]], "holes": []})  # 2 points
    det["images"][0]["polygons"].append(
        {"exterior": [[0, 0], [100, 100], [100, 0], [0, 100]]}
    )  # bow-tie
    work.write_json(work.detections_json, det)
    summary = localize(work, LocalizeSettings())
    assert summary["unknown_images"] == 1
    assert summary["photos_with_problems"] == 1
    assert summary["area_km2"]["cam"] > 0


def test_no_used_photos_gives_empty_outputs(work: WorkDir) -> None:
    write_synthetic_run(work, [SynthPhoto("a.jpg", status="too_elongated", polygons=[HOLED])])
    summary = localize(work, LocalizeSettings())
    assert summary["used"] == 0 and summary["area_km2"]["cam"] == 0
    assert _features(work.damage_geojson) == []
    assert len(read_vector(work.gpkg, layer="damage").geometries) == 0


def test_missing_inputs_are_clear_errors(work: WorkDir) -> None:
    write_synthetic_run(work, _photos()[:1])
    work.detections_json.unlink()
    with pytest.raises(InputError, match="detections.json not found"):
        localize(work, LocalizeSettings())
    work.footprints_geojson.unlink()
    with pytest.raises(InputError, match="footprints.geojson not found"):
        localize(work, LocalizeSettings())


def test_clipped_horizon_photo_with_a_true_oblique_camera() -> None:
    """A camera tilted 80 deg off nadir sees the horizon; georeference's "clip" mode keeps
    the ground within range. Its damage polygon (the whole photo) must land inside that
    clipped footprint, finite, with the far part cut at the horizon."""
    from damagemap.georeference.footprint import FootprintFilters, assess
    from damagemap.simulate import Camera, look_rotation

    camera = Camera(
        width=1200,
        height=800,
        f=1100.0,
        cx=600.0,
        cy=400.0,
        R=look_rotation(30.0, 80.0, 0.0),
        C=np.array([0.0, 0.0, 460.0]),
    )
    h = camera.pixel_to_ground_homography(10.0)
    fp = assess(
        h,
        1200,
        800,
        1.0,
        FootprintFilters(horizon="clip", max_area_km2=100.0, max_aspect=100.0),
        np.array([0.0, 0.0]),
        450.0,
    )
    assert fp.crosses_horizon and fp.clipped and fp.status == "used" and fp.geometry is not None
    photo = PhotoInput(
        image="h.jpg",
        ingest_status="ok",
        width=1200,
        height=800,
        homography=h,
        footprint_status="used",
        footprint=fp.geometry,
        pixel_polygons=[box(0, 0, 1200, 800)],
    )
    ground = project_cam_damage(photo)
    assert ground.is_valid and not ground.is_empty
    assert np.all(np.isfinite(shapely.get_coordinates(ground)))
    assert ground.area == pytest.approx(fp.geometry.area, rel=1e-3)  # the whole visible ground
    # Near ground (the bottom rows) is where the camera says it is.
    near = project_homography(h, box(500, 700, 700, 800))
    assert ground.buffer(1.0).contains(near)
