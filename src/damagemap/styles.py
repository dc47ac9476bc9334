"""QGIS styles for the GeoPackage: a QML and an SLD per layer in the ``layer_styles`` table.

QGIS 3 reads the ``layer_styles`` table of a GeoPackage when it opens a layer and applies
the row with ``useAsDefault`` true (the same table QGIS writes with "Save style... in
database"). Damage layers are graduated by ``votes`` (light to dark red), photo points and
GPS points by damage ``probability`` (the map's blue-to-red colours), footprints categorized
by their filter ``status``, the dissolved ``*_votes_ge_K`` layers drawn in one colour. The
QML also gives the attribute table human column aliases (``votes`` -> "Votes (damage
photos)"). The SLD (1.0.0) carries the same classes for GeoServer, ArcGIS Pro or QGIS's own
SLD import.
"""

from __future__ import annotations

import math
import sqlite3
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol
from xml.sax.saxutils import escape, quoteattr

from matplotlib import colormaps

from damagemap.statuses import (
    STATUS_HORIZON,
    STATUS_LOW_INLIERS,
    STATUS_TOO_ELONGATED,
    STATUS_TOO_LARGE,
    STATUS_USED,
)


class Layer(Protocol):
    """What a style needs of a layer (a :class:`damagemap.gis.Layer` is one; gis writes the
    styles, so this module does not import it)."""

    name: str
    geometry_type: str
    columns: dict[str, list[Any]]
    description: str


#: The QGIS version the QML header names (the format is read by every QGIS 3).
QGIS_VERSION = "3.28.0-Firenze"
STYLE_NAME = "damagemap"
#: ``update_time`` of the rows: when these style definitions last changed.
STYLES_UPDATED = "2026-12-15T00:00:00.000Z"

#: Column aliases shown in QGIS's attribute table and forms.
ALIASES = {
    "image": "Photo",
    "status": "Status",
    "footprint_status": "Footprint status",
    # The photos layer's boolean column named after the status.
    STATUS_USED: "Used (georeferenced, kept by the filters)",
    "probability": "Damage probability",
    "is_damage": "Classified as damage",
    "n_polygons": "CAM polygons",
    "cam_area_m2": "CAM damage on the ground (m²)",
    "cam_area_km2": "CAM damage on the ground (km²)",
    "problems": "Problems",
    "area_m2": "Area (m²)",
    "area_ha": "Area (ha)",
    "area_acres": "Area (acres)",
    "area_km2": "Area (km²)",
    "aspect_ratio": "Aspect ratio",
    "inlier_ratio": "Homography inlier ratio",
    "region": "Region id",
    "votes": "Votes (damage photos)",
    "seen": "Seen by (used photos)",
    "agreement": "Agreement (votes / seen)",
    "images": "Damage photos",
    "probabilities": "Their probabilities",
    "max_probability": "Highest probability",
    "mean_probability": "Mean probability",
    "georeferenced": "Georeferenced",
    "votes_min": "At least this many votes",
}

#: Footprint statuses (georeference contract), their colour and label.
STATUS_CLASSES = (
    (STATUS_USED, "46,125,50", "Used"),
    (STATUS_LOW_INLIERS, "120,120,120", "Filtered: few homography inliers"),
    (STATUS_HORIZON, "150,150,150", "Filtered: sees the horizon"),
    (STATUS_TOO_LARGE, "170,120,60", "Filtered: above gamma_area"),
    (STATUS_TOO_ELONGATED, "120,90,160", "Filtered: above gamma_aspect"),
)


@dataclass
class StyleClass:
    """One class of a style: a value range (graduated) or a value (categorized)."""

    label: str
    rgb: tuple[int, int, int]
    lower: float | None = None
    upper: float | None = None
    value: str | None = None
    dashed: bool = False


def _rgb(value: float, cmap: str) -> tuple[int, int, int]:
    r, g, b, _ = colormaps[cmap](min(1.0, max(0.0, value)))
    return (round(r * 255), round(g * 255), round(b * 255))


def votes_classes(max_votes: int) -> list[StyleClass]:
    """One class per vote count 1..4 and a last one for 5 or more (light to dark red)."""
    top = max(1, max_votes)
    last = min(top, 5)
    out = []
    for v in range(1, last + 1):
        upper = float(top) + 0.5 if v == last else v + 0.5
        if v == last and top > last:
            label = f"{v}-{top} votes"
        else:
            label = f"{v} vote" + ("s" if v > 1 else "")
        shade = 0.35 + 0.6 * (v - 1) / (last - 1) if last > 1 else 0.7
        out.append(StyleClass(label, _rgb(shade, "Reds"), v - 0.5, upper))
    return out


