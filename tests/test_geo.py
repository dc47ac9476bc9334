"""Geo utilities: UTM zone choice, WGS84 <-> local round trips, RFC 7946 GeoJSON output."""

from __future__ import annotations

import functools
import gc
import json
from pathlib import Path

import numpy as np
import pytest
import shapely
import shapely.affinity
from shapely.geometry import LineString, MultiPolygon, Point, Polygon

from damagemap.errors import InputError
from damagemap.geo import (
    LocalFrame,
    _gc_paused,
    _orient_rfc7946,
    _polygonal_geojson,
    _round_coords,
    feature,
    feature_geometry,
    geometries_to_geojson,
    geometry_to_geojson,
    read_geojson,
    transform_geometry,
    utm_epsg,
    write_geojson,
)


@pytest.mark.parametrize(
    ("lon", "lat", "epsg"),
    [
        (-91.19, 30.45, 32615),  # Baton Rouge
        (-83.30, 41.03, 32617),  # Seneca, Ohio
        (151.21, -33.86, 32756),  # Sydney: southern hemisphere
        (-43.21, -22.95, 32723),  # Rio de Janeiro: south and west
        (0.0, 0.0, 32631),  # zone 31 starts at the prime meridian; the equator counts as north
        (-180.0, 10.0, 32601),
        (179.99, -10.0, 32760),
    ],
)
def test_utm_zone(lon: float, lat: float, epsg: int) -> None:
    assert utm_epsg(lon, lat) == epsg


def test_utm_zone_rejects_out_of_range() -> None:
    with pytest.raises(InputError, match="out of range"):
        utm_epsg(200.0, 10.0)
    with pytest.raises(InputError, match="out of range"):
        utm_epsg(10.0, -91.0)


def test_frame_for_points_uses_centroid_and_handles_antimeridian() -> None:
    assert LocalFrame.for_points([-91.2, -91.1], [30.4, 30.5]).epsg == 32615
    assert LocalFrame.for_points([151.2], [-33.9]).crs_name == "EPSG:32756"
    # Arithmetic mean of 179.9 and -179.9 is 0 (zone 31, half a world away).
    assert LocalFrame.for_points([179.9, -179.9], [10.0, 10.0]).epsg in (32601, 32660)
    with pytest.raises(InputError):
        LocalFrame.for_points([], [])


@pytest.mark.parametrize(("lon", "lat"), [(-91.19, 30.45), (151.21, -33.86), (-43.21, -22.95)])
def test_round_trip_below_a_millimetre(lon: float, lat: float) -> None:
    frame = LocalFrame.for_points([lon], [lat])
    rng = np.random.default_rng(0)
    lons = lon + rng.uniform(-0.05, 0.05, 200)
    lats = lat + rng.uniform(-0.05, 0.05, 200)
    x, y = frame.to_local(lons, lats)
    back_lon, back_lat = frame.to_wgs84(x, y)
    # Errors measured in metres by projecting the round-tripped points again.
    x2, y2 = frame.to_local(back_lon, back_lat)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-3
    assert np.max(np.abs(back_lat - lats)) < 1e-8  # 1e-8 degrees ~ 1 mm
    if lat < 0:
        assert np.all(y > 5_000_000)  # southern zones use a 10,000 km false northing


def test_local_distances_are_metric() -> None:
    frame = LocalFrame(32615)
    # 0.001 degree of latitude is about 110.9 m near 30 N.
    x, y = frame.to_local([-91.19, -91.19], [30.450, 30.451])
    assert float(np.hypot(x[1] - x[0], y[1] - y[0])) == pytest.approx(110.86, abs=0.2)


def test_geometry_transforms_round_trip() -> None:
    frame = LocalFrame(32615)
    square = Polygon([(-91.19, 30.45), (-91.18, 30.45), (-91.18, 30.46), (-91.19, 30.46)])
    local = frame.geometry_to_local(square)
    assert 1.0e6 < local.area < 1.2e6  # about 960 m x 1110 m
    back = frame.geometry_to_wgs84(local)
    assert back.equals_exact(square, 1e-9)
    other = transform_geometry(square, 4326, 32615)
    assert other.equals_exact(local, 1e-6)


