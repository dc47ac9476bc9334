"""Checks the outputs of a finished ``damagemap demo`` (``make demo``), as a user would open them.

CI runs the full demo first on a runtime-only install (``.ci/run``) and points
``DAMAGEMAP_DEMO_OUT`` at it; without that variable these tests skip (the demo takes minutes).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import pytest

DEMO_OUT = os.environ.get("DAMAGEMAP_DEMO_OUT")

pytestmark = pytest.mark.skipif(
    not DEMO_OUT, reason="set DAMAGEMAP_DEMO_OUT to a finished demo folder (.ci/run does)"
)


@pytest.fixture(scope="module")
def run_dir() -> Path:
    assert DEMO_OUT is not None
    root = Path(DEMO_OUT)
    assert (root / "demo.json").is_file(), f"{root} holds no finished demo (demo.json missing)"
    return root / "run"


def test_demo_summary_points_at_the_map(run_dir: Path) -> None:
    summary = json.loads((run_dir.parent / "demo.json").read_text(encoding="utf-8"))
    assert Path(summary["map"]).resolve() == (run_dir / "map.html").resolve()
    assert (run_dir / "map.html").stat().st_size > 10_000


def test_demo_evaluation_has_the_three_estimates(run_dir: Path) -> None:
    evaluation = json.loads((run_dir / "evaluation.json").read_text(encoding="utf-8"))
    for estimate in ("gps", "footprints", "cam"):
        metrics = evaluation[estimate]
        for name in ("precision", "recall", "iou"):
            value = metrics[name]
            assert isinstance(value, int | float) and math.isfinite(value), (estimate, name)
            assert 0.0 <= value <= 1.0, (estimate, name, value)


def test_demo_gis_outputs_open(run_dir: Path) -> None:
    import pyogrio

    layers = {name for name, _ in pyogrio.list_layers(run_dir / "damagemap.gpkg")}
    assert {"photos", "footprints", "damage", "damage_footprints", "damage_points"} <= layers
    damage = json.loads((run_dir / "damage.geojson").read_text(encoding="utf-8"))
    assert damage["type"] == "FeatureCollection" and damage["features"]
    assert all(f["geometry"] for f in damage["features"]), "a damage feature without geometry"


def test_demo_pixel_estimate_shows_the_papers_point(run_dir: Path) -> None:
    """Issue 11 item 6: the pixel estimate (c) reaches >= 85 % precision at >= 60 % recall
    and is more precise than both other estimates; with the segmenter (the default) the
    paper's SfM + CAM estimate is reported beside it."""
    evaluation = json.loads((run_dir / "evaluation.json").read_text(encoding="utf-8"))
    summary = json.loads((run_dir.parent / "demo.json").read_text(encoding="utf-8"))
    c = evaluation["cam"]
    assert c["precision"] >= 0.85 and c["recall"] >= 0.60, c
    for other in ("gps", "footprints"):
        assert c["precision"] > evaluation[other]["precision"], (other, evaluation[other], c)
    if summary["method"] == "segment":
        paper = summary["cam_estimate"]
        assert 0.0 <= paper["precision"] <= 1.0 and 0.0 <= paper["recall"] <= 1.0, paper
        detections = json.loads((run_dir / "detections.json").read_text(encoding="utf-8"))
        used = detections["model"]["pixel_threshold"]
        assert used == summary["pixel_threshold"]["pixel_threshold"], "not the demo's threshold"
