"""One typed settings tree with documented defaults.

Every threshold the method uses lives here, grouped by stage. Values come from the defaults
below, then an optional TOML file (same section and key names), then CLI overrides
(``--set section.key=value`` or a command's own flags). A run writes the settings it used to
``OUT/config.toml``; each stage's completion marker stores the hash of its own section so a
changed setting redoes that stage and the ones after it.

Each section validates itself in ``__post_init__`` (like COLMAP's options ``Check()``), so a
bad TOML value is reported with its name instead of failing deep inside a stage.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any, Literal, TypeVar

from damagemap.errors import ConfigError

_T = TypeVar("_T")


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ConfigError(message)


# -- field metadata -------------------------------------------------------------------------
#: The three SfM cache levels (``OUT/sfm/features-KEY/``, ``matches-KEY/``, ``cache-KEY/``), in
#: order: a field marked with one is part of that level's key (and so of every level below).
SFM_LEVELS = ("features", "matches", "mapping")
#: Metadata key: the SfM cache level a georeference field changes (one of SFM_LEVELS).
SFM_LEVEL = "sfm_level"
#: Metadata key: an earlier level the field changes too, whose key holds it only when it
#: differs from its default (the default keys predate the finding).
SFM_ALSO_LEVEL = "sfm_also_level"
#: Metadata key: the field came after the keys it belongs to were fixed, so it enters a key
#: (an SfM cache key, a stage's settings hash) only when it differs from its default: the
#: keys of the default settings stay those of older versions (their caches are reused).
KEYED_WHEN_CHANGED = "keyed_when_changed"


def sfm(level: str, *, added: bool = False, also: str | None = None) -> dict[str, Any]:
    """Field metadata: the field changes the SfM cache level ``level`` (``added``: see
    :data:`KEYED_WHEN_CHANGED`; ``also``: see :data:`SFM_ALSO_LEVEL`)."""
    assert level in SFM_LEVELS and also in (None, *SFM_LEVELS), (level, also)
    return {SFM_LEVEL: level, KEYED_WHEN_CHANGED: added, SFM_ALSO_LEVEL: also}


#: Field metadata of a setting added after its section's stage key was fixed (not SfM).
ADDED = {KEYED_WHEN_CHANGED: True}
#: Metadata key: the field says only how the work is run (threads, workers), never what it
#: computes, so no key holds it: changing it reuses every cached result.
HOW_ONLY = "how_only"
#: Field metadata of such a setting.
HOW = {HOW_ONLY: True}


@dataclass
class IngestSettings:
    """Reading photos and their GPS tags."""

    #: File extensions (case-insensitive) treated as photos (EXIF is read from all of them,
    #: from PNG's eXIf chunk too). Other files are listed with the status "ignored".
    extensions: list[str] = field(
        default_factory=lambda: [".jpg", ".jpeg", ".png", ".tif", ".tiff"]
    )
    #: Search sub-folders too (symbolic links to folders are followed, once).
    recursive: bool = True
    #: Skip photos whose bytes repeat an earlier photo (same SHA-256).
    skip_duplicates: bool = True
    #: Largest photo (width x height, pixels) decoded; a bigger one is "unreadable". The
    #: default admits 100-megapixel aerial frames; it is also Pillow's decompression-bomb
    #: limit while ingest reads (Pillow refuses to open twice it).
    max_pixels: int = 150_000_000
    #: A photo smaller than this many bytes per megapixel its header claims is "unreadable"
    #: (a damaged or forged header: a 3.7 KB JPEG claiming 12000 x 12000 would make detect
    #: allocate 1.1 GB). Even a blank frame needs more: ~4000 B/MP as JPEG, ~1300 as 8-bit
    #: PNG, ~130 as 1-bit PNG.
    min_bytes_per_megapixel: float = 100.0

    def __post_init__(self) -> None:
        _check(len(self.extensions) > 0, "ingest.extensions must not be empty")
        _check(
            isinstance(self.max_pixels, int) and self.max_pixels >= 1,
            "ingest.max_pixels must be a positive number of pixels",
        )
        _check(
            math.isfinite(self.min_bytes_per_megapixel) and self.min_bytes_per_megapixel >= 0,
            "ingest.min_bytes_per_megapixel must be a finite number >= 0",
        )
        # A leading dot keeps the scan and the stage key's folder signature in agreement.
        _check(
            all(len(e) > 1 and e.startswith(".") for e in self.extensions),
            "ingest.extensions must look like .jpg (with the dot)",
        )


@dataclass
class GeoreferenceSettings:
    """Structure from motion with GPS priors, the upright ground plane and homographies."""

    #: SIFT runs on the photos downscaled to at most this long side (pixels). 1600 before
    #: issue 12 took 8x the extraction time for the same registrations.
    sift_max_image_size: int = field(default=1024, metadata=sfm("features"))
    #: Maximum SIFT features per photo.
    sift_max_num_features: int = field(default=4096, metadata=sfm("features"))
    #: SIFT's first octave: -1 upsamples the photo 2x first (COLMAP's default, ~4x slower),
    #: 0 starts at the photo's own resolution.
    sift_first_octave: int = field(default=0, metadata=sfm("features"))
    #: SIFT peak (contrast) threshold; below COLMAP's 0.0067 so low-texture photos (fields,
    #: water) keep enough keypoints at octave 0 (a seneca photo went 891 -> 3727).
    sift_peak_threshold: float = field(default=0.003, metadata=sfm("features"))
    #: Pair each photo with this many following photos in capture order (these pairs also
    #: measure how far each photo sees, which sets the GPS pairing radius).
    sequential_overlap: int = field(default=3, metadata=sfm("matches"))
    #: GPS pairing radius = factor x (view range of one photo + of the other), where a view
    #: range is the 90th-percentile distance to the ground it sees, measured on the
    #: capture-order pairs (no ground elevation needed): farther apart, they cannot overlap.
    gps_radius_factor: float = field(default=1.0, metadata=sfm("matches"))
    #: Never pair photos farther apart than this (metres), whatever the view range.
    gps_radius_max_m: float = field(default=3000.0, metadata=sfm("matches"))
    #: GPS neighbours per photo, best estimated view overlap first (besides capture order).
    gps_max_neighbors: int = field(default=5, metadata=sfm("matches"))
    #: A photo with fewer verified pairs than this after the first two rounds gets ...
    pair_min_verified: int = field(default=3, metadata=sfm("matches"))
    #: ... this many more candidate pairs (the next best by view overlap).
    pair_extra_neighbors: int = field(default=6, metadata=sfm("matches"))
    #: A pair counts as verified (an edge of the view graph; a capture-order pair that may
    #: measure view ranges) with at least this many geometrically verified inlier matches.
    pair_min_inliers: int = field(default=15, metadata=sfm("matches", added=True))
    #: A photo's view range is this percentile of the distances to the points a verified
    #: capture-order pair triangulates (the median over its pairs) ...
    view_range_percentile: float = field(default=90.0, metadata=sfm("matches", added=True))
    #: ... from pairs whose GPS baseline is at least this many ``gps_sigma_horizontal_m``
    #: (a shorter one cannot scale the pair's relative pose).
    view_range_min_baseline_sigmas: float = field(default=2.0, metadata=sfm("matches", added=True))
    #: A photo's measured view range is kept within this factor of the flight's median (one
    #: bad pair should not make a photo see 10x farther than its flight).
    view_range_max_factor: float = field(default=3.0, metadata=sfm("matches", added=True))
    #: A verified capture-order pair measures a view range only when it triangulates at least
    #: this many points in front of both cameras (fewer give no stable percentile).
    view_range_min_points: int = field(default=8, metadata=sfm("matches", added=True))
    #: When no pair measured the view ranges: the camera height (metres) above the ground
    #: assumed without ``ground_elevation_m``, and the least height taken either way.
    assumed_height_m: float = field(default=150.0, metadata=sfm("matches", added=True))
    min_height_m: float = field(default=30.0, metadata=sfm("matches", added=True))
    #: ... and the view range such a height gives: the distance to the far edge of a view
    #: tilted this many degrees off nadir (an oblique photo sees far), its ray capped at
    #: ``assumed_max_ray_deg`` off nadir.
    assumed_tilt_deg: float = field(default=45.0, metadata=sfm("matches", added=True))
    assumed_max_ray_deg: float = field(default=80.0, metadata=sfm("matches", added=True))
    #: Assumed horizontal GPS error (1 sigma, metres) of the position priors. It is also the
    #: unit of ``view_range_min_baseline_sigmas`` and ``gps_outlier_sigmas``.
    gps_sigma_horizontal_m: float = field(default=4.0, metadata=sfm("mapping", also="matches"))
    #: Assumed vertical GPS error (1 sigma, metres) of the position priors.
    gps_sigma_vertical_m: float = field(default=8.0, metadata=sfm("mapping"))
    #: Ground height (metres, same datum as the EXIF altitude) when neither SfM nor a DEM gives it;
    #: None = estimate from the reconstruction. Pairing uses it only when no capture-order
    #: pair could measure the view range (else it assumes 150 m above the ground).
    ground_elevation_m: float | None = field(default=None, metadata=sfm("matches"))
    #: "incremental" (COLMAP's default, robust) or "global" (GLOMAP-style, faster on long flights).
    mapper: Literal["incremental", "global"] = field(default="incremental", metadata=sfm("mapping"))
    #: Incremental mapper: a global bundle adjustment runs when the model grew by this ratio
    #: in photos or points since the last one (COLMAP's default 1.1: many more global BAs).
    mapper_ba_ratio: float = field(default=1.4, metadata=sfm("mapping"))
    #: Iterations of each global bundle adjustment (-1 = until converged, COLMAP's default).
    mapper_ba_max_iterations: int = field(default=30, metadata=sfm("mapping"))
    #: Retriangulate-and-adjust rounds of each global bundle adjustment (COLMAP: 5).
    mapper_ba_max_refinements: int = field(default=2, metadata=sfm("mapping"))
    #: Global BA skips 3D points that add no coverage (COLMAP's option; off by default there).
    mapper_ignore_redundant_points: bool = field(default=True, metadata=sfm("mapping"))
    #: Incremental mapper: its initial pair needs this many verified inliers (COLMAP: 100) ...
    mapper_init_min_inliers: int = field(default=100, metadata=sfm("mapping", added=True))
    #: ... or this many in a flight (or tile) of fewer than ``mapper_few_photos`` photos.
    mapper_init_min_inliers_few: int = field(default=50, metadata=sfm("mapping", added=True))
    mapper_few_photos: int = field(default=10, metadata=sfm("mapping", added=True))
    #: Flights with more usable photos than this are cut into tiles by GPS, each its own SfM
    #: with GPS priors (georegistered on its own, no merge), each photo kept from the tile
    #: where it is most central. 0 = never tile.
    tile_min_photos: int = 400
    #: Photos per tile core (the photos a tile owns), before the overlap is added.
    tile_size: int = 180
    #: Each tile also takes the nearest photos outside its core, this share of the core.
    tile_overlap: float = 0.25
    #: A photo that several tiles register keeps, among the tiles whose model has at least
    #: this share of the largest of their models' photos, the one where it is most central (a
    #: tile that cut its line short registers it in a small, weaker model).
    tile_min_model_share: float = field(default=0.5, metadata=ADDED)
    #: A track is near-collinear when the ratio of the 2nd to 1st principal axis of the GPS
    #: positions is below this; then the roll about the flight line is fixed by the ground plane.
    collinearity_ratio: float = 0.1
    #: RANSAC inlier distance (metres) for the ground plane fit to the 3D points.
    plane_ransac_threshold_m: float = 2.0
    #: RANSAC iterations (3-point samples) of the ground-plane fit.
    plane_ransac_iterations: int = field(default=500, metadata=ADDED)
    #: GPS blunders: a photo whose registered position lies farther from its GPS fix than
    #: this many sigmas (``gps_sigma_horizontal_m``, or the residuals' robust spread when
    #: larger) is left out of the similarity fit; also the "plain" registration's RANSAC
    #: threshold in units of ``gps_sigma_horizontal_m``.
    gps_outlier_sigmas: float = field(default=3.0, metadata=ADDED)
    #: Most rounds of that rejection (each refits the similarity to the photos kept).
    gps_outlier_rounds: int = field(default=3, metadata=ADDED)
    #: RANSAC reprojection threshold (pixels, full resolution) for the per-photo homography.
    homography_ransac_px: float = 8.0
    #: Most RANSAC iterations, and the confidence, of the per-photo homography (OpenCV's).
    homography_ransac_iterations: int = field(default=5000, metadata=ADDED)
    homography_ransac_confidence: float = field(default=0.999, metadata=ADDED)
    #: Keep a photo when at least this share of its 2D-3D correspondences are homography inliers.
    min_inlier_ratio: float = 0.2
    #: Minimum number of 2D-3D correspondences to fit a homography at all.
    min_correspondences: int = 12
    #: gamma_area: footprints larger than this (km2) are filtered (paper's final choice: 5).
    max_footprint_area_km2: float = 5.0
    #: gamma_aspect: footprints whose minimum rotated rectangle is more elongated are filtered.
    max_footprint_aspect: float = 4.0
    #: "drop" photos whose border crosses the horizon (the paper) or "clip" them below
    #: ``clip_min_depression_deg`` and within ``clip_max_range_m``.
    horizon: Literal["drop", "clip"] = "drop"
    clip_min_depression_deg: float = 10.0
    clip_max_range_m: float = 3000.0
    #: DEM GeoTIFF (any CRS, heights in metres) used instead of the fitted plane: footprints
    #: and damage polygons are ray-cast onto it. None = the plane.
    dem: str | None = None
    #: DEM runs: most rounds of levelling the model on the DEM (turn off the residual
    #: gradient of its points' heights, refit yaw + scale + translation to GPS); it stops
    #: sooner once that gradient is below 0.001 degrees.
    dem_tie_max_rounds: int = field(default=4, metadata=ADDED)
    #: Threads for COLMAP's feature extraction (-1 = all cores; the photos' database ids do
    #: not depend on it).
    num_threads: int = -1
    #: Threads of COLMAP's matching and pair verification (-1 = all cores). 1 gives the same
    #: matches on every run: with 2, its approximate (FLANN) matcher gave other matches in 2
    #: of the 642 matched pairs of two Seneca runs, and the models drifted by ~1 m from there
    #: (``benchmarks/sfm_repeatability.py``). On 1 thread
    #: matching takes ~1.5x the wall time (``run`` gives the other core to detect).
    match_num_threads: int = field(default=1, metadata=ADDED)
    #: Threads of the mapper and its bundle adjustments (-1 = all cores). 1 gives the same
    #: model on every run of the same matches: with 2, Ceres' parallel sums ended 1 of 6
    #: mapping runs of a 40-photo flight on another floating-point result (0.18 m apart).
    #: Mapping is mostly serial (Seneca: 21 s wall for 25 CPU-s on 2 threads, 20 s on 1).
    mapper_num_threads: int = field(default=1, metadata=ADDED)
    #: SfM units (the GPS tiles of a large flight) run side by side in threads, at most this
    #: many at once (0 = one per core), giving the cores that one-thread matching and mapping
    #: leave idle to another tile (memory: one tile's SfM per worker). 1 (one after the other)
    #: gives the same bytes on every run; side by side COLMAP's matcher gave other matches in
    #: 4 of ~13 000 pairs of a 1600-photo flight (181 footprints moved, IoU >= 0.998) for
    #: ~15 % less wall time (README, issue 12), so it is opt-in, like ``match_num_threads``.
    unit_workers: int = field(default=1, metadata=HOW)
    #: Random seed for RANSAC and COLMAP (the mapper's and the pair verification's).
    seed: int = field(default=0, metadata=sfm("mapping", also="matches"))
    #: Smallest connected model (registered photos) the mapper keeps; smaller ones are dropped.
    min_model_size: int = field(default=3, metadata=sfm("mapping"))
    #: Where "up" comes from. "plane" (the paper): always the normal of the ground plane fitted
    #: to the 3D points, then only yaw + scale + translation are fitted to GPS. "auto": the
    #: plane only for near-collinear tracks (see collinearity_ratio) or when the full 7-DOF GPS
    #: similarity tilts the plane by more than max_plane_tilt_deg; otherwise that similarity.
    #: "plane" is the default because the 8 m vertical GPS error tilts the full similarity
    #: even on well-spread flights (benchmarks/georeference.py, two-line flight).
    up_vector: Literal["plane", "auto"] = "plane"
    max_plane_tilt_deg: float = 10.0
    #: After georegistration, refine with a pose-prior bundle adjustment (GPS priors), then
    #: re-impose the vertical up-vector. Off by default: it changed no benchmark number by
    #: more than 1 cm (the mapper's final BA already uses the same GPS priors).
    refine_bundle_adjustment: bool = False
    #: Most solver (Ceres) iterations of that refinement.
    refine_ba_max_iterations: int = field(default=50, metadata=ADDED)
    #: "upright" (ground plane + up-vector, the paper's method) or "plain" (only pycolmap's
    #: align_reconstruction_to_locations similarity to GPS; kept as the benchmark baseline).
    registration: Literal["upright", "plain"] = "upright"

    def __post_init__(self) -> None:
        self._check_sfm()
        self._check_tiles()
        self._check_registration()
        self._check_footprints()
        self._check_gps_and_modes()
        self._check_pairs_and_view_range()
        self._check_later_additions()

    def _check_sfm(self) -> None:
        """SIFT features, pair selection and the mapper's bundle adjustment."""
        _check(self.sift_max_image_size >= 200, "georeference.sift_max_image_size must be >= 200")
        _check(self.min_model_size >= 2, "georeference.min_model_size must be >= 2")
        _check(self.sift_first_octave in (-1, 0, 1), "georeference.sift_first_octave: -1, 0 or 1")
        _check(self.sift_peak_threshold > 0, "georeference.sift_peak_threshold must be > 0")
        _check(self.sift_max_num_features >= 100, "georeference.sift_max_num_features >= 100")
        _check(self.sequential_overlap >= 1, "georeference.sequential_overlap must be >= 1")
        _check(self.gps_max_neighbors >= 0, "georeference.gps_max_neighbors must be >= 0")
        _check(self.gps_radius_factor > 0, "georeference.gps_radius_factor must be > 0")
        _check(self.pair_min_verified >= 0, "georeference.pair_min_verified must be >= 0")
        _check(self.pair_extra_neighbors >= 0, "georeference.pair_extra_neighbors must be >= 0")
        _check(self.mapper_ba_ratio >= 1.0, "georeference.mapper_ba_ratio must be >= 1")
        _check(self.unit_workers >= 0, "georeference.unit_workers must be >= 0")
        for name in ("match_num_threads", "mapper_num_threads"):
            threads = getattr(self, name)
            _check(threads == -1 or threads >= 1, f"georeference.{name} must be -1 or >= 1")
        _check(
            self.mapper_ba_max_iterations == -1 or self.mapper_ba_max_iterations >= 1,
            "georeference.mapper_ba_max_iterations must be -1 or >= 1",
        )
        _check(self.mapper_ba_max_refinements >= 1, "georeference.mapper_ba_max_refinements >= 1")

    def _check_tiles(self) -> None:
        """Tiling of large flights."""
        _check(self.tile_min_photos >= 0, "georeference.tile_min_photos must be >= 0")
        _check(self.tile_size >= 4, "georeference.tile_size must be >= 4")
        _check(0.0 <= self.tile_overlap < 1.0, "georeference.tile_overlap must be in [0, 1)")

    def _check_registration(self) -> None:
        """The registration method, the up-vector and the ground plane."""
        _check(
            self.registration in ("upright", "plain"), "georeference.registration: upright|plain"
        )
        _check(self.up_vector in ("plane", "auto"), "georeference.up_vector: plane|auto")
        _check(
            0 < self.max_plane_tilt_deg < 90, "georeference.max_plane_tilt_deg must be in (0, 90)"
        )
        _check(
            self.plane_ransac_threshold_m > 0, "georeference.plane_ransac_threshold_m must be > 0"
        )

    def _check_footprints(self) -> None:
        """Per-photo homographies, horizon clipping and the footprint filters."""
        _check(self.min_correspondences >= 4, "georeference.min_correspondences must be >= 4")
        _check(
            0 < self.clip_min_depression_deg < 90,
            "georeference.clip_min_depression_deg must be in (0, 90)",
        )
        _check(self.clip_max_range_m > 0, "georeference.clip_max_range_m must be > 0")
        _check(
            0.0 <= self.min_inlier_ratio <= 1.0, "georeference.min_inlier_ratio must be in [0, 1]"
        )
        _check(self.max_footprint_area_km2 > 0, "georeference.max_footprint_area_km2 must be > 0")
        _check(self.max_footprint_aspect >= 1, "georeference.max_footprint_aspect must be >= 1")
        _check(self.homography_ransac_px > 0, "georeference.homography_ransac_px must be > 0")

    def _check_gps_and_modes(self) -> None:
        """GPS noise, the mapper and horizon choices, the collinearity test."""
        _check(self.gps_sigma_horizontal_m > 0, "georeference.gps_sigma_horizontal_m must be > 0")
        _check(self.gps_sigma_vertical_m > 0, "georeference.gps_sigma_vertical_m must be > 0")
        _check(self.mapper in ("incremental", "global"), "georeference.mapper: incremental|global")
        _check(self.horizon in ("drop", "clip"), "georeference.horizon must be drop or clip")
        _check(0 < self.collinearity_ratio < 1, "georeference.collinearity_ratio must be in (0, 1)")

    def _check_pairs_and_view_range(self) -> None:
        """Pair verification, the view range, GPS blunder rounds and flight heights."""
        _check(self.pair_min_inliers >= 1, "georeference.pair_min_inliers must be >= 1")
        _check(self.view_range_max_factor >= 1, "georeference.view_range_max_factor must be >= 1")
        _check(
            0 < self.view_range_percentile <= 100,
            "georeference.view_range_percentile must be in (0, 100]",
        )
        _check(
            self.view_range_min_baseline_sigmas >= 0,
            "georeference.view_range_min_baseline_sigmas must be >= 0",
        )
        _check(self.gps_outlier_rounds >= 0, "georeference.gps_outlier_rounds must be >= 0")
        _check(self.assumed_height_m > 0, "georeference.assumed_height_m must be > 0")
        _check(self.min_height_m > 0, "georeference.min_height_m must be > 0")

    def _check_later_additions(self) -> None:
        """Settings added later: mapper initialisation, RANSAC and solver limits,
        the assumed view geometry, tile model share and DEM levelling rounds."""
        _check(
            self.mapper_init_min_inliers >= 1 and self.mapper_init_min_inliers_few >= 1,
            "georeference.mapper_init_min_inliers(_few) must be >= 1",
        )
        _check(self.mapper_few_photos >= 0, "georeference.mapper_few_photos must be >= 0")
        _check(self.plane_ransac_iterations >= 1, "georeference.plane_ransac_iterations >= 1")
        _check(self.gps_outlier_sigmas > 0, "georeference.gps_outlier_sigmas must be > 0")
        _check(
            self.homography_ransac_iterations >= 1,
            "georeference.homography_ransac_iterations must be >= 1",
        )
        _check(
            0 < self.homography_ransac_confidence < 1,
            "georeference.homography_ransac_confidence must be in (0, 1)",
        )
        _check(self.refine_ba_max_iterations >= 1, "georeference.refine_ba_max_iterations >= 1")
        _check(self.view_range_min_points >= 1, "georeference.view_range_min_points must be >= 1")
        _check(
            0 <= self.assumed_tilt_deg < 90 and 0 < self.assumed_max_ray_deg < 90,
            "georeference.assumed_tilt_deg / assumed_max_ray_deg must be in [0, 90) degrees",
        )
        _check(
            0 <= self.tile_min_model_share <= 1,
            "georeference.tile_min_model_share must be in [0, 1]",
        )
        _check(self.dem_tie_max_rounds >= 1, "georeference.dem_tie_max_rounds must be >= 1")


