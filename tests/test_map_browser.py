"""The map in a real browser: headless Chromium, network blocked, DevTools protocol.

Skips (with the reason) when no Chromium is installed; ``.ci/run`` installs Debian's
``chromium`` package so CI runs it.
"""

from __future__ import annotations

import io
import json
import math
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from cdp import Browser, find_chromium  # noqa: E402
from damagemap.report import write_report  # noqa: E402
from report_fixtures import EVIL_NAME, EXPECTED_LAYERS, make_run  # noqa: E402

CHROMIUM = find_chromium()
pytestmark = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no chromium binary on PATH (apt-get install chromium, or set $CHROMIUM)",
)

#: Layers the page shows before the user touches the layer switcher.
VISIBLE_BY_DEFAULT = ("reference", "boundary", "used_footprints", "damage", "photos")


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Browser]:
    root = tmp_path_factory.mktemp("browser")
    work = make_run(root)
    write_report(work)
    assert CHROMIUM is not None
    browser = Browser(CHROMIUM)
    try:
        browser.open_page()
        browser.navigate(work.map_html)
        # Wait for the page script's "ready" flag (it is set synchronously after drawing).
        for _ in range(200):
            if browser.evaluate("document.getElementById('damagemap-status').dataset.ready") == "1":
                break
            browser.drain(0.05)
        browser.drain(0.3)
        yield browser
    finally:
        browser.close()


def test_page_renders_all_layers_offline(page: Browser) -> None:
    status = json.loads(page.evaluate("document.getElementById('damagemap-status').textContent"))
    assert status["ready"] is True
    assert status["layers"] == EXPECTED_LAYERS
    # One SVG path per drawn feature (points are circle markers) of the visible layers.
    assert status["rendered"] == sum(EXPECTED_LAYERS[k] for k in VISIBLE_BY_DEFAULT)
    assert (
        page.evaluate("document.querySelectorAll('.leaflet-overlay-pane path').length")
        == status["rendered"]
    )
    # Layer switcher and legend are on the page.
    assert page.evaluate(
        "document.querySelectorAll('.leaflet-control-layers-overlays input').length"
    ) == len(EXPECTED_LAYERS)
    # The legend explains what the switcher does not: the probability colours, one row per
    # votes class (the scale) and the three context layers drawn in one style.
    assert page.evaluate("document.querySelectorAll('.dm-vote-class').length") == 2
    assert page.evaluate("document.querySelectorAll('.dm-legend-row.dm-context').length") == 3
    assert page.evaluate("document.querySelector('.dm-gradient') !== null")
    assert page.console_errors() == []
    external = [
        u for u in page.requested_urls() if not u.startswith(("file:", "data:", "about:", "blob:"))
    ]
    assert external == []


def test_screenshot_is_not_blank(page: Browser) -> None:
    img = np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(int)
    assert img.shape[0] > 100 and img.shape[1] > 100
    background = np.array([0xF2, 0xF0, 0xEA])
    drawn = np.abs(img - background).sum(axis=2) > 30
    assert drawn.mean() > 0.05, "the page is (almost) only background"
    # Some reddish pixels (damage polygons / high-probability points) and bluish (reference).
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    assert ((r > g + 60) & (r > b + 60)).sum() > 50
    assert ((b > r + 40) & (b > g)).sum() > 50


def test_click_photo_point_shows_thumbnail(page: Browser) -> None:
    # The photo points are the last paths drawn; click the middle of one with the mouse.
    rect = page.evaluate(
        "(() => { const p = document.querySelectorAll('.leaflet-overlay-pane path');"
        " const r = p[p.length - 1].getBoundingClientRect();"
        " return [r.left + r.width / 2, r.top + r.height / 2]; })()"
    )
    page.click(rect[0], rect[1])
    page.drain(0.3)
    title = page.evaluate(
        "(document.querySelector('.leaflet-popup-content .dm-title') || {}).textContent"
    )
    assert title and title.endswith(".jpg")
    width = page.evaluate(
        "(document.querySelector('.leaflet-popup-content img.dm-thumb') || {}).naturalWidth"
    )
    assert width and width > 100
    rows = page.evaluate(
        "[...document.querySelectorAll('.leaflet-popup-content th')].map(e => e.textContent)"
    )
    assert "Damage probability" in rows


