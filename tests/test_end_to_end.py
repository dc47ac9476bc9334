"""The real pipeline end to end through the CLI: simulate -> run (real SfM) -> evaluate.

One small simulated flight per module (8 photos of 600 x 400 px), detections from the
simulator's true flood masks, pycolmap SfM with small SIFT images. Nothing is replaced by a
test double: this is what ``damagemap run`` does for a user.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pyogrio
import pyproj
import pytest
import shapely
from click.testing import CliRunner, Result

from damagemap.cli import cli
from damagemap.detect import validate_detections
from damagemap.simulate import FlightSpec, simulate_flight
from helpers import FAST_SFM, SMALL_FLIGHT

SPEC = FlightSpec(**SMALL_FLIGHT)  # type: ignore[arg-type]
FAST = FAST_SFM


def tree_digest(root: Path) -> dict[str, str]:
    """SHA-256 of every file under ``root``, by relative path."""
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def truth_detections(sim: Path, target: Path) -> int:
    """A detections.json traced from ``SIM/truth/masks/STEM.png`` with cv2.findContours."""
    entries = []
    for photo in sorted((sim / "images").glob("*.jpg")):
        mask = cv2.imread(str(sim / "truth" / "masks" / f"{photo.stem}.png"), cv2.IMREAD_GRAYSCALE)
        assert mask is not None, photo
        binary = (mask > 0).astype(np.uint8)
        polygons = []
        if binary.mean() >= 0.05:
            contours, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
            for i, contour in enumerate(contours):
                # Outer borders only (holes have a parent); drop specks.
                if hierarchy[0][i][3] != -1 or cv2.contourArea(contour) < 0.001 * binary.size:
                    continue
                ring = [[float(x) + 0.5, float(y) + 0.5] for x, y in contour[:, 0]]
                if len(ring) >= 3:
                    polygons.append({"exterior": ring, "holes": []})
        entries.append(
            {
                "image": photo.name,
                "probability": round(float(binary.mean()), 4),
                "is_damage": bool(polygons),
                "width": int(mask.shape[1]),
                "height": int(mask.shape[0]),
                "polygons": polygons,
            }
        )
    target.write_text(json.dumps({"model": {"name": "truth masks"}, "images": entries}))
    return sum(1 for e in entries if e["is_damage"])


def run_args(sim: Path, out: Path, detections: Path) -> list[str]:
    return [*FAST, "run", str(sim / "images"), "--out", str(out), "--detections", str(detections)]


@dataclass
class Flight:
    sim: Path
    out: Path
    detections: Path
    damage_photos: int
    photos_before: dict[str, str]
    run: Result
    evaluate: Result

    @property
    def run_args(self) -> list[str]:
        return run_args(self.sim, self.out, self.detections)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Flight:
    root = tmp_path_factory.mktemp("e2e")
    sim = root / "sim"
    simulate_flight(sim, SPEC)
    photos_before = tree_digest(sim / "images")
    detections = root / "detections.json"
    damage = truth_detections(sim, detections)
    out = root / "out"
    run = CliRunner().invoke(cli, run_args(sim, out, detections))
    evaluate = CliRunner().invoke(
        cli,
        [
            "evaluate",  # Without the run's --set: config.toml must keep recording them.
            str(out),
            "--reference",
            str(sim / "truth" / "flood.geojson"),
            "--boundary",
            str(sim / "truth" / "boundary.geojson"),
        ],
    )
    return Flight(sim, out, detections, damage, photos_before, run, evaluate)


def test_run_and_evaluate_succeed(flight: Flight) -> None:
    assert flight.run.exit_code == 0, flight.run.output
    assert flight.evaluate.exit_code == 0, flight.evaluate.output
    assert "Traceback" not in flight.run.output + flight.evaluate.output
    assert flight.damage_photos >= 4  # The flight sees the flood; the test means something.


def test_most_photos_are_georeferenced(flight: Flight) -> None:
    footprints = json.loads((flight.out / "footprints.geojson").read_text())["features"]
    used = [f for f in footprints if f["properties"]["status"] == "used"]
    assert len(used) >= 6, [f["properties"]["status"] for f in footprints]  # 7 of 8 measured
    assert all(f["geometry"]["type"] in ("Polygon", "MultiPolygon") for f in used)
    report = json.loads((flight.out / "report.json").read_text())
    evaluation = json.loads((flight.out / "evaluation.json").read_text())
    # evaluate rewrote the report with its numbers.
    assert report["evaluation"]["cam_precision"] == evaluation["cam"]["precision"]
    assert report["counts"]


def test_cam_precision_with_true_masks(flight: Flight) -> None:
    result = json.loads((flight.out / "evaluation.json").read_text())
    # Measured 99.5 % precision, 97.6 % recall: SfM + CAM with true masks.
    assert result["cam"]["precision"] > 0.9
    assert result["cam"]["recall"] > 0.85
    # The paper's order: whole footprints are far less precise than the CAM polygons.
    assert result["footprints"]["precision"] < result["cam"]["precision"]
    assert (flight.out / "evaluation.md").is_file()
    assert (flight.out / "figures" / "closeup.png").is_file()


def test_gis_outputs_and_map(flight: Flight) -> None:
    layers = {name for name, _ in pyogrio.list_layers(flight.out / "damagemap.gpkg")}
    assert {"photos", "footprints", "damage", "damage_footprints", "damage_points"} <= layers
    assert "damage_votes_ge_2" in layers
    damage = pyogrio.read_info(flight.out / "damagemap.gpkg", layer="damage")
    assert damage["features"] > 0 and damage["crs"] == "EPSG:32615"
    geojson = json.loads((flight.out / "damage.geojson").read_text())
    assert geojson["features"] and "votes" in geojson["features"][0]["properties"]
    html = (flight.out / "map.html").read_text(encoding="utf-8")
    assert html.lstrip().lower().startswith("<!doctype html") and len(html) > 10_000


def test_no_temporary_files_left(flight: Flight) -> None:
    leftovers = [p for p in flight.out.rglob("*") if ".tmp" in p.name]
    assert leftovers == []


def test_rerun_skips_every_stage_and_changes_nothing(flight: Flight) -> None:
    before = tree_digest(flight.out)
    again = CliRunner().invoke(cli, flight.run_args)
    assert again.exit_code == 0, again.output
    for stage in ("ingest", "detect", "georeference", "localize", "report"):
        assert f"{stage} (cached):" in again.stdout, again.stdout
    assert tree_digest(flight.out) == before


def test_inputs_are_never_modified(flight: Flight) -> None:
    # The run, evaluation and rerun above only read the photo folder.
    assert tree_digest(flight.sim / "images") == flight.photos_before


def test_default_model_detections_are_valid(flight: Flight, tmp_path: Path) -> None:
    # A copy of the finished run re-detects with the shipped model; SfM stays cached.
    out = tmp_path / "out"
    shutil.copytree(flight.out, out)
    result = CliRunner().invoke(cli, [*FAST, "run", str(flight.sim / "images"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "georeference (cached):" in result.stdout and "detect:" in result.stdout
    doc = json.loads((out / "detections.json").read_text())
    assert validate_detections(doc) == []
    assert doc["model"]["name"] != "truth masks"
    assert "detections" in json.loads((flight.out / "run.json").read_text())
    # The imported detections file no longer describes this run: it is not recorded any more.
    assert "detections" not in json.loads((out / "run.json").read_text())
    names = sorted(p.name for p in (flight.sim / "images").glob("*.jpg"))
    assert sorted(e["image"] for e in doc["images"]) == names
    for e in doc["images"]:
        assert 0.0 <= e["probability"] <= 1.0
        assert (e["width"], e["height"]) == (SPEC.width, SPEC.image_height)
    assert tree_digest(flight.sim / "images") == flight.photos_before


def _evaluate_copy(flight: Flight, tmp_path: Path, reference: Path) -> tuple[Result, Path]:
    """``damagemap evaluate`` on a copy of the finished run (the module's run stays as is)."""
    out = tmp_path / "out"
    if not out.exists():
        shutil.copytree(flight.out, out)
    args = ["evaluate", str(out), "--reference", str(reference)]
    args += ["--boundary", str(flight.sim / "truth" / "boundary.geojson")]
    return CliRunner().invoke(cli, args), out


def test_reference_in_another_crs_gives_the_same_evaluation(flight: Flight, tmp_path: Path) -> None:
    # The true flood as a GeoPackage in NAD83 / New York Long Island (US feet), far from its
    # zone but a valid projected CRS: evaluate must reproject it back.
    info, _, geoms, _ = pyogrio.raw.read(flight.sim / "truth" / "flood.geojson")
    assert info["crs"] in ("EPSG:4326", "OGC:CRS84")
    to_ftus = pyproj.Transformer.from_crs("EPSG:4326", "EPSG:2263", always_xy=True)
    projected = [
        shapely.to_wkb(shapely.transform(shapely.from_wkb(g), to_ftus.transform, interleaved=False))
        for g in geoms
    ]
    gpkg = tmp_path / "flood_ftus.gpkg"
    pyogrio.raw.write(
        gpkg,
        np.array(projected, dtype=object),
        [np.arange(len(projected), dtype=np.int32)],
        ["id"],
        driver="GPKG",
        geometry_type="MultiPolygon",
        crs="EPSG:2263",
    )
    result, out = _evaluate_copy(flight, tmp_path, gpkg)
    assert result.exit_code == 0, result.output
    again = json.loads((out / "evaluation.json").read_text())
    first = json.loads((flight.out / "evaluation.json").read_text())
    assert again["reference"]["crs"] == "EPSG:2263"
    for estimate in ("cam", "footprints"):
        for metric in ("precision", "recall"):
            assert again[estimate][metric] == pytest.approx(first[estimate][metric], abs=2e-3)


def test_reference_that_misses_the_photos_is_recorded(flight: Flight, tmp_path: Path) -> None:
    far = tmp_path / "far.geojson"
    far.write_text(
        json.dumps(
            {
                "type": "FeatureCollection",
                "features": [
                    {
                        "type": "Feature",
                        "properties": {},
                        "geometry": {
                            "type": "Polygon",
                            "coordinates": [[[10, 50], [10.1, 50], [10.1, 50.1], [10, 50]]],
                        },
                    }
                ],
            }
        )
    )
    out = tmp_path / "out"
    shutil.copytree(flight.out, out)
    result = CliRunner().invoke(cli, ["evaluate", str(out), "--reference", str(far)])
    assert result.exit_code == 0, result.output
    doc = json.loads((out / "evaluation.json").read_text())
    assert doc["cam"]["precision"] == 0.0
    assert "does not overlap" in doc["cam"]["reason"]
