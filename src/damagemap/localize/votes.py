"""Localize, step 3: the partition of the estimates into regions with votes.

Overlapping photos are evidence. The ground polygons of (b) and (c) are written as a
partition of their union (all polygon and footprint boundaries noded together): every region
carries ``votes`` (how many damage photos cover it) and ``seen`` (how many used photos see
it); ``votes >= k`` selects the regions at least k photos call damage.
"""

from __future__ import annotations

import heapq
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from damagemap.config import LocalizeSettings
from damagemap.polygons import EMPTY, polygonal, repair

#: Defaults of the partition's snapping grid (metres) and smallest piece (m2); a run uses
#: ``localize.grid_size_m`` and ``localize.min_region_area_m2``.
GRID_SIZE_M = LocalizeSettings.grid_size_m
MIN_REGION_AREA_M2 = LocalizeSettings.min_region_area_m2

#: A face: its covering set of damage sources and its ``seen`` count.
Key = tuple[tuple[int, ...], int]


@dataclass
class Region:
    """One face group of the partition: the ground covered by exactly the same damage photos."""

    geometry: BaseGeometry
    #: Indices (into the sources) of the damage photos covering it.
    sources: tuple[int, ...]
    #: How many used photos see it (footprint covers it), damage or not.
    seen: int


def partition(
    sources: Sequence[BaseGeometry],
    context: Sequence[BaseGeometry] = (),
    grid_size: float = GRID_SIZE_M,
    min_area: float = MIN_REGION_AREA_M2,
) -> list[Region]:
    """Partition the union of ``sources`` by which sources (and how many ``context``) cover it.

    All boundaries are snapped to ``grid_size`` and noded together (``union_all`` of the
    rings), ``polygonize`` gives the faces of the arrangement, and each face is tested once
    with an interior point. :func:`clean_pieces` then merges (or drops) every connected piece
    under ``min_area`` m2 and fills the holes under it, and the pieces with the same covering
    set and ``seen`` count are dissolved into one region: no region, and no part of one, is
    smaller than ``min_area``.
    """
    srcs = [shapely.set_precision(g, grid_size) if not g.is_empty else EMPTY for g in sources]
    ctx = [shapely.set_precision(g, grid_size) for g in context if not g.is_empty]
    live = [i for i, g in enumerate(srcs) if not g.is_empty and g.area > 0]
    if not live:
        return []
    faces = _faces(srcs, live, ctx, grid_size)
    if not faces:
        return []
    keys = _face_keys(faces, srcs, live, ctx)
    # Pieces: the connected parts of the faces with one key (a face arrangement is a
    # coverage, so the faces of one key dissolve cheaply).
    by_key: dict[Key, list[BaseGeometry]] = {}
    for face, key in zip(faces, keys, strict=True):
        if key is not None:
            by_key.setdefault(key, []).append(face)
    pieces: list[tuple[BaseGeometry, Key]] = []
    for key, parts in by_key.items():
        for part in shapely.get_parts(_dissolve_faces(parts, grid_size)):
            if part.geom_type == "Polygon" and part.area > 0:
                pieces.append((part, key))
    groups = clean_pieces(pieces, min_area, grid_size)
    regions = [Region(geom, key[0], key[1]) for key, geom in groups.items()]
    regions = [r for r in regions if not r.geometry.is_empty and r.geometry.area > 0]
    # Most-agreed regions first, then by provenance: a stable order for identical reruns.
    regions.sort(key=lambda r: (-len(r.sources), r.sources, -r.seen))
    return regions


def _faces(
    srcs: Sequence[BaseGeometry], live: Sequence[int], ctx: Sequence[BaseGeometry], grid: float
) -> list[BaseGeometry]:
    """The faces of the arrangement of every source ring and the context rings crossing them."""
    # Context boundaries only matter where they cross some damage.
    damage_union = shapely.union_all([srcs[i] for i in live])
    rings = [shapely.boundary(srcs[i]) for i in live]
    rings += [shapely.boundary(c) for c in ctx if c.intersects(damage_union)]
    noded = shapely.union_all(rings, grid_size=grid)
    return [
        f for f in shapely.get_parts(shapely.polygonize(shapely.get_parts(noded))) if f.area > 0
    ]


