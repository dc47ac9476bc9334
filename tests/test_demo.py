"""The demo command: registration, the georeference error against the simulator's truth,
and (opt-in, minutes) the whole demo end to end."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from damagemap.cli import cli
from damagemap.demo import georeference_error
from damagemap.geo import feature, write_geojson
from damagemap.workdir import WorkDir


def test_demo_is_a_command() -> None:
    result = CliRunner().invoke(cli, ["demo", "--help"])
    assert result.exit_code == 0, result.output
    assert "--open" in result.output and "--out" in result.output


def test_demo_rejects_bad_budget(tmp_path: Path) -> None:
    result = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "d"), "--train-budget", "0"])
    assert result.exit_code == 2 and "--train-budget" in result.output


@pytest.fixture(scope="module")
def tiny_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from damagemap.simulate import FlightSpec, simulate_flight

    root = tmp_path_factory.mktemp("tiny")
    simulate_flight(
        root, FlightSpec(seed=3, images=3, width=160, ground_resolution_m=4.0, agl_m=300.0)
    )
    return root


def test_georeference_error_is_zero_for_the_true_georeference(
    tiny_flight: Path, tmp_path: Path
) -> None:
    from damagemap.simulate import load_truth

    truth = load_truth(tiny_flight)
    frame = truth.frame
    work = WorkDir(tmp_path / "run")
    feats = []
    for i, (image, fp) in enumerate(sorted(truth.footprints().items())):
        cam = truth.camera(image)
        status = "used" if i < 2 else "too_large"
        feats.append(
            feature(
                frame.geometry_to_wgs84(fp),
                {
                    "image": image,
                    "status": status,
                    "crs": frame.crs_name,
                    "camera_local": [float(v) for v in cam.center_local],
                },
            )
        )
    write_geojson(work.footprints_geojson, feats)
    err = georeference_error(work.root, tiny_flight)
    assert err["photos"] == 2
    assert err["camera_position_m"]["max"] == pytest.approx(0.0, abs=0.01)
    assert err["footprint_iou"]["median"] == pytest.approx(1.0, abs=1e-3)
    assert err["footprint_centroid_m"]["max"] == pytest.approx(0.0, abs=0.05)


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("DAMAGEMAP_RUN_DEMO"),
    reason="the full demo takes minutes: .ci/run runs it through `make demo` (runtime-only install) and tests/test_demo_output.py checks its outputs; set DAMAGEMAP_RUN_DEMO=1 to run it here too",
)
def test_demo_end_to_end(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli, ["demo", "--out", str(tmp_path / "demo"), "--train-budget", "60", "--epochs", "3"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "demo" / "demo.json").read_text())
    assert Path(summary["map"]).is_file()
    assert summary["run"]["used"] > 0
    assert "cam" in summary["run"]["metrics"]
