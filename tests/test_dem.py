"""The optional DEM: loader, ray casting, and DEM footprints on a simulated hilly flight."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
import rasterio
import shapely
from click.testing import CliRunner
from pyproj import Transformer
from rasterio.transform import Affine
from shapely.geometry import box, shape

from damagemap.cli import cli
from damagemap.dem import CameraModel, Dem, Surface, raycast, tie_to_dem
from damagemap.errors import InputError
from damagemap.geo import LocalFrame
from damagemap.localize import project_dem
from damagemap.simulate import FlightSpec, load_truth, simulate_flight
from helpers import FAST_SFM, SMALL_FLIGHT, make_photo, truth_detections

UTM = 32615  # Zone 15N, as the simulator's default flight.


def from_origin(west: float, north: float, xres: float, yres: float) -> Affine:
    """North-up geotransform (rasterio's own helper warns about its operator use)."""
    return Affine(xres, 0.0, west, 0.0, -yres, north)


def write_tif(path: Path, data: np.ndarray, crs: str | None, transform, nodata=None) -> Path:  # type: ignore[no-untyped-def]
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=data.shape[1],
        height=data.shape[0],
        count=1,
        dtype="float32",
        crs=crs,
        transform=transform,
        nodata=nodata,
    ) as dst:
        dst.write(data.astype(np.float32), 1)
    return path


# -- loader ---------------------------------------------------------------------------------


def test_dem_in_another_crs_is_reprojected_and_bilinear(tmp_path: Path) -> None:
    # Heights linear in lon/lat: bilinear sampling in the DEM's CRS reproduces them exactly.
    lon0, lat0, res = -93.0, 44.0, 0.001
    rows, cols = 40, 50
    lons = lon0 + (np.arange(cols) + 0.5) * res
    lats = lat0 - (np.arange(rows) + 0.5) * res
    grid = 200.0 + 3000.0 * (lons[None, :] - lon0) + 1000.0 * (lats[:, None] - lat0)
    path = write_tif(tmp_path / "dem.tif", grid, "EPSG:4326", from_origin(lon0, lat0, res, res))
    dem = Dem(path, UTM)
    q_lon = lon0 + res * np.array([5.3, 20.7, 31.1])
    q_lat = lat0 - res * np.array([4.2, 17.9, 30.5])
    x, y = Transformer.from_crs(4326, UTM, always_xy=True).transform(q_lon, q_lat)
    expected = 200.0 + 3000.0 * (q_lon - lon0) + 1000.0 * (q_lat - lat0)
    np.testing.assert_allclose(dem.sample(x, y), expected, atol=1e-3)
    assert 50 < dem.cell_m < 120  # 0.001 deg is ~72-111 m here.
    assert dem.describe()["vertical_units"].startswith("metres")


def test_nodata_and_outside_are_nan(tmp_path: Path) -> None:
    data = np.full((10, 10), 50.0)
    data[4, 6] = -9999.0
    path = write_tif(
        tmp_path / "dem.tif", data, f"EPSG:{UTM}", from_origin(1000, 2000, 10, 10), -9999.0
    )
    dem = Dem(path, UTM)
    # Cell (row 4, col 6) has its centre at x = 1065, y = 1955.
    h = dem.sample(
        [1065.0, 1061.0, 1020.0, 990.0, 1050.0, 1094.0],
        [1955.0, 1951.0, 1940.0, 1950.0, 2010.0, 1906.0],
    )
    assert np.isnan(h[0]) and np.isnan(h[1])  # On and next to the hole: no guess.
    assert h[2] == pytest.approx(50.0)
    assert np.isnan(h[3]) and np.isnan(h[4])  # West of and north of the raster.
    assert h[5] == pytest.approx(50.0)  # Inside, between the outermost cell centres.


