"""SfM cache keys: membership comes from the settings' field metadata, default keys are pinned.

``OUT/sfm/features-KEY``, ``matches-KEY`` and ``cache-KEY`` are reused whenever their key
matches, so a setting that changes a level's result but is not in its key serves stale SfM,
and a key that changes for the same settings throws every existing cache away. The lists of
fields are derived from ``sfm(level)`` metadata in config.py; these tests hold both ends.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Literal

import pytest

from damagemap.config import (
    KEYED_WHEN_CHANGED,
    SFM_ALSO_LEVEL,
    SFM_LEVEL,
    SFM_LEVELS,
    GeoreferenceSettings,
    Settings,
    keyed_values,
)
from damagemap.errors import ConfigError
from damagemap.georeference import sfm
from damagemap.ingest import PhotoRecord

KEY_FUNCTIONS = {
    "features": sfm.features_key,
    "matches": sfm.matching_key,
    "mapping": sfm.sfm_key,
}


def _photos(names: list[str]) -> list[PhotoRecord]:
    return [
        PhotoRecord(
            image=name,
            status="ok",
            lat=30.45 + i * 1e-4,
            lon=-91.18 + i * 2e-4,
            alt=310.0 + i,
            focal_mm=8.8,
            focal_35mm=24.0,
            sensor_width_mm=13.2,
            make="DJI",
            model="FC6310",
            width=5472,
            height=3648,
            sha256=f"{i:064x}",
        )
        for i, name in enumerate(names)
    ]


PLAIN = _photos(["a.jpg", "b.jpg", "c.jpg"])
ALIASED = _photos(["plain.jpg", "with space.jpg", "#hash.JPG"])


def _keys(photos: list[PhotoRecord], settings: GeoreferenceSettings) -> tuple[str, str, str]:
    return (
        sfm.features_key(photos, settings),
        sfm.matching_key(photos, settings),
        sfm.sfm_key(photos, settings),
    )


@pytest.mark.parametrize(
    ("photos", "changes", "expected"),
    [
        # Computed by the code before the field lists became metadata (commit 28ae1cb).
        (PLAIN, {}, ("766edfd74109f081", "9cc73b4ead31208f", "34ec63317e3d5c9a")),
        (ALIASED, {}, ("4c9b85436403c419", "45211956df8d9c17", "a0b431e26e2cc7b6")),
        (
            PLAIN,
            {"ground_elevation_m": 5.0},
            ("766edfd74109f081", "0f964f7832a60bfa", "c4fdf7de40a81133"),
        ),
        (
            PLAIN,
            {"sift_max_image_size": 1600},
            ("7a3420e8eb0d62fd", "040afd258c54a35c", "36be7d7568d3ff0a"),
        ),
    ],
)
def test_cache_keys_of_existing_settings_are_unchanged(
    photos: list[PhotoRecord], changes: dict[str, Any], expected: tuple[str, str, str]
) -> None:
    assert _keys(photos, GeoreferenceSettings(**changes)) == expected


def test_default_stage_keys_of_the_settings_are_unchanged() -> None:
    # The settings hash of a stage marker: new fields at their default leave it as it was,
    # so finished runs resume instead of redoing georeference and localize.
    settings = Settings()
    assert settings.section_hash("georeference") == "510c4ad70f016240"
    assert settings.section_hash("localize") == "4de412be20b0a10a"


def test_field_lists_come_from_the_metadata() -> None:
    fields = dataclasses.fields(GeoreferenceSettings)
    for level, names in (
        ("features", sfm.FEATURE_FIELDS),
        ("matches", sfm.PAIR_FIELDS),
        ("mapping", sfm.MAPPER_FIELDS),
    ):
        assert names == tuple(f.name for f in fields if f.metadata.get(SFM_LEVEL) == level)
    assert "sift_max_image_size" in sfm.FEATURE_FIELDS
    assert "pair_min_inliers" in sfm.PAIR_FIELDS
    assert "mapper_init_min_inliers" in sfm.MAPPER_FIELDS
    # The view-range rules (measured, or assumed without a pair) choose the pairs.
    assert {"view_range_min_points", "assumed_tilt_deg", "assumed_max_ray_deg"} <= set(
        sfm.PAIR_FIELDS
    )
    # The footprint filters are cheap: never part of an SfM key.
    assert "max_footprint_area_km2" not in sfm.SFM_FIELDS


def _changed(name: str, value: Any, hint: Any) -> Any:
    """A valid value other than ``value`` for the field ``name``."""
    if typing.get_origin(hint) is Literal:
        return next(a for a in typing.get_args(hint) if a != value)
    if isinstance(value, bool):
        return not value
    if value is None:
        return 12.5
    if isinstance(value, int):
        candidates: list[Any] = [value + 1, -1, 5]
    else:
        candidates = [value * 1.5 + 0.25, value / 2, value + 1.0]
    for candidate in candidates:
        if candidate == value:
            continue
        try:
            GeoreferenceSettings(**{name: candidate})
        except ConfigError:
            continue
        return candidate
    raise AssertionError(f"no valid other value for {name}")


def _field_changes() -> list[tuple[str, Any]]:
    hints = typing.get_type_hints(GeoreferenceSettings)
    defaults = GeoreferenceSettings()
    return [
        (f.name, _changed(f.name, getattr(defaults, f.name), hints[f.name]))
        for f in dataclasses.fields(GeoreferenceSettings)
    ]


@pytest.mark.parametrize(("name", "value"), _field_changes())
def test_a_changed_setting_changes_exactly_the_levels_it_affects(name: str, value: Any) -> None:
    """Each field marked ``sfm(level)`` changes that level's key (and so the levels after it),
    an ``also`` level's too, and leaves the levels before it alone; every other field (the
    filters, georegistration, footprints: all cheap) changes no SfM key."""
    field = {f.name: f for f in dataclasses.fields(GeoreferenceSettings)}[name]
    base = GeoreferenceSettings()
    changed = dataclasses.replace(base, **{name: value})
    level = field.metadata.get(SFM_LEVEL)
    also = field.metadata.get(SFM_ALSO_LEVEL)
    first = min(
        (SFM_LEVELS.index(x) for x in (level, also) if x is not None), default=len(SFM_LEVELS)
    )
    for i, lvl in enumerate(SFM_LEVELS):
        key = KEY_FUNCTIONS[lvl]
        differs = key(PLAIN, base) != key(PLAIN, changed)
        assert differs == (i >= first), (name, lvl)


def test_added_fields_enter_the_keys_only_when_changed() -> None:
    added = [
        f.name
        for f in dataclasses.fields(GeoreferenceSettings)
        if f.metadata.get(KEYED_WHEN_CHANGED)
    ]
    assert {"pair_min_inliers", "mapper_init_min_inliers", "plane_ransac_iterations"} <= set(added)
    # Moved from literals in issue 13 with their old values: keyed only when changed, so the
    # pinned default keys above (and every existing SfM cache) stay valid.
    assert {
        "view_range_min_points", "assumed_tilt_deg", "assumed_max_ray_deg",
        "tile_min_model_share", "dem_tie_max_rounds",
    } <= set(added)  # fmt: skip
    defaults = GeoreferenceSettings()
    assert not set(added) & set(keyed_values(defaults, added))
    changed = dataclasses.replace(defaults, pair_min_inliers=30)
    assert keyed_values(changed, added) == {"pair_min_inliers": 30}
    # ... and so does the stage hash of a changed georegistration setting.
    settings = Settings()
    settings.georeference = dataclasses.replace(defaults, plane_ransac_iterations=800)
    assert settings.section_hash("georeference") != Settings().section_hash("georeference")