@dataclass
class DetectSettings:
    """Flood classification and class activation maps."""

    #: Model file (.safetensors with a .json beside it); "default" = the shipped FloodNet model.
    model: str = "default"
    #: Photos are resized (keeping aspect ratio) so the long side is this many pixels.
    long_side: int = 448
    #: Photos per inference batch.
    batch_size: int = 4
    #: Probability above which a photo counts as damaged; None = the model's own threshold.
    threshold: float | None = None
    #: "cam" (classifier + class activation map, the paper's), "segment" (a pixel head trained
    #: on masks) or None = the method the model file records. With model = "default" it picks
    #: the shipped model of that method.
    method: str | None = None
    #: segment: a pixel is damage when its flood probability is >= this (in a photo judged
    #: damaged); None = the model's own, chosen on its validation photos.
    pixel_threshold: float | None = None
    #: segment: inference long side (pixels); None = the size the model was trained and
    #: calibrated at (its input_size). ``long_side`` applies to CAM models.
    segment_long_side: int | None = None
    #: segment: test-time augmentation, the mean of the pixel and photo-head probabilities
    #: over passes mapped back to the photo: "none" (one pass), "flip" (+ the left-right
    #: mirror: 2 passes), "flip+scale" (both also at 1.25x the inference size: 4 passes);
    #: None = the one the model's thresholds were chosen with (its file's ``tta``).
    segment_tta: str | None = field(default=None, metadata=ADDED)
    #: CAM threshold: pixels with M_c >= this are damage (the paper uses 0).
    cam_threshold: float = 0.0
    #: Polygons smaller than this share of the photo area are specks and dropped.
    min_polygon_area_fraction: float = 0.001
    #: Douglas-Peucker tolerance (pixels, full resolution) for traced polygons.
    simplify_tolerance_px: float = 2.0
    #: "auto" (CUDA when present), "cpu" or "cuda".
    device: str = "auto"
    #: Write CAM overlay images (OUT/cam/NAME.jpg).
    write_overlays: bool = True
    #: CPU threads for the network; 0 = the cores other processes leave idle (1 on a busy
    #: machine, where torch's threads would spin-wait on each other and run slower).
    num_threads: int = 0
    #: CAM output stride (input pixels per CAM cell): 32 (the network as trained), 16 or 8
    #: (the last stage(s) dilated instead of strided, same weights: 2x / 4x finer grids).
    cam_output_stride: int = 32
    #: Scales of the inference size averaged into the CAM (e.g. [0.75, 1.0, 1.25]); the
    #: probability is then the softmax of the passes' mean logits.
    cam_scales: list[float] = field(default_factory=lambda: [1.0])
    #: Also run each photo mirrored left-right and average the (un-mirrored) CAMs.
    cam_flip: bool = False
    #: Refinement of the CAM before thresholding: "none", "superpixel" (mean score within
    #: each scikit-image SLIC superpixel) or "crf" (dense CRF, needs pydensecrf2).
    cam_refine: str = "none"
    #: Number of SLIC superpixels per photo (at inference size) for cam_refine = superpixel.
    cam_superpixels: int = 300
    #: Inference engine: "auto" (ONNX Runtime, a runtime dependency, when it imports, the
    #: device is the CPU and precision is fp32; torch otherwise),
    #: "torch" or "onnxruntime" (the network exported once per run with torch.onnx.export,
    #: about 0.6-1.3 CPU s). Same results as torch fp32 (probabilities within 1e-6, masks IoU
    #: 1.0 on the FloodNet test split) with 3.8x less CPU per photo for the network on one
    #: thread, 1.6-1.9x for detect end to end on 32 photos (benchmarks/detect_speed.py).
    runtime: str = "auto"
    #: Arithmetic of the torch runtime: "fp32" or "bf16" (autocast: convolutions and matrix
    #: products in bfloat16). bf16 is 2.0-2.3x faster on a CPU with AMX but NOT the default:
    #: its traced masks drift from fp32 (IoU down to 0.67 for CAM and to 0.97 on a photo the
    #: segmenter judges damaged, FloodNet test split), beyond the 0.98 this project requires.
    precision: str = "fp32"
    #: torch runtime: the channels-last (NHWC) memory layout, which oneDNN's CPU convolutions
    #: prefer (same results, 1.1-1.2x less CPU in fp32).
    channels_last: bool = True

    def __post_init__(self) -> None:
        _check(
            self.runtime in ("auto", "torch", "onnxruntime"),
            "detect.runtime must be auto, torch or onnxruntime",
        )
        _check(self.precision in ("fp32", "bf16"), "detect.precision must be fp32 or bf16")
        _check(
            not (self.precision == "bf16" and self.runtime == "onnxruntime"),
            "detect.precision = bf16 needs detect.runtime = torch (or auto)",
        )
        _check(isinstance(self.channels_last, bool), "detect.channels_last must be true or false")
        _check(
            self.cam_output_stride in (8, 16, 32), "detect.cam_output_stride must be 32, 16 or 8"
        )
        _check(
            len(self.cam_scales) > 0
            and all(
                isinstance(v, int | float) and not isinstance(v, bool) and 0.25 <= v <= 4.0
                for v in self.cam_scales
            ),
            "detect.cam_scales must be a non-empty list of numbers in [0.25, 4]",
        )
        _check(
            len(set(self.cam_scales)) == len(self.cam_scales),
            "detect.cam_scales must not repeat a scale",
        )
        _check(isinstance(self.cam_flip, bool), "detect.cam_flip must be true or false")
        _check(
            self.cam_refine in ("none", "superpixel", "crf"),
            "detect.cam_refine must be none, superpixel or crf",
        )
        _check(self.cam_superpixels >= 2, "detect.cam_superpixels must be >= 2")
        _check(self.long_side >= 64, "detect.long_side must be >= 64")
        _check(self.batch_size >= 1, "detect.batch_size must be >= 1")
        _check(
            self.threshold is None or 0.0 <= self.threshold <= 1.0,
            "detect.threshold must be in [0, 1]",
        )
        _check(self.device in ("auto", "cpu", "cuda"), "detect.device must be auto, cpu or cuda")
        _check(self.method in (None, "cam", "segment"), "detect.method must be cam or segment")
        _check(
            self.pixel_threshold is None
            or (
                isinstance(self.pixel_threshold, int | float) and 0.0 <= self.pixel_threshold <= 1.0
            ),
            "detect.pixel_threshold must be in [0, 1]",
        )
        _check(
            self.segment_long_side is None or self.segment_long_side >= 64,
            "detect.segment_long_side must be >= 64",
        )
        _check(
            self.segment_tta in (None, "none", "flip", "flip+scale"),
            "detect.segment_tta must be none, flip or flip+scale (or unset: the model's own)",
        )
        _check(self.num_threads >= 0, "detect.num_threads must be >= 0")
        _check(self.min_polygon_area_fraction >= 0, "detect.min_polygon_area_fraction must be >= 0")
        _check(self.simplify_tolerance_px >= 0, "detect.simplify_tolerance_px must be >= 0")


