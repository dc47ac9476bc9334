"""The georeference stage: photos with GPS -> footprints.geojson + per-photo homographies.

Steps (see the package docstring), per SfM unit (the flight, or each GPS tile of a large one;
:func:`georegister_unit`, what a cluster worker runs per tile): cached SfM (:mod:`.sfm`) ->
per model georegistration with the up-vector (:mod:`.upright`), optional pose-prior bundle
adjustment -> ground plane -> per-photo RANSAC homography (:mod:`.homography`) -> footprint +
filters (:mod:`.footprint`), stored under the unit's key in ``OUT/sfm/register-KEY/``; then
the merge of the units (:func:`georeference`) -> ``footprints.geojson``,
``georeference.json``, statuses in ``images.geojson``.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from damagemap.config import HOW_ONLY, GeoreferenceSettings, hash_jsonable
from damagemap.dem import CameraModel, Dem, DemTie, Surface, tie_to_dem
from damagemap.digest import vector_digest
from damagemap.errors import InputError
from damagemap.geo import LocalFrame, feature, write_geojson
from damagemap.georeference import upright
from damagemap.georeference.footprint import (
    STATUS_USED,
    Footprint,
    FootprintFilters,
    assess,
    assess_dem,
)
from damagemap.georeference.homography import HomographyFit, fit_homography
from damagemap.georeference.sfm import MapperError, SfmResult, run_sfm, sfm_key, timed
from damagemap.georeference.tiles import Tile, centrality, partition
from damagemap.ingest import STATUS_IGNORED, PhotoRecord, load_photos
from damagemap.progress import log, track
from damagemap.statuses import (
    MISSING_FILE,
    NO_FEATURES,
    NO_GPS_BASELINE,
    NO_HOMOGRAPHY,
    NO_OVERLAP,
    NOT_ENOUGH_PHOTOS,
    NOT_GEOREGISTERED,
    NOT_REGISTERED,
    NOT_USABLE,
)
from damagemap.threads import available_cores, map_in_threads
from damagemap.workdir import WorkDir, atomic_path

#: A model counts as level on the DEM below this residual tilt (degrees): the DEM levelling
#: rounds stop (a convergence tolerance, far below what the footprints can show).
DEM_TIE_LEVEL_DEG = 1e-3


@dataclass
class PhotoResult:
    """Everything the outputs say about one photo."""

    photo: PhotoRecord
    status: str
    reason: str | None = None
    model: int | None = None
    fit: HomographyFit | None = None
    footprint: Footprint | None = None
    camera_local: np.ndarray | None = None
    gps_residual_m: float | None = None
    gps_residual_horizontal_m: float | None = None
    #: The registered camera in the local frame (stored so the projection can be recomputed).
    camera: CameraModel | None = None
    #: Height offset from the DEM to this photo's model (local z = DEM + offset), DEM runs only.
    dem_offset_m: float | None = None


@dataclass
class ModelReport:
    index: int
    registered: int
    method: str | None = None
    collinearity: float | None = None
    tilt_before_deg: float | None = None
    tilt_after_deg: float | None = None
    ground_z_m: float | None = None
    plane_rms_m: float | None = None
    ba: str | None = None
    error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    #: The georegistered model (not written into georeference.json).
    reconstruction: pycolmap.Reconstruction | None = None

    def to_json(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "reconstruction"}


def _filters(settings: GeoreferenceSettings) -> FootprintFilters:
    return FootprintFilters.from_settings(settings)


def _sim3d(sim: upright.Similarity) -> pycolmap.Sim3d:
    return pycolmap.Sim3d(
        float(sim.scale), pycolmap.Rotation3d(sim.rotation), sim.translation.reshape(3, 1)
    )


def _model_arrays(
    rec: pycolmap.Reconstruction, names: list[str], gps: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    by_name = {im.name: im for im in rec.images.values() if im.has_pose}
    cams = np.array([by_name[n].projection_center() for n in names])
    g = np.array([gps[n] for n in names])
    pts = (
        np.array([p.xyz for p in rec.points3D.values() if p.track.length() >= 2])
        if rec.num_points3D()
        else np.zeros((0, 3))
    )
    return cams, g, pts


def _refine_ba(
    rec: pycolmap.Reconstruction, gps: dict[str, np.ndarray], settings: GeoreferenceSettings
) -> str:
    """Pose-prior bundle adjustment keeping the GPS priors (the up-vector is re-imposed after)."""
    priors = []
    config = pycolmap.BundleAdjustmentConfig()
    cov = np.diag([settings.gps_sigma_horizontal_m**2] * 2 + [settings.gps_sigma_vertical_m**2])
    for image_id, im in rec.images.items():
        if not im.has_pose:
            continue
        config.add_image(image_id)
        if im.name in gps:
            prior = pycolmap.PosePrior()
            prior.corr_data_id = im.data_id
            prior.position = gps[im.name]
            prior.position_covariance = cov
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            priors.append(prior)
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.refine_principal_point = False
    options.ceres.solver_options.max_num_iterations = settings.refine_ba_max_iterations
    options.ceres.solver_options.num_threads = settings.mapper_num_threads
    prior_options = pycolmap.PosePriorBundleAdjustmentOptions()
    try:
        adjuster = pycolmap.create_pose_prior_bundle_adjuster(
            options, prior_options, config, priors, rec
        )
        summary = adjuster.solve()
    except (RuntimeError, ValueError) as exc:
        return f"skipped: {exc}"
    return f"{getattr(summary, 'termination_type', 'done')}".split(".")[-1]


def _register_model(
    rec: pycolmap.Reconstruction,
    names: list[str],
    gps: dict[str, np.ndarray],
    settings: GeoreferenceSettings,
    report: ModelReport,
    rng: np.random.Generator,
) -> upright.Plane:
    """Georegister ``rec`` in place (upright, GPS-aligned); returns the final ground plane."""
    kwargs: dict[str, Any] = {
        "collinearity_ratio": settings.collinearity_ratio,
        "plane_threshold_m": settings.plane_ransac_threshold_m,
        "max_tilt_deg": settings.max_plane_tilt_deg,
        "gps_sigma_m": settings.gps_sigma_horizontal_m,
        "always_upright": settings.up_vector == "plane",
        "plane_iterations": settings.plane_ransac_iterations,
        "outlier_sigmas": settings.gps_outlier_sigmas,
        "outlier_rounds": settings.gps_outlier_rounds,
    }
    if settings.registration == "plain":
        _register_plain(rec, names, gps, settings, report)
    else:
        _register_upright(rec, names, gps, settings, report, rng, kwargs)
    cams, _, pts = _model_arrays(rec, names, gps)
    plane = upright.ground_plane(
        pts, cams, settings.plane_ransac_threshold_m, rng, settings.plane_ransac_iterations
    )
    if plane is None:
        raise upright.RegistrationError("no ground plane after registration")
    report.tilt_after_deg = round(upright.tilt_deg(plane.normal), 3)
    report.plane_rms_m = round(plane.rms, 3)
    centre = cams.mean(axis=0)
    report.ground_z_m = round(plane.z_at(float(centre[0]), float(centre[1])), 3)
    return plane


def _register_plain(
    rec: pycolmap.Reconstruction,
    names: list[str],
    gps: dict[str, np.ndarray],
    settings: GeoreferenceSettings,
    report: ModelReport,
) -> None:
    """Baseline: COLMAP's RANSAC similarity to the GPS positions, nothing else."""
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = settings.gps_outlier_sigmas * settings.gps_sigma_horizontal_m
    ransac.random_seed = settings.seed
    locations = np.array([gps[n] for n in names])
    if len(names) < 3:
        raise upright.RegistrationError("align_reconstruction_to_locations needs at least 3 photos")
    try:
        sim = pycolmap.align_reconstruction_to_locations(rec, names, locations, 3, ransac)
    except ValueError as exc:  # COLMAP's checks (degenerate input) surface as ValueError.
        raise upright.RegistrationError(
            f"align_reconstruction_to_locations failed: {exc}"
        ) from None
    if sim is None:
        raise upright.RegistrationError("align_reconstruction_to_locations found no similarity")
    rec.transform(sim)
    report.method = "plain"
    report.collinearity = round(upright.principal_axis_ratio(locations), 4)


