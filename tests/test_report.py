"""The report stage on a synthetic run folder: map.html (offline, escaped, layers) and figures."""

from __future__ import annotations

import json
import re
import sys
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
    work = make_run(tmp_path_factory.mktemp("evaluated"))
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
    assert ["votes", "2"] in damage["geojson"]["features"][0]["properties"]["rows"]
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
    assert "SfM + CAM (ours)" not in summary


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