def _face_keys(
    faces: Sequence[BaseGeometry],
    srcs: Sequence[BaseGeometry],
    live: Sequence[int],
    ctx: Sequence[BaseGeometry],
) -> list[Key | None]:
    """Each face's covering sources and seen count (None: no source covers it)."""
    probes = shapely.point_on_surface(np.array(faces, dtype=object))
    # The tree holds the probe points and the sources are the (prepared) query geometries:
    # "source contains probe" is "probe within source", tested with each source's indexed
    # point-in-polygon instead of a full scan of its rings per candidate probe.
    probe_tree = shapely.STRtree(probes)
    src_j, face_i = probe_tree.query([srcs[i] for i in live], predicate="contains")
    covering: dict[int, list[int]] = {}
    for face, src in zip(face_i.tolist(), src_j.tolist(), strict=True):
        covering.setdefault(face, []).append(live[src])
    seen_count: Counter[int] = Counter()
    if ctx:
        seen_count.update(probe_tree.query(ctx, predicate="contains")[1].tolist())
    return [
        (tuple(sorted(covering[i])), seen_count.get(i, 0)) if i in covering else None
        for i in range(len(faces))
    ]


def _dissolve_faces(parts: Sequence[BaseGeometry], grid_size: float = GRID_SIZE_M) -> BaseGeometry:
    """Union of faces of one arrangement: they share exact edges (a polygon coverage), so
    the cheap coverage union applies; a general union is the fallback."""
    if len(parts) == 1:
        return parts[0]
    try:
        merged = shapely.coverage_union_all(list(parts))
    except shapely.errors.GEOSException:
        merged = shapely.union_all(list(parts), grid_size=grid_size)
    if not merged.is_valid:
        merged = shapely.union_all(list(parts), grid_size=grid_size)
    return merged if merged.is_valid else repair(merged)


def clean_pieces(
    pieces: Sequence[tuple[BaseGeometry, Any]], min_area: float, grid_size: float = GRID_SIZE_M
) -> dict[Any, BaseGeometry]:
    """Merge connected pieces under ``min_area`` into neighbours; returns one geometry per key.

    Smallest first, a piece under ``min_area`` joins the adjacent piece it shares the longest
    border with and takes its key when that piece is larger (so a cluster of tiny pieces
    touching only each other grows until it reaches ``min_area`` or runs out of neighbours); a
    cluster still under ``min_area`` with no neighbour left is dropped. Pieces that touch at a
    point only are not neighbours. Holes under ``min_area`` that no other piece fills are
    filled by the piece around them. Every returned geometry is valid and polygonal, and each
    of its parts covers at least ``min_area`` (up to the snapping grid).
    """
    if not pieces:
        return {}
    geoms = [g for g, _ in pieces]
    members = _MergeSmall(geoms, min_area, grid_size).run()
    by_key: dict[Any, list[BaseGeometry]] = {}
    for root, group in members.items():
        geom = _dissolve_faces([geoms[m] for m in group], grid_size)
        by_key.setdefault(pieces[root][1], []).append(geom)
    out: dict[Any, BaseGeometry] = {}
    all_geoms = [g for parts in by_key.values() for g in parts]
    tree = shapely.STRtree(all_geoms) if all_geoms else None
    for key, parts in by_key.items():
        merged = polygonal(_dissolve_faces(parts, grid_size))
        merged = _fill_small_holes(merged, min_area, all_geoms, tree)
        merged = polygonal(merged if merged.is_valid else repair(merged))
        if not merged.is_empty and merged.area > 0:
            out[key] = merged
    return out


