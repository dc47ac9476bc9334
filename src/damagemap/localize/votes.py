"""Localize, step 3: the partition of the estimates into regions with votes.

Overlapping photos are evidence. The ground polygons of (b) and (c) are written as a
partition of their union (all polygon and footprint boundaries noded together): every region
carries ``votes`` (how many damage photos cover it) and ``seen`` (how many used photos see
it); ``votes >= k`` selects the regions at least k photos call damage.
"""

from __future__ import annotations

import heapq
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
    # Only faces in some piece can border one: a segment between a piece and the outside
    # (or a face no source covers) is no border, so the others are left out of the count.
    inside = np.flatnonzero(piece_of >= 0)
    fa, fb, length = _shared_edges([faces[i] for i in inside.tolist()])
    return pieces, _piece_borders(piece_of[inside[fa]], piece_of[inside[fb]], length)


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
    faces = shapely.get_parts(shapely.polygonize(shapely.get_parts(noded)))
    return list(faces[shapely.area(faces) > 0].tolist())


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
    # point-in-polygon instead of a full scan of its rings per candidate probe. The pairs
    # are gathered in numpy (queried in chunks of polygons: bounded memory) and cut into
    # one sorted tuple per face, the seen counts are a bincount.
    # A multipolygon source is queried part by part: a point is in the interior of a valid
    # multipolygon exactly when it is in the interior of one of its parts, and a part's
    # bounding box holds far fewer candidate probes than the whole source's.
    n = len(probes)
    probe_tree = shapely.STRtree(probes)
    xy = shapely.get_coordinates(probes)
    parts, part_of = shapely.get_parts(
        np.array([srcs[i] for i in live], dtype=object), return_index=True
    )
    owner = np.asarray(live, dtype=np.int64)[part_of]
    faces_of, sources_of = [], []
    for at in range(0, len(parts), _QUERY_CHUNK):
        part_j, face_i = _points_in(parts[at : at + _QUERY_CHUNK], probe_tree, xy)
        faces_of.append(face_i.astype(np.int64))
        sources_of.append(owner[at + part_j])
    face = np.concatenate(faces_of) if faces_of else np.zeros(0, np.int64)
    source = np.concatenate(sources_of) if sources_of else np.zeros(0, np.int64)
    if len(face):  # sorted by face then source, one pair per (face, source)
        span = int(source.max()) + 1
        code = np.sort(face * span + source)
        code = code[np.concatenate([[True], code[1:] != code[:-1]])]
        face, source = code // span, code % span
    keys: list[Key | None] = [None] * n
    if len(face) == 0:
        return keys
    cuts = np.flatnonzero(face[1:] != face[:-1]) + 1
    starts = np.concatenate([[0], cuts]).tolist()
    ends = [*cuts.tolist(), len(face)]
    covered_at = face[starts]
    # Only the covered faces need a seen count (most faces of (c) lie outside all damage):
    # the context is queried against their probes alone.
    seen = np.zeros(len(covered_at), dtype=np.int64)
    if ctx:
        covered_tree = shapely.STRtree(probes[covered_at])
        ctx_arr = np.array(list(ctx), dtype=object)
        for at in range(0, len(ctx), _QUERY_CHUNK):
            hit = _points_in(ctx_arr[at : at + _QUERY_CHUNK], covered_tree, xy[covered_at])[1]
            seen += np.bincount(hit, minlength=len(covered_at))
    covered = covered_at.tolist()
    seen_of = seen.tolist()
    members = source.tolist()
    for f, a, b, c in zip(covered, starts, ends, seen_of, strict=True):
        keys[f] = (tuple(members[a:b]), c)
    return keys