def _register_upright(
    rec: pycolmap.Reconstruction,
    names: list[str],
    gps: dict[str, np.ndarray],
    settings: GeoreferenceSettings,
    report: ModelReport,
    rng: np.random.Generator,
    kwargs: dict[str, Any],
) -> None:
    cams, g, pts = _model_arrays(rec, names, gps)
    reg = upright.georegister(cams, g, pts, rng=rng, **kwargs)
    rec.transform(_sim3d(reg.transform))
    report.method = reg.method
    report.collinearity = round(reg.collinearity, 4)
    report.tilt_before_deg = None if reg.tilt_before_deg is None else round(reg.tilt_before_deg, 3)
    report.extra["gps_outliers"] = int((~reg.gps_inliers).sum())
    report.extra["upright_reason"] = reg.info.get("upright_reason")
    if settings.refine_bundle_adjustment and len(names) >= 3:
        report.ba = _refine_ba(rec, gps, settings)
        # BA keeps the GPS priors but nothing holds the roll about a flight line: register
        # again (the plane and the yaw/scale fit), which re-imposes the vertical up-vector.
        cams, g, pts = _model_arrays(rec, names, gps)
        reg = upright.georegister(cams, g, pts, rng=rng, **kwargs)
        rec.transform(_sim3d(reg.transform))
        report.method = reg.method


def _photo_correspondences(
    rec: pycolmap.Reconstruction, im: pycolmap.Image
) -> tuple[np.ndarray, np.ndarray]:
    pix, xyz = [], []
    points3d = rec.points3D
    for p2d in im.points2D:
        if p2d.has_point3D():
            pix.append(p2d.xy)
            xyz.append(points3d[p2d.point3D_id].xyz)
    return np.asarray(pix, float).reshape(-1, 2), np.asarray(xyz, float).reshape(-1, 3)


def georeference(work: WorkDir, images_dir: Path, settings: GeoreferenceSettings) -> dict[str, Any]:
    """Run the stage; writes footprints.geojson, georeference.json, statuses in images.geojson.

    Every SfM unit (the flight, or each GPS tile of a large one) is georegistered on its own
    by :func:`georegister_unit`, the unit of work a cluster worker runs after the tile's SfM
    (cached under its own key in ``OUT/sfm/register-KEY``); this function only merges the
    units' results (each photo from the tile where it is most central) and writes the files.
    """
    start = time.perf_counter()
    all_records = load_photos(work)
    candidates, photos = sfm_photos(all_records, images_dir)
    results = _initial_outcomes(candidates, photos, images_dir)
    frame = flight_frame(photos)
    dem = _load_dem(settings, frame)
    regs, models, mapper_error = _georegister_flight(
        work, images_dir, photos, frame, settings, dem, results
    )
    # Each unit's SfM steps and registration (its task's cost on a cluster).
    timings = _sum_timings(regs)
    _write_outputs(
        work,
        frame,
        regs,
        all_records,
        results,
        models,
        time.perf_counter() - start,
        dem,
        timings,
        mapper_error,
    )
    if mapper_error is not None:
        # Not a result: no completion marker (the stage raises), the mapping level of the SfM
        # cache was not written, so a rerun (or --force georeference) retries the mapper.
        raise InputError(
            f"georeference: {mapper_error} (recorded in {work.georeference_json}; features and "
            "matches stay cached, rerun the same command to retry the mapping)"
        )
    return _summary(photos, results, regs, timings)


def _initial_outcomes(
    candidates: list[PhotoRecord], photos: list[PhotoRecord], images_dir: Path
) -> dict[str, dict[str, Any]]:
    """Every candidate photo not registered yet, or its file missing from ``images_dir``."""
    results: dict[str, dict[str, Any]] = {p.image: _outcome(NOT_REGISTERED) for p in candidates}
    # A photo listed by ingest but gone from the folder (moved, renamed) is reported, not fatal.
    present = {p.image for p in photos}
    for p in candidates:
        if p.image not in present:
            results[p.image] = _outcome(MISSING_FILE, f"file not found in {images_dir}")
    return results


def _load_dem(settings: GeoreferenceSettings, frame: LocalFrame | None) -> Dem | None:
    """The configured DEM in the flight's frame (None without one, or without photos)."""
    # Loaded up front so that a missing, unreadable or CRS-less DEM fails before the SfM.
    dem = Dem(settings.dem, frame.epsg) if (settings.dem and frame is not None) else None
    if dem is not None and dem.units_assumed_metres:
        log.warning(
            "georeference: DEM %s says its vertical unit is %r; heights are used as metres",
            dem.path,
            dem.units,
        )
    return dem


