"""An offline basemap for ``map.html``: tiles over the run's extent embedded in the page.

``localize.basemap`` names a local tile source:

- a folder of XYZ tiles ``Z/X/Y.png`` (or ``.jpg``, ``.jpeg``, ``.webp``), the layout of
  any slippy-map tile cache (``gdal2tiles.py --xyz``, a QGIS "Generate XYZ tiles" export);
- an ``.mbtiles`` file (SQLite: ``tiles(zoom_level, tile_column, tile_row, tile_data)`` in
  TMS row order, ``metadata(name, value)``), e.g. from QGIS, TileMill or ``gdal_translate``.

The tiles covering the run's extent (padded by half its size) are read for every zoom from
the deepest one that fits ``localize.basemap_max_tiles`` downwards, and embedded as
``data:`` URIs, so the page stays one self-contained file that makes no request. Zoom levels
the source does not have are skipped; a source without any tile over the extent is reported
and the map is drawn without it.
"""

from __future__ import annotations

import base64
import math
import sqlite3
from pathlib import Path
from typing import Any

from damagemap.errors import InputError
from damagemap.progress import log

#: Deepest and shallowest zoom considered.
MAX_ZOOM = 20
MIN_ZOOM = 1
_MIME = {b"\x89PNG": "image/png", b"\xff\xd8\xff": "image/jpeg", b"RIFF": "image/webp"}


def tile_range(bounds: tuple[float, float, float, float], zoom: int) -> tuple[int, int, int, int]:
    """XYZ tile columns and rows (x0, y0, x1, y1 inclusive) covering (west, south, east, north)."""
    w, s, e, n = bounds
    scale = 2**zoom

    def tx(lon: float) -> int:
        return min(scale - 1, max(0, int((lon + 180.0) / 360.0 * scale)))

    def ty(lat: float) -> int:
        lat = max(-85.05112878, min(85.05112878, lat))
        r = math.radians(lat)
        return min(scale - 1, max(0, int((1 - math.asinh(math.tan(r)) / math.pi) / 2 * scale)))

    return tx(w), ty(n), tx(e), ty(s)


def _mime(data: bytes) -> str | None:
    for magic, mime in _MIME.items():
        if data.startswith(magic):
            return mime
    return None


class _Source:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.db: sqlite3.Connection | None = None
        if path.is_file():
            try:
                self.db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
                self.db.execute(
                    "SELECT zoom_level, tile_column, tile_row, tile_data FROM tiles LIMIT 1"
                )
            except sqlite3.DatabaseError as exc:
                raise InputError(
                    f"localize.basemap: {path} is not an MBTiles file ({exc})"
                ) from None
        elif not path.is_dir():
            raise InputError(f"localize.basemap: {path} not found (an XYZ folder or .mbtiles file)")

    def attribution(self) -> str:
        if self.db is None:
            return f"Offline tiles: {self.path.name}"
        try:
            row = self.db.execute(
                "SELECT value FROM metadata WHERE name = 'attribution'"
            ).fetchone()
        except sqlite3.DatabaseError:
            row = None
        return str(row[0]) if row and row[0] else f"Offline tiles: {self.path.name}"

    def get(self, z: int, x: int, y: int) -> bytes | None:
        if self.db is not None:
            row = self.db.execute(
                "SELECT tile_data FROM tiles WHERE zoom_level = ? AND tile_column = ? AND tile_row = ?",
                (z, x, (2**z - 1) - y),  # TMS rows count from the south
            ).fetchone()
            return bytes(row[0]) if row and row[0] else None
        for ext in ("png", "jpg", "jpeg", "webp"):
            f = self.path / str(z) / str(x) / f"{y}.{ext}"
            if f.is_file():
                return f.read_bytes()
        return None

    def close(self) -> None:
        if self.db is not None:
            self.db.close()


def embed_tiles(
    source: str | Path,
    bounds: tuple[float, float, float, float] | None,
    max_tiles: int = 300,
) -> dict[str, Any] | None:
    """``{"tiles": {"z/x/y": data URI}, "minZoom", "maxZoom", "attribution"}`` or None."""
    if bounds is None:
        return None
    w, s, e, n = bounds
    dx, dy = (e - w) * 0.5, (n - s) * 0.5
    padded = (w - dx, s - dy, e + dx, n + dy)
    src = _Source(Path(source))
    try:
        counts = {}
        for z in range(MIN_ZOOM, MAX_ZOOM + 1):
            x0, y0, x1, y1 = tile_range(padded, z)
            counts[z] = (x1 - x0 + 1) * (y1 - y0 + 1)
        tiles: dict[str, str] = {}
        zooms: list[int] = []
        budget = max_tiles
        for z in sorted(counts, reverse=True):
            if counts[z] > budget:
                continue
            x0, y0, x1, y1 = tile_range(padded, z)
            found = 0
            for x in range(x0, x1 + 1):
                for y in range(y0, y1 + 1):
                    data = src.get(z, x, y)
                    mime = _mime(data) if data else None
                    if data is None or mime is None:
                        continue
                    tiles[f"{z}/{x}/{y}"] = f"data:{mime};base64," + base64.b64encode(data).decode()
                    found += 1
            if found:
                zooms.append(z)
                budget -= found
        attribution = src.attribution()
    finally:
        src.close()
    if not tiles:
        log.warning(
            "report: the basemap %s has no tile over the run's extent; map drawn without it", source
        )
        return None
    return {
        "tiles": tiles,
        "minZoom": min(zooms),
        "maxZoom": max(zooms),
        "attribution": attribution,
    }