@dataclass
class LocalizeSettings:
    """Mapping damage polygons to the ground."""

    #: Clip projected polygons to the photo's footprint.
    clip_to_footprint: bool = True
    #: Vote levels written as extra layers: regions seen as damage by >= k photos.
    votes_levels: list[int] = field(default_factory=lambda: [1, 2, 3])
    #: GIS formats besides GeoJSON: "gpkg" (always written, the public contract) and "gdb"
    #: (an Esri FileGDB via GDAL's OpenFileGDB driver, as FEMA asks for; `run --format gdb`).
    formats: list[str] = field(default_factory=lambda: ["gpkg"])
    #: Snapping grid (metres) of the planar overlay of (b) and (c): every vertex is rounded
    #: to it, which removes the float noise that cuts hair-thin faces between edges that are
    #: the same line (footprints arrive as GeoJSON rounded to about 1 cm).
    grid_size_m: float = 0.01
    #: Smallest piece (m2) of the damage and footprint-damage layers. A connected piece of a
    #: region below it joins the neighbouring piece it shares the longest border with (and
    #: takes its votes); tiny pieces that touch only each other are merged together first and
    #: dropped when the merged piece is still below it and touches no other damage. Holes below
    #: it are filled. 25 m2 (5 m x 5 m) is under the ground resolution that matters for oblique
    #: photos from 300-500 m and the 4 m GPS error; 0 keeps every face of the overlay.
    min_region_area_m2: float = 25.0
    #: Side (metres) of the square cells the partition of (b) and (c) is computed in, one
    #: after the other (or as Dask tasks with ``run --cluster``), then merged: its cost and
    #: memory grow faster than the flight. A flight whose damage fits in one cell is
    #: partitioned whole, as before (``localize/cells.py``).
    cell_size_m: float = field(default=2000.0, metadata=ADDED)
    #: Each cell is partitioned from its inputs within this margin (metres) around it, so
    #: the faces, votes and small-piece merges near its border see their neighbours.
    cell_margin_m: float = field(default=100.0, metadata=ADDED)
    #: CRS of the GIS outputs (GeoPackage, FileGDB), e.g. "EPSG:3452" (Louisiana South ftUS);
    #: None = the run's local UTM zone. GeoJSON stays WGS84 (RFC 7946) and every computation
    #: (areas, votes, metrics) stays in the UTM zone whatever this says.
    crs: str | None = None
    #: Offline basemap for map.html: a folder of XYZ tiles (``Z/X/Y.png`` or ``.jpg``) or an
    #: ``.mbtiles`` file (SQLite). The tiles that cover the run's extent are embedded in the
    #: page as data: URIs, so it stays one self-contained file. None = no basemap tiles.
    basemap: str | None = None
    #: Most basemap tiles embedded (the deepest zoom that fits is chosen per run).
    basemap_max_tiles: int = 300
    #: A photo whose detections.json entry gives a probability but no ``is_damage`` is damage
    #: at probability >= the detector's ``model.threshold``, or this when it records none.
    default_probability_threshold: float = field(default=0.5, metadata=ADDED)
    #: DEM runs: pixel polygons are densified to edges of at most this many pixels before ray
    #: casting (between vertices the relief and the lens curve a straight edge's ground image).
    dem_edge_px: float = field(default=4.0, metadata=ADDED)
    #: DEM runs: how far (metres) rays that miss the terrain reach when the photo has no
    #: footprint to bound them (they are sent past it; the footprint clip cuts them).
    dem_miss_reach_m: float = field(default=3000.0, metadata=ADDED)

    def __post_init__(self) -> None:
        _check(all(k >= 1 for k in self.votes_levels), "localize.votes_levels must be >= 1")
        _check(
            all(f in ("gpkg", "gdb") for f in self.formats),
            "localize.formats may only contain gpkg and gdb",
        )
        _check(self.grid_size_m > 0, "localize.grid_size_m must be > 0")
        _check(self.min_region_area_m2 >= 0, "localize.min_region_area_m2 must be >= 0")
        _check(self.cell_size_m > 0, "localize.cell_size_m must be > 0")
        _check(self.cell_margin_m >= 0, "localize.cell_margin_m must be >= 0")
        _check(self.basemap_max_tiles >= 1, "localize.basemap_max_tiles must be >= 1")
        _check(
            0.0 <= self.default_probability_threshold <= 1.0,
            "localize.default_probability_threshold must be in [0, 1]",
        )
        _check(self.dem_edge_px > 0, "localize.dem_edge_px must be > 0")
        _check(self.dem_miss_reach_m > 0, "localize.dem_miss_reach_m must be > 0")
        if self.crs is not None:
            from pyproj import CRS
            from pyproj.exceptions import CRSError

            try:
                CRS.from_user_input(self.crs)
            except CRSError:
                raise ConfigError(
                    f"localize.crs: unknown CRS {self.crs!r} (expected e.g. EPSG:3452)"
                ) from None


