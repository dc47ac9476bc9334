"""Settings: defaults, TOML loading, overrides, validation, round trip through config.toml."""

from __future__ import annotations

from pathlib import Path

import pytest

from damagemap.config import Settings, parse_override
from damagemap.errors import ConfigError


def _toml(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "settings.toml"
    path.write_text(text)
    return path


def test_defaults_are_the_papers_choices() -> None:
    s = Settings()
    assert s.georeference.max_footprint_area_km2 == 5.0
    assert s.detect.cam_threshold == 0.0
    assert s.ingest.extensions == [".jpg", ".jpeg", ".png", ".tif", ".tiff"]
    assert Settings.load() == s


def test_toml_then_overrides(tmp_path: Path) -> None:
    path = _toml(
        tmp_path,
        """
[georeference]
min_inlier_ratio = 0.3
max_footprint_area_km2 = 2   # an int is fine for a float
mapper = "global"

[ingest]
recursive = false
""",
    )
    s = Settings.load(path, {"georeference.min_inlier_ratio": 0.4, "detect.device": "cpu"})
    assert s.georeference.min_inlier_ratio == 0.4  # the override wins over the file
    assert s.georeference.max_footprint_area_km2 == 2.0
    assert isinstance(s.georeference.max_footprint_area_km2, float)
    assert s.georeference.mapper == "global"
    assert s.ingest.recursive is False
    assert s.detect.device == "cpu"
    assert s.georeference.sift_max_image_size == 1024  # untouched default


@pytest.mark.parametrize(
    ("text", "overrides", "fragment"),
    [
        ("[georeference]\nmin_inlier_ratio = 1.5\n", None, "min_inlier_ratio"),
        ("[georeference]\nmapper = 'fast'\n", None, "mapper"),
        ("[georeference]\nsift_max_image_size = 'big'\n", None, "must be an integer"),
        ("[georeference]\nsift_max_image_size = 1600.5\n", None, "must be an integer"),
        ("[detect]\nbatch_size = true\n", None, "must be an integer"),
        ("[ingest]\nrecursive = 1\n", None, "true or false"),
        ("[ingest]\nextensions = '.jpg'\n", None, "must be a list"),
        ("[ingest]\nextensions = ['jpg']\n", None, "with the dot"),
        ("[ingest]\nextensions = []\n", None, "must not be empty"),
        ("[ingest]\nno_such_key = 1\n", None, "unknown setting ingest.no_such_key"),
        ("[nosection]\nx = 1\n", None, "unknown setting nosection"),
        ("ingest = 5\n", None, "ingest must be a table"),
        ("ingest = 5\n", {"ingest.recursive": False}, "ingest must be a table"),
        ("this is = not toml [", None, "invalid TOML"),
        ("", {"georeference": 1}, "section.key"),
        ("", {"localize.votes_levels": [0, 1]}, "votes_levels"),
        ("", {"detect.threshold": 2.0}, "detect.threshold"),
    ],
)
def test_bad_values_are_config_errors(
    tmp_path: Path, text: str, overrides: dict[str, object] | None, fragment: str
) -> None:
    with pytest.raises(ConfigError, match=fragment):
        Settings.load(_toml(tmp_path, text), overrides)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        Settings.load(tmp_path / "nope.toml")


def test_optional_values() -> None:
    s = Settings.load(None, {"georeference.ground_elevation_m": 12, "detect.threshold": 0.7})
    assert s.georeference.ground_elevation_m == 12.0
    assert s.detect.threshold == 0.7
    assert Settings().detect.threshold is None


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("georeference.min_inlier_ratio=0.3", ("georeference.min_inlier_ratio", 0.3)),
        ("detect.batch_size=8", ("detect.batch_size", 8)),
        ("ingest.recursive=false", ("ingest.recursive", False)),
        ("detect.model=my_model.safetensors", ("detect.model", "my_model.safetensors")),
        ("georeference.dem=/data/dem.tif", ("georeference.dem", "/data/dem.tif")),
        ("detect.device='cpu'", ("detect.device", "cpu")),
        ("localize.votes_levels=[1, 2]", ("localize.votes_levels", [1, 2])),
    ],
)
def test_parse_override(text: str, expected: tuple[str, object]) -> None:
    assert parse_override(text) == expected


def test_parse_override_needs_equals() -> None:
    with pytest.raises(ConfigError, match="section.key=value"):
        parse_override("georeference.min_inlier_ratio")