def _georegister_flight(
    work: WorkDir,
    images_dir: Path,
    photos: list[PhotoRecord],
    frame: LocalFrame | None,
    settings: GeoreferenceSettings,
    dem: Dem | None,
    results: dict[str, dict[str, Any]],
) -> tuple[list[UnitRegistration], list[dict[str, Any]], str | None]:
    """SfM and georegistration of every unit, merged into ``results`` (in place); or every
    photo's reason why none ran (too few photos, no GPS baseline, a failed mapper). Returns
    the units' registrations, the flight's model reports and the mapper's error."""
    models: list[dict[str, Any]] = []
    regs: list[UnitRegistration] = []
    mapper_error: str | None = None
    if frame is not None and len(photos) < 2:
        _set_all(
            results,
            NOT_ENOUGH_PHOTOS,
            "structure from motion needs at least 2 overlapping photos",
        )
    elif frame is not None:
        baseline, spread = has_baseline(photos, frame, settings)
        if not baseline:
            _set_all(
                results,
                NO_GPS_BASELINE,
                f"all photos within {spread:.1f} m of each other: GPS cannot fix scale and orientation",
            )
        else:
            try:
                regs = _register_units(work, Path(images_dir), photos, frame, settings, dem)
            except MapperError as exc:
                mapper_error = str(exc)
                for r in results.values():
                    if r["status"] == NOT_REGISTERED:
                        r["reason"] = mapper_error
            else:
                models = _merge_units(regs, photos, results, settings.tile_min_model_share)
    return regs, models, mapper_error


def _set_all(results: dict[str, dict[str, Any]], status: str, reason: str) -> None:
    """Give every photo whose file is there ``status`` and ``reason`` (in place)."""
    for r in results.values():
        if r["status"] == MISSING_FILE:
            continue
        r["status"], r["reason"] = status, reason


def _summary(
    photos: list[PhotoRecord],
    results: dict[str, dict[str, Any]],
    regs: list[UnitRegistration],
    timings: dict[str, dict[str, Any]],
) -> dict[str, Any]:
    """The stage's summary (its marker and report.json): counts, GPS residual, cache, timings."""
    counts: dict[str, int] = {}
    for r in results.values():
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    registered = sum(1 for r in results.values() if r["model"] is not None)
    res = [float(r["gps_residual_m"]) for r in results.values() if r["gps_residual_m"] is not None]
    return {
        "photos": len(photos),
        "registered": registered,
        "footprints": sum(1 for r in results.values() if r["feature"] is not None),
        STATUS_USED: counts.get(STATUS_USED, 0),
        "statuses": counts,
        "gps_residual_median_m": round(float(np.median(res)), 2) if res else None,
        "sfm_cached": bool(regs) and all(u.sfm_cached for u in regs),
        "tiles": len(regs) if len(regs) > 1 else 0,
        "timings": {
            step: {"wall_s": t["wall_s"], "cpu_s": t["cpu_s"], "cached": t.get("cached", False)}
            for step, t in timings.items()
        },
    }


def _outcome(status: str, reason: str | None = None) -> dict[str, Any]:
    """What the outputs say about one photo (a unit's result holds one per photo)."""
    return {
        "status": status,
        "reason": reason,
        "model": None,
        "gps_residual_m": None,
        "gps_residual_horizontal_m": None,
        #: Its footprints.geojson feature (WGS84), None without a homography.
        "feature": None,
    }


@dataclass
class SfmUnit:
    """One SfM unit of work: the whole flight, or one tile of a large flight."""

    photos: list[PhotoRecord]
    sfm: SfmResult
    tile: Tile | None = None


def _register_units(
    work: WorkDir,
    images_dir: Path,
    photos: list[PhotoRecord],
    frame: LocalFrame,
    settings: GeoreferenceSettings,
    dem: Dem | None,
) -> list[UnitRegistration]:
    """SfM + georegistration of the whole flight, or of each tile when it is large (tiles.py);
    a unit already registered under its key is read back (its SfM is not even loaded)."""
    plans = plan_units(photos, frame, settings)
    dem_id = dem_digest(settings.dem)
    workers = min(settings.unit_workers or available_cores(), len(plans))

    def register(plan: UnitPlan) -> UnitRegistration:
        if plan.tile is not None:
            log.info(
                "georeference: tile %d/%d (%d photos)",
                plan.tile.index + 1,
                len(plans),
                len(plan.photos),
            )
        return georegister_unit(work, images_dir, plan, frame, settings, dem, dem_id)

    if workers > 1:
        # Each unit has its own database, cache folder and seeded generators, yet COLMAP's
        # matcher can return other matches while two units run at once (config:
        # unit_workers), hence opt-in.
        log.info("georeference: %d tiles, %d side by side", len(plans), workers)
    return map_in_threads(register, plans, workers, name="tile")


@dataclass
class UnitPlan:
    """One SfM unit before it runs: its photos (capture order) and its tile (None: the
    whole flight is one unit)."""

    photos: list[PhotoRecord]
    tile: Tile | None = None


def plan_units(
    photos: list[PhotoRecord], frame: LocalFrame, settings: GeoreferenceSettings
) -> list[UnitPlan]:
    """The whole flight as one unit, or its tiles when it is large (tiles.py)."""
    if settings.tile_min_photos <= 0 or len(photos) <= settings.tile_min_photos:
        return [UnitPlan(photos)]
    x, y = frame.to_local([p.lon for p in photos], [p.lat for p in photos])
    tiles = partition(
        np.column_stack([np.atleast_1d(x), np.atleast_1d(y)]),
        settings.tile_size,
        settings.tile_overlap,
    )
    log.info(
        "georeference: %d photos cut into %d tiles of <= %d photos (+%.0f %% overlap)",
        len(photos),
        len(tiles),
        settings.tile_size,
        100 * settings.tile_overlap,
    )
    return [UnitPlan([photos[i] for i in tile.members], tile) for tile in tiles]


def run_unit(
    work: WorkDir,
    images_dir: Path,
    plan: UnitPlan,
    frame: LocalFrame,
    settings: GeoreferenceSettings,
) -> SfmUnit:
    """The SfM of one unit (a cluster worker's SfM task per tile, :mod:`damagemap.cluster`):
    features, matches and mapping under the unit's own cache keys, written atomically.

    The models are always those read back from the cache: COLMAP's in-memory models iterate
    their 3D points in another order than the ones read from disk, which moved the RANSAC fits
    after them by about 1 cm, so a fresh run, a resumed one and a cluster run (whose driver
    reads the workers' caches) now give identical footprints.
    """
    sfm = run_sfm(work, images_dir, plan.photos, frame, settings)
    if not sfm.cached:
        stored = run_sfm(work, images_dir, plan.photos, frame, settings)  # reads the cache
        stored.cached, stored.timings = False, sfm.timings
        sfm = stored
    return SfmUnit(plan.photos, sfm, plan.tile)


