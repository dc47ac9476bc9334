"""Structure from motion with pycolmap: features, pairs + matches, mapping, each cached.

Everything here is expensive and depends only on the photos and the SfM-relevant settings.
The work is split in three levels, each cached in its own folder under ``OUT/sfm/`` and keyed
by exactly what it depends on, so a change redoes only the levels below it:

1. ``features-KEY/``  SIFT keypoints + descriptors and the cameras (``database.db``). KEY = the
   photos' bytes and optics + the SIFT settings (:data:`FEATURE_FIELDS`). GPS is not in it.
   The image ids follow the extraction order whatever the threads' timing (renumbered after
   extraction, :func:`_canonical_ids`): the same photos give the same database.
2. ``matches-KEY/``   the features database plus the matched, verified pairs (``pairs.txt``).
   KEY = the features key + the photos' GPS positions + the pairing settings
   (:data:`PAIR_FIELDS`): a pairing change re-matches but never re-extracts.
3. ``cache-KEY/``     raw models of the mapper (``models/K/``) and ``manifest.json``. KEY = the
   matches key + the mapper settings (:data:`MAPPER_FIELDS`, GPS sigma, seed): a mapper
   change re-maps but never re-matches.

Each folder is built in a temporary folder and renamed into place when complete, with its
``manifest.json`` written last; a mapper that fails raises :class:`MapperError` and caches
nothing at its level (the features and matches stay cached), so a rerun retries it.

Pairs: the capture-order window first (matched with relative poses), whose verified pairs,
scaled by their GPS baselines, give each photo's distance to what it sees (a robust ground
estimate that needs no DEM and no ground elevation); then GPS neighbours ranked by the
overlap of their estimated views; then, for photos left with too few verified pairs, the next
candidates (:func:`select_pairs`, :func:`view_ranges`).

Names: COLMAP's pair lists are text split at spaces (and ``#`` starts a comment), so a photo
whose name is not plain ASCII (:func:`colmap_names`) is known to COLMAP by a deterministic
alias ``dm_HASH16.ext``: features are extracted under the real name (the API takes it as it
is), the database is then renamed to the aliases, and the mapper's models get the real names
back before they are stored, so nothing that leaves this module carries an alias.

Coordinates: pose priors are written in the local UTM frame minus ``origin`` (metres, z =
EXIF altitude), so the mapper's models come out roughly metric and near the GPS positions;
the small origin keeps the numbers well conditioned.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
from scipy.spatial import cKDTree
from tqdm import tqdm

from damagemap.config import GeoreferenceSettings, hash_jsonable, sfm_fields, sfm_key_values
from damagemap.geo import LocalFrame
from damagemap.ingest import FULL_FRAME_DIAGONAL_MM, PhotoRecord
from damagemap.progress import is_quiet, log
from damagemap.workdir import SFM_DATABASE, SFM_MANIFEST, SFM_PAIRS, WorkDir, atomic_path

#: Bump when the cache layout or the SfM recipe changes, so old caches are not reused.
SFM_VERSION = 3

# Numerical safeguards of the view-range triangulation (not settings: degenerate input).
#: A relative pose from fewer matches than the eight-point minimum is not trusted.
RELATIVE_POSE_MIN_MATCHES = 8
#: COLMAP's relative translation has unit length; one shorter than this is no baseline.
MIN_UNIT_BASELINE = 1e-9
#: Rays this close to parallel (determinant of their 2x2 normal equations) give no depth.
PARALLEL_RAYS_DET = 1e-12

#: Settings each level's key holds, from the fields' metadata in config.py (``sfm(level)``):
#: the features (level 1), the pairs and matches (level 2, besides the features and GPS) and
#: the mapping (level 3, besides the matches). Everything else is cheap to redo.
FEATURE_FIELDS = sfm_fields("features")
PAIR_FIELDS = sfm_fields("matches")
MAPPER_FIELDS = sfm_fields("mapping")
SFM_FIELDS = FEATURE_FIELDS + PAIR_FIELDS + MAPPER_FIELDS

#: Focal length (pixels) = this x the long side when the EXIF gives none (COLMAP's default).
DEFAULT_FOCAL_FACTOR = 1.2
#: Photos per SIFT extraction call and pairs per matching call (the progress bars' steps).
EXTRACT_BATCH = 8
MATCH_BATCH = 48


#: A photo name COLMAP takes as it is: ASCII letters, digits and ``_ . + -``, each path part
#: starting with a letter, digit or ``_``. Its pair lists are split at spaces, a line starting
#: with ``#`` is a comment, and a leading ``-`` reads as an option; anything else gets an alias.
_COLMAP_SAFE_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*(?:/[A-Za-z0-9_][A-Za-z0-9_.+-]*)*")


def colmap_names(photos: list[PhotoRecord]) -> dict[str, str]:
    """Real photo name -> the name COLMAP knows it by (its database, pair lists, models).

    A safe name (:data:`_COLMAP_SAFE_NAME`, at most 200 bytes) is its own alias, so plain
    flights keep their caches; any other becomes ``dm_HASH16.ext`` (the SHA-256 of the real
    name; the extension lowercased when plain): deterministic and independent of the other
    photos of the set (a tile gets the same alias as the whole flight). An alias that equals
    another photo's real name or alias (a 64-bit collision, or a photo named like an alias)
    gets ``-N`` appended, N its position in ``photos``.
    """
    out: dict[str, str] = {}
    taken = {p.image for p in photos if _COLMAP_SAFE_NAME.fullmatch(p.image)}
    for i, p in enumerate(photos):
        real = p.image
        if real in taken and len(real.encode("utf-8", "surrogatepass")) <= 200:
            out[real] = real
            continue
        digest = hashlib.sha256(real.encode("utf-8", "surrogatepass")).hexdigest()[:16]
        ext = Path(real).suffix.lower()
        alias = f"dm_{digest}{ext if re.fullmatch(r'[.][a-z0-9]{1,8}', ext) else ''}"
        if alias in taken:
            alias = f"{alias}-{i}"
        taken.add(alias)
        out[real] = alias
    return out


def _uses_aliases(photos: list[PhotoRecord]) -> bool:
    return any(alias != real for real, alias in colmap_names(photos).items())


class MapperError(RuntimeError):
    """COLMAP's mapper failed (its message is kept); nothing is cached, a rerun retries."""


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


def _optics_fingerprint(p: PhotoRecord) -> list[Any]:
    """What the features of one photo depend on: its bytes and optics (no GPS)."""
    return [
        p.image,
        p.sha256,
        p.focal_mm,
        p.focal_35mm,
        p.sensor_width_mm,
        p.make,
        p.model,
        p.width,
        p.height,
    ]


