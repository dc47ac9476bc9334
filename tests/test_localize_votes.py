"""The partition's shared borders, coverage dissolves and GeoJSON rounding, against references.

The merge of small pieces needs the border length every pair of pieces shares. It is taken
from the noded arrangement (segments shared by two faces, summed per piece pair); the
reference here is the direct geometric computation it replaced (the length of the
intersection of the two boundaries), which is quadratic in the vertices of large pieces.
The faces' keys (covering sources, seen count) are checked against every probe tested
against every polygon one by one, the numpy pre-test of the point-in-polygon query against
the GEOS query, and the batched GeoJSON conversion against the one-at-a-time mapping path.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import LineString, MultiLineString, MultiPoint, MultiPolygon, Point, Polygon
from shapely.geometry import box as shapely_box
from shapely.geometry.base import BaseGeometry

from damagemap.geo import (
    GEOJSON_DECIMALS,
    _orient_rfc7946,
    _round_array,
    _round_coords,
    geojson_is_null,
    geometries_to_geojson,
    geometry_to_geojson,
)
from damagemap.localize.votes import (
    Borders,
    Region,
    _arrangement,
    _face_keys,
    _faces,
    _points_in,
    clean_pieces,
    dissolve_levels,
    dissolve_votes,
    noded_borders,
    partition,
)

hypothesis = pytest.importorskip(
    "hypothesis", reason="hypothesis is a dev extra (pip install -e .[dev])"
)
from hypothesis import example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

GRID = 0.01


def box(x0: float, y0: float, x1: float, y1: float) -> Polygon:
    return shapely_box(x0, y0, x1, y1)


def geometric_borders(geoms: list[BaseGeometry]) -> dict[tuple[int, int], float]:
    """The reference: length of the intersection of every pair of boundaries.

    Computed exactly: the previous code intersected them on the snapping grid, which fused
    edges passing within half a grid cell of each other without meeting (pieces touching at
    a point came out as neighbours, some borders too long); measured on the 1600-photo
    simulated run, the arrangement's borders equal the exact intersections."""
    bounds = [g.boundary for g in geoms]
    out: dict[tuple[int, int], float] = {}
    tree = shapely.STRtree(geoms)
    left, right = tree.query(geoms, predicate="intersects")
    for i, j in zip(left.tolist(), right.tolist(), strict=True):
        if i < j:
            length = shapely.intersection(bounds[i], bounds[j]).length
            if length > 0:
                out[(i, j)] = length
    return out


def as_dict(borders: Borders) -> dict[tuple[int, int], float]:
    lo, hi, length = borders
    assert np.all(lo < hi) and np.all(length > 0)
    assert len(set(zip(lo.tolist(), hi.tolist(), strict=True))) == len(lo)
    return dict(zip(zip(lo.tolist(), hi.tolist(), strict=True), length.tolist(), strict=True))


def assert_same_borders(got: dict, want: dict) -> None:
    assert set(got) == set(want)
    for pair, length in want.items():
        assert got[pair] == pytest.approx(length, rel=1e-9, abs=1e-9), pair


# -- random arrangements --------------------------------------------------------------------
# Lattice boxes (shared edges, corners touching at a point, abutting footprints that split
# one piece into several faces), boxes with holes, rotated squares, and scattered specks.
lattice = st.integers(0, 12)


@st.composite
def lattice_box(draw: st.DrawFn) -> Polygon:
    x0, y0 = draw(lattice), draw(lattice)
    return box(x0, y0, x0 + draw(st.integers(1, 6)), y0 + draw(st.integers(1, 6)))


@st.composite
def holed_box(draw: st.DrawFn) -> Polygon:
    outer = draw(lattice_box())
    x0, y0, x1, y1 = outer.bounds
    if x1 - x0 < 3 or y1 - y0 < 3:
        return outer
    hx, hy = draw(st.floats(x0 + 0.5, x1 - 2.0)), draw(st.floats(y0 + 0.5, y1 - 2.0))
    return Polygon(outer.exterior.coords, [box(hx, hy, hx + 1.0, hy + 1.0).exterior.coords])