@dataclass
class EvaluateSettings:
    """Scoring against a reference extent, and the paper's gamma sensitivity grid."""

    grid_area_km2: list[float] = field(default_factory=lambda: [1.0, 2.5, 5.0, 10.0])
    grid_aspect: list[float] = field(default_factory=lambda: [2.0, 3.0, 4.0, 5.0])
    #: Also score the regions seen as damage by at least k photos, for each k here.
    votes_levels: list[int] = field(default_factory=lambda: [2, 3])
    #: A reference that overlaps nothing the photos see and lies farther than this (km) from
    #: the photos' GPS points and footprints is flagged as a likely CRS mistake (warning,
    #: ``evaluation.json`` ``reference.likely_crs_mistake``); the scores are still written.
    far_reference_km: float = 50.0

    def __post_init__(self) -> None:
        _check(self.far_reference_km > 0, "evaluate.far_reference_km must be > 0")
        _check(len(self.grid_area_km2) > 0, "evaluate.grid_area_km2 must not be empty")
        _check(len(self.grid_aspect) > 0, "evaluate.grid_aspect must not be empty")
        _check(all(a > 0 for a in self.grid_area_km2), "evaluate.grid_area_km2 must be > 0")
        _check(all(r >= 1 for r in self.grid_aspect), "evaluate.grid_aspect must be >= 1")
        _check(all(k >= 1 for k in self.votes_levels), "evaluate.votes_levels must be >= 1")


