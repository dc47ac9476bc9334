"""``OUT/map.html``: one self-contained page that works offline.

Why not folium's template: it loads Leaflet, jQuery and Bootstrap from CDNs, so the page
is blank without a network, which is exactly the situation after a flood. The page is
written here instead, from a small template with the vendored Leaflet 1.9.4
(``assets/``, BSD-2-Clause) inlined, its CSS images as ``data:`` URIs and the photo
thumbnails as small base64 JPEGs.

Safety: every value that comes from the data (photo file names above all) travels as JSON
inside ``<script type="application/json">`` with ``<``, ``>`` and ``&`` escaped, is read
with ``JSON.parse`` and is put into the page with ``textContent`` only, so a photo named
``<script>alert(1)</script>.jpg`` is shown as text and never runs.

Numbers: JSON has no NaN or infinity, so every non-finite number in the page data becomes
``null`` (:func:`finite_json`; ``map.js`` reads a null style value as "use the layer's",
a null popup value as "n/a", a null view as "fit the layers"), and a geometry with a
non-finite coordinate is left off the map (Leaflet cannot draw it) with a warning.
Entries ingest lists as ``ignored`` (not photos) are neither drawn nor counted as photos.

The online OpenStreetMap basemap is an opt-in base layer: by default nothing is fetched,
so the page renders without errors with the network unplugged.
"""

from __future__ import annotations

import base64
import functools
import html
import json
import math
from importlib import resources
from itertools import chain
from typing import Any

import shapely
from matplotlib import colormaps
from matplotlib.colors import Colormap, to_hex
from shapely.geometry.base import BaseGeometry

from damagemap.geo import geometry_to_geojson
from damagemap.localize import estimate_c_label
from damagemap.progress import log
from damagemap.report.basemap import embed_tiles
from damagemap.report.inputs import RunOutputs, is_used, thumbnail_data_uri
from damagemap.report.summary import run_summary, summary_rows
from damagemap.statuses import (
    STATUS_HORIZON,
    STATUS_LOW_INLIERS,
    STATUS_TOO_ELONGATED,
    STATUS_TOO_LARGE,
)
from damagemap.styles import ALIASES, votes_classes

#: Colour map for damage probability (blue = dry, red = flooded) and the no-detection grey.
PROBABILITY_CMAP = "coolwarm"
NO_DETECTION_COLOR = "#8c8c8c"
#: Total budget for embedded thumbnails; past it popups show numbers only.
THUMBNAIL_BUDGET_BYTES = 6_000_000

#: Human-readable reasons for the footprint filter statuses (footprints.geojson ``status``).
FILTER_REASONS = {
    STATUS_LOW_INLIERS: "homography inlier ratio below georeference.min_inlier_ratio",
    STATUS_HORIZON: "the photo sees the horizon (unbounded footprint)",
    STATUS_TOO_LARGE: "footprint area above gamma_area (georeference.max_footprint_area_km2)",
    STATUS_TOO_ELONGATED: "footprint aspect ratio above gamma_aspect (georeference.max_footprint_aspect)",
}

#: The opt-in online basemap (never loaded unless the user picks it in the layer switcher).
OSM_TILES = "https://tile.openstreetmap.org/{z}/{x}/{y}.png"
OSM_ATTRIBUTION = (
    '&copy; <a href="https://www.openstreetmap.org/copyright">OpenStreetMap</a> contributors'
)


@functools.cache
def _probability_cmap() -> Colormap:
    # colormaps[name] returns a fresh copy that rebuilds its lookup table on first use: one
    # copy for every photo of a large flight.
    return colormaps[PROBABILITY_CMAP]


def probability_color(p: Any) -> str:
    if not isinstance(p, int | float) or not math.isfinite(p):
        return NO_DETECTION_COLOR
    return str(to_hex(_probability_cmap()(min(1.0, max(0.0, float(p))))))


def _gradient_css() -> str:
    stops = [f"{probability_color(i / 10)} {i * 10}%" for i in range(11)]
    return "linear-gradient(to right, " + ", ".join(stops) + ")"


def area_text(m2: Any) -> str:
    """An area in the three units analysts use: '1,234 m² · 0.123 ha · 0.305 acres'."""
    if not isinstance(m2, int | float) or isinstance(m2, bool) or not math.isfinite(m2):
        return "n/a"
    return f"{m2:,.0f} m² · {m2 / 1e4:,.3g} ha · {m2 / 4046.8564224:,.3g} acres"


