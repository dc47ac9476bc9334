"""Georeference geometry on synthetic data: plane RANSAC, up-vector, similarities, homography
fitting and the horizon / area / aspect filters. No COLMAP, all fast."""

from __future__ import annotations

import math

import numpy as np
import pytest

from damagemap.georeference import footprint as fpm
from damagemap.georeference import upright
from damagemap.georeference.homography import apply_homography, fit_homography


def rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def rot_z(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def camera(
    pitch_deg: float,
    height: float,
    yaw_deg: float = 0.0,
    f: float = 1000.0,
    w: int = 1600,
    h: int = 1200,
):
    """A camera at (0, 0, height) looking down, tilted ``pitch_deg`` from nadir toward +y.

    Returns K, R (cam from world), t, and the exact pixel -> ground (z = 0) homography.
    """
    k = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    # Nadir camera: x_cam = east, y_cam = south (image y down), z_cam = down.
    nadir = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])
    r = rot_x(-pitch_deg) @ nadir @ rot_z(-yaw_deg)
    centre = np.array([0.0, 0.0, height])
    t = -r @ centre
    g2p = k @ np.column_stack([r[:, 0], r[:, 1], t])
    return k, r, t, np.linalg.inv(g2p)


def project(k, r, t, pts):
    cam = pts @ r.T + t
    uv = cam @ k.T
    return uv[:, :2] / uv[:, 2:3], cam[:, 2]


# -- plane and up-vector -----------------------------------------------------------------------


def test_plane_ransac_finds_ground_despite_outliers():
    rng = np.random.default_rng(1)
    ground = np.column_stack(
        [rng.uniform(-100, 100, 400), rng.uniform(-100, 100, 400), rng.normal(0, 0.3, 400)]
    )
    trees = np.column_stack(
        [rng.uniform(-100, 100, 100), rng.uniform(-100, 100, 100), rng.uniform(5, 20, 100)]
    )
    tilt = rot_x(20.0)
    pts = np.vstack([ground, trees]) @ tilt.T
    plane = upright.fit_plane_ransac(pts, 1.0, rng)
    assert plane is not None
    true_normal = tilt @ np.array([0, 0, 1.0])
    assert abs(abs(plane.normal @ true_normal) - 1) < 1e-3
    assert plane.inliers[:400].mean() > 0.95 and plane.inliers[400:].mean() < 0.1
    cams = np.array([[0, 0, 100.0]]) @ tilt.T
    up = upright.orient_toward(plane, cams)
    assert up.normal @ true_normal > 0.999


def test_plane_needs_three_points():
    assert upright.fit_plane_ransac(np.zeros((2, 3)), 1.0) is None


@pytest.mark.parametrize("a", [[0, 0, 1.0], [1, 0, 0], [0.3, -0.2, 0.9], [0, 0, -1.0]])
def test_rotation_between(a):
    r = upright.rotation_between(np.array(a), np.array([0, 0, 1.0]))
    assert np.allclose(r @ (np.array(a) / np.linalg.norm(a)), [0, 0, 1], atol=1e-9)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-9) and np.linalg.det(r) > 0


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(2)
    src = rng.normal(size=(20, 3))
    true = upright.Similarity(3.5, rot_z(40) @ rot_x(15), np.array([10.0, -5.0, 2.0]))
    est = upright.umeyama(src, true.apply(src))
    assert est.scale == pytest.approx(3.5)
    assert np.allclose(est.rotation, true.rotation, atol=1e-9)
    assert np.allclose(est.translation, true.translation, atol=1e-9)


def test_collinearity_ratio():
    line = np.column_stack([np.linspace(0, 1000, 30), np.zeros(30), np.zeros(30)])
    assert upright.principal_axis_ratio(line) == pytest.approx(0.0, abs=1e-9)
    grid = np.array([[x, y, 0.0] for x in range(5) for y in range(5)])
    assert upright.principal_axis_ratio(grid) == pytest.approx(1.0)
    assert upright.principal_axis_ratio(np.zeros((1, 3))) == 0.0


def synthetic_line_model(roll_deg: float, seed: int = 3, gps_sigma: float = 4.0):
    """A single flight line 100 m above flat ground, seen in a model frame whose roll about the
    line (plus scale, yaw, offset) is arbitrary; GPS has noise."""
    rng = np.random.default_rng(seed)
    n = 24
    cams_true = np.column_stack([np.linspace(-400, 400, n), np.zeros(n), np.full(n, 100.0)])
    pts_true = np.column_stack(
        [rng.uniform(-450, 450, 600), rng.uniform(-80, 80, 600), rng.normal(0, 0.2, 600)]
    )
    gps = cams_true + rng.normal(0, gps_sigma, cams_true.shape) * [1, 1, 2]
    # model = inverse of a similarity with a roll about the line (x axis)
    model_from_true = upright.Similarity(
        0.05, rot_z(30) @ rot_x(roll_deg), np.array([1.0, 2.0, 3.0])
    )
    return (
        model_from_true.apply(cams_true),
        model_from_true.apply(pts_true),
        gps,
        cams_true,
        pts_true,
    )


