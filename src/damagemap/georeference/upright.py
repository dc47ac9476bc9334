"""Georegistration: ground-plane RANSAC, the up-vector, and similarity fits to GPS.

Why: a fixed-wing flight line is nearly a straight line, and a similarity fitted to collinear
GPS positions leaves the roll about that line free, so the ground plane can come out tilted
by tens of degrees. The paper's fix (section "Reconstruction using structure from motion"):
fit a plane to the reconstructed points with RANSAC, take the normal that points toward the
cameras as up, rotate it to vertical, and only then fit the remaining yaw, scale and
translation to GPS. That is the default (``georeference.up_vector = "plane"``) for every
track; with ``up_vector = "auto"`` only near-collinear tracks do so, and well-spread ones get
the full 7-DOF similarity unless it tilts the plane by more than ``max_plane_tilt_deg``.

All functions work on plain numpy arrays (N, 3) so they are testable without COLMAP.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from damagemap.config import GeoreferenceSettings

#: The settings' defaults, for callers (tests, benchmarks) that give no value.
_DEFAULTS = GeoreferenceSettings()

# Numerical safeguards (not settings: they guard degenerate geometry).
#: A spread (metres, or a singular value) at or below this is a single point.
POINT_SPREAD = 1e-9
#: A cross product of unit vectors shorter than this: (anti)parallel, no unique axis or plane.
PARALLEL_NORM = 1e-12
#: GPS positions spread less than this (metres) fix no scale, however small the GPS sigma.
MIN_GPS_SPREAD_M = 1.0
#: ... nor an RMS spread under this many GPS sigmas (a guard for direct callers: the stage's
#: ``has_baseline`` already refuses an extent under one sigma before SfM runs).
MIN_GPS_SPREAD_SIGMAS = 0.5


@dataclass
class Plane:
    """Plane ``normal . x + d = 0`` with a unit normal."""

    normal: np.ndarray
    d: float
    inliers: np.ndarray
    #: RMS distance of the inliers to the plane.
    rms: float

    def height(self, points: np.ndarray) -> np.ndarray:
        """Signed distance of ``points`` along the normal."""
        return np.asarray(points) @ self.normal + self.d

    def z_at(self, x: float, y: float) -> float:
        """Height of the plane at (x, y); the plane must not be vertical."""
        nx, ny, nz = self.normal
        return float(-(nx * x + ny * y + self.d) / nz)


def principal_axis_ratio(positions: np.ndarray) -> float:
    """Ratio of the 2nd to the 1st principal axis (standard deviations) of the positions.

    0 for perfectly collinear (or a single point), 1 for an isotropic spread.
    """
    pts = np.asarray(positions, float)
    if len(pts) < 2:
        return 0.0
    centered = pts - pts.mean(axis=0)
    s = np.linalg.svd(centered, compute_uv=False)
    if s[0] <= POINT_SPREAD:
        return 0.0
    return float(s[1] / s[0]) if len(s) > 1 else 0.0


def fit_plane_ransac(
    points: np.ndarray,
    threshold: float,
    rng: np.random.Generator | None = None,
    iterations: int = _DEFAULTS.plane_ransac_iterations,
) -> Plane | None:
    """Dominant plane through ``points`` (RANSAC on ``iterations`` 3-point samples, then least
    squares on the inliers)."""
    pts = np.asarray(points, float)
    if len(pts) < 3:
        return None
    rng = rng or np.random.default_rng(0)
    best: np.ndarray | None = None
    best_count = 0
    n = len(pts)
    for _ in range(iterations):
        sample = pts[rng.choice(n, 3, replace=False)]
        normal = np.cross(sample[1] - sample[0], sample[2] - sample[0])
        norm = np.linalg.norm(normal)
        if norm < PARALLEL_NORM:
            continue
        normal /= norm
        dist = np.abs((pts - sample[0]) @ normal)
        inliers = dist < threshold
        count = int(inliers.sum())
        if count > best_count:
            best_count, best = count, inliers
    if best is None or best_count < 3:
        return None
    # Least-squares refinement, twice (the refit plane may gain or lose a few inliers).
    inliers = best
    normal = np.array([0.0, 0.0, 1.0])
    centroid = pts[inliers].mean(axis=0)
    for _ in range(2):
        centroid = pts[inliers].mean(axis=0)
        _, _, vt = np.linalg.svd(pts[inliers] - centroid, full_matrices=False)
        normal = vt[-1]
        new_inliers = np.abs((pts - centroid) @ normal) < threshold
        if new_inliers.sum() < 3:
            break
        inliers = new_inliers
    d = -float(normal @ centroid)
    rms = float(np.sqrt(np.mean(((pts[inliers] @ normal) + d) ** 2)))
    return Plane(normal=normal, d=d, inliers=inliers, rms=rms)


def orient_toward(plane: Plane, cameras: np.ndarray) -> Plane:
    """Flip the normal so the cameras are on its positive side (aerial photos are above ground)."""
    if np.median(plane.height(cameras)) < 0:
        return Plane(-plane.normal, -plane.d, plane.inliers, plane.rms)
    return plane


def rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking unit vector ``a`` to unit vector ``b`` (Rodrigues)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    s = float(np.linalg.norm(v))
    if s < PARALLEL_NORM:
        if c > 0:
            return np.eye(3)
        # Opposite vectors: rotate 180 degrees about any axis perpendicular to a.
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)


def tilt_deg(normal: np.ndarray) -> float:
    """Angle between a plane normal and the vertical (degrees)."""
    n = np.asarray(normal, float) / np.linalg.norm(normal)
    return float(math.degrees(math.acos(min(1.0, abs(float(n[2]))))))


@dataclass
class Similarity:
    """``x -> scale * R @ x + t``."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, pts: np.ndarray) -> np.ndarray:
        return self.scale * (np.asarray(pts, float) @ self.rotation.T) + self.translation

    def compose(self, inner: Similarity) -> Similarity:
        """``self after inner``."""
        return Similarity(
            self.scale * inner.scale,
            self.rotation @ inner.rotation,
            self.scale * self.rotation @ inner.translation + self.translation,
        )

    def matrix(self) -> np.ndarray:
        """3x4 matrix [sR | t]."""
        return np.hstack([self.scale * self.rotation, self.translation[:, None]])

    @staticmethod
    def identity() -> Similarity:
        return Similarity(1.0, np.eye(3), np.zeros(3))


