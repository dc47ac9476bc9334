"""The report stage on a synthetic run folder: map.html (offline, escaped, layers) and figures."""

from __future__ import annotations

import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from damagemap import pipeline  # noqa: E402
from damagemap.config import Settings  # noqa: E402
from damagemap.geo import write_geojson  # noqa: E402
from damagemap.report import write_report  # noqa: E402
from damagemap.report.figures import grid_cells  # noqa: E402
from damagemap.report.webmap import safe_json  # noqa: E402
from damagemap.workdir import WorkDir  # noqa: E402
from report_fixtures import EVIL_NAME, EXPECTED_LAYERS, NAMES, make_run  # noqa: E402

#: URLs that may appear in the page as text: links the user can click (attribution) and the
#: opt-in basemap template. None of them is fetched to render the page.
ALLOWED_URLS = {
    "https://tile.openstreetmap.org/{z}/{x}/{y}.png",
    "https://www.openstreetmap.org/copyright",
    "https://leafletjs.com",
    "http://www.w3.org/2000/svg",
    # Comments in leaflet.css.
    "https://bugs.chromium.org/p/chromium/issues/detail?id=600120",
    "https://bugzilla.mozilla.org/show_bug.cgi?id=888319",
}


def page_data(html: str) -> dict:
    m = re.search(r'<script type="application/json" id="damagemap-data">(.*?)</script>', html, re.S)
    assert m, "data element missing"
    return json.loads(m.group(1))


@pytest.fixture(scope="module")
def evaluated_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[WorkDir, dict]:
    work = make_run(tmp_path_factory.mktemp("evaluated"), method="cam")
    return work, write_report(work)


def test_map_is_self_contained(evaluated_run: tuple[WorkDir, dict]) -> None:
    work, _ = evaluated_run
    html = work.map_html.read_text(encoding="utf-8")
    assert "<script src" not in html.lower() and "<link" not in html.lower()
    for url in re.findall(r"url\(([^)]*)\)", html):
        assert url.strip("'\"").startswith(("data:", "#")), url
    urls = {u.rstrip("\\\"'") for u in re.findall(r"https?://[^\s\"'<>)]+", html)}
    assert urls <= ALLOWED_URLS, urls - ALLOWED_URLS
    assert "L.map(" in html and "Leaflet 1.9.4" in html  # Leaflet inlined, not linked.
    # A few MB at most.
    assert len(html) < 5_000_000


def test_map_layers_and_counts(evaluated_run: tuple[WorkDir, dict]) -> None:
    work, result = evaluated_run
    assert result["layers"] == EXPECTED_LAYERS
    data = page_data(work.map_html.read_text(encoding="utf-8"))
    assert {
        layer["id"]: len(layer["geojson"]["features"]) for layer in data["layers"]
    } == EXPECTED_LAYERS
    photos = next(layer for layer in data["layers"] if layer["id"] == "photos")
    titles = [f["properties"]["title"] for f in photos["geojson"]["features"]]
    assert titles == NAMES  # the photo without GPS is not drawn
    # Every drawn photo has a thumbnail (CAM overlay) and its probability in the popup rows.
    for f in photos["geojson"]["features"]:
        assert f["properties"]["thumb"] in data["thumbs"]
        assert ["Damage probability", f"{0.91:.3g}"] in photos["geojson"]["features"][0][
            "properties"
        ]["rows"]
    filtered = next(layer for layer in data["layers"] if layer["id"] == "filtered_footprints")
    rows = dict(map(tuple, filtered["geojson"]["features"][0]["properties"]["rows"]))
    assert rows["Footprint"].startswith("too_large")
    damage = next(layer for layer in data["layers"] if layer["id"] == "damage")
    assert ["Votes (damage photos)", "2"] in damage["geojson"]["features"][0]["properties"]["rows"]
    summary = dict(map(tuple, data["summary"]))
    assert summary["Photos"] == "7" and summary["Used (after filters)"] == "4"
    assert summary["SfM + CAM (ours)"] == "precision 88.0%, recall 50.0%"