@st.composite
def rotated_square(draw: st.DrawFn) -> Polygon:
    x, y = draw(st.floats(0, 12)), draw(st.floats(0, 12))
    square = box(x, y, x + draw(st.floats(0.5, 5)), y + draw(st.floats(0.5, 5)))
    return affinity.rotate(square, draw(st.floats(0, 90)))


shape = st.one_of(lattice_box(), holed_box(), rotated_square())
speck = st.builds(lambda x, y: box(x, y, x + 0.3, y + 0.3), st.floats(0, 14), st.floats(0, 14))


@settings(max_examples=max(80, settings.default.max_examples))
@given(
    sources=st.lists(st.one_of(shape, speck), min_size=1, max_size=7),
    context=st.lists(lattice_box(), max_size=5),
)
@example(  # two sources touching at a corner only, a context ring splitting one of them
    sources=[box(0, 0, 2, 2), box(2, 2, 4, 4)], context=[box(0, 0, 1, 2), box(1, 0, 3, 2)]
)
@example(  # a holed source with another filling part of its hole, pieces meeting at points
    sources=[
        Polygon(box(0, 0, 6, 6).exterior.coords, [box(2, 2, 4, 4).exterior.coords]),
        box(2, 2, 3, 3),
        box(4, 4, 5, 5),
    ],
    context=[box(0, 0, 3, 6), box(3, 0, 6, 6)],
)
def test_arrangement_borders_match_the_geometric_reference(
    sources: list[Polygon], context: list[Polygon]
) -> None:
    arrangement = _arrangement(sources, context, GRID)
    if arrangement is None:
        assert all(g.is_empty or g.area == 0 for g in sources)
        return
    pieces, borders = arrangement
    geoms = [g for g, _ in pieces]
    # Pieces of a partition: no two overlap.
    total = sum(g.area for g in geoms)
    assert shapely.union_all(geoms).area == pytest.approx(total, rel=1e-9)
    reference = geometric_borders(geoms)
    assert_same_borders(as_dict(borders), reference)
    # The general path (re-noding the pieces) finds the same borders.
    assert_same_borders(as_dict(noded_borders(geoms)), reference)


def reference_face_keys(
    probes: np.ndarray, srcs: list[BaseGeometry], ctx: list[BaseGeometry]
) -> list[tuple[tuple[int, ...], int] | None]:
    """The straightforward reference: every probe against every polygon, one by one."""
    keys: list[tuple[tuple[int, ...], int] | None] = []
    for probe in probes.tolist():
        covering = tuple(i for i, g in enumerate(srcs) if not g.is_empty and g.contains(probe))
        seen = sum(bool(c.contains(probe)) for c in ctx)
        keys.append((covering, seen) if covering else None)
    return keys


@settings(max_examples=max(60, settings.default.max_examples))
@given(
    # Multipolygon sources too (two shapes apart, or touching at a corner): queried by part.
    sources=st.lists(
        st.one_of(shape, speck, st.builds(lambda a, b: shapely.union(a, b), shape, shape)),
        min_size=1,
        max_size=7,
    ),
    context=st.lists(st.one_of(lattice_box(), rotated_square()), max_size=6),
    duplicate=st.booleans(),
)
@example(
    sources=[MultiPolygon([box(0, 0, 2, 2), box(2, 2, 4, 4)]), box(1, 1, 3, 3)],
    context=[box(0, 0, 4, 4)],
    duplicate=False,
)
def test_face_keys_match_the_one_by_one_reference(
    sources: list[Polygon], context: list[Polygon], duplicate: bool
) -> None:
    # Duplicate polygons (a source twice, a context footprint twice) cover the same faces.
    if duplicate:
        sources = [*sources, sources[0]]
        context = [*context, *context[:1]]
    srcs = [shapely.set_precision(g, GRID) for g in sources]
    ctx = [shapely.set_precision(g, GRID) for g in context if not g.is_empty]
    live = [i for i, g in enumerate(srcs) if not g.is_empty and g.area > 0]
    if not live:
        return
    faces = _faces(srcs, live, ctx, GRID)
    if not faces:
        return
    probes = shapely.point_on_surface(np.array(faces, dtype=object))
    want = reference_face_keys(probes, srcs, ctx)
    assert _face_keys(probes, srcs, live, ctx) == want
    # With the numpy pre-test on every polygon (not only those with many candidates).
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("damagemap.localize.votes._FILTER_MIN_POINTS", 0)
        assert _face_keys(probes, srcs, live, ctx) == want


