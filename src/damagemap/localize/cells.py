"""Localize, step 3 at scale: the partition (:mod:`.votes`) cell by cell, then one merge.

The partition nodes every polygon and footprint boundary together, so its cost and memory
grow with the whole flight (740k faces and 4 GB at 1600 photos). A flight wider than one
cell (``localize.cell_size_m``) is cut into square cells on a grid anchored at the south-west
corner of its damage; each cell is partitioned on its own from the sources and footprints
that meet it, clipped to the cell grown by ``localize.cell_margin_m`` (so the faces, votes
and small-piece merges near the cell's edge see their neighbours as the whole flight would),
and keeps the regions' parts inside the cell. The merge joins, per covering set and seen
count, the parts of every cell into one region, so a region cut by a cell border is whole
again.

Every cell is a pure function of its :class:`CellInput` (picklable: a Dask task of
``run --cluster``), and one process and a cluster run the same cells and the same merge, so
their outputs are equal. A flight inside one cell is partitioned exactly as before, with no
clip. Near cell borders the result can differ from one partition of the whole flight by
what the margin does not see: a sliver longer than the margin, or a merge chain that
reaches past it (measured: ``benchmarks/localize_cells.py``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import box
from shapely.geometry.base import BaseGeometry

from damagemap.config import LocalizeSettings
from damagemap.localize.votes import Region, partition
from damagemap.polygons import EMPTY, polygonal, repair

#: Bounds ``(minx, miny, maxx, maxy)`` in the local frame.
Bounds = tuple[float, float, float, float]


@dataclass(frozen=True)
class CellInput:
    """One cell's partition, all it reads: picklable, the unit of work."""

    #: ``(column, row)`` on the flight's cell grid.
    index: tuple[int, int]
    #: The cell itself: the regions' parts inside it are kept.
    core: Bounds
    #: The sources meeting the cell grown by the margin, clipped to it (None: not clipped).
    sources: tuple[BaseGeometry, ...]
    #: Their indices in the estimate's sources, increasing.
    source_ids: tuple[int, ...]
    #: The context footprints meeting the grown cell, clipped to it.
    context: tuple[BaseGeometry, ...]
    grid_size: float
    min_area: float

    @property
    def label(self) -> str:
        return f"cell {self.index[0]},{self.index[1]}"


#: How the cells are run: ``[partition_cell(c) for c in cells]``, in order, wherever (the
#: loop here, or Dask tasks).
CellMapper = Callable[[Sequence[CellInput]], list[list[Region]]]


def serial_cells(cells: Sequence[CellInput]) -> list[list[Region]]:
    """The default :data:`CellMapper`: one cell after the other, in this process."""
    return [partition_cell(c) for c in cells]


def partition_in_cells(
    sources: Sequence[BaseGeometry],
    context: Sequence[BaseGeometry],
    settings: LocalizeSettings | None = None,
    map_cells: CellMapper = serial_cells,
) -> list[Region]:
    """:func:`damagemap.localize.votes.partition`, cell by cell (see the module's text), with
    ``settings``' grid, smallest piece, cell size and margin (None: the defaults)."""
    settings = settings if settings is not None else LocalizeSettings()
    grid_size, min_area = settings.grid_size_m, settings.min_region_area_m2
    cells = plan_cells(
        sources, context, grid_size, min_area, settings.cell_size_m, settings.cell_margin_m
    )
    if cells is None:  # the flight fits one cell: the partition of old, no clip
        return partition(sources, context, grid_size, min_area)
    return merge_cells(map_cells(cells), grid_size)