def test_reference_is_reprojected_to_wgs84(evaluated_run: tuple[WorkDir, dict]) -> None:
    work, _ = evaluated_run
    data = page_data(work.map_html.read_text(encoding="utf-8"))
    ref = next(layer for layer in data["layers"] if layer["id"] == "reference")
    lon, lat = ref["geojson"]["features"][0]["geometry"]["coordinates"][0][0]
    assert -91.2 < lon < -91.17 and 30.45 < lat < 30.46


def test_hostile_file_name_is_escaped(evaluated_run: tuple[WorkDir, dict]) -> None:
    work, _ = evaluated_run
    html = work.map_html.read_text(encoding="utf-8")
    assert EVIL_NAME not in html
    assert "<script>alert" not in html
    assert html.lower().count("<script") == 3  # data, Leaflet, page script: nothing injected
    assert EVIL_NAME in json.dumps(page_data(html), ensure_ascii=False)
    assert "\\u003c/script\\u003e" in safe_json("</script>")


def test_figures_are_written(evaluated_run: tuple[WorkDir, dict]) -> None:
    work, result = evaluated_run
    names = sorted(Path(p).name for p in result["figures"])
    assert names == [
        "estimates.png",
        "photos_map.png",
        "polygon_tracing.png",
        "sensitivity_grid.png",
    ]
    for p in result["figures"]:
        with Image.open(p) as img:
            assert img.format == "PNG" and img.width > 300 and img.height > 150
            assert img.convert("L").getextrema()[0] < img.convert("L").getextrema()[1]
    assert not list(work.figures_dir.glob(".*"))  # no temporary files left behind


def test_report_without_evaluation(tmp_path: Path) -> None:
    work = make_run(tmp_path, evaluated=False)
    result = write_report(work)
    assert result["evaluated"] is False
    assert "reference" not in result["layers"] and result["layers"]["damage"] == 2
    assert sorted(Path(p).name for p in result["figures"]) == [
        "estimates.png",
        "photos_map.png",
        "polygon_tracing.png",
    ]
    summary = dict(map(tuple, page_data(work.map_html.read_text(encoding="utf-8"))["summary"]))
    assert not any(key.endswith("(ours)") for key in summary)


@pytest.mark.parametrize(
    ("method", "label", "polygons"),
    [
        ("segment", "SfM + segment", "Segmentation polygons"),
        ("cam", "SfM + CAM", "CAM polygons"),
        (None, "SfM + detections", "Detected polygons"),
    ],
)
def test_estimate_c_is_named_after_the_detector(
    tmp_path: Path, method: str | None, label: str, polygons: str
) -> None:
    """The map and the PDF name estimate (c) after detections.json's model.method (an
    imported detections file has none)."""
    work = make_run(tmp_path, method=method)
    write_report(work)
    data = page_data(work.map_html.read_text(encoding="utf-8"))
    summary = dict(map(tuple, data["summary"]))
    assert summary[f"{label} (ours)"] == "precision 88.0%, recall 50.0%"
    damage = next(layer for layer in data["layers"] if layer["id"] == "damage")
    assert damage["name"] == f"Damage: {label} (colour = votes)"
    photos = next(layer for layer in data["layers"] if layer["id"] == "photos")
    rows = dict(map(tuple, photos["geojson"]["features"][0]["properties"]["rows"]))
    assert polygons in rows
    others = {"SfM + CAM", "SfM + segment", "SfM + detections"} - {label}
    page = json.dumps(data)
    assert not any(o in page for o in others)
    text = _pdf_text(work.report_pdf)
    if text is not None:
        assert f"{label} (ours)" in text and not any(o in text for o in others)


def test_stale_evaluation_after_a_failed_reevaluation_is_not_shown(tmp_path: Path) -> None:
    """A failed re-evaluation removes the marker; the old evaluation.json must not be reported."""
    work = make_run(tmp_path)
    work.invalidate("evaluate")
    assert work.evaluation_json.exists()
    result = write_report(work)
    assert result["evaluated"] is False
    assert "reference" not in result["layers"]


def test_report_with_only_images(tmp_path: Path) -> None:
    """A run whose later stages wrote nothing still gets a (sparse) map, never a crash."""
    work = WorkDir(tmp_path / "out")
    write_geojson(
        work.images_geojson,
        [
            {
                "type": "Feature",
                "geometry": None,
                "properties": {"image": "a.jpg", "status": "no_gps"},
            }
        ],
    )
    result = write_report(work)
    assert work.map_html.is_file()
    assert result["layers"]["photos"] == 0 and result["figures"] == []