def test_loader_errors(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        Dem(tmp_path / "missing.tif", UTM)
    bad = tmp_path / "bad.tif"
    bad.write_text("not a raster")
    with pytest.raises(InputError, match="not a readable raster"):
        Dem(bad, UTM)
    no_crs = write_tif(tmp_path / "nocrs.tif", np.ones((4, 4)), None, from_origin(0, 40, 10, 10))
    with pytest.raises(InputError, match="no CRS"):
        Dem(no_crs, UTM)
    small = write_tif(
        tmp_path / "small.tif", np.ones((4, 4)), f"EPSG:{UTM}", from_origin(0, 40, 10, 10)
    )
    dem = Dem(small, UTM)
    pts = np.column_stack([np.full(10, 5000.0), np.full(10, 5000.0), np.zeros(10)])
    with pytest.raises(InputError, match="covers only 0 %"):
        tie_to_dem(dem, pts)
    inside = np.column_stack([np.full(10, 15.0), np.full(10, 25.0), np.full(10, 8.0)])
    tie = tie_to_dem(dem, inside)
    assert (
        tie.offset == pytest.approx(7.0) and tie.points == 10 and tie.tilt_deg == pytest.approx(0.0)
    )


def test_tie_to_dem_recovers_tilt_and_offset_despite_outliers(tmp_path: Path) -> None:
    x, y = np.meshgrid(np.arange(100) * 10.0 + 5, 2000 - np.arange(100) * 10.0 - 5)
    terrain = 100 + 20 * np.sin(x / 150.0) * np.cos(y / 200.0)
    path = write_tif(tmp_path / "hills.tif", terrain, f"EPSG:{UTM}", from_origin(0, 2000, 10, 10))
    dem = Dem(path, UTM)
    rng = np.random.default_rng(1)
    px, py = rng.uniform(50, 950, 3000), rng.uniform(1050, 1950, 3000)
    # A model tilted by gradient (0.05, -0.02) about (500, 1500) and 12 m too high; 10 % roofs.
    z = dem.sample(px, py) + 0.05 * (px - 500) - 0.02 * (py - 1500) + 12.0
    roofs = 300
    z[:roofs] += rng.uniform(3, 15, roofs)
    tie = tie_to_dem(dem, np.column_stack([px, py, z]))
    assert tie.gradient == (pytest.approx(0.05, abs=1e-3), pytest.approx(-0.02, abs=1e-3))
    assert tie.offset == pytest.approx(
        12.0 + 0.05 * (tie.centre[0] - 500) - 0.02 * (tie.centre[1] - 1500), abs=0.05
    )
    # Derived, not tuned: the other points lie exactly on the tilted plane (residual 0, so the
    # robust sigma is 0 and the cut-off is its 1 m floor) and every roof is >= 3 m above it.
    assert tie.points == len(px)
    assert tie.inliers == len(px) - roofs
    assert tie.rms < 1e-6


# -- ray casting ----------------------------------------------------------------------------


def tilted(a: float, b: float, c: float) -> Surface:
    return Surface(
        lambda x, y: a * np.asarray(x) + b * np.asarray(y) + c, c - 1000.0, c + 1000.0, 2.0
    )


def test_raycast_tilted_plane_is_exact() -> None:
    a, b, c = 0.2, -0.1, 100.0
    surface = tilted(a, b, c)
    rng = np.random.default_rng(0)
    dirs = np.column_stack(
        [rng.uniform(-1, 1, 200), rng.uniform(-1, 1, 200), -rng.uniform(0.3, 1, 200)]
    )
    origin = np.array([[10.0, -20.0, 600.0]])
    pts, hit = raycast(surface, origin, dirs, 10_000.0)
    assert hit.all()
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    o = origin[0]
    t = (o[2] - a * o[0] - b * o[1] - c) / (a * d[:, 0] + b * d[:, 1] - d[:, 2])
    np.testing.assert_allclose(pts, o + t[:, None] * d, atol=1e-4)


def test_raycast_gaussian_hill_first_hit_and_misses() -> None:
    def hill(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return 80.0 * np.exp(-(np.asarray(x) ** 2 + np.asarray(y) ** 2) / (2 * 150.0**2))

    surface = Surface(hill, 0.0, 80.0, 1.0)
    origin = np.array([[-800.0, 0.0, 120.0]])
    # Shallow rays toward the hill: the first hit is on its near slope, not behind it.
    angles = np.radians(np.linspace(3.0, 12.0, 30))
    dirs = np.column_stack([np.cos(angles), np.zeros_like(angles), -np.sin(angles)])
    pts, hit = raycast(surface, origin, dirs, 5000.0)
    assert hit.all()
    np.testing.assert_allclose(pts[:, 2], hill(pts[:, 0], pts[:, 1]), atol=1e-5)
    # Brute force: dense samples before the hit are all above the ground.
    for p, d in zip(pts, dirs, strict=True):
        t_hit = np.linalg.norm(p - origin[0])
        ts = np.linspace(0, t_hit - 1e-3, 5000)
        q = origin[0] + ts[:, None] * d
        assert (q[:, 2] > hill(q[:, 0], q[:, 1])).all()
    # Up, level above the hill, and beyond the range: no intersection.
    up = np.array([[1.0, 0.0, 0.1], [1.0, 0.0, 0.0], [0.0, 1.0, -0.01]])
    pts, hit = raycast(surface, origin, up, 5000.0)
    assert not hit.any() and np.isnan(pts).all()


def test_raycast_stops_at_missing_data() -> None:
    def holey(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.where(np.asarray(x) > 100.0, np.nan, 0.0)

    surface = Surface(holey, 0.0, 0.0, 1.0)
    dirs = np.array([[1.0, 0.0, -1.0], [1.0, 0.0, -0.5]])  # Hits at x = 100 (edge), x = 200 (hole).
    _, hit = raycast(surface, np.array([[0.0, 0.0, 100.0]]), dirs, 1000.0)
    assert hit.tolist() == [True, False]


def nadir_camera(z: float) -> CameraModel:
    # Looking straight down from (0, 0, z): camera x = east, y = south, z = down.
    rot = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    return CameraModel(
        400, 300, "SIMPLE_RADIAL", [500.0, 200.0, 150.0, -0.02], rot, -rot @ np.array([0, 0, z])
    )


def test_camera_rays_reproject_and_json_round_trip() -> None:
    cam = nadir_camera(300.0)
    pix = np.array([[0.0, 0.0], [200.0, 150.0], [399.0, 299.0]])
    origin, dirs = cam.rays(pix)
    np.testing.assert_allclose(origin, [0, 0, 300.0])
    pts = origin + 250.0 * dirs
    colmap = pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height, params=cam.params)
    back = colmap.img_from_cam(pts @ cam.rotation.T + cam.translation)
    np.testing.assert_allclose(back, pix, atol=1e-6)
    again = CameraModel.from_json(json.loads(json.dumps(cam.to_json())))
    np.testing.assert_allclose(again.rays(pix)[1], dirs)


def test_project_dem_polygon_follows_the_terrain() -> None:
    cam = nadir_camera(500.0)
    surface = tilted(0.3, 0.0, 50.0)
    ground = project_dem(cam, surface, box(100, 100, 300, 200), None)
    origin, dirs = cam.rays(np.array([[100.0, 100.0], [300.0, 200.0]]))
    corners, _ = raycast(surface, origin[None, :], dirs, 5000.0)
    xy = shapely.get_coordinates(ground)
    # The densified outline passes through the exact ground points of the corners.
    for cx, cy, _ in corners:
        assert np.min(np.hypot(xy[:, 0] - cx, xy[:, 1] - cy)) < 1e-6
    assert len(xy) > 100  # Edges densified (4 px) before casting.


# -- end to end on the simulator's DEM mode ---------------------------------------------------

SPEC = FlightSpec(**{**SMALL_FLIGHT, "images": 9, "dem_relief_m": 40.0})  # type: ignore[arg-type]
FAST = FAST_SFM


def footprint_ious(out: Path, sim: Path) -> dict[str, float]:
    truth = load_truth(sim)
    frame = LocalFrame(truth.epsg)
    ref = truth.footprints()
    ious = {}
    for f in json.loads((out / "footprints.geojson").read_text())["features"]:
        name = f["properties"]["image"]
        if f["geometry"] is None or name not in ref:
            continue
        ours = frame.geometry_to_local(shape(f["geometry"]))
        ious[name] = float(ours.intersection(ref[name]).area / ours.union(ref[name]).area)
    return ious


def run_and_evaluate(sim: Path, out: Path, detections: Path, *extra: str) -> dict[str, float]:
    """``damagemap run`` (true-mask detections) then ``evaluate``: footprint IoUs + CAM precision."""
    args = [
        *FAST,
        *extra,
        "run",
        str(sim / "images"),
        "--out",
        str(out),
        "--detections",
        str(detections),
    ]
    run = CliRunner().invoke(cli, args)
    assert run.exit_code == 0, run.output
    truth = sim / "truth"
    evaluate = CliRunner().invoke(
        cli,
        [
            "evaluate",
            str(out),
            "--reference",
            str(truth / "flood.geojson"),
            "--boundary",
            str(truth / "boundary.geojson"),
        ],
    )
    assert evaluate.exit_code == 0, evaluate.output
    ious = footprint_ious(out, sim)
    ious["cam_precision"] = json.loads((out / "evaluation.json").read_text())["cam"]["precision"]
    return ious


def test_dem_footprints_and_damage_beat_the_plane_on_relief(tmp_path: Path) -> None:
    sim = tmp_path / "sim"
    simulate_flight(sim, SPEC)
    dem = sim / "truth" / "dem.tif"
    assert dem.is_file()
    detections = tmp_path / "detections.json"
    assert truth_detections(sim, detections) >= 3  # Damage photos to localize.
    out = tmp_path / "out"
    plane = run_and_evaluate(sim, out, detections)
    # Same work dir: the SfM is cached; georeference and localize redo with the DEM.
    with_dem = run_and_evaluate(sim, out, detections, "--set", f"georeference.dem={dem}")
    common = sorted((set(plane) & set(with_dem)) - {"cam_precision"})
    assert len(common) >= 6, (plane, with_dem)
    med_plane = float(np.median([plane[n] for n in common]))
    med_dem = float(np.median([with_dem[n] for n in common]))
    # Measured (40 m relief, 250 m AGL): median IoU 0.84 on the plane, 0.96 on the DEM.
    assert med_dem > med_plane + 0.05, (med_plane, med_dem)
    assert med_dem > 0.9, med_dem
    assert with_dem["cam_precision"] >= plane["cam_precision"] - 0.01, (plane, with_dem)
    assert with_dem["cam_precision"] > 0.9, with_dem
    doc = json.loads((out / "georeference.json").read_text())
    assert doc["dem"]["vertical_offset_m"] and doc["ground"].startswith("DEM")
    assert doc["models"][0]["extra"]["dem_tilt_corrected_deg"] > 1.0  # The hilly plane tilted it.
    feats = json.loads((out / "footprints.geojson").read_text())["features"]
    props = next(f["properties"] for f in feats if f["geometry"] is not None)
    assert props["camera"]["model"] and props["dem_offset_m"] is not None
    assert props["homography"]  # The file contract without a DEM still holds.
    # The stored camera reproduces the registered camera centre.
    np.testing.assert_allclose(
        CameraModel.from_json(props["camera"]).center, props["camera_local"], atol=0.01
    )


def test_cli_reports_a_bad_dem_before_the_sfm(tmp_path: Path) -> None:
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(3):
        make_photo(photos / f"p{i}.jpg", 44.0 + 0.001 * i, -93.0, 300.0)
    no_crs = write_tif(tmp_path / "nocrs.tif", np.ones((4, 4)), None, from_origin(0, 40, 10, 10))
    result = CliRunner().invoke(
        cli, ["georeference", str(photos), "--out", str(tmp_path / "out"), "--dem", str(no_crs)]
    )
    assert result.exit_code == 2, result.output
    assert "has no CRS" in result.output and "Traceback" not in result.output
