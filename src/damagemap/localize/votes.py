"""Localize, step 3: the partition of the estimates into regions with votes.

Overlapping photos are evidence. The ground polygons of (b) and (c) are written as a
partition of their union (all polygon and footprint boundaries noded together): every region
carries ``votes`` (how many damage photos cover it) and ``seen`` (how many used photos see
it); ``votes >= k`` selects the regions at least k photos call damage.
"""

from __future__ import annotations

import heapq
from collections import Counter
from collections.abc import Iterable, Sequence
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

    The shared border lengths the merge needs come from the arrangement itself (linear in its
    size, :func:`_shared_edges`): every face ring is made of the noded edges, so an edge
    segment is shared by exactly the two faces on its sides, and a piece's borders are the
    sums over its faces.
    """
    arrangement = _arrangement(sources, context, grid_size)
    if arrangement is None:
        return []
    pieces, borders = arrangement
    groups = _clean(pieces, min_area, grid_size, borders)
    regions = [Region(geom, key[0], key[1]) for key, geom in groups.items()]
    regions = [r for r in regions if not r.geometry.is_empty and r.geometry.area > 0]
    # Most-agreed regions first, then by provenance: a stable order for identical reruns.
    regions.sort(key=lambda r: (-len(r.sources), r.sources, -r.seen))
    return regions


#: Shared borders of pieces: ``(i, j, length)`` arrays with ``i < j`` and ``length > 0``.
Borders = tuple[np.ndarray, np.ndarray, np.ndarray]
_NO_BORDERS: Borders = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, float))


def _arrangement(
    sources: Sequence[BaseGeometry], context: Sequence[BaseGeometry], grid_size: float
) -> tuple[list[tuple[BaseGeometry, Key]], Borders] | None:
    """The pieces of the arrangement (connected same-key faces) and their shared borders."""
    srcs = [shapely.set_precision(g, grid_size) if not g.is_empty else EMPTY for g in sources]
    ctx = [shapely.set_precision(g, grid_size) for g in context if not g.is_empty]
    live = [i for i, g in enumerate(srcs) if not g.is_empty and g.area > 0]
    if not live:
        return None
    faces = _faces(srcs, live, ctx, grid_size)
    if not faces:
        return None
    probes = shapely.point_on_surface(np.array(faces, dtype=object))
    keys = _face_keys(probes, srcs, live, ctx)
    pieces, piece_of = _pieces(faces, probes, keys, grid_size)
    fa, fb, length = _shared_edges(faces)
    return pieces, _piece_borders(piece_of[fa], piece_of[fb], length)


def _faces(
    srcs: Sequence[BaseGeometry], live: Sequence[int], ctx: Sequence[BaseGeometry], grid: float
) -> list[BaseGeometry]:
    """The faces of the arrangement of every source ring and the context rings crossing them."""
    rings = [shapely.boundary(srcs[i]) for i in live]
    if ctx:
        # Context boundaries only matter where they cross some damage (any live source).
        ctx_i = shapely.STRtree([srcs[i] for i in live]).query(ctx, predicate="intersects")[0]
        rings += [shapely.boundary(ctx[c]) for c in np.unique(ctx_i).tolist()]
    return _polygonize(shapely.union_all(rings, grid_size=grid))


def _polygonize(noded: BaseGeometry) -> list[BaseGeometry]:
    """The faces (of positive area) of fully noded linework."""
    return [
        f for f in shapely.get_parts(shapely.polygonize(shapely.get_parts(noded))) if f.area > 0
    ]


def _face_keys(
    probes: np.ndarray,
    srcs: Sequence[BaseGeometry],
    live: Sequence[int],
    ctx: Sequence[BaseGeometry],
) -> list[Key | None]:
    """Each face's covering sources and seen count (None: no source covers it), from its
    interior point ``probes[i]``."""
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
        for i in range(len(probes))
    ]


def _pieces(
    faces: Sequence[BaseGeometry], probes: np.ndarray, keys: Sequence[Key | None], grid: float
) -> tuple[list[tuple[BaseGeometry, Key]], np.ndarray]:
    """The connected parts of the faces with one key, and the piece of every face (-1: none).

    A face arrangement is a coverage, so the faces of one key dissolve cheaply; a key whose
    faces dissolve into several parts has each face placed by its interior point."""
    by_key: dict[Key, list[int]] = {}
    for i, key in enumerate(keys):
        if key is not None:
            by_key.setdefault(key, []).append(i)
    pieces: list[tuple[BaseGeometry, Key]] = []
    piece_of = np.full(len(faces), -1, dtype=np.int64)
    split_faces: list[int] = []
    split_pieces: list[int] = []
    for key, idx in by_key.items():
        merged = _dissolve_faces([faces[i] for i in idx], grid)
        first = len(pieces)
        parts = shapely.get_parts(merged)
        pieces.extend((p, key) for p in parts if p.geom_type == "Polygon" and p.area > 0)
        if len(parts) == 1 and len(pieces) == first + 1:
            piece_of[idx] = first
        elif len(pieces) > first:
            split_faces.extend(idx)
            split_pieces.extend(range(first, len(pieces)))
    if split_pieces:
        faces_at = np.array(split_faces, dtype=np.int64)
        pieces_at = np.array(split_pieces, dtype=np.int64)
        tree = shapely.STRtree(probes[faces_at])
        p_i, f_i = tree.query([pieces[p][0] for p in split_pieces], predicate="contains")
        piece_of[faces_at[f_i]] = pieces_at[p_i]
    return pieces, piece_of


def _shared_edges(polygons: Sequence[BaseGeometry]) -> Borders:
    """The segments two of ``polygons`` have in common: ``(a, b, length)`` arrays, one entry
    per segment, ``a != b`` the indices of the polygons on its two sides.

    Exact for polygons noded together (the faces of one arrangement): a segment (its two end
    points, in a normalised order) shared by two rings appears once in each; rings that touch
    at a point share no segment."""
    if len(polygons) == 0:
        return _NO_BORDERS
    rings, owner = shapely.get_rings(np.asarray(polygons, dtype=object), return_index=True)
    xy, ring = shapely.get_coordinates(rings, return_index=True)
    within = ring[1:] == ring[:-1]
    start, end = xy[:-1][within], xy[1:][within]
    seg_owner = owner[ring[:-1][within]]
    # Normalise each segment's direction: lexicographically smaller end point first.
    flip = (start[:, 0] > end[:, 0]) | ((start[:, 0] == end[:, 0]) & (start[:, 1] > end[:, 1]))
    p = np.where(flip[:, None], end, start)
    q = np.where(flip[:, None], start, end)
    dx, dy = q[:, 0] - p[:, 0], q[:, 1] - p[:, 1]
    length = np.sqrt(dx * dx + dy * dy)
    order = np.lexsort((q[:, 1], q[:, 0], p[:, 1], p[:, 0]))
    seg = np.column_stack([p, q])[order]
    seg_owner, length = seg_owner[order], length[order]
    n = len(seg)
    if n == 0:
        return _NO_BORDERS
    run_start = np.ones(n, dtype=bool)
    run_start[1:] = np.any(seg[1:] != seg[:-1], axis=1)
    starts = np.flatnonzero(run_start)
    counts = np.diff(np.append(starts, n))
    two = starts[counts == 2]
    a, b, lens = [seg_owner[two]], [seg_owner[two + 1]], [length[two]]
    # More than two rings on one segment cannot happen in a partition; count every pair.
    for s, c in zip(starts[counts > 2].tolist(), counts[counts > 2].tolist(), strict=True):
        for u in range(s, s + c):
            for v in range(u + 1, s + c):
                a.append(seg_owner[u : u + 1])
                b.append(seg_owner[v : v + 1])
                lens.append(length[u : u + 1])
    fa, fb, fl = np.concatenate(a), np.concatenate(b), np.concatenate(lens)
    keep = (fa != fb) & (fl > 0)
    return fa[keep], fb[keep], fl[keep]


def _piece_borders(pa: np.ndarray, pb: np.ndarray, length: np.ndarray) -> Borders:
    """Shared segments of face pairs summed per pair of distinct pieces (-1: no piece)."""
    keep = (pa >= 0) & (pb >= 0) & (pa != pb)
    lo = np.minimum(pa[keep], pb[keep])
    hi = np.maximum(pa[keep], pb[keep])
    if len(lo) == 0:
        return lo, hi, np.zeros(0, float)
    pairs, inverse = np.unique(np.column_stack([lo, hi]), axis=0, return_inverse=True)
    total = np.bincount(inverse.ravel(), weights=length[keep], minlength=len(pairs))
    return pairs[:, 0], pairs[:, 1], total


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

    The pieces must not overlap (their interiors are disjoint, as the parts of a partition
    are); their boundaries need not be noded together (:func:`noded_borders`).
    """
    if not pieces:
        return {}
    geoms = [g for g, _ in pieces]
    # Only pieces under min_area start a merge: without one, no border is needed.
    borders = noded_borders(geoms) if any(g.area < min_area for g in geoms) else _NO_BORDERS
    return _clean(pieces, min_area, grid_size, borders)