def test_reference_missing_is_not_fatal(tmp_path: Path) -> None:
    work = make_run(tmp_path)
    run = json.loads(work.run_json.read_text())
    run["reference"] = str(tmp_path / "gone.gpkg")
    work.write_json(work.run_json, run)
    result = write_report(work)
    assert "reference" not in result["layers"] and result["evaluated"] is True


def test_stage_report_through_pipeline(tmp_path: Path) -> None:
    work = make_run(tmp_path)
    res = pipeline.stage_report(work, Settings())
    assert not res.skipped and work.marker("report") is not None
    assert res.summary["layers"] == EXPECTED_LAYERS


def test_grid_cells_accepts_list_rows() -> None:
    cells = grid_cells(
        [
            {
                "gamma_area": 5,
                "gamma_aspect": 4,
                "footprints": {"precision": 0.8},
                "cam": {"precision": 0.88},
            }
        ]
    )
    assert cells == {(4.0, 5.0): {"footprints": 0.8, "cam": 0.88}}


def test_report_when_photo_folder_moved(tmp_path: Path) -> None:
    """Thumbnails and the tracing figure fall back to the CAM overlays in OUT/cam/."""
    import shutil

    work = make_run(tmp_path)
    shutil.rmtree(tmp_path / "images")
    result = write_report(work)
    assert any(p.endswith("polygon_tracing.png") for p in result["figures"])
    data = page_data(work.map_html.read_text(encoding="utf-8"))
    photos = next(layer for layer in data["layers"] if layer["id"] == "photos")
    assert all(f["properties"]["thumb"] in data["thumbs"] for f in photos["geojson"]["features"])


# -- report.pdf -------------------------------------------------------------------------------


def _pdf_text(path: Path) -> str | None:
    import shutil
    import subprocess

    if shutil.which("pdftotext") is None:
        return None
    return subprocess.run(
        ["pdftotext", "-layout", str(path), "-"], check=True, capture_output=True, text=True
    ).stdout


def test_report_pdf_has_every_section(evaluated_run: tuple[WorkDir, dict]) -> None:
    from damagemap import __version__

    work, result = evaluated_run
    data = work.report_pdf.read_bytes()
    assert data.startswith(b"%PDF-") and data.rstrip().endswith(b"%%EOF")
    pages = len(re.findall(rb"/Type\s*/Page\b", data))
    assert pages >= 4  # summary, map figure, evaluation, settings
    assert result["pdf_sections"] == [
        "estimates",
        "counts",
        "method",
        "map",
        "evaluation",
        "settings",
        "version",
    ]
    text = _pdf_text(work.report_pdf)
    if text is None:
        pytest.skip("pdftotext not installed: PDF structure checked only")
    for needle in (
        "The three estimates",
        "SfM + CAM (ours)",
        "88.0%",  # the CAM precision of the fixture's evaluation
        "Counts per status",
        "Method",
        "Evaluation",
        "gamma_area x gamma_aspect",
        "Settings and software version",
        f"damagemap {__version__}",
    ):
        assert needle in text, needle
    assert "acres" in text and "ha" in text


def test_report_pdf_without_evaluation(tmp_path: Path) -> None:
    work = make_run(tmp_path, evaluated=False)
    result = write_report(work)
    assert "evaluation" not in result["pdf_sections"] and "map" in result["pdf_sections"]
    text = _pdf_text(work.report_pdf)
    if text is not None:
        assert "n/a" in text and "Gamma" not in text


# -- offline basemap ---------------------------------------------------------------------------


def _tile_png(z: int, x: int, y: int) -> bytes:
    import io

    buf = io.BytesIO()
    Image.new("RGB", (256, 256), (40 + z * 5, (x * 7) % 255, (y * 11) % 255)).save(buf, "PNG")
    return buf.getvalue()


def _tiles_over(
    bounds: tuple[float, float, float, float], zooms: range
) -> list[tuple[int, int, int]]:
    from damagemap.report.basemap import tile_range

    out = []
    for z in zooms:
        x0, y0, x1, y1 = tile_range(bounds, z)
        out += [(z, x, y) for x in range(x0 - 1, x1 + 2) for y in range(y0 - 1, y1 + 2)]
    return out