def test_to_toml_round_trip_and_hash(tmp_path: Path) -> None:
    s = Settings.load(None, {"georeference.ground_elevation_m": 5.0, "detect.batch_size": 2})
    path = _toml(tmp_path, s.to_toml())
    again = Settings.load(path)
    assert again == s
    assert again.section_hash("georeference") == s.section_hash("georeference")
    # None values are left out of the TOML (it has no null) and come back as the default.
    assert (
        Settings.load(_toml(tmp_path, Settings().to_toml())).georeference.ground_elevation_m is None
    )
    changed = Settings.load(None, {"georeference.min_inlier_ratio": 0.5})
    assert changed.section_hash("georeference") != s.section_hash("georeference")
    assert changed.section_hash("ingest") == s.section_hash("ingest")


#: Fields documented together with the field before them (no flag of their own).
GROUPED = {
    "TrainSettings": {
        "backbone_lr_factor", "test_fraction", "hflip", "vflip", "rotate90", "rotate_degrees",
        "color_jitter",
    },
    "FlightSpec": {"tilt_max_deg", "model"},
    "LabelledDataSettings": set(),
}  # fmt: skip


def test_command_settings_are_documented_and_validated() -> None:
    """TrainSettings and FlightSpec (``damagemap train`` / ``simulate``) are config sections
    like the others: each field has its own ``#:`` doc (the flags' help), bad values are
    ConfigErrors, and the classes the old import paths give are these (one definition)."""
    import dataclasses
    import typing

    from damagemap.classify import labels, train
    from damagemap.classify.backbones import BACKBONES
    from damagemap.config import (
        COMMAND_SETTINGS,
        FlightSpec,
        LabelledDataSettings,
        TrainSettings,
        field_docs,
    )
    from damagemap.simulate import flight

    assert {
        "train": TrainSettings,
        "data": LabelledDataSettings,
        "simulate": FlightSpec,
    } == COMMAND_SETTINGS
    assert train.TrainSettings is TrainSettings and flight.FlightSpec is FlightSpec
    for cls in COMMAND_SETTINGS.values():
        docs = field_docs(cls)
        names = [f.name for f in dataclasses.fields(cls)]
        assert all(docs.get(n) for n in names), cls.__name__
        # A field that shares the doc of the field before it (a documented group) has no
        # flag of its own; every field with a flag has its own first sentence for the help.
        sharing = {
            n for before, n in zip(names, names[1:], strict=False) if docs[n] == docs[before]
        }
        assert sharing == GROUPED[cls.__name__], cls.__name__
    hint = typing.get_type_hints(TrainSettings)["backbone"]
    assert typing.get_args(hint) == BACKBONES
    with pytest.raises(ConfigError, match="backbone must be one of efficientnet_lite0"):
        TrainSettings(backbone="vgg")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="--agl"):
        FlightSpec(agl_m=10.0)
    with pytest.raises(ConfigError, match="photo_rule must be one of f1"):
        TrainSettings(photo_rule="auc")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="ladi_scheme must be one of A, B, C"):
        LabelledDataSettings(ladi_scheme="D")  # type: ignore[arg-type]
    assert labels.SCHEMES == ("A", "B", "C")
    assert LabelledDataSettings().ladi_label == labels.DEFAULT_LABEL
    # photo_rule only re-chooses the calibration; the checkpoint key carries lr_schedule.
    assert TrainSettings(photo_rule="recall", lr_schedule="time").key() == TrainSettings().key()
    assert FlightSpec(width=300).image_height == 200


def test_from_fields_copies_the_same_named_fields_and_keeps_the_other_defaults() -> None:
    from damagemap.config import FlightSpec, GeoreferenceSettings, from_fields
    from damagemap.georeference.footprint import FootprintFilters
    from damagemap.simulate.flight import render_options
    from damagemap.simulate.render import RenderOptions

    opts = render_options(FlightSpec(max_range_m=1200.0, noise_sigma=3.5))
    assert (opts.max_range_m, opts.noise_sigma, opts.visibility_m) == (1200.0, 3.5, 15000.0)
    assert opts.anisotropy == RenderOptions().anisotropy  # not a FlightSpec field: the default
    f = from_fields(
        FootprintFilters,
        GeoreferenceSettings(max_footprint_aspect=3.0, horizon="clip"),
        max_area_km2="max_footprint_area_km2",
        max_aspect="max_footprint_aspect",
    )
    assert (f.max_aspect, f.horizon, f.max_area_km2) == (3.0, "clip", 5.0)