def _ring_is_ccw(ring: list[list[float]]) -> bool:
    return shapely.LinearRing(ring).is_ccw


def test_geojson_rings_counter_clockwise_holes_clockwise() -> None:
    outer_cw = [(0, 0), (0, 1), (1, 1), (1, 0)]
    hole_ccw = [(0.2, 0.2), (0.8, 0.2), (0.8, 0.8), (0.2, 0.8)]
    poly = Polygon(outer_cw, [hole_ccw])
    gj = geometry_to_geojson(poly)
    assert gj is not None and gj["type"] == "Polygon"
    outer, hole = gj["coordinates"]
    assert _ring_is_ccw(outer) and not _ring_is_ccw(hole)
    multi = geometry_to_geojson(MultiPolygon([poly, Polygon([(2, 0), (2, 1), (3, 1), (3, 0)])]))
    assert multi is not None
    for part in multi["coordinates"]:
        assert _ring_is_ccw(part[0])
        assert all(not _ring_is_ccw(h) for h in part[1:])


def test_geojson_seven_decimals_lon_lat_order() -> None:
    gj = geometry_to_geojson(Point(-91.123456789123, 30.987654321987))
    assert gj == {"type": "Point", "coordinates": [-91.1234568, 30.9876543]}
    line = geometry_to_geojson(LineString([(-91.123456789, 30.1), (-91.2, 30.123456789)]))
    assert line is not None
    for coord in line["coordinates"]:
        for value in coord:
            assert round(value, 7) == value
    assert geometry_to_geojson(None) is None
    assert geometry_to_geojson(Polygon()) is None


def test_write_and_read_geojson(tmp_path: Path) -> None:
    path = tmp_path / "out.geojson"
    square = Polygon([(-91.19, 30.45), (-91.19, 30.46), (-91.18, 30.46), (-91.18, 30.45)])
    write_geojson(path, [feature(square, {"image": "a.jpg"}), feature(None, {"image": "b.jpg"})])
    data = json.loads(path.read_text())
    assert data["type"] == "FeatureCollection" and "crs" not in data  # RFC 7946: WGS84 only
    feats = read_geojson(path)
    assert [f["properties"]["image"] for f in feats] == ["a.jpg", "b.jpg"]
    geom = feature_geometry(feats[0])
    assert geom is not None and geom.exterior.is_ccw  # written clockwise, published CCW
    assert geom.symmetric_difference(square).area < 1e-12
    assert feature_geometry(feats[1]) is None
    assert not list(tmp_path.glob(".*tmp*"))


def test_read_geojson_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_geojson(tmp_path / "missing.geojson")
    bad = tmp_path / "bad.geojson"
    bad.write_text("{not json")
    with pytest.raises(InputError, match="not valid GeoJSON"):
        read_geojson(bad)
    point = tmp_path / "point.geojson"
    point.write_text(json.dumps({"type": "Point", "coordinates": [0, 0]}))
    with pytest.raises(InputError, match="FeatureCollection"):
        read_geojson(point)


def test_sliver_below_the_grid_becomes_null() -> None:
    sliver = Polygon([(0, 0), (1e-8, 0), (1e-8, 1e-8)])
    assert geometry_to_geojson(sliver) is None
    assert feature(sliver, {"a": 1})["geometry"] is None


def _reference_geojson(geom: object) -> object:
    """The conversion one geometry at a time, as before the batched path: snap to the
    7-decimal grid (points as they are), orient, ``mapping`` and round every coordinate."""
    if geom is None or geom.is_empty:  # type: ignore[attr-defined]
        return None
    if geom.geom_type != "Point":  # type: ignore[attr-defined]
        geom = shapely.set_precision(geom, 1e-7)
        if geom.is_empty:  # type: ignore[attr-defined]
            return None
    return _round_coords(shapely.geometry.mapping(_orient_rfc7946(geom)))  # type: ignore[arg-type]


