"""The flight simulator: exact rendering, truth consistency, EXIF, determinism, CLI.

Small flights (400 x 300 px, a few photos, a coarse texture) keep the whole file fast.
"""

from __future__ import annotations

import json
from dataclasses import replace
from datetime import datetime
from pathlib import Path

import cv2
import numpy as np
import piexif
import pytest
import shapely
from click.testing import CliRunner

from damagemap.cli import cli
from damagemap.errors import ConfigError
from damagemap.geo import LocalFrame
from damagemap.simulate import (
    Camera,
    FlightSpec,
    SimulatedFlight,
    load_truth,
    look_rotation,
    simulate_flight,
)
from damagemap.simulate.ground import Ground, Raster
from damagemap.simulate.render import RenderOptions, camera_footprint, intersect_ground, render

SMALL = FlightSpec(
    images=4,
    width=400,
    agl_m=250.0,
    ground_resolution_m=1.0,
    max_texels=1_500_000,
    max_range_m=1500.0,
    horizon_fraction=0.25,
    seed=3,
)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> SimulatedFlight:
    return simulate_flight(tmp_path_factory.mktemp("sim") / "flight", SMALL)


def _dot_ground(res: float = 0.5, size: int = 800) -> tuple[Ground, np.ndarray]:
    """A dark ground with bright Gaussian dots at known local positions."""
    tex = np.full((size, size, 3), 30, np.uint8)
    rng = np.random.default_rng(0)
    x0, y1 = 1000.0, 5000.0
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    dots = []
    img = np.zeros((size, size), np.float32)
    # A jittered grid, 30 m apart, so neighbouring dots never share a centroid window.
    for gc in range(40, size - 40, 60):
        for gr in range(40, size - 40, 60):
            c, r = gc + rng.uniform(-8, 8), gr + rng.uniform(-8, 8)
            img += 200.0 * np.exp(-((xx + 0.5 - c) ** 2 + (yy + 0.5 - r) ** 2) / (2 * 2.0**2))
            dots.append((x0 + c * res, y1 - r * res))
    tex[:] = np.clip(30 + img, 0, 255).astype(np.uint8)[..., None]
    ground = Ground(
        x0=x0,
        y1=y1,
        res=res,
        texture=tex,
        flood_field=np.full((size // 4, size // 4), -1.0, np.float32),
        flood_res=res * 4,
        ground_elevation_m=5.0,
    )
    return ground, np.array(dots)


@pytest.mark.parametrize(("k1", "fine"), [(0.0, False), (-0.08, False), (0.0, True)])
def test_projected_ground_points_land_on_their_rendered_pixels(k1: float, fine: bool) -> None:
    ground, dots = _dot_ground()
    if fine:
        # The dots as the fine window of a 4x coarser ground: close views must use it.
        coarse = cv2.resize(ground.texture, (200, 200), interpolation=cv2.INTER_AREA)
        ground = replace(
            ground, res=2.0, texture=coarse, fine=Raster(ground.x0, ground.y1, 0.5, ground.texture)
        )
    # A camera south of the square, 120 m up, looking north 40 deg off nadir.
    C = np.array([1200.0, 5000.0 - 400 * 0.5 - 100.0, 125.0])
    cam = Camera(
        width=400,
        height=300,
        f=330.0,
        cx=200.0,
        cy=150.0,
        R=look_rotation(0.0, 40.0, 3.0),
        C=C,
        k1=k1,
    )
    opts = RenderOptions(visibility_m=0.0, detail=0.0)
    r = render(cam, ground, opts, np.random.default_rng(0))
    gray = r.image.mean(axis=2)
    # Near dots peak at ~220 from a 0.5 m texture; from the 2 m coarse one only at ~165.
    assert gray[150:].max() > 200
    pts = np.column_stack([dots, np.full(len(dots), 5.0)])
    uv, depth = cam.project(pts)
    checked = 0
    for (u, v), z in zip(uv, depth, strict=True):
        # Far dots near the top are heavily compressed (mip-filtered, distortion varies across
        # the blob), which biases a centroid; the exactness check uses the nearer 3/4 of rows.
        if not (z > 0 and 12 <= u < 388 and 75 <= v < 288):
            continue
        # Intensity-weighted centroid of the dot around its projection (pixel centres at +0.5).
        i0, j0 = int(u), int(v)
        win = gray[j0 - 6 : j0 + 7, i0 - 6 : i0 + 7] - 30.0
        win = np.clip(win, 0, None)
        if win.sum() < 200:
            continue
        jj, ii = np.mgrid[j0 - 6 : j0 + 7, i0 - 6 : i0 + 7]
        cu = float((win * (ii + 0.5)).sum() / win.sum())
        cv_ = float((win * (jj + 0.5)).sum() / win.sum())
        assert abs(cu - u) < 0.25 and abs(cv_ - v) < 0.25, (u, v, cu, cv_)
        checked += 1
    assert checked >= 8


def test_mask_is_the_flood_field_at_each_pixels_ground_point(flight: SimulatedFlight) -> None:
    truth = load_truth(flight.root)
    ground = flight.ground
    assert ground is not None
    rng = np.random.default_rng(1)
    n_flooded = 0
    for cam in truth.cameras:
        mask = cv2.imread(str(truth.mask_path(cam.image)), cv2.IMREAD_UNCHANGED)
        assert mask.shape == (cam.height, cam.width) and set(np.unique(mask)) <= {0, 255}
        cols = rng.integers(0, cam.width, 400)
        rows = rng.integers(0, cam.height, 400)
        # Independent path: the true homography of the (undistorted) pixel centre.
        H = cam.pixel_to_ground_homography(truth.ground_elevation_m)
        p = H @ np.vstack([cols + 0.5, rows + 0.5, np.ones(len(cols))])
        valid = p[2] > 0
        x, y = p[0] / p[2], p[1] / p[2]
        rng_m = np.hypot(x - cam.center_local[0], y - cam.center_local[1])
        # Rays above the horizon give p[2] < 0: those pixels must be dry sky.
        expected = valid & (rng_m <= truth.max_range_m) & ground.is_flooded(x, y)
        far_edge = valid & (np.abs(rng_m - truth.max_range_m) < 1.0)
        margin = np.abs(ground.flood_value(x, y)) < 1e-4
        ok = ~(far_edge | margin)
        np.testing.assert_array_equal(mask[rows, cols][ok] > 0, expected[ok])
        n_flooded += int(expected.sum())
    assert n_flooded > 0, "the small flight should see some flood"


def test_flood_polygons_agree_with_the_flood_field(flight: SimulatedFlight) -> None:
    ground = flight.ground
    assert ground is not None
    flood = flight.flood
    rng = np.random.default_rng(2)
    bx0, by0, bx1, by1 = flight.boundary.bounds
    x = rng.uniform(bx0, bx1, 3000)
    y = rng.uniform(by0, by1, 3000)
    pts = shapely.points(x, y)
    inside_b = shapely.contains(flight.boundary, pts)
    in_poly = shapely.contains(flood, pts)
    edge = shapely.distance(flood.boundary, pts) < 0.5 * ground.flood_res
    ok = inside_b & ~edge
    np.testing.assert_array_equal(in_poly[ok], ground.is_flooded(x, y)[ok])
    frac = flood.area / flight.boundary.area
    assert abs(frac - SMALL.flood_fraction) < 0.05


def test_simulated_area_covers_the_flight_track(flight: SimulatedFlight) -> None:
    """Estimate (a) needs the GPS points inside the boundary, and the flood truth there."""
    ground = flight.ground
    assert ground is not None
    frame = LocalFrame(json.loads(flight.cameras_json.read_text())["epsg"])
    seen = shapely.union_all(list(flight.footprints.values()))
    for cam in load_truth(flight.root).cameras:
        centre = shapely.Point(cam.center_local[:2])
        assert not seen.contains(centre)  # an oblique camera does not see the ground below it
        gx, gy = frame.to_local(cam.exif_gps[1], cam.exif_gps[0])
        for x, y in ((cam.center_local[0], cam.center_local[1]), (gx, gy)):
            # Inside the boundary by (about) the track buffer, with the flood field defined.
            assert flight.boundary.contains(shapely.Point(x, y).buffer(0.9 * SMALL.track_buffer_m))
            assert ground.flood_value(np.array([x]), np.array([y]))[0] != -1.0


def test_footprints_are_exactly_the_ground_seen_in_the_frame(flight: SimulatedFlight) -> None:
    truth = load_truth(flight.root)
    fps = truth.footprints()
    rng = np.random.default_rng(3)
    for cam in truth.cameras:
        fp = fps[cam.image]
        assert fp.is_valid and fp.area > 0
        x0, y0, x1, y1 = fp.buffer(50).bounds
        x, y = rng.uniform(x0, x1, 2000), rng.uniform(y0, y1, 2000)
        uv = cam.project(np.column_stack([x, y, np.full(len(x), truth.ground_elevation_m)]))
        in_frame = (
            (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height)
        )
        near = np.hypot(x - cam.center_local[0], y - cam.center_local[1]) <= truth.max_range_m
        pts = shapely.points(x, y)
        # WGS84 round trip (7 decimals ~ 1 cm) and densified edges: skip a 0.5 m band.
        ok = shapely.distance(fp.boundary, pts) > 0.5
        np.testing.assert_array_equal(shapely.contains(fp, pts)[ok], (in_frame & near)[ok])
    assert any(c.horizon for c in truth.cameras)


def test_horizon_photos_show_sky_and_a_clipped_footprint(flight: SimulatedFlight) -> None:
    truth = load_truth(flight.root)
    cams = [c for c in truth.cameras if c.horizon]
    assert cams
    for cam in cams:
        img = cv2.imread(str(flight.images_dir / cam.image))
        mask = cv2.imread(str(truth.mask_path(cam.image)), cv2.IMREAD_UNCHANGED)
        assert mask[:5].max() == 0  # Sky rows are never flood.
        top = img[:5].astype(float).mean(axis=(0, 1))
        assert top[0] > top[2]  # BGR: blue sky above.
        fp = truth.footprints()[cam.image]
        c = shapely.Point(cam.center_local[:2])
        assert fp.hausdorff_distance(c) <= truth.max_range_m + 1.0


def test_truth_file_conventions_and_exif_gps(flight: SimulatedFlight) -> None:
    data = json.loads(flight.cameras_json.read_text())
    assert "camera_frame" in data["conventions"] and data["epsg"] == 32615
    frame = LocalFrame(data["epsg"])
    times = []
    for cam in load_truth(flight.root).cameras:
        exif = piexif.load(str(flight.images_dir / cam.image))
        gps = exif["GPS"]

        def deg(v: tuple[tuple[int, int], ...]) -> float:
            return v[0][0] / v[0][1] + v[1][0] / v[1][1] / 60 + v[2][0] / v[2][1] / 3600

        lat = deg(gps[piexif.GPSIFD.GPSLatitude]) * (
            1 if gps[piexif.GPSIFD.GPSLatitudeRef] == b"N" else -1
        )
        lon = deg(gps[piexif.GPSIFD.GPSLongitude]) * (
            1 if gps[piexif.GPSIFD.GPSLongitudeRef] == b"E" else -1
        )
        alt = gps[piexif.GPSIFD.GPSAltitude][0] / gps[piexif.GPSIFD.GPSAltitude][1]
        assert lat == pytest.approx(cam.exif_gps[0], abs=1e-7) and lon == pytest.approx(
            cam.exif_gps[1], abs=1e-7
        )
        assert alt == pytest.approx(cam.exif_gps[2], abs=0.01)
        # The true centre in WGS84 matches the local centre.
        x, y = frame.to_local(cam.center_wgs84[1], cam.center_wgs84[0])
        assert np.hypot(x - cam.center_local[0], y - cam.center_local[1]) < 0.01
        assert exif["Exif"][piexif.ExifIFD.FocalLengthIn35mmFilm] == 35
        assert exif["Exif"][piexif.ExifIFD.PixelXDimension] == cam.width
        stamp = exif["Exif"][piexif.ExifIFD.DateTimeOriginal].decode()
        sub = exif["Exif"][piexif.ExifIFD.SubSecTimeOriginal].decode()
        t = datetime.fromisoformat(cam.time)
        assert (stamp, sub) == (t.strftime("%Y:%m:%d %H:%M:%S"), f"{t.microsecond // 10000:02d}")
        times.append(t)
        # The true homography agrees with the camera projection.
        H = np.linalg.inv(cam.pixel_to_ground_homography(flight.ground_elevation_m))
        g = np.array([cam.center_local[0] + 30.0, cam.center_local[1] + 400.0, 1.0])
        uv_h = H @ g
        uv_p = cam.project(np.array([[g[0], g[1], flight.ground_elevation_m]]))[0]
        if np.isfinite(uv_p).all() and uv_h[2] > 0:
            np.testing.assert_allclose(uv_h[:2] / uv_h[2], uv_p, atol=1e-6)
    assert times == sorted(times)


def test_same_seed_same_bytes_other_seed_other_flight(tmp_path: Path) -> None:
    spec = replace(SMALL, images=2, horizon_fraction=0.0, max_texels=400_000)
    a = simulate_flight(tmp_path / "a", spec)
    b = simulate_flight(tmp_path / "b", spec, workers=1)  # Threads must not change a byte.
    c = simulate_flight(tmp_path / "c", replace(spec, seed=spec.seed + 1))
    for pa, pb, pc in zip(a.images, b.images, c.images, strict=True):
        assert pa.read_bytes() == pb.read_bytes()
        assert pa.read_bytes() != pc.read_bytes()
    assert a.cameras_json.read_text() == b.cameras_json.read_text()
    assert a.flood_geojson.read_text() == b.flood_geojson.read_text()


def test_dem_mode_renders_relief_and_writes_it(tmp_path: Path) -> None:
    spec = replace(SMALL, images=2, horizon_fraction=0.0, max_texels=400_000, dem_relief_m=12.0)
    sim = simulate_flight(tmp_path / "dem", spec)
    assert (sim.truth_dir / "dem.tif").exists()
    ground = sim.ground
    assert ground is not None and ground.dem is not None
    cam = sim.cameras[0].camera()
    # The ray-relief intersection converged: the hit point, on the DEM, projects back onto
    # the pixel it came from.
    rng = np.random.default_rng(4)
    u, v = rng.uniform(0, cam.width, 300), rng.uniform(0, cam.height, 300)
    x, y, _t, hits = intersect_ground(cam, ground, cam.pixel_rays(u, v))
    assert hits.all()
    z = ground.height_at(x, y)
    assert np.ptp(z) > 1.0  # The view really spans relief.
    uv, _ = cam.project(np.column_stack([x, y, z]))
    np.testing.assert_allclose(uv, np.column_stack([u, v]), atol=0.01)
    r = render(cam, ground, RenderOptions(detail=0.0), np.random.default_rng(0))
    assert r.ground.mean() > 0.9
    # The water rose over this terrain: flooded ground lies lower than dry ground.
    bx0, by0, bx1, by1 = sim.boundary.bounds
    px, py = rng.uniform(bx0, bx1, 4000), rng.uniform(by0, by1, 4000)
    wet = ground.is_flooded(px, py)
    heights = ground.height_at(px, py)
    assert wet.any() and (~wet).any()
    assert heights[wet].mean() < heights[~wet].mean() - 2.0
    fp = camera_footprint(cam, ground, spec.max_range_m)
    assert fp.area > 0


def test_spec_validation_is_a_user_error() -> None:
    with pytest.raises(ConfigError):
        FlightSpec(tilt_min_deg=70, tilt_max_deg=40)
    with pytest.raises(ConfigError):
        FlightSpec(images=0)


def test_cli_writes_a_flight_and_refuses_to_mix_two(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "sim"
    args = ["-q", "simulate", str(out), "--images", "2", "--width", "200", "--agl", "200",
            "--tilt", "35", "45", "--horizon-fraction", "0", "--ground-resolution", "2",
            "--max-range", "800", "--seed", "5"]  # fmt: skip
    res = runner.invoke(cli, args)
    assert res.exit_code == 0, res.output
    assert len(list((out / "images").glob("*.jpg"))) == 2
    for name in ("cameras.json", "footprints.geojson", "flood.geojson", "boundary.geojson"):
        assert (out / "truth" / name).exists()
    assert len(list((out / "truth" / "masks").glob("*.png"))) == 2
    again = runner.invoke(cli, args)
    assert again.exit_code == 2 and "--overwrite" in again.output
    assert runner.invoke(cli, [*args, "--overwrite", "--images", "1"]).exit_code == 0
    assert len(list((out / "images").glob("*.jpg"))) == 1
    bad = runner.invoke(cli, ["simulate", str(tmp_path / "x"), "--tilt", "10", "95"])
    assert bad.exit_code == 2 and "tilt" in bad.output
    helptext = runner.invoke(cli, ["simulate", "--help"]).output
    assert "--horizon-fraction" in helptext and "Examples" in helptext


def test_fine_and_coarse_rasters_paint_the_same_landscape() -> None:
    from damagemap.simulate.ground import GroundSpec, generate_ground

    bounds = (500_000.0, 3_000_000.0, 501_200.0, 3_001_200.0)
    boundary = shapely.box(*bounds)
    fine_box = (500_400.0, 3_000_400.0, 500_800.0, 3_000_800.0)
    spec = GroundSpec(seed=1, resolution_m=2.0, fine_resolution_m=0.5, max_texels=10**6)
    g = generate_ground(spec, bounds, boundary, fine_bounds=fine_box)
    assert g.fine is not None and g.fine.res == 0.5
    # The fine window, averaged down to 2 m, matches the coarse raster there (same fields,
    # roads, houses and flood; only the per-texel grain differs).
    fine_small = cv2.resize(g.fine.texture, (200, 200), interpolation=cv2.INTER_AREA).astype(float)
    c0 = int(round((fine_box[0] - g.x0) / g.res))
    r0 = int(round((g.y1 - fine_box[3]) / g.res))
    coarse = g.texture[r0 : r0 + 200, c0 : c0 + 200].astype(float)
    a = cv2.GaussianBlur(fine_small, (0, 0), 1.5).mean(axis=2)
    b = cv2.GaussianBlur(coarse, (0, 0), 1.5).mean(axis=2)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9
    assert np.abs(a - b).mean() < 6.0


def test_a_shorter_flight_replaces_a_longer_one_in_the_same_folder(tmp_path: Path) -> None:
    spec = replace(SMALL, images=3, horizon_fraction=0.0, max_texels=300_000, max_fine_texels=0)
    simulate_flight(tmp_path / "sim", spec)
    sim = simulate_flight(tmp_path / "sim", replace(spec, images=2))
    assert sorted(p.name for p in sim.images_dir.glob("*.jpg")) == ["IMG_0001.jpg", "IMG_0002.jpg"]
    assert len(list(sim.masks_dir.glob("*.png"))) == 2
    assert len(load_truth(sim.root).cameras) == 2
