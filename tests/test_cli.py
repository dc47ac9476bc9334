"""The command line: ingest end to end, one-line errors with exit code 2, --help everywhere."""

from __future__ import annotations

import json
import re
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from damagemap.cli import cli
from helpers import make_photo


def _runner() -> CliRunner:
    return CliRunner()


def _assert_one_line_error(result: object, fragment: str) -> None:
    from click.testing import Result

    assert isinstance(result, Result)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    errors = [line for line in lines if line.startswith("damagemap: error:")]
    assert len(errors) == 1 and fragment in errors[0], result.stderr


def test_ingest_success(photo_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    result = _runner().invoke(cli, ["ingest", str(photo_dir), "--out", str(out)])
    assert result.exit_code == 0, result.stderr
    assert "ingest:" in result.stdout and "ok: 3" in result.stdout
    data = json.loads((out / "images.geojson").read_text())
    assert len(data["features"]) == 3
    again = _runner().invoke(cli, ["ingest", str(photo_dir), "--out", str(out)])
    assert again.exit_code == 0 and "up to date" in again.stderr
    quiet = _runner().invoke(
        cli, ["-q", "ingest", str(photo_dir), "--out", str(out), "--force", "ingest"]
    )
    assert quiet.exit_code == 0 and quiet.stdout == ""


def test_ingest_with_ladi_metadata(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "cap_001.jpg", seed=1)
    csv_path = tmp_path / "meta.csv"
    csv_path.write_text(
        "url,gps_lat,gps_lon,gps_alt,timestamp\nhttps://x/y/cap_001.jpg,30.5,-91.1,500,2016-08-15 10:00:00\n"
    )
    out = tmp_path / "out"
    result = _runner().invoke(
        cli, ["ingest", str(folder), "--out", str(out), "--ladi-metadata", str(csv_path)]
    )
    assert result.exit_code == 0, result.stderr
    props = json.loads((out / "images.geojson").read_text())["features"][0]["properties"]
    assert props["gps_source"] == "ladi" and props["lat"] == 30.5


def test_empty_folder_is_one_line_exit_2(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    result = _runner().invoke(
        cli, ["ingest", str(tmp_path / "empty"), "--out", str(tmp_path / "out")]
    )
    _assert_one_line_error(result, "no photos")


def test_no_gps_anywhere_is_one_line_exit_2(tmp_path: Path) -> None:
    make_photo(tmp_path / "images" / "a.jpg")
    out = tmp_path / "out"
    result = _runner().invoke(cli, ["ingest", str(tmp_path / "images"), "--out", str(out)])
    _assert_one_line_error(result, "--ladi-metadata")
    assert (out / "images.geojson").exists()  # written first so every reason can be read


def test_bad_settings_are_one_line_exit_2(photo_dir: Path, tmp_path: Path) -> None:
    out = str(tmp_path / "out")
    bad_set = _runner().invoke(
        cli, ["--set", "ingest.recursive=maybe", "ingest", str(photo_dir), "--out", out]
    )
    _assert_one_line_error(bad_set, "ingest.recursive")
    toml = tmp_path / "bad.toml"
    toml.write_text("[ingest]\nextensions = 3\n")
    bad_toml = _runner().invoke(
        cli, ["--config", str(toml), "ingest", str(photo_dir), "--out", out]
    )
    _assert_one_line_error(bad_toml, "ingest.extensions")


def test_missing_folder_is_a_usage_error(tmp_path: Path) -> None:
    result = _runner().invoke(
        cli, ["ingest", str(tmp_path / "nope"), "--out", str(tmp_path / "out")]
    )
    assert result.exit_code == 2 and "Traceback" not in result.output


def _all_commands(group: click.Group, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for name, command in sorted(group.commands.items()):
        out.append((*prefix, name))
        if isinstance(command, click.Group):
            out.extend(_all_commands(command, (*prefix, name)))
    return out


def test_help_works_for_every_command() -> None:
    top = _runner().invoke(cli, ["--help"])
    assert top.exit_code == 0 and "Usage" in top.output
    commands = _all_commands(cli)
    assert ("ingest",) in commands and ("run",) in commands
    for path in commands:
        result = _runner().invoke(cli, [*path, "--help"])
        assert result.exit_code == 0, f"{' '.join(path)} --help failed: {result.output}"
        assert "Usage" in result.output


def test_version() -> None:
    result = _runner().invoke(cli, ["--version"])
    assert result.exit_code == 0 and "damagemap" in result.output


def test_every_command_help_has_an_example() -> None:
    for path in _all_commands(cli):
        result = _runner().invoke(cli, [*path, "--help"])
        assert result.exit_code == 0
        text = result.output
        assert "Examples:" in text, f"{' '.join(path)} --help has no examples"
        examples = text.split("Examples:", 1)[1]
        assert f"damagemap {' '.join(path)}" in examples or f" {path[-1]} " in examples, path
    top = _runner().invoke(cli, ["--help"]).output
    assert "_DAMAGEMAP_COMPLETE=bash_source" in top  # shell completion documented


def test_help_defaults_come_from_the_settings(monkeypatch) -> None:
    from damagemap.config import DetectSettings, GeoreferenceSettings

    text = _runner().invoke(cli, ["georeference", "--help"], terminal_width=400).output
    g = GeoreferenceSettings()
    for dotted, value in (
        ("georeference.gps_sigma_horizontal_m", g.gps_sigma_horizontal_m),
        ("georeference.min_inlier_ratio", g.min_inlier_ratio),
        ("georeference.max_footprint_area_km2", g.max_footprint_area_km2),
        ("georeference.sift_max_image_size", g.sift_max_image_size),
    ):
        shown = f"{value:g}" if isinstance(value, float) else str(value)
        assert f"[setting {dotted}, default: {shown}]" in " ".join(text.split()), dotted
    # Change a default in config.py: the help text follows without editing cli.py.
    import damagemap.options as options_module

    monkeypatch.setattr(
        options_module,
        "Settings",
        lambda: type("S", (), {"detect": DetectSettings(long_side=512)})(),
    )
    assert (
        options_module.with_default("x", "detect.long_side")
        == "x [setting detect.long_side, default: 512]"
    )


def _options() -> list[tuple[tuple[str, ...], click.Option]]:
    out = []
    for path in _all_commands(cli):
        command: click.Command = cli
        for name in path:
            assert isinstance(command, click.Group)
            command = command.commands[name]
        out.extend((path, p) for p in command.params if isinstance(p, click.Option))
    return out


def _documented_default(path: tuple[str, ...], option: click.Option) -> list[float]:
    """The numbers an option's help may quote as its default: click's own default, or for
    ``simulate --tilt`` (which sets two FlightSpec fields) the fields'."""
    value = option.default
    if value is None or not isinstance(value, int | float | tuple | list):
        value = None
    if path == ("simulate",) and option.name == "tilt":
        from damagemap.config import FlightSpec

        value = (FlightSpec.tilt_min_deg, FlightSpec.tilt_max_deg)
    values = value if isinstance(value, tuple | list) else [value]
    return [float(v) for v in values if isinstance(v, int | float)]


def test_no_option_help_repeats_a_default_that_differs_from_the_config() -> None:
    """An option that sets a setting shows the config's default (generated, never typed);
    any other option's help that quotes a number as its default quotes its own default."""
    from damagemap.options import SettingOption, setting_default, setting_help, shown_default

    quoted = re.compile(r"default:?\s+(-?\d+(?:\.\d+)?)(?=[\s\]),;]|$)")
    setting_options = 0
    for path, option in _options():
        text = " ".join((option.help or "").split())
        where = f"{' '.join(path)} {option.opts[0]}"
        if isinstance(option, SettingOption):
            setting_options += 1
            tail = f"[setting {option.setting}, default: {shown_default(setting_default(option.setting))}]"
            assert text.endswith(tail), (where, text)
            body = text[: -len(tail)]
            assert body.strip() not in ("", "."), where
            assert not quoted.search(body), (where, body)
        else:
            own = _documented_default(path, option)
            for number in quoted.findall(text):
                assert own, f"{where}: a hand-written default in its help: {text}"
                assert float(number) in own, (where, text)
    assert setting_options >= 15
    # The help is the field's documentation in config.py (its first sentence).
    assert setting_help("georeference.min_inlier_ratio") == (
        "Keep a photo when at least this share of its 2D-3D correspondences are homography inliers."
    )
    assert setting_help("localize.crs").startswith(
        'CRS of the GIS outputs (GeoPackage, FileGDB), e.g. "EPSG:3452"'
    )


@pytest.mark.parametrize(
    ("command", "flag", "dotted"),
    [
        ("train", "--epochs", "train.epochs"),
        ("train", "--lr", "train.lr"),
        ("train", "--time-budget", "train.time_budget_s"),
        ("train", "--device", "train.device"),
        ("train", "--photo-rule", "train.photo_rule"),
        ("train", "--lr-schedule", "train.lr_schedule"),
        ("train", "--label", "data.ladi_label"),
        ("train", "--scheme", "data.ladi_scheme"),
        ("train", "--min-flood-fraction", "data.min_flood_fraction"),
        ("evaluate-classifier", "--scheme", "data.ladi_scheme"),
        ("simulate", "--agl", "simulate.agl_m"),
        ("simulate", "--spacing", "simulate.spacing_m"),
        ("simulate", "--gps-sigma", "simulate.gps_sigma_h_m"),
        ("simulate", "--side", "simulate.side"),
    ],
)
def test_train_and_simulate_help_shows_the_fields_doc_and_default(
    command: str, flag: str, dotted: str
) -> None:
    """``train`` and ``simulate`` flags are SettingOptions over TrainSettings / FlightSpec
    (config.COMMAND_SETTINGS): the help is the field's ``#:`` doc and its default, nothing typed."""
    import dataclasses

    from damagemap.config import COMMAND_SETTINGS, field_docs
    from damagemap.options import SettingOption, shown_default

    section, _, key = dotted.partition(".")
    cls = COMMAND_SETTINGS[section]
    (default,) = [f.default for f in dataclasses.fields(cls) if f.name == key]
    option = next(p for p in cli.commands[command].params if flag in getattr(p, "opts", ()))
    assert isinstance(option, SettingOption) and option.setting == dotted
    text = " ".join(_runner().invoke(cli, [command, "--help"], terminal_width=1000).output.split())
    doc_start = " ".join(field_docs(cls)[key].replace("``", "").split()[:5])
    assert f"{doc_start}" in text, (flag, doc_start)
    assert f"[setting {dotted}, default: {shown_default(default)}]" in text, flag


def test_train_and_simulate_flags_set_their_fields(monkeypatch, tmp_path: Path) -> None:
    """A flag given sets its field; one not given leaves the field's default (the CLI writes
    no default of its own); --no-cache inverts cache_images, --tilt sets both tilt fields."""
    from damagemap.classify import train
    from damagemap.config import FlightSpec, TrainSettings
    from damagemap.simulate import flight

    seen: dict[str, object] = {}

    def fake_train(dataset: object, settings: TrainSettings, out: Path) -> None:
        seen["train"] = settings
        raise click.exceptions.Exit(0)

    def fake_simulate(out: Path, spec: FlightSpec) -> None:
        seen["simulate"] = spec
        raise click.exceptions.Exit(0)

    monkeypatch.setattr(train, "train_classifier", fake_train)
    monkeypatch.setattr(flight, "simulate_flight", fake_simulate)
    folders = tmp_path / "photos"
    for cls in ("flooded", "not_flooded"):
        make_photo(folders / cls / "a.jpg")
    args = ["train", "--folders", str(folders), "--out", str(tmp_path / "m.safetensors")]
    done = _runner().invoke(cli, [*args, "--epochs", "3", "--no-cache", "--half"])
    assert done.exit_code == 0, done.output
    assert seen["train"] == TrainSettings(epochs=3, cache_images=False, half=True)
    done = _runner().invoke(cli, [*args, "--oblique"])
    assert done.exit_code == 0, done.output
    assert seen["train"] == TrainSettings(vflip=False, rotate90=False)
    done = _runner().invoke(cli, [*args, "--photo-rule", "recall", "--lr-schedule", "time"])
    assert done.exit_code == 0, done.output
    assert seen["train"] == TrainSettings(photo_rule="recall", lr_schedule="time")
    sim = ["simulate", str(tmp_path / "sim")]
    done = _runner().invoke(cli, [*sim, "--agl", "300", "--tilt", "50", "40", "--side", "left"])
    assert done.exit_code == 0, done.output
    assert seen["simulate"] == FlightSpec(
        agl_m=300.0, tilt_min_deg=40, tilt_max_deg=50, side="left"
    )
    done = _runner().invoke(cli, sim)
    assert done.exit_code == 0 and seen["simulate"] == FlightSpec()
    bad = _runner().invoke(cli, [*sim, "--images", "0"])
    _assert_one_line_error(bad, "--images must be >= 1")


def test_setting_options_set_their_setting_only_when_given(tmp_path: Path) -> None:
    from damagemap.options import setting_flags, setting_option

    @click.command()
    @setting_option("--gps-sigma", setting="georeference.gps_sigma_horizontal_m")
    @setting_option("--horizon", setting="georeference.horizon")
    @setting_option("--crs", setting="localize.crs", to_setting=str.upper)
    @click.pass_context
    def probe(ctx: click.Context, **_: object) -> None:
        click.echo(json.dumps(setting_flags(ctx), sort_keys=True))

    given = _runner().invoke(probe, ["--gps-sigma", "6", "--horizon", "clip", "--crs", "epsg:3452"])
    assert given.exit_code == 0, given.output
    assert json.loads(given.output) == {
        "georeference.gps_sigma_horizontal_m": 6.0,
        "georeference.horizon": "clip",
        "localize.crs": "EPSG:3452",
    }
    assert json.loads(_runner().invoke(probe, []).output) == {}
    # The type comes from the field: a Literal's choices, a float.
    bad = _runner().invoke(probe, ["--horizon", "keep"])
    assert bad.exit_code == 2 and "drop" in bad.output and "clip" in bad.output
    assert _runner().invoke(probe, ["--gps-sigma", "four"]).exit_code == 2


def test_config_prints_the_effective_settings(tmp_path: Path) -> None:
    import tomllib

    from damagemap.config import Settings

    plain = _runner().invoke(cli, ["config"])
    assert plain.exit_code == 0, plain.stderr
    assert Settings.load(overrides=None).to_dict() == _load_toml(tmp_path, plain.stdout).to_dict()
    assert "# crs = (unset)" in plain.stdout  # None values as comments (TOML has no null)
    cfg = tmp_path / "my.toml"
    cfg.write_text("[georeference]\nmin_inlier_ratio = 0.35\n")
    result = _runner().invoke(
        cli,
        [
            "--config",
            str(cfg),
            "--set",
            "localize.min_region_area_m2=100",
            "config",
            "--section",
            "localize",
        ],
    )
    assert result.exit_code == 0, result.stderr
    data = tomllib.loads(result.stdout)
    assert list(data) == ["localize"] and data["localize"]["min_region_area_m2"] == 100.0
    full = _runner().invoke(cli, ["--config", str(cfg), "config"])
    assert tomllib.loads(full.stdout)["georeference"]["min_inlier_ratio"] == 0.35
    bad = _runner().invoke(cli, ["--set", "localize.crs=EPSG:999999", "config"])
    _assert_one_line_error(bad, "localize.crs")


def _load_toml(tmp_path: Path, text: str):
    from damagemap.config import Settings

    path = tmp_path / "printed.toml"
    path.write_text(text)
    return Settings.load(path)


def test_quiet_and_verbose_after_the_command(photo_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    quiet = _runner().invoke(cli, ["ingest", str(photo_dir), "--out", str(out), "-q"])
    assert quiet.exit_code == 0, quiet.stderr
    assert quiet.stdout == ""
    loud = _runner().invoke(
        cli, ["ingest", str(photo_dir), "--out", str(out), "--force", "ingest", "--verbose"]
    )
    assert loud.exit_code == 0 and "ingest:" in loud.stdout
    # The verbose log format names the level and the logger.
    assert "INFO damagemap" in loud.stderr or "DEBUG damagemap" in loud.stderr, loud.stderr


def test_data_flags_reach_the_dataset_loaders(monkeypatch, tmp_path: Path) -> None:
    """--min-flood-fraction and --label/--scheme set the ``data`` settings the loaders get;
    not given, the loaders get LabelledDataSettings' defaults (no default typed in the CLI)."""
    from damagemap.classify import datasets
    from damagemap.config import LabelledDataSettings

    seen: list[tuple[object, ...]] = []

    def fake_simulated(root: Path, min_flood_fraction: float) -> None:
        seen.append((min_flood_fraction,))
        raise click.exceptions.Exit(0)

    def fake_ladi(responses: Path, images: Path, metadata: Path, label: str, scheme: str) -> None:
        seen.append((label, scheme))
        raise click.exceptions.Exit(0)

    monkeypatch.setattr(datasets, "load_simulated", fake_simulated)
    monkeypatch.setattr(datasets, "load_ladi", fake_ladi)
    (tmp_path / "sim").mkdir()
    (tmp_path / "r.tsv").write_text("img_url\tWorkerId\tAnswer\n")
    out = ["--out", str(tmp_path / "m.safetensors")]
    sim = ["train", "--simulated", str(tmp_path / "sim"), *out]
    ladi = ["train", "--ladi-responses", str(tmp_path / "r.tsv"), "--images", str(tmp_path), *out]
    for args in (sim, [*sim, "--min-flood-fraction", "0.5"], ladi, [*ladi, "--scheme", "C"]):
        done = _runner().invoke(cli, args)
        assert done.exit_code == 0, done.output
    defaults = LabelledDataSettings()
    assert seen == [
        (defaults.min_flood_fraction,),
        (0.5,),
        (defaults.ladi_label, defaults.ladi_scheme),
        (defaults.ladi_label, "C"),
    ]
