"""Evaluate: known answers on synthetic runs, any-CRS references, the real EBR 2016 layer."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pyogrio.raw
import pytest
import shapely
from shapely.geometry import Polygon, box

from damagemap import pipeline
from damagemap.config import EvaluateSettings, LocalizeSettings, Settings
from damagemap.errors import InputError
from damagemap.evaluate import area_metrics, evaluate, point_metrics
from damagemap.geo import feature, transform_geometry, write_geojson
from damagemap.localize import localize
from damagemap.workdir import WorkDir
from localize_fixtures import WIDTH, SynthPhoto, frame, origin, write_synthetic_run

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
EBR = SHARED_DATA / "ebr2016"


def _photos() -> list[SynthPhoto]:
    return [
        # A: 500 x 375 m footprint, damage = its left half.
        SynthPhoto("a.jpg", polygons=[box(0, 0, 500, 750)]),
        # B: 2 km east, damage everywhere, but outside the reference.
        SynthPhoto("b.jpg", offset=(2000.0, 0.0), polygons=[box(0, 0, WIDTH, 750)]),
        # C: no damage, GPS point inside the reference -> a GPS false negative.
        SynthPhoto("c.jpg", offset=(0.0, -1000.0), is_damage=False, probability=0.1),
        # D: too large for the run's filter, inside the reference; the grid re-admits it
        # in the cells whose area limit is >= 3 km2. Its footprint is x 0..500 m: 60% in R.
        SynthPhoto(
            "d.jpg",
            offset=(0.0, -2000.0),
            status="too_large",
            area_km2=3.0,
            aspect_ratio=1.5,
            polygons=[box(0, 0, WIDTH, 750)],
        ),
    ]


def _reference_local() -> shapely.Geometry:
    """x < x0 + 300 m: 60% of A's footprint, all of C and D, none of B."""
    x0, y0 = origin()
    return box(x0 - 1000, y0 - 5000, x0 + 300, y0 + 1000)


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory: pytest.TempPathFactory) -> tuple[WorkDir, dict, dict]:
    root = tmp_path_factory.mktemp("evaluate")
    work = WorkDir(root / "out")
    write_synthetic_run(work, _photos())
    ref = root / "ref.geojson"
    write_geojson(ref, [feature(frame().geometry_to_wgs84(_reference_local()), {})])
    # Through the stage runner, which records both stages in report.json.
    settings = Settings(evaluate=EvaluateSettings(grid_area_km2=[1.0, 5.0], grid_aspect=[2.0, 4.0]))
    pipeline.stage_localize(work, settings)
    summary = pipeline.stage_evaluate(work, settings, ref).summary
    return work, summary, json.loads(work.evaluation_json.read_text())


def test_known_precisions(evaluated: tuple[WorkDir, dict, dict]) -> None:
    _, summary, result = evaluated
    # Footprints: A (0.1875 km2, 60% in R) + B (0.1875 km2, 0%) -> 30%.
    assert result["footprints"]["precision"] == pytest.approx(0.3, abs=1e-4)
    # CAM: A's left half (0.09375 km2, 250 of 250 m in R) + all of B (0 in R) -> 1/3.
    assert result["cam"]["precision"] == pytest.approx(0.09375 / 0.28125, abs=1e-4)
    # GPS (every damage photo with GPS, georeferenced or not): A and D in, B out -> 2/3;
    # C (no damage, inside) is a false negative -> recall 2/3.
    assert result["gps"]["precision"] == pytest.approx(2 / 3, abs=1e-5)
    assert result["gps"]["recall"] == pytest.approx(2 / 3, abs=1e-5)
    assert result["gps"]["precision_georeferenced"] == pytest.approx(0.5)
    assert result["gps"]["points"] == 3 and result["gps"]["false_negative"] == 1
    # Recall within the seen area: R within A's and C's footprints (300 x 375 + 375 x ... ).
    x0, y0 = origin()
    seen = shapely.union_all([p.footprint_local() for p in _photos()[:3]])
    ref_seen = seen.intersection(_reference_local()).area
    assert result["cam"]["recall"] == pytest.approx(250 * 375 / ref_seen, abs=1e-4)
    assert result["footprints"]["recall"] == pytest.approx(300 * 375 / ref_seen, abs=1e-4)
    tp = 250 * 375
    assert result["cam"]["iou"] == pytest.approx(tp / (0.28125e6 + ref_seen - tp), abs=1e-4)
    assert summary["cam_precision"] == result["cam"]["precision"]
    assert result["paper_order_holds"] is False  # CAM 33% > footprints 30% < GPS 67%


