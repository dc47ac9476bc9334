"""Tiles for large flights: the partition (fast, synthetic GPS) and one small tiled SfM on a
simulated flight (each tile its own cache keys, each photo from its most central tile)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from shapely.geometry import shape

from damagemap.config import GeoreferenceSettings, Settings
from damagemap.errors import ConfigError
from damagemap.geo import LocalFrame, read_geojson
from damagemap.georeference import georeference
from damagemap.georeference.stage import UnitPlan, dem_digest, registration_key
from damagemap.georeference.tiles import Tile, centrality, partition
from damagemap.ingest import PhotoRecord
from damagemap.pipeline import stage_ingest
from damagemap.simulate import FlightSpec, load_truth, simulate_flight
from damagemap.workdir import WorkDir
from helpers import SMALL_FLIGHT


def sorties(n_sorties: int, per_line: int, lines: int, seed: int = 0) -> np.ndarray:
    """Several sorties over one area, each flying parallel lines (capture order)."""
    rng = np.random.default_rng(seed)
    out = []
    for s in range(n_sorties):
        angle = rng.uniform(0, np.pi)
        d = np.array([np.cos(angle), np.sin(angle)])
        normal = np.array([-d[1], d[0]])
        for k in range(lines):
            along = np.linspace(-1500, 1500, per_line) * (1 if k % 2 == 0 else -1)
            offset = (k - lines / 2) * 300.0
            pts = along[:, None] * d + offset * normal + rng.normal(0, 5, (per_line, 2))
            out.append(pts + 40.0 * s)
    return np.vstack(out)


@pytest.mark.parametrize("n_sorties,per_line,lines", [(1, 100, 2), (3, 90, 3), (4, 100, 4)])
def test_partition_cores_cover_every_photo_once(n_sorties, per_line, lines):
    xy = sorties(n_sorties, per_line, lines)
    n = len(xy)
    tiles = partition(xy, tile_size=200, overlap=0.25)
    cores = [i for t in tiles for i in t.core]
    assert sorted(cores) == list(range(n))  # each photo owned by exactly one tile
    assert all(len(t.core) <= 200 for t in tiles)
    # Balanced: no core much smaller than the others.
    sizes = [len(t.core) for t in tiles]
    assert min(sizes) >= 0.5 * max(sizes)
    assert len(tiles) == int(np.ceil(n / 200))
    for t in tiles:
        extra = sorted(set(t.members) - set(t.core))
        assert len(extra) == min(round(0.25 * len(t.core)), n - len(t.core))
        if not extra:
            continue
        assert t.members == sorted(t.members)  # capture order kept
        # The overlap is the nearest photos outside the core.
        core_xy = xy[t.core]
        outside = np.array(sorted(set(range(n)) - set(t.core)))
        dist = np.min(np.linalg.norm(xy[outside, None, :] - core_xy[None], axis=2), axis=1)
        cutoff = np.sort(dist)[len(extra) - 1]
        assert all(np.min(np.linalg.norm(core_xy - xy[i], axis=1)) <= cutoff + 1e-9 for i in extra)
        # Cores are spatially compact: their photos are within the core radius of the centre.
        assert all(centrality(t, *xy[i]) <= 1.0 + 1e-9 for i in t.core)


def test_partition_small_flight_is_one_tile_and_overlap_photo_goes_to_most_central():
    xy = np.column_stack([np.linspace(0, 1000, 50), np.zeros(50)])
    (only,) = partition(xy, tile_size=200, overlap=0.25)
    assert only.members == only.core == list(range(50))
    a, b = partition(np.column_stack([np.linspace(0, 1000, 100), np.zeros(100)]), 50, 0.2)
    shared = sorted(set(a.members) & set(b.members))
    assert shared  # the overlap
    for i in shared:
        x = 1000 * i / 99
        owner = a if i in a.core else b
        other = b if owner is a else a
        assert centrality(owner, x, 0.0) < centrality(other, x, 0.0)


def test_partition_empty_and_settings_checked():
    assert partition(np.zeros((0, 2)), 100, 0.2) == []
    from damagemap.errors import ConfigError

    with pytest.raises(ConfigError):
        GeoreferenceSettings(tile_overlap=1.5)
    with pytest.raises(ConfigError):
        GeoreferenceSettings(tile_size=3)


@pytest.mark.slow
def test_tiled_sfm_on_a_simulated_flight(tmp_path):
    sim = tmp_path / "sim"
    spec = FlightSpec(**{**SMALL_FLIGHT, "images": 16})  # type: ignore[arg-type]
    simulate_flight(sim, spec)
    work = WorkDir(tmp_path / "out")
    base = Settings.load(
        overrides={
            "georeference.sift_max_image_size": 600,
            "georeference.num_threads": 2,
            "georeference.tile_min_photos": 10,
            "georeference.tile_size": 8,
            "georeference.tile_overlap": 0.5,
            "georeference.unit_workers": 2,
        }
    )
    stage_ingest(work, sim / "images", base)
    summary = georeference(work, sim / "images", base.georeference)
    assert summary["tiles"] == 2
    doc = json.loads(work.georeference_json.read_text())
    assert [t["core"] for t in doc["tiles"]] == [8, 8]
    assert all(t["photos"] == 12 for t in doc["tiles"])
    # Each tile is its own unit: its own features, matches and mapping caches.
    sfm = work.sfm_dir
    assert len(list(sfm.glob("features-*"))) == 2
    assert len(list(sfm.glob("matches-*"))) == 2
    assert len(list(sfm.glob("cache-*"))) == 2
    assert {m["extra"]["tile"] for m in doc["models"]} == {0, 1}
    # Every photo is reported once, most of them georeferenced.
    feats = read_geojson(work.footprints_geojson)
    names = [f["properties"]["image"] for f in feats]
    assert len(names) == len(set(names))
    assert summary["registered"] >= 12
    # Footprints against the truth: border photos (in both tiles) about as good as the rest.
    truth = load_truth(sim)
    frame = LocalFrame(truth.epsg)
    true_fp = truth.footprints()
    ious = []
    for f in feats:
        ref = true_fp.get(f["properties"]["image"])
        if ref is None or f["geometry"] is None:
            continue
        ours = frame.geometry_to_local(shape(f["geometry"]))
        ious.append(ours.intersection(ref).area / ours.union(ref).area)
    assert ious and float(np.median(ious)) > 0.8
    # Each tile's georegistration is stored under its own key (sfm/register-KEY).
    stored = {p: p.stat().st_mtime_ns for p in sfm.glob("register-*/result.json")}
    assert len(stored) == 2
    first = work.footprints_geojson.read_bytes()
    # A rerun reuses every tile's SfM and registration (nothing recomputed or rewritten).
    again = georeference(work, sim / "images", base.georeference)
    assert again["sfm_cached"] and again["timings"]["map"]["cached"]
    assert again["timings"]["register"]["cached"]
    assert again["registered"] == summary["registered"]
    assert {p: p.stat().st_mtime_ns for p in stored} == stored
    assert work.footprints_geojson.read_bytes() == first
    # A tile whose registration is gone is registered again, alone, to the same result: a
    # tile's registration depends on nothing outside it.
    victim, kept = sorted(stored)
    shutil.rmtree(victim.parent)
    third = georeference(work, sim / "images", base.georeference)
    assert not third["timings"]["register"]["cached"]
    assert victim.is_file() and kept.stat().st_mtime_ns == stored[kept]
    assert work.footprints_geojson.read_bytes() == first
    # The two tiles ran side by side above; one after the other, from scratch, they are the
    # same units under the same keys, with the same features, and the same footprints up to
    # what COLMAP's matcher can vary when two tiles match at once (config: unit_workers).
    serial = WorkDir(tmp_path / "serial")
    one = dataclasses.replace(base.georeference, unit_workers=1)
    stage_ingest(serial, sim / "images", base)
    georeference(serial, sim / "images", one)
    assert {p.parent.name for p in serial.sfm_dir.glob("register-*/result.json")} == {
        p.parent.name for p in stored
    }
    for db in sfm.glob("features-*/database.db"):
        assert _keypoints(serial.sfm_dir / db.parent.name / db.name) == _keypoints(db)
    side = {f["properties"]["image"]: f["geometry"] for f in feats}
    for f in read_geojson(serial.footprints_geojson):
        a, b = f["geometry"], side[f["properties"]["image"]]
        assert (a is None) == (b is None)
        if a is not None:
            ga, gb = shape(a), shape(b)
            assert ga.intersection(gb).area / ga.union(gb).area > 0.99


def _keypoints(db_path: Path) -> dict[tuple[int, str], bytes]:
    """Each photo's database id and name -> its SIFT keypoints (the SQLite file's own bytes,
    e.g. its change counter, follow how often it was written, not what it holds)."""
    db = pycolmap.Database.open(db_path)
    try:
        return {
            (im.image_id, im.name): np.asarray(db.read_keypoints(im.image_id)).tobytes()
            for im in db.read_all_images()
        }
    finally:
        db.close()


def _photo(name: str, lat: float, **kw: object) -> PhotoRecord:
    return PhotoRecord(name, "ok", lat=lat, lon=-91.1, alt=300.0, width=600, height=400, **kw)  # type: ignore[arg-type]


def test_registration_key_follows_inputs_not_the_dem_path(tmp_path):
    photos = [_photo(f"P{i}.jpg", 30.4 + 0.001 * i, sha256=f"{i:064x}") for i in range(4)]
    plan = UnitPlan(photos)
    geo = GeoreferenceSettings()
    key = registration_key(plan, geo)
    assert registration_key(UnitPlan(list(photos)), GeoreferenceSettings()) == key
    # The photos' GPS, any georeference setting and the tile index change it.
    moved = [_photo("P0.jpg", 30.5, sha256=f"{0:064x}"), *photos[1:]]
    assert registration_key(UnitPlan(moved), geo) != key
    assert registration_key(plan, GeoreferenceSettings(homography_ransac_px=9.0)) != key
    # How many tiles run side by side says how, not what: no key holds it.
    assert registration_key(plan, GeoreferenceSettings(unit_workers=3)) == key
    one_worker = Settings.load(overrides={"georeference.unit_workers": 1})
    assert one_worker.section_hash("georeference") == Settings().section_hash("georeference")
    tile = Tile(index=1, members=[0, 1, 2, 3], core=[0, 1], centre=(0.0, 0.0), radius=1.0)
    assert registration_key(UnitPlan(photos, tile), geo) != key
    # A DEM: its content keys the result, not the path it is given by (the driver and the
    # workers may name it differently, relative or absolute).
    dem = tmp_path / "dem.tif"
    dem.write_bytes(b"one")
    rel = os.path.relpath(dem)
    a = registration_key(plan, GeoreferenceSettings(dem=str(dem)), dem_digest(str(dem)))
    b = registration_key(plan, GeoreferenceSettings(dem=rel), dem_digest(rel))
    assert a == b != key
    dem.write_bytes(b"two!")
    assert registration_key(plan, GeoreferenceSettings(dem=str(dem)), dem_digest(str(dem))) != a


def test_simulated_sorties_fly_one_area_hours_apart_and_share_tiles():
    """``FlightSpec.sorties``: each sortie flies its own lines over the same area, later;
    the spatial cut puts photos of several sorties in one tile (what links them)."""
    from damagemap.geo import utm_epsg
    from damagemap.simulate.flight import plan_flight

    spec = FlightSpec(images=400, lines=2, sorties=4, sortie_offset_m=150.0, seed=2)
    frame = LocalFrame(utm_epsg(spec.lon, spec.lat))
    photos = plan_flight(spec, frame)
    assert [sum(p.sortie == k for p in photos) for k in range(4)] == [100] * 4
    assert sorted({p.line for p in photos}) == list(range(8))
    for k in range(3):
        end = max(p.time for p in photos if p.sortie == k)
        start = min(p.time for p in photos if p.sortie == k + 1)
        assert (start - end).total_seconds() >= spec.sortie_gap_s
    # Same area: the sorties' tracks (each ~3.4 km long) are centred within a few hundred
    # metres of each other (offsets of 150 m plus the heading wander of each line).
    xy = np.array([p.camera.C[:2] for p in photos])
    sortie = np.array([p.sortie for p in photos])
    centres = np.array([xy[sortie == k].mean(axis=0) for k in range(4)])
    assert np.ptp(xy, axis=0).max() > 3000
    assert np.linalg.norm(centres - centres.mean(axis=0), axis=1).max() < 600
    tiles = partition(xy, 100, 0.25)
    assert len(tiles) == 4 and all(len({sortie[i] for i in t.core}) >= 2 for t in tiles)
    # One sortie: the flight planned before sorties existed (same draws, same photos).
    one = plan_flight(FlightSpec(images=40, lines=2, seed=2), frame)
    assert {p.sortie for p in one} == {0}
    with pytest.raises(ConfigError):
        FlightSpec(images=10, lines=3, sorties=4)