def _num(value: Any, digits: int = 3) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}g}" if math.isfinite(value) else "n/a"
    return "n/a" if value is None else str(value)


def _fc(features: list[dict[str, Any]]) -> dict[str, Any]:
    return {"type": "FeatureCollection", "features": features}


#: Nesting depth of the coordinates of each GeoJSON geometry type (lists down to numbers).
_COORDINATE_DEPTH = {
    "Point": 1,
    "MultiPoint": 2,
    "LineString": 2,
    "MultiLineString": 3,
    "Polygon": 3,
    "MultiPolygon": 4,
}
_SEQUENCE_TYPES = {list, tuple}


def _finite_coordinates(obj: Any) -> bool:
    """Whether every number in a GeoJSON geometry's coordinates is finite."""
    return _surely_finite(obj) or _finite_walk(obj)


def _surely_finite(obj: Any) -> bool:
    """True when ``obj`` is a plain geometry whose numbers have a finite sum (so none is NaN
    or infinite); False when unsure. Flattening and summing in C is many times faster than
    :func:`_finite_walk` on a large flight's hundreds of thousands of polygons."""
    if not isinstance(obj, dict) or not set(obj) <= {"type", "coordinates"}:
        return False
    kind = obj.get("type")
    depth = _COORDINATE_DEPTH.get(kind) if isinstance(kind, str) else None
    if depth is None:
        return False
    items: list[Any] = [obj.get("coordinates")]
    for level in range(depth):
        if not set(map(type, items)) <= _SEQUENCE_TYPES:
            return False
        if level < depth - 1:
            items = list(chain.from_iterable(items))
    try:
        # items are now the points. Anything but numbers in them (a string, None, a list)
        # fails the sum or makes it no finite real number.
        return math.isfinite(sum(chain.from_iterable(items), 0.0))
    except (TypeError, OverflowError):  # OverflowError: an int too large for a float.
        return False


def _finite_walk(obj: Any) -> bool:
    if isinstance(obj, dict):
        return all(_finite_walk(v) for k, v in obj.items() if k != "type")
    if isinstance(obj, list | tuple):
        return all(_finite_walk(v) for v in obj)
    if isinstance(obj, float):
        return math.isfinite(obj)
    return True


def _display_feature(geom: dict[str, Any] | None, props: dict[str, Any]) -> dict[str, Any] | None:
    if geom is None:
        return None
    if not _finite_coordinates(geom):
        log.warning("report: %s has a non-finite coordinate; left off the map", props.get("title"))
        return None
    return {"type": "Feature", "geometry": geom, "properties": props}