def plan_flight(
    work: WorkDir, images_dir: Path, settings: GeoreferenceSettings
) -> tuple[LocalFrame | None, list[UnitPlan]]:
    """The SfM units :func:`georeference` will run on this run folder's photos (none when it
    runs no SfM: fewer than 2 photos, or no GPS baseline); what the cluster hands out."""
    _, photos = sfm_photos(load_photos(work), images_dir)
    frame = flight_frame(photos)
    if frame is None or len(photos) < 2 or not has_baseline(photos, frame, settings)[0]:
        return frame, []
    return frame, plan_units(photos, frame, settings)


def sfm_photos(
    records: list[PhotoRecord], images_dir: Path
) -> tuple[list[PhotoRecord], list[PhotoRecord]]:
    """The photos the stage georeferences (usable, with GPS) and those of them whose file is
    in ``images_dir`` (both in capture order)."""
    candidates = [p for p in records if p.ok and p.lat is not None and p.lon is not None]
    return candidates, [p for p in candidates if (Path(images_dir) / p.image).is_file()]


def flight_frame(photos: list[PhotoRecord]) -> LocalFrame | None:
    """The local UTM frame of the photos' GPS centroid (None without photos)."""
    lons = [float(p.lon) for p in photos if p.lon is not None]
    lats = [float(p.lat) for p in photos if p.lat is not None]
    return LocalFrame.for_points(lons, lats) if photos else None


def has_baseline(
    photos: list[PhotoRecord], frame: LocalFrame, settings: GeoreferenceSettings
) -> tuple[bool, float]:
    """Whether the GPS positions spread enough to fix scale and orientation, and the spread."""
    x, y = frame.to_local([p.lon for p in photos], [p.lat for p in photos])
    spread = float(np.hypot(np.ptp(np.atleast_1d(x)), np.ptp(np.atleast_1d(y))))
    return spread >= max(upright.MIN_GPS_SPREAD_M, settings.gps_sigma_horizontal_m), spread


