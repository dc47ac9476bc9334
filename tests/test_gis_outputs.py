"""GIS outputs an analyst opens unchanged: clean layers, areas, QGIS styles, booleans, CRS."""

from __future__ import annotations

import json
import sqlite3
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon, box

from damagemap.config import LocalizeSettings, Settings
from damagemap.errors import ConfigError
from damagemap.gis import _layer_wkb, _plain_column, read_vector
from damagemap.localize import M2_PER_ACRE, clean_pieces, localize, partition
from damagemap.styles import STATUS_CLASSES
from damagemap.workdir import WorkDir
from localize_fixtures import SynthPhoto, write_synthetic_run

SLD = "{http://www.opengis.net/sld}"
OGC = "{http://www.opengis.net/ogc}"
STYLE_COLUMNS = [
    "id",
    "f_table_catalog",
    "f_table_schema",
    "f_table_name",
    "f_geometry_column",
    "styleName",
    "styleQML",
    "styleSLD",
    "useAsDefault",
    "description",
    "owner",
    "ui",
    "update_time",
]


def _photos() -> list[SynthPhoto]:
    # Two damage photos whose damage overlaps (votes 2), plus many 2 m x 2 m specks that
    # touch only each other (the sliver bug of the issue) and a 1 m x 1 m hole.
    specks = [box(600 + 2 * i, 600, 602 + 2 * i, 602) for i in range(5)]
    holed = Polygon(
        [(0, 0), (400, 0), (400, 400), (0, 400)], [[(50, 50), (51, 50), (51, 51), (50, 51)]]
    )
    return [
        SynthPhoto("a.jpg", polygons=[holed, *specks]),
        SynthPhoto("b.jpg", offset=(100.0, 0.0), polygons=[box(0, 0, 300, 300)]),
        SynthPhoto("c.jpg", offset=(0.0, -150.0), is_damage=False, probability=0.1, polygons=[]),
    ]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[WorkDir, dict]:
    work = WorkDir(tmp_path_factory.mktemp("gis") / "out")
    write_synthetic_run(work, _photos())
    return work, localize(work, LocalizeSettings())


def test_tiny_pieces_touching_only_each_other_are_merged_then_dropped() -> None:
    # Five 4 m2 squares in a row: together 20 m2 < 25 m2 and no larger neighbour: dropped.
    specks = [(box(2 * i, 0, 2 * i + 2, 2), ((i,), 1)) for i in range(5)]
    assert clean_pieces(specks, 25.0) == {}
    # Eight of them (32 m2) merge into one piece of one key.
    specks = [(box(2 * i, 0, 2 * i + 2, 2), ((i,), 1)) for i in range(8)]
    out = clean_pieces(specks, 25.0)
    assert len(out) == 1 and next(iter(out.values())).area == pytest.approx(32.0)
    # A small piece beside a big one joins it and takes its key; area is conserved.
    big, small = (box(0, 0, 100, 100), ((0,), 1)), (box(100, 0, 102, 3), ((0, 1), 2))
    out = clean_pieces([big, small], 25.0)
    assert list(out) == [((0,), 1)] and out[((0,), 1)].area == pytest.approx(10006.0)
    # A point contact is not a border: the far corner speck is dropped, not merged.
    out = clean_pieces([big, (box(100, 100, 102, 102), ((1,), 1))], 25.0)
    assert list(out) == [((0,), 1)] and out[((0,), 1)].area == pytest.approx(10000.0)


def test_partition_regions_and_parts_respect_the_minimum_area() -> None:
    sources = [box(0, 0, 100, 100), box(99.9, 0, 200, 100.05)]  # thin overlap slivers
    regions = partition(sources, min_area=25.0)
    assert regions and all(r.geometry.is_valid for r in regions)
    for r in regions:
        assert all(p.area >= 25.0 for p in shapely.get_parts(r.geometry))
    total = sum(r.geometry.area for r in regions)
    assert total == pytest.approx(shapely.union_all(sources).area, rel=1e-6)
    # With 0 every face of the arrangement stays (the slivers included).
    assert len(partition(sources, min_area=0.0)) > len(regions)