def test_face_keys_query_in_chunks() -> None:
    # More polygons than one query chunk: the pairs of every chunk are gathered.
    from damagemap.localize import votes

    srcs = [box(i * 0.5, 0, i * 0.5 + 3, 3) for i in range(votes._QUERY_CHUNK + 9)]
    ctx = [box(i * 0.25, -1, i * 0.25 + 5, 4) for i in range(2 * votes._QUERY_CHUNK + 3)]
    live = list(range(len(srcs)))
    faces = _faces(srcs, live, ctx, GRID)
    probes = shapely.point_on_surface(np.array(faces, dtype=object))
    got = _face_keys(probes, srcs, live, ctx)
    assert got == reference_face_keys(probes, srcs, ctx)
    assert max(len(k[0]) for k in got if k is not None) > 1


def densified(points: list[tuple[float, float]], per_side: int = 32) -> Polygon:
    """A polygon through ``points`` with every side cut into ``per_side`` pieces (as the
    footprints are: a projected photo border, densified)."""
    ring = []
    for (x0, y0), (x1, y1) in zip(points, [*points[1:], points[0]], strict=True):
        ring += [
            (x0 + (x1 - x0) * t / per_side, y0 + (y1 - y0) * t / per_side) for t in range(per_side)
        ]
    return Polygon(ring)


utm = st.floats(-40.0, 40.0)


@st.composite
def filtered_polygon(draw: st.DrawFn) -> BaseGeometry:
    """Convex densified quadrilaterals at UTM-sized coordinates (the outline decides most
    points), non-convex and holed polygons (only the outside test), multipolygons (GEOS)."""
    x0, y0 = 612_345.67, 3_412_345.67
    kind = draw(st.sampled_from(["quad", "quad", "concave", "holed", "multi"]))
    a, b, c, d = (draw(st.floats(5.0, 40.0)) for _ in range(4))
    skew = draw(st.floats(-4.0, 4.0))
    quad = [
        (x0 - a, y0 - c),
        (x0 + b, y0 - c + skew),
        (x0 + b * 0.8, y0 + d),
        (x0 - a * 0.7, y0 + d),
    ]
    if kind == "quad":
        return densified(quad)
    if kind == "concave":
        return densified([*quad[:3], (x0, y0), quad[3]], 8)
    if kind == "holed":
        return Polygon(
            densified(quad).exterior.coords, [box(x0 - 2, y0 - 2, x0 + 2, y0 + 2).exterior.coords]
        )
    return MultiPolygon([densified(quad, 4), box(x0 + 50, y0, x0 + 60, y0 + 10)])


@settings(max_examples=max(60, settings.default.max_examples))
@given(
    poly=filtered_polygon(),
    offsets=st.lists(st.tuples(utm, utm), min_size=0, max_size=150),
    near=st.sampled_from([0.0, 1e-9, 1e-7, 1e-6, 2e-6, 1e-3]),
)
def test_points_in_equals_the_geos_query(
    poly: BaseGeometry, offsets: list[tuple[float, float]], near: float
) -> None:
    # Random points, every vertex, and points just off the sides (both ways) at ``near``.
    x0, y0 = 612_345.67, 3_412_345.67
    coords = shapely.get_coordinates(poly.boundary)
    mids = (coords[1:] + coords[:-1]) / 2
    step = coords[1:] - coords[:-1]
    normal = np.column_stack([-step[:, 1], step[:, 0]])
    normal /= np.maximum(np.hypot(normal[:, 0], normal[:, 1]), 1e-300)[:, None]
    pts = np.vstack(
        [
            np.array([(x0 + dx, y0 + dy) for dx, dy in offsets]).reshape(-1, 2),
            coords,
            mids + near * normal,
            mids - near * normal,
        ]
    )
    points = shapely.points(pts)
    tree = shapely.STRtree(points)
    want = tree.query(np.array([poly]), predicate="contains")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr("damagemap.localize.votes._FILTER_MIN_POINTS", 0)
        got = _points_in(np.array([poly]), tree, pts)
    assert sorted(got[1].tolist()) == sorted(want[1].tolist())
    assert np.all(got[0] == 0)