def _sum_timings(regs: list[UnitRegistration]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for u in regs:
        for step, t in u.timings.items():
            e = out.setdefault(step, {"wall_s": 0.0, "cpu_s": 0.0, "cached": True})
            e["wall_s"] = round(e["wall_s"] + float(t.get("wall_s", 0.0)), 3)
            e["cpu_s"] = round(e["cpu_s"] + float(t.get("cpu_s", 0.0)), 3)
            e["cached"] = bool(e["cached"] and t.get("cached", False))
    return out


# -- the georegistration of one unit (a cluster task) ------------------------------------------

#: Version of the per-unit registration result (part of its key: bump it when the
#: georegistration, the homographies or the footprint features change).
REGISTRATION_VERSION = 1
#: The result document inside a unit's ``sfm/register-KEY`` folder.
REGISTRATION_JSON = "result.json"


@dataclass
class UnitRegistration:
    """The georegistration of one SfM unit, as stored in ``OUT/sfm/register-KEY/``: a
    ``result.json`` (every photo's outcome with its footprint feature, the model reports with
    the unit's own model indices, the SfM's statistics) and ``models/I/`` (its georegistered
    COLMAP models). What the driver merges; it never needs the unit's SfM models."""

    key: str
    folder: Path
    tile: Tile | None
    doc: dict[str, Any]
    #: Reused from an earlier run (False: computed by this call).
    cached: bool = True

    @property
    def photos(self) -> dict[str, dict[str, Any]]:
        return dict(self.doc["photos"])

    @property
    def models(self) -> list[dict[str, Any]]:
        return list(self.doc["models"])

    @property
    def epsg(self) -> int:
        return int(self.doc["sfm"]["epsg"])

    @property
    def sfm_cached(self) -> bool:
        return self.cached or bool(self.doc["sfm"]["cached"])

    @property
    def timings(self) -> dict[str, dict[str, Any]]:
        """SfM steps and the registration; all "cached" when the result was reused."""
        steps = {**self.doc["sfm"]["timings"], **self.doc["timings"]}
        if self.cached:
            return {k: {**v, "cached": True} for k, v in steps.items()}
        return steps

    def model_dir(self, index: int) -> Path:
        """The georegistered COLMAP model of the unit's model ``index``."""
        return self.folder / "models" / str(index)


def dem_digest(dem: str | None) -> str | None:
    """What keys a DEM into the registration results: its content and sidecars (as the stage
    key), computed once per process and file version (the driver sends it to the workers)."""
    if not dem:
        return None
    path = Path(dem).expanduser().resolve()
    try:
        st = path.stat()
    except OSError:
        return str(path)  # Missing: Dem() raises the user's error before anything uses this.
    return _dem_digest(str(path), st.st_size, st.st_mtime_ns)


@functools.lru_cache(maxsize=4)
def _dem_digest(path: str, size: int, mtime_ns: int) -> str:
    return hash_jsonable(vector_digest(Path(path)))


def registration_key(
    plan: UnitPlan, settings: GeoreferenceSettings, dem_id: str | None = None
) -> str:
    """Key of a unit's registration: its SfM key (photos, GPS, SfM settings), every
    georeference setting but the DEM's path and those that say only how the work is run
    (:data:`~damagemap.config.HOW_ONLY`), the DEM's content and the unit's tile index."""
    how = {f.name for f in dataclasses.fields(settings) if f.metadata.get(HOW_ONLY)}
    own = {k: v for k, v in dataclasses.asdict(settings).items() if k != "dem" and k not in how}
    return hash_jsonable(
        {
            "version": REGISTRATION_VERSION,
            "sfm": sfm_key(plan.photos, settings),
            "settings": own,
            "dem": dem_id if settings.dem else None,
            "tile": None if plan.tile is None else plan.tile.index,
        }
    )


def load_registration(work: WorkDir, plan: UnitPlan, key: str) -> UnitRegistration | None:
    """The unit's stored registration under ``key``; None when absent or damaged."""
    folder = work.sfm_register_dir(key)
    path = folder / REGISTRATION_JSON
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        ok = doc["key"] == key and doc["version"] == REGISTRATION_VERSION
    except (OSError, ValueError, KeyError, TypeError) as exc:
        log.warning("georeference: ignoring damaged registration %s (%s)", folder, exc)
        return None
    return UnitRegistration(key, folder, plan.tile, doc) if ok else None


def georegister_unit(
    work: WorkDir,
    images_dir: Path,
    plan: UnitPlan,
    frame: LocalFrame,
    settings: GeoreferenceSettings,
    dem: Dem | None = None,
    dem_id: str | None = None,
) -> UnitRegistration:
    """One unit's SfM (:func:`run_unit`, cached) and georegistration (:func:`register_unit`),
    written atomically to ``OUT/sfm/register-KEY/``; a stored result under the same key is
    returned without loading the SfM. What a single process runs for every unit and a
    cluster worker per tile, so both give the same bytes. Raises :class:`MapperError`."""
    if dem_id is None:
        dem_id = dem_digest(settings.dem)
    key = registration_key(plan, settings, dem_id)
    stored = load_registration(work, plan, key)
    if stored is not None:
        return stored
    unit = run_unit(work, images_dir, plan, frame, settings)
    if dem is None and settings.dem:
        dem = Dem(settings.dem, unit.sfm.epsg)
    doc, recs = register_unit(unit, settings, dem)
    doc = {"key": key, "version": REGISTRATION_VERSION, **doc}
    with atomic_path(work.sfm_register_dir(key)) as tmp:
        for index, rec in recs:
            folder = tmp / "models" / str(index)
            folder.mkdir(parents=True)
            rec.write(str(folder))
        tmp.mkdir(parents=True, exist_ok=True)
        (tmp / REGISTRATION_JSON).write_text(
            json.dumps(doc, separators=(",", ":"), allow_nan=False), encoding="utf-8"
        )
    # Read back: a fresh result and a reused one are the same numbers (JSON floats round-trip).
    result = load_registration(work, plan, key)
    if result is None:
        raise OSError(f"registration {work.sfm_register_dir(key)} could not be read back")
    result.cached = False
    return result


def register_unit(
    unit: SfmUnit, settings: GeoreferenceSettings, dem: Dem | None = None
) -> tuple[dict[str, Any], list[tuple[int, pycolmap.Reconstruction]]]:
    """Georegister one unit's models (a pure function of its SfM result, its photos, the
    settings and the DEM): upright + GPS fit, per-photo homographies, footprint filters.

    Returns the unit's document (each photo's outcome and footprint feature, the model
    reports, the SfM's statistics) and its georegistered models by the unit's own model
    index. Every unit has its own RANSAC generator seeded with ``settings.seed`` (a single
    unit is what the whole flight got before tiles existed), so a tile's result depends on
    nothing outside it.
    """
    rng = np.random.default_rng(settings.seed)
    results = {p.image: PhotoResult(p, NOT_REGISTERED) for p in unit.photos}
    reports: list[ModelReport] = []
    timings: dict[str, dict[str, Any]] = {}
    sfm = unit.sfm
    with timed(timings, "register"):
        _process_models(sfm, unit.photos, results, reports, settings, rng, dem, tile=unit.tile)
        frame = LocalFrame(sfm.epsg)
        photos = {name: _photo_doc(r, frame) for name, r in results.items()}
    doc = {
        "tile": None if unit.tile is None else unit.tile.index,
        "sfm": {
            "key": sfm.key,
            "cached": sfm.cached,
            "folder": sfm.cache_dir.name,
            "epsg": sfm.epsg,
            "origin": [float(v) for v in sfm.origin],
            "stats": sfm.stats,
            "timings": sfm.timings,
        },
        "focal_source": {n: v.get("focal_source") for n, v in sfm.photo_info.items()},
        "models": [m.to_json() for m in reports],
        "photos": photos,
        "timings": timings,
    }
    recs = [
        (m.index, m.reconstruction)
        for m in reports
        if m.reconstruction is not None and m.error is None
    ]
    return doc, recs


def _photo_doc(r: PhotoResult, frame: LocalFrame) -> dict[str, Any]:
    """A photo's outcome in a unit's result: status, model, GPS residuals, its feature."""
    out = _outcome(r.status, r.reason)
    out["model"] = r.model
    out["gps_residual_m"] = r.gps_residual_m
    out["gps_residual_horizontal_m"] = r.gps_residual_horizontal_m
    if r.fit is None or r.fit.homography is None or r.footprint is None:
        return out
    fp = r.footprint
    geom = frame.geometry_to_wgs84(fp.geometry) if fp.geometry is not None else None
    props = {
        "image": r.photo.image,
        "status": r.status,
        "reason": r.reason,
        "inlier_ratio": round(r.fit.inlier_ratio, 4),
        "n_correspondences": r.fit.n_correspondences,
        "n_inliers": r.fit.n_inliers,
        "area_km2": None if fp.area_km2 is None else round(fp.area_km2, 6),
        "aspect_ratio": None
        if fp.aspect_ratio is None or not np.isfinite(fp.aspect_ratio)
        else round(fp.aspect_ratio, 4),
        "reprojection_error_px": None
        if r.fit.reprojection_error_px is None
        else round(r.fit.reprojection_error_px, 3),
        "homography": _rounded(r.fit.homography),
        "crs": frame.crs_name,
        "width": r.photo.width,
        "height": r.photo.height,
        "crosses_horizon": fp.crosses_horizon,
        "clipped": fp.clipped,
        "model": r.model,
        "camera_local": None
        if r.camera_local is None
        else [round(float(v), 3) for v in r.camera_local],
        "gps_residual_m": None if r.gps_residual_m is None else round(r.gps_residual_m, 3),
        "camera": None if r.camera is None else r.camera.to_json(),
        "dem_offset_m": r.dem_offset_m,
    }
    out["feature"] = feature(geom, props)
    return out


# -- the driver's merge ------------------------------------------------------------------------


def _model_offsets(regs: list[UnitRegistration]) -> list[int]:
    """Index of each unit's first model in the flight's model list (units in order)."""
    offsets, n = [], 0
    for u in regs:
        offsets.append(n)
        n += len(u.doc["models"])
    return offsets


def _shifted(outcome: dict[str, Any], offset: int) -> dict[str, Any]:
    """A unit's photo outcome with its model index made the flight's."""
    if outcome["model"] is None or offset == 0:
        return outcome
    out = {**outcome, "model": outcome["model"] + offset}
    if out["feature"] is not None:
        f = out["feature"]
        out["feature"] = {**f, "properties": {**f["properties"], "model": out["model"]}}
    return out


def _merge_units(
    regs: list[UnitRegistration],
    photos: list[PhotoRecord],
    results: dict[str, dict[str, Any]],
    min_model_share: float,
) -> list[dict[str, Any]]:
    """The units' photo outcomes into ``results`` and their model reports renumbered across
    units (returned). With tiles, each photo comes from its most central tile among those
    that registered it in a model of at least ``min_model_share`` of its largest
    (``georeference.tile_min_model_share``; else any that registered it; else the most
    central tile's status)."""
    offsets = _model_offsets(regs)
    models = [
        {**m, "index": m["index"] + off} for u, off in zip(regs, offsets, strict=True)
        for m in u.doc["models"]
    ]  # fmt: skip
    per_tile = [u.photos for u in regs]
    if len(regs) == 1:
        for name, outcome in per_tile[0].items():
            results[name] = outcome
        return models
    frame = LocalFrame(regs[0].epsg)
    for p in photos:
        x, y = frame.to_local([p.lon], [p.lat])
        px, py = float(np.atleast_1d(x)[0]), float(np.atleast_1d(y)[0])
        options = [
            (centrality(u.tile, px, py), k)
            for k, u in enumerate(regs)
            if u.tile is not None and p.image in per_tile[k]
        ]
        # Registered size of the photo's model in each tile (0 = not registered there).
        size = {
            k: regs[k].doc["models"][m]["registered"]
            if (m := per_tile[k][p.image]["model"]) is not None
            else 0
            for _, k in options
        }
        # A tile that cut the photo's line into a short piece registers it in a small model
        # (weaker georegistration): prefer tiles whose model is not much smaller than the largest.
        largest = max(size.values(), default=0)
        options.sort(key=lambda o: (size[o[1]] < min_model_share * largest, o[0]))
        registered = [k for _, k in options if size[k] > 0]
        best = registered[0] if registered else (options[0][1] if options else None)
        if best is not None:
            results[p.image] = _shifted(per_tile[best][p.image], offsets[best])
    return models


def _process_models(
    sfm: SfmResult,
    photos: list[PhotoRecord],
    results: dict[str, PhotoResult],
    models: list[ModelReport],
    settings: GeoreferenceSettings,
    rng: np.random.Generator,
    dem: Dem | None = None,
    tile: Tile | None = None,
) -> None:
    """Georegister each of the unit's models (largest first), then every registered photo's
    homography and footprint, into ``results`` and ``models`` (in place); then explain the
    photos no model registered."""
    gps = _gps_positions(sfm, photos)
    filters = _filters(settings)
    shift = np.array([[1.0, 0.0, sfm.origin[0]], [0.0, 1.0, sfm.origin[1]], [0.0, 0.0, 1.0]])

    for rec in sfm.reconstructions:
        k = len(models)  # Model index across tiles.
        # A photo in several overlapping models belongs to the largest (models are sorted).
        names = [
            im.name
            for im in rec.images.values()
            if im.has_pose and im.name in results and results[im.name].model is None
        ]
        report = ModelReport(index=k, registered=len(names), reconstruction=rec)
        if tile is not None:
            report.extra["tile"] = tile.index
        models.append(report)
        if len(names) < 2:
            report.error = "no photos left that are not in a larger model"
            continue
        try:
            plane = _register_model(rec, names, gps, settings, report, rng)
        except upright.RegistrationError as exc:
            report.error = str(exc)
            for n in names:
                results[n].status, results[n].reason = NOT_GEOREGISTERED, f"model {k}: {exc}"
            continue
        surface = _dem_surface(rec, names, gps, sfm.origin, dem, report, settings) if dem else None
        by_name = {im.name: im for im in rec.images.values()}
        for name in track(names, desc=f"homographies (model {k})"):
            im, r = by_name[name], results[name]
            centre = _place_photo(r, k, im, gps[name], sfm.origin, report, surface)
            _photo_footprint(r, rec, im, centre, plane, surface, shift, filters, settings)

    _explain_unregistered(results, sfm.photo_info)


def _gps_positions(sfm: SfmResult, photos: list[PhotoRecord]) -> dict[str, np.ndarray]:
    """Each photo's GPS position in the model frame (local minus the SfM origin); a missing
    altitude is the median of the others (0 when none has one)."""
    frame = LocalFrame(sfm.epsg)
    x, y = frame.to_local([p.lon for p in photos], [p.lat for p in photos])
    alts = np.array([np.nan if p.alt is None else p.alt for p in photos], float)
    alts = np.where(np.isnan(alts), np.nanmedian(alts) if np.isfinite(alts).any() else 0.0, alts)
    return {
        p.image: np.array([xi, yi, zi]) - sfm.origin
        for p, xi, yi, zi in zip(photos, np.atleast_1d(x), np.atleast_1d(y), alts, strict=True)
    }


def _place_photo(
    r: PhotoResult,
    k: int,
    im: pycolmap.Image,
    gps: np.ndarray,
    origin: np.ndarray,
    report: ModelReport,
    surface: Surface | None,
) -> np.ndarray:
    """A registered photo's model, camera (local frame) and GPS residuals, into ``r``;
    returns its camera centre (model frame)."""
    r.model = k
    centre = np.asarray(im.projection_center())
    r.camera_local = centre + origin
    d = centre - gps
    r.gps_residual_m = float(np.linalg.norm(d))
    r.gps_residual_horizontal_m = float(np.linalg.norm(d[:2]))
    r.camera = _camera_model(im, origin)
    r.dem_offset_m = report.extra.get("dem_offset_m") if surface else None
    return centre


def _photo_footprint(
    r: PhotoResult,
    rec: pycolmap.Reconstruction,
    im: pycolmap.Image,
    centre: np.ndarray,
    plane: upright.Plane,
    surface: Surface | None,
    shift: np.ndarray,
    filters: FootprintFilters,
    settings: GeoreferenceSettings,
) -> None:
    """The photo's RANSAC homography to the ground (``shift``: model -> local frame), its
    footprint (on the DEM ``surface`` when there is one, else by the homography) and the
    filters' verdict, into ``r`` (placed by :func:`_place_photo`)."""
    pix, xyz = _photo_correspondences(rec, im)
    fit = fit_homography(
        pix,
        xyz[:, :2],
        settings.homography_ransac_px,
        settings.min_correspondences,
        settings.seed,
        settings.homography_ransac_iterations,
        settings.homography_ransac_confidence,
    )
    r.fit = fit
    if fit.homography is None:
        r.status, r.reason = NO_HOMOGRAPHY, fit.reason
        return
    fit.homography = shift @ fit.homography
    cam = im.camera
    height = float(centre[2] - plane.z_at(float(centre[0]), float(centre[1])))
    # Narrowing for the type checker: a registered image has a camera, _place_photo set these.
    assert cam is not None and r.camera_local is not None and r.camera is not None
    if surface is not None:
        # The homography stays (file contract), but the DEM gives the footprint.
        cx, cy, cz = r.camera_local
        ground = float(surface.height(np.array([cx]), np.array([cy]))[0])
        fp = assess_dem(
            r.camera,
            surface,
            fit.inlier_ratio,
            filters,
            camera_height_m=float(cz - ground) if np.isfinite(ground) else height,
        )
    else:
        fp = assess(
            fit.homography,
            int(cam.width),
            int(cam.height),
            fit.inlier_ratio,
            filters,
            nadir_xy=r.camera_local[:2],
            camera_height_m=height,
        )
    r.footprint = fp
    r.status, r.reason = fp.status, fp.reason


def _explain_unregistered(results: dict[str, PhotoResult], info: dict[str, dict[str, Any]]) -> None:
    """Why no model registered a photo: no features, no verified pair, or the mapper's
    choice (from the SfM's per-photo diagnostics ``info``)."""
    for r in results.values():
        if r.model is not None or r.status != NOT_REGISTERED:
            continue
        pi = info.get(r.photo.image, {})
        if pi.get("keypoints", 0) == 0:
            r.status, r.reason = (
                NO_FEATURES,
                "no SIFT features (blank, blurred or unreadable photo)",
            )
        elif pi.get("verified_pairs", 0) == 0:
            r.status, r.reason = NO_OVERLAP, "no verified matches with any other photo (no overlap)"
        else:
            r.reason = (
                f"matched {pi.get('verified_pairs')} photos but the mapper could not register it"
            )


def _camera_model(im: pycolmap.Image, origin: np.ndarray) -> CameraModel:
    """The photo's camera and pose with the model origin folded in (local-frame coordinates)."""
    pose = im.cam_from_world()
    rot = np.asarray(pose.rotation.matrix(), float)
    # x_cam = R (X_local - origin) + t  =>  translation in the local frame = t - R origin.
    t_local = np.asarray(pose.translation, float).reshape(3) - rot @ np.asarray(origin, float)
    cam = im.camera
    if cam is None:  # A registered image always has one; guard for the type checker.
        raise upright.RegistrationError(f"{im.name}: registered image without a camera")
    return CameraModel(
        int(cam.width),
        int(cam.height),
        cam.model.name,
        [float(v) for v in cam.params],
        rot,
        t_local,
    )


def _dem_surface(
    rec: pycolmap.Reconstruction,
    names: list[str],
    gps: dict[str, np.ndarray],
    origin: np.ndarray,
    dem: Dem,
    report: ModelReport,
    settings: GeoreferenceSettings,
) -> Surface:
    """Make the DEM this model's vertical reference (in place) and return it as the ground.

    Over relief the RANSAC plane that gave the up-vector is not level (it fits one slope or a
    compromise), which tilts the whole model by degrees; and the model's heights come from
    noisy GPS altitudes, maybe in another vertical datum. The height residuals of the 3D
    points against the DEM, fitted robustly by a plane (:func:`damagemap.dem.tie_to_dem`),
    give both: the model is rotated about the points' centre to remove the residual
    gradient, yaw + scale + horizontal translation are refitted to GPS (a few iterations),
    and the remaining offset moves the DEM onto the model.
    """
    o = np.asarray(origin, float)
    first: DemTie | None = None
    tie: DemTie | None = None
    for _ in range(settings.dem_tie_max_rounds):
        _, _, pts = _model_arrays(rec, names, gps)
        tie = tie_to_dem(dem, pts + o)
        first = first or tie
        if tie.tilt_deg < DEM_TIE_LEVEL_DEG:
            break
        gx, gy = tie.gradient
        # Rotate the residual plane's normal (-gx, -gy, 1) onto vertical, about the centre.
        normal = np.array([-gx, -gy, 1.0]) / np.sqrt(gx * gx + gy * gy + 1.0)
        rot = upright.rotation_between(normal, np.array([0.0, 0.0, 1.0]))
        c = np.array([tie.centre[0] - o[0], tie.centre[1] - o[1], 0.0])
        c[2] = float(np.median(pts[:, 2]))
        rec.transform(pycolmap.Sim3d(1.0, pycolmap.Rotation3d(rot), (c - rot @ c).reshape(3, 1)))
        # The tilt moved the cameras sideways (they are far above the points' centre): fit
        # yaw, scale and horizontal translation to GPS again, keeping the new vertical.
        cams, g, _ = _model_arrays(rec, names, gps)
        yaw, _ = upright.robust_fit(
            cams,
            g,
            2,
            settings.gps_sigma_horizontal_m,
            settings.gps_outlier_rounds,
            settings.gps_outlier_sigmas,
        )
        rec.transform(_sim3d(yaw))
    assert tie is not None and first is not None
    report.extra["dem_tilt_corrected_deg"] = round(first.tilt_deg, 3)
    report.extra["dem_tilt_residual_deg"] = round(tie.tilt_deg, 4)
    report.extra["dem_offset_m"] = round(tie.offset, 3)
    report.extra["dem_rms_m"] = round(tie.rms, 3)
    report.extra["dem_points"] = tie.points
    return Surface.from_dem(dem, offset_z=tie.offset)


def _rounded(h: np.ndarray) -> list[list[float]]:
    return [[float(f"{v:.12g}") for v in row] for row in np.asarray(h, float)]


def _stats(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None, "max": None}
    arr = np.asarray(values)
    return {
        "median": round(float(np.median(arr)), 3),
        "p90": round(float(np.percentile(arr, 90)), 3),
        "max": round(float(arr.max()), 3),
    }


def _write_outputs(
    work: WorkDir,
    frame: LocalFrame | None,
    regs: list[UnitRegistration],
    all_records: list[PhotoRecord],
    results: dict[str, dict[str, Any]],
    models: list[dict[str, Any]],
    seconds: float,
    dem: Dem | None = None,
    timings: dict[str, dict[str, Any]] | None = None,
    mapper_error: str | None = None,
) -> None:
    """The stage's files: the georegistered models, footprints.geojson, georeference.json
    and the statuses in images.geojson."""
    # 1. Georegistered COLMAP models (a new folder replaces the old one atomically), linked
    #    from the units' registration folders (one inode: no copy of the models).
    _write_models(work, regs)

    # 2. footprints.geojson: every photo with a homography (features made by the units).
    crs = frame.crs_name if frame else None
    features = [r["feature"] for r in results.values() if r["feature"] is not None]
    write_geojson(work.footprints_geojson, features, extra={"local_crs": crs})

    # 3. georeference.json
    doc = _georeference_doc(
        crs, regs, results, models, len(features), seconds, dem, timings, mapper_error
    )
    work.write_json(work.georeference_json, doc)

    # 4. Statuses into images.geojson (ingest's own status is kept).
    _update_images_geojson(work, all_records, results)


def _write_models(work: WorkDir, regs: list[UnitRegistration]) -> None:
    """The units' georegistered models as ``OUT/sfm/model/I`` (I: the flight's model index),
    hard-linked, with the frame file giving each model's origin; nothing without models."""
    offsets = _model_offsets(regs)
    written = [
        (u, m["index"], off + m["index"])
        for u, off in zip(regs, offsets, strict=True)
        for m in u.doc["models"]
        if m["error"] is None
    ]
    if not written:
        return
    origins: dict[str, list[float]] = {}
    with atomic_path(work.sfm_model_dir) as tmp:
        tmp.mkdir(parents=True)
        for u, index, flight_index in written:
            _link_tree(u.model_dir(index), tmp / str(flight_index))
            origins[str(flight_index)] = u.doc["sfm"]["origin"]
        first = next(iter(origins.values()))
        (tmp / work.sfm_frame_json.name).write_text(
            json.dumps(
                {
                    "crs": f"EPSG:{regs[0].epsg}",
                    "origin": first,
                    # Tiles each have their own origin (equal to "origin" without tiles).
                    "origins": origins,
                    "note": "model coordinates = local - origin (of that model)",
                }
            ),
            encoding="utf-8",
        )


def _georeference_doc(
    crs: str | None,
    regs: list[UnitRegistration],
    results: dict[str, dict[str, Any]],
    models: list[dict[str, Any]],
    with_homography: int,
    seconds: float,
    dem: Dem | None,
    timings: dict[str, dict[str, Any]] | None,
    mapper_error: str | None,
) -> dict[str, Any]:
    """georeference.json: counts, GPS residuals, plane tilts, the model reports, the SfM and
    its tiles, timings, the ground (plane or DEM) and every photo's status."""
    registered = [r for r in results.values() if r["model"] is not None]
    tilts_b = [m["tilt_before_deg"] for m in models if m["tilt_before_deg"] is not None]
    tilts_a = [m["tilt_after_deg"] for m in models if m["tilt_after_deg"] is not None]
    status_counts: dict[str, int] = {}
    for r in results.values():
        status_counts[r["status"]] = status_counts.get(r["status"], 0) + 1
    main = next((m for m in models if m["error"] is None), None)
    return {
        "crs": crs,
        "total": len(results),
        "registered": len(registered),
        "with_homography": with_homography,
        "statuses": status_counts,
        "gps_residual_m": _stats(
            [r["gps_residual_m"] for r in registered if r["gps_residual_m"] is not None]
        ),
        "gps_residual_horizontal_m": _stats(
            [
                r["gps_residual_horizontal_m"]
                for r in registered
                if r["gps_residual_horizontal_m"] is not None
            ]
        ),
        "collinearity": main["collinearity"] if main else None,
        "plane_tilt_before_deg": tilts_b[0] if tilts_b else None,
        "plane_tilt_after_deg": tilts_a[0] if tilts_a else None,
        "models": models,
        "sfm": _sfm_doc(regs),
        "tiles": [
            {**u.tile.to_json(), "key": s["key"], "cached": u.sfm_cached, **s["stats"]}
            for u in regs
            if u.tile is not None and (s := u.doc["sfm"])
        ],
        # Wall and CPU seconds per sub-step, summed over the units; "cached" steps were reused
        # (their recorded cost). With tiles side by side (unit_workers) the walls overlap and a
        # step's CPU is the process's, the other tile's included: "seconds" is the stage's wall.
        "timings": timings or {},
        "mapper_error": mapper_error,
        "seconds": round(seconds, 2),
        "ground": "plane fitted to the 3D points (RANSAC)"
        if dem is None
        else "DEM (footprints ray-cast onto it; up-vector from the fitted plane)",
        "dem": _dem_doc(dem, models),
        "images": _images_doc(regs, results),
    }


def _dem_doc(dem: Dem | None, models: list[dict[str, Any]]) -> dict[str, Any] | None:
    """The DEM's description and each model's vertical offset to it (None without a DEM)."""
    if dem is None:
        return None
    return {
        **dem.describe(),
        "vertical_offset_m": {
            str(m["index"]): m["extra"].get("dem_offset_m")
            for m in models
            if m["extra"].get("dem_offset_m") is not None
        },
    }


def _images_doc(
    regs: list[UnitRegistration], results: dict[str, dict[str, Any]]
) -> list[dict[str, Any]]:
    """Every photo's status, reason, model and focal-length source (the first unit's)."""
    focal: dict[str, Any] = {}
    for u in regs:
        for name, v in u.doc["focal_source"].items():
            focal.setdefault(name, v)
    return [
        {
            "image": name,
            "status": r["status"],
            "reason": r["reason"],
            "model": r["model"],
            "focal_source": focal.get(name),
        }
        for name, r in results.items()
    ]


def _link_tree(src: Path, dst: Path) -> None:
    """``dst`` as a copy of the files of ``src`` by hard links (copies where the filesystem
    has none)."""
    dst.mkdir(parents=True)
    for f in sorted(src.iterdir()):
        if f.is_dir():
            _link_tree(f, dst / f.name)
            continue
        try:
            os.link(f, dst / f.name)
        except OSError:
            shutil.copy2(f, dst / f.name)


def _sfm_doc(regs: list[UnitRegistration]) -> dict[str, Any] | None:
    if not regs:
        return None
    if len(regs) == 1:
        sfm = regs[0].doc["sfm"]
        return {
            "key": sfm["key"],
            "cached": regs[0].sfm_cached,
            "folder": sfm["folder"],
            **sfm["stats"],
        }
    stats = [u.doc["sfm"]["stats"] for u in regs]
    return {
        "tiles": len(regs),
        "cached": all(u.sfm_cached for u in regs),
        "pairs": sum(int(s.get("pairs", 0)) for s in stats),
        "verified_pairs": sum(int(s.get("verified_pairs", 0)) for s in stats),
        "models": [n for s in stats for n in s.get("models", [])],
        "features_s": round(sum(float(s.get("features_s", 0.0)) for s in stats), 2),
        "matching_s": round(sum(float(s.get("matching_s", 0.0)) for s in stats), 2),
        "mapping_s": round(sum(float(s.get("mapping_s", 0.0)) for s in stats), 2),
    }


def _update_images_geojson(
    work: WorkDir, all_records: list[PhotoRecord], results: dict[str, dict[str, Any]]
) -> None:
    path = work.images_geojson
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        log.warning("georeference: could not update %s (%s)", path, exc)
        return
    for feat in data.get("features", []):
        props = feat.setdefault("properties", {})
        r = results.get(props.get("image"))
        if r is None and props.get("status") == STATUS_IGNORED:
            continue  # Not a photo (ingest lists every folder entry): nothing to georeference.
        if r is None:
            props["georeference_status"] = NOT_USABLE
            props["georeference_reason"] = f"ingest status {props.get('status')}"
        else:
            props["georeference_status"] = r["status"]
            props["georeference_reason"] = r["reason"]
    extra = {k: v for k, v in data.items() if k not in ("type", "features")}
    write_geojson(path, data.get("features", []), extra=extra or None)
