"""Simulated flights: plan a handheld oblique photo flight, render it, write photos and truth.

:func:`simulate_flight` is the entry point; :class:`damagemap.config.FlightSpec` holds every
parameter with documented defaults (a fixed-wing line at 450 m above ground, 24 photos of
1500 x 1000 px through a 35 mm lens on a 36 mm sensor, looking out of the right window 30-60
deg off nadir).
"""

from __future__ import annotations

import math
import os
import time as _time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import shapely

from damagemap.config import FlightSpec, from_fields
from damagemap.errors import ConfigError
from damagemap.geo import LocalFrame, feature, utm_epsg, write_geojson
from damagemap.progress import log, track
from damagemap.simulate.camera import Camera, look_rotation
from damagemap.simulate.exif import build_exif, insert_exif
from damagemap.simulate.ground import Ground, GroundSpec, generate_ground
from damagemap.simulate.render import RenderOptions, camera_footprint, finish_photo, render
from damagemap.simulate.truth import CONVENTIONS, TrueCamera
from damagemap.workdir import write_bytes_atomic, write_json_atomic


def render_options(spec: FlightSpec) -> RenderOptions:
    """The render's photographic effects and truth limits of the flight's photos: the spec's
    fields of the same names (max_range_m, visibility_m, exposure_jitter, noise_sigma,
    blur_sigma_max); the others are the renderer's."""
    return from_fields(RenderOptions, spec)


@dataclass
class PlannedPhoto:
    """One planned exposure: name, time, true camera and the noisy GPS fix."""

    name: str
    time: datetime
    camera: Camera
    tilt_deg: float
    azimuth_deg: float
    roll_deg: float
    line: int
    gps_local: np.ndarray
    #: Which sortie flew it (0-based); ``line`` counts lines over all sorties.
    sortie: int = 0


@dataclass
class SimulatedFlight:
    """A written simulated flight: paths, and the truth in memory (local UTM frame)."""

    root: Path
    spec: FlightSpec
    frame: LocalFrame
    images: list[Path]
    cameras: list[TrueCamera]
    #: Local-frame geometries: per-image footprint, flood extent, boundary, standing water.
    footprints: dict[str, shapely.Geometry]
    flood: shapely.Geometry
    boundary: shapely.Geometry
    standing_water: shapely.Geometry
    ground: Ground | None = field(default=None, repr=False)
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def truth_dir(self) -> Path:
        return self.root / "truth"

    @property
    def masks_dir(self) -> Path:
        return self.truth_dir / "masks"

    @property
    def cameras_json(self) -> Path:
        return self.truth_dir / "cameras.json"

    @property
    def footprints_geojson(self) -> Path:
        return self.truth_dir / "footprints.geojson"

    @property
    def flood_geojson(self) -> Path:
        return self.truth_dir / "flood.geojson"

    @property
    def boundary_geojson(self) -> Path:
        return self.truth_dir / "boundary.geojson"

    def mask_path(self, image: str) -> Path:
        return self.masks_dir / f"{Path(image).stem}.png"

    @property
    def ground_elevation_m(self) -> float:
        return self.spec.ground_elevation_m


# ---------------------------------------------------------------------------------------
# planning


def _smooth_walk(rng: np.random.Generator, n: int, sigma: float, corr: float = 0.85) -> np.ndarray:
    """AR(1) sequence with stationary standard deviation ``sigma`` (smooth handheld drift)."""
    out = np.zeros(n)
    if n == 0 or sigma <= 0:
        return out
    out[0] = rng.normal(0, sigma)
    innov = sigma * math.sqrt(1 - corr * corr)
    for i in range(1, n):
        out[i] = corr * out[i - 1] + rng.normal(0, innov)
    return out


