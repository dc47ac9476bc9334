"""The georeference stage end to end: degenerate inputs (statuses, no crash), a small real SfM
on a seneca subset (skipped without ../shared/data), and the SfM cache."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from shapely.geometry import Point, shape

from damagemap.config import GeoreferenceSettings
from damagemap.geo import feature, read_geojson, write_geojson
from damagemap.georeference import georeference
from damagemap.ingest import PhotoRecord
from damagemap.workdir import WorkDir

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SENECA = DATA / "seneca" / "images"

FAST = {"sift_max_image_size": 800, "sift_max_num_features": 2048, "num_threads": 2}


def write_records(work: WorkDir, records: list[PhotoRecord]) -> None:
    feats = [
        feature(Point(r.lon, r.lat) if r.lon is not None else None, r.properties()) for r in records
    ]
    write_geojson(work.images_geojson, feats)


def noise_photos(
    folder: Path, n: int, seed: int = 0, size: tuple[int, int] = (320, 240)
) -> list[str]:
    """Independent random-texture photos: plenty of SIFT features, nothing in common."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(n):
        img = cv2.GaussianBlur((rng.random((size[1], size[0])) * 255).astype(np.uint8), (3, 3), 0)
        name = f"noise_{i:02d}.jpg"
        cv2.imwrite(str(folder / name), img)
        names.append(name)
    return names


def record(
    name: str, lat: float, lon: float, *, focal: float | None = 4.3, w: int = 320, h: int = 240
) -> PhotoRecord:
    return PhotoRecord(
        image=name,
        status="ok",
        lat=lat,
        lon=lon,
        alt=300.0,
        time=None,
        focal_mm=focal,
        sensor_width_mm=5.0 if focal else None,
        make="Test",
        model="Cam",
        width=w,
        height=h,
    )


def statuses(work: WorkDir) -> dict[str, str]:
    doc = json.loads(work.georeference_json.read_text())
    return {i["image"]: i["status"] for i in doc["images"]}


def test_single_photo(tmp_path):
    images = tmp_path / "images"
    names = noise_photos(images, 1)
    work = WorkDir(tmp_path / "out")
    write_records(work, [record(names[0], 41.0, -83.3)])
    summary = georeference(work, images, GeoreferenceSettings(**FAST))
    assert summary["registered"] == 0
    assert statuses(work) == {names[0]: "not_enough_photos"}
    assert read_geojson(work.footprints_geojson) == []
    props = read_geojson(work.images_geojson)[0]["properties"]
    assert props["status"] == "ok" and props["georeference_status"] == "not_enough_photos"


def test_all_photos_at_one_position(tmp_path):
    images = tmp_path / "images"
    names = noise_photos(images, 3)
    work = WorkDir(tmp_path / "out")
    write_records(work, [record(n, 41.0, -83.3) for n in names])
    georeference(work, images, GeoreferenceSettings(**FAST))
    assert set(statuses(work).values()) == {"no_gps_baseline"}


def test_no_overlap_and_missing_focal(tmp_path):
    images = tmp_path / "images"
    names = noise_photos(images, 4)
    work = WorkDir(tmp_path / "out")
    recs = [record(n, 41.0 + i * 0.0003, -83.3, focal=None) for i, n in enumerate(names)]
    write_records(work, recs)
    summary = georeference(work, images, GeoreferenceSettings(**FAST))
    assert summary["registered"] == 0
    doc = json.loads(work.georeference_json.read_text())
    assert {i["status"] for i in doc["images"]} == {"no_overlap"}
    assert {i["focal_source"] for i in doc["images"]} == {"default"}
    assert all(i["reason"] for i in doc["images"])


def test_two_photos_no_crash(tmp_path):
    images = tmp_path / "images"
    names = noise_photos(images, 2)
    work = WorkDir(tmp_path / "out")
    write_records(work, [record(n, 41.0 + i * 0.0003, -83.3) for i, n in enumerate(names)])
    georeference(work, images, GeoreferenceSettings(**FAST))
    assert len(statuses(work)) == 2


def test_unusable_photo_gets_status(tmp_path):
    images = tmp_path / "images"
    names = noise_photos(images, 2)
    work = WorkDir(tmp_path / "out")
    bad = PhotoRecord(image="nogps.jpg", status="no_gps", reason="no GPS tags")
    gone = record("moved.jpg", 41.001, -83.3)
    write_records(work, [record(names[0], 41.0, -83.3), bad, gone])
    georeference(work, images, GeoreferenceSettings(**FAST))
    by_name = {f["properties"]["image"]: f["properties"] for f in read_geojson(work.images_geojson)}
    assert by_name["nogps.jpg"]["georeference_status"] == "not_usable"
    assert by_name["nogps.jpg"]["status"] == "no_gps"
    assert by_name["moved.jpg"]["georeference_status"] == "missing_file"
    assert statuses(work) == {names[0]: "not_enough_photos", "moved.jpg": "missing_file"}


@pytest.mark.real_data
@pytest.mark.slow
def test_seneca_subset_end_to_end(tmp_path):
    if not SENECA.is_dir():
        pytest.skip(f"real data not found at {SENECA}")
    from damagemap.config import IngestSettings
    from damagemap.ingest import ingest

    images = tmp_path / "images"
    images.mkdir()
    # Consecutive photos of one flight line: the near-collinear case.
    for name in [f"IMG_{i:04d}.jpg" for i in range(446, 452)]:
        shutil.copy(SENECA / name, images / name)
    work = WorkDir(tmp_path / "out")
    ingest(images, work, IngestSettings())
    settings = GeoreferenceSettings(**FAST)
    summary = georeference(work, images, settings)
    assert summary["photos"] == 6
    assert summary["registered"] >= 4
    feats = read_geojson(work.footprints_geojson)
    assert feats, "no footprints"
    doc = json.loads(work.georeference_json.read_text())
    assert doc["collinearity"] is not None and doc["collinearity"] < 0.1
    assert doc["plane_tilt_after_deg"] < 1.0
    assert doc["gps_residual_horizontal_m"]["median"] < 10.0
    gps = {
        f["properties"]["image"]: shape(f["geometry"]) for f in read_geojson(work.images_geojson)
    }
    for f in feats:
        p = f["properties"]
        h = np.asarray(p["homography"])
        assert h.shape == (3, 3) and p["crs"].startswith("EPSG:326")
        assert p["image"] in gps
        if p["status"] == "used":
            # Near-nadir frames: the footprint contains the photo's own GPS nadir point.
            assert shape(f["geometry"]).contains(gps[p["image"]])
    # Changing only a footprint filter reuses the SfM cache and re-filters.
    summary2 = georeference(
        work, images, GeoreferenceSettings(**{**FAST, "max_footprint_area_km2": 1e-4})
    )
    assert summary2["sfm_cached"]
    assert summary2["statuses"].get("too_large", 0) == summary["used"]
    # The plain GPS-similarity baseline runs on the same cached SfM.
    summary3 = georeference(work, images, GeoreferenceSettings(**{**FAST, "registration": "plain"}))
    assert summary3["sfm_cached"] and 3 <= summary3["registered"] <= summary["registered"]
    doc3 = json.loads(work.georeference_json.read_text())
    assert {m["method"] for m in doc3["models"] if m["error"] is None} == {"plain"}
