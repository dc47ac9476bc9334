"""The command line: ingest end to end, one-line errors with exit code 2, --help everywhere."""

from __future__ import annotations

import json
from pathlib import Path

import click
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