def test_damage_layers_are_clean_with_three_area_units(run: tuple[WorkDir, dict]) -> None:
    work, summary = run
    for name, path in (("damage", work.damage_geojson), ("damage_footprints", None)):
        layer = read_vector(work.gpkg, layer=name)
        assert layer.geometries and all(g is not None and not g.is_empty for g in layer.geometries)
        for g in layer.geometries:
            assert g is not None and g.is_valid
            assert all(p.area >= 25.0 for p in shapely.get_parts(g))
            # The 1 m2 hole is filled.
            assert all(len(p.interiors) == 0 for p in shapely.get_parts(g))
        for g, m2, ha, ac, km2 in zip(
            layer.geometries,
            layer.columns["area_m2"],
            layer.columns["area_ha"],
            layer.columns["area_acres"],
            layer.columns["area_km2"],
            strict=True,
        ):
            assert m2 == pytest.approx(g.area, abs=0.01)
            assert ha == pytest.approx(m2 / 1e4, abs=1e-6)
            assert ac == pytest.approx(m2 / M2_PER_ACRE, abs=1e-6)
            assert km2 == pytest.approx(m2 / 1e6, abs=1e-8)
        if path is not None:
            fc = json.loads(path.read_text())
            assert all(f["geometry"] for f in fc["features"])
    # The specks (5 x 4 m2, touching only each other) are gone.
    a, b = _photos()[:2]
    expected = shapely.union_all([a.to_local(box(0, 0, 400, 400)), b.to_local(box(0, 0, 300, 300))])
    assert summary["area_km2"]["cam"] * 1e6 == pytest.approx(expected.area, rel=1e-5)
    assert max(read_vector(work.gpkg, layer="damage").columns["votes"]) == 2
    assert summary["min_region_area_m2"] == 25.0 and "area_acres" in summary


def test_geojson_is_compact_with_one_crs_key(run: tuple[WorkDir, dict]) -> None:
    work, _ = run
    for path in (work.damage_geojson, work.damage_footprints_geojson, work.damage_points_geojson):
        text = path.read_text()
        assert "\n " not in text and ": " not in text.splitlines()[0]
        data = json.loads(text)
        assert data["local_crs"] == "EPSG:32615" and "crs_local" not in data


def _styles(gpkg) -> list[dict]:
    con = sqlite3.connect(gpkg)
    try:
        cols = [r[1] for r in con.execute("PRAGMA table_info(layer_styles)")]
        rows = con.execute("SELECT * FROM layer_styles").fetchall()
        contents = dict(con.execute("SELECT table_name, description FROM gpkg_contents"))
    finally:
        con.close()
    assert cols == STYLE_COLUMNS
    return [dict(zip(cols, r, strict=True)) | {"_contents": contents} for r in rows]


def test_every_layer_has_a_default_qgis_style(run: tuple[WorkDir, dict]) -> None:
    import pyogrio

    work, _ = run
    # layer_styles is an attributes table of the GeoPackage (listed by GDAL as a layer).
    layers = {str(n) for n, _t in pyogrio.list_layers(work.gpkg)} - {"layer_styles"}
    assert {"damage_votes_ge_1", "damage_footprints_votes_ge_3"} <= layers
    rows = _styles(work.gpkg)
    assert {r["f_table_name"] for r in rows} == layers
    contents = rows[0]["_contents"]
    for r in rows:
        assert r["useAsDefault"] == 1 and r["styleName"] == "damagemap"
        assert r["f_geometry_column"] == "geom"
        assert r["description"] and contents[r["f_table_name"]] == r["description"]
        qml = ET.fromstring(r["styleQML"].split("\n", 1)[1])  # past the DOCTYPE line
        assert qml.tag == "qgis" and qml.get("version", "").startswith("3.")
        renderer = qml.find("renderer-v2")
        assert renderer is not None
        symbols = {s.get("name") for s in renderer.iter("symbol")}
        sld = ET.fromstring(r["styleSLD"].encode())
        assert sld.tag == f"{SLD}StyledLayerDescriptor" and sld.get("version") == "1.0.0"
        assert sld.findtext(f"{SLD}NamedLayer/{SLD}Name") == r["f_table_name"]
        rules = sld.findall(f".//{SLD}FeatureTypeStyle/{SLD}Rule")
        assert rules and all(
            rule.find(f"{SLD}PolygonSymbolizer") is not None
            or rule.find(f"{SLD}PointSymbolizer") is not None
            for rule in rules
        )
        name = r["f_table_name"]
        if name in ("damage", "damage_footprints"):
            assert renderer.get("type") == "graduatedSymbol" and renderer.get("attr") == "votes"
            ranges = renderer.findall("ranges/range")
            assert {rg.get("symbol") for rg in ranges} <= symbols
            lows = [float(rg.get("lower")) for rg in ranges]
            highs = [float(rg.get("upper")) for rg in ranges]
            assert lows == sorted(lows) and all(
                h == lo for h, lo in zip(highs, lows[1:], strict=False)
            )
            layer = read_vector(work.gpkg, layer=name)
            assert all(lows[0] <= v < highs[-1] for v in layer.columns["votes"])
            assert len(rules) == len(ranges)
            assert all(rule.find(f"{OGC}Filter/{OGC}And") is not None for rule in rules)
            aliases = {a.get("field"): a.get("name") for a in qml.iter("alias")}
            assert aliases["votes"] == "Votes (damage photos)"
        elif name in ("photos", "damage_points"):
            assert renderer.get("attr") == "probability"
            ranges = renderer.findall("ranges/range")
            assert float(ranges[0].get("lower")) == 0.0 and float(ranges[-1].get("upper")) >= 1.0
        elif name == "footprints":
            assert renderer.get("type") == "categorizedSymbol"
            values = [c.get("value") for c in renderer.findall("categories/category")]
            assert values == [s[0] for s in STATUS_CLASSES]
        else:
            assert renderer.get("type") == "singleSymbol"