def test_georegister_collinear_track_is_upright():
    cams, pts, gps, cams_true, pts_true = synthetic_line_model(roll_deg=60.0)
    reg = upright.georegister(
        cams,
        gps,
        pts,
        collinearity_ratio=0.1,
        plane_threshold_m=1.0,
        max_tilt_deg=10.0,
        gps_sigma_m=4.0,
    )
    assert reg.method == "upright"
    assert reg.collinearity < 0.1
    assert reg.tilt_after_deg is not None and reg.tilt_after_deg < 0.5
    # The plain GPS similarity leaves the roll to the GPS noise: (usually) visibly tilted.
    assert reg.tilt_before_deg is not None
    ground = reg.transform.apply(pts)
    err = np.linalg.norm(ground[:, :2] - pts_true[:, :2], axis=1)
    assert np.median(err) < 4.0  # Only the GPS noise (4 m, averaged over 24 photos) remains.
    assert np.std(ground[:, 2]) < 0.5


def test_georegister_spread_track_uses_full_similarity():
    rng = np.random.default_rng(4)
    cams_true = np.array(
        [[x, y, 120.0] for x in np.linspace(-300, 300, 6) for y in np.linspace(-300, 300, 5)]
    )
    pts_true = np.column_stack(
        [rng.uniform(-350, 350, 500), rng.uniform(-350, 350, 500), rng.normal(0, 0.2, 500)]
    )
    gps = cams_true + rng.normal(0, 2.0, cams_true.shape)
    sim = upright.Similarity(2.0, rot_z(-70) @ rot_x(25), np.array([5.0, 0.0, -3.0]))
    reg = upright.georegister(
        sim.apply(cams_true),
        gps,
        sim.apply(pts_true),
        collinearity_ratio=0.1,
        plane_threshold_m=1.0,
        max_tilt_deg=10.0,
        gps_sigma_m=2.0,
    )
    assert reg.method == "similarity"
    assert reg.tilt_after_deg is not None and reg.tilt_after_deg < 1.0
    forced = upright.georegister(
        sim.apply(cams_true),
        gps,
        sim.apply(pts_true),
        collinearity_ratio=0.1,
        plane_threshold_m=1.0,
        max_tilt_deg=10.0,
        gps_sigma_m=2.0,
        always_upright=True,
    )
    assert (
        forced.method == "upright"
        and forced.tilt_after_deg is not None
        and forced.tilt_after_deg < 0.05
    )


def test_georegister_rejects_single_position():
    cams = np.random.default_rng(0).normal(size=(5, 3))
    gps = np.zeros((5, 3))
    with pytest.raises(upright.RegistrationError, match="one position"):
        upright.georegister(
            cams,
            gps,
            cams,
            collinearity_ratio=0.1,
            plane_threshold_m=1,
            max_tilt_deg=10,
            gps_sigma_m=4,
        )


# -- homography --------------------------------------------------------------------------------


def test_fit_homography_recovers_camera_homography_with_outliers():
    rng = np.random.default_rng(5)
    k, r, t, h_true = camera(pitch_deg=30, height=300)
    ground = np.column_stack(
        [rng.uniform(-300, 300, 2000), rng.uniform(-100, 900, 2000), np.zeros(2000)]
    )
    pix, depth = project(k, r, t, ground)
    ok = (depth > 0) & (pix[:, 0] >= 0) & (pix[:, 0] < 1600) & (pix[:, 1] >= 0) & (pix[:, 1] < 1200)
    pix, g = pix[ok][:300], ground[ok][:300, :2]
    g_noisy = g.copy()
    g_noisy[:90] += rng.normal(0, 60, (90, 2))  # 30% outliers (trees, mismatches)
    offset = np.array([500000.0, 4000000.0])  # absolute UTM numbers must not hurt conditioning
    fit = fit_homography(
        pix + rng.normal(0, 0.5, pix.shape),
        g_noisy + offset,
        threshold_px=4.0,
        min_correspondences=12,
    )
    assert fit.homography is not None
    assert 0.6 < fit.inlier_ratio < 0.75
    test = np.array([[0, 0], [1600, 1200], [800, 600], [100, 1100]], float)
    est, w = apply_homography(fit.homography, test)
    ref, _ = apply_homography(h_true, test)
    assert np.all(w > 0)
    assert np.max(np.linalg.norm(est - offset - ref, axis=1)) < 3.0


