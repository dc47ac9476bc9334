"""`damagemap run` on Dask distributed (damagemap.cluster) gives the files of one process.

A simulated two-sortie flight of 16 photos is cut into two GPS tiles (tile thresholds lowered
through the settings), then run three ways: in one process (the reference), on a
``LocalCluster`` of 2 worker processes (each tile's SfM, then its georegistration, on the
workers), and on one whose worker is SIGKILLed in the middle of an SfM tile. Footprints, the
damage GeoJSON (features sorted), detections, masks and the evaluation numbers must be
identical. COLMAP and torch run with 1 thread (deterministic).
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from conftest import BATON_ROUGE
from damagemap import pipeline
from damagemap.cluster.plan import UnitCosts, detect_parts, project_plan
from damagemap.cluster.run import parse_cluster, run_on_cluster
from damagemap.config import Settings
from damagemap.errors import ConfigError
from damagemap.simulate import FlightSpec, simulate_flight
from damagemap.workdir import WorkDir
from helpers import SMALL_FLIGHT, invoke, make_photo

distributed = pytest.importorskip("dask.distributed")

OVERRIDES: dict[str, Any] = {
    "georeference.sift_max_image_size": 600,
    "georeference.num_threads": 1,
    "georeference.tile_min_photos": 10,
    "georeference.tile_size": 8,
    "georeference.tile_overlap": 0.5,
    "detect.num_threads": 1,
    # The shipped segmenter sees little flood in these renders: a low photo threshold makes
    # damage polygons (so the damage GeoJSON comparison is not vacuous).
    "detect.threshold": 0.01,
    "cluster.detect_task_photos": 8,
    "cluster.ingest_task_photos": 6,  # 16 photos: 3 ingest tasks
    "localize.formats": ["gpkg"],
    # Cells far smaller than the flight: localize's partition runs as several cell tasks
    # (and cell by cell in the single-process reference).
    "localize.cell_size_m": 250.0,
    "localize.cell_margin_m": 40.0,
}


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The simulated flight and the outputs of one single-process run of it."""
    root = tmp_path_factory.mktemp("cluster")
    sim = root / "sim"
    simulate_flight(sim, FlightSpec(**{**SMALL_FLIGHT, "images": 16, "sorties": 2}))  # type: ignore[arg-type]
    paths = {
        "images": sim / "images",
        "reference": sim / "truth" / "flood.geojson",
        "boundary": sim / "truth" / "boundary.geojson",
    }
    out = root / "single"
    results = pipeline.run_all(
        WorkDir(out),
        pipeline.RunInputs(
            paths["images"], reference=paths["reference"], boundary=paths["boundary"]
        ),
        Settings.load(overrides=OVERRIDES),
    )
    geo = next(r for r in results if r.stage == "georeference").summary
    assert geo["tiles"] == 2, geo  # the flight really is cut into two SfM units
    return {**paths, "root": root, "snapshot": snapshot(out)}


def _features(path: Path) -> list[str]:
    doc = json.loads(path.read_text(encoding="utf-8"))
    return sorted(json.dumps(f, sort_keys=True) for f in doc["features"])


def snapshot(out: Path) -> dict[str, Any]:
    """What must not differ between a single-process and a cluster run."""
    evaluation = json.loads((out / "evaluation.json").read_text(encoding="utf-8"))
    detections = json.loads((out / "detections.json").read_text(encoding="utf-8"))
    return {
        "images": (out / "images.geojson").read_bytes(),
        "footprints": _features(out / "footprints.geojson"),
        "damage": _features(out / "damage.geojson"),
        "damage_footprints": _features(out / "damage_footprints.geojson"),
        "damage_points": _features(out / "damage_points.geojson"),
        "detections": detections,
        "masks": {p.name: p.read_bytes() for p in sorted((out / "masks").glob("*.png"))},
        "evaluation": {k: evaluation[k] for k in ("gps", "footprints", "cam", "grid")},
    }


def assert_same(out: Path, reference: dict[str, Any]) -> None:
    got = snapshot(out)
    for key, value in reference.items():
        assert got[key] == value, f"{key} differs from the single-process run"
    # Not vacuous: the run georeferenced photos and found damage.
    assert len(reference["footprints"]) >= 12 and reference["damage"]


