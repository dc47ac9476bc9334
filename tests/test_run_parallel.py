"""`damagemap run` with detect and georeference side by side (``run.parallel_stages``).

One small simulated flight (8 photos of 600 x 400 px), the shipped detector and real pycolmap
SfM, each on one thread so two runs give the same bytes. The overlap itself is proven
without timing anything: the two stages meet at a ``threading.Barrier`` that only two
concurrent stages can pass (run one after the other, the first would wait alone and fail).
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner, Result

import damagemap.detect
import damagemap.georeference
from damagemap import pipeline
from damagemap.cli import cli
from damagemap.errors import InputError
from damagemap.simulate import FlightSpec, simulate_flight
from damagemap.workdir import STAGES, WorkDir
from helpers import SMALL_FLIGHT

pytestmark = pytest.mark.slow

#: One thread each (bit-reproducible detect and SfM), small SIFT images.
SETTINGS = [
    "--set",
    "georeference.sift_max_image_size=600",
    "--set",
    "georeference.num_threads=1",
    "--set",
    "detect.num_threads=1",
]
#: Outputs that must be byte-identical between the two schedules. Left out: files with
#: times in them (stage markers' "finished", georeference.json / report.json timings, the
#: PDF's and GeoPackage's creation dates, the map that embeds the report) and config.toml,
#: which records run.parallel_stages itself.
COMPARED = (
    "images.geojson",
    "detections.json",
    "footprints.geojson",
    "damage.geojson",
    "damage_footprints.geojson",
    "damage_points.geojson",
    "masks",
    "cam",
)
WAIT_S = 300.0  # generous: a loaded CI machine; the barrier only fails when never reached


def _digests(out: Path) -> dict[str, str]:
    found: dict[str, str] = {}
    for name in COMPARED:
        path = out / name
        files = sorted(path.rglob("*")) if path.is_dir() else [path]
        for f in files:
            if f.is_file():
                found[f.relative_to(out).as_posix()] = hashlib.sha256(f.read_bytes()).hexdigest()
    return found


def _keys(out: Path) -> dict[str, str | None]:
    work = WorkDir(out, create=False)
    return {s: (work.marker(s) or {}).get("key") for s in STAGES}


def _run(images: Path, out: Path, parallel: str) -> Result:
    return CliRunner().invoke(
        cli,
        [
            *SETTINGS,
            "--set",
            f"run.parallel_stages={parallel}",
            "run",
            str(images),
            "--out",
            str(out),
        ],
    )


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    sim = tmp_path_factory.mktemp("sim")
    simulate_flight(sim, FlightSpec(**SMALL_FLIGHT))  # type: ignore[arg-type]
    return sim / "images"


@pytest.fixture(scope="module")
def sequential(flight: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sequential") / "out"
    result = _run(flight, out, "false")
    assert result.exit_code == 0, result.output
    assert "side by side" not in result.output
    return out


def _meet_first(monkeypatch: pytest.MonkeyPatch, barrier: threading.Barrier) -> list[str]:
    """Both stage functions wait for each other before doing anything; returns thread names."""
    names: list[str] = []
    for stage in ("detect", "georeference"):
        real = getattr(pipeline, f"stage_{stage}")

        def wrapped(*args: Any, _real: Callable[..., Any] = real, **kwargs: Any) -> Any:
            names.append(threading.current_thread().name)
            barrier.wait()
            return _real(*args, **kwargs)

        monkeypatch.setattr(pipeline, f"stage_{stage}", wrapped)
    return names


def test_side_by_side_gives_the_sequential_results(
    flight: Path, sequential: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    names = _meet_first(monkeypatch, threading.Barrier(2, timeout=WAIT_S))
    out = tmp_path / "out"
    result = _run(flight, out, "true")
    assert result.exit_code == 0, result.output
    assert "run: detect and georeference side by side" in result.stderr
    # Each in its own thread, neither in the main one.
    assert sorted(names) == ["damagemap-detect", "damagemap-georeference"]
    assert _keys(out) == _keys(sequential)
    ours, ref = _digests(out), _digests(sequential)
    assert "footprints.geojson" in ref and any(k.startswith("masks/") for k in ref)
    assert ours == ref
    # Sub-step timings are still recorded (report.json), like a sequential run's.
    assert (
        "georeference" in (WorkDir(out, create=False).read_json(out / "report.json"))["timings_s"]
    )


def _error_lines(result: Result) -> list[str]:
    return [line for line in result.output.splitlines() if line.startswith("damagemap: error:")]


@pytest.mark.parametrize("failing", ["detect", "georeference"])
def test_an_error_in_one_stage_keeps_the_other(
    flight: Path,
    sequential: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    failing: str,
) -> None:
    """The failing stage stops the run with one line; the other one finishes and is cached.

    The other stage starts its work only once the failure happened (so it is still running
    when the error arrives); run one after the other, it would wait in vain.
    """
    failed = threading.Event()

    def broken(*args: Any, **kwargs: Any) -> dict[str, Any]:
        failed.set()
        raise InputError(f"{failing} cannot go on: broken on purpose")

    other = "georeference" if failing == "detect" else "detect"
    module = {"detect": damagemap.detect, "georeference": damagemap.georeference}
    real_other = getattr(module[other], other)

    def after_the_failure(*args: Any, **kwargs: Any) -> Any:
        assert failed.wait(WAIT_S)
        return real_other(*args, **kwargs)

    monkeypatch.setattr(module[failing], failing, broken)
    monkeypatch.setattr(module[other], other, after_the_failure)
    out = tmp_path / "out"
    result = _run(flight, out, "true")
    assert result.exit_code == 2, result.output
    assert _error_lines(result) == [f"damagemap: error: {failing} cannot go on: broken on purpose"]
    assert "Traceback" not in result.output
    assert f"{other} goes on so that its results are kept" in result.stderr
    keys, ref_keys = _keys(out), _keys(sequential)
    # The other stage finished with the key a sequential run gives it; nothing after it ran.
    assert keys["ingest"] == ref_keys["ingest"] and keys[other] == ref_keys[other]
    assert keys[failing] is None and keys["localize"] is None and keys["report"] is None
    monkeypatch.undo()
    again = _run(flight, out, "true")
    assert again.exit_code == 0, again.output
    assert f"{other}: up to date, skipped" in again.stderr
    assert _keys(out) == ref_keys
    assert _digests(out) == _digests(sequential)


def test_stale_temporaries_swept_once_before_both_start(
    flight: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An interrupted run's temporary is removed before the stages start; a temporary one
    stage is writing is never removed by the other stage starting meanwhile."""
    out = tmp_path / "out"
    stale = out / ".footprints.abcd1234.tmp.geojson"
    real_ingest = pipeline.stage_ingest

    def ingest_then_a_stale_file(*args: Any, **kwargs: Any) -> Any:
        # As if ingest had been done by an earlier run that was killed in georeference.
        result = real_ingest(*args, **kwargs)
        stale.write_text("left by a killed run")
        return result

    monkeypatch.setattr(pipeline, "stage_ingest", ingest_then_a_stale_file)
    in_progress = threading.Event()
    detect_started = threading.Event()
    seen: dict[str, bool] = {}
    real_detect = pipeline.stage_detect
    real_georeference = damagemap.georeference.georeference

    def detect_after_the_temporary(*args: Any, **kwargs: Any) -> Any:
        assert in_progress.wait(WAIT_S)
        try:
            # Without the single sweep, this stage's run_stage would delete the file below.
            return real_detect(*args, **kwargs)
        finally:
            detect_started.set()

    def georeference_writing(work: WorkDir, *args: Any, **kwargs: Any) -> Any:
        fd, name = tempfile.mkstemp(prefix=".footprints.", suffix=".tmp.geojson", dir=work.root)
        os.close(fd)
        in_progress.set()
        assert detect_started.wait(WAIT_S)
        seen["kept"] = Path(name).exists()
        Path(name).unlink(missing_ok=True)
        return real_georeference(work, *args, **kwargs)

    monkeypatch.setattr(pipeline, "stage_detect", detect_after_the_temporary)
    monkeypatch.setattr(damagemap.georeference, "georeference", georeference_writing)
    result = _run(flight, out, "true")
    assert result.exit_code == 0, result.output
    assert not stale.exists()
    assert f"run: removed {stale}" in result.stderr
    assert seen == {"kept": True}