def _varied_geometries() -> list[object]:
    rng = np.random.default_rng(7)
    frame = LocalFrame(32615)
    local = [
        shapely.buffer(Point(*xy), r, quad_segs=int(q))
        for xy, r, q in zip(
            rng.uniform([670000, 3360000], [672000, 3362000], (60, 2)),
            rng.uniform(0.2, 30, 60),
            rng.integers(1, 8, 60),
            strict=True,
        )
    ]
    holed = Polygon(
        [(0, 0), (0, 100), (100, 100), (100, 0)], [[(10, 10), (20, 10), (20, 20), (10, 20)]]
    )
    local += [holed, holed.reverse(), MultiPolygon([holed, shapely.box(200, 0, 300, 50)])]
    local += [shapely.affinity.translate(g, 671000, 3361000) for g in local[-3:]]
    wkt = [
        "MULTIPOLYGON (((0 0, 1 0, 1 1, 0 0)), ((5 5, 5 6, 6 6, 5 5)))",
        "POLYGON Z ((0 0 1, 1 0 2, 1 1 3, 0 0 1))",
        "MULTIPOLYGON Z (((0 0 1, 1 0 2, 1 1 3, 0 0 1)))",
        "POLYGON ((0 0, 1 0, 0.5 0.00000004, 1 1, 0 1, 0 0))",  # a vertex snaps onto an edge
        "POLYGON ((0 0, 1e-8 0, 1e-8 1e-8, 0 0))",  # collapses
        "POINT (0.12345675 -0.12345665)",
        "POINT Z (1.000000049999 2 3.123456789)",
        "POINT (NaN NaN)",
        "LINESTRING (0 0, 0.123456789 1.987654321)",
        "LINESTRING Z (0 0 0, 1 1 1)",
        "MULTILINESTRING ((0 0, 1 1), (2 2, 3 3.33333333))",
        "MULTIPOINT ((0 0), (1.5 2.123456789))",
        "GEOMETRYCOLLECTION (POINT (1 2), POLYGON ((0 0, 0 1, 1 1, 0 0)))",
        "POLYGON EMPTY",
        "MULTIPOLYGON EMPTY",
        "POINT EMPTY",
        "POLYGON ((1e9 0, 1e9 1, 1000000001 1, 1e9 0))",
        "POLYGON ((179.99999999 0, -179.99999999 0, -179.99999999 1e-3, 179.99999999 0))",
    ]
    return [
        *frame.geometries_to_wgs84(local),
        *[shapely.from_wkt(w) for w in wkt],
        None,
        Point(float("inf"), 0),
    ]


def test_batched_geojson_matches_the_one_by_one_reference() -> None:
    geoms = _varied_geometries()
    expected = [_reference_geojson(g) for g in geoms]
    got = geometries_to_geojson(geoms)  # type: ignore[arg-type]
    dump = functools.partial(json.dumps, separators=(",", ":"))
    assert [dump(g) for g in got] == [dump(g) for g in expected]
    assert [dump(geometry_to_geojson(g)) for g in geoms] == [dump(g) for g in expected]  # type: ignore[arg-type]
    assert geometries_to_geojson([]) == [] and geometries_to_geojson([None]) == [None]
    assert gc.isenabled()
    bow_tie = shapely.from_wkt("POLYGON ((0 0, 2 2, 2 0, 0 2, 0 0))")
    for convert in (_reference_geojson, geometry_to_geojson):
        with pytest.raises(shapely.errors.GEOSException):
            convert(bow_tie)  # type: ignore[operator]
    assert gc.isenabled()


def test_polygonal_path_keeps_the_old_handling_of_empty_parts() -> None:
    odd = shapely.from_wkt("MULTIPOLYGON (EMPTY, ((0 0, 1 0, 1 1, 0 0)))")
    arr = np.array([odd, shapely.box(0, 0, 1, 1)], dtype=object)
    expected = [_round_coords(shapely.geometry.mapping(_orient_rfc7946(g))) for g in arr]
    assert _polygonal_geojson(arr) == expected


def test_gc_pause_nests_and_restores() -> None:
    with _gc_paused():
        with _gc_paused():
            assert not gc.isenabled()
        assert not gc.isenabled()
    assert gc.isenabled()
    gc.disable()
    try:
        with _gc_paused():
            pass
        assert not gc.isenabled()  # left as the caller had it
    finally:
        gc.enable()