def features_key(photos: list[PhotoRecord], settings: GeoreferenceSettings) -> str:
    """Level 1: the photos' bytes and optics + the SIFT settings."""
    return hash_jsonable(
        {
            "version": SFM_VERSION,
            "settings": sfm_key_values(settings, "features"),
            "photos": [_optics_fingerprint(p) for p in photos],
            # The database holds aliases for unsafe names (older caches held the real ones);
            # absent for plain names, so their keys are unchanged.
            **({"colmap_names": "alias-1"} if _uses_aliases(photos) else {}),
        }
    )


def matching_key(photos: list[PhotoRecord], settings: GeoreferenceSettings) -> str:
    """Level 2: the features key + GPS positions (pairs come from them) + pairing settings."""
    return hash_jsonable(
        {
            "version": SFM_VERSION,
            "features": features_key(photos, settings),
            "settings": sfm_key_values(settings, "matches"),
            "gps": [[p.lat, p.lon, p.alt] for p in photos],
        }
    )


def sfm_key(photos: list[PhotoRecord], settings: GeoreferenceSettings) -> str:
    """Level 3 (the mapping, ``cache-KEY``): the matches key + the mapper settings."""
    return hash_jsonable(
        {
            "version": SFM_VERSION,
            "matches": matching_key(photos, settings),
            "settings": sfm_key_values(settings, "mapping"),
        }
    )


# -- timings ----------------------------------------------------------------------------------


@contextmanager
def timed(timings: dict[str, dict[str, float]], step: str) -> Iterator[None]:
    """Add wall and CPU seconds (this process, all its threads, COLMAP's included) to a step."""
    w0, c0 = time.perf_counter(), time.process_time()
    try:
        yield
    finally:
        entry = timings.setdefault(step, {"wall_s": 0.0, "cpu_s": 0.0})
        entry["wall_s"] = round(entry["wall_s"] + time.perf_counter() - w0, 3)
        entry["cpu_s"] = round(entry["cpu_s"] + time.process_time() - c0, 3)


# -- pairs ------------------------------------------------------------------------------------


def half_fov_rad(intr: Intrinsics) -> float:
    """Half of the diagonal field of view."""
    return math.atan(math.hypot(intr.width, intr.height) / (2.0 * intr.focal_px))


def altitude_range(height_m: float, half_fov: float, tilt_deg: float, max_ray_deg: float) -> float:
    """Fallback view range (metres) from a height above the ground when no pair measured it.

    The distance from the camera to the far edge of a view tilted ``tilt_deg`` off nadir (an
    oblique photo sees far), its ray capped at ``max_ray_deg`` off nadir
    (``georeference.assumed_tilt_deg``, ``assumed_max_ray_deg``).
    """
    ray = min(math.radians(tilt_deg) + half_fov, math.radians(max_ray_deg))
    return float(height_m / math.cos(ray))


def gps_pair_radius(range_a: float, range_b: float, settings: GeoreferenceSettings) -> float:
    """Largest GPS distance at which two photos with these view ranges may overlap.

    Every ground point a photo sees lies within its view range (3D distance >= horizontal
    distance) of its GPS position, so two views can only share ground when the photos are
    closer than the sum of their ranges (times ``gps_radius_factor``, capped).
    """
    return float(min(settings.gps_radius_max_m, settings.gps_radius_factor * (range_a + range_b)))


def view_overlap(d: np.ndarray, ra: float | np.ndarray, rb: float | np.ndarray) -> np.ndarray:
    """Share of the smaller view disk covered by the other (disks of radius = view range).

    Without camera orientations (no IMU) a view is estimated as the disk of its range around
    the GPS position; the lens area of two disks at distance ``d`` over the smaller disk.
    """
    d = np.asarray(d, float)
    ra = np.broadcast_to(np.asarray(ra, float), d.shape)
    rb = np.broadcast_to(np.asarray(rb, float), d.shape)
    small = np.minimum(ra, rb)
    out = np.zeros(d.shape)
    inside = d <= np.abs(ra - rb)
    out[inside] = 1.0
    part = (~inside) & (d < ra + rb) & (d > 0)
    if part.any():
        dd, a, b = d[part], ra[part], rb[part]
        ca = np.clip((dd**2 + a**2 - b**2) / (2 * dd * a), -1.0, 1.0)
        cb = np.clip((dd**2 + b**2 - a**2) / (2 * dd * b), -1.0, 1.0)
        lens = (
            a**2 * np.arccos(ca)
            + b**2 * np.arccos(cb)
            - 0.5
            * np.sqrt(np.clip((-dd + a + b) * (dd + a - b) * (dd - a + b) * (dd + a + b), 0, None))
        )
        out[part] = lens / (math.pi * small[part] ** 2)
    return np.clip(out, 0.0, 1.0)


def sequential_pairs(n: int, overlap: int) -> list[tuple[int, int]]:
    """The capture-order window: each photo with the next ``overlap`` photos."""
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + 1 + overlap))]


def select_pairs(
    positions: np.ndarray,
    ranges_m: np.ndarray,
    settings: GeoreferenceSettings,
    exclude: set[tuple[int, int]] | None = None,
    per_photo: int | None = None,
    only: set[int] | None = None,
) -> list[tuple[int, int]]:
    """GPS pairs (i < j) ranked by view overlap: each photo's best ``per_photo`` candidates.

    ``positions`` are local metric (N, 3); ``ranges_m`` each photo's view range (metres).
    Candidates are the photos within :func:`gps_pair_radius`; pairs in ``exclude`` (already
    matched) are skipped without using up a slot; ``only`` restricts the photos that pick.
    """
    n = len(positions)
    k = settings.gps_max_neighbors if per_photo is None else per_photo
    exclude = exclude or set()
    if n < 2 or k <= 0:
        return []
    xy = positions[:, :2]
    tree = cKDTree(xy)
    r_max = float(np.max(ranges_m))
    pairs: set[tuple[int, int]] = set()
    for i in range(n) if only is None else sorted(only):
        reach = gps_pair_radius(float(ranges_m[i]), r_max, settings)
        cand = np.array([j for j in tree.query_ball_point(xy[i], reach) if j != i], int)
        if cand.size == 0:
            continue
        d = np.linalg.norm(xy[cand] - xy[i], axis=1)
        limit = np.array(
            [gps_pair_radius(float(ranges_m[i]), float(ranges_m[j]), settings) for j in cand]
        )
        keep = d <= limit
        cand, d = cand[keep], d[keep]
        score = view_overlap(d, float(ranges_m[i]), ranges_m[cand])
        # Best overlap first; ties (equal disks) by distance.
        order = np.lexsort((d, -score))
        taken = 0
        for j in cand[order]:
            pair = (min(i, int(j)), max(i, int(j)))
            if pair in exclude:
                continue
            if pair not in pairs:
                pairs.add(pair)
            taken += 1
            if taken >= k:
                break
    return sorted(pairs)


