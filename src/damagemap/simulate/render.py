"""Exact rendering of the procedural ground through a true camera, plus its truth.

For every output pixel (sampled at its centre, ``(i + 0.5, j + 0.5)``), the pixel is
undistorted, its ray is intersected with the ground (the plane ``z = ground``, or the DEM by
fixed-point iteration) and the texture is sampled there. To keep far, strongly compressed
ground from aliasing (which looks unreal and gives SIFT spurious features), the texture is
sampled from a mip pyramid, blending the two levels around the pixel's ground-sample distance
(trilinear filtering). The truth mask samples the flood field at the same ground points, so
photo, mask and footprint agree by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import shapely
from numpy.typing import NDArray

from damagemap.simulate.camera import Camera
from damagemap.simulate.ground import Ground, value_noise, water_opacity

F64 = NDArray[np.float64]
#: Colour of distant haze and of the sky at the horizon.
HAZE_RGB = (202, 209, 216)


@dataclass(frozen=True)
class RenderOptions:
    """Photographic effects and truth limits of one render."""

    #: Ground farther than this (horizontal distance from the camera, metres) is left out of
    #: the mask and the footprint: near-horizon ground is hazy and unusable for mapping.
    max_range_m: float = 5000.0
    #: Meteorological visibility for the haze (metres); 0 = no haze.
    visibility_m: float = 15000.0
    #: Mip levels are chosen from max(minor GSD, major GSD / anisotropy): 1 = blur to the
    #: coarsest axis (no aliasing), larger values keep more detail across the range direction.
    anisotropy: float = 1.6
    #: Contrast of the sub-texel ground grain added in close views (0 = none).
    detail: float = 0.12
    #: Photographic effects (applied by :func:`finish_photo`).
    exposure_jitter: float = 0.08
    noise_sigma: float = 2.0
    blur_sigma_max: float = 0.6
    vignetting: float = 0.2


@dataclass
class Render:
    """A rendered photo before JPEG encoding, with its truth."""

    #: (H, W, 3) float32 RGB in 0..255 before photographic effects.
    image: NDArray[np.float32]
    #: (H, W) uint8, 255 where the pixel shows flooded ground within ``max_range_m``.
    mask: NDArray[np.uint8]
    #: (H, W) bool, pixel shows ground within ``max_range_m`` (the footprint in pixels).
    ground: NDArray[np.bool_]
    #: True ground footprint (local frame), below the horizon and within ``max_range_m``.
    footprint: shapely.Geometry
    #: The frame shows sky (its top crosses the horizon).
    horizon: bool


def pixel_centres(camera: Camera) -> tuple[F64, F64]:
    u = np.arange(camera.width, dtype=np.float64) + 0.5
    v = np.arange(camera.height, dtype=np.float64) + 0.5
    uu, vv = np.meshgrid(u, v)
    return uu, vv


def intersect_ground(
    camera: Camera, ground: Ground, rays: F64, iterations: int = 12
) -> tuple[F64, F64, F64, NDArray[np.bool_]]:
    """Ground points (X, Y, ray parameter t) of world rays (..., 3), and the 'hits' mask.

    Flat ground: exact. DEM: fixed-point iteration on the height under the current hit,
    which converges for gentle relief (slope x cot(depression) < 1).
    """
    dz = rays[..., 2]
    hits = dz < -1e-9
    cz = float(camera.C[2])
    safe_dz = np.where(hits, dz, -1.0)
    t = (cz - ground.ground_elevation_m) / -safe_dz
    if ground.dem is not None:
        for _ in range(iterations):
            x = camera.C[0] + t * rays[..., 0]
            y = camera.C[1] + t * rays[..., 1]
            t = (cz - ground.height_at(x, y)) / -safe_dz
    t = np.where(hits, t, 0.0)
    x = camera.C[0] + t * rays[..., 0]
    y = camera.C[1] + t * rays[..., 1]
    return x, y, t, hits & (t > 0)


def _sample_pyramid(
    pyr: list[NDArray[np.uint8]],
    col0: F64,
    row0: F64,
    level: NDArray[np.float32],
    weight: NDArray[np.float32] | None,
) -> NDArray[np.float32]:
    """Trilinear lookup in one pyramid at texel coordinates (col0, row0) of level 0."""
    out = np.zeros(col0.shape + (3,), np.float32)
    level = np.clip(level, 0, len(pyr) - 1)
    active = level if weight is None else level[weight > 0]
    if active.size == 0:
        return out
    for lvl in range(int(np.floor(active.min())), int(np.ceil(active.max())) + 1):
        wgt = np.clip(1.0 - np.abs(level - lvl), 0.0, 1.0)
        if weight is not None:
            wgt = wgt * weight
        rows = np.flatnonzero((wgt > 0).any(axis=1))
        if len(rows) == 0:
            continue
        # Oblique views use each mip level in a band of rows: sample only that band.
        band = slice(int(rows[0]), int(rows[-1]) + 1)
        s = 2.0**lvl
        mx = (col0[band] / s - 0.5).astype(np.float32)
        my = (row0[band] / s - 0.5).astype(np.float32)
        sampled = cv2.remap(pyr[lvl], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        out[band] += sampled.astype(np.float32) * wgt[band][..., None]
    return out


def sample_texture(
    ground: Ground, x: F64, y: F64, level: NDArray[np.float32]
) -> NDArray[np.float32]:
    """Trilinear mip sampling of the texture at local points with fractional mip ``level``
    (in coarse texels). Where the view is finer than a coarse texel and the fine raster covers
    the point, the fine raster is used, blended in over half a mip level."""
    coarse_col = (x - ground.x0) / ground.res
    coarse_row = (ground.y1 - y) / ground.res
    fine = ground.fine
    if fine is None:
        return _sample_pyramid(ground.pyramid(), coarse_col, coarse_row, level, None)
    ratio = math.log2(ground.res / fine.res)
    fcol = (x - fine.x0) / fine.res
    frow = (fine.y1 - y) / fine.res
    fh, fw = fine.texture.shape[:2]
    # Fade out over 16 texels at the window edge so the switch does not show as a seam.
    edge = np.minimum(np.minimum(fcol, fw - fcol), np.minimum(frow, fh - frow))
    wf = (np.clip(-2.0 * level, 0.0, 1.0) * np.clip(edge / 16.0, 0.0, 1.0)).astype(np.float32)
    out = _sample_pyramid(fine.pyramid(), fcol, frow, (level + ratio).astype(np.float32), wf)
    wc = (1.0 - wf).astype(np.float32)
    out += _sample_pyramid(ground.pyramid(), coarse_col, coarse_row, level, wc)
    return out


def sample_detail(
    ground: Ground, x: F64, y: F64, level: NDArray[np.float32]
) -> NDArray[np.float32]:
    """Zero-mean sub-texel grain at local points, faded out where the texture is enough.

    ``level`` is the unclipped mip level of the finest raster (negative = the camera sees
    finer than its texel). Each detail tile is mip-sampled at its own level, so it never aliases either.
    """
    out = np.zeros(x.shape, np.float32)
    fade = np.clip(np.float32(0.5) - level, 0.0, 1.0)  # Full below level -0.5, none above 0.5.
    rows = np.flatnonzero((fade > 0).any(axis=1))
    if len(rows) == 0:
        return out
    # Only the band of rows that needs detail (near ground is at the bottom of oblique views).
    band = slice(int(rows[0]), int(rows[-1]) + 1)
    xs = (x[band] - ground.x0).astype(np.float32)
    ys = (ground.y1 - y[band]).astype(np.float32)
    lvl_b = level[band]
    acc = np.zeros(xs.shape, np.float32)
    for texel, levels in ground.detail_tiles():
        dl = np.clip(lvl_b + np.float32(math.log2(ground.finest_res / texel)), 0, len(levels) - 1)
        for li in range(int(np.floor(dl.min())), int(np.ceil(dl.max())) + 1):
            wgt = np.clip(np.float32(1.0) - np.abs(dl - np.float32(li)), 0.0, 1.0)
            inv = np.float32(1.0 / (texel * 2.0**li))
            size = np.float32(levels[li].shape[0])
            # Wrapped into the tile first: OpenCV's wrap of far-out coordinates is slower.
            mx = np.mod(xs * inv - np.float32(0.5), size)
            my = np.mod(ys * inv - np.float32(0.5), size)
            val = cv2.remap(levels[li], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            acc += val * wgt
    out[band] = acc * fade[band] * np.float32(0.5)
    return out


def mip_level(x: F64, y: F64, res: float, anisotropy: float) -> NDArray[np.float32]:
    """Per-pixel mip level from the Jacobian of the pixel -> ground map (singular values)."""
    a, b = np.gradient(x, axis=1), np.gradient(x, axis=0)
    c, d = np.gradient(y, axis=1), np.gradient(y, axis=0)
    tr = a * a + b * b + c * c + d * d
    det = np.abs(a * d - b * c)
    major = np.sqrt(
        np.maximum(0.5 * (tr + np.sqrt(np.maximum(tr * tr - 4 * det * det, 0.0))), 1e-12)
    )
    minor = det / major
    gsd = np.maximum(minor, major / anisotropy)
    with np.errstate(divide="ignore", invalid="ignore"):
        lvl = np.log2(np.maximum(gsd, 1e-9) / res)
    return np.nan_to_num(lvl, nan=20.0, posinf=20.0).astype(np.float32)


def sky(camera: Camera, rays: F64, rng: np.random.Generator) -> NDArray[np.float32]:
    """Sky colour: a zenith-to-horizon gradient with soft clouds (image-space noise)."""
    norm = np.linalg.norm(rays, axis=-1)
    elev = np.degrees(np.arcsin(np.clip(rays[..., 2] / norm, -1, 1)))
    s = np.sqrt(np.clip(elev / 35.0, 0, 1))[..., None]
    horizon_c = np.array(HAZE_RGB, np.float32)  # The haze meets the sky without a seam.
    zenith_c = np.array([105, 145, 200], np.float32)
    col = horizon_c * (1 - s) + zenith_c * s
    shape = rays.shape[:2]
    # Fractal cumulus: octaves down to a few pixels, so cloud edges are ragged, not blobs;
    # shaded underneath (lower rows of a cloud are greyer).
    cloud = np.zeros(shape, np.float32)
    for i, frac in enumerate((1 / 5, 1 / 12, 1 / 30, 1 / 80)):
        cloud += 0.55**i * value_noise(rng, shape, max(2.0, camera.width * frac))
    cover = np.clip((cloud - 0.55) * 1.6, 0, 1)[..., None] * np.clip(elev / 3.0, 0, 1)[..., None]
    lit = np.clip(0.85 + 0.25 * np.clip(elev / 20.0, 0, 1), 0, 1)[..., None]
    return (col * (1 - cover) + np.array([238, 239, 241], np.float32) * lit * cover).astype(
        np.float32
    )


def render(
    camera: Camera, ground: Ground, options: RenderOptions, rng: np.random.Generator
) -> Render:
    """Render one photo (no photographic effects yet) with its mask and footprint."""
    uu, vv = pixel_centres(camera)
    rays = camera.pixel_rays(uu, vv)
    del uu, vv
    x, y, t, hits = intersect_ground(camera, ground, rays)
    rng_h = np.hypot(x - camera.C[0], y - camera.C[1])
    # Far hits near the horizon: cap the distance so texture lookups stay finite; they are
    # fully hazed and outside the truth anyway.
    cap = 60000.0
    far = rng_h > cap
    if far.any():
        scale = np.where(far, cap / np.maximum(rng_h, 1e-9), 1.0)
        x = camera.C[0] + (x - camera.C[0]) * scale
        y = camera.C[1] + (y - camera.C[1]) * scale
    level = mip_level(x, y, ground.res, options.anisotropy)
    img = sample_texture(ground, x, y, level)
    # The detail tiles are finer than the finest raster: their fade uses its level.
    level_fine = (level + math.log2(ground.res / ground.finest_res)).astype(np.float32)
    fv = ground.flood_value(x, y)
    water = water_opacity(fv) * hits
    if options.detail > 0:
        # Water is smoother than land: keep only a quarter of the grain where it is opaque.
        grain = sample_detail(ground, x, y, level_fine) * (1.0 - 0.75 * water)
        img *= (1.0 + options.detail * grain)[..., None]
    if water.any():
        # Fresnel reflection of the sky on the water surface: grazing views see more sky.
        cos_i = np.clip(-rays[..., 2] / np.linalg.norm(rays, axis=-1), 0.0, 1.0)
        refl = (0.02 + 0.98 * (1.0 - cos_i) ** 5).astype(np.float32) * water * np.float32(0.8)
        img += (np.array([200, 208, 216], np.float32) - img) * refl[..., None]
    # Aerial perspective: haze grows with the slant distance.
    if options.visibility_m > 0:
        slant = t * np.linalg.norm(rays, axis=-1)
        hz = (1.0 - np.exp(-slant / options.visibility_m * 3.0)).astype(np.float32)[..., None]
        img = img * (1 - hz) + np.array(HAZE_RGB, np.float32) * hz
    horizon = not bool(hits.all())
    if horizon:
        img = np.where(hits[..., None], img, sky(camera, rays, rng))
    within = hits & (rng_h <= options.max_range_m)
    mask = (within & (fv > 0.0)).astype(np.uint8) * 255
    footprint = camera_footprint(camera, ground, options.max_range_m)
    return Render(
        image=img.astype(np.float32), mask=mask, ground=within, footprint=footprint, horizon=horizon
    )


def finish_photo(
    image: NDArray[np.float32], options: RenderOptions, rng: np.random.Generator
) -> NDArray[np.uint8]:
    """Camera effects: exposure change, vignetting, slight defocus blur and sensor noise."""
    h, w = image.shape[:2]
    img = image * float(1.0 + rng.uniform(-options.exposure_jitter, options.exposure_jitter))
    if options.vignetting > 0:
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        img *= (1.0 - options.vignetting * r2)[..., None]
    sigma = float(rng.uniform(0.0, options.blur_sigma_max))
    if sigma > 0.05:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), sigma), dtype=np.float32)
    if options.noise_sigma > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(
            options.noise_sigma
        )
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------
# footprints


def _clip_halfplane(poly: F64, a: F64, limit: float) -> F64:
    """Sutherland-Hodgman: keep the part of polygon ``poly`` (N, 2) where a.(u, v, 1) <= limit."""
    if len(poly) == 0:
        return poly
    vals = poly @ a[:2] + a[2] - limit
    out: list[F64] = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        vp, vq = vals[i], vals[(i + 1) % n]
        if vp <= 0:
            out.append(p)
        if (vp <= 0) != (vq <= 0):
            s = vp / (vp - vq)
            out.append(p + s * (q - p))
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _densify(poly: F64, step_px: float) -> F64:
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        k = max(1, int(math.ceil(np.linalg.norm(q - p) / step_px)))
        out.append(p + np.linspace(0, 1, k, endpoint=False)[:, None] * (q - p))
    return np.vstack(out)


def camera_footprint(camera: Camera, ground: Ground, max_range_m: float) -> shapely.Geometry:
    """The true footprint: ground seen by the full frame, below the horizon, within range.

    The frame border (densified, undistorted) is clipped in the image to a line below the
    horizon beyond which every ray lands farther than 2 x ``max_range_m``; the rest maps to the
    ground and is intersected with the disk of radius ``max_range_m`` around the nadir.
    """
    w, h = camera.width, camera.height
    step = max(w, h) / 64.0
    border = _densify(np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]), step)
    uu, vv = camera.undistort_pixels(border[:, 0], border[:, 1])
    poly = np.column_stack([uu, vv])
    # Ray z-component of an undistorted pixel is linear: dz = a . (u, v, 1).
    a = (camera.R.T @ np.linalg.inv(camera.K))[2]
    xn = (poly - [camera.cx, camera.cy]) / camera.f
    dmax = float(np.sqrt(1.0 + (xn**2).sum(axis=1)).max())
    relief = float(np.abs(ground.dem).max()) if ground.dem is not None else 0.0
    height = float(camera.C[2]) - ground.ground_elevation_m - relief
    if height <= 0:
        return shapely.Polygon()
    kappa = height * dmax / (2.0 * max_range_m)
    clipped = _clip_halfplane(poly, a, -kappa)
    if len(clipped) < 3:
        return shapely.Polygon()
    clipped = _densify(clipped, step)
    rays = (
        camera.R.T
        @ np.column_stack([(clipped - [camera.cx, camera.cy]) / camera.f, np.ones(len(clipped))]).T
    ).T
    x, y, _t, hits = intersect_ground(camera, ground, rays)
    if not hits.all():
        return shapely.Polygon()
    fp = shapely.make_valid(shapely.Polygon(np.column_stack([x, y])))
    disk = shapely.Point(float(camera.C[0]), float(camera.C[1])).buffer(max_range_m, quad_segs=64)
    out = shapely.intersection(fp, disk)
    polys = [g for g in getattr(out, "geoms", [out]) if g.geom_type == "Polygon" and g.area > 0]
    if not polys:
        return shapely.Polygon()
    return polys[0] if len(polys) == 1 else shapely.MultiPolygon(polys)