class _Thumbs:
    """Assigns each photo one embedded thumbnail, shared by its point and its footprint."""

    def __init__(self, out: RunOutputs, n_photos: int) -> None:
        self.out = out
        self.data: dict[str, str] = {}
        self.keys: dict[str, str | None] = {}
        self.used = 0
        self.skipped = 0
        # Narrower thumbnails for big flights keep the page at a few MB.
        self.width = 600 if n_photos <= 60 else (420 if n_photos <= 300 else 270)

    def key(self, image: str) -> str | None:
        if image in self.keys:
            return self.keys[image]
        key: str | None = None
        overlay = self.out.work.cam_overlay(image)
        source, width = (
            (overlay, self.width)
            if overlay.is_file()
            else (self.out.photo_path(image), self.width // 2)
        )
        if source is not None and self.used < THUMBNAIL_BUDGET_BYTES:
            uri = thumbnail_data_uri(source, width)
            if uri is not None:
                key = f"t{len(self.data)}"
                self.data[key] = uri
                self.used += len(uri)
        elif source is not None:
            self.skipped += 1
        self.keys[image] = key
        return key


def _polygons_label(model: dict[str, Any]) -> str:
    """What a photo's damage polygons are called in its popup, after the detector."""
    return {"cam": "CAM polygons", "segment": "Segmentation polygons"}.get(
        str(model.get("method")), "Detected polygons"
    )


def _photo_rows(image: str, out: RunOutputs, footprint: dict[str, Any] | None) -> list[list[str]]:
    det = out.detections.get(image)
    rows: list[list[str]] = []
    if det is not None:
        rows.append(["Damage probability", _num(det.get("probability"))])
        rows.append(["Classified as damage", _num(bool(det.get("is_damage")))])
        rows.append([_polygons_label(out.model), str(len(det.get("polygons") or []))])
    else:
        rows.append(["Damage probability", "not detected"])
    if footprint is not None:
        fp = footprint["properties"]
        status = str(fp.get("status"))
        rows.append(
            [
                "Footprint",
                status + (f" ({FILTER_REASONS[status]})" if status in FILTER_REASONS else ""),
            ]
        )
        if fp.get("reason"):
            rows.append(["Reason", str(fp.get("reason"))])
        rows.append(["Inlier ratio", _num(fp.get("inlier_ratio"))])
        km2 = fp.get("area_km2")
        rows.append(["Area", area_text(km2 * 1e6 if isinstance(km2, int | float) else None)])
        rows.append(["Aspect ratio", _num(fp.get("aspect_ratio"))])
        if fp.get("gps_residual_m") is not None:
            rows.append(["SfM vs GPS (m)", _num(fp.get("gps_residual_m"))])
    return rows


def build_page_data(
    out: RunOutputs, basemap: str | None = None, max_tiles: int = 300
) -> dict[str, Any]:
    """The JSON the page draws: layers (GeoJSON + style), thumbnails, legend and summary.

    ``basemap`` (an XYZ tile folder or an .mbtiles file) embeds the tiles over the run's
    extent as an offline base layer (:mod:`damagemap.report.basemap`)."""
    page = _Page(out)
    survey = survey_bounds(out)
    page.add_extent_layers(survey)
    page.add_footprint_layers()
    page.add_damage_layers()
    page.add_photo_layer()
    if page.thumbs.skipped:
        log.warning(
            "report: thumbnail budget reached; %d popups show numbers only", page.thumbs.skipped
        )
    view = initial_view(out)
    if view is not None and not all(math.isfinite(v) for v in view):
        view = None  # The page then fits the layers it draws.
    tiles = embed_tiles(basemap, view or survey, max_tiles) if basemap else None
    return {
        "title": f"damagemap: {out.work.root.resolve().name}",
        "layers": page.layers,
        "legend": page.legend,
        "gradient": _gradient_css(),
        "votes": [
            {
                "label": c.label,
                "color": "#{:02x}{:02x}{:02x}".format(*c.rgb),
                "min": round((c.lower or 0) + 0.5),
            }
            for c in page.vote_classes
        ],
        "max_votes": page.max_votes,
        "view": None if view is None else [[view[1], view[0]], [view[3], view[2]]],
        "thumbs": page.thumbs.data,
        "summary": summary_rows(run_summary(out), out.model),
        "basemap": {"url": OSM_TILES, "attribution": OSM_ATTRIBUTION},
        "offline_tiles": tiles,
    }


class _Page:
    """The map's layers and legend, added in drawing order (bottom first)."""

    def __init__(self, out: RunOutputs) -> None:
        self.out = out
        self.thumbs = _Thumbs(out, len(out.images))
        self.layers: list[dict[str, Any]] = []
        self.legend: list[dict[str, Any]] = []
        self.max_votes = max((_votes(f) for f in out.damage + out.damage_footprints), default=1)
        # The GeoPackage's QGIS style uses the same classes and colours.
        self.vote_classes = votes_classes(self.max_votes)

    def add_layer(
        self,
        layer_id: str,
        name: str,
        features: list[dict[str, Any]],
        style: dict[str, Any],
        visible: bool = True,
        kind: str = "polygon",
    ) -> None:
        self.layers.append(
            {
                "id": layer_id,
                "name": name,
                "visible": visible,
                "kind": kind,
                "style": style,
                "geojson": _fc(features),
            }
        )
        self.legend.append(
            {"id": layer_id, "label": name, "kind": kind, "style": style, "count": len(features)}
        )

    def vote_colour(self, votes: int) -> str:
        for c in self.vote_classes:
            if (c.lower or 0) <= votes < (c.upper or 0):
                return "#{:02x}{:02x}{:02x}".format(*c.rgb)
        return "#{:02x}{:02x}{:02x}".format(*self.vote_classes[-1].rgb)

    def add_extent_layers(self, survey: tuple[float, float, float, float] | None) -> None:
        """The reference flood extent and the evaluation boundary (evaluated runs only)."""
        out = self.out
        if out.evaluation is not None and out.reference is not None:
            self.add_layer(
                "reference",
                "Reference flood extent",
                _geometry_layer(
                    display_reference(out.reference, out.boundary, survey),
                    "Reference flood extent (clipped to the survey area, simplified for display)",
                ),
                {"color": "#1f4e9c", "weight": 1, "fillColor": "#4a90d9", "fillOpacity": 0.3},
            )
        if out.evaluation is not None and out.boundary is not None:
            self.add_layer(
                "boundary",
                "Evaluation boundary",
                _geometry_layer(out.boundary, "Evaluation boundary"),
                {"color": "#222222", "weight": 2, "dashArray": "6 4", "fill": False},
            )

    def add_footprint_layers(self) -> None:
        """Used and filtered footprints, outlined by damage probability, with popups."""
        filtered: list[dict[str, Any]] = []
        used: list[dict[str, Any]] = []
        for f in self.out.footprints:
            props = f["properties"]
            image = str(props.get("image"))
            det = self.out.detections.get(image)
            display = _display_feature(
                f.get("geometry"),
                {
                    "title": image,
                    "thumb": self.thumbs.key(image),
                    "rows": _photo_rows(image, self.out, f),
                    "style": {"color": probability_color(det.get("probability") if det else None)},
                },
            )
            if display is not None:
                (used if is_used(f) else filtered).append(display)
        self.add_layer(
            "filtered_footprints",
            "Filtered footprints (reason in popup)",
            filtered,
            {"color": "#7a7a7a", "weight": 1, "dashArray": "4 4", "fillOpacity": 0.03},
            visible=False,
        )
        self.add_layer(
            "used_footprints",
            "Used footprints (outline colour = damage probability)",
            used,
            {"color": "#555555", "weight": 1.5, "fillOpacity": 0.05},
        )

    def add_damage_layers(self) -> None:
        """Estimates (b) and (c), coloured by votes."""
        out = self.out
        if out.damage_footprints:
            fp_damage = []
            for feat in _estimate_features(out.damage_footprints, "Damage estimate (SfM + binary)"):
                feat["properties"]["style"] = {
                    "color": self.vote_colour(feat["properties"]["votes"])
                }
                fp_damage.append(feat)
            self.add_layer(
                "damage_footprints",
                "Damage: image footprints (SfM + binary), outline = votes",
                fp_damage,
                {"color": "#e08a00", "weight": 1.5, "fillColor": "#f5b041", "fillOpacity": 0.15},
                visible=False,
            )
        label = estimate_c_label(out.model)
        damage = []
        for feat in _estimate_features(out.damage, f"Damage ({label})"):
            feat["properties"]["style"] = {
                "fillColor": self.vote_colour(feat["properties"]["votes"]),
                "fillOpacity": 0.7,
            }
            damage.append(feat)
        self.add_layer(
            "damage",
            f"Damage: {label} (colour = votes)",
            damage,
            # Thin outlines: the regions partition the union, so thick edges would hide the fill.
            {"color": "#67000d", "weight": 0.4, "fillColor": "#de2d26", "fillOpacity": 0.7},
        )

    def add_photo_layer(self) -> None:
        """One point per located photo, filled by damage probability, with its popup."""
        footprints = self.out.footprint_by_image()
        points: list[dict[str, Any]] = []
        for f in self.out.images:
            point = self._photo_point(f, footprints)
            if point is not None:
                points.append(point)
        self.add_layer(
            "photos",
            "Photo GPS points (colour = damage probability)",
            points,
            {
                "radius": 6,
                "color": "#222222",
                "weight": 1,
                "fillColor": NO_DETECTION_COLOR,
                "fillOpacity": 0.9,
            },
            kind="point",
        )

    def _photo_point(
        self, f: dict[str, Any], footprints: dict[str, dict[str, Any]]
    ) -> dict[str, Any] | None:
        geom = f.get("geometry")
        if not geom:
            return None
        props = f["properties"]
        image = str(props.get("image"))
        det = self.out.detections.get(image)
        rows = _photo_rows(image, self.out, footprints.get(image))
        rows += [
            ["GPS", f"{_num(props.get('lat'), 8)}, {_num(props.get('lon'), 8)}"],
            ["Altitude (m)", _num(props.get("alt"), 5)],
            ["Time", _num(props.get("time"))],
        ]
        if props.get("georeference_status"):
            rows.append(
                [
                    "Georeference",
                    f"{props.get('georeference_status')} {props.get('georeference_reason') or ''}".strip(),
                ]
            )
        return _display_feature(
            geom,
            {
                "title": image,
                "thumb": self.thumbs.key(image),
                "rows": rows,
                "style": {"fillColor": probability_color(det.get("probability") if det else None)},
            },
        )


def _geometry_layer(geom: BaseGeometry | None, title: str) -> list[dict[str, Any]]:
    feat = _display_feature(geometry_to_geojson(geom), {"title": title, "thumb": None, "rows": []})
    return [feat] if feat else []


def _votes(feat: dict[str, Any]) -> int:
    v = (feat.get("properties") or {}).get("votes")
    if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
        return int(v)
    return 1


def _bounds_of(out: RunOutputs, layer: str) -> list[BaseGeometry]:
    """The geometries of ``layer``'s features that have one (shared with the figures)."""
    return [g for g in out.geometries(layer) if g is not None]


def initial_view(out: RunOutputs) -> tuple[float, float, float, float] | None:
    """(west, south, east, north) of the first view: the photos, used footprints, damage,
    and the boundary only when it is not much larger (a parish outline around a survey of
    a few km2 would make the damage a dot in the middle)."""
    geoms = (
        _bounds_of(out, "images") + _bounds_of(out, "used_footprints") + _bounds_of(out, "damage")
    )
    geoms = [g for g in geoms if not g.is_empty]
    if not geoms:
        return None
    x0, y0, x1, y1 = (float(v) for v in shapely.total_bounds(geoms))
    if out.boundary is not None and not out.boundary.is_empty:
        bx0, by0, bx1, by1 = out.boundary.bounds
        both = (min(x0, bx0), min(y0, by0), max(x1, bx1), max(y1, by1))
        if (both[2] - both[0]) <= 2 * max(x1 - x0, 1e-6) and (both[3] - both[1]) <= 2 * max(
            y1 - y0, 1e-6
        ):
            x0, y0, x1, y1 = both
    return (x0, y0, x1, y1)


def survey_bounds(out: RunOutputs) -> tuple[float, float, float, float] | None:
    """The survey area (photos and every footprint), padded by half its size each side."""
    geoms = [g for g in _bounds_of(out, "images") + _bounds_of(out, "footprints") if not g.is_empty]
    if not geoms:
        return None
    x0, y0, x1, y1 = (float(v) for v in shapely.total_bounds(geoms))
    dx, dy = max(x1 - x0, 1e-3) * 0.5, max(y1 - y0, 1e-3) * 0.5
    return (x0 - dx, y0 - dy, x1 + dx, y1 + dy)


def display_reference(
    reference: BaseGeometry | None,
    boundary: BaseGeometry | None,
    survey: tuple[float, float, float, float] | None,
) -> BaseGeometry | None:
    """The reference for display only: clipped to the boundary and the survey area, then
    simplified to about 1/4000 of the survey's size (metrics use the full reference)."""
    if reference is None or reference.is_empty:
        return reference
    geom = reference
    if survey is not None:
        geom = shapely.clip_by_rect(geom, *survey)
        tol = max(survey[2] - survey[0], survey[3] - survey[1]) / 4000.0
    else:
        tol = 1e-5
    if boundary is not None and not boundary.is_empty and not geom.is_empty:
        geom = shapely.intersection(geom, shapely.make_valid(boundary))
    geom = shapely.simplify(geom, tol, preserve_topology=True)
    return geom if not geom.is_empty else None


#: Popup rows of a damage region: (property, label); areas are shown in three units.
_REGION_ROWS = (
    "votes",
    "seen",
    "agreement",
    "images",
    "max_probability",
    "mean_probability",
    "region",
)


def _estimate_features(features: list[dict[str, Any]], title: str) -> list[dict[str, Any]]:
    """Damage polygons with their votes, area and provenance as readable popup rows."""
    out = []
    for f in features:
        geom = f.get("geometry")
        if not geom:
            continue
        props = f.get("properties") or {}
        rows = []
        area_m2 = props.get("area_m2")
        if area_m2 is None and isinstance(props.get("area_km2"), int | float):
            area_m2 = float(props["area_km2"]) * 1e6
        if area_m2 is not None:
            rows.append(["Area", area_text(area_m2)])
        for key in _REGION_ROWS:
            if key not in props:
                continue
            value = props[key]
            if key == "agreement" and isinstance(value, int | float):
                text = f"{100 * float(value):.0f} % of the photos that see it"
            elif isinstance(value, list):
                text = ", ".join(str(v) for v in value[:20]) + (" ..." if len(value) > 20 else "")
            else:
                text = _num(value)
            rows.append([ALIASES.get(key, key), text])
        display = _display_feature(
            geom, {"title": title, "thumb": None, "rows": rows, "votes": _votes(f)}
        )
        if display is not None:
            out.append(display)
    return out


# -- page assembly ------------------------------------------------------------------------


def _asset(name: str) -> bytes:
    return resources.files("damagemap.report").joinpath("assets", name).read_bytes()


def _inline_css() -> str:
    css = _asset("leaflet.css").decode("utf-8")
    # Leaflet's CSS points at images/*.png beside it; a single file has nothing beside it.
    for name in ("layers.png", "layers-2x.png", "marker-icon.png"):
        uri = "data:image/png;base64," + base64.b64encode(_asset(name)).decode("ascii")
        css = css.replace(f"url(images/{name})", f"url({uri})")
    return css


def finite_json(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, +-inf) replaced by None (JSON null).

    JSON has no NaN or infinity (``json.dumps(allow_nan=False)`` refuses them, and
    ``JSON.parse`` would refuse Python's ``NaN``): a number the data cannot give (a
    probability a foreign detector left NaN, a bound of nothing) is "unknown" on the page.
    """
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite_json(v) for v in value]
    return value


def safe_json(value: Any) -> str:
    """JSON that cannot close the ``<script>`` element it sits in, nor open another.

    Non-finite numbers become null (:func:`finite_json`)."""

    def encode(v: Any) -> str:
        return json.dumps(v, ensure_ascii=False, allow_nan=False, separators=(",", ":"))

    try:
        # Most pages hold no NaN: then the copy finite_json makes (slow on a large flight)
        # would change nothing, and the encoder refusing NaN is the check.
        text = encode(value)
    except ValueError:
        text = encode(finite_json(value))
    return text.replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026")


def render_page(page: dict[str, Any]) -> str:
    """The complete HTML text of the map page."""
    leaflet_js = _asset("leaflet.js").decode("utf-8")
    map_js = _asset("map.js").decode("utf-8")
    map_css = _asset("map.css").decode("utf-8")
    for text in (leaflet_js, map_js):
        if "</script" in text.lower():  # Would end the inline element early.
            raise RuntimeError("inline script contains '</script'")
    return _TEMPLATE.format(
        title=html.escape(page["title"]),
        leaflet_css=_inline_css(),
        map_css=map_css,
        leaflet_js=leaflet_js,
        map_js=map_js,
        data=safe_json(page),
    )


def write_map(out: RunOutputs, basemap: str | None = None, max_tiles: int = 300) -> dict[str, Any]:
    """Write ``OUT/map.html``; returns the feature count of each layer."""
    page = build_page_data(out, basemap, max_tiles)
    text = render_page(page)
    out.work.write_text(out.work.map_html, text)
    counts = {layer["id"]: len(layer["geojson"]["features"]) for layer in page["layers"]}
    result: dict[str, Any] = {
        "map": str(out.work.map_html),
        "map_bytes": len(text.encode("utf-8")),
        "layers": counts,
    }
    if page["offline_tiles"]:
        result["basemap_tiles"] = len(page["offline_tiles"]["tiles"])
    return result


# Placeholders use str.format, so literal braces in the template are doubled.
_TEMPLATE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<style>{leaflet_css}</style>
<style>{map_css}</style>
</head>
<body>
<div id="map"></div>
<div id="damagemap-status" hidden></div>
<script type="application/json" id="damagemap-data">{data}</script>
<script>{leaflet_js}</script>
<script>{map_js}</script>
</body>
</html>
"""