def auto_spacing(spec: FlightSpec) -> float:
    """Photo spacing giving ``spec.overlap`` at the near (bottom) edge of a mean-tilt frame."""
    if spec.spacing_m is not None:
        return spec.spacing_m
    half_v = math.atan(spec.image_height / 2 / spec.focal_px)
    tilt = math.radians(0.5 * (spec.tilt_min_deg + spec.tilt_max_deg))
    beta = max(tilt - half_v, 0.0)
    slant = spec.agl_m / math.cos(beta)
    width = slant * math.cos(half_v) * spec.width / spec.focal_px
    return max((1.0 - spec.overlap) * width, 1.0)


def _photos_per_line(spec: FlightSpec) -> list[int]:
    """Photos on each line over all sorties: the images split evenly, the first lines one more."""
    n_lines = spec.lines * spec.sorties
    return [
        spec.images // n_lines + (1 if i < spec.images % n_lines else 0) for i in range(n_lines)
    ]


def _line_track(
    rng: np.random.Generator,
    spec: FlightSpec,
    origin: tuple[float, float],
    spacing: float,
    line: int,
    n: int,
) -> tuple[float, np.ndarray, np.ndarray, list[np.ndarray]]:
    """Heading, photo gaps, heading wander and camera positions (x, y) of one line.

    Line j of sortie k: sorties repeat the pattern, turned and shifted (sortie 0 and a
    single-sortie flight are the same as before sorties existed).
    """
    sortie, j = divmod(line, spec.lines)
    side = 1.0 if spec.side == "right" else -1.0
    base = spec.heading_deg + sortie * spec.sortie_heading_step_deg
    h0 = math.radians(base)
    look0 = np.array([math.sin(h0 + side * math.pi / 2), math.cos(h0 + side * math.pi / 2)])
    heading = base + (180.0 if j % 2 else 0.0)
    hr = math.radians(heading)
    d = np.array([math.sin(hr), math.cos(hr)])
    gaps = spacing * rng.uniform(1 - spec.spacing_jitter, 1 + spec.spacing_jitter, max(n - 1, 0))
    s = np.concatenate([[0.0], np.cumsum(gaps)])
    s -= s[-1] / 2  # Centre each line on the site.
    centre = np.array(origin) + look0 * (
        spec.line_spacing_m * (j - (spec.lines - 1) / 2)
        + spec.sortie_offset_m * (sortie - (spec.sorties - 1) / 2)
    )
    wander = np.clip(np.cumsum(rng.normal(0, spec.heading_wander_deg, n)), -6, 6)
    # Integrate the wandering heading so the track bends gently, anchored at the first photo.
    pos = [centre + s[0] * d]
    for i in range(1, n):
        hi = math.radians(heading + wander[i])
        pos.append(pos[-1] + (s[i] - s[i - 1]) * np.array([math.sin(hi), math.cos(hi)]))
    return heading, gaps, wander, pos