def test_yes_no_fields_are_gpkg_booleans(run: tuple[WorkDir, dict]) -> None:
    import pyogrio

    work, _ = run
    info = pyogrio.read_info(work.gpkg, layer="photos")
    dtypes = dict(zip(info["fields"], info["dtypes"], strict=True))
    assert dtypes["used"] == "bool"
    con = sqlite3.connect(work.gpkg)
    try:
        for table, column in (
            ("photos", "used"),
            ("photos", "is_damage"),
            ("damage_points", "georeferenced"),
        ):
            decl = {r[1]: r[2] for r in con.execute(f'PRAGMA table_info("{table}")')}
            assert decl[column] == "BOOLEAN", (table, column)
    finally:
        con.close()


def test_photos_layer_lists_photo_files_not_ignored_entries(tmp_path) -> None:
    """The photos layer has one record per photo file, usable or not (null geometry), and
    none for the entries ingest ``ignored`` (not photos), in the GPKG and the FileGDB."""
    from damagemap.geo import feature, write_geojson
    from damagemap.ingest import PhotoRecord

    work = WorkDir(tmp_path / "out")
    write_synthetic_run(work, _photos())
    feats = json.loads(work.images_geojson.read_text())["features"]
    for image, status in (
        ("notes.txt", "ignored"),
        ("._a.jpg", "ignored"),
        ("raw/", "ignored"),
        ("cut.jpg", "unreadable"),
        ("a copy.jpg", "duplicate"),
    ):
        rec = PhotoRecord(image=image, status=status, reason="fixture")
        feats.append(feature(None, rec.properties()))
    write_geojson(work.images_geojson, feats)
    localize(work, LocalizeSettings(formats=["gpkg", "gdb"]))
    for path in (work.gpkg, work.gdb):
        photos = read_vector(path, layer="photos")
        rows = dict(zip(photos.columns["image"], photos.columns["status"], strict=True))
        assert rows == {
            "a.jpg": "ok",
            "b.jpg": "ok",
            "c.jpg": "ok",
            "cut.jpg": "unreadable",
            "a copy.jpg": "duplicate",
        }, path
        located = {
            i: g is not None
            for i, g in zip(photos.columns["image"], photos.geometries, strict=True)
        }
        assert located == {i: s == "ok" for i, s in rows.items()}