def test_near_collinear_edges_are_not_borders() -> None:
    # Two pieces on the 0.01 m grid meeting at (0, 0) only, their edges 0.0033 m apart at
    # x = 1: a snapping (grid) intersection of the boundaries fuses them into a 1 m border.
    above = Polygon([(0, 0), (3, 0.01), (3, 1), (0, 1)])
    below = Polygon([(0, 0), (1, 0), (1, -1), (0, -1)])
    assert shapely.intersection(above.boundary, below.boundary, grid_size=GRID).length > 0.9
    assert as_dict(noded_borders([above, below])) == {}
    out = clean_pieces([(above, "a"), (below, "b")], 1.5)  # "b" (1 m2) has no neighbour
    assert set(out) == {"a"}


def test_pieces_with_many_faces_and_split_keys() -> None:
    # Abutting context footprints cut one damage polygon into 6 faces of the same key (one
    # piece); a key made of two disconnected parts gives two pieces.
    strip = box(0, 0, 6, 1)
    context = [box(i, -1, i + 1, 2) for i in range(6)]
    far = [box(20, 0, 21, 1), box(30, 0, 31, 1)]
    got = _arrangement([strip, MultiPolygon(far)], [*context, box(19, -1, 32, 2)], GRID)
    assert got is not None
    pieces, borders = got
    keys = [key for _, key in pieces]
    assert keys.count(((0,), 1)) == 1
    assert keys.count(((1,), 1)) == 2
    assert_same_borders(as_dict(borders), geometric_borders([g for g, _ in pieces]))


@st.composite
def guillotine(draw: st.DrawFn) -> list[Polygon]:
    """A box cut recursively into rectangles (T-junctions: edges shared in part), some left out."""
    cells = [box(0, 0, 16, 16)]
    for _ in range(draw(st.integers(1, 12))):
        cell = cells.pop(draw(st.integers(0, len(cells) - 1)))
        x0, y0, x1, y1 = cell.bounds
        vertical = draw(st.booleans())
        lo, hi = (x0, x1) if vertical else (y0, y1)
        if hi - lo < 2:
            cells.append(cell)
            continue
        cut = draw(st.integers(int(lo) + 1, int(hi) - 1))
        if vertical:
            cells += [box(x0, y0, cut, y1), box(cut, y0, x1, y1)]
        else:
            cells += [box(x0, y0, x1, cut), box(x0, cut, x1, y1)]
    keep = draw(st.lists(st.booleans(), min_size=len(cells), max_size=len(cells)))
    chosen = [c for c, k in zip(cells, keep, strict=True) if k]
    return chosen or cells


@settings(max_examples=max(60, settings.default.max_examples))
@given(pieces=guillotine())
def test_noded_borders_of_unnoded_pieces_match_the_geometric_reference(
    pieces: list[Polygon],
) -> None:
    assert_same_borders(as_dict(noded_borders(pieces)), geometric_borders(pieces))


def test_noded_borders_holes_and_points() -> None:
    ring = Polygon(box(0, 0, 10, 10).exterior.coords, [box(3, 3, 7, 7).exterior.coords])
    inner = box(3, 3, 5, 7)  # fills half the hole: shares 2 + 4 + 2 m of the hole's ring
    corner = box(10, 10, 12, 12)  # touches the ring's corner only: not a neighbour
    side = box(10, 2, 11, 4)  # a T-junction on the ring's right side
    got = as_dict(noded_borders([ring, inner, corner, side]))
    assert got == pytest.approx({(0, 1): 8.0, (0, 3): 2.0})


def test_clean_pieces_joins_the_longest_border_of_unnoded_neighbours() -> None:
    big_a = box(0, 0, 10, 10)
    # 2 x 3 m between them: 3 m on each side, but its left side meets big_a along 3 m
    # and its right side meets big_b along 2 m only (big_b starts at y = 1).
    small = box(10, 0, 12, 3)
    big_b = box(12, 1, 20, 10)
    out = clean_pieces([(big_a, "a"), (small, "s"), (big_b, "b")], 25.0)
    assert set(out) == {"a", "b"}
    assert out["a"].area == pytest.approx(106.0)
    # Touching a corner only: dropped, not merged.
    out = clean_pieces([(big_a, "a"), (box(10, 10, 11, 11), "s")], 25.0)
    assert set(out) == {"a"} and out["a"].area == pytest.approx(100.0)