def pair_depths(
    tvg: Any,
    kp1: np.ndarray,
    kp2: np.ndarray,
    intr1: Intrinsics,
    intr2: Intrinsics,
    baseline_m: float,
) -> np.ndarray:
    """Distances (metres) from photo 1 to its matched points, scaled by the GPS baseline.

    Relative pose from COLMAP's two-view geometry (unit baseline), inlier matches triangulated
    by the midpoint method in closed form; empty when the geometry is unusable.
    """
    matches = np.asarray(tvg.inlier_matches, int).reshape(-1, 2)
    if len(matches) < RELATIVE_POSE_MIN_MATCHES or baseline_m <= 0:
        return np.zeros(0)
    pose = tvg.cam2_from_cam1
    rot = np.asarray(pose.rotation.matrix(), float)
    t = np.asarray(pose.translation, float).reshape(3)
    norm_t = float(np.linalg.norm(t))
    if not np.isfinite(norm_t) or norm_t < MIN_UNIT_BASELINE:
        return np.zeros(0)

    def rays(kp: np.ndarray, intr: Intrinsics) -> np.ndarray:
        xy = kp[:, :2] - np.array([intr.width / 2.0, intr.height / 2.0])
        return np.column_stack([xy / intr.focal_px, np.ones(len(xy))])

    r1 = rays(kp1[matches[:, 0]], intr1)
    r2 = rays(kp2[matches[:, 1]], intr2)
    a = r1 @ rot.T  # R r1: ray 1 in camera 2's frame.
    # d1 a - d2 r2 = -t, least squares per match: [a, -r2] [d1, d2]^T = -t.
    aa = np.einsum("ij,ij->i", a, a)
    bb = np.einsum("ij,ij->i", r2, r2)
    ab = np.einsum("ij,ij->i", a, r2)
    at = a @ t
    bt = r2 @ t
    det = aa * bb - ab * ab
    ok = det > PARALLEL_RAYS_DET
    d1 = np.where(ok, (-at * bb + ab * bt) / np.where(ok, det, 1.0), np.nan)
    d2 = np.where(ok, (aa * bt - ab * at) / np.where(ok, det, 1.0), np.nan)
    good = ok & (d1 > 0) & (d2 > 0)
    dist = d1[good] * np.linalg.norm(r1[good], axis=1) * (baseline_m / norm_t)
    return dist[np.isfinite(dist)]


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
    #: Wall and CPU seconds per step (extract, match, map), each with "cached" when reused.
    timings: dict[str, dict[str, Any]] = field(default_factory=dict)


def _read_manifest(folder: Path, key: str) -> dict[str, Any] | None:
    path = folder / SFM_MANIFEST
    if not path.exists():
        return None
    try:
        manifest: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        log.warning("georeference: ignoring damaged SfM cache %s (%s)", folder, exc)
        return None
    if manifest.get("key") != key:
        return None
    return manifest


def _load_cache(cache_dir: Path, key: str) -> SfmResult | None:
    manifest = _read_manifest(cache_dir, key)
    if manifest is None:
        return None
    try:
        recs = []
        for name in manifest["models"]:
            rec = pycolmap.Reconstruction()
            rec.read(str(cache_dir / "models" / name))
            recs.append(rec)
        timings = {k: {**v, "cached": True} for k, v in manifest.get("timings", {}).items()}
        return SfmResult(
            key=key,
            cache_dir=cache_dir,
            epsg=int(manifest["epsg"]),
            origin=np.asarray(manifest["origin"], float),
            reconstructions=recs,
            photo_info=manifest["photo_info"],
            stats=manifest.get("stats", {}),
            cached=True,
            timings=timings,
        )
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        log.warning("georeference: ignoring damaged SfM cache %s (%s)", cache_dir, exc)
        return None


def run_sfm(
    work: WorkDir,
    images_dir: Path,
    photos: list[PhotoRecord],
    frame: LocalFrame,
    settings: GeoreferenceSettings,
) -> SfmResult:
    """Features, pairs + matches and mapping for ``photos`` (capture order), each level cached.

    A pure function of its inputs (the photos, their GPS, the settings): a tile of a large
    flight calls it with its own photos and gets its own keys. Raises :class:`MapperError`
    when COLMAP's mapper fails (nothing cached at the mapping level).
    """
    key = sfm_key(photos, settings)
    cache_dir = work.sfm_cache_dir(key)
    cached = _load_cache(cache_dir, key)
    if cached is not None:
        log.info("georeference: reusing cached SfM %s", cache_dir.name)
        return cached
    # Older caches (other settings) stay until the user deletes them: switching back is free.
    work.sfm_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, dict[str, Any]] = {}
    feats = _features(work, images_dir, photos, settings, timings)
    positions = _local_positions(photos, frame)
    matches = _matches(work, feats, photos, positions, settings, timings)
    with atomic_path(cache_dir) as tmp:
        tmp.mkdir(parents=True)
        result = _mapping(
            tmp, images_dir, photos, frame, positions, matches, settings, key, timings
        )
    result.cache_dir = cache_dir
    return result


def _local_positions(photos: list[PhotoRecord], frame: LocalFrame) -> np.ndarray:
    x, y = frame.to_local([p.lon for p in photos], [p.lat for p in photos])
    alts = np.array([np.nan if p.alt is None else float(p.alt) for p in photos])
    if np.all(np.isnan(alts)):
        alts[:] = 0.0
    alts = np.where(np.isnan(alts), np.nanmedian(alts), alts)
    return np.column_stack([np.atleast_1d(x), np.atleast_1d(y), alts])


def _quiet_colmap() -> None:
    if not log.isEnabledFor(logging.DEBUG):
        # COLMAP logs every photo and every BA iteration; keep that for --verbose.
        pycolmap.logging.minloglevel = 1


def _bar(total: int, desc: str, unit: str) -> tqdm[Any]:
    return tqdm(total=total, desc=desc, unit=unit, disable=is_quiet(), leave=False, file=sys.stderr)


# -- level 1: features ------------------------------------------------------------------------


@dataclass
class _Level:
    """A finished cache level: its folder and manifest."""

    folder: Path
    manifest: dict[str, Any]