def _cluster(n: int = 2) -> Any:
    return distributed.LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        memory_limit="4GiB",
        dashboard_address=":0",
    )


def _run(
    client: Any, flight: dict[str, Any], out: Path, force: set[str] | None = None
) -> list[pipeline.StageResult]:
    run = pipeline.RunInputs(
        flight["images"],
        reference=flight["reference"],
        boundary=flight["boundary"],
        force=frozenset(force or ()),
    )
    return run_on_cluster(WorkDir(out), client, run, Settings.load(overrides=OVERRIDES))


def _registrations(out: Path) -> dict[str, int]:
    """Each tile's stored registration (``sfm/register-KEY/result.json``) and its mtime."""
    return {
        p.parent.name: p.stat().st_mtime_ns for p in (out / "sfm").glob("register-*/result.json")
    }


@pytest.mark.slow
def test_two_workers_give_the_single_process_files_and_resume(
    flight: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "out"
    with _cluster() as cluster, distributed.Client(cluster) as client:
        results = _run(client, flight, out)
        assert_same(out, flight["snapshot"])
        tasks = json.loads((out / "cluster.json").read_text(encoding="utf-8"))["tasks"]
        sfm = [t for t in tasks if t["kind"] == "sfm"]
        reg = [t for t in tasks if t["kind"] == "register"]
        det = [t for t in tasks if t["kind"] == "detect"]
        cells = [t for t in tasks if t["kind"] == "localize"]
        ingest = [t for t in tasks if t["kind"] == "ingest"]
        # The photos were read on the workers, in batches (images.geojson: the same bytes).
        assert sorted(t["photos"] for t in ingest) == [4, 6, 6]
        assert sorted(t["tile"] for t in sfm) == [0, 1]
        # Localize's partition ran cell by cell on the workers (2 estimates, > 1 cell each).
        assert len(cells) >= 4 and all(t["region_count"] >= 0 for t in cells)
        # Each tile's georegistration ran on a worker (after its SfM), stored under its key.
        assert sorted(t["tile"] for t in reg) == [0, 1]
        assert all(not t["cached"] and t["registered"] >= 6 for t in reg)
        stored = _registrations(out)
        assert sorted(stored) == sorted(f"register-{t['key']}" for t in reg)
        assert len(det) == 2 and sum(t["photos"] for t in det) == 16
        # By priority, the long SfM tiles start first (one per worker) and the short detect
        # parts fill in behind, so no long task is left for the end.
        assert max(t["started_at"] for t in sfm) <= min(t["started_at"] for t in det)
        assert all(t["ended_at"] >= t["started_at"] for t in tasks)
        # Both workers worked, each task's cost and peak memory is recorded.
        assert len({t["pid"] for t in tasks}) == 2
        assert all(t["peak_rss_mib"] > 50 and t["wall_s"] > 0 for t in tasks)
        # The model is loaded once per worker process, not per task.
        loads: dict[int, int] = {}
        for t in det:
            loads[t["pid"]] = loads.get(t["pid"], 0) + int(t["model_loaded"])
        assert set(loads.values()) == {1}
        summary = results[-1].summary
        assert results[-1].stage == "cluster" and summary["tasks"] == 9 + len(cells)
        assert summary["ingest_parts"] == 3
        assert summary["localize_cells"] == len(cells)
        assert summary["register_tiles"] == 2
        assert not any(r.skipped for r in results)
        # The driver's stage only merged the workers' registrations.
        geo = json.loads((out / "georeference.json").read_text(encoding="utf-8"))
        assert geo["timings"]["register"]["cached"] is True
        # Rerun: every stage up to date, no task submitted, the files unchanged.
        again = _run(client, flight, out)
        assert all(r.skipped for r in again if r.stage != "cluster")
        assert again[-1].summary["tasks"] == 0
        assert_same(out, flight["snapshot"])
        # The georeference stage forced: it reruns, but every tile's registration is reused
        # (nothing submitted, nothing rewritten) and its outputs are the same.
        forced = _run(client, flight, out, force={"georeference"})
        stages = {r.stage: r for r in forced}
        assert not stages["georeference"].skipped
        # Only localize's cells are submitted again (the stage after georeference reruns).
        counts = forced[-1].summary
        assert counts["sfm_tiles"] == counts["register_tiles"] == counts["detect_parts"] == 0
        assert _registrations(out) == stored
        assert_same(out, flight["snapshot"])


@pytest.mark.slow
def test_a_worker_killed_mid_tile_still_gives_the_same_files(
    flight: dict[str, Any], tmp_path: Path
) -> None:
    out = tmp_path / "out"
    with _cluster() as cluster, distributed.Client(cluster) as client:
        pids = client.run(os.getpid)
        errors: list[BaseException] = []

        def drive() -> None:
            try:
                _run(client, flight, out)
            except BaseException as exc:  # re-raised in the test thread below
                errors.append(exc)

        driver = threading.Thread(target=drive)
        driver.start()
        victim = None
        deadline = time.monotonic() + 120
        while victim is None and time.monotonic() < deadline and driver.is_alive():
            for address, keys in client.processing().items():
                if any(str(k).startswith("sfm_task") for k in keys):
                    victim = address
            time.sleep(0.2)
        assert victim is not None, "no SfM task started"
        time.sleep(1.0)  # into the tile's feature extraction
        os.kill(pids[victim], signal.SIGKILL)
        driver.join(timeout=600)
        assert not driver.is_alive()
        if errors:
            raise errors[0]
    assert_same(out, flight["snapshot"])
    tasks = json.loads((out / "cluster.json").read_text(encoding="utf-8"))["tasks"]
    # The killed worker's tile was finished by a live (or restarted) worker, and both tiles
    # were georegistered after it.
    assert len([t for t in tasks if t["kind"] == "sfm"]) == 2
    assert sorted(t["tile"] for t in tasks if t["kind"] == "register") == [0, 1]
    assert all(t["pid"] != pids[victim] for t in tasks if t["kind"] == "sfm")


#: Stand-ins for SLURM's commands (dask-jobqueue calls ``sbatch SCRIPT`` and ``scancel ID``):
#: a job script runs here, in the background, in a session of its own.
FAKE_SBATCH = """#!/usr/bin/env bash
set -eu
id=$(( $(find "$FAKE_SLURM" -name '*.pid' | wc -l) + 1001 ))
cp "${@: -1}" "$FAKE_SLURM/job-$id.sh"  # as sbatch does: the caller deletes its file
setsid bash "$FAKE_SLURM/job-$id.sh" > "$FAKE_SLURM/job-$id.log" 2>&1 < /dev/null &
echo $! > "$FAKE_SLURM/job-$id.pid"
echo "Submitted batch job $id"
"""
FAKE_SCANCEL = """#!/usr/bin/env bash
for id in "$@"; do kill -- -"$(cat "$FAKE_SLURM/job-$id.pid")" 2>/dev/null || true; done
"""


@pytest.mark.slow
def test_the_slurm_example_gives_the_single_process_files(
    flight: dict[str, Any], tmp_path: Path
) -> None:
    """docs/examples/run_slurm.py, the SLURM example of docs/cluster.md, as a user runs it,
    with ``sbatch`` and ``scancel`` replaced by stand-ins that run each worker job here: one
    job of 2 worker processes; the outputs equal the single-process run's."""
    pytest.importorskip("dask_jobqueue")
    import tomli_w

    bin_dir, jobs = tmp_path / "bin", tmp_path / "slurm"
    bin_dir.mkdir()
    jobs.mkdir()
    for name, text in (("sbatch", FAKE_SBATCH), ("scancel", FAKE_SCANCEL)):
        (bin_dir / name).write_text(text, encoding="utf-8")
        (bin_dir / name).chmod(0o755)
    config: dict[str, dict[str, Any]] = {}
    for key, value in OVERRIDES.items():
        section, _, field = key.partition(".")
        config.setdefault(section, {})[field] = value
    (tmp_path / "settings.toml").write_text(tomli_w.dumps(config), encoding="utf-8")
    out = tmp_path / "out"
    env = {
        **os.environ,
        "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}",
        "FAKE_SLURM": str(jobs),
        "TMPDIR": str(tmp_path),
    }
    example = Path(__file__).resolve().parents[1] / "docs" / "examples" / "run_slurm.py"
    command = [
        sys.executable, str(example), str(flight["images"]), str(out),
        "--jobs", "1", "--cores", "2", "--memory", "8GiB", "--dashboard-address", ":0",
        "--wait-timeout", "120", "--config", str(tmp_path / "settings.toml"),
        "--", "--reference", str(flight["reference"]), "--boundary", str(flight["boundary"]),
    ]  # fmt: skip
    try:
        done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    finally:  # no worker job outlives the test, whatever happened
        for pid in jobs.glob("*.pid"):
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.killpg(int(pid.read_text()), signal.SIGKILL)
    logs = "".join(f.read_text(errors="replace")[-2000:] for f in jobs.glob("*.log"))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:] + logs
    assert len(list(jobs.glob("*.pid"))) == 1  # one worker job submitted
    assert_same(out, flight["snapshot"])
    doc = json.loads((out / "cluster.json").read_text(encoding="utf-8"))
    kinds = {t["kind"] for t in doc["tasks"]}
    assert doc["workers"] >= 1 and kinds == {"ingest", "sfm", "register", "detect", "localize"}