def probability_classes() -> list[StyleClass]:
    """Five equal classes of damage probability, in the map's coolwarm colours."""
    edges = [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    return [
        StyleClass(
            f"{lo:.1f} - {hi:.1f}",
            _rgb((lo + hi) / 2, "coolwarm"),
            lo,
            hi + (1e-9 if hi == 1 else 0),
        )
        for lo, hi in zip(edges[:-1], edges[1:], strict=True)
    ]


def status_classes() -> list[StyleClass]:
    out = []
    for value, rgb, label in STATUS_CLASSES:
        r, g, b = (int(c) for c in rgb.split(","))
        out.append(StyleClass(label, (r, g, b), value=value, dashed=value != STATUS_USED))
    return out


@dataclass
class LayerStyle:
    """What a layer is drawn by: one attribute and its classes (or one symbol)."""

    kind: str  # "graduated", "categorized" or "single"
    geometry: str  # "point" or "polygon"
    attribute: str | None
    classes: list[StyleClass]


def style_for(layer: Layer) -> LayerStyle:
    """The style of one damagemap layer (by name; unknown layers get a single symbol)."""
    geometry = "point" if "Point" in layer.geometry_type else "polygon"
    name = layer.name
    if name in ("damage", "damage_footprints"):
        votes = [int(v) for v in layer.columns.get("votes", []) if v is not None]
        return LayerStyle("graduated", geometry, "votes", votes_classes(max(votes, default=3)))
    if name in ("photos", "damage_points"):
        return LayerStyle("graduated", geometry, "probability", probability_classes())
    if name == "footprints":
        return LayerStyle("categorized", geometry, "status", status_classes())
    colour = (165, 15, 21) if name.startswith("damage_votes") else (224, 138, 0)
    label = name.replace("_", " ")
    return LayerStyle("single", geometry, None, [StyleClass(label, colour)])


# -- QML ----------------------------------------------------------------------------------


def _opt(name: str, value: str) -> str:
    return f'<Option name="{name}" type="QString" value={quoteattr(value)}/>'


def _qml_symbol(index: int, cls: StyleClass, geometry: str) -> str:
    rgb = ",".join(map(str, cls.rgb))
    if geometry == "point":
        opts = "".join(
            [
                _opt("name", "circle"),
                _opt("color", f"{rgb},230"),
                _opt("outline_color", "35,35,35,255"),
                _opt("outline_width", "0.2"),
                _opt("outline_width_unit", "MM"),
                _opt("size", "2.6"),
                _opt("size_unit", "MM"),
            ]
        )
        layer = f'<layer class="SimpleMarker" enabled="1" locked="0" pass="0"><Option type="Map">{opts}</Option></layer>'
        return f'<symbol type="marker" name="{index}" alpha="1" clip_to_extent="1" force_rhr="0">{layer}</symbol>'
    single_outline = cls.value is None and cls.lower is None
    fill_alpha = 0 if cls.dashed else (90 if single_outline or cls.value is not None else 170)
    opts = "".join(
        [
            _opt("color", f"{rgb},{fill_alpha}"),
            _opt("style", "no" if cls.dashed else "solid"),
            _opt("outline_color", f"{rgb},255"),
            _opt("outline_style", "dash" if cls.dashed else "solid"),
            _opt("outline_width", "0.26"),
            _opt("outline_width_unit", "MM"),
        ]
    )
    layer = f'<layer class="SimpleFill" enabled="1" locked="0" pass="0"><Option type="Map">{opts}</Option></layer>'
    return f'<symbol type="fill" name="{index}" alpha="1" clip_to_extent="1" force_rhr="0">{layer}</symbol>'


def _fmt(x: float) -> str:
    return repr(float(x)) if math.isfinite(x) else "0"


def qml(style: LayerStyle, layer: Layer) -> str:
    """A QGIS 3 QML document (renderer + field aliases) for ``layer``."""
    symbols = "".join(_qml_symbol(i, c, style.geometry) for i, c in enumerate(style.classes))
    if style.kind == "graduated":
        ranges = "".join(
            f'<range lower="{_fmt(c.lower or 0.0)}" upper="{_fmt(c.upper or 0.0)}" symbol="{i}"'
            f' label={quoteattr(c.label)} render="true" uuid="{{{uuid.uuid5(uuid.NAMESPACE_URL, layer.name + c.label)}}}"/>'
            for i, c in enumerate(style.classes)
        )
        renderer = (
            f'<renderer-v2 type="graduatedSymbol" attr={quoteattr(style.attribute or "")}'
            ' graduatedMethod="GraduatedColor" symbollevels="0" forceraster="0" enableorderby="0"'
            ' referencescale="-1">'
            f"<ranges>{ranges}</ranges><symbols>{symbols}</symbols>"
            '<mode name="manual"/><rotation/><sizescale/></renderer-v2>'
        )
    elif style.kind == "categorized":
        cats = "".join(
            f'<category value={quoteattr(c.value or "")} symbol="{i}" label={quoteattr(c.label)}'
            f' render="true" type="string" uuid="{{{uuid.uuid5(uuid.NAMESPACE_URL, layer.name + c.label)}}}"/>'
            for i, c in enumerate(style.classes)
        )
        renderer = (
            f'<renderer-v2 type="categorizedSymbol" attr={quoteattr(style.attribute or "")}'
            ' symbollevels="0" forceraster="0" enableorderby="0" referencescale="-1">'
            f"<categories>{cats}</categories><symbols>{symbols}</symbols>"
            "<rotation/><sizescale/></renderer-v2>"
        )
    else:
        renderer = (
            '<renderer-v2 type="singleSymbol" symbollevels="0" forceraster="0" enableorderby="0"'
            f' referencescale="-1"><symbols>{symbols}</symbols><rotation/><sizescale/></renderer-v2>'
        )
    aliases = "".join(
        f'<alias field={quoteattr(col)} index="{i}" name={quoteattr(ALIASES.get(col, col))}/>'
        for i, col in enumerate(layer.columns)
    )
    geometry_type = "0" if style.geometry == "point" else "2"
    display = (
        "image" if "image" in layer.columns else ("region" if "region" in layer.columns else "")
    )
    return (
        "<!DOCTYPE qgis PUBLIC 'http://mrcc.com/qgis.dtd' 'SYSTEM'>\n"
        f'<qgis version="{QGIS_VERSION}" styleCategories="Symbology|Fields">'
        f"{renderer}<aliases>{aliases}</aliases>"
        f"<previewExpression>{escape(chr(34) + display + chr(34)) if display else ''}</previewExpression>"
        f"<layerGeometryType>{geometry_type}</layerGeometryType></qgis>\n"
    )


# -- SLD ----------------------------------------------------------------------------------

SLD_NS = "http://www.opengis.net/sld"
OGC_NS = "http://www.opengis.net/ogc"


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def _sld_symbolizer(cls: StyleClass, geometry: str) -> str:
    colour = _hex(cls.rgb)
    if geometry == "point":
        return (
            "<sld:PointSymbolizer><sld:Graphic><sld:Mark><sld:WellKnownName>circle</sld:WellKnownName>"
            f'<sld:Fill><sld:CssParameter name="fill">{colour}</sld:CssParameter></sld:Fill>'
            '<sld:Stroke><sld:CssParameter name="stroke">#232323</sld:CssParameter>'
            '<sld:CssParameter name="stroke-width">0.5</sld:CssParameter></sld:Stroke>'
            "</sld:Mark><sld:Size>8</sld:Size></sld:Graphic></sld:PointSymbolizer>"
        )
    fill = (
        ""
        if cls.dashed
        else f'<sld:Fill><sld:CssParameter name="fill">{colour}</sld:CssParameter>'
        f'<sld:CssParameter name="fill-opacity">{0.35 if cls.value is not None or cls.lower is None else 0.65}</sld:CssParameter></sld:Fill>'
    )
    dash = '<sld:CssParameter name="stroke-dasharray">4 2</sld:CssParameter>' if cls.dashed else ""
    return (
        f"<sld:PolygonSymbolizer>{fill}<sld:Stroke>"
        f'<sld:CssParameter name="stroke">{colour}</sld:CssParameter>'
        f'<sld:CssParameter name="stroke-width">1</sld:CssParameter>{dash}'
        "</sld:Stroke></sld:PolygonSymbolizer>"
    )


def _sld_filter(style: LayerStyle, cls: StyleClass) -> str:
    prop = f"<ogc:PropertyName>{escape(style.attribute or '')}</ogc:PropertyName>"
    if style.kind == "graduated":
        return (
            "<ogc:Filter><ogc:And>"
            f"<ogc:PropertyIsGreaterThanOrEqualTo>{prop}<ogc:Literal>{_fmt(cls.lower or 0.0)}</ogc:Literal></ogc:PropertyIsGreaterThanOrEqualTo>"
            f"<ogc:PropertyIsLessThan>{prop}<ogc:Literal>{_fmt(cls.upper or 0.0)}</ogc:Literal></ogc:PropertyIsLessThan>"
            "</ogc:And></ogc:Filter>"
        )
    if style.kind == "categorized":
        return (
            f"<ogc:Filter><ogc:PropertyIsEqualTo>{prop}<ogc:Literal>{escape(cls.value or '')}"
            "</ogc:Literal></ogc:PropertyIsEqualTo></ogc:Filter>"
        )
    return ""


def sld(style: LayerStyle, layer: Layer) -> str:
    """An SLD 1.0.0 document with one rule per class."""
    rules = "".join(
        f"<sld:Rule><sld:Name>{escape(c.label)}</sld:Name><sld:Title>{escape(c.label)}</sld:Title>"
        f"{_sld_filter(style, c)}{_sld_symbolizer(c, style.geometry)}</sld:Rule>"
        for c in style.classes
    )
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<sld:StyledLayerDescriptor version="1.0.0" xmlns:sld="{SLD_NS}" xmlns:ogc="{OGC_NS}"'
        ' xmlns:xlink="http://www.w3.org/1999/xlink"'
        ' xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"'
        ' xsi:schemaLocation="http://www.opengis.net/sld http://schemas.opengis.net/sld/1.0.0/StyledLayerDescriptor.xsd">'
        f"<sld:NamedLayer><sld:Name>{escape(layer.name)}</sld:Name><sld:UserStyle>"
        f"<sld:Name>{STYLE_NAME}</sld:Name><sld:Title>{escape(layer.description or layer.name)}</sld:Title>"
        f"<sld:FeatureTypeStyle>{rules}</sld:FeatureTypeStyle>"
        "</sld:UserStyle></sld:NamedLayer></sld:StyledLayerDescriptor>\n"
    )