@dataclass
class RunSettings:
    """How ``damagemap run`` schedules its stages (never part of a stage key: results and
    stage keys are the same either way)."""

    #: Run detect and georeference side by side (both only read the photos; torch and
    #: pycolmap release the GIL in their heavy parts, so they share one process in two
    #: threads). "auto": when at least 2 cores are idle (cores minus the 1-minute load
    #: average, rounded); true / false: always / never. An error in one of them stops the
    #: run after the other has finished, so its results are kept for the rerun.
    parallel_stages: bool | Literal["auto"] = "auto"

    def __post_init__(self) -> None:
        _check(
            isinstance(self.parallel_stages, bool) or self.parallel_stages == "auto",
            "run.parallel_stages must be auto, true or false",
        )


@dataclass
class ClusterSettings:
    """``damagemap run --cluster local[:N]`` / ``--scheduler tcp://HOST:8786`` (Dask
    distributed, :mod:`damagemap.cluster`). Never part of a stage key: a run gives the same
    files on one machine and on a cluster."""

    #: Photos per detect task (whole inference batches: a task may take a few more).
    detect_task_photos: int = 64
    #: Photos per ingest task (each photo read once: its SHA-256 and EXIF).
    ingest_task_photos: int = 256
    #: Memory limit of each worker of ``--cluster local[:N]`` (Dask's memory_limit: "4GiB",
    #: "auto" = the machine's memory / N). Dask pauses a worker at 80 % and restarts it at 95 %.
    worker_memory: str = "4GiB"
    #: Threads per worker of ``--cluster local[:N]`` (one task at a time per thread).
    worker_threads: int = 1
    #: Times Dask reruns a task that raised; a killed worker's tasks are rescheduled anyway.
    retries: int = 1
    #: Dashboard of ``--cluster local[:N]`` (Dask's dashboard_address; needs bokeh installed).
    dashboard_address: str = ":8787"

    def __post_init__(self) -> None:
        _check(self.detect_task_photos >= 1, "cluster.detect_task_photos must be >= 1")
        _check(self.ingest_task_photos >= 1, "cluster.ingest_task_photos must be >= 1")
        _check(self.worker_threads >= 1, "cluster.worker_threads must be >= 1")
        _check(self.retries >= 0, "cluster.retries must be >= 0")


# -- the settings of the commands that are not pipeline stages ------------------------------
# ``damagemap train`` and ``damagemap simulate`` take no --config / --set and write no
# OUT/config.toml, so these are not sections of :class:`Settings`; their flags and help come
# from the fields all the same (:data:`COMMAND_SETTINGS`, :mod:`damagemap.options`).


