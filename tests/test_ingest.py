"""Ingest: EXIF GPS/time/optics, LADI metadata, bad files, duplicates, resume."""

from __future__ import annotations

import json
import math
import shutil
import struct
from pathlib import Path
from typing import Any

import piexif
import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hyp_settings
from hypothesis import strategies as st

from damagemap import ingest as ingest_mod
from damagemap import pipeline
from damagemap.config import IngestSettings, Settings
from damagemap.errors import InputError
from damagemap.ingest import PhotoRecord, ingest, load_photos, usable_photos
from damagemap.workdir import WorkDir
from fuzz_helpers import long_run
from helpers import gps_ifd, make_photo, rational, truncate
from test_ingest_hostile import GOOD, TYPE_SIZE, raw_exif, write_with_exif


def _by_name(work: WorkDir) -> dict[str, PhotoRecord]:
    return {r.image: r for r in load_photos(work)}


def _run(folder: Path, work: WorkDir, **kwargs: object) -> dict[str, object]:
    return ingest(folder, work, IngestSettings(), **kwargs)  # type: ignore[arg-type]


def test_basic_folder_writes_rfc7946_points(photo_dir: Path, work: WorkDir) -> None:
    summary = _run(photo_dir, work)
    assert summary["photos"] == 3 and summary["ok"] == 3 and summary["with_gps"] == 3
    data = json.loads(work.images_geojson.read_text())
    assert data["type"] == "FeatureCollection"
    feats = data["features"]
    assert [f["properties"]["image"] for f in feats] == [
        "IMG_0000.jpg",
        "IMG_0001.jpg",
        "IMG_0002.jpg",
    ]
    first = feats[0]
    lon, lat = first["geometry"]["coordinates"]  # lon/lat order, 2D (altitude is MSL, a property)
    assert first["geometry"]["type"] == "Point"
    assert lat == pytest.approx(30.4515, abs=1e-6) and lon == pytest.approx(-91.1871, abs=1e-6)
    props = first["properties"]
    assert props["status"] == "ok" and props["reason"] is None and props["gps_source"] == "exif"
    assert [props["lon"], props["lat"]] == [lon, lat]  # properties agree with the geometry
    assert props["alt"] == pytest.approx(300.0)
    assert props["time"] == "2016-08-15T12:00:00"
    assert props["focal_mm"] == pytest.approx(4.3)
    assert (props["make"], props["model"]) == ("TestCam", "Model 1")
    assert (props["width"], props["height"], props["orientation"]) == (64, 48, 1)
    assert len(props["sha256"]) == 64
    # bbox: [west, south, east, north]
    assert data["bbox"] == pytest.approx([-91.1871, 30.4515, -91.1865, 30.4521], abs=1e-6)
    assert summary["bbox"] == data["bbox"]
    assert [p.image for p in usable_photos(work)] == [
        "IMG_0000.jpg",
        "IMG_0001.jpg",
        "IMG_0002.jpg",
    ]


@pytest.mark.parametrize(
    ("lat", "lon"),
    [(-33.8568, 151.2153), (51.5007, -0.1246), (-22.9519, -43.2105), (35.6586, 139.7454)],
    ids=["south-east", "north-west", "south-west", "north-east"],
)
def test_hemispheres(tmp_path: Path, work: WorkDir, lat: float, lon: float) -> None:
    make_photo(tmp_path / "images" / "a.jpg", lat, lon, 50.0)
    _run(tmp_path / "images", work)
    rec = _by_name(work)["a.jpg"]
    assert rec.ok
    assert rec.lat == pytest.approx(lat, abs=1e-6) and rec.lon == pytest.approx(lon, abs=1e-6)


def test_altitude_below_sea_level_and_missing(tmp_path: Path, work: WorkDir) -> None:
    make_photo(tmp_path / "images" / "dead_sea.jpg", 31.5, 35.5, -430.5, seed=1)
    make_photo(tmp_path / "images" / "no_alt.jpg", 31.5, 35.6, None, seed=2)
    _run(tmp_path / "images", work)
    recs = _by_name(work)
    assert recs["dead_sea.jpg"].alt == pytest.approx(-430.5)
    assert recs["no_alt.jpg"].ok and recs["no_alt.jpg"].alt is None


