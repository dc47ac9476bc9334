"""Georeference: photos with GPS tags -> ground footprints and image-to-ground homographies.

The georeference stage: the structure-from-motion part of Garcia Franceschini, Liu & Amin
(2021), on pycolmap:

1. :mod:`.sfm` - SIFT features, pairs from capture order and GPS proximity, matching with
   geometric verification, incremental (or global) mapping with GPS position priors; every
   connected model is kept. Cached in three levels under ``OUT/sfm/`` (``features-KEY``,
   ``matches-KEY``, ``cache-KEY``), each keyed by the settings and inputs it depends on.
2. :mod:`.upright` - ground plane by RANSAC, the up-vector toward the cameras, and the GPS
   similarity. By default (``georeference.up_vector = "plane"``) the plane gives "up" for
   every track and only yaw + scale + translation are fitted to GPS; ``"auto"`` keeps the
   full 7-DOF similarity for well-spread tracks that it does not tilt too far.
3. :mod:`.homography` - per-photo RANSAC homography pixel -> ground.
4. :mod:`.footprint` - footprint polygons and the horizon / area / aspect filters.

Entry point: :func:`georeference` (the pipeline's stage function).
"""

from damagemap.georeference.stage import georeference

__all__ = ["georeference"]
