"""The status words of ``footprints.geojson`` (a public file contract), one definition.

georeference writes them (:mod:`damagemap.georeference.footprint`); localize, evaluate and
report read them. They live in the base layer so the readers need not import the SfM code.
"""

from __future__ import annotations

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