def test_fit_homography_too_few_points():
    fit = fit_homography(np.zeros((3, 2)), np.zeros((3, 2)), 4.0, 12)
    assert fit.homography is None and "only 3" in (fit.reason or "")


# -- footprints and filters --------------------------------------------------------------------


def test_nadir_footprint_used():
    _, _, _, h = camera(pitch_deg=0, height=200)
    out = fpm.assess(h, 1600, 1200, 0.8, fpm.FootprintFilters())
    assert out.status == fpm.STATUS_USED and not out.crosses_horizon
    # 1600 x 1200 px at f = 1000 px from 200 m: 320 m x 240 m.
    assert out.area_km2 == pytest.approx(0.32 * 0.24, rel=1e-6)
    assert out.aspect_ratio == pytest.approx(320 / 240, rel=1e-6)
    assert out.geometry is not None and out.geometry.contains(fpm.Point(0, 0))


def test_horizon_photo_dropped_or_clipped():
    # Pitch 60 deg from nadir with a 31 deg half vertical fov: the top border is above the horizon.
    _, _, _, h = camera(pitch_deg=60, height=300)
    assert fpm.crosses_horizon(h, 1600, 1200)
    dropped = fpm.assess(h, 1600, 1200, 0.9, fpm.FootprintFilters())
    assert dropped.status == fpm.STATUS_HORIZON and dropped.geometry is None
    filters = fpm.FootprintFilters(
        horizon="clip", clip_min_depression_deg=10.0, clip_max_range_m=1500.0
    )
    clipped = fpm.assess(h, 1600, 1200, 0.9, filters, nadir_xy=np.zeros(2), camera_height_m=300.0)
    assert clipped.clipped and clipped.geometry is not None
    dist = np.hypot(*np.asarray(clipped.geometry.exterior.coords).T)
    assert dist.max() <= 1500.0 + 1.0
    assert clipped.status in (fpm.STATUS_USED, fpm.STATUS_TOO_ELONGATED, fpm.STATUS_TOO_LARGE)


def test_oblique_below_horizon_not_flagged():
    _, _, _, h = camera(pitch_deg=45, height=300)
    assert not fpm.crosses_horizon(h, 1600, 1200)


def test_area_aspect_and_inlier_filters():
    _, _, _, h = camera(pitch_deg=0, height=200)
    assert (
        fpm.assess(h, 1600, 1200, 0.8, fpm.FootprintFilters(max_area_km2=0.05)).status
        == fpm.STATUS_TOO_LARGE
    )
    assert (
        fpm.assess(h, 1600, 1200, 0.8, fpm.FootprintFilters(max_aspect=1.2)).status
        == fpm.STATUS_TOO_ELONGATED
    )
    low = fpm.assess(h, 1600, 1200, 0.1, fpm.FootprintFilters())
    assert (
        low.status == fpm.STATUS_LOW_INLIERS
        and low.geometry is not None
        and low.area_km2 is not None
    )
    # An oblique view is a trapezoid, longer in the viewing direction.
    _, _, _, h2 = camera(pitch_deg=50, height=300)
    assert fpm.assess(h2, 1600, 1200, 0.8, fpm.FootprintFilters()).aspect_ratio > 1.0


# -- SfM helpers (no COLMAP run) -----------------------------------------------------------------


def test_intrinsics_from_exif():
    from damagemap.georeference.sfm import camera_group_key, intrinsics_for
    from damagemap.ingest import PhotoRecord

    base = {"image": "a.jpg", "status": "ok", "width": 1600, "height": 1200}
    with_sensor = PhotoRecord(**base, focal_mm=4.3, sensor_width_mm=5.0, focal_35mm=28.0)
    assert intrinsics_for(with_sensor).focal_px == pytest.approx(4.3 / 5.0 * 1600)
    eq35 = PhotoRecord(**base, focal_35mm=43.27)
    assert intrinsics_for(eq35).focal_px == pytest.approx(2000.0, rel=1e-3)  # diagonal 2000 px
    none = PhotoRecord(**base)
    intr = intrinsics_for(none)
    assert (
        intr.source == "default" and not intr.has_prior and intr.focal_px == pytest.approx(1920.0)
    )
    # Same camera and zoom, slightly different per-file sensor sizes: one camera group.
    other = PhotoRecord(
        **{**base, "image": "b.jpg"}, focal_mm=4.3, sensor_width_mm=5.5, focal_35mm=26.0
    )
    assert camera_group_key(with_sensor) == camera_group_key(other)
    zoomed = PhotoRecord(**{**base, "image": "c.jpg"}, focal_mm=8.0, sensor_width_mm=5.0)
    assert camera_group_key(zoomed) != camera_group_key(with_sensor)