# -- dissolve_votes ----------------------------------------------------------------------------


def test_dissolve_votes_coverage_union_equals_the_general_union() -> None:
    sources = [box(0, 0, 40, 40), box(20, 10, 60, 50), box(30, 0, 70, 30)]
    regions = partition(sources, [box(-5, -5, 35, 45)], GRID, 25.0)
    assert len(regions) > 3
    for k in (1, 2, 3):
        parts = [r.geometry for r in regions if len(r.sources) >= k]
        want = shapely.union_all(parts, grid_size=GRID)
        got = dissolve_votes(regions, k)
        assert got.is_valid
        assert shapely.normalize(got).equals_exact(shapely.normalize(want), 0)


def test_dissolve_votes_falls_back_when_regions_overlap() -> None:
    # Not a coverage (overlap; a T-junction without a shared vertex): the general union.
    regions = [Region(box(0, 0, 10, 10), (0,), 1), Region(box(5, 0, 15, 10), (1,), 1)]
    assert dissolve_votes(regions, 1).area == pytest.approx(150.0)
    regions = [Region(box(0, 0, 10, 10), (0,), 1), Region(box(10, 2, 12, 4), (1,), 1)]
    got = dissolve_votes(regions, 1)
    assert got.geom_type == "Polygon" and got.area == pytest.approx(104.0)
    assert dissolve_votes(regions, 2).is_empty


def test_dissolve_levels_checks_the_coverage_once_and_equals_dissolve_votes() -> None:
    sources = [box(0, 0, 40, 40), box(20, 10, 60, 50), box(30, 0, 70, 30)]
    regions = partition(sources, [], GRID, 25.0)
    got = dissolve_levels(regions, [3, 1, 2, 1])
    assert sorted(got) == [1, 2, 3]
    for k, geom in got.items():
        assert geom.equals_exact(dissolve_votes(regions, k), 0)
    # Not a coverage as a whole (the 1-vote region overlaps), but its 2-vote subset is.
    overlapping = [*regions, Region(box(-10, -10, 5, 5), (9,), 1)]
    got = dissolve_levels(overlapping, [1, 2])
    want = shapely.union_all([r.geometry for r in overlapping], grid_size=GRID)
    assert shapely.normalize(got[1]).equals_exact(shapely.normalize(want), 0)
    assert got[2].equals_exact(dissolve_votes(regions, 2), 0)
    assert dissolve_levels(regions, []) == {}


# -- GeoJSON rounding --------------------------------------------------------------------------