def noded_borders(geoms: Sequence[BaseGeometry]) -> Borders:
    """Shared border lengths of non-overlapping polygons whose boundaries need not be noded
    together: ``(i, j, length)`` arrays, ``i < j``, one entry per pair of neighbours.

    The length is that of the intersection of the two boundaries (touching at points: not
    neighbours). The boundaries are noded together (exactly: no snapping, which would fuse
    edges that pass within a grid cell of each other without meeting), polygonized, each face
    is placed in the polygon holding its interior point (the lowest-numbered one where
    polygons overlap), and the faces' shared segments are summed per pair
    (:func:`_shared_edges`): linear in the size of the arrangement, where intersecting
    boundary pairs cost their vertex counts."""
    polys = np.array(geoms, dtype=object)
    faces = _polygonize(shapely.union_all(shapely.boundary(polys)))
    piece_of = np.full(len(faces), -1, dtype=np.int64)
    if faces:
        probes = shapely.point_on_surface(np.array(faces, dtype=object))
        g_i, f_i = shapely.STRtree(probes).query(polys, predicate="contains")
        # Assigned in decreasing polygon order so that the lowest-numbered one wins.
        order = np.argsort(-g_i, kind="stable")
        piece_of[f_i[order]] = g_i[order]
    fa, fb, length = _shared_edges(faces)
    return _piece_borders(piece_of[fa], piece_of[fb], length)


