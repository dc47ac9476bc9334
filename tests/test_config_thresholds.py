"""The method's thresholds are settings: documented in config.py, validated, and acted on.

Each test changes one threshold that used to be a constant in the code and checks that the
algorithm follows it (the defaults themselves are pinned by the output comparisons and the
SfM key tests, tests/test_sfm_cache_keys.py).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import box

from damagemap.config import (
    ADDED,
    KEYED_WHEN_CHANGED,
    GeoreferenceSettings,
    LocalizeSettings,
    Settings,
    field_docs,
)
from damagemap.errors import ConfigError
from damagemap.georeference import upright
from damagemap.georeference.footprint import FootprintFilters
from damagemap.georeference.sfm import mapper_options
from damagemap.localize.inputs import load_inputs, recorded_settings
from damagemap.polygons import clip_half_plane
from damagemap.workdir import WorkDir
from localize_fixtures import SynthPhoto, write_synthetic_run


def test_every_setting_is_documented() -> None:
    """Every field of every section has a ``#:`` comment (its own or the pair's first): the
    CLI's option help and the docs are generated from it."""
    for section in dataclasses.fields(Settings):
        cls = type(getattr(Settings(), section.name))
        docs = field_docs(cls)
        undocumented = [f.name for f in dataclasses.fields(cls) if not docs.get(f.name)]
        # Sections older than this rule document some fields in their class docstring only.
        allowed = {"EvaluateSettings": {"grid_area_km2", "grid_aspect"}}.get(cls.__name__, set())
        assert set(undocumented) <= allowed, (cls.__name__, undocumented)
    assert field_docs(GeoreferenceSettings)["pair_min_inliers"].startswith(
        "A pair counts as verified"
    )


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("georeference.pair_min_inliers", 0),
        ("georeference.plane_ransac_iterations", 0),
        ("georeference.gps_outlier_sigmas", 0.0),
        ("georeference.homography_ransac_confidence", 1.0),
        ("georeference.view_range_percentile", 120.0),
        ("localize.default_probability_threshold", 1.5),
        ("localize.dem_miss_reach_m", -1.0),
        ("georeference.view_range_min_points", 0),
        ("georeference.assumed_tilt_deg", 95.0),
        ("georeference.tile_min_model_share", 1.5),
        ("georeference.dem_tie_max_rounds", 0),
    ],
)
def test_bad_thresholds_are_config_errors(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=key.split(".")[1]):
        Settings.load(overrides={key: value})


def test_new_thresholds_are_keyed_only_when_changed() -> None:
    fields = {f.name: f for f in dataclasses.fields(LocalizeSettings)}
    assert fields["dem_miss_reach_m"].metadata == ADDED
    assert fields["default_probability_threshold"].metadata.get(KEYED_WHEN_CHANGED)
    changed = Settings()
    changed.localize = LocalizeSettings(dem_miss_reach_m=5000.0)
    assert changed.section_hash("localize") != Settings().section_hash("localize")


def test_fallback_view_range_follows_the_assumed_tilt() -> None:
    from damagemap.georeference.sfm import altitude_range

    s = GeoreferenceSettings()
    half_fov = np.radians(20.0)
    # 150 m up, a 45 + 20 degree ray: 150 / cos(65 deg).
    base = altitude_range(150.0, half_fov, s.assumed_tilt_deg, s.assumed_max_ray_deg)
    assert base == pytest.approx(150.0 / np.cos(np.radians(65.0)))
    assert altitude_range(150.0, half_fov, 30.0, 80.0) == pytest.approx(
        150.0 / np.cos(np.radians(50.0))
    )
    # The cap: a 70 + 20 degree ray is held at the 80 degree limit.
    assert altitude_range(150.0, half_fov, 70.0, 80.0) == pytest.approx(
        150.0 / np.cos(np.radians(80.0))
    )


def test_footprint_filters_take_the_settings() -> None:
    assert FootprintFilters() == FootprintFilters.from_settings(GeoreferenceSettings())
    f = FootprintFilters.from_settings(
        GeoreferenceSettings(max_footprint_area_km2=2.0, horizon="clip", clip_max_range_m=900.0)
    )
    assert (f.max_area_km2, f.horizon, f.clip_max_range_m) == (2.0, "clip", 900.0)