@settings(max_examples=max(50, settings.default.max_examples))
@given(
    values=st.lists(
        st.one_of(
            st.floats(-180, 180),
            # Half-way and near-half-way at the 8th decimal, where rounding is delicate.
            st.builds(
                lambda n, d: (n + 0.5) / 10**GEOJSON_DECIMALS + d,
                st.integers(-(10**9), 10**9),
                st.sampled_from([0.0, 1e-15, -1e-15, 5e-12, -5e-12]),
            ),
            st.sampled_from([0.0, -0.0, 1e9, -3.5e12, math.nan, math.inf]),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_round_array_is_pythons_round_bit_for_bit(values: list[float]) -> None:
    got = _round_array(np.array(values, dtype=float)).tolist()
    want = [round(v, GEOJSON_DECIMALS) for v in values]
    assert json.dumps(got, allow_nan=True) == json.dumps(want, allow_nan=True)
    assert [math.copysign(1, g) for g in got] == [math.copysign(1, w) for w in want]


def _old_geojson(geom: BaseGeometry) -> object:
    """The previous implementation: ``mapping`` of the precise, oriented geometry, rounded."""
    if geom.geom_type != "Point":
        geom = shapely.set_precision(geom, 10.0**-GEOJSON_DECIMALS)
    return _round_coords(shapely.geometry.mapping(_orient_rfc7946(geom)))


lonlat = st.tuples(st.floats(-91.3, -91.1), st.floats(30.4, 30.5))


@settings(max_examples=max(40, settings.default.max_examples))
@given(points=st.lists(lonlat, min_size=3, max_size=12), dz=st.floats(0, 1e-3))
def test_geometry_to_geojson_matches_the_mapping_path(
    points: list[tuple[float, float]], dz: float
) -> None:
    hull = MultiPoint(points).convex_hull
    x, y = points[0]
    candidates: list[BaseGeometry] = [
        Point(x, y),
        Point(x, y, 12.123456789),
        LineString(points),
        MultiPoint(points),
        MultiLineString([points[:2], points[1:]]),
        hull,
        hull.buffer(dz) if dz > 1e-6 else hull,
        hull.difference(Point(x, y).buffer(1e-4)),
        MultiPolygon(
            [
                Polygon(box(x, y, x + 1e-3, y + 1e-3).exterior.coords[::-1]),
                box(x + 2e-3, y, x + 3e-3, y + 1e-3),
            ]
        ),
        shapely.GeometryCollection([Point(x, y), LineString(points)]),
    ]
    for geom in candidates:
        if geom.is_empty:
            continue
        got = geometry_to_geojson(geom)
        want = None if shapely.set_precision(geom, 1e-7).is_empty else _old_geojson(geom)
        assert json.dumps(got) == json.dumps(want), geom.geom_type
    nulls = geojson_is_null([None, *candidates, box(x, y, x + 1e-9, y + 1e-9)])
    assert nulls.tolist() == [
        geometry_to_geojson(g) is None for g in [None, *candidates, box(x, y, x + 1e-9, y + 1e-9)]
    ]


def test_geometries_to_geojson_batch_equals_one_at_a_time() -> None:
    # Polygons (holes, reversed rings), multipolygons, a 3-D polygon, points, lines, a
    # collection, slivers that vanish at 7 decimals, empties and None, in one batch.
    x, y = -91.2, 30.45
    hull = MultiPoint([(x, y), (x + 1e-3, y), (x + 5e-4, y + 1e-3)]).convex_hull
    geoms: list[BaseGeometry | None] = [
        None,
        Polygon(),
        hull,
        hull.difference(Point(x + 5e-4, y + 3e-4).buffer(1e-4)),
        Polygon(box(x, y, x + 1e-3, y + 1e-3).exterior.coords[::-1]),
        MultiPolygon([box(x, y, x + 1e-3, y + 1e-3), box(x + 2e-3, y, x + 3e-3, y + 1e-3)]),
        Polygon([(x, y, 1.0), (x + 1e-3, y, 2.0), (x, y + 1e-3, 3.0)]),
        box(x, y, x + 1e-9, y + 1e-9),
        Point(x + 1.23456789e-4, y),
        LineString([(x, y), (x + 1e-3, y + 1e-3)]),
        MultiLineString([[(x, y), (x + 1e-3, y)], [(x, y + 1e-3), (x + 1e-3, y + 1e-3)]]),
        shapely.GeometryCollection([Point(x, y), hull]),
    ]
    got = geometries_to_geojson(geoms)
    want = [
        None
        if g is None or g.is_empty or shapely.set_precision(g, 1e-7).is_empty
        else _old_geojson(g)
        for g in geoms
    ]
    assert json.dumps(got) == json.dumps(want)
    assert [g is None for g in got] == geojson_is_null(geoms).tolist()


def test_publish_drops_vanishing_regions_and_keeps_their_geojson() -> None:
    from damagemap.geo import LocalFrame
    from damagemap.localize.layers import publish

    frame = LocalFrame(32615)
    x, y = 676_000.0, 3_371_000.0
    regions = [
        Region(box(x, y, x + 20, y + 15), (0,), 2),
        Region(box(x + 30, y, x + 30.001, y + 0.001), (1,), 1),  # 1 mm: null at 7 decimals
        Region(
            Polygon(
                box(x, y + 20, x + 30, y + 50).exterior.coords,
                [box(x + 5, y + 25, x + 9, y + 29).exterior.coords],
            ),
            (0, 1),
            2,
        ),
    ]
    kept, geojson = publish(regions, frame)
    assert kept == [regions[0], regions[2]]
    want = [geometry_to_geojson(frame.geometry_to_wgs84(r.geometry)) for r in kept]
    assert json.dumps(geojson) == json.dumps(want)
    assert publish([], frame) == ([], [])