def test_rational_formats(tmp_path: Path, work: WorkDir) -> None:
    """Decimal degrees in one rational, degrees + decimal minutes, and d/m/s with big denominators."""
    folder = tmp_path / "images"
    one = {1: "S", 2: (rational(12.345678),), 3: "W", 4: (rational(77.0428),)}
    two = {1: "N", 2: ((40, 1), (2612345, 100000)), 3: "E", 4: ((2, 1), (1765, 100))}
    three = gps_ifd(48.858370, 2.294481, 35.0)
    three[piexif.GPSIFD.GPSLatitude] = ((48000000, 1000000), (51000, 1000), (301332, 10000))
    make_photo(folder / "one.jpg", gps=one, seed=1)
    make_photo(folder / "two.jpg", gps=two, seed=2)
    make_photo(folder / "three.jpg", gps=three, seed=3)
    _run(folder, work)
    recs = _by_name(work)
    assert (recs["one.jpg"].lat, recs["one.jpg"].lon) == pytest.approx((-12.345678, -77.0428))
    assert recs["two.jpg"].lat == pytest.approx(40 + 26.12345 / 60)
    assert recs["two.jpg"].lon == pytest.approx(2 + 17.65 / 60)
    assert recs["three.jpg"].lat == pytest.approx(48 + 51 / 60 + 30.1332 / 3600)
    assert all(r.ok for r in recs.values())


def test_missing_refs_follow_the_flight(tmp_path: Path, work: WorkDir) -> None:
    """A photo without N/S, E/W takes the hemisphere the other photos of the folder report."""
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", -30.01, -60.01, seed=1)
    make_photo(folder / "b.jpg", -30.02, -60.02, seed=2)
    make_photo(folder / "noref.jpg", -30.03, -60.03, refs=False, seed=3)
    _run(folder, work)
    rec = _by_name(work)["noref.jpg"]
    assert rec.ok
    assert (rec.lat, rec.lon) == pytest.approx((-30.03, -60.03))
    assert rec.reason is not None and "assumed S" in rec.reason and "assumed W" in rec.reason


def test_missing_refs_everywhere_assume_north_east(tmp_path: Path, work: WorkDir) -> None:
    make_photo(tmp_path / "images" / "a.jpg", 10.5, 20.5, refs=False)
    _run(tmp_path / "images", work)
    rec = _by_name(work)["a.jpg"]
    assert rec.ok and (rec.lat, rec.lon) == pytest.approx((10.5, 20.5))
    assert rec.reason is not None and "assumed N" in rec.reason


@pytest.mark.parametrize(
    ("gps", "fragment"),
    [
        ({}, "no GPS tags"),
        ({1: "N", 2: ((0, 1), (0, 1), (0, 1)), 3: "E", 4: ((0, 1), (0, 1), (0, 1))}, "null island"),
        (
            {1: "N", 2: ((95, 1), (0, 1), (0, 1)), 3: "E", 4: ((10, 1), (0, 1), (0, 1))},
            "out of range",
        ),
        (
            {1: "N", 2: ((30, 0), (0, 1), (0, 1)), 3: "E", 4: ((10, 1), (0, 1), (0, 1))},
            "not a number",
        ),
        (
            {1: "X", 2: ((30, 1), (0, 1), (0, 1)), 3: "E", 4: ((10, 1), (0, 1), (0, 1))},
            "GPSLatitudeRef",
        ),
        ({0: (2, 3, 0, 0), 6: (100, 1)}, "no latitude/longitude"),
    ],
    ids=["no-tags", "null-island", "out-of-range", "nan", "bad-ref", "alt-only"],
)
def test_unusable_gps(tmp_path: Path, gps: dict[int, object], fragment: str) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "good.jpg", 30.0, -90.0, seed=1)
    make_photo(folder / "bad.jpg", gps=gps, seed=2)
    work = WorkDir(tmp_path / "out")
    summary = _run(folder, work)
    rec = _by_name(work)["bad.jpg"]
    assert rec.status == "no_gps" and rec.reason is not None and fragment in rec.reason
    assert rec.lat is None and rec.lon is None
    assert summary["no_gps"] == 1 and summary["ok"] == 1
    feat = next(
        f
        for f in json.loads(work.images_geojson.read_text())["features"]
        if f["properties"]["image"] == "bad.jpg"
    )
    assert feat["geometry"] is None