@dataclass
class TrainSettings:
    """Settings of one training run of ``damagemap train`` (stored in the model metadata;
    :meth:`key` is what a resumed run must match)."""

    #: Backbone network: efficientnet_lite0 (ImageNet weights offline) or resnet50 (the
    #: paper's). Must be one of :data:`damagemap.classify.backbones.BACKBONES`.
    backbone: Literal["efficientnet_lite0", "resnet50"] = "efficientnet_lite0"
    #: Start from: imagenet, none (random init), or a weights file / damagemap model.
    pretrained: str = "imagenet"
    #: Side of the square training crops (pixels); validation/test photos keep their aspect
    #: ratio with this long side.
    input_size: int = 320
    #: Most passes over the training photos (early stopping may end sooner).
    epochs: int = 12
    #: Photos per optimiser step.
    batch_size: int = 16
    #: Learning rate of the head; the backbone uses ``lr * backbone_lr_factor``.
    lr: float = 2e-3
    backbone_lr_factor: float = 0.1
    #: AdamW weight decay.
    weight_decay: float = 1e-4
    #: Epochs at the start in which only the linear head is trained.
    warmup_epochs: int = 1
    #: Number of early backbone stages never trained (stem = stage 0).
    frozen_blocks: int = 0
    #: Stop when the validation loss has not improved for this many epochs.
    patience: int = 4
    #: "balanced" (inverse class frequency weights in the loss) or "none".
    class_weighting: Literal["balanced", "none"] = "balanced"
    #: Decision threshold on the positive-class probability written into the model.
    threshold: float = 0.5
    #: Seed of the split, the augmentation and the weight initialisation.
    seed: int = 0
    #: Shares of the photos held out for validation (early stopping, threshold choices) and
    #: for the test metrics (seeded, stratified split saved with the model).
    val_fraction: float = 0.1
    test_fraction: float = 0.1
    #: Augmentation (:mod:`damagemap.classify.train`): smallest share of the photo a random
    #: resized crop keeps, horizontal and vertical flips, 90-degree turns (off for oblique
    #: photos with a horizon), small rotations (degrees) and colour jitter.
    crop_scale_min: float = 0.35
    hflip: bool = True
    vflip: bool = True
    rotate90: bool = True
    rotate_degrees: float = 10.0
    color_jitter: float = 0.25
    #: Keep decoded, downscaled photos in memory (long side = 1.25 x input_size).
    cache_images: bool = True
    #: Stop training (after the current batch) once it has run this many seconds; None = no
    #: limit.
    time_budget_s: float | None = None
    #: Where torch runs: auto (CUDA when present), cpu or cuda.
    device: Literal["auto", "cpu", "cuda"] = "auto"
    #: CPU threads for torch (0 = the idle cores, 1 on a busy machine: choose_threads in
    #: damagemap.classify.train). Float reductions depend on the thread
    #: count, so a fixed count is needed for reproducible weights.
    num_threads: int = 0
    #: Deterministic kernels (``torch.use_deterministic_algorithms``) while training: with a
    #: fixed ``num_threads``, no time budget hit and the same data, two runs on one machine
    #: give bitwise-equal weights.
    deterministic: bool = False
    #: Store weights as float16 (halves the file; the shipped model uses it).
    half: bool = False
    #: Continue from the checkpoint beside the output model (NAME.ckpt.pt) when its settings
    #: match.
    resume: bool = False
    #: cam: classifier + class activation map (image labels); segment: pixel head (needs
    #: masks; see damagemap.classify.segment).
    method: Literal["cam", "segment"] = "cam"
    #: segment: oblique renders per source photo (0 = nadir only; see
    #: damagemap.classify.oblique).
    oblique_views: int = 0
    #: segment: oblique renders of each training photo shown per epoch (three times as many
    #: for a flooded photo, capped at all of them).
    oblique_views_per_epoch: int = 2
    #: segment: how validation chooses the photo decision: f1 = best photo F1; recall = the
    #: most precise rule (head, pixel quantile, or head OR enough flood pixels) at photo
    #: recall >= 90 %; area = the same over head AND enough water pixels; fixed = head >= 0.5;
    #: floor = head >= 0.5 AND >= 5 % of pixels >= 0.5 (fixed and floor tune nothing). Not
    #: part of :meth:`key`: it only changes the calibration after training.
    photo_rule: Literal["f1", "recall", "area", "fixed", "floor"] = "f1"
    #: segment: the cosine learning-rate decay runs over the epochs, or over whichever of the
    #: epochs and ``time_budget_s`` ends first (time). Not part of :meth:`key`: the
    #: checkpoint's own key records it.
    lr_schedule: Literal["epochs", "time"] = "epochs"

    def __post_init__(self) -> None:
        backbones = typing.get_args(typing.get_type_hints(TrainSettings)["backbone"])
        _check(self.backbone in backbones, f"backbone must be one of {', '.join(backbones)}")
        _check(self.input_size >= 32, "input_size must be >= 32")
        _check(self.epochs >= 1, "epochs must be >= 1")
        _check(self.batch_size >= 1, "batch_size must be >= 1")
        _check(
            self.lr > 0 and self.backbone_lr_factor >= 0, "lr must be > 0, backbone_lr_factor >= 0"
        )
        _check(
            self.warmup_epochs >= 0 and self.frozen_blocks >= 0,
            "warmup_epochs/frozen_blocks must be >= 0",
        )
        _check(self.patience >= 1, "patience must be >= 1")
        _check(
            self.class_weighting in ("balanced", "none"), "class_weighting must be balanced or none"
        )
        _check(0.0 < self.threshold < 1.0, "threshold must be in (0, 1)")
        _check(0.05 <= self.crop_scale_min <= 1.0, "crop_scale_min must be in [0.05, 1]")
        _check(self.device in ("auto", "cpu", "cuda"), "device must be auto, cpu or cuda")
        _check(self.num_threads >= 0, "num_threads must be >= 0")
        _check(self.time_budget_s is None or self.time_budget_s > 0, "time_budget_s must be > 0")
        _check(self.method in ("cam", "segment"), "method must be cam or segment")
        _check(
            self.oblique_views >= 0 and self.oblique_views_per_epoch >= 1,
            "oblique_views must be >= 0, oblique_views_per_epoch >= 1",
        )
        rules = typing.get_args(typing.get_type_hints(TrainSettings)["photo_rule"])
        _check(self.photo_rule in rules, f"photo_rule must be one of {', '.join(rules)}")
        schedules = typing.get_args(typing.get_type_hints(TrainSettings)["lr_schedule"])
        _check(self.lr_schedule in schedules, f"lr_schedule must be one of {', '.join(schedules)}")

    def key(self) -> str:
        """Hash of the settings that change what is trained (resume refuses a mismatch)."""
        skip = {
            "resume",
            "time_budget_s",
            "device",
            "num_threads",
            "epochs",
            "patience",
            "cache_images",
            "photo_rule",
            "lr_schedule",
        }
        return hash_jsonable({k: v for k, v in dataclasses.asdict(self).items() if k not in skip})


#: ``damagemap train --oblique --method segment``: oblique renders per photo when
#: ``--oblique-views`` is not given (:attr:`TrainSettings.oblique_views` stays 0 without
#: ``--oblique``).
TRAIN_OBLIQUE_VIEWS = 6


