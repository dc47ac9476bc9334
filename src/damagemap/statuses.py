"""The status words of ``images.geojson`` and ``footprints.geojson`` (public file
contracts), one definition.

ingest writes the first (:mod:`damagemap.ingest`), georeference the second
(:mod:`damagemap.georeference.footprint`); localize, evaluate, report and the GIS styles read
them. They live in the base layer so the readers need not import the stages that write them.
"""

from __future__ import annotations

# -- images.geojson ``status`` (ingest) ----------------------------------------------------
#: Readable, with a position: the photos georeference and localize use.
STATUS_OK = "ok"
#: Readable, but without a GPS position (EXIF or --ladi-metadata): detect still classifies it.
STATUS_NO_GPS = "no_gps"
#: Not decodable or not readable (the reason says why; the list is in :mod:`damagemap.ingest`).
STATUS_UNREADABLE = "unreadable"
#: Its bytes repeat an earlier photo's (``ingest.skip_duplicates``).
STATUS_DUPLICATE = "duplicate"
#: Its outputs (``masks/``, ``cam/``) would be an earlier photo's file (a.jpg next to a.JPG).
STATUS_NAME_CONFLICT = "name_conflict"
#: Not a photo (another extension, a hidden file, a folder not searched): listed, not counted.
STATUS_IGNORED = "ignored"
IMAGE_STATUSES = (
    STATUS_OK,
    STATUS_NO_GPS,
    STATUS_UNREADABLE,
    STATUS_DUPLICATE,
    STATUS_NAME_CONFLICT,
    STATUS_IGNORED,
)
#: Statuses of photo files (``ignored`` entries are not photos: they are not counted as such).
PHOTO_STATUSES = IMAGE_STATUSES[:-1]

# -- footprints.geojson ``status`` (georeference) -------------------------------------------

#: Registered and kept by the footprint filters: the photos of estimates (b) and (c).
STATUS_USED = "used"
#: Fewer than ``georeference.min_inlier_ratio`` of its 2D-3D correspondences fit the homography.
STATUS_LOW_INLIERS = "low_inliers"
#: Its border crosses the horizon (dropped, or with ``horizon = "clip"`` nothing was left).
STATUS_HORIZON = "horizon"
#: Larger than gamma_area (``georeference.max_footprint_area_km2``).
STATUS_TOO_LARGE = "too_large"
#: More elongated than gamma_aspect (``georeference.max_footprint_aspect``).
STATUS_TOO_ELONGATED = "too_elongated"
#: The statuses the evaluation's gamma grid may re-admit (their geometry is kept).
GRID_STATUSES = (STATUS_USED, STATUS_TOO_LARGE, STATUS_TOO_ELONGATED)

# -- georeference.json ``sfm_status`` of photos that get no footprint (georeference) ------
#: Fewer than 2 photos to run structure from motion on.
NOT_ENOUGH_PHOTOS = "not_enough_photos"
#: All GPS positions lie too close together to fix the model's scale and orientation.
NO_GPS_BASELINE = "no_gps_baseline"
#: Not registered, and SIFT found no keypoint (blank, blurred or unreadable photo).
NO_FEATURES = "no_features"
#: Not registered, and no verified pair links it to another photo.
NO_OVERLAP = "no_overlap"
#: Matched, but the mapper did not register it (also the status before SfM has run).
NOT_REGISTERED = "not_registered"
#: Registered, but its model could not be georegistered to GPS.
NOT_GEOREGISTERED = "not_georegistered"
#: Registered and aligned, but no image-to-ground homography could be fitted.
NO_HOMOGRAPHY = "no_homography"
#: ``images.geojson`` ``georeference_status`` of a photo ingest did not pass (not ``ok``).
NOT_USABLE = "not_usable"
#: The photo file is gone since ingest.
MISSING_FILE = "missing_file"
SFM_STATUSES = (
    NOT_ENOUGH_PHOTOS,
    NO_GPS_BASELINE,
    NO_FEATURES,
    NO_OVERLAP,
    NOT_REGISTERED,
    NOT_GEOREGISTERED,
    NO_HOMOGRAPHY,
    NOT_USABLE,
    MISSING_FILE,
)