def test_mapper_initial_pair_inliers_follow_the_settings() -> None:
    s = GeoreferenceSettings()
    assert mapper_options(s, 8).mapper.init_min_num_inliers == s.mapper_init_min_inliers_few
    assert mapper_options(s, 40).mapper.init_min_num_inliers == s.mapper_init_min_inliers
    custom = GeoreferenceSettings(
        mapper_init_min_inliers=70, mapper_init_min_inliers_few=20, mapper_few_photos=50
    )
    assert mapper_options(custom, 40).mapper.init_min_num_inliers == 20
    assert mapper_options(custom, 60).mapper.init_min_num_inliers == 70


def test_gps_blunder_cut_off_follows_the_setting() -> None:
    rng = np.random.default_rng(3)
    src = rng.uniform(-500, 500, (30, 3))
    dst = src + rng.normal(0, 1.0, src.shape)
    dst[0] += np.array([25.0, 0.0, 0.0])  # 25 m off: beyond 3 x 4 m, within 8 x 4 m
    _, keep = upright.robust_fit(src, dst, 3, 4.0, cutoff=3.0)
    assert not keep[0] and keep[1:].all()
    _, keep = upright.robust_fit(src, dst, 3, 4.0, cutoff=8.0)
    assert keep.all()


def test_ground_plane_ransac_iterations_follow_the_setting() -> None:
    rng = np.random.default_rng(0)
    ground = np.column_stack([rng.uniform(0, 100, (200, 2)), rng.normal(0, 0.05, 200)])
    clutter = rng.uniform(0, 100, (200, 3))
    pts = np.vstack([ground, clutter])
    plane = upright.fit_plane_ransac(pts, 0.5, np.random.default_rng(1), iterations=200)
    assert plane is not None and upright.tilt_deg(plane.normal) < 1.0
    # One 3-point sample almost never lies on the ground (1 in 8 here): the fit follows it.
    tilts = [
        upright.tilt_deg(p.normal)
        for seed in range(10)
        if (p := upright.fit_plane_ransac(pts, 0.5, np.random.default_rng(seed), 1)) is not None
    ]
    assert max(tilts) > 1.0


def test_half_plane_clip() -> None:
    square = [(0.0, 0.0), (10.0, 0.0), (10.0, 10.0), (0.0, 10.0)]
    # y <= 4 (-y + 4 >= 0): the bottom 40 % of the square.
    out = clip_half_plane(square, 0.0, -1.0, 4.0)
    assert out.shape == (4, 2)
    assert {tuple(p) for p in out} == {(0.0, 0.0), (10.0, 0.0), (10.0, 4.0), (0.0, 4.0)}
    # The margin moves the line: y <= 4 - 1.
    assert max(y for _, y in clip_half_plane(square, 0.0, -1.0, 4.0, margin=1.0)) == 3.0
    assert len(clip_half_plane(square, 0.0, -1.0, -1.0)) == 0  # nothing left
    assert len(clip_half_plane(square, 0.0, 1.0, 1.0)) == 4  # all of it


def test_probability_without_decision_uses_the_fallback_threshold(tmp_path: Path) -> None:
    """A detections.json whose detector records no threshold and whose entries carry only a
    probability: a photo is damage at probability >= localize.default_probability_threshold."""
    work = WorkDir(tmp_path / "out")
    photos = [SynthPhoto("a.jpg", polygons=[box(0, 0, 100, 100)], probability=0.7)]
    write_synthetic_run(
        work,
        photos,
        extra_detections=[],
        model={"name": "imported"},
    )
    detections = work.read_json(work.detections_json)
    for entry in detections["images"]:
        del entry["is_damage"]
    work.write_json(work.detections_json, detections)

    def damage(settings: LocalizeSettings | None) -> bool:
        (photo,) = load_inputs(work, settings).photos
        return bool(photo.is_damage)

    assert damage(LocalizeSettings()) is True  # 0.7 >= 0.5
    assert damage(LocalizeSettings(default_probability_threshold=0.8)) is False
    # Later stages read the inputs with the settings the run recorded in config.toml.
    assert recorded_settings(work) == LocalizeSettings()
    recorded = Settings()
    recorded.localize = LocalizeSettings(default_probability_threshold=0.8)
    work.write_text(work.config_toml, recorded.to_toml())
    assert recorded_settings(work).default_probability_threshold == 0.8
    assert damage(None) is False
