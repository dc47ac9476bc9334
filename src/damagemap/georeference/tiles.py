"""Tiles for large flights: independent SfM units cut by GPS, with overlap.

A flight with more than ``tile_min_photos`` usable photos is cut into tiles: the GPS positions
are bisected recursively across their longest principal axis into *cores* of at most
``tile_size`` photos (balanced: a 1000-photo flight with 180-photo tiles gives 6 cores of
about 167), then every tile also takes the ``tile_overlap`` share of its core in the nearest
photos outside it (the ones its border photos need to be matched and registered well).

Each tile keeps its photos in capture order (the capture-order pairs follow it) and is a pure
unit of work: :func:`damagemap.georeference.sfm.run_sfm` on its photos gets its own cache keys
(features, matches, mapping), needs no other tile, and its models are georegistered to GPS on
their own, so no model merge is needed. A distributed executor can run the tiles anywhere.

Photos of the overlap are registered by several tiles; each is kept from the tile where it is
most central (:func:`centrality`: distance to the tile's core centre over the core's radius)
among the tiles that registered it. Sorties that cross the same ground at other times land in
the same tile because the cut is spatial, which is what links them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass
class Tile:
    """One unit of work: photo indices (into the flight's capture-ordered list)."""

    index: int
    #: Every photo the tile's SfM uses (core + overlap), in capture order.
    members: list[int]
    #: The photos the tile owns by the cut (each photo is in exactly one core).
    core: list[int]
    #: Centre (x, y) and radius (metres, >= 1) of the core, for :func:`centrality`.
    centre: tuple[float, float]
    radius: float

    def to_json(self) -> dict[str, object]:
        return {
            "index": self.index,
            "photos": len(self.members),
            "core": len(self.core),
            "centre": [round(self.centre[0], 2), round(self.centre[1], 2)],
            "radius_m": round(self.radius, 2),
        }


def _bisect(xy: np.ndarray, idx: np.ndarray, tile_size: int) -> list[np.ndarray]:
    if len(idx) <= tile_size:
        return [idx]
    pts = xy[idx] - xy[idx].mean(axis=0)
    # Longest principal axis (a flight line's direction, or across parallel lines).
    _, _, vt = np.linalg.svd(pts, full_matrices=False)
    proj = pts @ vt[0]
    order = idx[np.argsort(proj, kind="stable")]
    parts = math.ceil(len(idx) / tile_size)
    left = round(len(idx) * (parts // 2) / parts)
    return _bisect(xy, order[:left], tile_size) + _bisect(xy, order[left:], tile_size)


def partition(xy: np.ndarray, tile_size: int, overlap: float) -> list[Tile]:
    """Cut positions ``xy`` (N, 2, local metres, capture order) into overlapping tiles."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = len(xy)
    if n == 0:
        return []
    cores = _bisect(xy, np.arange(n), max(1, tile_size))
    tiles = []
    for k, core in enumerate(cores):
        core_set = set(int(i) for i in core)
        extra: list[int] = []
        outside = np.array([i for i in range(n) if i not in core_set], int)
        m = int(round(overlap * len(core)))
        if m > 0 and outside.size:
            dist, _ = cKDTree(xy[core]).query(xy[outside])
            extra = [int(i) for i in outside[np.argsort(dist, kind="stable")[:m]]]
        centre = xy[core].mean(axis=0)
        radius = float(max(1.0, np.max(np.linalg.norm(xy[core] - centre, axis=1))))
        tiles.append(
            Tile(
                index=k,
                members=sorted(core_set | set(extra)),
                core=sorted(core_set),
                centre=(float(centre[0]), float(centre[1])),
                radius=radius,
            )
        )
    return tiles


def centrality(tile: Tile, x: float, y: float) -> float:
    """0 at the tile's core centre, 1 at its core's edge, > 1 in the overlap."""
    return float(math.hypot(x - tile.centre[0], y - tile.centre[1]) / tile.radius)
