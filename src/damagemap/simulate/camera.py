"""The simulated camera: a pinhole with optional radial distortion, placed in the local frame.

Conventions (the same as OpenCV / COLMAP, and written into ``truth/cameras.json``):

- camera frame: x right, y down, z forward (along the optical axis);
- world frame: local UTM easting / northing / up in metres (z = height above the datum of the
  EXIF altitude, here mean sea level as the simulator defines it);
- ``R`` maps world to camera, ``X_cam = R @ (X_world - C)``; ``t = -R @ C``;
- pixel coordinates: x right, y down, origin at the top-left *corner* of the image, so the
  centre of the pixel in column ``i``, row ``j`` is ``(i + 0.5, j + 0.5)`` (COLMAP's
  convention; the principal point of a centred sensor is ``(W / 2, H / 2)``);
- distortion: COLMAP's ``RADIAL`` model on normalised coordinates,
  ``x_d = x (1 + k1 r^2 + k2 r^4)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Camera:
    """One true camera: intrinsics, distortion and pose in the local frame."""

    width: int
    height: int
    #: Focal length in pixels.
    f: float
    cx: float
    cy: float
    #: Rotation world -> camera (3x3).
    R: FloatArray
    #: Centre in the local frame (easting, northing, height), metres.
    C: FloatArray
    k1: float = 0.0
    k2: float = 0.0

    @property
    def K(self) -> FloatArray:
        return np.array([[self.f, 0.0, self.cx], [0.0, self.f, self.cy], [0.0, 0.0, 1.0]])

    @property
    def t(self) -> FloatArray:
        return np.asarray(-self.R @ self.C, dtype=np.float64)

    @property
    def has_distortion(self) -> bool:
        return self.k1 != 0.0 or self.k2 != 0.0

    # -- distortion --------------------------------------------------------------------
    def distort_normalized(self, x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray]:
        r2 = x * x + y * y
        s = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        return x * s, y * s

    def undistort_normalized(
        self, xd: FloatArray, yd: FloatArray, iterations: int = 20
    ) -> tuple[FloatArray, FloatArray]:
        """Invert the radial model by fixed-point iteration (converges for the mild k used)."""
        if not self.has_distortion:
            return xd, yd
        x, y = xd.copy(), yd.copy()
        for _ in range(iterations):
            r2 = x * x + y * y
            s = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
            x, y = xd / s, yd / s
        return x, y

    def undistort_pixels(self, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Distorted pixel coordinates -> the pixel coordinates a distortion-free camera sees."""
        xn, yn = self.undistort_normalized((u - self.cx) / self.f, (v - self.cy) / self.f)
        return xn * self.f + self.cx, yn * self.f + self.cy

    # -- projection --------------------------------------------------------------------
    def project(self, points: FloatArray) -> tuple[FloatArray, FloatArray]:
        """World points (N, 3) -> (pixels (N, 2) with distortion, depth (N,)).

        Points behind the camera get NaN pixels.
        """
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        cam = (p - self.C) @ self.R.T
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(z > 0, cam[:, 0] / z, np.nan)
            y = np.where(z > 0, cam[:, 1] / z, np.nan)
        xd, yd = self.distort_normalized(x, y)
        return np.column_stack([xd * self.f + self.cx, yd * self.f + self.cy]), z

    def pixel_rays(self, u: FloatArray, v: FloatArray) -> FloatArray:
        """World-frame ray directions (..., 3) through (distorted) pixel coordinates."""
        xn, yn = self.undistort_normalized((u - self.cx) / self.f, (v - self.cy) / self.f)
        Rt = self.R.T
        dx = Rt[0, 0] * xn + Rt[0, 1] * yn + Rt[0, 2]
        dy = Rt[1, 0] * xn + Rt[1, 1] * yn + Rt[1, 2]
        dz = Rt[2, 0] * xn + Rt[2, 1] * yn + Rt[2, 2]
        return np.stack([dx, dy, dz], axis=-1)

    def ground_homography(self, ground_z: float) -> FloatArray:
        """Homography mapping ground (x, y, 1) on the plane z = ground_z to undistorted pixels."""
        r = self.R
        col3 = r[:, 2] * ground_z + self.t
        return np.asarray(self.K @ np.column_stack([r[:, 0], r[:, 1], col3]), dtype=np.float64)

    def pixel_to_ground_homography(self, ground_z: float) -> FloatArray:
        """Undistorted pixel (u, v, 1) -> ground (x, y, w) on z = ground_z.

        Scaled so that ``|H[2, 2]| = 1`` with the sign kept: ``w > 0`` exactly for pixels whose
        rays hit the ground in front of the camera (``w <= 0``: at or above the horizon).
        """
        h = np.linalg.inv(self.ground_homography(ground_z))
        scale = abs(h[2, 2]) if abs(h[2, 2]) > 1e-300 else float(np.abs(h).max())
        return np.asarray(h / scale, dtype=np.float64)


def look_rotation(azimuth_deg: float, tilt_deg: float, roll_deg: float) -> FloatArray:
    """World->camera rotation for a camera looking towards ``azimuth_deg`` (clockwise from
    north), ``tilt_deg`` off nadir (0 = straight down, 90 = horizontal), rolled by
    ``roll_deg`` about its optical axis (positive = clockwise as seen by the photographer).
    """
    az, tilt, roll = (math.radians(a) for a in (azimuth_deg, tilt_deg, roll_deg))
    z = np.array([math.sin(tilt) * math.sin(az), math.sin(tilt) * math.cos(az), -math.cos(tilt)])
    x = np.array([math.cos(az), -math.sin(az), 0.0])  # Horizontal, to the right of the view.
    y = np.cross(z, x)  # Completes a right-handed x-right, y-down, z-forward frame.
    # Roll: rotate the image axes about z; x' = cos x + sin y keeps right-handedness.
    c, s = math.cos(roll), math.sin(roll)
    x2 = c * x + s * y
    y2 = -s * x + c * y
    return np.vstack([x2, y2, z])