def _line_attitudes(
    rng: np.random.Generator, spec: FlightSpec, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Heights above ground, tilts, yaw and roll jitters of one line's n photos."""
    agl = spec.agl_m + _smooth_walk(rng, n, spec.agl_jitter_m)
    # Tilt drifts smoothly (a photographer sweeps slowly), so neighbours see similar ground.
    mid = 0.5 * (spec.tilt_min_deg + spec.tilt_max_deg)
    amp = 0.5 * (spec.tilt_max_deg - spec.tilt_min_deg)
    period = rng.uniform(8, 16)
    tilts = (
        mid
        + amp * np.sin(2 * np.pi * np.arange(n) / period + rng.uniform(0, 2 * np.pi))
        + rng.normal(0, 2.0, n)
    )
    tilts = np.clip(tilts, spec.tilt_min_deg, spec.tilt_max_deg)
    yaw = _smooth_walk(rng, n, spec.yaw_jitter_deg, 0.5)
    roll = _smooth_walk(rng, n, spec.roll_jitter_deg, 0.5)
    return agl, tilts, yaw, roll


def _plan_line(
    rng: np.random.Generator,
    spec: FlightSpec,
    origin: tuple[float, float],
    spacing: float,
    line: int,
    n: int,
    t: datetime,
    photos: list[PlannedPhoto],
) -> datetime:
    """Append one line's n photos to ``photos``; returns the time of its last photo."""
    h, w, f = spec.image_height, spec.width, spec.focal_px
    side = 1.0 if spec.side == "right" else -1.0
    sortie = line // spec.lines
    heading, gaps, wander, pos = _line_track(rng, spec, origin, spacing, line, n)
    agl, tilts, yaw, roll = _line_attitudes(rng, spec, n)
    for i in range(n):
        tilt = float(tilts[i])
        if rng.random() < spec.horizon_fraction:
            # Horizon at 15-35 % of the frame height from the top (before roll).
            rho = rng.uniform(0.15, 0.35)
            tilt = 90.0 - math.degrees(math.atan((0.5 - rho) * h / f))
        azimuth = (heading + wander[i] + side * 90.0 + yaw[i]) % 360.0
        R = look_rotation(azimuth, tilt, float(roll[i]))
        C = np.array([pos[i][0], pos[i][1], spec.ground_elevation_m + agl[i]])
        cam = Camera(
            width=w, height=h, f=f, cx=w / 2.0, cy=h / 2.0, R=R, C=C, k1=spec.k1, k2=spec.k2
        )
        gps = C + np.array(
            [
                rng.normal(0, spec.gps_sigma_h_m),
                rng.normal(0, spec.gps_sigma_h_m),
                rng.normal(0, spec.gps_sigma_v_m),
            ]
        )
        if i > 0:
            t += timedelta(seconds=float(gaps[i - 1] / spec.speed_mps))
        photos.append(
            PlannedPhoto(
                name=f"{spec.image_prefix}{len(photos) + 1:04d}.jpg",
                # Cameras store capture times to 1/100 s (SubSecTimeOriginal).
                time=t.replace(microsecond=(t.microsecond // 10000) * 10000),
                camera=cam,
                tilt_deg=tilt,
                azimuth_deg=azimuth,
                roll_deg=float(roll[i]),
                line=line,
                gps_local=gps,
                sortie=sortie,
            )
        )
    return t


def plan_flight(spec: FlightSpec, frame: LocalFrame) -> list[PlannedPhoto]:
    """Deterministic positions, attitudes, times and GPS fixes of every photo."""
    # One generator for the whole plan: the lines draw from it in flight order.
    rng = np.random.default_rng([spec.seed, 0xF11])
    ox, oy = (float(v) for v in frame.to_local(spec.lon, spec.lat))
    spacing = auto_spacing(spec)
    t = datetime.fromisoformat(spec.start_time)
    photos: list[PlannedPhoto] = []
    for line, n in enumerate(_photos_per_line(spec)):
        t = _plan_line(rng, spec, (ox, oy), spacing, line, n, t, photos)
        # Turn onto the next line a few minutes later, or fly the next sortie hours later.
        last_of_sortie = line % spec.lines == spec.lines - 1
        t += timedelta(seconds=spec.sortie_gap_s if last_of_sortie else 150.0)
    return photos


@dataclass
class _Rendered:
    """What a render thread hands back: encoded files and the truth numbers."""

    jpg: bytes
    png: bytes
    footprint: shapely.Geometry
    horizon: bool
    ground_share: float
    flooded_share: float


def _write_photo(
    root: Path,
    truth_dir: Path,
    p: PlannedPhoto,
    rd: _Rendered,
    spec: FlightSpec,
    gps: tuple[float, float, float],
) -> None:
    """The JPEG with its EXIF (noisy GPS fix) and the truth mask, each written atomically."""
    exif = build_exif(
        lat=gps[0],
        lon=gps[1],
        alt=gps[2],
        time=p.time,
        focal_mm=spec.focal_mm,
        sensor_width_mm=spec.sensor_width_mm,
        sensor_height_mm=spec.sensor_height_mm,
        width=spec.width,
        height=spec.image_height,
        make=spec.make,
        model=spec.model,
    )
    write_bytes_atomic(root / "images" / p.name, insert_exif(rd.jpg, exif))
    write_bytes_atomic(truth_dir / "masks" / f"{Path(p.name).stem}.png", rd.png)


def _remove_stale(root: Path, truth_dir: Path, prefix: str, names: set[str]) -> None:
    """Photos and masks of an earlier, longer flight in the same folder would be mistaken for
    part of this one: remove the simulator's own files that this flight did not write."""
    stems = {Path(n).stem for n in names}
    for path in sorted((root / "images").glob(f"{prefix}*.jpg")):
        if path.name not in names:
            log.info("simulate: removing %s (not part of this flight)", path)
            path.unlink()
    for path in sorted((truth_dir / "masks").glob(f"{prefix}*.png")):
        if path.stem not in stems:
            path.unlink()


def _river_hint(spec: FlightSpec, frame: LocalFrame) -> tuple[tuple[float, float], float]:
    """The river crosses the flight where the mean-tilt views look, so that the photos range
    from dry to mostly flooded (the flood spreads from the river)."""
    rng = np.random.default_rng([spec.seed, 0x21E])
    ox, oy = (float(v) for v in frame.to_local(spec.lon, spec.lat))
    side = 1.0 if spec.side == "right" else -1.0
    look = math.radians(spec.heading_deg + side * 90.0)
    tilt = math.radians(0.5 * (spec.tilt_min_deg + spec.tilt_max_deg))
    dist = (
        spec.agl_m * math.tan(tilt) * rng.uniform(0.9, 1.6)
        + spec.line_spacing_m * (spec.lines - 1) / 2
    )
    point = (ox + dist * math.sin(look), oy + dist * math.cos(look))
    # Crossing the line at an angle: photos at one end see much flood, at the other end little.
    return point, spec.heading_deg + rng.choice([-1.0, 1.0]) * rng.uniform(35.0, 60.0)


def _track_area(photos: list[PlannedPhoto], buffer_m: float) -> shapely.Geometry:
    """The ground under the flight track (each line through its true camera centres),
    buffered by ``buffer_m``: an oblique camera never sees it, but the GPS points lie there."""
    if buffer_m <= 0:
        return shapely.Polygon()
    by_line: dict[int, list[tuple[float, float]]] = {}
    for p in photos:
        by_line.setdefault(p.line, []).append((float(p.camera.C[0]), float(p.camera.C[1])))
    parts = [
        shapely.LineString(pts) if len(pts) > 1 else shapely.Point(pts[0])
        for _, pts in sorted(by_line.items())
    ]
    return shapely.union_all(parts).buffer(buffer_m, quad_segs=8)


def _flat_ground(spec: FlightSpec) -> Ground:
    """A texture-less flat ground, for footprints before the landscape exists."""
    return Ground(
        x0=0.0,
        y1=0.0,
        res=1.0,
        texture=np.zeros((1, 1, 3), np.uint8),
        flood_field=np.zeros((1, 1), np.float32),
        flood_res=1.0,
        ground_elevation_m=spec.ground_elevation_m,
    )


# ---------------------------------------------------------------------------------------
# the whole flight


def _boundary(spec: FlightSpec, photos: list[PlannedPhoto]) -> shapely.Geometry:
    """The simulated area: what the photos see of flat ground, padded (more with relief),
    plus the ground under the track."""
    flat = _flat_ground(spec)
    fps = [camera_footprint(p.camera, flat, spec.max_range_m) for p in photos]
    seen = shapely.union_all([g for g in fps if not g.is_empty])
    if seen.is_empty:
        raise ConfigError("no photo sees the ground: lower the tilt or the horizon fraction")
    pad = 60.0 + 3.0 * spec.dem_relief_m
    return shapely.make_valid(
        shapely.union(seen.buffer(pad, quad_segs=8), _track_area(photos, spec.track_buffer_m))
    )


def _make_ground(
    spec: FlightSpec,
    frame: LocalFrame,
    photos: list[PlannedPhoto],
    boundary: shapely.Geometry,
    workers: int | None,
) -> Ground:
    """The landscape over the boundary (and a margin), with a finer raster near the track."""
    bx0, by0, bx1, by1 = boundary.bounds
    gspec = GroundSpec(
        seed=spec.seed,
        resolution_m=spec.ground_resolution_m,
        max_texels=spec.max_texels,
        flood_fraction=spec.flood_fraction,
        ground_elevation_m=spec.ground_elevation_m,
        dem_relief_m=spec.dem_relief_m,
        fine_resolution_m=spec.fine_resolution_m,
        max_fine_texels=spec.max_fine_texels,
    )
    log.info(
        "simulate: generating %.1f x %.1f km of ground", (bx1 - bx0) / 1000, (by1 - by0) / 1000
    )
    return generate_ground(
        gspec,
        (bx0 - 40, by0 - 40, bx1 + 40, by1 + 40),
        boundary,
        _river_hint(spec, frame),
        cameras=[p.camera for p in photos],
        max_range_m=spec.max_range_m,
        workers=workers,
    )


def _render_photo(
    i: int, p: PlannedPhoto, spec: FlightSpec, ground: Ground, opts: RenderOptions
) -> _Rendered:
    """Render photo i and its mask and encode both (runs in a render thread)."""
    # Each photo has its own generator, so threads do not change the result.
    prng = np.random.default_rng([spec.seed, 0x9E0, i])
    r = render(p.camera, ground, opts, prng)
    photo = finish_photo(r.image, opts, prng)
    ok, jpg = cv2.imencode(
        ".jpg",
        cv2.cvtColor(photo, cv2.COLOR_RGB2BGR),
        [cv2.IMWRITE_JPEG_QUALITY, spec.jpeg_quality],
    )
    ok2, png = cv2.imencode(".png", r.mask)
    if not (ok and ok2):
        raise RuntimeError("OpenCV failed to encode a photo or mask")
    n_ground = int(r.ground.sum())
    return _Rendered(
        jpg=jpg.tobytes(),
        png=png.tobytes(),
        footprint=r.footprint,
        horizon=r.horizon,
        ground_share=n_ground / r.ground.size,
        flooded_share=float((r.mask > 0).sum()) / max(n_ground, 1),
    )


def _true_camera(
    p: PlannedPhoto,
    rd: _Rendered,
    spec: FlightSpec,
    true_wgs84: tuple[float, float],
    gps: tuple[float, float, float],
) -> TrueCamera:
    """The truth record of one photo: true pose and intrinsics, its EXIF fix, render stats."""
    return TrueCamera(
        image=p.name,
        width=spec.width,
        height=spec.image_height,
        K=p.camera.K,
        k1=spec.k1,
        k2=spec.k2,
        R=p.camera.R,
        center_local=p.camera.C,
        center_wgs84=(true_wgs84[0], true_wgs84[1], float(p.camera.C[2])),
        exif_gps=gps,
        time=p.time.isoformat(),
        tilt_deg=p.tilt_deg,
        azimuth_deg=p.azimuth_deg,
        roll_deg=p.roll_deg,
        horizon=rd.horizon,
        focal_mm=spec.focal_mm,
        sensor_width_mm=spec.sensor_width_mm,
        extra={
            "line": p.line,
            "sortie": p.sortie,
            "agl_m": float(p.camera.C[2] - spec.ground_elevation_m),
            "gps_error_local": (p.gps_local - p.camera.C).tolist(),
            "pixel_to_ground_homography": p.camera.pixel_to_ground_homography(
                spec.ground_elevation_m
            ).tolist(),
            "ground_pixel_share": rd.ground_share,
            "flooded_share_of_ground_pixels": rd.flooded_share,
        },
    )


@dataclass
class _PhotoTruth:
    """What rendering the photos gathers for the truth files."""

    images: list[Path] = field(default_factory=list)
    cameras: list[TrueCamera] = field(default_factory=list)
    footprints: dict[str, shapely.Geometry] = field(default_factory=dict)
    fp_features: list[dict[str, Any]] = field(default_factory=list)


def _render_photos(
    root: Path,
    spec: FlightSpec,
    frame: LocalFrame,
    photos: list[PlannedPhoto],
    ground: Ground,
    workers: int | None,
) -> _PhotoTruth:
    """Render the photos in threads and write each (JPEG with EXIF, mask) in flight order."""
    opts = render_options(spec)
    truth_dir = root / "truth"
    out = _PhotoTruth()
    gps_lon, gps_lat = frame.to_wgs84(
        [p.gps_local[0] for p in photos], [p.gps_local[1] for p in photos]
    )
    true_lon, true_lat = frame.to_wgs84(
        [p.camera.C[0] for p in photos], [p.camera.C[1] for p in photos]
    )
    ground.pyramid()  # Built once here rather than lazily inside the render threads.
    if ground.fine is not None:
        ground.fine.pyramid()
    ground.detail_tiles()
    n_workers = max(1, workers if workers is not None else min(2, os.cpu_count() or 1))
    with ThreadPoolExecutor(max_workers=n_workers) as pool:
        rendered = pool.map(
            lambda i: _render_photo(i, photos[i], spec, ground, opts), range(len(photos))
        )
        for i, (p, rd) in enumerate(
            zip(photos, track(rendered, desc="simulate", total=len(photos)), strict=True)
        ):
            gps = (float(gps_lat[i]), float(gps_lon[i]), float(p.gps_local[2]))
            _write_photo(root, truth_dir, p, rd, spec, gps)
            out.images.append(root / "images" / p.name)
            fp = rd.footprint
            out.footprints[p.name] = fp
            out.cameras.append(
                _true_camera(p, rd, spec, (float(true_lat[i]), float(true_lon[i])), gps)
            )
            out.fp_features.append(
                feature(
                    frame.geometry_to_wgs84(fp) if not fp.is_empty else None,
                    {
                        "image": p.name,
                        "area_m2": float(fp.area),
                        "horizon": rd.horizon,
                        "max_range_m": spec.max_range_m,
                    },
                )
            )
    return out


def _write_area_truth(
    truth_dir: Path,
    frame: LocalFrame,
    flood: shapely.Geometry,
    boundary: shapely.Geometry,
    standing: shapely.Geometry,
) -> None:
    """flood.geojson, boundary.geojson and standing_water.geojson (WGS84)."""
    flood_area = float(flood.area)
    write_geojson(
        truth_dir / "flood.geojson",
        [
            feature(
                frame.geometry_to_wgs84(flood) if not flood.is_empty else None,
                {
                    "kind": "flood",
                    "area_m2": flood_area,
                    "fraction_of_boundary": flood_area / boundary.area,
                },
            )
        ],
    )
    write_geojson(
        truth_dir / "boundary.geojson",
        [
            feature(
                frame.geometry_to_wgs84(boundary),
                {"kind": "boundary", "area_m2": float(boundary.area)},
            )
        ],
    )
    write_geojson(
        truth_dir / "standing_water.geojson",
        [
            feature(
                frame.geometry_to_wgs84(standing) if not standing.is_empty else None,
                {"kind": "pond", "damage": False},
            )
        ],
    )


def _flight_stats(
    spec: FlightSpec, photos: list[PlannedPhoto], ground: Ground, flood_fraction: float
) -> dict[str, Any]:
    """The seed-determined numbers of the flight (no timings) for cameras.json."""
    return {
        "images": len(photos),
        "texture_resolution_m": ground.res,
        "texture_size_px": [ground.width, ground.height],
        "fine_texture_resolution_m": ground.fine.res if ground.fine is not None else None,
        "fine_texture_size_px": list(ground.fine.texture.shape[1::-1])
        if ground.fine is not None
        else None,
        "flood_fraction": flood_fraction,
        "spacing_m": auto_spacing(spec),
    }


def _write_cameras_json(
    path: Path,
    spec: FlightSpec,
    frame: LocalFrame,
    ground: Ground,
    stats: dict[str, Any],
    cameras: list[TrueCamera],
) -> None:
    """cameras.json: conventions, CRS, the spec, stats and every true camera."""
    write_json_atomic(
        path,
        {
            "conventions": CONVENTIONS,
            "epsg": frame.epsg,
            "crs": frame.crs_name,
            "ground_elevation_m": spec.ground_elevation_m,
            "dem": "dem.tif" if ground.dem is not None else None,
            "max_range_m": spec.max_range_m,
            "spec": asdict(spec),
            "stats": stats,
            "cameras": [c.to_json() for c in cameras],
        },
    )


def simulate_flight(
    out_dir: str | Path, spec: FlightSpec | None = None, workers: int | None = None
) -> SimulatedFlight:
    """Render a flight into ``out_dir/images`` and its ground truth into ``out_dir/truth``.

    ``workers`` threads render photos side by side (default: up to 2); the output does not
    depend on it.
    """
    spec = spec or FlightSpec()
    t0 = _time.perf_counter()
    root = Path(out_dir)
    frame = LocalFrame(utm_epsg(spec.lon, spec.lat))
    photos = plan_flight(spec, frame)
    boundary = _boundary(spec, photos)
    ground = _make_ground(spec, frame, photos, boundary, workers)
    t_ground = _time.perf_counter() - t0
    flood = shapely.intersection(ground.flood_geometry(simplify_m=0.05), boundary)
    standing = ground.standing_water if ground.standing_water is not None else shapely.Polygon()

    truth_dir = root / "truth"
    shot = _render_photos(root, spec, frame, photos, ground, workers)
    _remove_stale(root, truth_dir, spec.image_prefix, {p.name for p in photos})
    write_geojson(truth_dir / "footprints.geojson", shot.fp_features)
    _write_area_truth(truth_dir, frame, flood, boundary, standing)
    if ground.dem is not None:
        _write_dem(truth_dir / "dem.tif", ground, frame)
    stats = _flight_stats(spec, photos, ground, float(flood.area) / boundary.area)
    _write_cameras_json(truth_dir / "cameras.json", spec, frame, ground, stats, shot.cameras)
    # Timings stay out of cameras.json so the truth is byte-identical for a seed.
    timings = {
        "seconds_ground": round(t_ground, 2),
        "seconds_total": round(_time.perf_counter() - t0, 2),
    }
    return SimulatedFlight(
        root=root,
        spec=spec,
        frame=frame,
        images=shot.images,
        cameras=shot.cameras,
        footprints=shot.footprints,
        flood=flood,
        boundary=boundary,
        standing_water=standing,
        ground=ground,
        stats={**stats, **timings},
    )


def _write_dem(path: Path, ground: Ground, frame: LocalFrame) -> None:
    """Absolute ground heights (flood grid) as a GeoTIFF in the local UTM CRS."""
    import rasterio
    from rasterio.transform import Affine

    from damagemap.workdir import atomic_path

    assert ground.dem is not None
    data = (ground.dem + ground.ground_elevation_m).astype(np.float32)
    with atomic_path(path) as tmp, rasterio.open(
        tmp, "w", driver="GTiff", width=data.shape[1], height=data.shape[0], count=1, dtype="float32",
        crs=frame.crs_name, transform=Affine(ground.flood_res, 0.0, ground.x0, 0.0, -ground.flood_res, ground.y1),
    ) as dst:  # fmt: skip
        dst.write(data, 1)
