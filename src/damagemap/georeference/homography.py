"""Per-photo image-to-ground homography from the photo's 2D-3D correspondences.

The ground under a photo is nearly flat, so pixel and ground coordinates are related by a
projective transformation (the paper's "Image-to-world projective transformation"). We fit it
with RANSAC from the photo's keypoints that have a triangulated 3D point, with the point
dropped vertically onto the ground (its x, y in the upright local frame). Points on trees or
roofs are the outliers RANSAC removes.

The RANSAC threshold is in *pixels*: OpenCV measures the error in the destination space, so
we fit ground -> pixel and invert.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from damagemap.config import GeoreferenceSettings

#: The settings' defaults, for callers (tests, benchmarks) that give no value.
_DEFAULTS = GeoreferenceSettings()

# Numerical safeguards (not settings: they guard degenerate input, the method has no say).
#: A homography needs 4 point pairs, whatever ``georeference.min_correspondences`` says.
HOMOGRAPHY_MIN_POINTS = 4
#: The least-squares refit on RANSAC's inliers needs twice the minimum to average noise.
REFIT_MIN_INLIERS = 8
#: |det| of a ground -> pixel homography below this: singular (the ground maps to a line).
SINGULAR_DET = 1e-18
#: |w| at the pixels that saw the ground below this: the ground is at infinity (no scale).
INFINITE_W = 1e-15


@dataclass
class HomographyFit:
    """Result of fitting one photo's homography."""

    #: 3x3 pixel (full resolution) -> ground (x east, y north) in the frame of ``ground``;
    #: None when it could not be fitted.
    homography: np.ndarray | None
    n_correspondences: int
    n_inliers: int
    #: Median reprojection error of the inliers (pixels), ground -> pixel.
    reprojection_error_px: float | None
    reason: str | None = None

    @property
    def inlier_ratio(self) -> float:
        return self.n_inliers / self.n_correspondences if self.n_correspondences else 0.0


def fit_homography(
    pixels: np.ndarray,
    ground: np.ndarray,
    threshold_px: float,
    min_correspondences: int,
    seed: int = _DEFAULTS.seed,
    max_iterations: int = _DEFAULTS.homography_ransac_iterations,
    confidence: float = _DEFAULTS.homography_ransac_confidence,
) -> HomographyFit:
    """RANSAC homography pixel -> ground from (N, 2) ``pixels`` and (N, 2) ``ground`` points
    (OpenCV's, at most ``max_iterations`` with this ``confidence``)."""
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    ground = np.asarray(ground, np.float64).reshape(-1, 2)
    n = len(pixels)
    if n < max(HOMOGRAPHY_MIN_POINTS, min_correspondences):
        return HomographyFit(
            None,
            n,
            0,
            None,
            f"only {n} keypoints with 3D points (need {max(HOMOGRAPHY_MIN_POINTS, min_correspondences)})",
        )
    # Condition the ground side: subtract its centroid (absolute UTM numbers lose precision).
    centre = ground.mean(axis=0)
    g = ground - centre
    cv2.setRNGSeed(seed)
    h_g2p, mask = cv2.findHomography(
        g, pixels, cv2.RANSAC, threshold_px, maxIters=max_iterations, confidence=confidence
    )
    if (
        h_g2p is None
        or mask is None
        or not np.isfinite(h_g2p).all()
        or abs(np.linalg.det(h_g2p)) < SINGULAR_DET
    ):
        return HomographyFit(None, n, 0, None, "homography RANSAC found no consistent model")
    inl = mask.ravel().astype(bool)
    if inl.sum() >= REFIT_MIN_INLIERS:
        # Least-squares refit on the inliers (RANSAC's model comes from the best minimal set).
        refit, _ = cv2.findHomography(g[inl], pixels[inl], 0)
        if refit is not None and np.isfinite(refit).all():
            h_g2p = refit
    proj = cv2.perspectiveTransform(g.reshape(-1, 1, 2), h_g2p).reshape(-1, 2)
    err = np.linalg.norm(proj - pixels, axis=1)
    inl = err < threshold_px
    h_p2g = np.linalg.inv(h_g2p)
    shift = np.array([[1.0, 0.0, centre[0]], [0.0, 1.0, centre[1]], [0.0, 0.0, 1.0]])
    h = shift @ h_p2g
    # A homography is defined up to scale *and sign*; the horizon test needs w > 0 in front of
    # the camera, so scale it such that w = 1 (typically) at the pixels that saw the ground.
    _, w = apply_homography(h, pixels[inl] if inl.any() else pixels)
    w_ref = float(np.median(w))
    if abs(w_ref) < INFINITE_W:
        return HomographyFit(None, n, 0, None, "degenerate homography (ground at infinity)")
    h = h / w_ref
    return HomographyFit(
        homography=h,
        n_correspondences=n,
        n_inliers=int(inl.sum()),
        reprojection_error_px=float(np.median(err[inl])) if inl.any() else None,
    )


def apply_homography(h: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map (N, 2) points; returns the mapped points and the homogeneous w (sign = in front)."""
    pts = np.asarray(pts, float).reshape(-1, 2)
    hom = np.column_stack([pts, np.ones(len(pts))]) @ np.asarray(h, float).T
    w = hom[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / w[:, None]
    return out, w
