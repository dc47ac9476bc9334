"""Digital elevation model (DEM): loading, bilinear sampling, and camera rays cast onto it.

Why: a planar homography onto the fitted ground plane is wrong under relief by roughly
(height difference) x tan(off-nadir angle), tens of metres for oblique photos over hills.
With a DEM, every pixel's ray is intersected with the terrain instead.

- :class:`Dem` loads a single-band GeoTIFF (any CRS) with rasterio and samples it bilinearly
  at points given in the run's local UTM frame (reprojected to the DEM's CRS with pyproj).
  Nodata cells and points outside the raster give NaN: callers decide what a hole means.
  **Vertical units are assumed to be metres** (a DEM in feet must be converted first); the
  vertical datum does not matter because the stage ties the reconstruction to the DEM by a
  robust tilt + vertical offset (:func:`tie_to_dem`).
- :class:`Surface` is the terrain in some frame (a callable ``height(x, y)``), e.g. the DEM
  shifted by the SfM model origin and the vertical offset.
- :func:`raycast` intersects rays with a surface: march in steps of about one DEM cell over
  the span where the ray is between the surface's lowest and highest point, then bisect the
  first crossing. A ray that points up, leaves the DEM before it hits, or does not hit within
  ``max_range`` has no intersection.
- :func:`project_pixels` casts a registered photo's pixels (its
  :class:`damagemap.camera.CameraModel`) onto a surface.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pyproj import CRS, Transformer

from damagemap.camera import F64, CameraModel
from damagemap.errors import InputError

HeightFn = Callable[[F64, F64], F64]

#: Unit names (as GDAL reports them, lower case) taken to mean metres; anything else warns.
_METRE_UNITS = {"", "m", "metre", "metres", "meter", "meters"}


class Dem:
    """A DEM GeoTIFF in memory, sampled at local-frame points (metres, bilinear, NaN = no data).

    ``local_epsg`` is the EPSG code of the frame the query points are in (the run's UTM zone).
    """

    def __init__(self, path: str | Path, local_epsg: int) -> None:
        import rasterio
        from rasterio.errors import RasterioIOError

        self.path = Path(path)
        if not self.path.is_file():
            raise InputError(f"DEM {self.path} not found")
        try:
            with rasterio.open(self.path) as src:
                if src.crs is None:
                    raise InputError(
                        f"DEM {self.path} has no CRS: cannot place it (assign one, e.g. gdal_edit.py -a_srs)"
                    )
                data = src.read(1, masked=True)
                self.crs = CRS.from_user_input(src.crs.to_wkt())
                self.transform = src.transform
                self.units = (src.units[0] or "") if src.units else ""
                self.shape = (int(src.height), int(src.width))
        except RasterioIOError as exc:
            raise InputError(f"DEM {self.path} is not a readable raster: {exc}") from None
        # Nodata (declared value or mask) becomes NaN so that sampling can see holes.
        self.values: F64 = np.ma.filled(data.astype(np.float64), np.nan)
        self.values[~np.isfinite(self.values)] = np.nan
        if not np.isfinite(self.values).any():
            raise InputError(f"DEM {self.path} holds no valid heights (all nodata)")
        self.units_assumed_metres = self.units.strip().lower() not in _METRE_UNITS
        self.local_epsg = int(local_epsg)
        local = CRS.from_epsg(self.local_epsg)
        self._to_dem: Transformer | None = (
            None
            if local.equals(self.crs)
            else Transformer.from_crs(local, self.crs, always_xy=True)
        )
        self._inverse = ~self.transform
        self.min_height = float(np.nanmin(self.values))
        self.max_height = float(np.nanmax(self.values))
        self.cell_m = self._cell_size_m()

    def _cell_size_m(self) -> float:
        """Ground size (metres, local frame) of one DEM cell near the raster's centre."""
        rows, cols = self.shape
        c, r = cols / 2.0, rows / 2.0
        t = self.transform
        corners = ((c, r), (c + 1, r), (c, r + 1))
        xs = tuple(t.a * u + t.b * v + t.c for u, v in corners)
        ys = tuple(t.d * u + t.e * v + t.f for u, v in corners)
        if self._to_dem is not None:
            back = Transformer.from_crs(self.crs, CRS.from_epsg(self.local_epsg), always_xy=True)
            xs, ys = back.transform(np.asarray(xs), np.asarray(ys))
        x, y = np.asarray(xs, float), np.asarray(ys, float)
        d = min(
            float(np.hypot(x[1] - x[0], y[1] - y[0])), float(np.hypot(x[2] - x[0], y[2] - y[0]))
        )
        return d if np.isfinite(d) and d > 0 else 1.0

    def sample(self, x: Any, y: Any) -> F64:
        """Bilinear heights at local points (arrays of any shape); NaN outside or near nodata.

        A point is outside when it is not between the centres of the outermost cells (no
        extrapolation); any of the four surrounding cells being nodata gives NaN too, so a
        hole is never filled with a guess.
        """
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        shape = np.broadcast(x, y).shape
        xf, yf = np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()
        if self._to_dem is not None:
            xf, yf = self._to_dem.transform(xf, yf)
            xf, yf = np.asarray(xf, float), np.asarray(yf, float)
        inv = self._inverse
        # Fractional (col, row) of the query, with cell centres at integers.
        col = inv.a * xf + inv.b * yf + inv.c - 0.5
        row = inv.d * xf + inv.e * yf + inv.f - 0.5
        rows, cols = self.shape
        out = np.full(xf.shape, np.nan)
        ok = np.isfinite(col) & np.isfinite(row)
        ok &= (col >= 0) & (row >= 0) & (col <= cols - 1) & (row <= rows - 1)
        if ok.any():
            c, r = col[ok], row[ok]
            c0 = np.clip(np.floor(c).astype(np.int64), 0, max(cols - 2, 0))
            r0 = np.clip(np.floor(r).astype(np.int64), 0, max(rows - 2, 0))
            c1 = np.minimum(c0 + 1, cols - 1)
            r1 = np.minimum(r0 + 1, rows - 1)
            fc, fr = c - c0, r - r0
            v = self.values
            top = v[r0, c0] * (1 - fc) + v[r0, c1] * fc
            bottom = v[r1, c0] * (1 - fc) + v[r1, c1] * fc
            # NaN in any corner propagates: a hole stays a hole.
            out[ok] = top * (1 - fr) + bottom * fr
        return out.reshape(shape)

    def describe(self) -> dict[str, Any]:
        """What georeference.json records about the DEM."""
        return {
            "path": str(self.path.resolve()),
            "crs": self.crs.to_string(),
            "size_px": [self.shape[1], self.shape[0]],
            "cell_m": round(self.cell_m, 3),
            "height_range_m": [round(self.min_height, 3), round(self.max_height, 3)],
            "vertical_units": "metres (assumed)"
            + (f"; the file says {self.units!r}" if self.units_assumed_metres else ""),
        }


@dataclass
class Surface:
    """Terrain height in a frame: ``height(x, y)`` (NaN = unknown) and its bounds.

    ``min_height``/``max_height`` bound the heights (they limit the ray march); ``step`` is
    the march step, about one DEM cell.
    """

    height: HeightFn
    min_height: float
    max_height: float
    step: float

    @classmethod
    def from_dem(
        cls,
        dem: Dem,
        shift_xy: tuple[float, float] = (0.0, 0.0),
        offset_z: float = 0.0,
    ) -> Surface:
        """The DEM in a frame whose points are local - (shift_xy, 0), heights + offset_z."""
        sx, sy = float(shift_xy[0]), float(shift_xy[1])

        def height(x: F64, y: F64) -> F64:
            return dem.sample(np.asarray(x) + sx, np.asarray(y) + sy) + offset_z

        return cls(height, dem.min_height + offset_z, dem.max_height + offset_z, dem.cell_m)


@dataclass
class DemTie:
    """How a reconstruction sits relative to the DEM: ``z - dem(x, y) ~ gx (x - cx) + gy (y - cy) + offset``.

    A non-zero gradient (gx, gy) is a tilt of the reconstruction against the terrain (the
    RANSAC ground plane of hilly ground is not level); ``offset`` is the vertical offset at
    the points' centre (cx, cy).
    """

    gradient: tuple[float, float]
    offset: float
    centre: tuple[float, float]
    inliers: int
    points: int
    rms: float

    @property
    def tilt_deg(self) -> float:
        """Angle between the reconstruction's vertical and the DEM's (degrees)."""
        return float(np.degrees(np.arctan(np.hypot(*self.gradient))))


def tie_to_dem(
    dem: Dem, points_local: F64, min_coverage: float = 0.5, iterations: int = 5
) -> DemTie:
    """Robust plane fit of the height residuals ``z - dem(x, y)`` of 3D points (local frame).

    Iteratively reweighted: least squares on the points within 3 robust sigmas (MAD) of the
    current fit (at least 1 m), so roofs, trees and mismatched points drop out. Raises
    :class:`InputError` when the DEM covers less than ``min_coverage`` of the points (it does
    not cover the photos) or no points are given.
    """
    pts = np.asarray(points_local, float).reshape(-1, 3)
    if len(pts) == 0:
        raise InputError("no 3D points to tie the DEM to the reconstruction")
    h = dem.sample(pts[:, 0], pts[:, 1])
    ok = np.isfinite(h)
    if ok.mean() < min_coverage:
        raise InputError(
            f"DEM {dem.path} covers only {100 * ok.mean():.0f} % of the area the photos see "
            f"(need >= {100 * min_coverage:.0f} %): wrong file, wrong CRS, or too small an extent"
        )
    p, r = pts[ok], pts[ok, 2] - h[ok]
    cx, cy = float(np.median(p[:, 0])), float(np.median(p[:, 1]))
    a = np.column_stack([p[:, 0] - cx, p[:, 1] - cy, np.ones(len(p))])
    coef = np.array([0.0, 0.0, float(np.median(r))])
    keep = np.ones(len(p), bool)
    for _ in range(iterations):
        res = r - a @ coef
        mad = float(np.median(np.abs(res - np.median(res))))
        keep = np.abs(res) <= max(3.0 * 1.4826 * mad, 1.0)
        if keep.sum() < 3:
            break
        coef = np.linalg.lstsq(a[keep], r[keep], rcond=None)[0]
    rms = float(np.sqrt(np.mean((r[keep] - a[keep] @ coef) ** 2))) if keep.any() else float("nan")
    return DemTie(
        (float(coef[0]), float(coef[1])),
        float(coef[2]),
        (cx, cy),
        int(keep.sum()),
        int(ok.sum()),
        rms,
    )


def raycast(
    surface: Surface,
    origins: F64,
    directions: F64,
    max_range: float,
    chunk: int = 2_000_000,
) -> tuple[F64, NDArray[np.bool_]]:
    """First intersection of each ray with the surface: (points (N, 3), hit (N,)).

    March from where the ray is below the surface's highest point to where it is below its
    lowest (or ``max_range``) in steps of at most ``surface.step``; the first sample pair
    going from above to below the ground is bisected to 1e-6 of a step. No hit when the ray
    never goes down far enough, reaches ``max_range`` first, or meets unknown height (NaN:
    outside the DEM or nodata) before the crossing. Points of rays that miss are NaN.
    """
    o = np.asarray(origins, float).reshape(-1, 3)
    d = np.asarray(directions, float).reshape(-1, 3)
    o = np.broadcast_to(o, d.shape) if len(o) == 1 else o
    norm = np.linalg.norm(d, axis=1, keepdims=True)
    d = np.divide(d, norm, out=np.zeros_like(d), where=norm > 0)
    n = len(d)
    out = np.full((n, 3), np.nan)
    hit = np.zeros(n, bool)
    dz = d[:, 2]
    z0 = o[:, 2]
    # A ray can only cross the ground while its height is within [min, max] of the surface.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_top = np.where(dz < 0, (z0 - surface.max_height) / -dz, 0.0)
        t_bottom = np.where(dz < 0, (z0 - surface.min_height) / -dz, max_range)
    t0 = np.clip(np.nan_to_num(t_top, nan=0.0), 0.0, max_range)
    t1 = np.clip(np.nan_to_num(t_bottom, nan=max_range) + surface.step, 0.0, max_range)
    # Rays going up (or level) can still hit terrain above the camera; keep them if any is.
    todo = np.flatnonzero((t1 > t0) & ((dz < 0) | (z0 <= surface.max_height)) & (norm[:, 0] > 0))
    if len(todo) == 0:
        return out, hit
    step = max(float(surface.step), 1e-6)
    spans = t1[todo] - t0[todo]
    m = int(np.clip(np.ceil(spans.max() / step) + 1, 2, 100_000))
    per = max(1, chunk // m)
    k = np.arange(m, dtype=float)
    for start in range(0, len(todo), per):
        idx = todo[start : start + per]
        ts = t0[idx, None] + np.minimum(k[None, :] * step, spans[start : start + per, None])
        px = o[idx, 0, None] + ts * d[idx, 0, None]
        py = o[idx, 1, None] + ts * d[idx, 1, None]
        f = o[idx, 2, None] + ts * d[idx, 2, None] - surface.height(px, py)
        below = f <= 0
        known = np.isfinite(f)
        # First sample at or below the ground, and the first unknown sample, per ray.
        first_below = np.where(below.any(axis=1), below.argmax(axis=1), m)
        first_unknown = np.where((~known).any(axis=1), (~known).argmax(axis=1), m)
        ok = (first_below < m) & (first_below < first_unknown)
        if not ok.any():
            continue
        rays = idx[ok]
        j = first_below[ok]
        hi = ts[ok, j]
        lo = np.where(j > 0, ts[ok, np.maximum(j - 1, 0)], hi)
        # Bisection keeps [lo, hi] bracketing the crossing (f(lo) > 0 >= f(hi)).
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            p = o[rays] + mid[:, None] * d[rays]
            fm = p[:, 2] - surface.height(p[:, 0], p[:, 1])
            down = ~(fm > 0)  # NaN counts as below: shrink toward the known side.
            hi = np.where(down, mid, hi)
            lo = np.where(down, lo, mid)
            if float(np.max(hi - lo, initial=0.0)) < 1e-6 * step:
                break
        out[rays] = o[rays] + hi[:, None] * d[rays]
        hit[rays] = True
    return out, hit


def project_pixels(
    camera: CameraModel, surface: Surface, pixels: Any, max_range: float
) -> tuple[F64, NDArray[np.bool_]]:
    """Ground points (N, 3) of pixels (N, 2) by ray casting, and which rays hit."""
    origin, dirs = camera.rays(pixels)
    return raycast(surface, origin[None, :], dirs, max_range)