@pytest.mark.slow
def test_cli_run_on_a_local_cluster(tmp_path: Path) -> None:
    photos = tmp_path / "photos"
    for i, (lat, lon, alt) in enumerate(BATON_ROUGE):
        make_photo(photos / f"IMG_{i:04d}.jpg", lat, lon, alt, seed=i, size=(128, 96))
    out = tmp_path / "out"
    args = ["--set", "cluster.dashboard_address=:0", "--set", "detect.num_threads=1"]
    result = invoke(*args, "run", photos, "--out", out, "--cluster", "local:1")
    assert result.exit_code == 0, result.output
    assert "cluster:" in result.output and "dashboard:" in result.output
    doc = json.loads((out / "cluster.json").read_text(encoding="utf-8"))
    assert doc["workers"] == 1
    assert sorted(t["kind"] for t in doc["tasks"]) == ["detect", "ingest", "register", "sfm"]
    detections = json.loads((out / "detections.json").read_text(encoding="utf-8"))
    assert [e["image"] for e in detections["images"]] == [f"IMG_{i:04d}.jpg" for i in range(3)]
    assert (out / "report.json").is_file() and (out / "map.html").is_file()
    # A rerun on one process finds every stage up to date (the same keys).
    again = invoke(*args, "run", photos, "--out", out)
    assert again.exit_code == 0, again.output
    assert "detect (cached)" in again.output and "georeference (cached)" in again.output