def test_hostile_photo_name_stays_text(page: Browser) -> None:
    opened = page.evaluate(
        "(() => { let n = 0; window.damagemapMap.eachLayer(l => {"
        f" if (l.feature && l.feature.properties.title === {json.dumps(EVIL_NAME)} && l.getPopup()) {{"
        " l.openPopup(); n++; } }); return n; })()"
    )
    assert opened >= 1
    page.drain(0.2)
    assert (
        page.evaluate("document.querySelector('.leaflet-popup-content .dm-title').textContent")
        == EVIL_NAME
    )
    assert page.evaluate("document.querySelectorAll('.leaflet-popup-content script').length") == 0
    assert page.dialogs() == []
    assert page.console_errors() == []


def _photo_extent(page: Browser) -> tuple[float, float, float, float]:
    lonlat = page.evaluate(
        "(() => { const d = JSON.parse(document.getElementById('damagemap-data').textContent);"
        " return d.layers.find(l => l.id === 'photos').geojson.features"
        ".map(f => f.geometry.coordinates); })()"
    )
    lons, lats = [c[0] for c in lonlat], [c[1] for c in lonlat]
    return min(lons), min(lats), max(lons), max(lats)


def test_first_view_is_on_the_photos(page: Browser) -> None:
    w, s, e, n = page.evaluate(
        "(() => { const b = window.damagemapMap.getBounds();"
        " return [b.getWest(), b.getSouth(), b.getEast(), b.getNorth()]; })()"
    )
    pw, ps, pe, pn = _photo_extent(page)
    assert w <= pw and e >= pe and s <= ps and n >= pn  # every photo is in view
    # Within 2x of the photos' extent along the axis they spread on (they fly one line, so
    # the other span is ~0 and the window's aspect ratio sets it); not the whole boundary.
    ratios = [
        (e - w) / (pe - pw) if pe - pw > 1e-6 else math.inf,
        (n - s) / (pn - ps) if pn - ps > 1e-6 else math.inf,
    ]
    assert min(ratios) <= 2.0, ratios


def test_votes_filter_hides_regions_below_k(page: Browser) -> None:
    def paths() -> int:
        return page.evaluate("document.querySelectorAll('.leaflet-overlay-pane path').length")

    before = paths()
    page.evaluate(
        "(() => { const s = document.getElementById('dm-min-votes'); s.value = '2';"
        " s.dispatchEvent(new Event('change')); })()"
    )
    page.drain(0.2)
    status = page.evaluate("window.damagemapStatus.shownRegions")
    assert status["damage"] == 1  # one region with votes 2, one with votes 1
    assert paths() == before - 1
    page.evaluate(
        "(() => { const s = document.getElementById('dm-min-votes'); s.value = '1';"
        " s.dispatchEvent(new Event('change')); })()"
    )
    page.drain(0.2)
    assert page.evaluate("window.damagemapStatus.shownRegions")["damage"] == 2
    assert paths() == before


def _haversine(a: list[float], b: list[float]) -> float:
    r = 6371008.8  # Leaflet's Earth radius (CRS.Earth.R)
    la1, la2 = math.radians(a[0]), math.radians(b[0])
    dla, dlo = la2 - la1, math.radians(b[1] - a[1])
    h = math.sin(dla / 2) ** 2 + math.cos(la1) * math.cos(la2) * math.sin(dlo / 2) ** 2
    return 2 * r * math.asin(math.sqrt(h))