def plan_cells(
    sources: Sequence[BaseGeometry],
    context: Sequence[BaseGeometry],
    grid_size: float,
    min_area: float,
    cell_size: float,
    margin: float,
) -> list[CellInput] | None:
    """The cells of a flight whose damage is wider than one cell (None: it fits one), each
    with its clipped inputs; cells no source meets are left out."""
    live = [i for i, g in enumerate(sources) if not g.is_empty and g.area > 0]
    if not live:
        return None
    geoms = np.array([sources[i] for i in live], dtype=object)
    bounds = shapely.bounds(geoms)
    minx, miny = float(bounds[:, 0].min()), float(bounds[:, 1].min())
    maxx, maxy = float(bounds[:, 2].max()), float(bounds[:, 3].max())
    columns = max(1, math.ceil((maxx - minx) / cell_size))
    rows = max(1, math.ceil((maxy - miny) / cell_size))
    if columns == 1 and rows == 1:
        return None
    # Cell corners on the snapping grid: the clip then puts its vertices on grid points.
    x0 = math.floor(minx / grid_size) * grid_size
    y0 = math.floor(miny / grid_size) * grid_size
    source_tree = shapely.STRtree(geoms)
    ctx = np.array([g for g in context if not g.is_empty], dtype=object)
    ctx_tree = shapely.STRtree(ctx) if len(ctx) else None
    cells: list[CellInput] = []
    for row in range(rows):
        for column in range(columns):
            core = (
                x0 + column * cell_size,
                y0 + row * cell_size,
                x0 + (column + 1) * cell_size,
                y0 + (row + 1) * cell_size,
            )
            grown = (core[0] - margin, core[1] - margin, core[2] + margin, core[3] + margin)
            window = box(*grown)
            if len(source_tree.query(box(*core), predicate="intersects")) == 0:
                continue  # no damage in the cell itself
            near = np.sort(source_tree.query(window, predicate="intersects"))
            ctx_near = (
                np.sort(ctx_tree.query(window, predicate="intersects"))
                if ctx_tree is not None
                else np.zeros(0, np.int64)
            )
            cells.append(
                CellInput(
                    index=(column, row),
                    core=core,
                    sources=tuple(_clip(g, grown, grid_size) for g in geoms[near]),
                    source_ids=tuple(live[i] for i in near.tolist()),
                    context=tuple(_clip(g, grown, grid_size) for g in ctx[ctx_near]),
                    grid_size=grid_size,
                    min_area=min_area,
                )
            )
    return cells


def partition_cell(cell: CellInput) -> list[Region]:
    """One cell's regions: the partition of its clipped inputs, cut to the cell, with the
    estimate's source indices (a worker runs this)."""
    regions = partition(list(cell.sources), list(cell.context), cell.grid_size, cell.min_area)
    ids = cell.source_ids
    out: list[Region] = []
    for r in regions:
        geom = polygonal(_clip(r.geometry, cell.core, cell.grid_size))
        if geom.is_empty or not geom.area > 0:
            continue
        out.append(Region(geom, tuple(ids[s] for s in r.sources), r.seen))
    return out


def merge_cells(cells: Sequence[Sequence[Region]], grid_size: float) -> list[Region]:
    """One region per covering set and seen count: the cells' parts of it joined (a part
    cut by a cell border meets its other part there), in :func:`partition`'s order."""
    parts: dict[tuple[tuple[int, ...], int], list[BaseGeometry]] = {}
    for regions in cells:
        for r in regions:
            parts.setdefault((r.sources, r.seen), []).append(r.geometry)
    merged: list[Region] = []
    for (sources, seen), geoms in parts.items():
        geom = geoms[0] if len(geoms) == 1 else shapely.union_all(geoms, grid_size=grid_size)
        geom = polygonal(geom if geom.is_valid else repair(geom))
        if not geom.is_empty and geom.area > 0:
            merged.append(Region(geom, sources, seen))
    merged.sort(key=lambda r: (-len(r.sources), r.sources, -r.seen))
    return merged


def _clip(geom: BaseGeometry, bounds: Bounds, grid_size: float) -> BaseGeometry:
    """``geom`` inside ``bounds``: unchanged when it lies within them (the same vertices as
    without cells), else cut on the snapping grid."""
    gx0, gy0, gx1, gy1 = geom.bounds
    x0, y0, x1, y1 = bounds
    if gx0 >= x0 and gy0 >= y0 and gx1 <= x1 and gy1 <= y1:
        return geom
    cut = shapely.intersection(geom, box(*bounds), grid_size=grid_size)
    return polygonal(cut) if not cut.is_empty else EMPTY
