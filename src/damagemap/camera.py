"""A registered photo's camera: COLMAP intrinsics and pose in the run's local frame.

Stored per photo in ``footprints.geojson`` (``camera``) by georeference when a run uses a
DEM; localize turns its pixels into rays and casts them onto the terrain
(:func:`damagemap.dem.project_pixels`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


@dataclass
class CameraModel:
    """A registered photo's COLMAP camera and pose in the local frame (world -> camera).

    ``x_cam = rotation @ X_local + translation``; pixel coordinates are COLMAP's (the centre
    of the top-left pixel is (0.5, 0.5)), distorted as in the photo.
    """

    width: int
    height: int
    model: str
    params: list[float]
    rotation: F64
    translation: F64

    @property
    def center(self) -> F64:
        """Projection centre in the local frame."""
        return np.asarray(-self.rotation.T @ self.translation, float)

    def rays(self, pixels: Any) -> tuple[F64, F64]:
        """(origin (3,), unit directions (N, 3)) in the local frame for pixels (N, 2)."""
        import pycolmap

        camera = pycolmap.Camera(
            model=self.model, width=self.width, height=self.height, params=list(self.params)
        )
        pix = np.asarray(pixels, float).reshape(-1, 2)
        norm = np.asarray(camera.cam_from_img(pix), float).reshape(-1, 2)
        rays_camera = np.column_stack([norm, np.ones(len(norm))])
        dirs = rays_camera @ self.rotation  # = (R^T @ ray)^T for every ray.
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        return self.center, dirs

    def to_json(self) -> dict[str, Any]:
        """The ``camera`` property of a footprints.geojson Feature."""
        return {
            "width": int(self.width),
            "height": int(self.height),
            "model": self.model,
            "params": [float(f"{v:.12g}") for v in self.params],
            "rotation": [[float(f"{v:.12g}") for v in row] for row in self.rotation],
            "translation": [float(f"{v:.12g}") for v in self.translation],
            "convention": "x_cam = rotation @ X_local + translation; COLMAP pixels",
        }

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> CameraModel:
        """Parse the ``camera`` property; raises ValueError/KeyError/TypeError when malformed."""
        rot = np.asarray(d["rotation"], float)
        tr = np.asarray(d["translation"], float)
        if (
            rot.shape != (3, 3)
            or tr.shape != (3,)
            or not (np.isfinite(rot).all() and np.isfinite(tr).all())
        ):
            raise ValueError("camera rotation must be 3x3 and translation 3 finite numbers")
        return cls(
            int(d["width"]),
            int(d["height"]),
            str(d["model"]),
            [float(v) for v in d["params"]],
            rot,
            tr,
        )