def test_schema_and_markdown(evaluated: tuple[WorkDir, dict, dict]) -> None:
    work, _, result = evaluated
    for key in ("gps", "footprints", "cam"):
        assert {"precision", "recall", "iou", "f1"} <= set(result[key])
    assert "points" in result["gps"] and "area_km2" in result["cam"]
    assert {"grid", "settings", "reference"} <= set(result)
    assert set(result["cam"]["votes"]) == {"2", "3"}
    md = work.evaluation_md.read_text()
    # The synthetic detections carry no detector method: an imported detections file.
    assert "| (c) SfM + detections |" in md and "Precision grid: SfM + detections" in md
    assert (work.figures_dir / "closeup.png").stat().st_size > 1000
    report = json.loads(work.report_json.read_text())
    assert report["evaluation"]["cam_precision"] == result["cam"]["precision"]


@pytest.mark.parametrize(
    ("method", "label", "short"),
    [("segment", "SfM + segment", "segment"), ("cam", "SfM + CAM", "CAM")],
)
def test_estimate_c_is_named_after_the_detector(
    tmp_path: Path, method: str, label: str, short: str
) -> None:
    """evaluation.md and the GPKG name estimate (c) after detections.json's model.method;
    evaluation.json keeps the key ``cam`` (file contract)."""
    work = WorkDir(tmp_path / "out")
    write_synthetic_run(work, _photos(), model={"name": "m", "method": method, "threshold": 0.5})
    ref = tmp_path / "ref.geojson"
    write_geojson(ref, [feature(frame().geometry_to_wgs84(_reference_local()), {})])
    settings = Settings(evaluate=EvaluateSettings(grid_area_km2=[1.0], grid_aspect=[2.0]))
    pipeline.stage_localize(work, settings)
    pipeline.stage_evaluate(work, settings, ref)
    md = work.evaluation_md.read_text()
    assert f"| (c) {label} |" in md and f"## Precision grid: {label}" in md
    assert f"| 2 | {short} |" in md and f"Paper's order ({short} > footprints > GPS" in md
    other = {"SfM + CAM", "SfM + segment", "SfM + detections"} - {label}
    assert not any(o in md for o in other)
    result = json.loads(work.evaluation_json.read_text())
    assert {"gps", "footprints", "cam"} <= set(result)
    con = sqlite3.connect(work.gpkg)
    try:
        descriptions = dict(con.execute("SELECT table_name, description FROM gpkg_contents"))
    finally:
        con.close()
    assert descriptions["damage"].startswith(f"Estimate (c) {label}: ")
    assert descriptions["damage_votes_ge_2"].startswith(f"Estimate (c) {label}: the ground")


def test_grid_readmits_filtered_photos(evaluated: tuple[WorkDir, dict, dict]) -> None:
    _, _, result = evaluated
    grid = result["grid"]
    assert grid["max_area_km2"] == [1.0, 5.0] and grid["max_aspect"] == [2.0, 4.0]
    cells = {(c["max_area_km2"], c["max_aspect"]): c for c in grid["cells"]}
    # Area limit 1 km2: D is out, same photos as the run.
    assert cells[(1.0, 2.0)]["photos"] == 3
    assert cells[(1.0, 2.0)]["cam"]["precision"] == pytest.approx(
        result["cam"]["precision"], abs=1e-5
    )
    # Area limit 5 km2: D (0.1875 km2 of CAM, x 0..500 m, 60% inside R) joins.
    assert cells[(5.0, 2.0)]["photos"] == 4
    expected = (0.09375 + 0.6 * 0.1875) / (0.28125 + 0.1875)
    assert cells[(5.0, 2.0)]["cam"]["precision"] == pytest.approx(expected, abs=1e-4)
    assert grid["precision"]["cam"][0][1] == cells[(5.0, 2.0)]["cam"]["precision"]