def umeyama(src: np.ndarray, dst: np.ndarray, dims: int = 3) -> Similarity:
    """Least-squares similarity src -> dst (Umeyama 1991), proper rotation only.

    With ``dims=2`` only x, y are fitted (rotation about z, i.e. yaw); z gets the same scale
    and its own translation.
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    a, b = src[:, :dims], dst[:, :dims]
    mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
    ac, bc = a - mu_a, b - mu_b
    var_a = float((ac**2).sum() / len(a))
    cov = bc.T @ ac / len(a)
    u, s, vt = np.linalg.svd(cov)
    sign = np.eye(dims)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[-1, -1] = -1
    r = u @ sign @ vt
    scale = float(np.trace(np.diag(s) @ sign) / var_a) if var_a > 0 else 1.0
    if dims == 3:
        t = mu_b - scale * r @ mu_a
        return Similarity(scale, r, t)
    rot = np.eye(3)
    rot[:2, :2] = r
    t = np.zeros(3)
    t[:2] = mu_b - scale * r @ mu_a
    t[2] = float(np.mean(dst[:, 2] - scale * src[:, 2]))
    return Similarity(scale, rot, t)


def robust_fit(
    src: np.ndarray,
    dst: np.ndarray,
    dims: int,
    sigma: float,
    rounds: int = _DEFAULTS.gps_outlier_rounds,
    cutoff: float = _DEFAULTS.gps_outlier_sigmas,
) -> tuple[Similarity, np.ndarray]:
    """Similarity with iterative rejection of GPS blunders: residuals above ``cutoff`` x the
    larger of ``sigma`` and the residuals' robust spread (``georeference.gps_outlier_sigmas``)."""
    keep = np.ones(len(src), bool)
    sim = umeyama(src, dst, dims)
    for _ in range(rounds):
        res = np.linalg.norm(sim.apply(src) - dst, axis=1)
        mad = 1.4826 * float(np.median(res[keep])) if keep.any() else 0.0
        new_keep = res <= cutoff * max(sigma, mad)
        if new_keep.sum() < max(2, len(src) // 2) or np.array_equal(new_keep, keep):
            break
        keep = new_keep
        sim = umeyama(src[keep], dst[keep], dims)
    return sim, keep


@dataclass
class Registration:
    """How one model was put into the local frame."""

    transform: Similarity
    method: str  # "upright" or "similarity"
    collinearity: float
    plane: Plane | None
    tilt_before_deg: float | None
    tilt_after_deg: float | None
    gps_inliers: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)


class RegistrationError(Exception):
    """The model cannot be put on the map (reason in the message)."""