def test_parse_cluster() -> None:
    assert parse_cluster("local:3") == 3
    assert parse_cluster("local") >= 1
    for bad in ("local:0", "local:x", "slurm:4", "tcp://host:8786"):
        with pytest.raises(ConfigError):
            parse_cluster(bad)


def test_cli_refuses_bad_cluster_options(tmp_path: Path) -> None:
    photos = tmp_path / "photos"
    photos.mkdir()
    both = invoke(
        "run", photos, "--out", tmp_path / "o1", "--cluster", "local:1", "--scheduler", "x"
    )
    assert both.exit_code == 2 and "not both" in both.output
    bad = invoke("run", photos, "--out", tmp_path / "o2", "--cluster", "slurm")
    assert bad.exit_code == 2 and "local or local:N" in bad.output
    address = invoke("run", photos, "--out", tmp_path / "o3", "--scheduler", "notaurl")
    assert address.exit_code == 2 and "not a Dask scheduler address" in address.output
    assert "Traceback" not in address.output


def test_detect_parts_cut_only_between_inference_batches(tmp_path: Path) -> None:
    from damagemap.detect import detect_long_side, inference_groups
    from damagemap.geo import feature, write_geojson

    work = WorkDir(tmp_path / "out")
    sizes = [(600, 400)] * 5 + [(400, 600)] * 3 + [(1200, 800)] * 6
    write_geojson(
        work.images_geojson,
        [
            feature(None, {"image": f"P{i:02d}.jpg", "status": "ok", "width": w, "height": h})
            for i, (w, h) in enumerate(sizes)
        ],
    )
    settings = Settings.load(overrides={"detect.batch_size": 4, "cluster.detect_task_photos": 5})
    parts = detect_parts(work, settings)
    # One process's batches (600x400 and 1200x800 share an inference size): 4, 1, 3, 4, 2.
    from damagemap.classify.modelfile import load_meta
    from damagemap.detect import resolve_model_path

    meta = load_meta(resolve_model_path("default"))
    groups = inference_groups(sizes, detect_long_side(settings.detect, meta), 4)
    assert sum(groups) == 14 and len(groups) >= 4
    bounds = {sum(groups[:k]) for k in range(len(groups) + 1)}
    edges = [sum(len(p) for p in parts[:k]) for k in range(len(parts) + 1)]
    assert set(edges) <= bounds and edges[-1] == 14
    assert [n for p in parts for n in p] == [f"P{i:02d}.jpg" for i in range(14)]
    assert all(len(p) >= 5 for p in parts[:-1])