def test_pairs_sequential_and_gps_radius():
    from damagemap.config import GeoreferenceSettings
    from damagemap.georeference.sfm import gps_pair_radius, select_pairs, sequential_pairs

    s = GeoreferenceSettings(sequential_overlap=2, gps_max_neighbors=2)
    assert sequential_pairs(4, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    # Two views can only overlap when closer than the sum of their ranges.
    assert gps_pair_radius(100.0, 150.0, s) == pytest.approx(250.0)
    # Photos 0..5 along a line 200 m apart, then photo 6 back next to photo 0 (a second pass).
    pos = np.array([[200.0 * i, 0, 450] for i in range(6)] + [[10.0, 5.0, 450]])
    seq = set(sequential_pairs(7, 2))
    pairs = select_pairs(pos, np.full(7, 300.0), s, exclude=seq)
    assert (0, 6) in pairs  # GPS proximity across passes
    assert all(i < j for i, j in pairs) and not (set(pairs) & seq)
    # Ranked by view overlap, capped per photo: photo 6 picks 0 and 1, not the far ones.
    assert {j for i, j in pairs if i == 0} | {i for i, j in pairs if j == 0} >= {6}
    assert (5, 6) not in pairs
    short = select_pairs(pos, np.full(7, 60.0), s, exclude=seq)
    assert short == [(0, 6)]  # 200 m apart with 60 m ranges: only the second pass overlaps
    # "only" restricts which photos pick more candidates.
    extra = select_pairs(pos, np.full(7, 300.0), s, exclude=seq, per_photo=1, only={3})
    assert len(extra) == 1 and 3 in extra[0]


def test_view_overlap_of_view_disks():
    from damagemap.georeference.sfm import view_overlap

    d = np.array([0.0, 50.0, 100.0, 199.0, 200.0, 500.0])
    ov = view_overlap(d, 100.0, 100.0)
    assert ov[0] == pytest.approx(1.0) and ov[-1] == 0.0 and ov[-2] == 0.0
    assert np.all(np.diff(ov) <= 0)  # farther = less overlap
    # Equal disks at one radius apart: lens area / disk area = 2/3 - sqrt(3)/(2 pi).
    assert ov[2] == pytest.approx(2 / 3 - np.sqrt(3) / (2 * np.pi), rel=1e-6)
    assert view_overlap(np.array([10.0]), 100.0, 20.0)[0] == pytest.approx(1.0)  # inside


def test_pair_depths_recover_metric_distance():
    """Two nadir cameras 40 m apart (GPS), 80 m above flat ground: depths come out metric."""
    from types import SimpleNamespace

    import pycolmap

    from damagemap.georeference.sfm import Intrinsics, pair_depths

    rng = np.random.default_rng(0)
    intr = Intrinsics(1600, 1200, 1400.0, "focal_mm+sensor")
    ground = np.column_stack([rng.uniform(-40, 80, 300), rng.uniform(-40, 40, 300), np.zeros(300)])
    k = np.array([[1400.0, 0, 800], [0, 1400.0, 600], [0, 0, 1]])

    def proj(center):
        # Camera looking straight down: x_cam = x, y_cam = -y, z_cam = h - z.
        cam = np.column_stack(
            [ground[:, 0] - center[0], -(ground[:, 1] - center[1]), center[2] - ground[:, 2]]
        )
        uv = (k @ cam.T).T
        return uv[:, :2] / uv[:, 2:]

    kp1, kp2 = proj((0.0, 0.0, 80.0)), proj((40.0, 0.0, 80.0))
    # cam2_from_cam1: same rotation, camera 2 is +40 m in x => t = -40 x (unit length here).
    pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([-1.0, 0.0, 0.0]))
    tvg = SimpleNamespace(
        inlier_matches=np.column_stack([np.arange(300), np.arange(300)]), cam2_from_cam1=pose
    )
    depths = pair_depths(tvg, kp1, kp2, intr, intr, baseline_m=40.0)
    true = np.linalg.norm(ground - np.array([0.0, 0.0, 80.0]), axis=1)
    assert len(depths) == 300
    np.testing.assert_allclose(np.sort(depths), np.sort(true), rtol=1e-6)
    empty = SimpleNamespace(inlier_matches=np.zeros((0, 2), int), cam2_from_cam1=pose)
    assert len(pair_depths(empty, kp1, kp2, intr, intr, 40.0)) == 0