def georegister(
    cameras: np.ndarray,
    gps: np.ndarray,
    points: np.ndarray,
    *,
    collinearity_ratio: float,
    plane_threshold_m: float,
    max_tilt_deg: float,
    gps_sigma_m: float,
    always_upright: bool = False,
    rng: np.random.Generator | None = None,
    plane_iterations: int = _DEFAULTS.plane_ransac_iterations,
    outlier_sigmas: float = _DEFAULTS.gps_outlier_sigmas,
    outlier_rounds: int = _DEFAULTS.gps_outlier_rounds,
) -> Registration:
    """Similarity taking a model (camera centres, 3D points) onto GPS positions, upright.

    ``cameras`` and ``gps`` are matching (N, 3) arrays; ``points`` the model's 3D points.
    The plane gives "up" when ``always_upright``, when the track is near-collinear, or when
    the full similarity tilts the plane by more than ``max_tilt_deg``.
    ``tilt_before_deg`` is the ground-plane tilt the plain 7-DOF GPS similarity gives (what
    ``align_reconstruction_to_locations`` would do); ``tilt_after_deg`` the tilt of the plane
    refitted after our registration.
    """
    cameras = np.asarray(cameras, float)
    gps = np.asarray(gps, float)
    scale = _gps_scale(cameras, gps, gps_sigma_m)
    ratio = principal_axis_ratio(gps)
    plane = _model_plane(points, cameras, plane_threshold_m / scale, rng, plane_iterations)

    plain, plain_keep = robust_fit(cameras, gps, 3, gps_sigma_m, outlier_rounds, outlier_sigmas)
    tilt_before = tilt_deg(plain.rotation @ plane.normal)

    method = "similarity"
    transform, keep = plain, plain_keep
    if always_upright or ratio < collinearity_ratio or tilt_before > max_tilt_deg:
        method = "upright"
        transform, keep = _upright_fit(
            cameras, gps, plane, gps_sigma_m, outlier_rounds, outlier_sigmas
        )

    pts_after = transform.apply(points[plane.inliers])
    refit = fit_plane_ransac(pts_after, plane_threshold_m, rng, plane_iterations)
    tilt_after = tilt_deg(refit.normal) if refit is not None else None
    return Registration(
        transform=transform,
        method=method,
        collinearity=ratio,
        plane=plane,
        tilt_before_deg=tilt_before,
        tilt_after_deg=tilt_after,
        gps_inliers=keep,
        info={"upright_reason": _upright_reason(method, ratio, collinearity_ratio, always_upright)},
    )


def _gps_scale(cameras: np.ndarray, gps: np.ndarray, gps_sigma_m: float) -> float:
    """Model units -> metres (RMS spreads of GPS over cameras); raises when the GPS positions
    cannot fix scale and orientation (fewer than 2, or all at about one position)."""
    if len(cameras) < 2:
        raise RegistrationError("fewer than 2 registered photos with GPS")
    spread_gps = float(np.sqrt(((gps - gps.mean(axis=0)) ** 2).sum(axis=1).mean()))
    spread_cam = float(np.sqrt(((cameras - cameras.mean(axis=0)) ** 2).sum(axis=1).mean()))
    if (
        spread_gps < max(MIN_GPS_SPREAD_M, MIN_GPS_SPREAD_SIGMAS * gps_sigma_m)
        or spread_cam <= POINT_SPREAD
    ):
        raise RegistrationError(
            f"GPS positions span only {spread_gps:.1f} m (all photos at about one position): "
            "scale and orientation cannot be fixed"
        )
    return spread_gps / spread_cam


def _model_plane(
    points: np.ndarray,
    cameras: np.ndarray,
    threshold: float,
    rng: np.random.Generator | None,
    iterations: int,
) -> Plane:
    """The ground plane in model units (``threshold`` too), normal toward the cameras."""
    if len(points) < 3:
        raise RegistrationError("too few 3D points to fit the ground plane")
    plane = fit_plane_ransac(points, threshold, rng, iterations)
    if plane is None:
        raise RegistrationError("no ground plane found among the 3D points")
    return orient_toward(plane, cameras)


def _upright_fit(
    cameras: np.ndarray,
    gps: np.ndarray,
    plane: Plane,
    gps_sigma_m: float,
    outlier_rounds: int,
    outlier_sigmas: float,
) -> tuple[Similarity, np.ndarray]:
    """The plane's normal rotated to vertical, then only yaw, scale and translation fitted to
    GPS; the similarity and the GPS inliers."""
    up = Similarity(1.0, rotation_between(plane.normal, np.array([0.0, 0.0, 1.0])), np.zeros(3))
    yaw, keep = robust_fit(up.apply(cameras), gps, 2, gps_sigma_m, outlier_rounds, outlier_sigmas)
    return yaw.compose(up), keep


def _upright_reason(
    method: str, ratio: float, collinearity_ratio: float, always_upright: bool
) -> str | None:
    """Why the plane gave "up" (None: the full similarity was kept)."""
    if ratio < collinearity_ratio:
        return "collinear"
    if always_upright:
        return "always"
    return "tilt" if method == "upright" else None


def ground_plane(
    points: np.ndarray,
    cameras: np.ndarray,
    threshold_m: float,
    rng: np.random.Generator | None = None,
    iterations: int = _DEFAULTS.plane_ransac_iterations,
) -> Plane | None:
    """The ground plane in the registered (metric, z-up) frame, normal pointing up."""
    plane = fit_plane_ransac(points, threshold_m, rng, iterations)
    return orient_toward(plane, cameras) if plane is not None else None