def test_offline_basemap_from_mbtiles_and_xyz(tmp_path: Path) -> None:
    import sqlite3

    from damagemap.errors import InputError
    from damagemap.report.inputs import load_outputs
    from damagemap.report.webmap import build_page_data, initial_view

    work = make_run(tmp_path)
    out = load_outputs(work)
    view = initial_view(out)
    assert view is not None
    tiles = _tiles_over(view, range(12, 17))
    mbtiles = tmp_path / "base.mbtiles"
    con = sqlite3.connect(mbtiles)
    con.execute("CREATE TABLE metadata (name TEXT, value TEXT)")
    con.execute(
        "CREATE TABLE tiles (zoom_level INT, tile_column INT, tile_row INT, tile_data BLOB)"
    )
    con.execute("INSERT INTO metadata VALUES ('attribution', 'Test tiles')")
    for z, x, y in tiles:  # MBTiles rows are TMS (from the south)
        con.execute(
            "INSERT INTO tiles VALUES (?, ?, ?, ?)", (z, x, 2**z - 1 - y, _tile_png(z, x, y))
        )
    con.commit()
    con.close()
    xyz = tmp_path / "xyz"
    for z, x, y in tiles:
        (xyz / str(z) / str(x)).mkdir(parents=True, exist_ok=True)
        (xyz / str(z) / str(x) / f"{y}.png").write_bytes(_tile_png(z, x, y))

    for source in (mbtiles, xyz):
        page = build_page_data(out, str(source), max_tiles=40)
        embedded = page["offline_tiles"]
        assert embedded is not None and 0 < len(embedded["tiles"]) <= 40
        assert all(u.startswith("data:image/png;base64,") for u in embedded["tiles"].values())
        assert embedded["maxZoom"] <= 16 and embedded["minZoom"] >= 12
        z, x, y = (int(v) for v in next(iter(embedded["tiles"])).split("/"))
        assert embedded["tiles"][f"{z}/{x}/{y}"].endswith(
            __import__("base64").b64encode(_tile_png(z, x, y)).decode()
        )
    assert build_page_data(out, str(mbtiles))["offline_tiles"]["attribution"] == "Test tiles"
    # Through the stage: the page embeds the tiles and still makes no outside request.
    settings = Settings.load(overrides={"localize.basemap": str(mbtiles)})
    result = write_report(work, settings.localize)
    assert result["basemap_tiles"] > 0
    html = work.map_html.read_text(encoding="utf-8")
    urls = {u.rstrip("\\\"'") for u in re.findall(r"https?://[^\s\"'<>)]+", html)}
    assert urls <= ALLOWED_URLS
    with pytest.raises(InputError, match="basemap"):
        build_page_data(out, str(tmp_path / "missing.mbtiles"))
    (tmp_path / "junk.mbtiles").write_bytes(b"not sqlite at all" * 100)
    with pytest.raises(InputError, match="MBTiles"):
        build_page_data(out, str(tmp_path / "junk.mbtiles"))


# -- non-finite numbers and entries that are not photos ----------------------------------------


def _rewrite_json(path: Path, edit: Callable[[dict], None]) -> None:
    """Edit a JSON file as a foreign tool could write it: NaN and Infinity allowed."""
    doc = json.loads(path.read_text(encoding="utf-8"))
    edit(doc)
    path.write_text(json.dumps(doc, allow_nan=True), encoding="utf-8")


def _strict_page_data(html: str) -> dict:
    """The page data parsed as JSON.parse would: NaN / Infinity tokens are an error."""
    m = re.search(r'<script type="application/json" id="damagemap-data">(.*?)</script>', html, re.S)
    assert m, "data element missing"

    def refuse(token: str) -> None:
        raise AssertionError(f"non-JSON number {token} in the page data")

    return json.loads(m.group(1), parse_constant=refuse)


def test_safe_json_writes_non_finite_numbers_as_null() -> None:
    nan, inf = float("nan"), float("inf")
    value = {"a": nan, "b": [inf, 1.5, (2, -inf)], "c": {"d": -inf, "e": "NaN"}, "f": True}
    assert json.loads(safe_json(value)) == {
        "a": None,
        "b": [None, 1.5, [2, None]],
        "c": {"d": None, "e": "NaN"},
        "f": True,
    }