def _features(
    work: WorkDir,
    images_dir: Path,
    photos: list[PhotoRecord],
    settings: GeoreferenceSettings,
    timings: dict[str, dict[str, Any]],
) -> _Level:
    key = features_key(photos, settings)
    return _cached_level(
        work.sfm_features_dir(key),
        key,
        "extract",
        "SIFT features",
        lambda tmp: _extract(tmp / SFM_DATABASE, images_dir, photos, settings),
        timings,
    )


def _cached_level(
    folder: Path,
    key: str,
    step_name: str,
    what: str,
    build: Callable[[Path], dict[str, Any]],
    timings: dict[str, dict[str, Any]],
) -> _Level:
    """One cache level (features, matches): reuse ``folder`` when its manifest has ``key``,
    else ``build`` it in a temporary folder (timed as ``step_name``) renamed into place."""
    manifest = _read_manifest(folder, key)
    if manifest is not None and (folder / SFM_DATABASE).is_file():
        log.info("georeference: reusing cached %s %s", what, folder.name)
        timings[step_name] = {**manifest["timings"][step_name], "cached": True}
        return _Level(folder, manifest)
    _quiet_colmap()
    with atomic_path(folder) as tmp:
        tmp.mkdir(parents=True)
        step: dict[str, dict[str, float]] = {}
        with timed(step, step_name):
            manifest = build(tmp)
        manifest["key"] = key
        manifest["timings"] = step
        (tmp / SFM_MANIFEST).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    timings[step_name] = {**step[step_name], "cached": False}
    return _Level(folder, manifest)