def _clean(
    pieces: Sequence[tuple[BaseGeometry, Any]],
    min_area: float,
    grid_size: float,
    borders: Borders,
) -> dict[Any, BaseGeometry]:
    """:func:`clean_pieces` with the pieces' shared borders given."""
    if not pieces:
        return {}
    geoms = [g for g, _ in pieces]
    members = _MergeSmall([float(g.area) for g in geoms], min_area, borders).run()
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

    def __init__(self, areas: Sequence[float], min_area: float, borders: Borders) -> None:
        n = len(areas)
        self.areas = list(areas)
        self.min_area = min_area
        self.parent = list(range(n))
        self.size = list(self.areas)
        self.members: list[list[int]] = [[i] for i in range(n)]
        self.dropped: set[int] = set()
        self.small = [i for i in range(n) if self.areas[i] < min_area]
        self.adjacency = self._adjacency(borders)

    def _adjacency(self, borders: Borders) -> dict[int, dict[int, float]]:
        """Shared border lengths, needed only around the small pieces (big ones never initiate)."""
        adjacency: dict[int, dict[int, float]] = {i: {} for i in self.small}
        lo, hi, length = borders
        is_small = np.zeros(len(self.areas), dtype=bool)
        is_small[self.small] = True
        near = is_small[lo] | is_small[hi]
        for i, j, border in zip(
            lo[near].tolist(), hi[near].tolist(), length[near].tolist(), strict=True
        ):
            if i in adjacency:
                adjacency[i][j] = border
            if j in adjacency:
                adjacency[j][i] = border
        return adjacency

    def find(self, i: int) -> int:
        parent = self.parent
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def run(self) -> dict[int, list[int]]:
        """Merge; returns the members of every surviving (not dropped) group by its root."""
        adjacency, size, members = self.adjacency, self.size, self.members
        heap = [(self.areas[i], i) for i in self.small]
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
            for root in range(len(self.areas))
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
    """The ground at least ``k`` damage photos agree on (one dissolved geometry).

    The regions of one partition are a polygon coverage (no overlaps, shared edges with the
    same vertices), checked with ``coverage_is_valid``, so the coverage union applies; where
    they are not one (a filled hole overlaps another region, a repair moved a vertex) or that
    union fails, the general union on the grid."""
    return dissolve_levels(regions, [k])[k]


def dissolve_levels(regions: Sequence[Region], levels: Iterable[int]) -> dict[int, BaseGeometry]:
    """:func:`dissolve_votes` of every level in ``levels``, checking the coverage once: the
    regions of a higher level are a subset of those of the lowest, and any subset of a
    coverage is one."""
    wanted = sorted(set(levels))
    if not wanted:
        return {}
    lowest = [r.geometry for r in regions if len(r.sources) >= wanted[0]]
    is_coverage = len(lowest) > 1 and bool(
        shapely.coverage_is_valid(np.array(lowest, dtype=object))
    )
    return {k: _dissolve(regions, k, is_coverage) for k in wanted}


def _dissolve(regions: Sequence[Region], k: int, is_coverage: bool) -> BaseGeometry:
    """The regions of ``k`` or more votes dissolved; ``is_coverage``: known to be a coverage
    (True), or to be checked (False: a subset of a non-coverage may still be one)."""
    parts = [r.geometry for r in regions if len(r.sources) >= k]
    if not parts:
        return EMPTY
    if len(parts) > 1 and (is_coverage or shapely.coverage_is_valid(np.array(parts, dtype=object))):
        try:
            merged = shapely.coverage_union_all(parts)
        except shapely.errors.GEOSException:
            merged = None
        if merged is not None and merged.is_valid:
            return merged
    return shapely.union_all(parts, grid_size=GRID_SIZE_M)
