"""Georeference: photos with GPS tags -> ground footprints and image-to-ground homographies.

The localization part of Garcia Franceschini, Liu & Amin (2021), on pycolmap:

1. :mod:`.sfm` - SIFT features, pairs from capture order and GPS proximity, matching with
   geometric verification, incremental (or global) mapping with GPS position priors; every
   connected model is kept. Cached under ``OUT/sfm/cache-KEY`` (KEY = SfM settings only).
2. :mod:`.upright` - ground plane by RANSAC, the up-vector toward the cameras, and the GPS
   similarity (yaw + scale + translation only for near-collinear tracks).
3. :mod:`.homography` - per-photo RANSAC homography pixel -> ground.
4. :mod:`.footprint` - footprint polygons and the horizon / area / aspect filters.

Entry point: :func:`georeference` (the pipeline's stage function).
"""

from damagemap.georeference.stage import georeference

__all__ = ["georeference"]
