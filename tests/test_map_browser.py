"""The map in a real browser: headless Chromium, network blocked, DevTools protocol.

Skips (with the reason) when no Chromium is installed; ``.ci/run`` installs Debian's
``chromium`` package so CI runs it.
"""

from __future__ import annotations

import io
import json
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
    assert page.evaluate("document.querySelectorAll('.dm-legend-row').length") == len(
        EXPECTED_LAYERS
    )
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