def test_output_crs_option(tmp_path) -> None:
    work = WorkDir(tmp_path / "out")
    write_synthetic_run(work, _photos())
    utm = localize(work, LocalizeSettings())
    utm_damage = read_vector(work.gpkg, layer="damage")
    summary = localize(work, LocalizeSettings(crs="EPSG:3452"))  # Louisiana South (ftUS)
    assert summary["output_crs"] == "EPSG:3452" and summary["local_crs"] == "EPSG:32615"
    damage = read_vector(work.gpkg, layer="damage")
    assert damage.crs is not None and damage.crs.to_epsg() == 3452
    # Areas stay in m2 from the UTM computation; the geometry is in US survey feet.
    assert damage.columns["area_m2"] == utm_damage.columns["area_m2"]
    ft2 = (1200 / 3937) ** 2
    for g, m2 in zip(damage.geometries, damage.columns["area_m2"], strict=True):
        assert g is not None and g.area * ft2 == pytest.approx(m2, rel=2e-3)
    # GeoJSON stays WGS84 whatever the GIS CRS.
    assert json.loads(work.damage_geojson.read_text())["features"][0]["geometry"]["coordinates"]
    assert summary["area_km2"] == utm["area_km2"]
    _styles(work.gpkg)
    with pytest.raises(ConfigError, match="localize.crs"):
        Settings.load(overrides={"localize.crs": "EPSG:999999"})


def test_minimum_area_setting_is_validated() -> None:
    with pytest.raises(ConfigError, match="min_region_area_m2"):
        LocalizeSettings(min_region_area_m2=-1.0)
    assert np.isfinite(LocalizeSettings().min_region_area_m2)


def test_evaluate_is_unchanged_by_the_output_crs(tmp_path) -> None:
    from damagemap.config import EvaluateSettings
    from damagemap.evaluate import evaluate
    from damagemap.geo import feature, write_geojson
    from localize_fixtures import frame, origin

    x0, y0 = origin()
    ref = tmp_path / "flood.geojson"
    write_geojson(ref, [feature(frame().geometry_to_wgs84(box(x0, y0 - 100, x0 + 300, y0)), {})])
    settings = EvaluateSettings(grid_area_km2=[1.0], grid_aspect=[4.0])
    results = []
    for crs in (None, "EPSG:3452"):
        work = WorkDir(tmp_path / f"out-{crs}")
        write_synthetic_run(work, _photos())
        localize(work, LocalizeSettings(crs=crs))
        evaluate(work, ref, None, settings)
        results.append(json.loads(work.evaluation_json.read_text()))
    utm, state_plane = results
    for key in ("footprints", "cam"):
        for metric in ("precision", "recall", "area_km2"):
            # Through State Plane feet and back: equal up to float rounding.
            assert state_plane[key][metric] == pytest.approx(utm[key][metric], rel=1e-4), (
                key,
                metric,
            )


def _reference_wkb(geoms: list, geometry_type: str) -> list:
    """WKB per geometry as written one at a time before the vectorised path."""
    out = []
    for g in geoms:
        if g is None or g.is_empty:
            out.append(None)
        elif geometry_type == "MultiPolygon" and g.geom_type == "Polygon":
            out.append(shapely.to_wkb(shapely.MultiPolygon([g])))
        else:
            out.append(shapely.to_wkb(g))
    return out


def test_layer_wkb_matches_one_at_a_time() -> None:
    geoms = [
        box(0, 0, 1, 1),
        None,
        Polygon(),
        shapely.from_wkt("POLYGON Z ((0 0 1, 1 0 2, 1 1 3, 0 0 1))"),
        shapely.MultiPolygon([box(0, 0, 1, 1), box(2, 2, 3.123456789, 3)]),
        Polygon([(0, 0), (0, 10), (10, 10), (10, 0)], [[(2, 2), (4, 2), (4, 4), (2, 4)]]),
        shapely.from_wkt("GEOMETRYCOLLECTION (POINT (1 2))"),
        shapely.Point(1.5, 2.5),
    ]
    for kind in ("MultiPolygon", "Point", "Polygon"):
        assert list(_layer_wkb(geoms, kind)) == _reference_wkb(geoms, kind)
    assert list(_layer_wkb([], "MultiPolygon")) == []
    assert list(_layer_wkb([None, Polygon()], "MultiPolygon")) == [None, None]


def test_json_columns_match_json_dumps() -> None:
    values = [["a.jpg", "b.jpg"], None, [0.1234, None], {"k": [1, 2]}, "x", 3.5]
    expected = [None if v is None else json.dumps(v, separators=(",", ":")) for v in values]
    expected[4:] = ["x", "3.5"]
    assert list(_plain_column(values)) == expected