class _MergeSmall:
    """Union-find over the pieces: each piece under ``min_area`` joins its longest-border
    neighbour, smallest first (see :func:`clean_pieces`)."""

    def __init__(self, geoms: Sequence[BaseGeometry], min_area: float, grid_size: float) -> None:
        n = len(geoms)
        self.geoms = geoms
        self.min_area = min_area
        self.grid_size = grid_size
        self.areas = [float(g.area) for g in geoms]
        self.parent = list(range(n))
        self.size = list(self.areas)
        self.members: list[list[int]] = [[i] for i in range(n)]
        self.dropped: set[int] = set()

    def find(self, i: int) -> int:
        parent = self.parent
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def adjacency(self, small: list[int]) -> dict[int, dict[int, float]]:
        """Shared border lengths, needed only around the small pieces (big ones never initiate)."""
        geoms = self.geoms
        adjacency: dict[int, dict[int, float]] = {i: {} for i in range(len(geoms))}
        if not small:
            return adjacency
        tree = shapely.STRtree(geoms)
        left, right = tree.query([geoms[i] for i in small], predicate="intersects")
        a = np.array([small[i] for i in left.tolist()], dtype=int)
        b = right.astype(int)
        keep = a != b
        a, b = a[keep], b[keep]
        if len(a):
            bounds = shapely.boundary(np.array(geoms, dtype=object))
            # The intersection of two boundaries noded on one grid is their common edges
            # (a line) or touching points (length 0).
            shared = shapely.length(
                shapely.intersection(bounds[a], bounds[b], grid_size=self.grid_size)
            )
            for i, j, length in zip(a.tolist(), b.tolist(), shared.tolist(), strict=True):
                if length > 0:
                    adjacency[i][j] = max(adjacency[i].get(j, 0.0), length)
                    adjacency[j][i] = max(adjacency[j].get(i, 0.0), length)
        return adjacency

    def run(self) -> dict[int, list[int]]:
        """Merge; returns the members of every surviving (not dropped) group by its root."""
        small = [i for i in range(len(self.geoms)) if self.areas[i] < self.min_area]
        adjacency = self.adjacency(small)
        size, members = self.size, self.members
        heap = [(self.areas[i], i) for i in small]
        heapq.heapify(heap)
        while heap:
            area, root = heapq.heappop(heap)
            if self.find(root) != root or root in self.dropped or area != size[root]:
                continue  # stale entry
            if size[root] >= self.min_area:
                continue
            borders: dict[int, float] = {}
            for m in members[root]:
                for j, length in adjacency[m].items():
                    rj = self.find(j)
                    if rj != root and rj not in self.dropped:
                        borders[rj] = borders.get(rj, 0.0) + length
            if not borders:
                self.dropped.add(root)
                continue
            best = max(borders, key=lambda r: (borders[r], size[r], -r))
            # The larger of the two keeps its key (votes, seen) and absorbs the other.
            big, little = (best, root) if size[best] >= size[root] else (root, best)
            self.parent[little] = big
            size[big] += size[little]
            members[big].extend(members[little])
            members[little] = []
            if size[big] < self.min_area:
                heapq.heappush(heap, (size[big], big))
        return {
            root: members[root]
            for root in range(len(self.geoms))
            if self.find(root) == root and root not in self.dropped
        }


def _fill_small_holes(
    geom: BaseGeometry,
    min_area: float,
    others: Sequence[BaseGeometry],
    tree: shapely.STRtree | None,
) -> BaseGeometry:
    """``geom`` with its interior rings under ``min_area`` removed, unless another piece fills them."""
    if min_area <= 0 or geom.is_empty:
        return geom
    polys = []
    changed = False
    for poly in shapely.get_parts(geom):
        if poly.geom_type != "Polygon" or not poly.interiors:
            polys.append(poly)
            continue
        kept = []
        for ring in poly.interiors:
            hole = Polygon(ring)
            if hole.area >= min_area:
                kept.append(ring)
                continue
            filled_by_other = False
            if tree is not None:
                for j in tree.query(hole, predicate="intersects").tolist():
                    if shapely.area(shapely.intersection(others[j], hole)) > 0.5 * hole.area:
                        filled_by_other = True
                        break
            if filled_by_other:
                kept.append(ring)
            else:
                changed = True
        polys.append(Polygon(poly.exterior, kept) if changed else poly)
    if not changed:
        return geom
    return shapely.union_all(polys) if len(polys) > 1 else polys[0]


def dissolve_votes(regions: Sequence[Region], k: int) -> BaseGeometry:
    """The ground at least ``k`` damage photos agree on (one dissolved geometry)."""
    parts = [r.geometry for r in regions if len(r.sources) >= k]
    return shapely.union_all(parts, grid_size=GRID_SIZE_M) if parts else EMPTY