def test_map_with_non_finite_numbers_in_the_inputs(tmp_path: Path) -> None:
    """NaN / infinity in the run's files (a foreign detector, a hand-edited file) never stop
    the map: numbers become null or "n/a", a point at (NaN, NaN) is left off the map."""
    work = make_run(tmp_path, evaluated=False)

    def images(doc: dict) -> None:
        feats = doc["features"]
        feats[0]["properties"]["alt"] = float("nan")
        feats[1]["properties"]["lat"] = float("inf")
        feats[3]["geometry"]["coordinates"] = [float("nan"), float("nan")]

    def footprints(doc: dict) -> None:
        doc["features"][0]["properties"]["inlier_ratio"] = float("inf")
        doc["features"][1]["properties"]["area_km2"] = float("nan")

    def detections(doc: dict) -> None:
        doc["images"][1]["probability"] = float("nan")
        doc["images"][5]["probability"] = float("-inf")

    def damage(doc: dict) -> None:
        doc["features"][0]["properties"]["votes"] = float("nan")
        doc["features"][1]["properties"]["max_probability"] = float("inf")

    _rewrite_json(work.images_geojson, images)
    _rewrite_json(work.footprints_geojson, footprints)
    _rewrite_json(work.detections_json, detections)
    _rewrite_json(work.damage_geojson, damage)
    result = write_report(work)
    data = _strict_page_data(work.map_html.read_text(encoding="utf-8"))
    photos = next(layer for layer in data["layers"] if layer["id"] == "photos")
    titles = [f["properties"]["title"] for f in photos["geojson"]["features"]]
    assert titles == [n for i, n in enumerate(NAMES) if i != 3]  # the (NaN, NaN) point
    assert result["layers"]["photos"] == len(NAMES) - 1
    rows = {
        f["properties"]["title"]: dict(map(tuple, f["properties"]["rows"]))
        for f in photos["geojson"]["features"]
    }
    assert rows[NAMES[0]]["Altitude (m)"] == "n/a"
    assert rows[NAMES[1]]["Damage probability"] == "n/a"
    assert rows[NAMES[5]]["Damage probability"] == "n/a"
    # A non-finite probability draws in the no-detection grey.
    styles = {
        f["properties"]["title"]: f["properties"]["style"] for f in photos["geojson"]["features"]
    }
    assert styles[NAMES[1]]["fillColor"] == "#8c8c8c"
    damage_layer = next(layer for layer in data["layers"] if layer["id"] == "damage")
    assert [f["properties"]["votes"] for f in damage_layer["geojson"]["features"]] == [1, 1]
    view = data["view"]
    assert view is None or all(isinstance(v, float) for corner in view for v in corner)


def test_page_data_with_non_finite_values_in_memory(tmp_path: Path) -> None:
    """Whatever a loader lets through, the page data is strict JSON (null for NaN)."""
    from damagemap.report.inputs import load_outputs
    from damagemap.report.webmap import build_page_data, render_page

    out = load_outputs(make_run(tmp_path, evaluated=False))
    page = build_page_data(out)
    page["max_votes"] = float("nan")
    page["view"] = [[float("nan"), 0.0], [1.0, float("inf")]]
    page["layers"][0]["style"]["weight"] = float("inf")
    data = _strict_page_data(render_page(page))
    assert data["max_votes"] is None and data["view"] == [[None, 0.0], [1.0, None]]
    assert data["layers"][0]["style"]["weight"] is None


def _add_not_photos(work: WorkDir) -> None:
    """Entries ingest lists besides photos: three ``ignored`` (not photos), one unreadable."""
    from damagemap.geo import feature
    from damagemap.ingest import PhotoRecord

    feats = json.loads(work.images_geojson.read_text())["features"]
    for image, status in (
        ("notes.txt", "ignored"),
        ("._IMG_0000.jpg", "ignored"),
        ("raw/", "ignored"),
        ("pipe.jpg", "unreadable"),
    ):
        feats.append(
            feature(None, PhotoRecord(image=image, status=status, reason="r").properties())
        )
    write_geojson(work.images_geojson, feats)