# -- the table ----------------------------------------------------------------------------

#: The ``layer_styles`` table as QGIS creates it in a GeoPackage.
LAYER_STYLES_DDL = """CREATE TABLE IF NOT EXISTS layer_styles (
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  f_table_catalog TEXT(256),
  f_table_schema TEXT(256),
  f_table_name TEXT(256),
  f_geometry_column TEXT(256),
  styleName TEXT(30),
  styleQML TEXT,
  styleSLD TEXT,
  useAsDefault BOOLEAN,
  description TEXT,
  owner TEXT(30),
  ui TEXT(30),
  update_time DATETIME DEFAULT (strftime('%Y-%m-%dT%H:%M:%fZ','now'))
)"""


def write_layer_styles(gpkg: str | Path, layers: Sequence[Layer]) -> int:
    """Add (or replace) the ``layer_styles`` rows of ``layers`` in the GeoPackage ``gpkg``."""
    # The date the styles were last changed, not the time of writing: reruns of a run give
    # identical GeoPackage contents (the resume tests compare every layer, this table too).
    now = STYLES_UPDATED
    con = sqlite3.connect(str(gpkg))
    try:
        with con:
            con.execute(LAYER_STYLES_DDL)
            # A non-spatial table is listed in gpkg_contents as "attributes" (as QGIS does).
            con.execute(
                "INSERT OR REPLACE INTO gpkg_contents (table_name, data_type, identifier,"
                " description, last_change) VALUES ('layer_styles', 'attributes', 'layer_styles',"
                " 'QGIS styles (QML and SLD) of the layers of this GeoPackage', ?)",
                (now,),
            )
            geom_cols = dict(
                con.execute("SELECT table_name, column_name FROM gpkg_geometry_columns").fetchall()
            )
            n = 0
            for layer in layers:
                style = style_for(layer)
                con.execute(
                    "DELETE FROM layer_styles WHERE f_table_name = ? AND styleName = ?",
                    (layer.name, STYLE_NAME),
                )
                row: tuple[Any, ...] = (
                    "",
                    "",
                    layer.name,
                    geom_cols.get(layer.name, "geom"),
                    STYLE_NAME,
                    qml(style, layer),
                    sld(style, layer),
                    1,
                    layer.description or layer.name,
                    "damagemap",
                    None,
                    now,
                )
                con.execute(
                    "INSERT INTO layer_styles (f_table_catalog, f_table_schema, f_table_name,"
                    " f_geometry_column, styleName, styleQML, styleSLD, useAsDefault, description,"
                    " owner, ui, update_time) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    row,
                )
                n += 1
    finally:
        con.close()
    return n
