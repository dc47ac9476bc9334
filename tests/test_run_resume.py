"""`damagemap run --detections` end to end, and resuming after an interruption.

Structure from motion is replaced ONLY here, by ``nadir_georeference`` (monkeypatched in
for ``damagemap.georeference.georeference``): it writes footprints.geojson for nadir
cameras centred on each photo's GPS point, so the test needs no real SfM. Everything else
(ingest, detection import, localize, evaluate, report) is the production code.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
import shapely
from click.testing import CliRunner
from shapely.geometry import box

from conftest import BATON_ROUGE
from damagemap import pipeline
from damagemap.cli import cli
from damagemap.config import GeoreferenceSettings, Settings
from damagemap.geo import LocalFrame, feature, write_geojson
from damagemap.gis import read_vector
from damagemap.ingest import usable_photos
from damagemap.workdir import WorkDir
from helpers import make_photo

TESTS = Path(__file__).resolve().parent
SRC = TESTS.parent / "src"
SIZE = (64, 48)
METRES_PER_PX = 5.0  # 320 x 240 m footprints


def nadir_georeference(
    work: WorkDir, images_dir: Path, settings: GeoreferenceSettings
) -> dict[str, Any]:
    """Test double for SfM: a nadir camera over each photo's GPS point."""
    photos = usable_photos(work)
    frame = LocalFrame.for_points([p.lon for p in photos], [p.lat for p in photos])  # type: ignore[misc]
    feats = []
    for p in photos:
        cx, cy = (float(v) for v in frame.to_local(p.lon, p.lat))
        w, h = SIZE
        hom = [
            [METRES_PER_PX, 0.0, cx - METRES_PER_PX * w / 2],
            [0.0, -METRES_PER_PX, cy + METRES_PER_PX * h / 2],
            [0.0, 0.0, 1.0],
        ]
        fp = box(
            cx - METRES_PER_PX * w / 2,
            cy - METRES_PER_PX * h / 2,
            cx + METRES_PER_PX * w / 2,
            cy + METRES_PER_PX * h / 2,
        )
        props = {
            "image": p.image,
            "status": "used",
            "inlier_ratio": 0.9,
            "n_correspondences": 50,
            "area_km2": fp.area / 1e6,
            "aspect_ratio": w / h,
            "reprojection_error_px": 0.5,
            "homography": hom,
            "crs": frame.crs_name,
        }
        feats.append(feature(frame.geometry_to_wgs84(fp), props))
    write_geojson(work.footprints_geojson, feats)
    return {"used": len(feats)}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three GPS-tagged photos, a detections.json for them and a reference extent."""
    root = tmp_path_factory.mktemp("inputs")
    photo_dir = root / "images"
    for i, (lat, lon, alt) in enumerate(BATON_ROUGE):
        make_photo(
            photo_dir / f"IMG_{i:04d}.jpg",
            lat,
            lon,
            alt,
            time=f"2016:08:15 12:00:0{i}",
            seed=i,
            size=SIZE,
        )
    names = sorted(p.name for p in photo_dir.iterdir())
    entries = []
    for i, name in enumerate(names):
        polys = (
            [{"exterior": [[0, 0], [32, 0], [32, 48], [0, 48], [0, 0]], "holes": []}]
            if i < 2
            else []
        )
        entries.append(
            {
                "image": name,
                "probability": 0.9 if i < 2 else 0.1,
                "is_damage": i < 2,
                "width": SIZE[0],
                "height": SIZE[1],
                "polygons": polys,
            }
        )
    det = root / "annotator.json"
    det.write_text(json.dumps({"model": {"name": "human annotator"}, "images": entries}))
    ref = root / "flood.geojson"
    write_geojson(ref, [feature(box(-91.19, 30.44, -91.1868, 30.46), {"name": "flood"})])
    return {"images": photo_dir, "detections": det, "reference": ref}


@pytest.fixture(scope="module")
def clean_snapshot(
    inputs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """The outputs of one uninterrupted run (what every resumed run must reproduce)."""
    import damagemap.georeference

    with pytest.MonkeyPatch.context() as m:
        m.setattr(damagemap.georeference, "georeference", nadir_georeference)
        out = tmp_path_factory.mktemp("clean") / "out"
        _run(out, inputs)
        return _snapshot(out)


def _run(out: Path, inputs: dict[str, Path]) -> list[pipeline.StageResult]:
    settings = Settings.load(overrides={"localize.formats": ["gdb", "gpkg"]})
    run = pipeline.RunInputs(
        inputs["images"], detections=inputs["detections"], reference=inputs["reference"]
    )
    return pipeline.run_all(WorkDir(out), run, settings)


def _snapshot(out: Path) -> dict[str, Any]:
    """Everything a user reads, minus wall-clock timings (and the GPKG's internal timestamps)."""
    work = WorkDir(out)
    snap: dict[str, Any] = {}
    for path in (
        work.images_geojson,
        work.footprints_geojson,
        work.damage_geojson,
        work.damage_footprints_geojson,
        work.damage_points_geojson,
        work.evaluation_md,
    ):
        snap[path.name] = path.read_text()
    detections = json.loads(work.detections_json.read_text())
    snap["detections"] = detections["images"]
    evaluation = json.loads(work.evaluation_json.read_text())
    snap["evaluation"] = evaluation
    report = json.loads(work.report_json.read_text())
    report.pop("timings_s")
    report.get("localize", {}).pop("problems", None)
    snap["report"] = report
    import pyogrio

    for name, _ in pyogrio.list_layers(work.gpkg):
        data = read_vector(work.gpkg, layer=str(name))
        # NaN (GDAL's null for numbers) != NaN: compare nulls as None.
        columns = {
            k: [None if isinstance(v, float) and math.isnan(v) else v for v in col]
            for k, col in data.columns.items()
        }
        snap[f"gpkg:{name}"] = (
            [
                None if g is None else shapely.to_wkt(g, rounding_precision=3)
                for g in data.geometries
            ],
            columns,
        )
    assert work.map_html.exists()
    return snap


@pytest.fixture
def patched_georeference(monkeypatch: pytest.MonkeyPatch) -> None:
    import damagemap.georeference

    monkeypatch.setattr(damagemap.georeference, "georeference", nadir_georeference)


def _half_georeference(
    work: WorkDir, images_dir: Path, settings: GeoreferenceSettings
) -> dict[str, Any]:
    nadir_georeference(work, images_dir, settings)  # footprints written ...
    raise RuntimeError("SfM crashed")  # ... but the stage never finished


def _crash(*args: Any, **kwargs: Any) -> None:
    raise KeyboardInterrupt  # as if the user pressed Ctrl-C at this point


#: (stage that fails, module attribute replaced, replacement, exception)
FAILURES = {
    "georeference": ("damagemap.georeference", "georeference", _half_georeference, RuntimeError),
    "localize": (
        "damagemap.localize",
        "write_layers",
        _crash,
        KeyboardInterrupt,
    ),  # writing the GPKG
}


@pytest.mark.parametrize("stage", list(FAILURES))
@pytest.mark.usefixtures("patched_georeference")
def test_stage_that_fails_then_resumes(
    stage: str,
    tmp_path: Path,
    inputs: dict[str, Path],
    clean_snapshot: dict[str, Any],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import importlib

    module, attr, replacement, exc = FAILURES[stage]
    out = tmp_path / "interrupted"
    with monkeypatch.context() as m:
        m.setattr(importlib.import_module(module), attr, replacement)
        with pytest.raises(exc):
            _run(out, inputs)
    work = WorkDir(out)
    assert work.marker("detect") and not work.marker(stage)
    if stage == "localize":
        assert not work.gpkg.exists()  # never half-written
    results = {r.stage: r for r in _run(out, inputs)}
    assert results["ingest"].skipped and results["detect"].skipped
    assert not results[stage].skipped
    assert results["georeference"].skipped == (stage != "georeference")
    assert _snapshot(out) == clean_snapshot
    if stage == "localize":
        # A third run does nothing and changes nothing.
        again = {r.stage: r for r in _run(out, inputs)}
        assert all(r.skipped for r in again.values())
        assert _snapshot(out) == clean_snapshot


SCRIPT = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    sys.path[:0] = [{src!r}, {tests!r}]
    import damagemap.georeference, damagemap.gis
    from test_run_resume import nadir_georeference
    damagemap.georeference.georeference = nadir_georeference
    real_write_all = damagemap.gis._write_all

    def slow_write_all(tmp, layers, driver, crs):
        real_write_all(tmp, layers[:1], driver, crs)   # the GPKG is half written ...
        Path({ready!r}).write_text("ready")
        time.sleep(600)                                  # ... when the process is killed

    damagemap.gis._write_all = slow_write_all
    from damagemap.cli import main
    sys.argv = ["damagemap", "-q", "run", {images!r}, "--out", {out!r},
                "--detections", {det!r}, "--reference", {ref!r}]
    main()
    """
)


@pytest.mark.slow
@pytest.mark.usefixtures("patched_georeference")
def test_killed_process_resumes_to_identical_outputs(
    tmp_path: Path, inputs: dict[str, Path], clean_snapshot: dict[str, Any]
) -> None:
    out, ready = tmp_path / "killed", tmp_path / "ready"
    script = SCRIPT.format(
        src=str(SRC),
        tests=str(TESTS),
        ready=str(ready),
        images=str(inputs["images"]),
        out=str(out),
        det=str(inputs["detections"]),
        ref=str(inputs["reference"]),
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE
    )
    try:
        deadline = time.monotonic() + 120
        while not ready.exists():
            if proc.poll() is not None:
                pytest.fail(
                    f"run exited before the kill point: {proc.stderr.read().decode()[-2000:] if proc.stderr else ''}"
                )
            if time.monotonic() > deadline:
                pytest.fail("run never reached the kill point")
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
        if proc.stderr:
            proc.stderr.close()
    work = WorkDir(out)
    assert work.damage_geojson.exists() and not work.gpkg.exists() and not work.marker("localize")
    # Resume with the same command line, through the CLI this time.
    runner = CliRunner()
    res = runner.invoke(
        cli,
        [
            "-q",
            "run",
            str(inputs["images"]),
            "--out",
            str(out),
            "--detections",
            str(inputs["detections"]),
            "--reference",
            str(inputs["reference"]),
            "--format",
            "gdb",
        ],
    )
    assert res.exit_code == 0, res.output
    assert work.gdb.is_dir()
    assert _snapshot(out) == clean_snapshot
    assert not list(out.glob(".damagemap.*")), "the killed run's temporary GPKG was not cleaned up"

    # `damagemap evaluate` rescoring the finished run (no SfM, no detection).
    res = runner.invoke(cli, ["-q", "evaluate", str(out), "--reference", str(inputs["reference"])])
    assert res.exit_code == 0, res.output
    assert json.loads(work.evaluation_json.read_text()) == clean_snapshot["evaluation"]
    # A reference that is not a vector file: one clear line, exit 2, no traceback.
    bad = tmp_path / "bad.geojson"
    bad.write_text("{")
    res = runner.invoke(cli, ["evaluate", str(out), "--reference", str(bad)])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "cannot read reference" in res.output