def test_measure_tool_and_coordinate_readout(page: Browser) -> None:
    from pyproj import Transformer
    from shapely.geometry import Polygon

    page.evaluate("void window.damagemapMap.closePopup()")
    rect = page.evaluate(
        "(() => { const r = document.getElementById('dm-measure-toggle').getBoundingClientRect();"
        " return [r.left + r.width / 2, r.top + r.height / 2]; })()"
    )
    page.click(*rect)
    page.drain(0.2)
    pixels = [(500, 300), (800, 320), (700, 550)]
    for x, y in pixels:
        page.click(x, y)
        page.drain(0.15)
    latlngs = page.evaluate(
        "(() => { const m = window.damagemapMap, o = m.getContainer().getBoundingClientRect();"
        f" return {json.dumps(pixels)}.map(p => {{ const ll = m.containerPointToLatLng("
        "[p[0] - o.left, p[1] - o.top]); return [ll.lat, ll.lng]; }); })()"
    )
    measured = page.evaluate("window.damagemapStatus.measure")
    assert measured["points"] == 3
    expected = _haversine(latlngs[0], latlngs[1]) + _haversine(latlngs[1], latlngs[2])
    assert measured["distance_m"] == pytest.approx(expected, rel=1e-3)
    to_utm = Transformer.from_crs(4326, 32615, always_xy=True)
    ring = [to_utm.transform(lon, lat) for lat, lon in latlngs]
    assert measured["area_m2"] == pytest.approx(Polygon(ring).area, rel=0.01)
    text = page.evaluate("document.getElementById('dm-measure-result').textContent")
    assert text.startswith("Distance ") and "ha" in text and "acres" in text
    assert page.evaluate("document.querySelectorAll('.leaflet-popup').length") == 0
    page.click(*rect)  # measure off
    page.evaluate("void document.getElementById('dm-measure-clear').click()")
    # Coordinate readout: the pointer's position in WGS84.
    page.send("Input.dispatchMouseEvent", {"type": "mouseMoved", "x": 600, "y": 400})
    page.drain(0.2)
    readout = page.evaluate("document.getElementById('dm-coords').textContent")
    lat, lon = page.evaluate(
        "(() => { const m = window.damagemapMap, o = m.getContainer().getBoundingClientRect();"
        " const ll = m.containerPointToLatLng([600 - o.left, 400 - o.top]);"
        " return [ll.lat, ll.lng]; })()"
    )
    assert readout == f"lat {lat:.6f}, lon {lon:.6f}"
    assert page.console_errors() == []


def test_offline_basemap_tiles_draw_without_requests(tmp_path: Path) -> None:
    import sqlite3

    from damagemap.config import LocalizeSettings
    from damagemap.report.basemap import tile_range
    from damagemap.report.inputs import load_outputs
    from damagemap.report.webmap import initial_view

    work = make_run(tmp_path)
    view = initial_view(load_outputs(work))
    assert view is not None
    mbtiles = tmp_path / "base.mbtiles"
    con = sqlite3.connect(mbtiles)
    con.execute(
        "CREATE TABLE tiles (zoom_level INT, tile_column INT, tile_row INT, tile_data BLOB)"
    )
    for z in range(13, 17):
        x0, y0, x1, y1 = tile_range(view, z)
        for x in range(x0 - 2, x1 + 3):
            for y in range(y0 - 2, y1 + 3):
                buf = io.BytesIO()
                Image.new("RGB", (256, 256), (120, 200, 120)).save(buf, "PNG")
                con.execute(
                    "INSERT INTO tiles VALUES (?, ?, ?, ?)", (z, x, 2**z - 1 - y, buf.getvalue())
                )
    con.commit()
    con.close()
    write_report(work, LocalizeSettings(basemap=str(mbtiles), basemap_max_tiles=80))
    assert CHROMIUM is not None
    with Browser(CHROMIUM) as browser:
        browser.open_page()
        browser.navigate(work.map_html)
        for _ in range(200):
            if browser.evaluate("document.getElementById('damagemap-status').dataset.ready") == "1":
                break
            browser.drain(0.05)
        browser.drain(0.5)
        loaded = browser.evaluate(
            "[...document.querySelectorAll('img.leaflet-tile-loaded')]"
            ".filter(i => i.src.startsWith('data:image/png')).length"
        )
        assert loaded > 0
        assert browser.evaluate("window.damagemapStatus.basemapTiles") > 0
        external = [
            u
            for u in browser.requested_urls()
            if not u.startswith(("file:", "data:", "about:", "blob:"))
        ]
        assert external == [] and browser.console_errors() == []
