"""Stage runner: skip finished stages, redo crashed ones, redo what changed settings affect."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from damagemap import pipeline
from damagemap.config import Settings
from damagemap.errors import InputError
from damagemap.pipeline import run_stage
from damagemap.workdir import WorkDir
from helpers import make_photo


class Recorder:
    """Stage functions that count their runs; ``crash_at`` makes one raise half way."""

    def __init__(self, work: WorkDir) -> None:
        self.work = work
        self.calls: list[str] = []
        self.crash_at: str | None = None

    def stage(self, name: str) -> Callable[[], dict[str, Any]]:
        def func() -> dict[str, Any]:
            self.calls.append(name)
            self.work.write_json(self.work.root / f"{name}.partial.json", {"started": True})
            if self.crash_at == name:
                raise RuntimeError(f"{name} crashed half way")
            self.work.write_json(self.work.root / f"{name}.json", {"done": True})
            return {"stage": name}

        return func

    def run(self, keys: dict[str, Any]) -> list[bool]:
        """Run the four stages in order with the given own keys; returns ``skipped`` flags."""
        return [
            run_stage(self.work, name, keys[name], self.stage(name)).skipped
            for name in ("ingest", "detect", "georeference", "localize")
        ]


KEYS = {"ingest": {"a": 1}, "detect": {"b": 1}, "georeference": {"c": 1}, "localize": {"d": 1}}


def test_finished_stages_are_skipped(work: WorkDir) -> None:
    rec = Recorder(work)
    assert rec.run(KEYS) == [False, False, False, False]
    assert rec.run(KEYS) == [True, True, True, True]
    assert rec.calls == ["ingest", "detect", "georeference", "localize"]
    marker = work.marker("detect")
    assert (
        marker is not None
        and marker["summary"]["stage"] == "detect"
        and "seconds" in marker["summary"]
    )


def test_crash_half_way_is_redone(work: WorkDir) -> None:
    rec = Recorder(work)
    rec.crash_at = "georeference"
    with pytest.raises(RuntimeError, match="half way"):
        rec.run(KEYS)
    assert work.marker("georeference") is None and work.marker("detect") is not None
    rec.crash_at = None
    rec.calls.clear()
    assert rec.run(KEYS) == [True, True, False, False]
    assert rec.calls == ["georeference", "localize"]


def test_changed_settings_redo_the_stage_and_those_after(work: WorkDir) -> None:
    rec = Recorder(work)
    rec.run(KEYS)
    rec.calls.clear()
    changed = {**KEYS, "georeference": {"c": 2}}
    # detect does not depend on georeference; localize does (through its key).
    assert rec.run(changed) == [True, True, False, False]
    assert rec.calls == ["georeference", "localize"]
    rec.calls.clear()
    changed_ingest = {**changed, "ingest": {"a": 2}}
    assert rec.run(changed_ingest) == [False, False, False, False]


def test_force_redoes_a_finished_stage(work: WorkDir) -> None:
    rec = Recorder(work)
    rec.run(KEYS)
    rec.calls.clear()
    result = run_stage(work, "detect", KEYS["detect"], rec.stage("detect"), force=True)
    assert not result.skipped
    assert work.marker("localize") is None  # downstream of detect is stale now
    assert work.marker("georeference") is not None


def test_stage_ingest_records_inputs_and_reacts_to_settings(
    tmp_path: Path, photo_dir: Path, work: WorkDir
) -> None:
    settings = Settings()
    first = pipeline.stage_ingest(work, photo_dir, settings)
    assert not first.skipped and first.summary["ok"] == 3
    assert pipeline.recorded_images_dir(work) == photo_dir.resolve()
    assert Settings.load(work.config_toml) == settings
    assert pipeline.stage_ingest(work, photo_dir, settings).skipped
    changed = Settings.load(None, {"ingest.skip_duplicates": False})
    assert not pipeline.stage_ingest(work, photo_dir, changed).skipped
    assert not pipeline.stage_ingest(work, photo_dir, changed, force=True).skipped


def test_stage_ingest_refuses_a_new_output_inside_the_photo_folder(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", 1.0, 1.0, seed=1)
    work = WorkDir(folder / "out")
    with pytest.raises(InputError, match="inside the photo folder"):
        pipeline.stage_ingest(work, folder, Settings())
    assert list(work.root.iterdir()) == []


def test_stage_ingest_resumes_an_old_run_inside_the_photo_folder(tmp_path: Path) -> None:
    """Older versions allowed OUT inside the photos: such a run still resumes (ingest leaves
    it out of its scan), new ones are refused."""
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", 1.0, 1.0, seed=1)
    work = WorkDir(folder / "out")
    work.stages_dir.mkdir()  # what an older damagemap left there
    assert not pipeline.stage_ingest(work, folder, Settings()).skipped
    make_photo(work.cam_dir / "a.jpg.jpg", 1.0, 1.0, seed=2)  # a later stage's overlay
    again = pipeline.stage_ingest(work, folder, Settings())
    assert again.skipped and again.summary["photos"] == 1


def test_stage_ingest_missing_folder(tmp_path: Path, work: WorkDir) -> None:
    with pytest.raises(InputError, match="photo folder not found"):
        pipeline.stage_ingest(work, tmp_path / "missing", Settings())
    with pytest.raises(InputError, match="no recorded photo folder"):
        pipeline.recorded_images_dir(WorkDir(tmp_path / "fresh"))


def test_stage_ingest_keeps_the_recorded_ladi_metadata(tmp_path: Path, work: WorkDir) -> None:
    """A later command without --ladi-metadata must not re-ingest without the CSV."""
    folder = tmp_path / "images"
    make_photo(folder / "cap_1.jpg", seed=1)
    csv_path = tmp_path / "meta.csv"
    csv_path.write_text("url,gps_lat,gps_lon\nhttps://x/cap_1.jpg,30.5,-91.1\n")
    first = pipeline.stage_ingest(work, folder, Settings(), csv_path)
    assert first.summary["ok"] == 1
    again = pipeline.stage_ingest(work, folder, Settings())  # e.g. from `damagemap georeference`
    assert again.skipped and again.summary["ok"] == 1
    csv_path.unlink()
    with pytest.raises(InputError, match="is gone"):
        pipeline.stage_ingest(work, folder, Settings())
