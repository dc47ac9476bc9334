"""Procedural, georeferenced ground: texture raster, flood field, standing water, optional DEM.

Everything is a north-up raster in the local UTM frame whose top-left corner is ``(x0, y1)``:
texture pixel ``(col, row)`` covers ``[x0 + col*res, x0 + (col+1)*res] x
[y1 - (row+1)*res, y1 - row*res]``. The flood is a smooth scalar field ``f`` on a coarser grid
(``flood_res``, an integer multiple of ``res`` so both grids share their edges) and the true
flood extent is exactly ``{f > 0}`` under bilinear interpolation of the grid values (pixel
centres), which is what the per-photo masks sample; ``flood.geojson`` is the marching-squares
contour of the same field.

The texture mimics a flooded farm landscape of south Louisiana seen from the air: a rotated
grid of roads, field parcels with crop rows / furrows / pasture / woodland, houses with
pitched roofs and shadows, tree clusters, a meandering river, a pond, and per-texel noise so
SIFT finds features at every scale the oblique cameras see.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray
from scipy import ndimage

F32 = NDArray[np.float32]


@dataclass
class GroundSpec:
    """What the landscape generator needs (a subset of :class:`FlightSpec`)."""

    seed: int = 0
    #: Texture resolution, metres per texel (raised automatically when the area is large).
    resolution_m: float = 0.5
    #: Upper bound on the texture size in texels (memory: 3 bytes each, plus 1/3 for mips).
    max_texels: int = 48_000_000
    #: A second, finer raster covers the ground the cameras see closer than a coarse texel
    #: (near the track): its resolution (metres) and its texel budget (0 = no fine raster).
    fine_resolution_m: float = 0.3
    max_fine_texels: int = 16_000_000
    #: Flood field grid resolution = texture resolution x this integer.
    flood_cell_texels: int = 4
    #: Share of the boundary covered by the flood (the generator bisects its threshold).
    flood_fraction: float = 0.25
    ground_elevation_m: float = 10.0
    #: Gentle relief amplitude (metres) in DEM mode; 0 = flat ground.
    dem_relief_m: float = 0.0
    #: Sun azimuth (deg, clockwise from north) and elevation for shadows.
    sun_azimuth_deg: float = 225.0
    sun_elevation_deg: float = 50.0


@dataclass
class Raster:
    """A north-up texture window: top-left corner (x0, y1), texel size res, RGB uint8."""

    x0: float
    y1: float
    res: float
    texture: NDArray[np.uint8]
    _pyramid: list[NDArray[np.uint8]] = field(default_factory=list, repr=False)

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        h, w = self.texture.shape[:2]
        return (self.x0, self.y1 - h * self.res, self.x0 + w * self.res, self.y1)

    def pyramid(self) -> list[NDArray[np.uint8]]:
        """Mip levels: level l has texels of res * 2**l (Gaussian pre-filtered by pyrDown)."""
        if not self._pyramid:
            self._pyramid = _build_pyramid(self.texture)
        return self._pyramid


def _build_pyramid(texture: NDArray[np.uint8]) -> list[NDArray[np.uint8]]:
    levels = [texture]
    while min(levels[-1].shape[:2]) > 8 and len(levels) < 14:
        levels.append(np.asarray(cv2.pyrDown(levels[-1]), dtype=np.uint8))
    return levels


@dataclass
class Ground:
    """The generated ground: texture (coarse, plus an optional fine window near the track),
    flood field and (optionally) a DEM."""

    x0: float
    y1: float
    res: float
    #: (H, W, 3) uint8 RGB.
    texture: NDArray[np.uint8]
    #: Flood field on its own grid; flood where the bilinear interpolation is > 0.
    flood_field: F32
    flood_res: float
    ground_elevation_m: float
    #: Optional height offsets above ``ground_elevation_m`` on the flood grid (None = flat).
    dem: F32 | None = None
    #: Standing water that is not flood damage (pond), local coordinates.
    standing_water: shapely.Geometry | None = None
    #: Seed of the sub-texel detail tiles (see :meth:`detail_tiles`).
    seed: int = 0
    #: Finer texture of the same landscape where cameras see closer than ``res`` (or None).
    fine: Raster | None = None
    _pyramid: list[NDArray[np.uint8]] = field(default_factory=list, repr=False)
    _detail: list[tuple[float, list[F32]]] = field(default_factory=list, repr=False)

    @property
    def width(self) -> int:
        return int(self.texture.shape[1])

    @property
    def height(self) -> int:
        return int(self.texture.shape[0])

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the raster in the local frame."""
        return (self.x0, self.y1 - self.height * self.res, self.x0 + self.width * self.res, self.y1)

    def pyramid(self) -> list[NDArray[np.uint8]]:
        """Mip levels: level l has texels of res * 2**l (Gaussian pre-filtered by pyrDown)."""
        if not self._pyramid:
            self._pyramid = _build_pyramid(self.texture)
        return self._pyramid

    @property
    def finest_res(self) -> float:
        """Texel size of the finest raster (the detail tiles are finer still)."""
        return self.fine.res if self.fine is not None else self.res

    def detail_tiles(self) -> list[tuple[float, list[F32]]]:
        """Ground-fixed grain finer than a texel, for close views: (texel size m, mip levels).

        Two wrapping tiles with prime sizes and different texel sizes are summed, so the
        pattern does not repeat within the area (a repeat would give SIFT false matches).
        """
        if not self._detail:
            tiles: list[tuple[float, list[F32]]] = []
            rng = np.random.default_rng([self.seed, 0xDE7])
            for size, texel in ((1021, self.finest_res / 4.0), (1031, self.finest_res / 2.7)):
                base = rng.standard_normal((size, size)).astype(np.float32)
                # Slightly smoothed white noise plus small blobs: grass, gravel, crop leaves.
                grain = _blur_wrap(base, 0.7)
                blobs = _blur_wrap(rng.standard_normal((size, size)).astype(np.float32), 2.0)
                tile = grain / grain.std() + 0.8 * blobs / blobs.std()
                tile /= tile.std()
                levels = [tile]
                for _ in range(3):
                    levels.append(
                        cv2.resize(
                            _blur_wrap(levels[-1], 1.0),
                            None,
                            fx=0.5,
                            fy=0.5,
                            interpolation=cv2.INTER_AREA,
                        )
                    )
                tiles.append((texel, levels))
            self._detail = tiles  # Assigned whole: a racing thread builds the same tiles.
        return self._detail

    def _grid_coords(
        self, x: NDArray[np.float64], y: NDArray[np.float64], res: float
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        # Continuous (col, row) of a grid whose sample centres are at cell centres.
        return (x - self.x0) / res - 0.5, (self.y1 - y) / res - 0.5

    def flood_value(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """Bilinear flood field at local points; -1 outside the grid (never flooded)."""
        col, row = self._grid_coords(np.asarray(x, float), np.asarray(y, float), self.flood_res)
        shape = col.shape
        coords = np.vstack([row.ravel(), col.ravel()])
        val = ndimage.map_coordinates(self.flood_field, coords, order=1, mode="nearest")
        h, w = self.flood_field.shape
        inside = (
            (col.ravel() >= -0.5)
            & (col.ravel() <= w - 0.5)
            & (row.ravel() >= -0.5)
            & (row.ravel() <= h - 0.5)
        )
        return np.where(inside, val, -1.0).reshape(shape)

    def is_flooded(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.bool_]:
        """The true flood extent at local points (what the masks show)."""
        return np.asarray(self.flood_value(x, y) > 0.0)

    def height_at(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """Ground height (metres) at local points: the plane, plus the DEM relief if any."""
        x = np.asarray(x, float)
        if self.dem is None:
            return np.full(x.shape, self.ground_elevation_m)
        col, row = self._grid_coords(x, np.asarray(y, float), self.flood_res)
        coords = np.vstack([row.ravel(), col.ravel()])
        val = ndimage.map_coordinates(self.dem, coords, order=1, mode="nearest")
        return self.ground_elevation_m + val.reshape(x.shape)

    def flood_geometry(self, simplify_m: float = 0.0) -> shapely.Geometry:
        """The true flood extent ``{f > 0}`` as (multi)polygons in the local frame."""
        return _field_polygons(self.flood_field, self.x0, self.y1, self.flood_res, simplify_m)


# ---------------------------------------------------------------------------------------
# noise helpers


def water_opacity(f: NDArray[Any]) -> F32:
    """Opacity of flood water over the ground from the flood field value (0 where dry).

    Shallow water near the flood edge lets fields, roads and rows show through; the flood
    field grows inland from the edge, so opacity does too.
    """
    ff = np.asarray(f, dtype=np.float32)
    return np.where(
        ff > 0,
        np.float32(0.5) + np.float32(0.45) * np.clip(ff / np.float32(0.5), 0, 1),
        np.float32(0),
    ).astype(np.float32)


def _blur_wrap(a: F32, sigma: float) -> F32:
    """Gaussian blur of a periodic tile (OpenCV's blur has no wrap-around border)."""
    p = int(4 * sigma) + 1
    big = cv2.GaussianBlur(np.pad(a, p, mode="wrap"), (0, 0), sigma)
    return np.ascontiguousarray(big[p:-p, p:-p])


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> F32:
    """Smooth noise (unit variance-ish) with feature size ``cell`` texels (bicubic lattice)."""
    h, w = shape
    cell = max(float(cell), 1.0)
    gh, gw = int(math.ceil(h / cell)) + 3, int(math.ceil(w / cell)) + 3
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    if cell <= 1.0:
        return grid[:h, :w].copy()
    big = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
    oy, ox = int(cell), int(cell)  # Skip the first lattice cell: bicubic edges are flattened.
    return np.ascontiguousarray(big[oy : oy + h, ox : ox + w])


def fractal_noise(
    rng: np.random.Generator, shape: tuple[int, int], cell: float, octaves: int, gain: float = 0.5
) -> F32:
    out = np.zeros(shape, np.float32)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        c = cell / (2**o)
        if c < 1.0:
            break
        out += amp * value_noise(rng, shape, c)
        total += amp * amp
        amp *= gain
    out /= math.sqrt(max(total, 1e-9))
    return out


def _field_polygons(
    f: F32, x0: float, y1: float, res: float, simplify_m: float
) -> shapely.Geometry:
    """Polygons of {bilinear(f) > 0} by marching squares, assembled even-odd into holes."""
    from skimage import measure

    padded = np.pad(f, 1, mode="constant", constant_values=-1.0)
    rings = []
    for c in measure.find_contours(padded, 0.0):
        if len(c) < 4:
            continue
        rows, cols = c[:, 0] - 1.0, c[:, 1] - 1.0
        xs = x0 + (cols + 0.5) * res
        ys = y1 - (rows + 0.5) * res
        poly = shapely.Polygon(np.column_stack([xs, ys]))
        if not poly.is_valid:
            poly = shapely.make_valid(poly)
        if poly.area > 0:
            rings.append(poly)
    if not rings:
        return shapely.Polygon()
    # Nesting depth decides fill (even-odd): xor of all closed contours.
    rings.sort(key=lambda p: -p.area)
    out = rings[0]
    for r in rings[1:]:
        out = shapely.symmetric_difference(out, r)
    if simplify_m > 0:
        out = shapely.simplify(out, simplify_m, preserve_topology=True)
    return shapely.make_valid(out)


# ---------------------------------------------------------------------------------------
# generator


class WorldNoise:
    """Smooth noise anchored to the local frame: the same value at a place in every raster.

    A Gaussian lattice with spacing ``cell_m`` over the area, sampled bicubically at texel
    centres. Rasters too coarse for the lattice (texel > cell) get zero: the noise is then
    below their resolution, as a pre-filter would leave it.
    """

    def __init__(
        self, rng: np.random.Generator, bounds: tuple[float, float, float, float], cell_m: float
    ) -> None:
        xmin, ymin, xmax, ymax = bounds
        self.cell = float(cell_m)
        self.ox = xmin - 2 * self.cell
        self.oy = ymax + 2 * self.cell
        nx = int(math.ceil((xmax - xmin) / self.cell)) + 5
        ny = int(math.ceil((ymax - ymin) / self.cell)) + 5
        self.grid = rng.standard_normal((ny, nx)).astype(np.float32)

    def sample(self, x0: float, y1: float, res: float, shape: tuple[int, int]) -> F32:
        h, w = shape
        if res > self.cell:
            return np.zeros(shape, np.float32)
        s = res / self.cell
        m = np.array(
            [
                [s, 0.0, (x0 - self.ox + 0.5 * res) / self.cell],
                [0.0, s, (self.oy - y1 + 0.5 * res) / self.cell],
            ]
        )
        flags = cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP
        return np.asarray(
            cv2.warpAffine(self.grid, m, (w, h), flags=flags, borderMode=cv2.BORDER_REFLECT),
            np.float32,
        )


class WorldFractal:
    """Octaves of :class:`WorldNoise`, normalised by all octaves (finer ones vanish on coarse
    rasters, so a coarse raster sees the low-passed version of the fine one)."""

    def __init__(
        self,
        rng: np.random.Generator,
        bounds: tuple[float, float, float, float],
        cell_m: float,
        octaves: int,
        gain: float = 0.5,
    ) -> None:
        self.octaves = [(gain**o, WorldNoise(rng, bounds, cell_m / 2**o)) for o in range(octaves)]
        self.norm = math.sqrt(sum(a * a for a, _ in self.octaves))
        # All octaves summed on the finest lattice: rasters fine enough for every octave
        # sample one lattice instead of one per octave (bicubic warps dominate the cost).
        finest = self.octaves[-1][1]
        self.composite = finest
        if len(self.octaves) > 1:
            gh, gw = finest.grid.shape
            total = np.zeros((gh, gw), np.float32)
            for amp, n in self.octaves:
                total += np.float32(amp) * n.sample(
                    finest.ox - 0.5 * finest.cell,
                    finest.oy + 0.5 * finest.cell,
                    finest.cell,
                    (gh, gw),
                )
            self.composite = WorldNoise.__new__(WorldNoise)
            self.composite.cell, self.composite.ox, self.composite.oy = (
                finest.cell,
                finest.ox,
                finest.oy,
            )
            self.composite.grid = total

    def sample(self, x0: float, y1: float, res: float, shape: tuple[int, int]) -> F32:
        if res <= self.composite.cell:
            return self.composite.sample(x0, y1, res, shape) / np.float32(self.norm)
        out = np.zeros(shape, np.float32)
        for amp, n in self.octaves:
            if n.cell >= res:
                out += np.float32(amp) * n.sample(x0, y1, res, shape)
        return out / np.float32(self.norm)


PARCEL_CROP, PARCEL_SOIL, PARCEL_PASTURE, PARCEL_RESIDENTIAL, PARCEL_WOOD = range(5)


@dataclass
class _House:
    corners: NDArray[np.float64]
    halves: tuple[NDArray[np.float64], NDArray[np.float64]]
    shadow: NDArray[np.float64]
    color: NDArray[np.float32]


@dataclass
class _Tree:
    centre: NDArray[np.float64]
    radius: float
    shadow_centre: NDArray[np.float64]
    highlight: NDArray[np.float64]
    tone: float


@dataclass
class _Landscape:
    """Every random choice of a landscape, in local coordinates (independent of any raster)."""

    x0: float
    y1: float
    ct: float
    st: float
    cut_u: NDArray[np.float64]
    cut_v: NDArray[np.float64]
    shift: NDArray[np.float32]
    nv: int
    ptype: NDArray[np.int8]
    colors: NDArray[np.float32]
    spacing: NDArray[np.float32]
    along_u: NDArray[np.bool_]
    depth: NDArray[np.float32]
    phase: NDArray[np.float32]
    road_u: NDArray[np.float64]
    road_v: NDArray[np.float64]
    paved_u: NDArray[np.bool_]
    paved_v: NDArray[np.bool_]
    noise: dict[str, WorldNoise | WorldFractal]
    river_pts: NDArray[np.float64]
    river_width: float
    pond: shapely.Geometry
    f: F32
    flood_res: float
    ripple_dir: float
    houses: list[_House]
    trees: list[_Tree]
    seed: int

    def parcel_index(self, u: NDArray[Any], v: NDArray[Any]) -> NDArray[np.int32]:
        iu = np.searchsorted(self.cut_u, u).astype(np.int32)
        iv = np.searchsorted(self.cut_v, v + self.shift[iu]).astype(np.int32)
        return np.asarray(iu * np.int32(self.nv) + iv, dtype=np.int32)

    def to_uv(self, x: NDArray[Any], y: NDArray[Any]) -> tuple[NDArray[Any], NDArray[Any]]:
        cx, cy = x - self.x0, y - self.y1
        return cx * self.ct + cy * self.st, -cx * self.st + cy * self.ct


@dataclass
class _Grids:
    """Texture and flood grid sizes of a ground covering given bounds (see :func:`_grids`)."""

    x0: float
    y1: float
    #: Texture texel size and texture size (w, h); the flood grid is (wf, hf) cells of
    #: flood_res = res x an integer.
    res: float
    w: int
    h: int
    wf: int
    hf: int
    flood_res: float

    @property
    def full(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the texture (the bounds rounded up to flood cells)."""
        return (self.x0, self.y1 - self.h * self.res, self.x0 + self.w * self.res, self.y1)


def _grids(spec: GroundSpec, bounds: tuple[float, float, float, float]) -> _Grids:
    """Texel size (coarsened to the texel budget) and grid sizes; ValueError when too large."""
    xmin, ymin, xmax, ymax = bounds
    k = max(1, int(spec.flood_cell_texels))
    res = float(spec.resolution_m)
    area = (xmax - xmin) * (ymax - ymin)
    if area / (res * res) > spec.max_texels:
        res = math.sqrt(area / spec.max_texels)
    # Texture size is a multiple of the flood cell so both grids share their outer edges.
    wf = int(math.ceil((xmax - xmin) / (res * k)))
    hf = int(math.ceil((ymax - ymin) / (res * k)))
    w, h = wf * k, hf * k
    if max(w, h) >= 32767:  # OpenCV's remap indexes sources with 16-bit coordinates.
        raise ValueError(f"ground raster {w} x {h} too large: raise resolution_m")
    return _Grids(x0=xmin, y1=ymax, res=res, w=w, h=h, wf=wf, hf=hf, flood_res=res * k)


def _river(
    rng: np.random.Generator,
    g: _Grids,
    bounds: tuple[float, float, float, float],
    boundary: shapely.Geometry,
    river_hint: tuple[tuple[float, float], float] | None,
) -> tuple[NDArray[np.float64], float, NDArray[np.uint8]]:
    """The river's centre line, its width and its channel (1) on the flood grid."""
    xmin, ymin, xmax, ymax = bounds
    if river_hint is None:
        c = boundary.centroid
        bx0, by0, bx1, by1 = boundary.bounds
        direction = 90.0 if (bx1 - bx0) >= (by1 - by0) else 0.0
        river_hint = ((c.x, c.y), direction + rng.uniform(-25, 25))
    (rx, ry), rdir = river_hint
    river_pts = _river_polyline(rng, (rx, ry), rdir, max(xmax - xmin, ymax - ymin) * 1.6)
    river_width = rng.uniform(25.0, 45.0)
    river_grid = np.zeros((g.hf, g.wf), np.uint8)
    rp = np.column_stack(
        [(river_pts[:, 0] - g.x0) / g.flood_res - 0.5, (g.y1 - river_pts[:, 1]) / g.flood_res - 0.5]
    )
    cv2.polylines(
        river_grid,
        [np.round(rp * 16).astype(np.int32)],
        False,
        1,
        max(1, int(round(river_width / g.flood_res))),
        cv2.LINE_8,
        shift=4,
    )
    return river_pts, river_width, river_grid


def _flood_field(
    rng: np.random.Generator,
    spec: GroundSpec,
    g: _Grids,
    boundary: shapely.Geometry,
    river_grid: NDArray[np.uint8],
) -> tuple[F32, F32 | None, NDArray[np.bool_]]:
    """Flood field, DEM (or None) and boundary mask, all on the flood grid."""
    hf, wf, flood_res = g.hf, g.wf, g.flood_res
    dist = (
        cv2.distanceTransform((1 - river_grid).astype(np.uint8), cv2.DIST_L2, 5) * flood_res
    )  # metres
    noise = fractal_noise(rng, (hf, wf), 400.0 / flood_res, 5, 0.55)
    base = -dist / 350.0 + 0.9 * noise
    dem = None
    if spec.dem_relief_m > 0:
        relief = fractal_noise(rng, (hf, wf), 900.0 / flood_res, 3, 0.5)
        # Lower ground near the river (gentle: slopes of a few %), and the water rises over
        # this terrain, so the flood fills the valley and the low ground.
        dem = (spec.dem_relief_m * (0.6 * relief + 0.4 * np.tanh(dist / 600.0))).astype(np.float32)
        base = -dem / np.float32(spec.dem_relief_m) * np.float32(2.0) + 0.25 * noise
    inside = _rasterize(boundary, g.x0, g.y1, flood_res, (hf, wf))
    target = float(np.clip(spec.flood_fraction, 0.0, 0.95))
    f = _rising_water(base, river_grid.astype(bool), inside, target)
    return f, dem, inside


def _fine_raster(
    land: _Landscape,
    spec: GroundSpec,
    g: _Grids,
    fine_bounds: tuple[float, float, float, float] | None,
    cameras: list[Any] | None,
    max_range_m: float,
    workers: int | None,
) -> Raster | None:
    """The finer raster where the cameras see closer than a coarse texel, if worth it."""
    res, full = g.res, g.full
    min_gsd = 0.0
    if fine_bounds is None and cameras:
        window = fine_window(cameras, spec.ground_elevation_m, res, max_range_m)
        if window is not None:
            fine_bounds, min_gsd = window
    if fine_bounds is None or spec.max_fine_texels <= 0:
        return None
    fx0, fy0 = max(fine_bounds[0], full[0]), max(fine_bounds[1], full[1])
    fx1, fy1 = min(fine_bounds[2], full[2]), min(fine_bounds[3], full[3])
    if not (fx1 > fx0 and fy1 > fy0):
        return None
    # No finer than the photos resolve (min_gsd) nor than the texel budget allows.
    fres = max(
        spec.fine_resolution_m,
        min_gsd,
        math.sqrt((fx1 - fx0) * (fy1 - fy0) / spec.max_fine_texels),
    )
    fw, fh = int(math.ceil((fx1 - fx0) / fres)), int(math.ceil((fy1 - fy0) / fres))
    # Worth it only when clearly finer than the coarse raster.
    if not (fres < 0.75 * res and max(fw, fh) < 32767):
        return None
    tex = paint_raster(land, fx0, fy1, fres, (fh, fw), raster_id=1, workers=workers)
    return Raster(x0=fx0, y1=fy1, res=fres, texture=tex)


def generate_ground(
    spec: GroundSpec,
    bounds: tuple[float, float, float, float],
    boundary: shapely.Geometry,
    river_hint: tuple[tuple[float, float], float] | None = None,
    fine_bounds: tuple[float, float, float, float] | None = None,
    cameras: list[Any] | None = None,
    max_range_m: float = 3000.0,
    workers: int | None = None,
) -> Ground:
    """Generate the landscape covering ``bounds`` (xmin, ymin, xmax, ymax, local metres).

    ``boundary`` is the area whose flood share is tuned to ``spec.flood_fraction``.
    ``river_hint`` = ((x, y), direction_deg): a point the river passes and its mean direction
    (default: through the centre of the boundary, across the longer side).
    ``fine_bounds``: where to paint the finer raster too; by default the ground that one of
    ``cameras`` sees finer than a coarse texel (see :func:`fine_window`).
    ``workers``: threads painting bands of rows (default up to 2); the result does not depend
    on it.
    """
    # One generator, drawn in this order: river, flood terrain, pond, landscape.
    rng = np.random.default_rng([spec.seed, 0x6D0])
    g = _grids(spec, bounds)
    river_pts, river_width, river_grid = _river(rng, g, bounds, boundary, river_hint)
    f, dem, inside = _flood_field(rng, spec, g, boundary, river_grid)
    # Pond: standing water away from the flood.
    pond_geom, pond_grid = _place_pond(rng, f, inside, g.x0, g.y1, g.flood_res)
    # Keep the flood off the pond (the pond is water but not damage).
    f = np.where(pond_grid, np.minimum(f, -0.5), f).astype(np.float32)

    land = _build_landscape(
        rng, spec, g.full, g.x0, g.y1, f, g.flood_res, river_pts, river_width, pond_geom
    )
    texture = paint_raster(land, g.x0, g.y1, g.res, (g.h, g.w), raster_id=0, workers=workers)
    fine = _fine_raster(land, spec, g, fine_bounds, cameras, max_range_m, workers)
    return Ground(
        x0=g.x0,
        y1=g.y1,
        res=g.res,
        texture=texture,
        flood_field=f,
        flood_res=g.flood_res,
        ground_elevation_m=spec.ground_elevation_m,
        dem=dem,
        standing_water=pond_geom,
        seed=spec.seed,
        fine=fine,
    )


def fine_window(
    cameras: list[Any],
    ground_z: float,
    coarse_res: float,
    max_range_m: float,
    samples: tuple[int, int] = (48, 32),
) -> tuple[tuple[float, float, float, float], float] | None:
    """(bounding box, finest sample distance): the ground any camera sees with a sample
    distance finer than half ``coarse_res`` (where a finer raster pays off) and the finest
    ground distance per pixel seen anywhere; None when no camera sees that close."""
    boxes = []
    gsds: list[float] = []
    for cam in cameras:
        sx, sy = samples
        u = (np.arange(sx) + 0.5) * cam.width / sx
        v = (np.arange(sy) + 0.5) * cam.height / sy
        uu, vv = np.meshgrid(u, v)
        d = cam.pixel_rays(uu, vv)
        ok = d[..., 2] < -1e-9
        t = np.where(ok, (cam.C[2] - ground_z) / np.where(ok, -d[..., 2], 1.0), np.nan)
        x, y = cam.C[0] + t * d[..., 0], cam.C[1] + t * d[..., 1]
        step_u, step_v = cam.width / sx, cam.height / sy
        # Ground distance per pixel along the larger axis of the pixel footprint.
        gu = np.hypot(np.gradient(x, axis=1), np.gradient(y, axis=1)) / step_u
        gv = np.hypot(np.gradient(x, axis=0), np.gradient(y, axis=0)) / step_v
        # Half a coarse texel: where a fine raster is at least twice as sharp.
        near = (
            ok
            & (np.maximum(gu, gv) < 0.5 * coarse_res)
            & (np.hypot(x - cam.C[0], y - cam.C[1]) < max_range_m)
        )
        fine_axis = np.minimum(gu, gv)[ok]
        if fine_axis.size:
            gsds.append(float(np.nanmin(fine_axis)))
        if near.any():
            boxes.append((x[near].min(), y[near].min(), x[near].max(), y[near].max()))
    if not boxes:
        return None
    b = np.array(boxes)
    pad = 40.0  # Sample spacing margin: the grid above is coarse.
    bounds = (
        float(b[:, 0].min() - pad),
        float(b[:, 1].min() - pad),
        float(b[:, 2].max() + pad),
        float(b[:, 3].max() + pad),
    )
    return bounds, float(min(gsds))


def _build_landscape(
    rng: np.random.Generator,
    spec: GroundSpec,
    bounds: tuple[float, float, float, float],
    x0: float,
    y1: float,
    f: F32,
    flood_res: float,
    river_pts: NDArray[np.float64],
    river_width: float,
    pond: shapely.Geometry,
) -> _Landscape:
    """Draw every random choice once, so that any raster window paints the same landscape."""
    theta = rng.uniform(0, 90)  # Orientation of the road / parcel grid.
    ct, st = math.cos(math.radians(theta)), math.sin(math.radians(theta))
    xmin, ymin, xmax, ymax = bounds
    cu = [(cx - x0) * ct + (cy - y1) * st for cx in (xmin, xmax) for cy in (ymin, ymax)]
    cvv = [-(cx - x0) * st + (cy - y1) * ct for cx in (xmin, xmax) for cy in (ymin, ymax)]
    umin, umax, vmin, vmax = min(cu), max(cu), min(cvv), max(cvv)

    def cuts(lo: float, hi: float, smin: float, smax: float) -> NDArray[np.float64]:
        out = [lo - rng.uniform(0, smax)]
        while out[-1] < hi + smax:
            out.append(out[-1] + rng.uniform(smin, smax))
        return np.asarray(out)

    road_u = cuts(umin, umax, 350.0, 900.0)
    road_v = cuts(vmin, vmax, 400.0, 1100.0)
    cut_u = cuts(umin, umax, 50.0, 220.0)
    cut_v = cuts(vmin - 300, vmax + 300, 90.0, 380.0)
    shift = rng.uniform(0, 300.0, len(cut_u) + 1).astype(np.float32)
    nv = len(cut_v) + 1
    n_parcels = (len(cut_u) + 1) * nv
    ptype = rng.choice(5, size=n_parcels, p=[0.36, 0.14, 0.24, 0.14, 0.12]).astype(np.int8)
    palette = {
        PARCEL_CROP: ([62, 96, 38], [110, 140, 72]),
        PARCEL_SOIL: ([108, 94, 68], [150, 128, 92]),
        PARCEL_PASTURE: ([100, 118, 62], [150, 155, 95]),
        PARCEL_RESIDENTIAL: ([82, 108, 58], [120, 138, 82]),
        PARCEL_WOOD: ([34, 52, 28], [58, 80, 44]),
    }
    colors = np.zeros((n_parcels, 3), np.float32)
    for t, (lo, hi) in palette.items():
        m = ptype == t
        # One mix factor per parcel (plus a little per-channel jitter) keeps hues natural.
        mix = rng.uniform(0, 1, size=(int(m.sum()), 1))
        jitter = rng.normal(0, 4.0, size=(int(m.sum()), 3))
        colors[m] = np.asarray(lo) + mix * (np.asarray(hi) - np.asarray(lo)) + jitter
    spacing = rng.uniform(1.6, 4.5, n_parcels).astype(np.float32)
    along_u = rng.random(n_parcels) < 0.5
    depth = np.where(
        ptype == PARCEL_CROP,
        rng.uniform(0.25, 0.45, n_parcels),
        np.where(ptype == PARCEL_SOIL, rng.uniform(0.1, 0.25, n_parcels), 0.0),
    ).astype(np.float32)
    phase = rng.uniform(0, 2 * np.pi, n_parcels).astype(np.float32)
    paved_u = rng.random(len(road_u) + 1) < 0.6
    paved_v = rng.random(len(road_v) + 1) < 0.6
    noise: dict[str, WorldNoise | WorldFractal] = {
        "vigour": WorldNoise(rng, bounds, 60.0),
        "crowns": WorldNoise(rng, bounds, 3.5),
        "tone": WorldFractal(rng, bounds, 40.0, 4),
        "blot": WorldNoise(rng, bounds, 6.0),
        "still": WorldNoise(rng, bounds, 30.0),
        "warp": WorldNoise(rng, bounds, 25.0),
        "ripple_amp": WorldNoise(rng, bounds, 15.0),
        "water_tone": WorldFractal(rng, bounds, 80.0, 4),
        "specks": WorldNoise(rng, bounds, 2.0),
    }
    land = _Landscape(
        x0=x0, y1=y1, ct=ct, st=st, cut_u=cut_u, cut_v=cut_v, shift=shift, nv=nv, ptype=ptype,
        colors=colors, spacing=spacing, along_u=along_u, depth=depth, phase=phase, road_u=road_u,
        road_v=road_v, paved_u=paved_u, paved_v=paved_v, noise=noise, river_pts=river_pts,
        river_width=river_width, pond=pond, f=f, flood_res=flood_res,
        ripple_dir=float(rng.uniform(0, np.pi)), houses=[], trees=[], seed=spec.seed,
    )  # fmt: skip
    _place_objects(rng, land, spec, bounds)
    return land


#: Roof colours (RGB) of houses; barns are metal grey.
_ROOFS = np.array(
    [[70, 70, 74], [105, 100, 98], [120, 80, 62], [150, 145, 140], [60, 85, 150], [90, 70, 55]],
    np.float32,
)


@dataclass
class _Sun:
    """Shadow offset per metre of object height, and the unit vector towards the sun."""

    off: NDArray[np.float64]
    to_sun: NDArray[np.float64]

    @classmethod
    def of(cls, spec: GroundSpec) -> _Sun:
        sun_az = math.radians(spec.sun_azimuth_deg)
        # Shadows fall away from the sun: offset per metre of object height.
        shadow_len = 1.0 / math.tan(math.radians(spec.sun_elevation_deg))
        return cls(
            off=np.array([-math.sin(sun_az), -math.cos(sun_az)]) * shadow_len,
            to_sun=np.array([math.sin(sun_az), math.cos(sun_az)]),
        )


def _lots(
    rng: np.random.Generator, land: _Landscape, bounds: tuple[float, float, float, float]
) -> tuple[float, float, NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_], NDArray[Any]]:
    """Lot size (su, sv), lot centres (xs, ys) inside the bounds, whether each is clear of
    the roads, and its parcel type: a lattice aligned with the road grid."""
    xmin, ymin, xmax, ymax = bounds
    ct, st = land.ct, land.st
    su, sv = rng.uniform(24.0, 30.0), rng.uniform(28.0, 36.0)
    cu = [(cx - land.x0) * ct + (cy - land.y1) * st for cx in (xmin, xmax) for cy in (ymin, ymax)]
    cvv = [-(cx - land.x0) * st + (cy - land.y1) * ct for cx in (xmin, xmax) for cy in (ymin, ymax)]
    lu = np.arange(min(cu), max(cu), su) + rng.uniform(0, su)
    lv = np.arange(min(cvv), max(cvv), sv) + rng.uniform(0, sv)
    uu, vv = (a.ravel() for a in np.meshgrid(lu, lv))
    xs = land.x0 + uu * ct - vv * st
    ys = land.y1 + uu * st + vv * ct
    inside = (xs > xmin + 20) & (xs < xmax - 20) & (ys < ymax - 20) & (ys > ymin + 20)
    xs, ys, uu, vv = xs[inside], ys[inside], uu[inside], vv[inside]

    def road_distance(
        coord: NDArray[np.float64], lines: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        i = np.clip(np.searchsorted(lines, coord), 1, len(lines) - 1)
        return np.asarray(np.minimum(np.abs(coord - lines[i - 1]), np.abs(coord - lines[i])))

    clear = np.minimum(road_distance(uu, land.road_u), road_distance(vv, land.road_v)) > 11.0
    kind = land.ptype[land.parcel_index(uu, vv)]
    return su, sv, xs, ys, clear, kind


def _house(
    rng: np.random.Generator,
    land: _Landscape,
    x: float,
    y: float,
    is_barn: bool,
    lot: tuple[float, float],
    sun: _Sun,
) -> _House:
    """A house (or barn) on the lot centred at (x, y): size, roof colour, orientation."""
    su, sv = lot
    ex = np.array([land.ct, land.st])  # Grid axis u in (east, north).
    ey = np.array([-land.st, land.ct])  # Grid axis v.
    if is_barn:
        L, W, height = rng.uniform(20, 32), rng.uniform(12, 18), rng.uniform(6.0, 9.0)
        color = np.array([168, 170, 172], np.float32) * rng.uniform(0.85, 1.1)
    else:
        L, W = rng.uniform(10, min(su, sv) - 5), rng.uniform(8, min(su, sv) - 12)
        height = rng.uniform(3.5, 7.0)
        color = _ROOFS[rng.integers(len(_ROOFS))] * rng.uniform(0.85, 1.15)
    a, b = (ex, ey) if rng.random() < 0.5 else (ey, ex)
    c = np.array([x, y]) + rng.uniform(-1.5, 1.5, 2)
    corners = np.array(
        [c + sa * L / 2 * a + sb * W / 2 * b for sa, sb in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    )
    # Two roof planes split at the ridge (along the long axis a), one lit, one shaded.
    half1 = np.array(
        [c - L / 2 * a - W / 2 * b, c + L / 2 * a - W / 2 * b, c + L / 2 * a, c - L / 2 * a]
    )
    half2 = np.array(
        [c - L / 2 * a, c + L / 2 * a, c + L / 2 * a + W / 2 * b, c - L / 2 * a + W / 2 * b]
    )
    shadow = np.vstack([corners, corners[::-1] + sun.off * height])
    return _House(
        corners=corners,
        halves=(half1, half2),
        shadow=shadow,
        color=color.astype(np.float32),
    )


def _place_trees(
    rng: np.random.Generator,
    land: _Landscape,
    bounds: tuple[float, float, float, float],
    water: shapely.Geometry,
    sun: _Sun,
) -> None:
    """Tree clusters and single trees, none in the water."""
    xmin, ymin, xmax, ymax = bounds
    n_clusters = int((xmax - xmin) * (ymax - ymin) / 40000.0)
    centres = np.column_stack(
        [rng.uniform(xmin, xmax, n_clusters), rng.uniform(ymin, ymax, n_clusters)]
    )
    spots: list[tuple[NDArray[np.float64], float]] = []
    for c in centres:
        n = int(rng.integers(5, 40))
        pts = c + rng.standard_normal((n, 2)) * rng.uniform(10, 40)
        spots.extend((p, rng.uniform(2.0, 5.0)) for p in pts)
    for _ in range(int((xmax - xmin) * (ymax - ymin) / 8000.0)):
        spots.append(
            (np.array([rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)]), rng.uniform(1.5, 4.0))
        )
    in_water = (
        shapely.contains_xy(water, *np.array([p for p, _ in spots]).reshape(-1, 2).T)
        if spots
        else []
    )
    for (p, r), wet in zip(spots, in_water, strict=True):
        th = rng.uniform(6, 15)  # Drawn for wet spots too: the draws stay in step.
        if wet:
            continue  # No trees standing in the river channel or the pond.
        land.trees.append(
            _Tree(
                centre=p,
                radius=r,
                shadow_centre=p + sun.off * th * 0.6,
                highlight=p + sun.to_sun * r * 0.35,
                tone=float(rng.uniform(0.75, 1.2)),
            )
        )


def _place_objects(
    rng: np.random.Generator,
    land: _Landscape,
    spec: GroundSpec,
    bounds: tuple[float, float, float, float],
) -> None:
    """Houses on a lattice of lots aligned with the road grid (a subdivision), some lots
    empty, none on a road; the odd farm building in the fields; tree clusters and singles."""
    sun = _Sun.of(spec)
    su, sv, xs, ys, clear, kind = _lots(rng, land, bounds)
    draw = rng.random(len(xs))
    house = clear & (kind == PARCEL_RESIDENTIAL) & (draw < 0.72)
    barn = clear & ((kind == PARCEL_CROP) | (kind == PARCEL_PASTURE)) & (draw < 0.012)
    # Nothing is built in the river channel or the pond.
    water = shapely.union(
        shapely.LineString(land.river_pts).buffer(land.river_width / 2 + 8.0), land.pond.buffer(8.0)
    )
    shapely.prepare(water)
    dry = ~shapely.contains_xy(water, xs, ys)
    sel = (house | barn) & dry
    for x, y, is_barn in zip(xs[sel], ys[sel], barn[sel], strict=True):
        land.houses.append(_house(rng, land, x, y, is_barn, (su, sv), sun))
    _place_trees(rng, land, bounds, water, sun)


def paint_raster(
    land: _Landscape,
    x0: float,
    y1: float,
    res: float,
    shape: tuple[int, int],
    raster_id: int,
    workers: int | None = None,
    band_texels: int = 2_000_000,
) -> NDArray[np.uint8]:
    """Paint a whole raster as bands of rows, side by side in threads.

    Bands keep the temporaries small (about 50 bytes per texel of a band, not of the raster)
    and numpy releases the GIL, so two threads use two cores. Every band is a window of the
    same world-anchored landscape with its own grain seed, so the result does not depend on
    the number of threads.
    """
    from concurrent.futures import ThreadPoolExecutor

    h, w = shape
    band_h = max(16, band_texels // max(w, 1))
    starts = list(range(0, h, band_h))
    out = np.empty((h, w, 3), np.uint8)

    def one(i: int) -> None:
        r0 = starts[i]
        r1 = min(h, r0 + band_h)
        grain = np.random.default_rng([land.seed, 0x7E1, raster_id, i])
        out[r0:r1] = _paint_window(land, x0, y1 - r0 * res, res, (r1 - r0, w), grain)

    n = max(1, workers if workers is not None else min(2, os.cpu_count() or 1))
    if n == 1:
        for i in range(len(starts)):
            one(i)
    else:
        with ThreadPoolExecutor(max_workers=n) as pool:
            list(pool.map(one, range(len(starts))))
    return out


def _paint_window(
    land: _Landscape,
    x0: float,
    y1: float,
    res: float,
    shape: tuple[int, int],
    grain_rng: np.random.Generator,
) -> NDArray[np.uint8]:
    """Paint the window with top-left (x0, y1), texel ``res``, ``shape`` = (rows, cols).

    Painted with a margin and cropped, so neighbourhood steps (parcel edges, dilation,
    anti-aliased objects) agree across the seams of adjacent windows.
    """
    m = 4 + max(1, int(round(1.2 / res)))
    h, w = shape
    img = _paint(land, x0 - m * res, y1 + m * res, res, (h + 2 * m, w + 2 * m), grain_rng)
    return np.ascontiguousarray(img[m : m + h, m : m + w])


def _paint(
    land: _Landscape,
    x0: float,
    y1: float,
    res: float,
    shape: tuple[int, int],
    grain_rng: np.random.Generator,
) -> NDArray[np.uint8]:
    """Paint the landscape into the raster window with top-left (x0, y1) and texel ``res``."""
    h, w = shape
    rows = (y1 - land.y1) - (np.arange(h, dtype=np.float64) + 0.5) * res  # Y - land.y1
    cols = (x0 - land.x0) + (np.arange(w, dtype=np.float64) + 0.5) * res  # X - land.x0
    u = (cols[None, :] * land.ct + rows[:, None] * land.st).astype(np.float32)
    v = (-cols[None, :] * land.st + rows[:, None] * land.ct).astype(np.float32)

    def noise(name: str) -> F32:
        return land.noise[name].sample(x0, y1, res, shape)

    pid = land.parcel_index(u, v)
    coord = np.where(land.along_u[pid], u, v)
    spacing = land.spacing[pid]
    shade = np.sin(coord * np.float32(2 * np.pi) / spacing + land.phase[pid])
    del coord
    shade = np.float32(0.5) + np.float32(0.5) * shade
    # Rows finer than ~3 texels are averaged away (their pre-filtered look), not aliased.
    resolvable = np.clip((spacing / np.float32(res) - np.float32(2.0)) / np.float32(2.0), 0.0, 1.0)
    del spacing
    # Crop rows fade in and out with the crop's vigour (large-scale noise).
    vigour = np.float32(0.5) + np.float32(0.5) * np.tanh(noise("vigour"))
    shade *= land.depth[pid] * (np.float32(0.5) + np.float32(0.5) * vigour) * resolvable
    del vigour, resolvable
    shade = np.float32(1.0) - shade
    tp = land.ptype[pid]
    # Woodland: lumpy crowns at ~4 m; pasture: blotches; everything: broad tone variation.
    crowns = noise("crowns")
    shade *= np.where(
        tp == PARCEL_WOOD, np.float32(0.85) + np.float32(0.25) * crowns, np.float32(1.0)
    )
    del crowns
    shade *= np.float32(1.0) + np.float32(0.12) * noise("tone")
    blot = noise("blot")
    shade *= np.float32(1.0) + np.float32(0.06) * blot * np.where(
        tp == PARCEL_PASTURE, np.float32(2.0), np.float32(1.0)
    )
    del blot, tp
    # Parcel edges: ~1.2 m darker strips (ditches, fence lines) help SIFT lock onto corners.
    edge = (pid != np.roll(pid, 1, axis=0)) | (pid != np.roll(pid, 1, axis=1))
    ksize = max(1, int(round(1.2 / res)))
    edge = cv2.dilate(edge.astype(np.uint8), np.ones((ksize, ksize), np.uint8)).astype(bool)
    shade[edge] *= np.float32(0.78)
    del edge
    planes = [land.colors[:, c][pid] * shade for c in range(3)]
    del shade, pid

    # Roads along the grid lines (asphalt for the main ones, gravel otherwise).
    asphalt, gravel, verge = (88.0, 88.0, 92.0), (150.0, 138.0, 118.0), (140.0, 130.0, 105.0)
    for lines_f, paved_line, coord_arr, other in (
        (land.road_u, land.paved_u, u, v),
        (land.road_v, land.paved_v, v, u),
    ):
        lines = lines_f.astype(np.float32)
        idx = np.clip(np.searchsorted(lines, coord_arr), 1, len(lines) - 1).astype(np.int32)
        d_lo = np.abs(coord_arr - lines[idx - 1])
        d_hi = np.abs(coord_arr - lines[idx])
        d = np.minimum(d_lo, d_hi)
        # The nearer line decides (paved or gravel) for both sides of the road.
        paved = paved_line[np.where(d_lo < d_hi, idx - 1, idx)]
        del idx, d_lo, d_hi
        half = np.where(paved, np.float32(4.0), np.float32(2.8))
        road = d < half
        shoulder = (d >= half) & (d < half + np.float32(1.5))
        # Dashed centre line on paved roads (0.15 m wide: visible only on fine rasters).
        dash = (
            (np.sin(other * np.float32(2 * np.pi / 12.0)) > 0.2)
            & paved
            & (d < max(0.15, 0.5 * res))
        )
        dash_alpha = min(1.0, 0.3 / res)
        del d, half
        for c in range(3):
            pl = planes[c]
            pl[road & paved] = asphalt[c]
            pl[road & ~paved] = gravel[c]
            pl[shoulder] = pl[shoulder] * 0.6 + 0.4 * verge[c]
            pl[dash] = pl[dash] * (1 - dash_alpha) + dash_alpha * (200.0, 190.0, 120.0)[c]
        del paved, road, shoulder, dash
    del u, v

    # River channel and pond (clear, dark water) drawn with anti-aliased cv2 primitives.
    river_mask = np.zeros(shape, np.uint8)
    cv2.polylines(
        river_mask,
        [_to_px(land.river_pts, x0, y1, res)],
        False,
        255,
        max(1, int(round(land.river_width / res))),
        cv2.LINE_AA,
        shift=4,
    )
    if not land.pond.is_empty:
        cv2.fillPoly(
            river_mask,
            [_to_px(np.asarray(land.pond.exterior.coords), x0, y1, res)],
            255,
            cv2.LINE_AA,
            shift=4,
        )
    a = river_mask.astype(np.float32) / np.float32(255.0)
    del river_mask
    tone = np.float32(1.0) + np.float32(0.08) * noise("still")
    for c, base_c in enumerate((58.0, 72.0, 66.0)):
        planes[c] += (base_c * tone - planes[c]) * a
    del a, tone

    # Per-texel grain (the finest features SIFT sees in near-field views).
    fine = grain_rng.standard_normal(shape, dtype=np.float32) * np.float32(8.0)
    for c, g in enumerate((1.0, 0.95, 0.85)):
        planes[c] += fine * np.float32(g)
    del fine

    # -- flood water: muddy, rippled, shallow at the edges -------------------------------
    fr = land.flood_res
    m = np.array(
        [
            [res / fr, 0.0, (x0 - land.x0 + 0.5 * res) / fr - 0.5],
            [0.0, res / fr, (land.y1 - y1 + 0.5 * res) / fr - 0.5],
        ]
    )
    fu = cv2.warpAffine(
        land.f,
        m,
        (w, h),
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=-1.0,
    )
    alpha = water_opacity(fu)
    del fu
    cd, sd = math.cos(land.ripple_dir), math.sin(land.ripple_dir)
    along = (cols * cd).astype(np.float32)[None, :] - (rows * sd).astype(np.float32)[:, None]
    along = along + np.float32(6.0) * noise("warp")
    wavelength = 2.5
    ripples = np.sin(along * np.float32(2 * np.pi / wavelength))
    del along
    # Ripples finer than ~4 texels fade out instead of aliasing into moire.
    ripple_gain = float(np.clip((wavelength / res - 2.0) / 2.0, 0.0, 1.0))
    ripples *= (np.float32(0.5) + np.float32(0.5) * noise("ripple_amp")) * np.float32(ripple_gain)
    tone = np.float32(1.0) + np.float32(0.10) * noise("water_tone") + np.float32(0.035) * ripples
    del ripples
    # Floating debris and foam: sparse bright and dark specks that SIFT can track.
    specks = noise("specks")
    tone += np.where(
        specks > 2.2, np.float32(0.25), np.where(specks < -2.3, np.float32(-0.2), np.float32(0.0))
    )
    del specks
    for c, base_c in enumerate((128.0, 108.0, 78.0)):
        planes[c] += (base_c * tone - planes[c]) * alpha
    del alpha, tone
    img = np.empty((h, w, 3), np.uint8)
    for c in range(3):
        np.clip(planes[c], 0, 255, out=planes[c])
        img[..., c] = planes[c]
    del planes
    _draw_objects(land, img, x0, y1, res)
    return img


def _draw_objects(
    land: _Landscape, img: NDArray[np.uint8], x0: float, y1: float, res: float
) -> None:
    """Shadows, roofs and tree crowns of the objects inside the window, drawn in place."""
    h, w = img.shape[:2]
    wx0, wy0, wx1, wy1 = x0 - 60, y1 - h * res - 60, x0 + w * res + 60, y1 + 60

    def inside(p: NDArray[np.float64]) -> bool:
        return bool(wx0 < p[0] < wx1 and wy0 < p[1] < wy1)

    houses = [hs for hs in land.houses if inside(hs.corners[0])]
    trees = [t for t in land.trees if inside(t.centre)]
    shadow = np.zeros((h, w), np.uint8)
    for hs in houses:
        cv2.fillConvexPoly(
            shadow, cv2.convexHull(_to_px(hs.shadow, x0, y1, res)), 255, cv2.LINE_AA, shift=4
        )
    for t in trees:
        q = _to_px(t.shadow_centre[None, :], x0, y1, res)[0]
        cv2.circle(
            shadow, (int(q[0]), int(q[1])), int(t.radius / res * 16), 255, -1, cv2.LINE_AA, shift=4
        )
    # Shadows darken whatever they fall on (also water).
    keep_light = np.float32(1.0) - shadow.astype(np.float32) * np.float32(0.5 / 255.0)
    del shadow
    for ch in range(3):
        img[..., ch] = img[..., ch] * keep_light
    del keep_light
    for hs in houses:
        for half, g in zip(hs.halves, (1.12, 0.82), strict=True):
            col = tuple(float(v) for v in np.clip(hs.color * g, 0, 255))
            cv2.fillConvexPoly(img, _to_px(half, x0, y1, res), col, cv2.LINE_AA, shift=4)
    for t in trees:
        q = _to_px(t.centre[None, :], x0, y1, res)[0]
        dark = (int(38 * t.tone), int(62 * t.tone), int(30 * t.tone))
        cv2.circle(
            img, (int(q[0]), int(q[1])), int(t.radius / res * 16), dark, -1, cv2.LINE_AA, shift=4
        )
        hl = _to_px(t.highlight[None, :], x0, y1, res)[0]
        light = (int(62 * t.tone), int(92 * t.tone), int(45 * t.tone))
        cv2.circle(
            img,
            (int(hl[0]), int(hl[1])),
            int(t.radius * 0.55 / res * 16),
            light,
            -1,
            cv2.LINE_AA,
            shift=4,
        )


def _river_polyline(
    rng: np.random.Generator, p: tuple[float, float], direction_deg: float, length: float
) -> NDArray[np.float64]:
    a = math.radians(direction_deg)
    d = np.array([math.sin(a), math.cos(a)])
    n = np.array([d[1], -d[0]])
    s = np.linspace(-length / 2, length / 2, 400)
    wl1, wl2 = rng.uniform(700, 1300), rng.uniform(250, 450)
    off = rng.uniform(80, 160) * np.sin(2 * np.pi * s / wl1 + rng.uniform(0, 6.3)) + rng.uniform(
        20, 60
    ) * np.sin(2 * np.pi * s / wl2 + rng.uniform(0, 6.3))
    return np.asarray(p)[None, :] + s[:, None] * d[None, :] + off[:, None] * n[None, :]


def _rasterize(
    geom: shapely.Geometry, x0: float, y1: float, res: float, shape: tuple[int, int]
) -> NDArray[np.bool_]:
    from rasterio import features
    from rasterio.transform import Affine

    if geom.is_empty:
        return np.zeros(shape, bool)
    out = features.rasterize(
        [(geom, 1)],
        out_shape=shape,
        transform=Affine(res, 0.0, x0, 0.0, -res, y1),
        fill=0,
        dtype="uint8",
    )
    return np.asarray(out, bool)


def _rising_water(
    base: F32, river: NDArray[np.bool_], inside: NDArray[np.bool_], target: float
) -> F32:
    """Flood field of water rising out of the river over the terrain ``-base``.

    A cell floods when the water level exceeds its spill level: the lowest level at which a
    path from the river reaches it (min over paths of the max terrain along the path,
    computed by morphological reconstruction by erosion). Every flooded cell is therefore
    connected to the river, and the flooded share grows smoothly with the level, which is
    set to the ``target`` quantile of the spill levels inside the boundary.
    """
    from skimage.morphology import reconstruction

    terrain = -base.astype(np.float64)
    low = float(terrain.min()) - 1.0
    terrain[river] = low  # The channel is the lowest ground: it is always under water.
    seed = np.where(river, low, float(terrain.max()))
    spill = reconstruction(seed, terrain, method="erosion")
    vals = spill[inside] if inside.any() else spill.ravel()
    if target <= 0 or not river.any():
        return np.full(base.shape, -1.0, np.float32)
    level = float(np.quantile(vals, target))
    return (level - spill).astype(np.float32)


def _place_pond(
    rng: np.random.Generator, f: F32, inside: NDArray[np.bool_], x0: float, y1: float, res: float
) -> tuple[shapely.Geometry, NDArray[np.bool_]]:
    dry = (f < 0) & inside
    if not dry.any():
        return shapely.Polygon(), np.zeros(f.shape, bool)
    # Far from the flood edge so the pond is clearly separate standing water.
    dist = cv2.distanceTransform(dry.astype(np.uint8), cv2.DIST_L2, 5) * res
    cand = np.argwhere(dist > min(150.0, 0.7 * float(dist.max())))
    r, c = cand[rng.integers(len(cand))]
    cx, cy = x0 + (c + 0.5) * res, y1 - (r + 0.5) * res
    radius = rng.uniform(35.0, 70.0)
    ang = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    rad = radius * (
        1 + 0.25 * np.sin(2 * ang + rng.uniform(0, 6)) + 0.15 * np.sin(3 * ang + rng.uniform(0, 6))
    )
    pond = shapely.Polygon(np.column_stack([cx + rad * np.cos(ang), cy + rad * np.sin(ang)]))
    grid = _rasterize(pond.buffer(3 * res), x0, y1, res, f.shape)
    return pond, grid


def _to_px(pts: NDArray[np.float64], x0: float, y1: float, res: float) -> NDArray[np.int32]:
    """Local points -> cv2 drawing coordinates with 4 fractional bits (shift=4)."""
    cols = (pts[:, 0] - x0) / res - 0.5
    rows = (y1 - pts[:, 1]) / res - 0.5
    return np.round(np.column_stack([cols, rows]) * 16).astype(np.int32)