def test_reference_in_another_crs_with_invalid_and_empty_records(
    tmp_path: Path, evaluated: tuple[WorkDir, dict, dict]
) -> None:
    work, _, result = evaluated
    # The same reference as a Shapefile in NAD83 / Louisiana South (US feet), split into a
    # self-intersecting "bow-tie" ring, plus an empty record.
    ref_ftus = transform_geometry(_reference_local(), "EPSG:32615", "EPSG:3452")
    c = ref_ftus.centroid
    # Invalid (the ring crosses itself) and inside the reference, so repairing it keeps
    # the answer; dropping it as invalid would too, hence the `repaired` count check.
    bowtie = Polygon(
        [
            (c.x - 300, c.y - 300),
            (c.x + 300, c.y + 300),
            (c.x + 300, c.y - 300),
            (c.x - 300, c.y + 300),
        ]
    )
    geoms = [shapely.to_wkb(ref_ftus), shapely.to_wkb(bowtie), None]
    shp = tmp_path / "ref.shp"
    pyogrio.raw.write(
        str(shp),
        np.array(geoms, dtype=object),
        [np.array([1, 2, 3], dtype=np.int32)],
        ["id"],
        driver="ESRI Shapefile",
        geometry_type="Polygon",
        crs="EPSG:3452",
    )
    evaluate(work, shp, None, EvaluateSettings(grid_area_km2=[1.0], grid_aspect=[2.0]))
    again = json.loads(work.evaluation_json.read_text())
    assert again["reference"]["empty_records"] == 1 and again["reference"]["repaired"] == 1
    assert again["reference"]["crs"] == "EPSG:3452"
    # Lines projected between CRSs bend slightly: the answer agrees to 0.1%.
    assert again["cam"]["precision"] == pytest.approx(result["cam"]["precision"], abs=1e-3)
    assert again["footprints"]["precision"] == pytest.approx(
        result["footprints"]["precision"], abs=1e-3
    )


def test_no_overlap_and_bad_references(
    tmp_path: Path, evaluated: tuple[WorkDir, dict, dict]
) -> None:
    work, _, _ = evaluated
    far = tmp_path / "far.geojson"
    write_geojson(far, [feature(box(10.0, 50.0, 10.1, 50.1), {})])  # Germany
    evaluate(work, far, None, EvaluateSettings(grid_area_km2=[1.0], grid_aspect=[2.0]))
    result = json.loads(work.evaluation_json.read_text())
    assert result["cam"]["precision"] == 0.0 and result["cam"]["recall"] is None
    assert "does not overlap" in result["cam"]["reason"]
    with pytest.raises(InputError, match="not found"):
        evaluate(work, tmp_path / "missing.shp", None, EvaluateSettings())
    empty = tmp_path / "empty.geojson"
    write_geojson(empty, [{"type": "Feature", "geometry": None, "properties": {}}])
    with pytest.raises(InputError, match="only empty records"):
        evaluate(work, empty, None, EvaluateSettings())
    garbage = tmp_path / "garbage.geojson"
    garbage.write_text("not a vector file")
    with pytest.raises(InputError, match="cannot read reference"):
        evaluate(work, garbage, None, EvaluateSettings())


