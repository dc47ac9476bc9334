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

from conftest import SmallRun
from damagemap.config import GeoreferenceSettings
from damagemap.geo import feature, read_geojson, write_geojson
from damagemap.georeference import georeference
from damagemap.ingest import PhotoRecord
from damagemap.workdir import WorkDir
from helpers import SHARED_DATA

SENECA = SHARED_DATA / "seneca" / "images"

FAST = {"num_threads": 2}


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


# -- the three cache levels and a failing mapper --------------------------------------------------


def overlapping_photos(folder: Path, n: int, seed: int = 1) -> list[str]:
    """Crops of one random texture, shifted along a line: real matches between neighbours."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    big = cv2.GaussianBlur((rng.random((300, 320 + 40 * n)) * 255).astype(np.uint8), (5, 5), 0)
    names = []
    for i in range(n):
        name = f"crop_{i:02d}.jpg"
        cv2.imwrite(str(folder / name), big[30:270, 40 * i : 40 * i + 320])
        names.append(name)
    return names


def levels(work: WorkDir) -> dict[str, set[str]]:
    return {
        level: {p.name for p in work.sfm_dir.glob(f"{level}-*")}
        for level in ("features", "matches", "cache")
    }


def test_cache_levels_pairing_change_keeps_features_mapper_change_keeps_matches(tmp_path):
    images = tmp_path / "images"
    names = overlapping_photos(images, 5)
    work = WorkDir(tmp_path / "out")
    write_records(work, [record(n, 41.0 + i * 0.0003, -83.3) for i, n in enumerate(names)])
    first = georeference(work, images, GeoreferenceSettings(**FAST))
    assert {k: len(v) for k, v in levels(work).items()} == {"features": 1, "matches": 1, "cache": 1}
    assert not first["timings"]["extract"]["cached"]
    assert set(first["timings"]) == {"extract", "match", "map", "register"}
    assert all(t["wall_s"] >= 0 and t["cpu_s"] >= 0 for t in first["timings"].values())
    before = levels(work)

    # A pairing change: new matches and mapping, the same features (not extracted again).
    second = georeference(work, images, GeoreferenceSettings(**FAST, gps_max_neighbors=1))
    after = levels(work)
    assert after["features"] == before["features"]
    assert len(after["matches"]) == 2 and len(after["cache"]) == 2
    assert second["timings"]["extract"]["cached"] and not second["timings"]["match"]["cached"]
    doc = json.loads(work.georeference_json.read_text())
    assert doc["sfm"]["reused_features"] and not doc["sfm"]["reused_matches"]

    # A mapper change: a new mapping on the same matches.
    third = georeference(work, images, GeoreferenceSettings(**FAST, mapper_ba_ratio=1.1))
    final = levels(work)
    assert final["features"] == after["features"] and final["matches"] == after["matches"]
    assert len(final["cache"]) == 3
    assert third["timings"]["match"]["cached"] and not third["timings"]["map"]["cached"]
    # Same settings again: everything cached.
    fourth = georeference(work, images, GeoreferenceSettings(**FAST))
    assert fourth["sfm_cached"] and all(
        fourth["timings"][s]["cached"] for s in ("extract", "match", "map")
    )
    assert fourth["registered"] == first["registered"]


def test_failing_mapper_is_recorded_not_cached_and_retried(tmp_path, monkeypatch):
    import pycolmap

    from damagemap.config import Settings
    from damagemap.errors import InputError
    from damagemap.pipeline import stage_georeference

    images = tmp_path / "images"
    names = overlapping_photos(images, 5)
    work = WorkDir(tmp_path / "out")
    write_records(work, [record(n, 41.0 + i * 0.0003, -83.3) for i, n in enumerate(names)])
    settings = Settings.load(overrides={f"georeference.{k}": v for k, v in FAST.items()})
    real = pycolmap.incremental_mapping
    calls = []

    def failing(*args, **kwargs):
        calls.append("fail")
        raise RuntimeError("Check failed: simulated COLMAP failure")

    monkeypatch.setattr(pycolmap, "incremental_mapping", failing)
    with pytest.raises(InputError, match="simulated COLMAP failure"):
        stage_georeference(work, images, settings)
    doc = json.loads(work.georeference_json.read_text())
    assert "simulated COLMAP failure" in doc["mapper_error"]
    assert all("simulated COLMAP failure" in i["reason"] for i in doc["images"])
    assert work.marker("georeference") is None  # no completion marker
    # The mapping level was not cached; the features and matches were.
    assert {k: len(v) for k, v in levels(work).items()} == {"features": 1, "matches": 1, "cache": 0}

    def counting(*args, **kwargs):
        calls.append("ok")
        return real(*args, **kwargs)

    monkeypatch.setattr(pycolmap, "incremental_mapping", counting)
    result = stage_georeference(work, images, settings)  # a plain rerun retries the mapper
    assert calls == ["fail", "ok"]
    assert not result.skipped
    assert result.summary["registered"] >= 3
    doc = json.loads(work.georeference_json.read_text())
    assert doc["mapper_error"] is None
    assert len(levels(work)["cache"]) == 1


def test_report_json_gets_georeference_substep_timings(small_run: SmallRun) -> None:
    # The suite's shared real run: its report.json, marker and georeference.json agree.
    work = WorkDir(small_run.out, create=False)
    report = json.loads(work.report_json.read_text())
    marker = work.marker("georeference")
    assert marker is not None
    sub = report["substeps_s"]["georeference"]
    assert set(sub) == {"extract", "match", "map", "register"}
    assert sub == marker["summary"]["timings"]
    doc = json.loads(work.georeference_json.read_text())
    assert {k: {"wall_s": v["wall_s"], "cpu_s": v["cpu_s"]} for k, v in sub.items()} == {
        k: {"wall_s": v["wall_s"], "cpu_s": v["cpu_s"]} for k, v in doc["timings"].items()
    }