def _extract(
    db_path: Path, images_dir: Path, photos: list[PhotoRecord], settings: GeoreferenceSettings
) -> dict[str, Any]:
    """SIFT per camera group, in batches (progress), every batch on the group's one camera.

    The photos get their database ids in this extraction order (:func:`_canonical_ids`),
    whatever order the extractor's threads finish them in.
    """
    groups: dict[tuple[Any, ...], list[PhotoRecord]] = {}
    for p in photos:
        groups.setdefault(camera_group_key(p), []).append(p)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = settings.sift_max_image_size
    extraction.sift.max_num_features = settings.sift_max_num_features
    extraction.sift.first_octave = settings.sift_first_octave
    extraction.sift.peak_threshold = settings.sift_peak_threshold
    extraction.num_threads = settings.num_threads
    extraction.use_gpu = False
    intrinsics: dict[str, dict[str, Any]] = {}
    default_focal: set[str] = set()
    log.info(
        "georeference: SIFT features on %d photos (%d camera group(s), long side <= %d px)",
        len(photos),
        len(groups),
        settings.sift_max_image_size,
    )
    with _bar(len(photos), "SIFT features", "photo") as bar:
        for members in groups.values():
            # The group's median focal length (per-file EXIF sensor sizes can disagree slightly).
            candidates = [intrinsics_for(m) for m in members]
            intr = sorted(candidates, key=lambda c: c.focal_px)[len(candidates) // 2]
            reader = pycolmap.ImageReaderOptions()
            reader.camera_model = "SIMPLE_RADIAL"
            if intr.width > 0 and intr.height > 0:
                reader.camera_params = f"{intr.focal_px},{intr.width / 2},{intr.height / 2},0"
            if not intr.has_prior:
                default_focal.update(m.image for m in members)
            for m in members:
                intrinsics[m.image] = intr.__dict__.copy()
            for start in range(0, len(members), EXTRACT_BATCH):
                batch = members[start : start + EXTRACT_BATCH]
                pycolmap.extract_features(
                    db_path,
                    images_dir,
                    image_names=[m.image for m in batch],
                    camera_mode=pycolmap.CameraMode.SINGLE,
                    reader_options=reader,
                    extraction_options=extraction,
                    device=pycolmap.Device.cpu,
                )
                if start == 0:
                    # Later batches of the group join the camera the first one created.
                    db = pycolmap.Database.open(db_path)
                    try:
                        first = db.read_image_with_name(batch[0].image)
                        if first is not None:
                            reader.existing_camera_id = int(first.camera_id)
                    finally:
                        db.close()
                bar.update(len(batch))
    _canonical_ids(db_path, [m.image for members in groups.values() for m in members])
    keypoints = _finish_database(db_path, photos, default_focal)
    return {
        "camera_groups": len(groups),
        "intrinsics": intrinsics,
        "keypoints": {p.image: int(keypoints.get(p.image, 0)) for p in photos},
    }


def _finish_database(
    db_path: Path, photos: list[PhotoRecord], default_focal: set[str]
) -> dict[str, int]:
    """Free the guessed focal lengths and rename the photos to their aliases; the keypoints
    per (real) name."""
    db = pycolmap.Database.open(db_path)
    try:
        images = {im.name: im for im in db.read_all_images()}
        keypoints = {name: db.num_keypoints_for_image(im.image_id) for name, im in images.items()}
        if default_focal:
            # A guessed focal length must be free to move: no prior on it.
            for cam in db.read_all_cameras():
                if any(images[n].camera_id == cam.camera_id for n in default_focal if n in images):
                    cam.has_prior_focal_length = False
                    db.update_camera(cam)
        # Extracted under the real names (the API takes them as they are); from here on
        # COLMAP knows each photo by its alias (its pair lists are text split at spaces).
        aliases = colmap_names(photos)
        for name, im in images.items():
            if aliases.get(name, name) != name:
                im.name = aliases[name]
                db.update_image(im)
    finally:
        db.close()
    return keypoints


def _canonical_ids(db_path: Path, names: list[str]) -> bool:
    """Renumber the extracted database so ``names[i]`` has image id (and frame id) ``i + 1``.

    COLMAP's extractor threads write each photo when it is done, so with two or more threads
    the ids follow completion order and change from run to run; the pairs, the view ranges
    and the mapper all follow the ids, so two runs on the same photos would differ. A
    database already in order is kept; otherwise a copy with the same cameras and rigs and
    the images, frames, keypoints, descriptors and pose priors written in order replaces it
    (atomically). Only for a database without matches yet. Returns whether it rewrote.
    """
    db = pycolmap.Database.open(db_path)
    try:
        images = {im.name: im for im in db.read_all_images()}
    finally:
        db.close()
    # A photo COLMAP could not read has no row; a row not in ``names`` (none expected) goes last.
    order = [n for n in names if n in images] + sorted(set(images) - set(names))
    new_ids = {images[n].image_id: i for i, n in enumerate(order, start=1)}
    if all(old == new for old, new in new_ids.items()):
        return False
    with atomic_path(db_path) as tmp:
        old = pycolmap.Database.open(db_path)
        try:
            new = pycolmap.Database.open(tmp)
            try:
                with pycolmap.DatabaseTransaction(new):
                    _copy_renumbered(old, new, [images[n] for n in order], new_ids)
                counts = [_table_counts(db) for db in (old, new)]
            finally:
                new.close()
        finally:
            old.close()
        if counts[0] != counts[1]:
            raise RuntimeError(f"renumbering {db_path} lost rows: {counts[0]} -> {counts[1]}")
    return True


def _copy_renumbered(
    old: pycolmap.Database,
    new: pycolmap.Database,
    images: list[pycolmap.Image],
    new_ids: dict[int, int],
) -> None:
    """Write ``old`` into the empty ``new``: cameras and rigs as they are, then the frames,
    ``images`` (in order, under ``new_ids``) with their features, and their pose priors."""
    for cam in sorted(old.read_all_cameras(), key=lambda c: c.camera_id):
        new.write_camera(cam, use_camera_id=True)
    for rig in sorted(old.read_all_rigs(), key=lambda r: r.rig_id):
        new.write_rig(rig, use_rig_id=True)

    def renumbered(data: pycolmap.data_t) -> pycolmap.data_t:
        if data.sensor_id.type != pycolmap.SensorType.CAMERA or data.id not in new_ids:
            return data
        return pycolmap.data_t(data.sensor_id, new_ids[data.id])

    def first_image(frame: pycolmap.Frame) -> tuple[int, int]:
        return (min((renumbered(d).id for d in frame.data_ids), default=0), frame.frame_id)

    # Frames first (COLMAP checks an image's frame holds it), numbered like their images.
    frame_ids: dict[int, int] = {}
    for frame_id, frame in enumerate(sorted(old.read_all_frames(), key=first_image), start=1):
        data = [renumbered(d) for d in frame.data_ids]
        frame.clear_data_ids()
        for d in data:
            frame.add_data_id(d)
        frame_ids[frame.frame_id] = frame_id
        frame.frame_id = frame_id
        new.write_frame(frame, use_frame_id=True)
    for im in images:
        old_id = im.image_id
        im.image_id = new_ids[old_id]
        im.frame_id = frame_ids[im.frame_id]
        new.write_image(im, use_image_id=True)
        if old.exists_keypoints(old_id):
            new.write_keypoints(im.image_id, old.read_keypoints(old_id))
        if old.exists_descriptors(old_id):
            new.write_descriptors(im.image_id, old.read_descriptors(old_id))
    priors = [(renumbered(p.corr_data_id), p) for p in old.read_all_pose_priors()]
    for corr, prior in sorted(priors, key=lambda cp: (cp[0].id, cp[1].pose_prior_id)):
        prior.corr_data_id = corr
        new.write_pose_prior(prior)


def _table_counts(db: pycolmap.Database) -> list[int]:
    return [
        db.num_cameras(),
        db.num_rigs(),
        db.num_frames(),
        db.num_images(),
        db.num_keypoints(),
        db.num_descriptors(),
        db.num_pose_priors(),
        db.num_matched_image_pairs(),
    ]


# -- level 2: pairs + matches -----------------------------------------------------------------


def _matches(
    work: WorkDir,
    feats: _Level,
    photos: list[PhotoRecord],
    positions: np.ndarray,
    settings: GeoreferenceSettings,
    timings: dict[str, dict[str, Any]],
) -> _Level:
    key = matching_key(photos, settings)

    def build(tmp: Path) -> dict[str, Any]:
        shutil.copy2(feats.folder / SFM_DATABASE, tmp / SFM_DATABASE)
        manifest = _match(tmp, photos, positions, feats.manifest, settings)
        manifest["features"] = feats.folder.name
        return manifest

    return _cached_level(work.sfm_matches_dir(key), key, "match", "matches", build, timings)


def _match_pairs(
    db_path: Path,
    folder: Path,
    names: list[tuple[str, str]],
    settings: GeoreferenceSettings,
    bar: tqdm[Any],
    relative_pose: bool,
) -> None:
    """COLMAP matching + geometric verification of ``names``, in batches (progress bar)."""
    batch_path = folder / "pairs-batch.txt"
    for start in range(0, len(names), MATCH_BATCH):
        batch = names[start : start + MATCH_BATCH]
        batch_path.write_text("".join(f"{a} {b}\n" for a, b in batch), encoding="utf-8")
        match_pair_list(
            db_path, batch_path, settings.match_num_threads, settings.seed, relative_pose
        )
        bar.update(len(batch))
    batch_path.unlink(missing_ok=True)


def match_pair_list(
    db_path: Path,
    pairs_path: Path,
    num_threads: int,
    seed: int,
    relative_pose: bool = False,
    brute_force: bool = False,
) -> None:
    """COLMAP's CPU matching and geometric verification of the pairs listed in
    ``pairs_path`` (``NAME_A NAME_B`` lines) into the database ``db_path``: the one place
    that sets COLMAP's matching options (``brute_force``: exact nearest neighbours instead of
    FLANN, for comparisons only)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = num_threads
    matching.use_gpu = False
    matching.sift.cpu_brute_force_matcher = brute_force
    verification = pycolmap.TwoViewGeometryOptions()
    verification.compute_relative_pose = relative_pose
    verification.ransac.random_seed = seed
    pycolmap.match_image_pairs(
        db_path,
        matching_options=matching,
        pairing_options=pycolmap.ImportedPairingOptions(match_list_path=pairs_path),
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )


def _verified(db: pycolmap.Database, min_inliers: int) -> dict[tuple[int, int], int]:
    """Verified pairs (image ids, sorted) with at least ``min_inliers`` inliers -> inliers."""
    pair_ids, inliers = db.read_two_view_geometry_num_inliers()
    out = {}
    for pid, count in zip(pair_ids, inliers, strict=True):
        if count >= min_inliers:
            a, b = pycolmap.pair_id_to_image_pair(pid)
            out[(min(a, b), max(a, b))] = int(count)
    return out


def view_ranges(
    db: pycolmap.Database,
    photos: list[PhotoRecord],
    positions: np.ndarray,
    intrinsics: dict[str, Intrinsics],
    ids: dict[str, int],
    settings: GeoreferenceSettings,
) -> tuple[np.ndarray, dict[str, Any]]:
    """Each photo's view range (metres): the 90th percentile distance to what it sees.

    Measured on the verified capture-order pairs (relative pose, triangulated, scaled by the
    GPS baseline; pairs shorter than ``view_range_min_baseline_sigmas`` GPS sigmas are skipped
    as unscaled; ``view_range_percentile``, ``view_range_max_factor``); the median over
    a photo's pairs, else the flight's median, else :func:`altitude_range` from the height
    above ``ground_elevation_m`` (or 150 m). This is the robust ground estimate: the GPS
    altitude is above sea level and says nothing about the ground.
    """
    per_photo, used = _pair_view_ranges(db, photos, positions, intrinsics, ids, settings)
    measured = np.array([np.median(v) if v else np.nan for v in per_photo])
    source = "pairs"
    if np.isfinite(measured).any():
        flight = float(np.nanmedian(measured))
        # A single bad pair should not make a photo see 10x farther than its flight.
        factor = settings.view_range_max_factor
        measured = np.clip(measured, flight / factor, flight * factor)
        ranges = np.where(np.isfinite(measured), measured, flight)
    else:
        ranges, source = _altitude_ranges(photos, positions, intrinsics, settings)
    info = {
        "range_source": source,
        "range_pairs": used,
        "range_median_m": round(float(np.median(ranges)), 2),
        "range_min_m": round(float(np.min(ranges)), 2),
        "range_max_m": round(float(np.max(ranges)), 2),
    }
    return ranges, info


def _pair_view_ranges(
    db: pycolmap.Database,
    photos: list[PhotoRecord],
    positions: np.ndarray,
    intrinsics: dict[str, Intrinsics],
    ids: dict[str, int],
    settings: GeoreferenceSettings,
) -> tuple[list[list[float]], int]:
    """Per photo, the far distances measured on its verified pairs with relative poses (the
    ``view_range_percentile`` of each pair's triangulated depths), and how many pairs gave one."""
    n = len(photos)
    per_photo: list[list[float]] = [[] for _ in range(n)]
    index = {p.image: i for i, p in enumerate(photos)}
    name_of = {v: k for k, v in ids.items()}
    pair_ids, geoms = db.read_two_view_geometries()
    kp_cache: dict[int, np.ndarray] = {}

    def kps(image_id: int) -> np.ndarray:
        if image_id not in kp_cache:
            kp_cache[image_id] = np.asarray(db.read_keypoints(image_id), float)
        return kp_cache[image_id]

    used = 0
    for pid, tvg in zip(pair_ids, geoms, strict=True):
        a, b = pycolmap.pair_id_to_image_pair(pid)
        if a not in name_of or b not in name_of:
            continue
        ia, ib = index.get(name_of[a]), index.get(name_of[b])
        if ia is None or ib is None or len(tvg.inlier_matches) < settings.pair_min_inliers:
            continue
        baseline = float(np.linalg.norm(positions[ia, :2] - positions[ib, :2]))
        if baseline < settings.view_range_min_baseline_sigmas * settings.gps_sigma_horizontal_m:
            continue
        try:
            depths = pair_depths(
                tvg, kps(a), kps(b), intrinsics[name_of[a]], intrinsics[name_of[b]], baseline
            )
        except (RuntimeError, ValueError, IndexError):
            continue
        if len(depths) < settings.view_range_min_points:
            continue
        far = float(np.percentile(depths, settings.view_range_percentile))
        # Both photos see about the same ground from about the same distance.
        per_photo[ia].append(far)
        per_photo[ib].append(far)
        used += 1
    return per_photo, used


def _altitude_ranges(
    photos: list[PhotoRecord],
    positions: np.ndarray,
    intrinsics: dict[str, Intrinsics],
    settings: GeoreferenceSettings,
) -> tuple[np.ndarray, str]:
    """No pair measured a range: :func:`altitude_range` from each photo's height above
    ``ground_elevation_m`` (or the assumed height); the ranges and their source."""
    n = len(photos)
    ground = settings.ground_elevation_m
    assumed = settings.assumed_height_m
    heights = positions[:, 2] - ground if ground is not None else np.full(n, assumed)
    heights = np.clip(np.nan_to_num(heights, nan=assumed), settings.min_height_m, None)
    ranges = np.array(
        [
            altitude_range(
                float(h),
                half_fov_rad(intrinsics[p.image]),
                settings.assumed_tilt_deg,
                settings.assumed_max_ray_deg,
            )
            for h, p in zip(heights, photos, strict=True)
        ]
    )
    source = "ground_elevation_m" if ground is not None else f"assumed {assumed:g} m above ground"
    return ranges, source


def _match(
    folder: Path,
    photos: list[PhotoRecord],
    positions: np.ndarray,
    feats: dict[str, Any],
    settings: GeoreferenceSettings,
) -> dict[str, Any]:
    """Pairs in three rounds (capture order, view overlap, weak photos), matched and verified."""
    db_path = folder / SFM_DATABASE
    ids = _image_ids(db_path, photos)
    intr = {name: Intrinsics(**v) for name, v in feats["intrinsics"].items()}
    n = len(photos)
    present = [p.image in ids for p in photos]
    alias = colmap_names(photos)

    def names_of(pairs: list[tuple[int, int]]) -> list[tuple[str, str]]:
        """The pairs as COLMAP's pair lists name them (aliases)."""
        return [
            (alias[photos[i].image], alias[photos[j].image])
            for i, j in pairs
            if present[i] and present[j]
        ]

    matched, rounds, range_info = _match_rounds(
        db_path, folder, photos, positions, intr, ids, settings, names_of
    )
    all_pairs = sorted(matched)
    (folder / SFM_PAIRS).write_text(
        "".join(f"{a} {b}\n" for a, b in names_of(all_pairs)), encoding="utf-8"
    )
    n_verified, verified = _verified_per_photo(db_path, ids, settings)
    degrees = [verified.get(p.image, 0) for p in photos]
    return {
        "pairs": len(all_pairs),
        "verified_pairs": n_verified,
        "pairs_per_photo": round(2.0 * len(all_pairs) / max(n, 1), 2),
        "verified_per_photo_median": float(np.median(degrees)) if degrees else 0.0,
        "photos_below_min_verified": int(sum(1 for d in degrees if d < settings.pair_min_verified)),
        "rounds": rounds,
        **range_info,
        "verified": verified,
    }


def _match_rounds(
    db_path: Path,
    folder: Path,
    photos: list[PhotoRecord],
    positions: np.ndarray,
    intr: dict[str, Intrinsics],
    ids: dict[str, int],
    settings: GeoreferenceSettings,
    names_of: Callable[[list[tuple[int, int]]], list[tuple[str, str]]],
) -> tuple[set[tuple[int, int]], dict[str, int], dict[str, Any]]:
    """Match the three rounds of pairs into the database (one progress bar): the capture
    order (with relative poses, which measure the view ranges), the GPS neighbours by view
    overlap, the next candidates of weak photos. Returns the matched pairs (photo indices),
    the rounds' sizes and the view-range info of :func:`view_ranges`."""
    rounds: dict[str, int] = {}
    matched: set[tuple[int, int]] = set()
    seq = sequential_pairs(len(photos), settings.sequential_overlap)
    log.info("georeference: matching photo pairs (capture order, then view overlap)")
    with _bar(len(seq), "matching pairs", "pair") as bar:
        # Round 1: capture order, with relative poses (they measure the view ranges).
        _match_pairs(db_path, folder, names_of(seq), settings, bar, relative_pose=True)
        matched.update(seq)
        rounds["sequential"] = len(seq)
        db = pycolmap.Database.open(db_path)
        try:
            ranges, range_info = view_ranges(db, photos, positions, intr, ids, settings)
        finally:
            db.close()
        # Round 2: GPS neighbours by view overlap.
        gps = select_pairs(positions, ranges, settings, exclude=matched)
        bar.total = len(seq) + len(gps)
        bar.refresh()
        _match_pairs(db_path, folder, names_of(gps), settings, bar, relative_pose=False)
        matched.update(gps)
        rounds["view_overlap"] = len(gps)
        # Round 3: photos with too few verified pairs get the next candidates.
        weak = _weak_photos(db_path, photos, ids, settings)
        extra: list[tuple[int, int]] = []
        if weak and settings.pair_extra_neighbors > 0:
            extra = select_pairs(
                positions,
                ranges,
                settings,
                exclude=matched,
                per_photo=settings.pair_extra_neighbors,
                only=weak,
            )
            bar.total = len(seq) + len(gps) + len(extra)
            bar.refresh()
            _match_pairs(db_path, folder, names_of(extra), settings, bar, relative_pose=False)
            matched.update(extra)
        rounds["weak_photos"] = len(weak)
        rounds["extra"] = len(extra)
    return matched, rounds, range_info


def _verified_per_photo(
    db_path: Path, ids: dict[str, int], settings: GeoreferenceSettings
) -> tuple[int, dict[str, int]]:
    """The number of verified pairs and each photo's (real name) count of them."""
    db = pycolmap.Database.open(db_path)
    try:
        verified_pairs = _verified(db, settings.pair_min_inliers)
    finally:
        db.close()
    id_to_name = {v: k for k, v in ids.items()}
    verified: dict[str, int] = dict.fromkeys(ids, 0)
    for a, b in verified_pairs:
        for iid in (a, b):
            if iid in id_to_name:
                verified[id_to_name[iid]] += 1
    return len(verified_pairs), verified


def _image_ids(db_path: Path, photos: list[PhotoRecord]) -> dict[str, int]:
    """Real photo name -> COLMAP image id (the database knows the photos by their aliases)."""
    real = {a: r for r, a in colmap_names(photos).items()}
    db = pycolmap.Database.open(db_path)
    try:
        return {real.get(im.name, im.name): int(im.image_id) for im in db.read_all_images()}
    finally:
        db.close()


def _real_names(recs: list[pycolmap.Reconstruction], photos: list[PhotoRecord]) -> None:
    """Give the mapper's models the photos' real names back (in place)."""
    real = {a: r for r, a in colmap_names(photos).items() if a != r}
    if not real:
        return
    for rec in recs:
        for im in rec.images.values():
            if im.name in real:
                im.name = real[im.name]


def _weak_photos(
    db_path: Path, photos: list[PhotoRecord], ids: dict[str, int], settings: GeoreferenceSettings
) -> set[int]:
    """Photos with fewer than ``pair_min_verified`` verified pairs."""
    min_verified = settings.pair_min_verified
    db = pycolmap.Database.open(db_path)
    try:
        verified = _verified(db, settings.pair_min_inliers)
    finally:
        db.close()
    degree: dict[int, int] = {}
    for a, b in verified:
        degree[a] = degree.get(a, 0) + 1
        degree[b] = degree.get(b, 0) + 1
    return {
        i
        for i, p in enumerate(photos)
        if p.image in ids and degree.get(ids[p.image], 0) < min_verified
    }


# -- level 3: mapping -------------------------------------------------------------------------


def _mapping(
    folder: Path,
    images_dir: Path,
    photos: list[PhotoRecord],
    frame: LocalFrame,
    positions: np.ndarray,
    matches: _Level,
    settings: GeoreferenceSettings,
    key: str,
    timings: dict[str, dict[str, Any]],
) -> SfmResult:
    """Level 3: the mapper's models stored in ``folder`` with the manifest (written last)."""
    origin = np.round(positions.mean(axis=0), 0)
    rel = positions - origin
    step: dict[str, dict[str, float]] = {}
    m = matches.manifest
    with timed(step, "map"):
        raw, names = _map_and_store(folder, images_dir, photos, rel, matches, settings)
    timings["map"] = {**step["map"], "cached": False}

    feat_manifest = _read_manifest(
        matches.folder.parent / str(m.get("features", "")), features_key(photos, settings)
    )
    photo_info = _photo_info(photos, m, feat_manifest or {})
    stats = _mapping_stats(m, raw, feat_manifest or {}, matches, timings, step["map"])
    manifest = {
        "key": key,
        "matches": matches.folder.name,
        "epsg": frame.epsg,
        "origin": origin.tolist(),
        "models": names,
        "photo_info": photo_info,
        "stats": stats,
        "timings": {
            k: {kk: vv for kk, vv in v.items() if kk != "cached"} for k, v in timings.items()
        },
    }
    (folder / SFM_MANIFEST).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    return SfmResult(
        key, folder, frame.epsg, origin, raw, photo_info, stats, cached=False, timings=timings
    )


def _map_and_store(
    folder: Path,
    images_dir: Path,
    photos: list[PhotoRecord],
    rel: np.ndarray,
    matches: _Level,
    settings: GeoreferenceSettings,
) -> tuple[list[pycolmap.Reconstruction], list[str]]:
    """The mapper on a copy of the matches' database with the local pose priors (``rel``);
    its models, largest first under the real names, stored as ``models/K/`` in ``folder``.
    Returns the models and their folder names."""
    db_path = folder / SFM_DATABASE
    shutil.copy2(matches.folder / SFM_DATABASE, db_path)
    _write_priors(db_path, photos, rel, settings)
    models_dir = folder / "models"
    models_dir.mkdir()
    raw: list[pycolmap.Reconstruction] = []
    if int(matches.manifest["verified_pairs"]) > 0:
        raw = _map(db_path, images_dir, models_dir / "raw", settings, len(photos))
    raw.sort(key=lambda r: r.num_reg_images(), reverse=True)
    # The models are stored (binary: any name) and returned under the real names.
    _real_names(raw, photos)
    names = []
    for k, rec in enumerate(raw):
        path = models_dir / str(k)
        path.mkdir()
        rec.write(str(path))
        names.append(str(k))
    shutil.rmtree(models_dir / "raw", ignore_errors=True)
    # The models hold everything later steps need; the database copy is not kept.
    db_path.unlink()
    return raw, names


def _photo_info(
    photos: list[PhotoRecord], m: dict[str, Any], feat_manifest: dict[str, Any]
) -> dict[str, dict[str, Any]]:
    """Per photo: keypoints, verified pairs, focal source and prior (diagnostics for statuses),
    from the matches' manifest ``m`` and the features' one."""
    keypoints = feat_manifest.get("keypoints", {})
    intrinsics = feat_manifest.get("intrinsics", {})
    return {
        p.image: {
            "keypoints": int(keypoints.get(p.image, 0)),
            "verified_pairs": int(m["verified"].get(p.image, 0)),
            "focal_source": intrinsics.get(p.image, {}).get("source"),
            "focal_px_prior": round(float(intrinsics.get(p.image, {}).get("focal_px", 0.0)), 2),
        }
        for p in photos
    }


def _mapping_stats(
    m: dict[str, Any],
    raw: list[pycolmap.Reconstruction],
    feat_manifest: dict[str, Any],
    matches: _Level,
    timings: dict[str, dict[str, Any]],
    map_step: dict[str, float],
) -> dict[str, Any]:
    """The SfM's statistics in the mapping manifest: pairs, view ranges, models, reuse, seconds."""
    return {
        "pairs": m["pairs"],
        "verified_pairs": m["verified_pairs"],
        "pairs_per_photo": m["pairs_per_photo"],
        "verified_per_photo_median": m["verified_per_photo_median"],
        "photos_below_min_verified": m["photos_below_min_verified"],
        "pair_rounds": m["rounds"],
        "view_range_m": {
            "source": m["range_source"],
            "pairs": m["range_pairs"],
            "median": m["range_median_m"],
            "min": m["range_min_m"],
            "max": m["range_max_m"],
        },
        "models": [r.num_reg_images() for r in raw],
        "camera_groups": feat_manifest.get("camera_groups"),
        "features_folder": m.get("features"),
        "matches_folder": matches.folder.name,
        "reused_features": bool(timings.get("extract", {}).get("cached")),
        "reused_matches": bool(timings.get("match", {}).get("cached")),
        # Kept for older readers (benchmarks): seconds per step.
        "features_s": timings.get("extract", {}).get("wall_s", 0.0),
        "matching_s": timings.get("match", {}).get("wall_s", 0.0),
        "mapping_s": map_step["wall_s"],
    }


def _write_priors(
    db_path: Path, photos: list[PhotoRecord], rel: np.ndarray, settings: GeoreferenceSettings
) -> None:
    """CARTESIAN local pose priors with the configured GPS covariance (replacing the
    extractor's WGS84 ones, whose covariance is undefined)."""
    db = pycolmap.Database.open(db_path)
    try:
        images = {im.name: im for im in db.read_all_images()}
        db.clear_pose_priors()
        cov = np.diag(
            [
                settings.gps_sigma_horizontal_m**2,
                settings.gps_sigma_horizontal_m**2,
                settings.gps_sigma_vertical_m**2,
            ]
        )
        alias = colmap_names(photos)
        for p, xyz in zip(photos, rel, strict=True):
            im = images.get(alias[p.image])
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


def mapper_options(
    settings: GeoreferenceSettings, n_photos: int
) -> pycolmap.IncrementalPipelineOptions:
    """Incremental mapper with GPS priors and the configured global-BA schedule."""
    opts = pycolmap.IncrementalPipelineOptions()
    opts.use_prior_position = True
    # GPS blunders (a stale fix) should not drag a whole model: robust prior loss.
    opts.use_robust_loss_on_prior_position = True
    opts.multiple_models = True
    opts.min_model_size = max(2, min(settings.min_model_size, n_photos))
    opts.num_threads = settings.mapper_num_threads
    opts.random_seed = settings.seed
    opts.extract_colors = False
    opts.mapper.init_min_num_inliers = (
        settings.mapper_init_min_inliers_few
        if n_photos < settings.mapper_few_photos
        else settings.mapper_init_min_inliers
    )
    # Global BA only when the model grew by this ratio (COLMAP: 1.1), capped iterations and
    # refinements; the GPS priors already hold the model, so fewer global BAs lose nothing.
    opts.ba_global_frames_ratio = settings.mapper_ba_ratio
    opts.ba_global_points_ratio = settings.mapper_ba_ratio
    opts.ba_global_max_num_iterations = settings.mapper_ba_max_iterations
    opts.ba_global_max_refinements = settings.mapper_ba_max_refinements
    opts.mapper.ba_global_ignore_redundant_points3D = settings.mapper_ignore_redundant_points
    return opts


def _map(
    db_path: Path, images_dir: Path, out: Path, settings: GeoreferenceSettings, n_photos: int
) -> list[pycolmap.Reconstruction]:
    out.mkdir(parents=True, exist_ok=True)
    min_size = max(2, min(settings.min_model_size, n_photos))
    log.info("georeference: %s mapping of %d photos", settings.mapper, n_photos)
    try:
        if settings.mapper == "global":
            gopts = pycolmap.GlobalPipelineOptions()
            gopts.min_model_size = min_size
            gopts.num_threads = settings.mapper_num_threads
            gopts.random_seed = settings.seed
            recs = pycolmap.global_mapping(db_path, images_dir, out, options=gopts)
        else:
            opts = mapper_options(settings, n_photos)
            # The mapper calls back once per registered photo: drive a progress bar with it.
            with _bar(n_photos, "registering photos", "photo") as bar:
                callback: Callable[[], None] = lambda: bar.update(1)  # noqa: E731
                recs = pycolmap.incremental_mapping(
                    db_path, images_dir, out, options=opts, next_image_callback=callback
                )
    except (RuntimeError, ValueError) as exc:
        # COLMAP raises on degenerate input (no initial pair) and on internal failures; this
        # is not a result to cache: the stage records the message and a rerun retries.
        raise MapperError(f"COLMAP's {settings.mapper} mapper failed: {exc}") from exc
    return [r for r in recs.values() if r.num_reg_images() >= 2]