@dataclass
class FlightSpec:
    """Every parameter of a simulated flight (``damagemap simulate``; the defaults give a
    useful oblique flight: a fixed-wing line at 450 m above ground, 24 photos of
    1500 x 1000 px through a 35 mm lens on a 36 mm sensor, looking out of the right window
    30-60 deg off nadir)."""

    #: Random seed: the same spec and seed give byte-identical photos and truth.
    seed: int = 0
    # -- site ---------------------------------------------------------------------------
    #: Latitude of the centre of the flight (WGS84); the default site is near Baton Rouge,
    #: Louisiana.
    lat: float = 30.45
    #: Longitude of the centre of the flight (WGS84).
    lon: float = -91.19
    #: Height of the flat ground (metres above mean sea level; EXIF altitudes share the datum).
    ground_elevation_m: float = 10.0
    #: Gentle relief (DEM mode) amplitude in metres; 0 = flat ground. Written to truth/dem.tif.
    dem_relief_m: float = 0.0
    #: Share of the simulated area (boundary) that is flooded.
    flood_fraction: float = 0.25
    #: Texture resolution in metres per texel (coarsened automatically to fit the texel cap, max_texels).
    ground_resolution_m: float = 0.5
    #: Cap on texture texels (memory ~ 50 bytes per texel while generating).
    max_texels: int = 16_000_000
    #: Resolution (metres per texel) of the finer texture where some camera sees the ground
    #: finer than a coarse texel (near the track).
    fine_resolution_m: float = 0.3
    #: Cap on the finer texture's texels (0 = no fine texture).
    max_fine_texels: int = 16_000_000
    # -- flight -------------------------------------------------------------------------
    #: Number of photos (split evenly across the lines).
    images: int = 24
    #: Number of near-straight flight lines (flown back and forth, camera on the same side).
    lines: int = 1
    #: Sorties: separate flights over the same area at other times (a response flies several,
    #: often other aircraft and photographers). Each flies ``lines`` lines; photos are split
    #: evenly over all lines of all sorties.
    sorties: int = 1
    #: Heading of sortie k = ``heading_deg`` + k x this (deg): later sorties may cross the
    #: first one's lines.
    sortie_heading_step_deg: float = 0.0
    #: Distance between the centres of consecutive sorties' line patterns (metres), along
    #: each sortie's look direction: sorties re-fly the area on shifted tracks.
    sortie_offset_m: float = 200.0
    #: Time between the end of one sortie and the start of the next (seconds).
    sortie_gap_s: float = 5400.0
    #: Height above ground (metres; 150-900 m is typical).
    agl_m: float = 450.0
    #: Altitude wander along the line (metres, 1 sigma of a smooth random walk).
    agl_jitter_m: float = 8.0
    #: Direction of travel of the first line (deg clockwise from north).
    heading_deg: float = 75.0
    #: Random wander of the heading (deg per photo, bounded to +-6 deg): near-straight lines.
    heading_wander_deg: float = 1.0
    #: Distance between flight lines (metres), towards the side the camera looks at.
    line_spacing_m: float = 800.0
    #: Mean distance between photos (metres); None = from ``overlap`` (near edge of the frame).
    spacing_m: float | None = None
    #: Target forward overlap between neighbouring photos at the near edge of the frame (auto
    #: spacing).
    overlap: float = 0.75
    #: Opportunistic irregular spacing: each gap is mean x U(1 - j, 1 + j).
    spacing_jitter: float = 0.35
    #: Ground speed (m/s), for the timestamps.
    speed_mps: float = 55.0
    #: Capture time of the first photo (ISO 8601, local time as a camera would store it).
    start_time: str = "2016-08-15T15:30:00"
    # -- handheld camera ------------------------------------------------------------------
    #: Window the photographer shoots from (relative to the direction of travel).
    side: Literal["right", "left"] = "right"
    #: Off-nadir tilt range of the optical axis (deg; 0 = straight down, 90 = horizontal).
    tilt_min_deg: float = 30.0
    tilt_max_deg: float = 60.0
    #: Share of photos tilted up to show the horizon (sky in the upper 15-35 % of the frame).
    horizon_fraction: float = 0.1
    #: Jitter of the look direction (yaw, deg 1 sigma).
    yaw_jitter_deg: float = 8.0
    #: Jitter of the roll about the optical axis (deg 1 sigma).
    roll_jitter_deg: float = 4.0
    # -- optics -------------------------------------------------------------------------
    #: Image width in pixels.
    width: int = 1500
    #: Image height in pixels; None = 2/3 of the width (3:2 like a DSLR).
    height: int | None = None
    #: Focal length (mm).
    focal_mm: float = 35.0
    #: Sensor width (mm; 36 = full frame).
    sensor_width_mm: float = 36.0
    #: Radial distortion k1 (COLMAP RADIAL, on normalised coordinates).
    k1: float = 0.0
    #: Radial distortion k2 (COLMAP RADIAL, on normalised coordinates).
    k2: float = 0.0
    #: JPEG quality of the photos (1-100).
    jpeg_quality: int = 90
    #: Sensor noise (DN, 1 sigma).
    noise_sigma: float = 2.0
    #: Maximum defocus blur (px, Gaussian sigma).
    blur_sigma_max: float = 0.6
    #: Exposure change between photos (+- share).
    exposure_jitter: float = 0.08
    #: Meteorological visibility for the haze (metres).
    visibility_m: float = 15000.0
    #: Camera make and model written to the EXIF.
    make: str = "Damagemap"
    model: str = "SimCam FX"
    # -- GPS ----------------------------------------------------------------------------
    #: Consumer-GPS error in the EXIF per horizontal axis (metres, 1 sigma).
    gps_sigma_h_m: float = 4.0
    #: Consumer-GPS error of the EXIF altitude (metres, 1 sigma).
    gps_sigma_v_m: float = 8.0
    # -- truth --------------------------------------------------------------------------
    #: Masks and footprints stop at this horizontal distance from the camera (metres).
    max_range_m: float = 3000.0
    #: The simulated area (ground, flood, boundary) also covers the flight track buffered by
    #: this distance (metres), so the photos' GPS points lie inside the boundary (estimate (a)).
    track_buffer_m: float = 300.0
    #: File names are PREFIX0001.jpg, ...
    image_prefix: str = "IMG_"

    def __post_init__(self) -> None:
        _check(self.images >= 1, "--images must be >= 1")
        _check(1 <= self.lines <= self.images, "--lines must be between 1 and the number of images")
        _check(
            self.sorties >= 1 and self.sorties * self.lines <= self.images,
            "--sorties must be >= 1 and sorties x lines at most the number of images",
        )
        _check(self.sortie_gap_s >= 0, "--sortie-gap must be >= 0 s")
        _check(20.0 <= self.agl_m <= 5000.0, "--agl must be between 20 and 5000 m")
        _check(
            0.0 <= self.tilt_min_deg <= self.tilt_max_deg < 89.0,
            "tilt range must satisfy 0 <= min <= max < 89 deg",
        )
        _check(0.0 <= self.horizon_fraction <= 1.0, "--horizon-fraction must be in [0, 1]")
        _check(64 <= self.width <= 12000, "--width must be between 64 and 12000 px")
        _check(
            self.height is None or 48 <= self.height <= 12000,
            "--height must be between 48 and 12000 px",
        )
        _check(
            self.focal_mm > 0 and self.sensor_width_mm > 0,
            "focal length and sensor width must be > 0",
        )
        _check(0.0 <= self.flood_fraction <= 0.9, "--flood-fraction must be in [0, 0.9]")
        _check(self.gps_sigma_h_m >= 0 and self.gps_sigma_v_m >= 0, "GPS sigmas must be >= 0")
        _check(0.0 < self.overlap < 0.98, "--overlap must be in (0, 0.98)")
        _check(0.0 <= self.spacing_jitter < 1.0, "--spacing-jitter must be in [0, 1)")
        _check(self.spacing_m is None or self.spacing_m > 0, "--spacing must be > 0")
        _check(1 <= self.jpeg_quality <= 100, "--jpeg-quality must be in 1..100")
        _check(
            self.max_range_m > self.agl_m * 0.5,
            "--max-range must exceed half the height above ground",
        )
        _check(self.ground_resolution_m > 0, "--ground-resolution must be > 0")
        _check(self.fine_resolution_m > 0, "--fine-resolution must be > 0")
        _check(
            abs(self.k1) < 0.5 and abs(self.k2) < 0.5, "distortion k1, k2 must be small (|k| < 0.5)"
        )
        _check(self.track_buffer_m >= 0, "track_buffer_m must be >= 0")
        _check(self.side in ("right", "left"), "--side must be right or left")
        _check(-90 < self.lat < 90 and -180 <= self.lon <= 180, "--lat/--lon out of range")
        try:
            datetime.fromisoformat(self.start_time)
        except ValueError:
            raise ConfigError(f"--start-time is not ISO 8601: {self.start_time!r}") from None

    @property
    def image_height(self) -> int:
        return self.height if self.height is not None else int(round(self.width * 2 / 3))

    @property
    def focal_px(self) -> float:
        return self.focal_mm / self.sensor_width_mm * self.width

    @property
    def sensor_height_mm(self) -> float:
        return self.sensor_width_mm * self.image_height / self.width


