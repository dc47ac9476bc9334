"""Structure from motion with pycolmap: database, features, pairs, matching and mapping.

Everything here is expensive and depends only on the photos and the SfM-relevant settings
(SIFT, pairing, mapper, GPS sigma), so its result is cached in ``OUT/sfm/cache-KEY/`` where
KEY hashes exactly those inputs (:func:`sfm_key`). Changing a homography or footprint filter
therefore reruns the georeference stage in seconds.

Cache folder layout (built in a temporary folder, renamed into place when complete):

- ``database.db``  COLMAP database (cameras, keypoints, matches, CARTESIAN pose priors);
- ``pairs.txt``    the image pairs that were matched;
- ``models/K/``    raw models of the mapper (every connected component, largest first);
- ``manifest.json`` local frame (EPSG, origin), per-photo diagnostics, timings. Written last.

Coordinates: pose priors are written in the local UTM frame minus ``origin`` (metres, z =
EXIF altitude), so the mapper's models come out roughly metric and near the GPS positions;
the small origin keeps the numbers well conditioned.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from tqdm import tqdm

from damagemap.config import GeoreferenceSettings, hash_jsonable
from damagemap.geo import LocalFrame
from damagemap.ingest import PhotoRecord
from damagemap.progress import is_quiet, log
from damagemap.workdir import WorkDir, atomic_path

#: Bump when the cache layout or the SfM recipe changes, so old caches are not reused.
SFM_VERSION = 2

#: Fields of GeoreferenceSettings that change the SfM result (everything else is cheap).
SFM_FIELDS = (
    "sift_max_image_size",
    "sift_max_num_features",
    "sequential_overlap",
    "gps_radius_factor",
    "gps_radius_max_m",
    "gps_max_neighbors",
    "gps_sigma_horizontal_m",
    "gps_sigma_vertical_m",
    "ground_elevation_m",
    "mapper",
    "min_model_size",
    "seed",
)

#: Focal length (pixels) = this x the long side when the EXIF gives none (COLMAP's default).
DEFAULT_FOCAL_FACTOR = 1.2
#: Diagonal of a 35 mm frame (mm); the 35 mm-equivalent focal length refers to it.
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)


@dataclass
class Intrinsics:
    """Initial pinhole intrinsics of one camera group."""

    width: int
    height: int
    focal_px: float
    #: "focal_35mm", "focal_mm+sensor" or "default" (EXIF had no usable focal length).
    source: str

    @property
    def has_prior(self) -> bool:
        return self.source != "default"


def intrinsics_for(photo: PhotoRecord) -> Intrinsics:
    """Focal length in pixels from the EXIF: 35 mm equivalent first, else focal + sensor width."""
    width = int(photo.width or 0)
    height = int(photo.height or 0)
    long_side = max(width, height)
    if (
        photo.focal_mm
        and photo.sensor_width_mm
        and photo.focal_mm > 0
        and photo.sensor_width_mm > 0
    ):
        # The sensor width matches the stored image width (focal-plane resolution of that axis).
        return Intrinsics(
            width, height, photo.focal_mm / photo.sensor_width_mm * width, "focal_mm+sensor"
        )
    if photo.focal_35mm and photo.focal_35mm > 0:
        diag = math.hypot(width, height)
        return Intrinsics(
            width, height, photo.focal_35mm / FULL_FRAME_DIAGONAL_MM * diag, "focal_35mm"
        )
    return Intrinsics(width, height, DEFAULT_FOCAL_FACTOR * long_side, "default")


def camera_group_key(photo: PhotoRecord) -> tuple[Any, ...]:
    """One camera model per make / model / focal length / image size (zoom lenses change f)."""
    # The focal length in mm identifies the zoom setting; the 35 mm equivalent only when the
    # mm value is missing (it is derived from a focal-plane resolution that varies per file).
    focal = (
        ("mm", round(photo.focal_mm, 2))
        if photo.focal_mm
        else ("35mm", round(photo.focal_35mm or 0.0, 1))
    )
    return (photo.make or "", photo.model or "", focal, photo.width, photo.height)


def sfm_key(photos: list[PhotoRecord], settings: GeoreferenceSettings) -> str:
    """Hash of the SfM inputs: photo identities and positions plus the SfM settings only."""
    return hash_jsonable(
        {
            "version": SFM_VERSION,
            "settings": {name: getattr(settings, name) for name in SFM_FIELDS},
            "photos": [[*_photo_fingerprint(p), p.width, p.height] for p in photos],
        }
    )


def _photo_fingerprint(p: PhotoRecord) -> list[Any]:
    """What the features and pose priors of one photo depend on (its bytes, GPS and optics)."""
    return [p.image, p.sha256, p.lat, p.lon, p.alt, p.focal_mm, p.focal_35mm, p.sensor_width_mm]


#: SfM fields that only affect mapping: the features and matches can be reused across them.
MAPPER_FIELDS = ("mapper", "min_model_size")


def matching_key(photos: list[PhotoRecord], settings: GeoreferenceSettings) -> str:
    """Hash of what the database (features, priors, matches) depends on: no mapper fields."""
    return hash_jsonable(
        {
            "version": SFM_VERSION,
            "settings": {
                name: getattr(settings, name) for name in SFM_FIELDS if name not in MAPPER_FIELDS
            },
            "photos": [_photo_fingerprint(p) for p in photos],
        }
    )


# -- pairs ------------------------------------------------------------------------------------


def half_fov_rad(intr: Intrinsics) -> float:
    """Half of the diagonal field of view."""
    return math.atan(math.hypot(intr.width, intr.height) / (2.0 * intr.focal_px))


def gps_pair_radius(height_m: float, half_fov: float, settings: GeoreferenceSettings) -> float:
    """Distance within which two photos may overlap.

    A nadir photo sees ``h tan(fov/2)`` around its nadir point; an oblique one sees farther,
    up to about ``h tan(45 deg + fov/2)`` for a 45 degree tilt, so the radius adds that reach.
    Two photos overlap when their views meet, hence the factor (1.5 by default) on one reach.
    """
    reach = height_m * (
        math.tan(half_fov) + math.tan(min(math.radians(45.0) + half_fov, math.radians(80.0)))
    )
    return float(min(settings.gps_radius_max_m, settings.gps_radius_factor * reach))


def select_pairs(
    positions: np.ndarray,
    heights_m: np.ndarray,
    half_fovs: np.ndarray,
    settings: GeoreferenceSettings,
) -> list[tuple[int, int]]:
    """Pairs (i < j) from capture order (sequential window) and GPS proximity.

    ``positions`` are local metric (N, 3) in capture order; ``heights_m`` the photos' heights
    above the ground (or above the lowest photo when the ground is unknown).
    """
    n = len(positions)
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        for j in range(i + 1, min(n, i + 1 + settings.sequential_overlap)):
            pairs.add((i, j))
    if n >= 2 and settings.gps_max_neighbors > 0:
        tree = cKDTree(positions[:, :2])
        k = min(n, settings.gps_max_neighbors + 1)
        for i in range(n):
            radius = gps_pair_radius(float(heights_m[i]), float(half_fovs[i]), settings)
            dists, idx = tree.query(positions[i, :2], k=k, distance_upper_bound=radius)
            for d, j in zip(np.atleast_1d(dists), np.atleast_1d(idx), strict=True):
                if math.isfinite(d) and int(j) != i and int(j) < n:
                    pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


# -- results -----------------------------------------------------------------------------------


@dataclass
class SfmResult:
    """What the SfM step produced (freshly or from the cache)."""

    key: str
    cache_dir: Path
    epsg: int
    #: Local UTM coordinates (x, y, z) subtracted from every position in the models.
    origin: np.ndarray
    reconstructions: list[pycolmap.Reconstruction]
    #: Per photo: keypoints, verified pairs, focal source (diagnostics for statuses).
    photo_info: dict[str, dict[str, Any]]
    stats: dict[str, Any] = field(default_factory=dict)
    cached: bool = False


def _load_cache(cache_dir: Path, key: str) -> SfmResult | None:
    manifest_path = cache_dir / "manifest.json"
    if not manifest_path.exists():
        return None
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        if manifest.get("key") != key:
            return None
        recs = []
        for name in manifest["models"]:
            rec = pycolmap.Reconstruction()
            rec.read(str(cache_dir / "models" / name))
            recs.append(rec)
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        log.warning("georeference: ignoring damaged SfM cache %s (%s)", cache_dir, exc)
        return None
    return SfmResult(
        key=key,
        cache_dir=cache_dir,
        epsg=int(manifest["epsg"]),
        origin=np.asarray(manifest["origin"], float),
        reconstructions=recs,
        photo_info=manifest["photo_info"],
        stats=manifest.get("stats", {}),
        cached=True,
    )


def run_sfm(
    work: WorkDir,
    images_dir: Path,
    photos: list[PhotoRecord],
    frame: LocalFrame,
    settings: GeoreferenceSettings,
) -> SfmResult:
    """Features, pairs, matching and mapping for ``photos`` (capture order), cached by key."""
    key = sfm_key(photos, settings)
    cache_dir = work.sfm_cache_dir(key)
    cached = _load_cache(cache_dir, key)
    if cached is not None:
        log.info("georeference: reusing cached SfM %s", cache_dir.name)
        return cached
    # Older caches (other settings) stay until the user deletes them: switching back is free.
    work.sfm_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(cache_dir) as tmp:
        tmp.mkdir(parents=True)
        result = _build(tmp, images_dir, photos, frame, settings, key)
    result.cache_dir = cache_dir
    return result


def _local_positions(photos: list[PhotoRecord], frame: LocalFrame) -> np.ndarray:
    x, y = frame.to_local([p.lon for p in photos], [p.lat for p in photos])
    alts = np.array([np.nan if p.alt is None else float(p.alt) for p in photos])
    if np.all(np.isnan(alts)):
        alts[:] = 0.0
    alts = np.where(np.isnan(alts), np.nanmedian(alts), alts)
    return np.column_stack([np.atleast_1d(x), np.atleast_1d(y), alts])


def _build(
    folder: Path,
    images_dir: Path,
    photos: list[PhotoRecord],
    frame: LocalFrame,
    settings: GeoreferenceSettings,
    key: str,
) -> SfmResult:
    timings: dict[str, float] = {}
    db_path = folder / "database.db"
    if not log.isEnabledFor(logging.DEBUG):
        # COLMAP logs every photo and every BA iteration; keep that for --verbose.
        pycolmap.logging.minloglevel = 1
    positions = _local_positions(photos, frame)
    origin = np.round(positions.mean(axis=0), 0)
    rel = positions - origin

    match_key = matching_key(photos, settings)
    db_info = _reuse_database(folder, match_key)
    reused = db_info is not None
    if db_info is None:
        db_info = _database(folder, images_dir, photos, positions, rel, settings)
    timings.update(db_info["timings"])
    n_verified = int(db_info["verified_pairs"])

    # 4. Mapping: every connected component (multiple_models), GPS position priors.
    t0 = time.perf_counter()
    models_dir = folder / "models"
    models_dir.mkdir()
    raw: list[pycolmap.Reconstruction] = []
    if n_verified > 0:
        raw = _map(db_path, images_dir, models_dir / "raw", settings, len(photos))
    raw.sort(key=lambda r: r.num_reg_images(), reverse=True)
    names = []
    for k, rec in enumerate(raw):
        path = models_dir / str(k)
        path.mkdir()
        rec.write(str(path))
        names.append(str(k))
    shutil.rmtree(models_dir / "raw", ignore_errors=True)
    timings["mapping_s"] = time.perf_counter() - t0

    photo_info = db_info["photo_info"]
    stats = {
        "pairs": db_info["pairs"],
        "verified_pairs": n_verified,
        "models": [r.num_reg_images() for r in raw],
        "camera_groups": db_info["camera_groups"],
        "reused_matches": reused,
        **{k: round(v, 2) for k, v in timings.items()},
    }
    manifest = {
        "key": key,
        "match_key": match_key,
        "database": db_info,
        "epsg": frame.epsg,
        "origin": origin.tolist(),
        "models": names,
        "photo_info": photo_info,
        "stats": stats,
    }
    (folder / "manifest.json").write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return SfmResult(key, folder, frame.epsg, origin, raw, photo_info, stats, cached=False)


def _database(
    folder: Path,
    images_dir: Path,
    photos: list[PhotoRecord],
    positions: np.ndarray,
    rel: np.ndarray,
    settings: GeoreferenceSettings,
) -> dict[str, Any]:
    """Steps 1-3 (features, pose priors, pairs + matching) into ``folder/database.db``."""
    timings: dict[str, float] = {}
    db_path = folder / "database.db"
    # 1. Features, one extraction call per camera group so each group shares one camera whose
    #    focal length starts at the EXIF value.
    t0 = time.perf_counter()
    groups: dict[tuple[Any, ...], list[PhotoRecord]] = {}
    for p in photos:
        groups.setdefault(camera_group_key(p), []).append(p)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = settings.sift_max_image_size
    extraction.sift.max_num_features = settings.sift_max_num_features
    extraction.num_threads = settings.num_threads
    extraction.use_gpu = False
    intr_by_image: dict[str, Intrinsics] = {}
    default_focal_cams: list[str] = []
    # COLMAP extracts a whole camera group per call, so progress is logged per step.
    log.info(
        "georeference: SIFT features on %d photos (%d camera group(s), long side <= %d px)",
        len(photos),
        len(groups),
        settings.sift_max_image_size,
    )
    for members in groups.values():
        # The group's median focal length (per-file EXIF sensor sizes can disagree slightly).
        candidates = [intrinsics_for(m) for m in members]
        intr = sorted(candidates, key=lambda c: c.focal_px)[len(candidates) // 2]
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = "SIMPLE_RADIAL"
        if intr.width > 0 and intr.height > 0:
            reader.camera_params = f"{intr.focal_px},{intr.width / 2},{intr.height / 2},0"
        if not intr.has_prior:
            default_focal_cams.extend(m.image for m in members)
        for m in members:
            intr_by_image[m.image] = intr
        pycolmap.extract_features(
            db_path,
            images_dir,
            image_names=[m.image for m in members],
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
    timings["features_s"] = time.perf_counter() - t0

    # 2. Pose priors: replace the extractor's WGS84 priors by CARTESIAN local ones with the
    #    configured GPS covariance (the extractor leaves the covariance undefined).
    db = pycolmap.Database.open(db_path)
    try:
        images = {im.name: im for im in db.read_all_images()}
        keypoints = {name: db.num_keypoints_for_image(im.image_id) for name, im in images.items()}
        if default_focal_cams:
            # A guessed focal length must be free to move: no prior on it.
            for cam in db.read_all_cameras():
                if any(
                    images[n].camera_id == cam.camera_id for n in default_focal_cams if n in images
                ):
                    cam.has_prior_focal_length = False
                    db.update_camera(cam)
        db.clear_pose_priors()
        cov = np.diag(
            [
                settings.gps_sigma_horizontal_m**2,
                settings.gps_sigma_horizontal_m**2,
                settings.gps_sigma_vertical_m**2,
            ]
        )
        for p, xyz in zip(photos, rel, strict=True):
            im = images.get(p.image)
            if im is None:
                continue
            prior = pycolmap.PosePrior()
            prior.corr_data_id = im.data_id
            prior.position = xyz
            prior.position_covariance = cov
            prior.coordinate_system = pycolmap.PosePriorCoordinateSystem.CARTESIAN
            db.write_pose_prior(prior)
    finally:
        db.close()

    # 3. Pairs from capture order and GPS proximity, then matching + geometric verification.
    t0 = time.perf_counter()
    if settings.ground_elevation_m is not None:
        heights = positions[:, 2] - settings.ground_elevation_m
    else:
        # Unknown ground: the EXIF altitude is above sea level; using it as the height errs on
        # the side of a larger radius (more pairs), which the neighbour cap keeps bounded.
        heights = positions[:, 2]
    heights = np.clip(np.nan_to_num(heights, nan=100.0), 30.0, None)
    half_fovs = np.array(
        [
            half_fov_rad(intr_by_image[p.image]) if intr_by_image[p.image].focal_px > 0 else 0.6
            for p in photos
        ]
    )
    pair_idx = select_pairs(positions, heights, half_fovs, settings)
    pairs_path = folder / "pairs.txt"
    pairs_path.write_text(
        "".join(
            f"{photos[i].image} {photos[j].image}\n"
            for i, j in pair_idx
            if photos[i].image in images and photos[j].image in images
        ),
        encoding="utf-8",
    )
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = settings.num_threads
    matching.use_gpu = False
    log.info(
        "georeference: matching %d photo pairs (capture order + GPS neighbours)", len(pair_idx)
    )
    if pair_idx:
        pycolmap.match_image_pairs(
            db_path,
            matching_options=matching,
            pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs_path),
            device=pycolmap.Device.cpu,
        )
    timings["matching_s"] = time.perf_counter() - t0

    db = pycolmap.Database.open(db_path)
    try:
        id_to_name = {im.image_id: im.name for im in db.read_all_images()}
        verified: dict[str, int] = dict.fromkeys(id_to_name.values(), 0)
        pair_ids, inliers = db.read_two_view_geometry_num_inliers()
        n_verified = 0
        for pid, count in zip(pair_ids, inliers, strict=True):
            if count < 15:
                continue
            a, b = pycolmap.pair_id_to_image_pair(pid)
            n_verified += 1
            for iid in (a, b):
                if iid in id_to_name:
                    verified[id_to_name[iid]] += 1
    finally:
        db.close()

    return {
        "timings": timings,
        "pairs": len(pair_idx),
        "verified_pairs": n_verified,
        "camera_groups": len(groups),
        "photo_info": {
            p.image: {
                "keypoints": int(keypoints.get(p.image, 0)),
                "verified_pairs": int(verified.get(p.image, 0)),
                "focal_source": intr_by_image[p.image].source,
                "focal_px_prior": round(intr_by_image[p.image].focal_px, 2),
            }
            for p in photos
        },
    }


def _reuse_database(folder: Path, match_key: str) -> dict[str, Any] | None:
    """Copy the matched database of a sibling cache with the same features/matching key.

    Changing only the mapper (or the minimum model size) then redoes only the mapping.
    """
    for manifest_path in sorted(folder.parent.glob("cache-*/manifest.json")):
        try:
            manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        if manifest.get("match_key") != match_key or "database" not in manifest:
            continue
        src = manifest_path.parent
        shutil.copy2(src / "database.db", folder / "database.db")
        if (src / "pairs.txt").exists():
            shutil.copy2(src / "pairs.txt", folder / "pairs.txt")
        log.info("georeference: reusing features and matches of %s", src.name)
        info: dict[str, Any] = manifest["database"]
        return info
    return None


def _map(
    db_path: Path, images_dir: Path, out: Path, settings: GeoreferenceSettings, n_photos: int
) -> list[pycolmap.Reconstruction]:
    out.mkdir(parents=True, exist_ok=True)
    min_size = max(2, min(settings.min_model_size, n_photos))
    try:
        log.info("georeference: %s mapping of %d photos", settings.mapper, n_photos)
        if settings.mapper == "global":
            gopts = pycolmap.GlobalPipelineOptions()
            gopts.min_model_size = min_size
            gopts.num_threads = settings.num_threads
            gopts.random_seed = settings.seed
            recs = pycolmap.global_mapping(db_path, images_dir, out, options=gopts)
        else:
            opts = pycolmap.IncrementalPipelineOptions()
            opts.use_prior_position = True
            # GPS blunders (a stale fix) should not drag a whole model: robust prior loss.
            opts.use_robust_loss_on_prior_position = True
            opts.multiple_models = True
            opts.min_model_size = min_size
            opts.num_threads = settings.num_threads
            opts.random_seed = settings.seed
            opts.extract_colors = False
            opts.mapper.init_min_num_inliers = 50 if n_photos < 10 else 100
            # The mapper calls back once per registered photo: drive a progress bar with it.
            with tqdm(
                total=n_photos,
                desc="registering photos",
                unit="photo",
                disable=is_quiet(),
                leave=False,
                file=sys.stderr,
            ) as bar:
                recs = pycolmap.incremental_mapping(
                    db_path,
                    images_dir,
                    out,
                    options=opts,
                    next_image_callback=lambda: bar.update(1),
                )
    except RuntimeError as exc:  # COLMAP raises on degenerate input (e.g. no initial pair).
        log.warning("georeference: mapper failed: %s", exc)
        return []
    return [r for r in recs.values() if r.num_reg_images() >= 2]