def test_metric_helpers() -> None:
    est, ref = box(0, 0, 10, 10), box(5, 0, 15, 10)
    m = area_metrics(est, ref, boundary=box(0, 0, 7.5, 10), seen=box(0, 0, 20, 10))
    assert m["precision"] == pytest.approx(2.5 / 7.5)
    assert m["recall"] == pytest.approx(1.0)
    p = point_metrics(
        [shapely.Point(1, 1), shapely.Point(9, 9)], [shapely.Point(6, 6)], box(5, 5, 10, 10), None
    )
    assert (p["precision"], p["recall"], p["iou"]) == (0.5, 0.5, pytest.approx(1 / 3))


# -- the real EBR 2016 flood extent --------------------------------------------------------------

#: Centres (lon, lat) found with the WGS84 copy of the layer: a 1.8 km square around the
#: first is entirely flooded, one around the second is inside the parish and entirely dry.
FLOODED = (-91.07987985, 30.67829282)
DRY = (-91.25875847, 30.55592937)


def _photo_at(name: str, lonlat: tuple[float, float], **kw: object) -> SynthPhoto:
    """A 1000 x 750 m nadir photo (1 m/px) centred on ``lonlat``."""
    cx, cy = (float(v) for v in frame().to_local(*lonlat))
    x0, y0 = origin()
    return SynthPhoto(name, offset=(cx - x0 - 500.0, cy - y0 + 375.0), scale=1.0, **kw)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def ebr_result(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """One evaluation against the real shapefile (about 98,000 vertices: loaded once)."""
    if not (EBR / "shapefile").is_dir():
        pytest.skip(f"real data not available ({EBR} is absent)")
    work = WorkDir(tmp_path_factory.mktemp("ebr") / "out")
    photos = [
        _photo_at("flooded.jpg", FLOODED, polygons=[box(0, 0, WIDTH, 750)]),
        _photo_at("dry.jpg", DRY, polygons=[box(0, 0, 500, 750)]),
        _photo_at(
            "flooded_missed.jpg", FLOODED, status="not_registered", is_damage=False, probability=0.3
        ),
    ]
    write_synthetic_run(work, photos)
    localize(work, LocalizeSettings())
    evaluate(
        work,
        EBR / "shapefile",
        EBR / "parish_boundary.geojson",
        EvaluateSettings(grid_area_km2=[1.0], grid_aspect=[2.0]),
    )
    return json.loads(work.evaluation_json.read_text())


@pytest.mark.real_data
def test_ebr_known_overlap(ebr_result: dict) -> None:
    r = ebr_result
    assert r["reference"]["crs"] == "EPSG:3452"
    assert r["reference"]["features"] == 60 and r["reference"]["empty_records"] == 9
    assert r["reference"]["repaired"] >= 1
    assert r["reference"]["area_km2"] == pytest.approx(583, rel=0.01)
    # Flooded photo: 0.75 km2 all in the reference; dry photo: 0.375 km2 of CAM, none.
    assert r["cam"]["precision"] == pytest.approx(0.75 / 1.125, abs=1e-3)
    assert r["footprints"]["precision"] == pytest.approx(0.5, abs=1e-3)
    assert r["gps"]["precision"] == pytest.approx(0.5)
    assert r["gps"]["recall"] == pytest.approx(0.5)  # the missed photo sits in the flood
    assert r["cam"]["recall"] == pytest.approx(1.0, abs=1e-3)
    assert r["cam"]["iou"] == pytest.approx(0.75 / 1.125, abs=1e-3)
    assert r["boundary"]["area_km2"] == pytest.approx(1246, rel=0.01)


def test_relocalize_removes_the_stale_evaluation(evaluated: tuple[WorkDir, dict, dict]) -> None:
    # Runs last in this module: it changes the shared run.
    work, _, _ = evaluated
    assert work.evaluation_json.exists()
    pipeline.stage_localize(work, Settings(localize=LocalizeSettings(clip_to_footprint=False)))
    assert not work.evaluation_json.exists() and not work.evaluation_md.exists()
    assert "evaluation" not in json.loads(work.report_json.read_text())
