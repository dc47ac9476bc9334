"""Localize's partition cell by cell (damagemap.localize.cells) against the whole flight's.

- A flight that fits one cell is partitioned exactly as before (the same regions, no clip).
- With no small-piece merge (min_area 0) the cells are exact: every point has the same
  votes and seen count as in the whole partition (property-tested on random rectangles
  across cell borders), and a region cut by a cell border is one region again.
- With the merge, the cells differ from the whole only near cell borders, and only a little.
- The cells are pure units: run in any order, or pickled (as Dask ships them), the merge
  gives the same regions.
"""

from __future__ import annotations

import pickle

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely.geometry import box
from shapely.geometry.base import BaseGeometry

from damagemap.config import LocalizeSettings
from damagemap.localize.cells import (
    merge_cells,
    partition_cell,
    partition_in_cells,
    plan_cells,
    serial_cells,
)
from damagemap.localize.votes import Region, partition

GRID = 0.01
X0, Y0 = 600_000.0, 3_400_000.0  # UTM-like coordinates, as a run's local frame has


def cells_of(min_area: float, size: float, margin: float) -> LocalizeSettings:
    return LocalizeSettings(
        grid_size_m=GRID, min_region_area_m2=min_area, cell_size_m=size, cell_margin_m=margin
    )


def classes(regions: list[Region]) -> dict[tuple[int, int], BaseGeometry]:
    """The ground of every (votes, seen) class."""
    out: dict[tuple[int, int], list[BaseGeometry]] = {}
    for r in regions:
        out.setdefault((len(r.sources), r.seen), []).append(r.geometry)
    return {k: shapely.union_all(v, grid_size=GRID) for k, v in out.items()}


def class_difference(a: list[Region], b: list[Region]) -> float:
    ca, cb = classes(a), classes(b)
    total = 0.0
    for key in ca.keys() | cb.keys():
        ga, gb = ca.get(key), cb.get(key)
        if ga is None or gb is None:
            total += (ga if ga is not None else gb).area  # type: ignore[union-attr]
        else:
            total += shapely.symmetric_difference(ga, gb, grid_size=GRID).area
    return total / 2


def by_sources(regions: list[Region]) -> dict[tuple[tuple[int, ...], int], BaseGeometry]:
    return {(r.sources, r.seen): r.geometry for r in regions}


def strip(n: int, width: float = 300.0, step: float = 180.0) -> list[BaseGeometry]:
    """``n`` overlapping squares in a row along x (a flight line of footprints)."""
    return [box(X0 + i * step, Y0, X0 + i * step + width, Y0 + width) for i in range(n)]


def test_a_flight_inside_one_cell_is_partitioned_as_before() -> None:
    sources = strip(4)
    context = [g.buffer(20.0) for g in sources]
    assert plan_cells(sources, context, GRID, 25.0, 2000.0, 100.0) is None
    whole = partition(sources, context, GRID, 25.0)
    cells = partition_in_cells(sources, context, cells_of(25.0, 2000.0, 100.0))
    assert [(r.sources, r.seen, r.geometry.wkb) for r in cells] == [
        (r.sources, r.seen, r.geometry.wkb) for r in whole
    ]


def test_cells_without_merges_equal_the_whole_partition_and_rejoin_cut_regions() -> None:
    sources = strip(12)  # 2.3 km: three cells of 1 km
    context = [g.buffer(30.0) for g in sources]
    cells = plan_cells(sources, context, GRID, 0.0, 1000.0, 100.0)
    assert cells is not None and len(cells) == 3
    whole = partition(sources, context, GRID, 0.0)
    tiled = partition_in_cells(sources, context, cells_of(0.0, 1000.0, 100.0))
    assert class_difference(whole, tiled) < 1e-6
    # Same keys: each (sources, seen) region is one region, whole again across the borders.
    a, b = by_sources(whole), by_sources(tiled)
    assert a.keys() == b.keys()
    for key, geom in a.items():
        assert shapely.symmetric_difference(geom, b[key], grid_size=GRID).area < 1e-6, key
    assert len(shapely.get_parts(b[((0,), 1)])) == 1  # the first square's own part


def test_cells_with_merges_differ_only_a_little_near_the_borders() -> None:
    rng = np.random.default_rng(4)
    sources = []
    for _ in range(60):  # ragged damage polygons over 3 km x 1 km, many small pieces
        x, y = X0 + rng.uniform(0, 3000), Y0 + rng.uniform(0, 1000)
        sources.append(shapely.Point(x, y).buffer(rng.uniform(20, 200), quad_segs=3))
    context = [s.buffer(50.0) for s in sources]
    whole = partition(sources, context, GRID, 25.0)
    tiled = partition_in_cells(sources, context, cells_of(25.0, 1000.0, 100.0))
    total = shapely.union_all([r.geometry for r in whole]).area
    assert class_difference(whole, tiled) < 1e-3 * total
    # No overlaps: the merged regions are still a partition.
    areas = sum(r.geometry.area for r in tiled)
    assert abs(areas - shapely.union_all([r.geometry for r in tiled]).area) < 1e-3


def test_cells_are_pure_units_in_any_order_and_pickled() -> None:
    sources = strip(12)
    context = [g.buffer(30.0) for g in sources]
    cells = plan_cells(sources, context, GRID, 25.0, 1000.0, 100.0)
    assert cells is not None
    in_order = merge_cells(serial_cells(cells), GRID)
    shipped = [pickle.loads(pickle.dumps(c)) for c in reversed(cells)]
    backwards = merge_cells([partition_cell(c) for c in shipped][::-1], GRID)
    assert [(r.sources, r.seen) for r in in_order] == [(r.sources, r.seen) for r in backwards]
    for a, b in zip(in_order, backwards, strict=True):
        assert shapely.normalize(a.geometry).equals_exact(shapely.normalize(b.geometry), 1e-9)


@settings(max_examples=25, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 2900), st.integers(0, 900), st.integers(5, 600), st.integers(5, 600)
        ),
        min_size=1,
        max_size=12,
    ),
    st.sampled_from([300.0, 700.0, 1000.0]),
)
def test_property_cells_without_merges_give_every_point_its_votes(
    rects: list[tuple[int, int, int, int]], cell: float
) -> None:
    sources = [box(X0 + x, Y0 + y, X0 + x + w, Y0 + y + h) for x, y, w, h in rects]
    context = [s.buffer(10.0) for s in sources[::2]]
    whole = partition(sources, context, GRID, 0.0)
    tiled = partition_in_cells(sources, context, cells_of(0.0, cell, 50.0))
    assert class_difference(whole, tiled) < 1e-6
