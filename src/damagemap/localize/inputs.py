"""Localize, step 1: join ingest, georeference and detect outputs into one record per photo.

Reads ``images.geojson`` (ingest), ``footprints.geojson`` and ``georeference.json``
(georeference: status, footprint, pixel -> local homography, the DEM camera) and
``detections.json`` (detect or any other detector), by image name.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import shapely
from shapely.geometry import Polygon
from shapely.geometry.base import BaseGeometry

from damagemap.camera import CameraModel
from damagemap.config import LocalizeSettings, Settings
from damagemap.dem import Dem, Surface
from damagemap.errors import ConfigError, InputError
from damagemap.geo import LocalFrame, read_geojson
from damagemap.ingest import load_photos
from damagemap.polygons import polygonal, repair
from damagemap.progress import log
from damagemap.statuses import GRID_STATUSES, STATUS_IGNORED, STATUS_USED
from damagemap.workdir import WorkDir

#: Name of estimate (c) per detector method (``detections.json`` ``model.method``); a
#: detections file without a known method was made by another detector.
ESTIMATE_C_LABELS = {"segment": "SfM + segment", "cam": "SfM + CAM"}
IMPORTED_DETECTIONS_LABEL = "SfM + detections"


def estimate_c_label(model: Mapping[str, Any] | None) -> str:
    """The name of estimate (c) for the detector that wrote ``model`` (detections.json)."""
    method = model.get("method") if isinstance(model, Mapping) else None
    return ESTIMATE_C_LABELS.get(str(method), IMPORTED_DETECTIONS_LABEL)


@dataclass
class PhotoInput:
    """Everything localize knows about one photo, joined from the three input files."""

    image: str
    ingest_status: str
    lon: float | None = None
    lat: float | None = None
    width: int | None = None
    height: int | None = None
    #: Georeference status, or None when SfM did not register the photo.
    footprint_status: str | None = None
    #: Why SfM left the photo out (georeference.json status, e.g. no_overlap) when it has no
    #: footprint.
    sfm_status: str | None = None
    #: Footprint in the local frame (None when null, e.g. a dropped horizon photo).
    footprint: BaseGeometry | None = None
    homography: np.ndarray | None = None
    area_km2: float | None = None
    aspect_ratio: float | None = None
    inlier_ratio: float | None = None
    #: Detection (None fields = the photo is not in detections.json).
    probability: float | None = None
    is_damage: bool | None = None
    #: Damage polygons in full-resolution pixel coordinates.
    pixel_polygons: list[Polygon] = field(default_factory=list)
    #: Why a detection or footprint could not be used (recorded, never raised).
    problems: list[str] = field(default_factory=list)
    #: The registered camera (local frame) and the DEM as its ground, when the run used a
    #: DEM: damage polygons are then ray-cast onto the terrain instead of the homography.
    camera: CameraModel | None = None
    surface: Surface | None = None

    @property
    def used(self) -> bool:
        """Georeferenced and kept by the footprint filters (the paper's "used" photos)."""
        return (
            self.footprint_status == STATUS_USED
            and self.footprint is not None
            and self.homography is not None
        )

    @property
    def damage(self) -> bool:
        return bool(self.is_damage)


@dataclass
class LocalizeInputs:
    frame: LocalFrame
    photos: list[PhotoInput]
    model: dict[str, Any]
    #: Names in footprints/detections that ingest does not list (ignored, counted).
    unknown_images: list[str]
    #: images.geojson entries ingest listed as ``ignored`` (not photos): left out of
    #: ``photos``, of every layer and of the photo counts; only counted.
    ignored: list[str] = field(default_factory=list)


def recorded_settings(work: WorkDir) -> LocalizeSettings:
    """The localize settings the run in ``work`` recorded (``OUT/config.toml``), for the later
    stages that read its inputs again; the defaults when there is no readable record."""
    if work.config_toml.exists():
        try:
            return Settings.load(work.config_toml).localize
        except ConfigError as exc:
            log.warning("%s unreadable (%s); default localize settings", work.config_toml, exc)
    return LocalizeSettings()


def load_inputs(work: WorkDir, settings: LocalizeSettings | None = None) -> LocalizeInputs:
    """Join images.geojson, footprints.geojson and detections.json by image name.

    Entries ingest listed as ``ignored`` (not photos: a .txt, a sub-folder not searched) are
    not photos here: only their names are kept (``ignored``), for the counts. ``settings``:
    the localize stage's; None = those the run recorded (:func:`recorded_settings`).
    """
    if settings is None:
        settings = recorded_settings(work)
    records = load_photos(work)
    ignored = [p.image for p in records if p.status == STATUS_IGNORED]
    photos = {
        p.image: PhotoInput(
            image=p.image,
            ingest_status=p.status,
            lon=p.lon,
            lat=p.lat,
            width=p.width,
            height=p.height,
        )
        for p in records
        if p.status != STATUS_IGNORED
    }
    if not work.footprints_geojson.exists():
        raise InputError(f"{work.footprints_geojson} not found: run 'damagemap georeference' first")
    fp_features = read_geojson(work.footprints_geojson)
    frame = local_frame_for(work, fp_features)
    unknown = _join_footprints(photos, fp_features, frame)
    # Photos SfM did not register have no footprint; georeference.json says why.
    georef = work.read_json(work.georeference_json) if work.georeference_json.exists() else {}
    _attach_dem(photos, fp_features, georef, frame)
    _join_sfm_status(photos, georef)
    model, missing = _join_detections(work, photos, settings.default_probability_threshold)
    return LocalizeInputs(
        frame,
        sorted(photos.values(), key=lambda p: p.image),
        model,
        sorted(set(unknown + missing)),
        sorted(ignored),
    )


def photo_problems(work: WorkDir) -> dict[str, list[str]]:
    """Why each photo's detection or footprint could not be fully used (``report.json``)."""
    return {p.image: p.problems for p in load_inputs(work).photos if p.problems}


def local_frame_for(work: WorkDir, footprint_features: list[dict[str, Any]]) -> LocalFrame:
    """The run's local CRS: the footprints' ``crs``, else the UTM zone of the photos."""
    codes = Counter(
        str(f.get("properties", {}).get("crs"))
        for f in footprint_features
        if f.get("properties", {}).get("crs")
    )
    if codes:
        code = codes.most_common(1)[0][0]
        if len(codes) > 1:
            log.warning("localize: footprints name several CRSs %s; using %s", sorted(codes), code)
        try:
            return LocalFrame(int(code.upper().removeprefix("EPSG:")))
        except ValueError:
            raise InputError(
                f"{work.footprints_geojson}: unsupported crs {code!r} (expected EPSG:326xx/327xx)"
            ) from None
    located = [p for p in load_photos(work) if p.ok and p.lon is not None and p.lat is not None]
    return LocalFrame.for_points(
        [p.lon for p in located if p.lon is not None], [p.lat for p in located if p.lat is not None]
    )


def _join_footprints(
    photos: dict[str, PhotoInput], fp_features: list[dict[str, Any]], frame: LocalFrame
) -> list[str]:
    """Georeference status, footprint (local frame) and homography of each photo; returns the
    names ingest does not list."""
    unknown: list[str] = []
    for feat in fp_features:
        props = feat.get("properties") or {}
        name = props.get("image")
        photo = photos.get(str(name)) if name is not None else None
        if photo is None:
            unknown.append(str(name))
            continue
        photo.footprint_status = str(props.get("status"))
        photo.homography = _homography(props.get("homography"))
        if photo.homography is None and photo.footprint_status in GRID_STATUSES:
            photo.problems.append("footprint has no valid 3x3 homography")
        geom = feat.get("geometry")
        if geom:
            local = frame.geometry_to_local(shapely.geometry.shape(geom))
            local = polygonal(local) if local.is_valid else repair(local)
            photo.footprint = None if local.is_empty else local
        photo.area_km2 = float_or_none(props.get("area_km2"))
        photo.aspect_ratio = float_or_none(props.get("aspect_ratio"))
        photo.inlier_ratio = float_or_none(props.get("inlier_ratio"))
    return unknown


def _join_sfm_status(photos: dict[str, PhotoInput], georef: Any) -> None:
    """Why SfM left a photo without footprint out (georeference.json ``images`` status)."""
    entries = georef.get("images") if isinstance(georef, dict) else None
    for entry in entries if isinstance(entries, list) else []:
        photo = photos.get(str(entry.get("image"))) if isinstance(entry, dict) else None
        if photo is not None and photo.footprint_status is None and entry.get("status"):
            photo.sfm_status = str(entry["status"])


def _join_detections(
    work: WorkDir, photos: dict[str, PhotoInput], fallback_threshold: float
) -> tuple[dict[str, Any], list[str]]:
    """Decision, probability and pixel polygons of each photo; returns the detector's
    ``model`` and the names ingest does not list. An entry with a probability and no
    decision is damage at the model's threshold, else at ``fallback_threshold``."""
    detections = work.read_json(work.detections_json)
    if not isinstance(detections, dict) or not isinstance(detections.get("images"), list):
        raise InputError(
            f"{work.detections_json} has no 'images' list (see the detections.json schema)"
        )
    model = detections.get("model") if isinstance(detections.get("model"), dict) else {}
    assert isinstance(model, dict)
    model_threshold = float_or_none(model.get("threshold"))
    threshold = model_threshold if model_threshold is not None else fallback_threshold
    unknown: list[str] = []
    for entry in detections["images"]:
        if not isinstance(entry, dict) or "image" not in entry:
            continue
        photo = photos.get(str(entry["image"]))
        if photo is None:
            unknown.append(str(entry["image"]))
            continue
        _apply_detection(photo, entry, threshold)
    return model, unknown


def _apply_detection(photo: PhotoInput, entry: dict[str, Any], threshold: float) -> None:
    """One detections.json entry onto its photo (polygons scaled to the photo's pixels)."""
    photo.probability = float_or_none(entry.get("probability"))
    is_damage = entry.get("is_damage")
    if isinstance(is_damage, bool):
        photo.is_damage = is_damage
    elif photo.probability is not None:
        # No decision given: the model's threshold (localize.default_probability_threshold
        # without one).
        photo.is_damage = photo.probability >= threshold
    else:
        photo.is_damage = False
        photo.problems.append("detection has neither is_damage nor probability")
    sx = sy = 1.0
    det_w, det_h = entry.get("width"), entry.get("height")
    sized = isinstance(det_w, int) and isinstance(det_h, int) and det_w > 0 and det_h > 0
    if sized and photo.width and photo.height and (det_w, det_h) != (photo.width, photo.height):
        # Polygons traced on a resized copy: scale them to the photo's pixels, which
        # is what the homography expects.
        sx, sy = photo.width / float(det_w), photo.height / float(det_h)  # type: ignore[arg-type]
        photo.problems.append(
            f"detections measured on {det_w}x{det_h}, scaled to {photo.width}x{photo.height}"
        )
    if photo.width is None and isinstance(det_w, int) and isinstance(det_h, int):
        photo.width, photo.height = det_w, det_h
    bad = 0
    for raw in entry.get("polygons") or []:
        poly = _pixel_polygon(raw)
        if poly is None:
            bad += 1
            continue
        if (sx, sy) != (1.0, 1.0):
            poly = shapely.affinity.scale(poly, sx, sy, origin=(0, 0))
        photo.pixel_polygons.append(poly)
    if bad:
        photo.problems.append(f"{bad} unreadable polygon(s) skipped")


def _attach_dem(
    photos: dict[str, PhotoInput],
    fp_features: list[dict[str, Any]],
    georef: Any,
    frame: LocalFrame,
) -> None:
    """With a DEM run (georeference.json ``dem``), give each photo its camera and terrain."""
    info = georef.get("dem") if isinstance(georef, dict) else None
    if not isinstance(info, dict) or not info.get("path"):
        return
    dem: Dem | None = None
    for feat in fp_features:
        props = feat.get("properties") or {}
        photo = photos.get(str(props.get("image")))
        offset = float_or_none(props.get("dem_offset_m"))
        if photo is None or not isinstance(props.get("camera"), dict) or offset is None:
            continue
        try:
            camera = CameraModel.from_json(props["camera"])
        except (KeyError, TypeError, ValueError) as exc:
            photo.problems.append(f"unreadable camera ({exc}); homography used")
            continue
        if dem is None:
            # The georeference stage read this file; gone or changed since is the user's to fix.
            dem = Dem(str(info["path"]), frame.epsg)
        photo.camera = camera
        photo.surface = Surface.from_dem(dem, offset_z=offset)


def _homography(value: Any) -> np.ndarray | None:
    try:
        h = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    if h.shape != (3, 3) or not np.all(np.isfinite(h)) or abs(np.linalg.det(h)) < 1e-300:
        return None
    return h


def _pixel_polygon(raw: Any) -> Polygon | None:
    """A detections.json polygon ({"exterior", "holes"}) as a valid shapely polygon."""
    if not isinstance(raw, dict):
        return None
    try:
        exterior = np.asarray(raw.get("exterior", []), dtype=float)
        holes = [np.asarray(h, dtype=float) for h in raw.get("holes", []) or []]
    except (TypeError, ValueError):
        return None
    if exterior.ndim != 2 or exterior.shape[0] < 3 or exterior.shape[1] != 2:
        return None
    if not np.all(np.isfinite(exterior)):
        return None
    holes = [
        h
        for h in holes
        if h.ndim == 2 and h.shape[0] >= 3 and h.shape[1] == 2 and np.all(np.isfinite(h))
    ]
    poly = Polygon(exterior, holes)
    if not poly.is_valid:
        # Traced contours can self-touch; make_valid keeps every covered pixel.
        poly = repair(poly)  # type: ignore[assignment]
    return poly if not poly.is_empty else None


def float_or_none(value: Any) -> float | None:
    """A finite number as float; anything else (bool, text, NaN, inf) as None."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    return float(value) if math.isfinite(value) else None