def test_capture_time_subseconds_offset_and_order(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    # Names in reverse of capture order: records must come back sorted by time.
    make_photo(
        folder / "a.jpg",
        1.0,
        1.0,
        time="2020:01:01 10:00:02",
        subsec="250",
        offset="+02:00",
        seed=1,
    )
    make_photo(
        folder / "b.jpg", 1.0, 1.1, time="2020:01:01 10:00:01", subsec="5", offset="+02:00", seed=2
    )
    make_photo(folder / "c.jpg", 1.0, 1.2, time=None, seed=3)
    _run(folder, work)
    recs = load_photos(work)
    assert [r.image for r in recs] == ["b.jpg", "a.jpg", "c.jpg"]
    assert recs[0].time == "2020-01-01T10:00:01.5+02:00"
    assert recs[1].time == "2020-01-01T10:00:02.250+02:00"
    assert recs[2].time is None


def test_optics_sensor_width_and_35mm(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    # 64 px over 6.4 mm: 10 px/mm = 254 px/inch (unit 2), or 10 px/mm with unit 4 (mm).
    make_photo(folder / "inch.jpg", 1.0, 1.0, focal_mm=8.0, focal_plane_x_res=254.0, seed=1)
    make_photo(
        folder / "mm.jpg",
        1.0,
        1.1,
        focal_mm=8.0,
        focal_plane_x_res=10.0,
        focal_plane_unit=4,
        seed=2,
    )
    make_photo(folder / "eq.jpg", 1.0, 1.2, focal_mm=4.0, focal_35mm=28, seed=3)
    make_photo(folder / "rot.jpg", 1.0, 1.3, orientation=6, seed=4)
    _run(folder, work)
    recs = _by_name(work)
    for name in ("inch.jpg", "mm.jpg"):
        r = recs[name]
        assert r.sensor_width_mm == pytest.approx(6.4, rel=1e-6)
        assert r.focal_px == pytest.approx(8.0 / 6.4 * 64)
        diag = 6.4 * math.hypot(1, 48 / 64)
        assert r.focal_35mm == pytest.approx(8.0 * math.hypot(36, 24) / diag)
    eq = recs["eq.jpg"]
    assert eq.focal_35mm == 28 and eq.sensor_width_mm is None
    assert eq.focal_px == pytest.approx(28 / math.hypot(36, 24) * math.hypot(64, 48))
    assert recs["rot.jpg"].orientation == 6


def test_tiff_and_case_insensitive_extensions_recursive(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "A.JPG", 1.0, 1.0, seed=1)
    make_photo(folder / "sub" / "deeper" / "b.JpEg", 1.0, 1.1, seed=2)
    make_photo(folder / "c.TIF", 1.0, 1.2, seed=3)
    make_photo(folder / "d.tiff", 1.0, 1.3, seed=4)
    (folder / "notes.txt").write_text("not a photo")
    make_photo(folder / ".hidden" / "e.jpg", 1.0, 1.4, seed=5)
    summary = _run(folder, work)
    recs = _by_name(work)
    # The text file is listed (ignored, with a reason), the hidden folder is left out.
    assert set(recs) == {"A.JPG", "sub/deeper/b.JpEg", "c.TIF", "d.tiff", "notes.txt"}
    assert recs["notes.txt"].status == "ignored" and "not a photo (.txt" in (
        recs["notes.txt"].reason or ""
    )
    assert summary["ok"] == 4 and summary["photos"] == 4 and summary["ignored"] == 1
    assert summary["entries"] == 5
    assert recs["c.TIF"].lat == pytest.approx(1.0) and recs["c.TIF"].lon == pytest.approx(1.2)
    flat = ingest(folder, WorkDir(tmp_path / "flat"), IngestSettings(recursive=False))
    assert flat["photos"] == 3
    # The sub-folder not searched is accounted for too.
    assert flat["ignored"] == 2


def test_corrupt_truncated_and_empty_files(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "good.jpg", 30.0, -90.0, seed=1)
    truncate(make_photo(folder / "cut.jpg", 30.0, -90.1, size=(256, 192), seed=2), 0.5)
    (folder / "garbage.jpg").write_bytes(b"this is not a JPEG at all" * 10)
    (folder / "empty.jpg").write_bytes(b"")
    truncate(make_photo(folder / "cut.tif", 30.0, -90.2, size=(128, 96), seed=3), 0.6)
    summary = _run(folder, work)
    recs = _by_name(work)
    assert recs["good.jpg"].ok
    for name, fragment in [
        ("cut.jpg", "truncated"),
        ("garbage.jpg", "not a readable image"),
        ("empty.jpg", "empty file"),
        ("cut.tif", ""),
    ]:
        assert recs[name].status == "unreadable", name
        assert recs[name].reason and fragment in recs[name].reason
    assert summary["unreadable"] == 4 and summary["ok"] == 1


def test_duplicates_keep_first_copy(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    original = make_photo(folder / "a.jpg", 30.0, -90.0, seed=1)
    (folder / "copy").mkdir()
    shutil.copyfile(original, folder / "copy" / "a.jpg")
    shutil.copyfile(original, folder / "z.jpg")
    summary = _run(folder, work)
    recs = _by_name(work)
    assert recs["a.jpg"].ok
    assert recs["copy/a.jpg"].status == recs["z.jpg"].status == "duplicate"
    assert recs["z.jpg"].reason == "same content as a.jpg"
    assert summary["duplicate"] == 2
    kept = ingest(folder, WorkDir(tmp_path / "all"), IngestSettings(skip_duplicates=False))
    assert kept["ok"] == 3


def test_empty_folder_is_an_input_error(tmp_path: Path, work: WorkDir) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("no photos here")
    with pytest.raises(InputError, match="no photos"):
        _run(tmp_path / "empty", work)
    assert not work.images_geojson.exists()
    with pytest.raises(InputError, match="not found"):
        _run(tmp_path / "missing", work)


def test_no_usable_photo_writes_then_raises(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", seed=1)
    make_photo(folder / "b.jpg", seed=2)
    with pytest.raises(InputError, match="none has GPS EXIF.*--ladi-metadata"):
        _run(folder, work)
    recs = load_photos(work)
    assert [r.status for r in recs] == ["no_gps", "no_gps"]
    assert usable_photos(work) == []


def _write_ladi_csv(path: Path, rows: list[dict[str, str]]) -> Path:
    cols = [
        "",
        "uuid",
        "timestamp",
        "gps_lat",
        "gps_lon",
        "gps_alt",
        "file_size",
        "width",
        "height",
        "s3_path",
        "url",
    ]
    lines = [",".join(cols)]
    for i, row in enumerate(rows):
        lines.append(",".join([str(i)] + [row.get(c, "") for c in cols[1:]]))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_ladi_metadata_fills_missing_gps(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "exif.jpg", 30.45, -91.18, 300.0, seed=1)
    make_photo(folder / "DSC_0001_abc.jpg", time=None, seed=2)
    make_photo(folder / "from_s3.jpg", seed=3)
    make_photo(folder / "unlisted.jpg", seed=4)
    make_photo(folder / "bad_row.jpg", seed=5)
    base = "https://ladi.s3-us-west-2.amazonaws.com/Images/FEMA_CAP/1/2/"
    csv_path = _write_ladi_csv(
        tmp_path / "meta.csv",
        [
            {
                "timestamp": "2016-08-15 14:07:06",
                "gps_lat": "30.4600",
                "gps_lon": "-91.1900",
                "gps_alt": "450.0",
                "url": base + "DSC_0001_abc.jpg",
                "s3_path": "s3://ladi/x/DSC_0001_abc.jpg",
            },
            {"gps_lat": "30.47", "gps_lon": "-91.2", "s3_path": "s3://ladi/Images/y/from_s3.jpg"},
            {"gps_lat": "", "gps_lon": "", "url": base + "bad_row.jpg"},
            # EXIF GPS wins over the CSV.
            {"gps_lat": "10.0", "gps_lon": "10.0", "url": base + "exif.jpg"},
        ],
    )
    summary = _run(folder, work, ladi_metadata=csv_path)
    recs = _by_name(work)
    ladi = recs["DSC_0001_abc.jpg"]
    assert ladi.ok and ladi.gps_source == "ladi"
    assert (ladi.lat, ladi.lon, ladi.alt) == pytest.approx((30.46, -91.19, 450.0))
    assert ladi.time == "2016-08-15T14:07:06"
    assert recs["from_s3.jpg"].ok and recs["from_s3.jpg"].alt is None
    assert recs["exif.jpg"].gps_source == "exif" and recs["exif.jpg"].lat == pytest.approx(30.45)
    assert recs["unlisted.jpg"].status == "no_gps"
    assert "not listed in the LADI metadata" in (recs["unlisted.jpg"].reason or "")
    assert recs["bad_row.jpg"].status == "no_gps" and "no gps_lat" in (
        recs["bad_row.jpg"].reason or ""
    )
    assert summary["gps_from_ladi"] == 2 and summary["ok"] == 3


def test_ladi_csv_errors(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", seed=1)
    bad = tmp_path / "bad.csv"
    bad.write_text("name,lat,lon\na.jpg,1,2\n")
    with pytest.raises(InputError, match="lacks column"):
        _run(folder, work, ladi_metadata=bad)
    no_name = tmp_path / "no_name.csv"
    no_name.write_text("gps_lat,gps_lon\n1,2\n")
    with pytest.raises(InputError, match="url"):
        _run(folder, work, ladi_metadata=no_name)
    ambiguous = _write_ladi_csv(
        tmp_path / "amb.csv",
        [
            {"gps_lat": "1", "gps_lon": "2", "url": "http://x/a.jpg"},
            {"gps_lat": "3", "gps_lon": "4", "url": "http://y/a.jpg"},
        ],
    )
    with pytest.raises(InputError, match="no usable photos"):
        _run(folder, work, ladi_metadata=ambiguous)
    assert "more than once" in (_by_name(work)["a.jpg"].reason or "")


def test_output_folder_inside_photo_folder_is_not_ingested(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", 1.0, 1.0, seed=1)
    work = WorkDir(folder / "out")
    make_photo(work.cam_dir / "a.jpg.jpg", 1.0, 1.0, seed=2)  # A CAM overlay from a previous run.
    summary = _run(folder, work)
    assert summary["photos"] == 1


def test_resume_after_crash(
    tmp_path: Path, photo_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A crash half way leaves no images.geojson and no marker; the rerun redoes the stage."""
    work = WorkDir(tmp_path / "out")
    settings = Settings()
    real_read = ingest_mod._read_photo
    calls = {"n": 0}

    def crashing(path: Path, rel: str, *args: object):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt  # The user pressed Ctrl-C on the second photo.
        return real_read(path, rel, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(ingest_mod, "_read_photo", crashing)
    with pytest.raises(KeyboardInterrupt):
        pipeline.stage_ingest(work, photo_dir, settings)
    assert not work.images_geojson.exists()
    assert work.marker("ingest") is None
    assert not list(work.root.glob(".images*"))  # No temporary file left behind.

    monkeypatch.setattr(ingest_mod, "_read_photo", real_read)
    first = pipeline.stage_ingest(work, photo_dir, settings)
    assert not first.skipped and first.summary["ok"] == 3
    again = pipeline.stage_ingest(work, photo_dir, settings)
    assert again.skipped and again.summary["ok"] == 3
    # A new photo changes the folder signature: ingest runs again.
    make_photo(
        photo_dir / "IMG_0003.jpg", 30.4524, -91.1862, 303.0, time="2016:08:15 12:00:03", seed=9
    )
    third = pipeline.stage_ingest(work, photo_dir, settings)
    assert not third.skipped and third.summary["ok"] == 4


def test_real_seneca_photos(shared_data: Path, tmp_path: Path) -> None:
    images = shared_data / "seneca" / "images"
    if not images.is_dir():
        pytest.skip(f"{images} is absent")
    work = WorkDir(tmp_path / "out")
    summary = ingest(images, work, IngestSettings())
    assert summary["photos"] == 167 and summary["ok"] == 167 and summary["with_gps"] == 167
    recs = load_photos(work)
    assert len(recs) == 167
    for r in recs:
        # Seneca County, Ohio; 274-292 m above sea level; a Canon PowerShot at 1600x1200.
        assert r.lat is not None and r.lon is not None and r.alt is not None
        assert 41.03 < r.lat < 41.04 and -83.31 < r.lon < -83.30
        assert 260 < r.alt < 300
        assert r.model == "Canon PowerShot ELPH 300 HS" and (r.width, r.height) == (1600, 1200)
        assert r.focal_mm == pytest.approx(4.3) and r.sensor_width_mm is not None
        assert r.time is not None and r.time.startswith("2013-06-04T")
    times = [r.time for r in recs]
    assert times == sorted(times)
    west, south, east, north = summary["bbox"]  # type: ignore[misc]
    # About 430 m x 415 m.
    assert 300 < (east - west) * 111_320 * math.cos(math.radians(41.036)) < 600
    assert 300 < (north - south) * 110_950 < 600


def test_capture_time_fallbacks(tmp_path: Path, work: WorkDir) -> None:
    """No DateTimeOriginal: the GPS UTC date/time; a '0000:00:00' placeholder is no time."""
    folder = tmp_path / "images"
    gps = gps_ifd(30.0, -90.0)
    gps[piexif.GPSIFD.GPSDateStamp] = "2016:08:15"
    gps[piexif.GPSIFD.GPSTimeStamp] = ((17, 1), (5, 1), (305, 10))
    make_photo(folder / "gps_time.jpg", gps=gps, time=None, seed=1)
    make_photo(folder / "placeholder.jpg", 30.0, -90.1, time="0000:00:00 00:00:00", seed=2)
    _run(folder, work)
    recs = _by_name(work)
    assert recs["gps_time.jpg"].time == "2016-08-15T17:05:30.500000+00:00"
    assert recs["placeholder.jpg"].time is None and recs["placeholder.jpg"].ok


def test_damaged_exif_is_no_gps_with_reason(tmp_path: Path, work: WorkDir) -> None:
    from PIL import Image

    folder = tmp_path / "images"
    make_photo(folder / "good.jpg", 30.0, -90.0, seed=1)
    img = Image.new("RGB", (32, 24), (10, 20, 30))
    # A TIFF header announcing 5 IFD entries that are not there.
    img.save(
        folder / "damaged.jpg",
        exif=b"Exif\x00\x00MM\x00\x2a\x00\x00\x00\x08\x00\x05" + b"\x00" * 10,
    )
    _run(folder, work)
    rec = _by_name(work)["damaged.jpg"]
    assert rec.status == "no_gps" and "EXIF is damaged" in (rec.reason or "")
    assert rec.width == 32  # the pixels themselves are fine


def test_real_ladi_metadata(shared_data: Path, tmp_path: Path) -> None:
    """The real LADI CSV places photos named like its rows (the LADI pixels are not available)."""
    csv_path = shared_data / "ladi" / "flood_tiny_metadata.csv"
    if not csv_path.is_file():
        pytest.skip(f"{csv_path} is absent")
    rows = ingest_mod.read_ladi_metadata(csv_path)
    assert len(rows) > 1000
    placed = [(name, row) for name, row in rows.items() if row.lat is not None and not row.problem][
        :3
    ]
    assert len(placed) == 3
    folder = tmp_path / "images"
    for i, (name, _) in enumerate(placed):
        make_photo(folder / name, time=None, seed=i)
    work = WorkDir(tmp_path / "out")
    summary = ingest(folder, work, IngestSettings(), ladi_metadata=csv_path)
    assert summary["ok"] == 3 and summary["gps_from_ladi"] == 3
    recs = _by_name(work)
    for name, row in placed:
        assert recs[name].gps_source == "ladi"
        assert (recs[name].lat, recs[name].lon) == pytest.approx((row.lat, row.lon))
        assert recs[name].time is not None


def test_damaged_bytes_never_raise(tmp_path: Path, work: WorkDir) -> None:
    """Random byte damage anywhere in a JPEG or TIFF gives a record with a status, never a crash."""
    import random

    rng = random.Random(1)
    folder = tmp_path / "images"
    make_photo(folder / "good.jpg", 30.0, -90.0, seed=0)
    for suffix in (".jpg", ".tif"):
        base = make_photo(tmp_path / f"base{suffix}", 30.0, -90.0, 10.0, seed=1).read_bytes()
        for i in range(15):
            data = bytearray(base)
            for _ in range(rng.randint(1, 12)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            (folder / f"damaged_{i}{suffix}").write_bytes(
                bytes(data[: rng.randrange(20, len(data))])
            )
    summary = _run(folder, work)
    recs = load_photos(work)
    assert summary["photos"] == len(recs) == 31
    assert all(r.status in ingest_mod.STATUSES for r in recs)
    assert all(r.reason for r in recs if not r.ok)
    assert summary["unreadable"] > 0


# -- property-based fuzzing (Hypothesis): photo bytes and EXIF GPS IFDs ----------------------
# Fixed seed and small budgets in `make test` (the "fast" profile of conftest.py: derandomize,
# no deadline); HYPOTHESIS_PROFILE=long runs 20x the examples with random seeds.

# hypothesis is in the dev extra with pytest itself: imported at the top, never skipped.


def fuzz_budget(fast: int) -> Any:
    return hyp_settings(
        max_examples=20 * fast if long_run() else fast,
        deadline=None,
        derandomize=not long_run(),
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )


def _check_listing(folder: Path, settings: IngestSettings | None = None) -> list[PhotoRecord]:
    """Run ingest: only InputError may escape; every file is listed once with a valid status."""
    import tempfile

    with tempfile.TemporaryDirectory() as out:
        work = WorkDir(Path(out) / "run")
        try:
            summary = ingest(folder, work, settings or IngestSettings())
        except InputError as exc:
            assert "no usable photos" in str(exc), exc
            summary = None
        recs = load_photos(work)
    names = sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    assert sorted(r.image for r in recs) == names
    for r in recs:
        assert r.status in ingest_mod.STATUSES
        assert r.ok or r.reason, r
        if r.ok:
            assert r.lat is not None and r.lon is not None
            assert math.isfinite(r.lat) and -90 <= r.lat <= 90
            assert math.isfinite(r.lon) and -180 <= r.lon <= 180
            assert r.alt is None or math.isfinite(r.alt)
    if summary is not None:
        assert summary["photos"] == len(recs)
    return recs


_BASES: dict[str, bytes] = {}


def _base(fmt: str) -> bytes:
    if fmt not in _BASES:
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            path = make_photo(Path(tmp) / f"b.{fmt.lower()}", 30.5, -91.2, 12.0, fmt=fmt)
            _BASES[fmt] = path.read_bytes()
    return _BASES[fmt]


@st.composite
def damaged_photo(draw: st.DrawFn) -> tuple[str, bytes]:
    fmt = draw(st.sampled_from(["JPEG", "PNG", "TIFF"]))
    data = bytearray(_base(fmt))
    kind = draw(st.sampled_from(["flip", "truncate", "splice", "noise"]))
    if kind == "noise":
        data = bytearray(draw(st.binary(min_size=0, max_size=600)))
    else:
        for _ in range(draw(st.integers(1, 8))):
            at = draw(st.integers(0, len(data) - 1))
            if kind == "splice":
                chunk = draw(st.binary(min_size=1, max_size=16))
                data[at:at] = chunk
            else:
                data[at] = draw(st.integers(0, 255))
        if kind == "truncate":
            data = data[: draw(st.integers(0, len(data)))]
    ext = {"JPEG": ".jpg", "PNG": ".png", "TIFF": ".tif"}[fmt]
    return ext, bytes(data)


@fuzz_budget(120)
@given(photos=st.lists(damaged_photo(), min_size=1, max_size=3))
def test_fuzzed_photo_bytes_are_listed_never_raise(photos: list[tuple[str, bytes]]) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "images"
        folder.mkdir()
        for i, (ext, data) in enumerate(photos):
            (folder / f"p{i}{ext}").write_bytes(data)
        before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.iterdir()}
        _check_listing(folder, IngestSettings(max_pixels=4_000_000))
        after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in folder.iterdir()}
        assert after == before  # input photos are only read


def _value(typ: int, draw: st.DrawFn, count: int) -> bytes:
    """``count`` values of TIFF type ``typ``, from the awkward corners (0/0, negative, inf)."""
    out = b""
    for _ in range(count):
        if typ in (5, 10):  # RATIONAL / SRATIONAL
            lo, hi = (-(2**31), 2**31 - 1) if typ == 10 else (0, 2**32 - 1)
            num = draw(st.sampled_from([0, 1, 30, 59, 89, 180, 10**6, hi]) | st.integers(lo, hi))
            den = draw(st.sampled_from([0, 1, 60, 3600, 10**6]) | st.integers(lo, hi))
            out += struct.pack("<ii" if typ == 10 else "<II", num, den)
        elif typ in (11, 12):  # FLOAT / DOUBLE
            x = draw(st.floats(allow_nan=True, allow_infinity=True, width=32 if typ == 11 else 64))
            out += struct.pack("<f" if typ == 11 else "<d", x)
        else:
            out += draw(st.binary(min_size=TYPE_SIZE.get(typ, 1), max_size=TYPE_SIZE.get(typ, 1)))
    return out


@st.composite
def gps_entry(draw: st.DrawFn) -> tuple[int, int, int, bytes]:
    tag = draw(st.sampled_from([1, 2, 3, 4, 5, 6, 7, 29]) | st.integers(0, 40))
    typ = draw(st.sampled_from([2, 5, 10, 12]) | st.integers(0, 14))
    count = draw(st.integers(0, 5))
    if draw(st.booleans()):
        payload = _value(typ, draw, count)
    else:  # a count that does not match the payload, or one far past the end
        payload = draw(st.binary(max_size=40))
        count = draw(st.sampled_from([count, 2**16, 2**32 - 1]))
    return tag, typ, count, payload


#: IFD0 / EXIF IFD tags ingest reads: make, model, orientation, times, optics.
_OTHER_TAGS = [0x010F, 0x0110, 0x0112, 0x0132, 0x9003, 0x9010, 0x9011, 0x9291, 0x920A, 0xA405]
_OTHER_TAGS += [0xA002, 0xA20E, 0xA210]


@st.composite
def other_entry(draw: st.DrawFn) -> tuple[int, int, int, bytes]:
    tag = draw(st.sampled_from(_OTHER_TAGS))
    _, typ, count, payload = draw(gps_entry())
    return tag, typ, count, payload


@fuzz_budget(150)
@given(
    entries=st.lists(gps_entry(), max_size=8),
    keep_good=st.booleans(),
    fmt=st.sampled_from(["JPEG", "PNG"]),
    ifd0=st.lists(other_entry(), max_size=4),
    exif=st.none() | st.lists(other_entry(), max_size=6),
)
def test_fuzzed_gps_ifds_give_a_status_never_raise(
    entries: list[tuple[int, int, int, bytes]],
    keep_good: bool,
    fmt: str,
    ifd0: list[tuple[int, int, int, bytes]],
    exif: list[tuple[int, int, int, bytes]] | None,
) -> None:
    """GPS IFDs with 0/0, negative, infinite values, wrong types and counts (and damaged
    IFD0 / EXIF tags beside them) give ok or no_gps with a reason, never an exception."""
    import tempfile

    gps = ([*GOOD, *entries] if keep_good else entries)[:12]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp) / "images"
        write_with_exif(folder / f"p.{fmt.lower()}", raw_exif(gps, ifd0=ifd0, exif=exif), fmt)
        (rec,) = _check_listing(folder)
        assert rec.status in ("ok", "no_gps"), rec.reason  # the pixels are fine
        if not entries and keep_good and not ifd0 and not exif:
            assert rec.ok and rec.lat == pytest.approx(30.5) and rec.lon == pytest.approx(-91.25)


@fuzz_budget(200)
@given(names=st.lists(st.text(min_size=1, max_size=40).filter(lambda s: s != "."), max_size=6))
def test_output_names_never_collide(names: list[str]) -> None:
    """Two photos share a mask or overlay name only when their paths are equal up to case
    (which ingest flags as name_conflict); every name is one safe path component."""
    for form in (WorkDir.mask_name, WorkDir.cam_overlay_name):
        seen: dict[str, str] = {}
        for name in names:
            out = form(name)
            assert "/" not in out and not out.startswith(".") and len(out.encode()) <= 255
            other = seen.setdefault(out.casefold(), name)
            assert other.casefold() == name.casefold(), (other, name, out)