#: Polygons per STRtree query of :func:`_face_keys` (its candidate pairs are held per chunk).
_QUERY_CHUNK = 64
#: Candidate points of one polygon under which :func:`_points_in` asks GEOS directly.
_FILTER_MIN_POINTS = 64
#: Most edges of the convex outline :func:`_points_in` tests the points against in numpy.
_FILTER_MAX_EDGES = 32
#: Simplification (metres) of the convex hull :func:`_outline` tries first.
_FILTER_SIMPLIFY_M = 0.01
#: Float slack (metres) of the numpy side tests: well above their rounding error at UTM
#: coordinates (~1e-9 m), far below the partition's grid.
_FILTER_MARGIN = 1e-6


def _points_in(
    polygons: np.ndarray, tree: shapely.STRtree, xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``tree.query(polygons, predicate="contains")`` for a tree of points at ``xy``: the
    same pairs (polygon, point), found with fewer GEOS tests.

    The candidates (points in a polygon's bounding box) are first tested in numpy against a
    convex outline of the polygon (:func:`_outline`): a point outside the outline pushed out
    to hold every vertex is not contained; the points deeper inside the outline than any
    boundary of the polygon reaches form one convex region without boundary, decided by one
    GEOS test; only the points in between (near the boundary) go to GEOS one by one."""
    poly_j, pt_i = tree.query(polygons)
    if len(poly_j) == 0:
        return poly_j, pt_i
    order = np.argsort(poly_j, kind="stable")
    poly_j, pt_i = poly_j[order], pt_i[order]
    keep = np.zeros(len(poly_j), dtype=bool)
    cuts = np.flatnonzero(poly_j[1:] != poly_j[:-1]) + 1
    for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), len(poly_j)], strict=True):
        keep[a:b] = _contains_points(polygons[poly_j[a]], xy[pt_i[a:b]])
    return poly_j[keep], pt_i[keep]


def _contains_points(poly: BaseGeometry, pts: np.ndarray) -> np.ndarray:
    """``shapely.contains_xy(poly, x, y)`` of every point, most of them decided in numpy."""
    outline = _outline(poly) if len(pts) >= _FILTER_MIN_POINTS else None
    if outline is None:
        return np.asarray(shapely.contains_xy(poly, pts[:, 0], pts[:, 1]), dtype=bool)
    start, normal, depth, slack = outline
    side = _outline_side(pts, start, normal)
    deep = side > depth + _FILTER_MARGIN
    unsure = ~deep & (side >= -(slack + _FILTER_MARGIN))
    out = np.zeros(len(pts), dtype=bool)
    if deep.any() or unsure.any():
        shapely.prepare(poly)
    if deep.any():
        # The deep part of the outline is convex (connected) and meets no boundary of
        # ``poly``: one of its points tells for all of them.
        first = int(np.argmax(deep))
        out[deep] = bool(shapely.contains_xy(poly, pts[first, 0], pts[first, 1]))
    if unsure.any():
        out[unsure] = shapely.contains_xy(poly, pts[unsure, 0], pts[unsure, 1])
    return out


def _outline_side(pts: np.ndarray, start: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Signed distance of every point to the nearest side line of a convex outline
    (positive inside); a 1-Lipschitz concave function of the point. Elementwise, one side
    at a time (no BLAS call: no threads, the same bits on every machine)."""
    x, y = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
    side = np.full(len(pts), np.inf)
    for (sx, sy), (nx, ny) in zip(start.tolist(), normal.tolist(), strict=True):
        np.minimum(side, (x - sx) * nx + (y - sy) * ny, out=side)
    return side


def _side_distances(pts: np.ndarray, start: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """Signed distance of every point (rows) to every side line (columns)."""
    x, y = pts[:, :1], pts[:, 1:]
    return np.asarray(
        (x - start[None, :, 0]) * normal[None, :, 0] + (y - start[None, :, 1]) * normal[None, :, 1]
    )


def _outline(poly: BaseGeometry) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """A convex outline of ``poly`` for :func:`_contains_points`, or None (no cheap one).

    The outline is ``poly``'s convex hull, simplified (side start points and inward unit
    normals, counter-clockwise). ``slack``: how far the farthest vertex of ``poly`` lies
    outside it, so ``poly`` lies in the outline pushed out by ``slack`` (an intersection of
    half-planes holding every vertex holds their hull): a point farther out is not
    contained. ``depth``: an upper bound of how far inside the outline any boundary point
    of ``poly`` lies (per boundary segment, the smallest over the sides of the larger end
    value: each side's distance is linear along the segment), so the outline shrunk by
    ``depth`` meets no boundary of ``poly`` and lies wholly inside or wholly outside it."""
    if poly.is_empty:
        return None
    hull = shapely.convex_hull(poly)
    if hull.geom_type != "Polygon" or not hull.area > 0:
        return None
    # Straight sides densified into many vertices simplify away at the first tolerance;
    # an irregular hull gets the second (its slack and depth grow accordingly).
    for tolerance in (_FILTER_SIMPLIFY_M, 0.02 * float(np.sqrt(hull.area))):
        simple = shapely.simplify(hull, tolerance)
        if simple.geom_type != "Polygon" or not simple.area > 0:
            simple = hull
        ring = shapely.get_coordinates(simple.exterior)
        if not shapely.is_ccw(simple.exterior):
            ring = ring[::-1]
        step = ring[1:] - ring[:-1]
        length = np.hypot(step[:, 0], step[:, 1])
        real = length > 0
        if 3 <= int(real.sum()) <= _FILTER_MAX_EDGES:
            break
    else:
        return None
    start, step, length = ring[:-1][real], step[real], length[real]
    normal = np.column_stack([-step[:, 1], step[:, 0]]) / length[:, None]
    rings = shapely.get_rings(shapely.get_parts(poly))
    verts, ring_of = shapely.get_coordinates(rings, return_index=True)
    slack = max(0.0, float(-_outline_side(verts, start, normal).min()))
    per_side = _side_distances(verts, start, normal)
    same_ring = ring_of[1:] == ring_of[:-1]
    ends = np.maximum(per_side[1:], per_side[:-1])[same_ring]
    depth = max(0.0, float(ends.min(axis=1).max())) if len(ends) else 0.0
    return start, normal, depth, slack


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
        if len(idx) == 1:  # one face (a polygon of positive area): its own piece
            piece_of[idx[0]] = len(pieces)
            pieces.append((faces[idx[0]], key))
            continue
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
    # One code per pair, ordered as the pairs (lo, hi) are: sorted by lo, then hi.
    span = int(hi.max()) + 1
    codes, inverse = np.unique(lo * span + hi, return_inverse=True)
    total = np.bincount(inverse.ravel(), weights=length[keep], minlength=len(codes))
    return codes // span, codes % span, total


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
        parent, dropped, min_area, find = self.parent, self.dropped, self.min_area, self.find
        heap = [(self.areas[i], i) for i in self.small]
        heapq.heapify(heap)
        pop, push = heapq.heappop, heapq.heappush
        while heap:
            area, root = pop(heap)
            # A stale entry: merged into another group, dropped, or grown since pushed.
            if parent[root] != root or root in dropped or area != size[root]:
                continue
            if area >= min_area:
                continue
            borders: dict[int, float] = {}
            for m in members[root]:
                for j, length in adjacency[m].items():
                    rj = j if parent[j] == j else find(j)
                    if rj != root and rj not in dropped:
                        borders[rj] = borders.get(rj, 0.0) + length
            if not borders:
                dropped.add(root)
                continue
            best = max(borders, key=lambda r: (borders[r], size[r], -r))
            # The larger of the two keeps its key (votes, seen) and absorbs the other.
            big, little = (best, root) if size[best] >= size[root] else (root, best)
            parent[little] = big
            size[big] += size[little]
            members[big].extend(members[little])
            members[little] = []
            if size[big] < min_area:
                push(heap, (size[big], big))
        return {
            root: members[root]
            for root in range(len(self.areas))
            if self.find(root) == root and root not in dropped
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