#: Settings sections of the commands that are not stages, by the prefix their command's
#: setting options use (``train.epochs``, ``simulate.agl_m``).
@dataclass
class LabelledDataSettings:
    """How ``damagemap train`` and ``evaluate-classifier`` label the photos of their data
    source (:mod:`damagemap.classify.datasets`)."""

    #: LADI label used as the positive class.
    ladi_label: str = "damage:flood/water"
    #: LADI label scheme (paper appendix): A = B > 1, B = B > 2, C = B > 1 and B/w above the
    #: median.
    ladi_scheme: Literal["A", "B", "C"] = "A"
    #: Simulated flights: a photo is positive when this share of its truth mask is flood.
    min_flood_fraction: float = 0.05

    def __post_init__(self) -> None:
        schemes = typing.get_args(typing.get_type_hints(LabelledDataSettings)["ladi_scheme"])
        _check(self.ladi_scheme in schemes, f"ladi_scheme must be one of {', '.join(schemes)}")
        _check(0.0 <= self.min_flood_fraction <= 1.0, "min_flood_fraction must be in [0, 1]")


COMMAND_SETTINGS: dict[str, type] = {
    "train": TrainSettings,
    "data": LabelledDataSettings,
    "simulate": FlightSpec,
}


@dataclass
class Settings:
    """All settings of a run."""

    ingest: IngestSettings = field(default_factory=IngestSettings)
    georeference: GeoreferenceSettings = field(default_factory=GeoreferenceSettings)
    detect: DetectSettings = field(default_factory=DetectSettings)
    localize: LocalizeSettings = field(default_factory=LocalizeSettings)
    evaluate: EvaluateSettings = field(default_factory=EvaluateSettings)
    run: RunSettings = field(default_factory=RunSettings)
    cluster: ClusterSettings = field(default_factory=ClusterSettings)

    # -- loading -----------------------------------------------------------------------------
    @classmethod
    def load(
        cls, toml_path: str | Path | None = None, overrides: dict[str, Any] | None = None
    ) -> Settings:
        """Defaults, then the TOML file, then ``overrides`` (``{"section.key": value}``)."""
        data: dict[str, Any] = {}
        if toml_path is not None:
            path = Path(toml_path)
            if path.exists() and not path.is_file() and not path.is_dir():  # a FIFO would block
                raise ConfigError(f"settings file {path} is not a regular file")
            try:
                data = tomllib.loads(path.read_bytes().decode("utf-8"))
            except FileNotFoundError:
                raise ConfigError(f"settings file not found: {path}") from None
            except IsADirectoryError:
                raise ConfigError(f"settings file {path} is a folder, not a TOML file") from None
            except PermissionError:
                raise ConfigError(f"settings file {path}: permission denied") from None
            except UnicodeDecodeError as exc:
                raise ConfigError(
                    f"settings file {path} is not UTF-8 text (byte {exc.start}): TOML must be UTF-8"
                ) from None
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError(f"invalid TOML in {path}: {exc}") from None
            except RecursionError:
                raise ConfigError(f"invalid TOML in {path}: nested too deeply") from None
        for dotted, value in (overrides or {}).items():
            section, _, key = dotted.partition(".")
            if not key:
                raise ConfigError(f"override {dotted!r} must look like section.key")
            table = data.setdefault(section, {})
            if not isinstance(table, dict):  # e.g. `ingest = 5` in the TOML file.
                raise ConfigError(f"{section} must be a table")
            table[key] = value
        return _build(cls, data, "")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_toml(self) -> str:
        import tomli_w

        # TOML has no null: leave unset optional values out (they fall back to the default).
        return tomli_w.dumps(_drop_none(self.to_dict()))

    def section_hash(self, section: str) -> str:
        """Stable hash of one section, recorded in stage markers (:func:`keyed_values`)."""
        obj = getattr(self, section)
        return hash_jsonable(keyed_values(obj, [f.name for f in dataclasses.fields(obj)]))


def from_fields(cls: type[_T], source: Any, **renamed: str) -> _T:
    """A ``cls`` dataclass built from the same-named attributes of ``source`` (a settings
    section; field ``f`` from ``source.<renamed[f]>`` where named there); the fields
    ``source`` has no attribute for keep their defaults."""
    names = {f.name: renamed.get(f.name, f.name) for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    return cls(**{k: getattr(source, v) for k, v in names.items() if hasattr(source, v)})


def hash_jsonable(value: Any) -> str:
    blob = json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _is_default(f: dataclasses.Field[Any], value: Any) -> bool:
    if f.default is not dataclasses.MISSING:
        return bool(value == f.default)
    if f.default_factory is not dataclasses.MISSING:
        return bool(value == f.default_factory())
    return False


def keyed_values(section: Any, names: list[str]) -> dict[str, Any]:
    """``{name: value}`` of the fields ``names`` of a settings section, as keys hash them: a
    field marked :data:`KEYED_WHEN_CHANGED` is left out while it has its default, one marked
    :data:`HOW_ONLY` always."""
    fields = {f.name: f for f in dataclasses.fields(section)}
    out: dict[str, Any] = {}
    for name in names:
        f, value = fields[name], getattr(section, name)
        if f.metadata.get(HOW_ONLY):
            continue
        if f.metadata.get(KEYED_WHEN_CHANGED) and _is_default(f, value):
            continue
        out[name] = value
    return out


def sfm_fields(level: str) -> tuple[str, ...]:
    """The georeference settings that the SfM cache level ``level`` holds in its key (marked
    ``sfm(level)``), in the order of the fields."""
    assert level in SFM_LEVELS, level
    return tuple(
        f.name
        for f in dataclasses.fields(GeoreferenceSettings)
        if f.metadata.get(SFM_LEVEL) == level
    )


def sfm_key_values(settings: GeoreferenceSettings, level: str) -> dict[str, Any]:
    """What the key of SfM cache level ``level`` holds of ``settings``: its fields
    (:func:`keyed_values`) and, when changed, the later levels' fields that change it too
    (:data:`SFM_ALSO_LEVEL`)."""
    out = keyed_values(settings, list(sfm_fields(level)))
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if f.metadata.get(SFM_ALSO_LEVEL) == level and not _is_default(f, value):
            out[f.name] = value
    return out


def field_docs(section: type) -> dict[str, str]:
    """Each field's documentation: the ``#:`` comment lines just above it in this file
    (joined; a field without one, e.g. the second of a pair, gets the previous one's)."""
    return _field_docs().get(section.__name__, {})


@functools.cache
def _field_docs() -> dict[str, dict[str, str]]:
    import ast

    lines = Path(__file__).read_text(encoding="utf-8").splitlines()
    out: dict[str, dict[str, str]] = {}
    for node in ast.parse("\n".join(lines)).body:
        if not isinstance(node, ast.ClassDef):
            continue
        docs: dict[str, str] = {}
        previous = ""
        for stmt in node.body:
            if not (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)):
                continue
            comment: list[str] = []
            row = stmt.lineno - 2
            while row >= 0 and lines[row].strip().startswith("#:"):
                comment.insert(0, lines[row].strip()[2:].strip())
                row -= 1
            previous = " ".join(comment) or previous
            docs[stmt.target.id] = previous
        out[node.name] = docs
    return out


def _drop_none(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (_drop_none(v) if isinstance(v, dict) else v) for k, v in d.items() if v is not None}


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``section.key=value`` where value is TOML (bare words are taken as strings)."""
    key, sep, raw = text.partition("=")
    if not sep:
        raise ConfigError(f"--set expects section.key=value, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key.strip(), value


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix.rstrip('.') or 'settings'} must be a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"unknown setting {prefix}{unknown[0]} (known: {', '.join(sorted(names))})"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            kwargs[name] = _build(hint, value, f"{prefix}{name}.")  # type: ignore[arg-type]
        else:
            kwargs[name] = _coerce(value, hint, f"{prefix}{name}")
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise ConfigError(f"{prefix.rstrip('.')}: {exc}") from None


def _coerce(value: Any, hint: Any, name: str) -> Any:
    """Check a TOML/CLI value against a type hint; ints are accepted for floats."""
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, name)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if errors else f"{name}: bad value {value!r}")
    if origin is Literal:
        if value not in args:
            raise ConfigError(f"{name} must be one of {', '.join(map(str, args))}, got {value!r}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{name} must be a list, got {value!r}")
        return [_coerce(v, args[0], f"{name}[]") for v in value]
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{name} must be a number, got {value!r}")
        if math.isnan(value):  # NaN passes no comparison: a filter set to it would never act
            raise ConfigError(f"{name} must be a number, got nan")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{name} must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name} must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name} must be a string, got {value!r}")
        return value
    return value