def test_ignored_entries_are_not_photos_on_the_map_or_the_pdf(tmp_path: Path) -> None:
    from damagemap.localize import write_report_json
    from damagemap.report import load_outputs, run_summary

    work = make_run(tmp_path, evaluated=False)
    _add_not_photos(work)
    report = write_report_json(work)  # counts re-read from the files, as localize does
    assert report["counts"]["ingest"] == {
        "ignored": 3,
        "no_gps": 1,
        "ok": 6,
        "unreadable": 1,
        "photos": 8,
    }
    out = load_outputs(work)
    assert len(out.images) == 8 and [f["properties"]["image"] for f in out.ignored] == [
        "notes.txt",
        "._IMG_0000.jpg",
        "raw/",
    ]
    summary = run_summary(out)
    assert summary["photos"] == 8 and summary["ignored"] == 3
    result = write_report(work)
    assert result["layers"]["photos"] == len(NAMES)
    html = work.map_html.read_text(encoding="utf-8")
    data = page_data(html)
    rows = dict(map(tuple, data["summary"]))
    assert rows["Photos"] == "8" and rows["Other files (not photos, ignored)"] == "3"
    for name in ("notes.txt", "._IMG_0000.jpg", "raw/"):
        assert name not in html
    text = _pdf_text(work.report_pdf)
    if text is not None:
        assert "8 photos: no_gps 1, ok 6, unreadable 1" in text
        assert "3 other file(s) ignored (not photos)" in text


def test_map_summary_without_ignored_entries_has_no_ignored_row(
    evaluated_run: tuple[WorkDir, dict],
) -> None:
    work, _ = evaluated_run
    rows = dict(map(tuple, page_data(work.map_html.read_text(encoding="utf-8"))["summary"]))
    assert "Other files (not photos, ignored)" not in rows


def test_fast_geometry_and_finiteness_paths_match_the_plain_ones() -> None:
    """The report's faster conversions (vectorized polygons, summed finiteness check) give
    exactly what feature_geometry and the recursive walk give, odd input included."""
    import shapely

    from damagemap.geo import feature_geometry
    from damagemap.report.inputs import feature_geometries
    from damagemap.report.webmap import _finite_coordinates, _finite_walk

    nan, inf = float("nan"), float("inf")
    square = [[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]
    geometries = [
        None,
        {},
        {"type": "Polygon", "coordinates": [square]},
        {
            "type": "Polygon",
            "coordinates": [square, [[0.2, 0.2], [0.4, 0.2], [0.4, 0.4], [0.2, 0.2]]],
        },
        {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [1, 1]]]},  # unclosed: closed
        {"type": "Polygon", "coordinates": [[[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 0, 1]]]},
        {"type": "Polygon", "coordinates": [[[0, 0], [1, nan], [1, 1], [0, 0]]]},
        {"type": "Polygon", "coordinates": []},
        {"type": "MultiPolygon", "coordinates": [[square], [[[5, 5], [6, 5], [6, 6], [5, 5]]]]},
        {"type": "Point", "coordinates": [1.0, 2.0]},
        {"type": "Point", "coordinates": [1.0, -inf]},
        {"type": "Polygon", "coordinates": [square], "bbox": [nan, 0, 1, 1]},
        {"type": "MultiPolygon", "coordinates": [[[[0, 0], [1e308, 0], [1e308, 1], [0, 0]]]]},
    ]
    features = [{"type": "Feature", "geometry": g, "properties": {}} for g in geometries]
    expected = [feature_geometry(f) for f in features]
    got = feature_geometries(features)
    assert [None if g is None else shapely.to_wkb(g) for g in got] == [
        None if g is None else shapely.to_wkb(g) for g in expected
    ]
    refused_by_shapely = [
        {"type": "Point", "coordinates": [10**400, 2.0]},
        {"type": "Point", "coordinates": [1.0, None]},
        {"type": "LineString", "coordinates": [[1.0, 2.0, nan]]},
        {"type": "Polygon", "coordinates": [[[0, 0], [1, [nan]], [1, 1], [0, 0]]]},
    ]
    for g in [*geometries[2:], *refused_by_shapely]:
        assert _finite_coordinates(g) == _finite_walk(g), g