def test_auto_needs_two_idle_cores(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(pipeline.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    for load, expected in ((0.2, True), (0.6, False), (1.4, False)):
        monkeypatch.setattr(pipeline.os, "getloadavg", lambda load=load: (load, load, load))
        assert pipeline._parallel_stages("auto") is expected
    monkeypatch.setattr(pipeline.os, "getloadavg", lambda: (0.0, 0.0, 0.0))
    assert pipeline._parallel_stages("auto") is True
    monkeypatch.setattr(pipeline.os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert pipeline._parallel_stages("auto") is False
    assert pipeline._parallel_stages(True) is True and pipeline._parallel_stages(False) is False


def test_setting_checked() -> None:
    result = CliRunner().invoke(cli, ["--set", "run.parallel_stages=sometimes", "config"])
    assert result.exit_code == 2
    assert _error_lines(result) and "run.parallel_stages" in _error_lines(result)[0]
    shown = CliRunner().invoke(cli, ["config", "--section", "run"])
    assert shown.exit_code == 0 and 'parallel_stages = "auto"' in shown.output


def test_both_stages_failing_raise_the_first_in_order_and_warn_of_the_other(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """Whichever fails first in time, the error raised is the first stage's in the order
    given (the same line every time); the other one is a warning."""
    second_failed = threading.Event()

    def detect() -> pipeline.StageResult:
        assert second_failed.wait(WAIT_S)  # detect fails last
        raise InputError("detect broke")

    def georeference() -> pipeline.StageResult:
        second_failed.set()
        raise InputError("georeference broke")

    with (
        caplog.at_level("INFO", logger="damagemap"),
        pytest.raises(InputError, match="detect broke"),
    ):
        pipeline._run_side_by_side(
            WorkDir(tmp_path / "out"), [("detect", detect), ("georeference", georeference)], True
        )
    assert "run: georeference failed; detect goes on" in caplog.text
    assert "georeference also failed: georeference broke" in caplog.text