def test_project_plan_bounds() -> None:
    costs = UnitCosts(
        detect_s_per_photo=0.5,
        sfm_s_per_photo=2.0,
        driver_s_per_photo=0.05,
        task_bytes_per_photo=900,
        photo_bytes=4e6,
        detect_out_bytes_per_photo=2e5,
        sfm_out_bytes_per_photo=3e6,
        sfm_mib_base=400,
        sfm_mib_per_photo=6,
    )
    plan = project_plan(100_000, 64, costs)
    assert plan["projection"] is True
    assert plan["tasks"]["sfm_tiles"] == 556 and plan["tasks"]["detect_parts"] == 1563
    assert plan["parallel_s"] >= plan["lower_bound_s"] >= plan["sfm_tile"]["seconds"]
    assert plan["critical_path_s"] == pytest.approx(plan["parallel_s"] + 5000, abs=0.2)
    assert 0.9 < plan["utilisation"] <= 1.0
    one = project_plan(100_000, 1, costs)
    assert one["parallel_s"] == pytest.approx(one["work_s"], rel=1e-6)
    # The tiles' registrations: serial in the driver before, tasks on the workers now.
    costs.register_s_per_photo = 0.02
    before = project_plan(100_000, 64, costs, register_on_workers=False)
    now = project_plan(100_000, 64, costs)
    register_s = 556 * round(100_000 / 556 * 1.25) * 0.02
    assert before["driver_s"] == pytest.approx(5000 + register_s, abs=0.2)
    assert before["tasks"]["register_tiles"] == 0 and now["tasks"]["register_tiles"] == 556
    assert now["driver_s"] == pytest.approx(5000, abs=0.2)
    assert now["work_s"] == pytest.approx(plan["work_s"] + register_s, abs=0.5)
    assert now["critical_path_s"] < before["critical_path_s"]
    # Localize's cells: a second parallel phase on the workers, or serial in the driver.
    costs.localize_s_per_photo, costs.cells_per_photo = 0.1, 0.01
    serial = project_plan(100_000, 64, costs, cells_on_workers=False)
    cells = project_plan(100_000, 64, costs)
    assert cells["tasks"]["localize_cells"] == 1000 and serial["tasks"]["localize_cells"] == 0
    assert serial["driver_s"] == pytest.approx(5000 + 10_000, abs=0.2)
    assert cells["driver_s"] == pytest.approx(5000, abs=0.2)
    # 1000 cells of 10 s on 64 workers: 16 rounds.
    assert cells["cells_parallel_s"] == pytest.approx(160.0, abs=0.1)
    assert cells["critical_path_s"] == pytest.approx(cells["parallel_s"] + 160.0 + 5000, abs=0.3)
    # Ingest's parts: the first phase, 391 parts of 256 photos on 64 workers (7 rounds).
    costs.ingest_s_per_photo = 0.01
    read = project_plan(100_000, 64, costs)
    assert read["tasks"]["ingest_parts"] == 391
    assert read["ingest_parallel_s"] == pytest.approx(7 * 1000 / 391, abs=0.1)
    assert read["critical_path_s"] == pytest.approx(
        cells["critical_path_s"] + read["ingest_parallel_s"], abs=0.2
    )
