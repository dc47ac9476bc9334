"""Run safety through the real CLI: one command per OUT (a lock), no output where it must not
go, one line instead of a traceback for disk and file problems, keys that see in-place edits,
and failures recorded instead of cached as results.

Each case asserts the exit code, the exact one-line message and that the inputs (and, where a
command is refused, OUT) are unchanged. Disk faults use real processes: a file size limit
(``RLIMIT_FSIZE``), a full and a read-only tmpfs (when mounting works), another user's
permissions (when running as root).
"""

from __future__ import annotations

import errno
import glob
import hashlib
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

import damagemap.workdir as workdir_mod
from damagemap import pipeline
from damagemap.config import Settings
from damagemap.errors import InputError, describe_os_error
from damagemap.evaluate import Extent, load_extent, reference_distance_check
from damagemap.geo import LocalFrame
from damagemap.gis import VectorData
from damagemap.localize import write_report_json
from damagemap.workdir import WorkDir, _tmp_beside, check_output_folder, folder_lock
from helpers import assert_one_line_error, error_lines, invoke, make_photo

DAMAGEMAP = Path(sys.executable).with_name("damagemap")
LAT, LON = 30.4515, -91.1871


# -- helpers --------------------------------------------------------------------------------


def digest(root: Path, lock: bool = True) -> dict[str, str]:
    """SHA-256 of every file under ``root`` (hidden ones too) by relative path; folders too.

    ``lock=False`` leaves out OUT/.lock, where each command that gets the lock writes its pid.
    """
    out = {}
    for p in sorted(root.rglob("*")):
        if not lock and p.name == ".lock":
            continue
        key = p.relative_to(root).as_posix()
        out[key] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "<dir>"
    return out


def temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp" in p.name]


def cli_env(**extra: str) -> dict[str, str]:
    # No .pyc writes: a file size limit or another user must only meet damagemap's own writes.
    return {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", **extra}


def run_cli(
    *args: str | Path, preexec: Callable[[], None] | None = None, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    if not DAMAGEMAP.is_file():
        pytest.skip(f"the damagemap console script is not installed ({DAMAGEMAP})")
    return subprocess.run(
        [str(DAMAGEMAP), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=preexec,
        env=env or cli_env(),
    )


def assert_process_one_line(proc: subprocess.CompletedProcess[str], fragment: str) -> str:
    assert proc.returncode == 2, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr, proc.stderr
    errors = error_lines(proc.stderr)
    assert len(errors) == 1, proc.stderr
    assert fragment in errors[0], errors[0]
    return errors[0]


@pytest.fixture
def photos(tmp_path: Path) -> Path:
    folder = tmp_path / "images"
    for i in range(2):
        make_photo(folder / f"IMG_{i}.jpg", LAT + 0.0003 * i, LON, 300.0, seed=i)
    return folder


# -- 1. one command per OUT -------------------------------------------------------------------

#: A real ``damagemap ingest`` that, once inside the stage (so holding OUT's lock), waits for
#: the test's go-ahead: the window in which a second command must be turned away.
HOLDER = r"""
import sys, time
from pathlib import Path
import damagemap.ingest as ingest_mod
from damagemap.cli import main

ready, go = Path(sys.argv[1]), Path(sys.argv[2])
real = ingest_mod.ingest

def waiting(*args, **kwargs):
    ready.write_text("inside ingest")
    deadline = time.monotonic() + 240
    while not go.exists():
        if time.monotonic() > deadline:
            raise SystemExit("the test never let go")
        time.sleep(0.05)
    return real(*args, **kwargs)

ingest_mod.ingest = waiting
sys.argv = ["damagemap", *sys.argv[3:]]
main()
"""


def test_a_second_command_on_a_busy_out_stops_in_one_line_and_deletes_nothing(
    tmp_path: Path, photos: Path
) -> None:
    out = tmp_path / "out"
    ready, go = tmp_path / "ready", tmp_path / "go"
    ref = tmp_path / "ref.geojson"
    ref.write_text('{"type": "FeatureCollection", "features": []}')
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            HOLDER,
            str(ready),
            str(go),
            "ingest",
            str(photos),
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=cli_env(),
    )
    try:
        deadline = time.monotonic() + 120
        while not ready.exists():
            assert holder.poll() is None, holder.communicate()
            assert time.monotonic() < deadline, "the first command never started its stage"
            time.sleep(0.05)
        # What the first command may be writing right now (its SfM cache, its outputs).
        in_progress = _tmp_beside(out / "images.geojson")
        in_progress.write_text("half written by the first command")
        cache_tmp = _tmp_beside(out / "sfm" / "cache-0123456789abcdef")
        cache_tmp.write_bytes(b"database in progress")
        before, photos_before = digest(out), digest(photos)
        expected = (
            f"damagemap: error: {out} is in use by another damagemap command (pid {holder.pid}); "
            "wait for it to finish or use another --out"
        )
        for args in (
            ["run", photos, "--out", out],
            ["ingest", photos, "--out", out, "--force", "ingest"],
            ["georeference", photos, "--out", out],
            ["evaluate", out, "--reference", ref],
        ):
            proc = run_cli(*args)
            assert assert_process_one_line(proc, "is in use") == expected
            assert digest(out) == before, args  # nothing deleted, nothing written
            assert digest(photos) == photos_before
    finally:
        go.touch()
        stdout, stderr = holder.communicate(timeout=240)
    assert holder.returncode == 0, stderr
    assert "ok: 2" in stdout
    # The lock is gone with its holder: the next command runs and sweeps the orphans.
    again = run_cli("ingest", photos, "--out", out, "--force", "ingest")
    assert again.returncode == 0, again.stderr
    assert not in_progress.exists() and not cache_tmp.exists()


def test_the_lock_is_reentrant_in_one_process_and_exclusive_across_processes(
    tmp_path: Path,
) -> None:
    work = WorkDir(tmp_path / "out")
    probe = (
        "import sys\n"
        "from damagemap.workdir import folder_lock\n"
        "from damagemap.errors import OutputInUseError\n"
        "try:\n"
        "    with folder_lock(sys.argv[1]):\n"
        "        print('locked')\n"
        "except OutputInUseError as exc:\n"
        "    print(exc)\n"
    )

    def other_process() -> str:
        proc = subprocess.run(
            [sys.executable, "-c", probe, str(work.root)], capture_output=True, text=True
        )
        assert proc.returncode == 0, proc.stderr
        return proc.stdout.strip()

    with work.locked():
        with work.locked():  # a stage inside a command that holds it already
            assert work.is_locked_here()
            assert work.remove_stale_temporaries() == []
        assert work.is_locked_here()
        assert other_process().endswith(
            f"(pid {os.getpid()}); wait for it to finish or use another --out"
        )
    assert not work.is_locked_here()
    assert other_process() == "locked"


def test_demo_follows_the_same_rules(tmp_path: Path) -> None:
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "thesis.tex").write_text("do not overwrite")
    before = digest(foreign)
    assert_one_line_error(
        invoke("demo", "--out", foreign), "is not empty and not a damagemap demo folder"
    )
    assert digest(foreign) == before
    busy = tmp_path / "demo-out"
    with folder_lock(busy):
        # Another process holds it (the in-process lock is re-entrant, so ask a subprocess).
        proc = run_cli("demo", "--out", busy)
    assert_process_one_line(
        proc, f"{busy} is in use by another damagemap command (pid {os.getpid()})"
    )
    assert sorted(p.name for p in busy.iterdir()) == [".lock"]


# -- 2. where outputs may go ------------------------------------------------------------------


@pytest.mark.parametrize(
    ("where", "fragment"),
    [
        ("photos", "is the photo folder"),
        ("inside", "is inside the photo folder"),
        ("above", "contains the photo folder"),
        ("floodnet", "is not empty and not a damagemap run (it holds masks, train-org-img)"),
        ("file", "is a file, not a folder"),
        ("below-file", "lies below the file"),
    ],
)
@pytest.mark.parametrize("command", ["run", "ingest", "detect", "georeference"])
def test_refused_output_folders_stay_untouched(
    tmp_path: Path, photos: Path, where: str, fragment: str, command: str
) -> None:
    floodnet = tmp_path / "FloodNet"
    (floodnet / "masks").mkdir(parents=True)
    (floodnet / "masks" / "6651_lab.png").write_bytes(b"their mask")
    (floodnet / "train-org-img").mkdir()
    notes = tmp_path / "notes.txt"
    notes.write_text("a file")
    out = {
        "photos": photos,
        "inside": photos / "out",
        "above": tmp_path,
        "floodnet": floodnet,
        "file": notes,
        "below-file": notes / "run",
    }[where]
    before = digest(tmp_path)
    line = assert_one_line_error(invoke(command, photos, "--out", out), fragment)
    assert str(out) in line
    assert digest(tmp_path) == before  # nothing written anywhere, the photos included


def test_empty_and_existing_runs_are_accepted(tmp_path: Path, photos: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / ".DS_Store").write_bytes(b"Finder litter")  # still counts as empty
    assert invoke("ingest", photos, "--out", empty).exit_code == 0
    again = invoke("ingest", photos, "--out", empty)  # now a damagemap run: resumes
    assert again.exit_code == 0 and "up to date" in again.stderr
    assert (empty / ".lock").is_file()  # the lock file stays (see folder_lock)


def test_evaluate_refuses_a_foreign_or_empty_folder(tmp_path: Path, photos: Path) -> None:
    ref = tmp_path / "ref.geojson"
    ref.write_text('{"type": "FeatureCollection", "features": []}')
    before = digest(photos)
    assert_one_line_error(invoke("evaluate", photos, "--reference", ref), "not a damagemap run")
    assert digest(photos) == before
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(invoke("evaluate", empty, "--reference", ref), "holds no finished run")
    assert list(empty.iterdir()) == []


# -- 3. disk and file problems: one line, previous files intact --------------------------------


def _file_size_limit(limit: int) -> Callable[[], None]:
    def apply() -> None:  # SIGXFSZ is left as is: damagemap's main() must ignore it itself
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def test_file_size_limit_gives_one_line_and_keeps_the_previous_outputs(
    tmp_path: Path, photos: Path
) -> None:
    out = tmp_path / "out"
    first = run_cli("ingest", photos, "--out", out)
    assert first.returncode == 0, first.stderr
    before, photos_before = digest(out, lock=False), digest(photos)
    proc = run_cli(
        "ingest", photos, "--out", out, "--force", "ingest", preexec=_file_size_limit(64)
    )
    line = assert_process_one_line(
        proc, "file too large for this file system or the file size limit"
    )
    assert line.startswith(f"damagemap: error: {out / 'config.toml'}: ")  # the file it was writing
    assert temporaries(out) == []
    assert digest(out, lock=False) == before and digest(photos) == photos_before
    assert run_cli("ingest", photos, "--out", out).returncode == 0


@pytest.fixture
def small_disk() -> Iterator[Path]:
    """A 1 MiB tmpfs (needs root and mount); skips when it cannot be mounted."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a small tmpfs needs root")
    mnt = Path(tempfile.mkdtemp(prefix="damagemap-disk-"))
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mnt)], capture_output=True
    )
    if proc.returncode != 0:
        mnt.rmdir()
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.decode(errors='replace').strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)
        shutil.rmtree(mnt, ignore_errors=True)


def _fill(disk: Path) -> Path:
    filler = disk / "filler.bin"
    with open(filler, "wb", buffering=0) as fh:
        try:
            while True:
                fh.write(b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


def test_full_disk_gives_one_line_and_the_rerun_resumes(small_disk: Path, photos: Path) -> None:
    out = small_disk / "out"
    assert run_cli("ingest", photos, "--out", out).returncode == 0
    filler = _fill(small_disk)
    before = digest(out, lock=False)
    proc = run_cli("ingest", photos, "--out", out, "--force", "ingest")
    assert_process_one_line(proc, "no space left on the device: free some space, then rerun")
    assert temporaries(out) == [] and digest(out, lock=False) == before
    filler.unlink()
    again = run_cli("ingest", photos, "--out", out)
    assert again.returncode == 0, again.stderr
    assert "ok: 2" in again.stdout


def test_read_only_disk_gives_one_line(small_disk: Path, photos: Path) -> None:
    out = small_disk / "out"
    assert run_cli("ingest", photos, "--out", out).returncode == 0
    before = digest(out)
    remount = subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], capture_output=True)
    if remount.returncode != 0:
        pytest.skip("cannot remount the tmpfs read-only")
    proc = run_cli("ingest", photos, "--out", out)
    line = assert_process_one_line(proc, "read-only file system: give an --out on a writable disk")
    assert str(out) in line
    assert digest(out) == before


@pytest.fixture
def unwritable(tmp_path: Path) -> Iterator[Path]:
    """An empty folder this process may not write into: mode 0555, and for root (whom modes do
    not stop) the immutable attribute; skips where neither works."""
    folder = tmp_path / "theirs"
    folder.mkdir()
    folder.chmod(0o555)
    immutable = False
    if os.geteuid() == 0:
        if shutil.which("chattr") is None:
            pytest.skip("root ignores folder modes and chattr is missing")
        immutable = (
            subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0
        )
        if not immutable:
            pytest.skip("root ignores folder modes and chattr +i does not work here")
    try:
        yield folder
    finally:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)], check=False)
        folder.chmod(0o755)


def test_permission_denied_gives_one_line(photos: Path, unwritable: Path) -> None:
    before = digest(photos)
    for out in (unwritable, unwritable / "run"):
        proc = run_cli("ingest", photos, "--out", out)
        line = assert_process_one_line(
            proc, "not permitted" if os.geteuid() == 0 else "permission denied"
        )
        assert str(unwritable) in line
    assert list(unwritable.iterdir()) == []
    assert digest(photos) == before


@pytest.mark.parametrize("failing", ["replace", "fsync"])
def test_failing_rename_or_fsync_keeps_the_previous_file(
    tmp_path: Path, photos: Path, monkeypatch: pytest.MonkeyPatch, failing: str
) -> None:
    out = tmp_path / "out"
    assert invoke("ingest", photos, "--out", out).exit_code == 0
    before = digest(out, lock=False)

    def no_space(*args: object, **kwargs: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(workdir_mod.os, failing, no_space)
    result = invoke("ingest", photos, "--out", out, "--force", "ingest")
    line = assert_one_line_error(result, "no space left on the device")
    assert f"{out / 'config.toml'}" in line
    monkeypatch.undo()
    assert temporaries(out) == [] and digest(out, lock=False) == before


def test_unactionable_os_errors_keep_their_traceback() -> None:
    assert describe_os_error(OSError(errno.ENOENT, "gone", "x")) is None
    wrapped = RuntimeError("GDAL failed")
    wrapped.__cause__ = OSError(errno.EDQUOT, "Disk quota exceeded", "/q/out.gpkg")
    assert (
        describe_os_error(wrapped)
        == "/q/out.gpkg: disk quota exceeded: free some space, then rerun the same command to resume"
    )
    assert "no space left" in (
        describe_os_error(RuntimeError("sqlite: database or disk is full")) or ""
    )


# -- 3b. damaged JSON and TOML: one line naming the file ---------------------------------------


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (b"\xff\xfe{not utf-8", "is not UTF-8 text (byte 0)"),
        (b'["a", "list"]', "must hold a JSON object, not list"),
        (b"{broken", "is not valid JSON"),
    ],
    ids=["not-utf8", "not-an-object", "not-json"],
)
def test_damaged_run_json_is_one_line_naming_it(
    tmp_path: Path, photos: Path, content: bytes, fragment: str
) -> None:
    out = tmp_path / "out"
    assert invoke("ingest", photos, "--out", out).exit_code == 0
    (out / "run.json").write_bytes(content)
    before = digest(out, lock=False)
    line = assert_one_line_error(invoke("ingest", photos, "--out", out), fragment)
    assert str(out / "run.json") in line
    assert digest(out, lock=False) == before


def test_damaged_stage_marker_means_not_done(
    tmp_path: Path, photos: Path, caplog: pytest.LogCaptureFixture
) -> None:
    out = tmp_path / "out"
    assert invoke("ingest", photos, "--out", out).exit_code == 0
    for content in (b"\xff\xfe\x00", b"[1, 2]"):
        (out / ".stages" / "ingest.json").write_bytes(content)
        again = invoke("ingest", photos, "--out", out)
        assert again.exit_code == 0, again.output
        assert "up to date" not in again.stderr and "ok: 2" in again.stdout
        assert json.loads((out / ".stages" / "ingest.json").read_text())["stage"] == "ingest"


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (b"[ingest]\nrecursive = \xff\n", "is not UTF-8 text"),
        (b"\x00\x01\x02", "invalid TOML in"),
    ],
    ids=["not-utf8", "binary"],
)
def test_damaged_config_toml_is_one_line_naming_it(
    tmp_path: Path, photos: Path, content: bytes | None, fragment: str
) -> None:
    config = tmp_path / "settings.toml"
    if content is None:
        config.mkdir()
    else:
        config.write_bytes(content)
    out = tmp_path / "out"
    line = assert_one_line_error(
        invoke("--config", config, "ingest", photos, "--out", out), fragment
    )
    assert str(config) in line
    assert not out.exists()


# -- 4. keys that see in-place edits ---------------------------------------------------------


def _shapefile(path: Path, x: float) -> None:
    import numpy as np
    import pyogrio
    import shapely
    from shapely.geometry import box

    for old in path.parent.glob(f"{glob.escape(path.stem)}.*"):
        old.unlink()
    pyogrio.raw.write(
        str(path),
        np.array([shapely.to_wkb(box(x, 30.4, x + 0.01, 30.41))], dtype=object),
        [np.array([1], dtype=np.int32)],
        ["id"],
        driver="ESRI Shapefile",
        geometry_type="Polygon",
        crs="EPSG:4326",
    )


def test_reference_with_glob_characters_is_re_evaluated_after_an_edit(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import damagemap.evaluate as evaluate_mod

    work = WorkDir(tmp_path / "out")
    work.mark_done("localize", "k")  # stands for a finished run
    calls: list[str] = []
    monkeypatch.setattr(evaluate_mod, "evaluate", lambda *a, **k: calls.append("x") or {})
    ref = tmp_path / "flood[2016].shp"
    _shapefile(ref, -91.19)
    (tmp_path / "flood2.shp").write_bytes(b"a file the unescaped glob 'flood[2016].*' matched")
    settings = Settings()
    assert not pipeline.stage_evaluate(work, settings, ref).skipped
    assert pipeline.stage_evaluate(work, settings, ref).skipped
    digest_names = [name for name, _ in pipeline.vector_digest(ref)]
    assert "flood[2016].prj" in digest_names and "flood2.shp" not in digest_names
    _shapefile(ref, -91.18)  # edited in place, same name
    assert not pipeline.stage_evaluate(work, settings, ref).skipped
    (tmp_path / "flood[2016].prj").write_text('GEOGCS["other"]')  # only the sidecar changes
    assert not pipeline.stage_evaluate(work, settings, ref).skipped
    assert len(calls) == 3


def test_editing_the_model_json_redoes_detect(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import damagemap.detect as detect_mod

    work = WorkDir(tmp_path / "out")
    model = tmp_path / "m.safetensors"
    model.write_bytes(b"weights")
    (tmp_path / "m.json").write_text(json.dumps({"threshold": 0.5}))
    calls: list[float] = []
    monkeypatch.setattr(detect_mod, "detect", lambda *a, **k: calls.append(1) or {})
    settings = Settings.load(None, {"detect.model": str(model)})
    assert not pipeline.stage_detect(work, tmp_path, settings).skipped
    assert pipeline.stage_detect(work, tmp_path, settings).skipped
    (tmp_path / "m.json").write_text(json.dumps({"threshold": 0.9}))  # weights unchanged
    assert not pipeline.stage_detect(work, tmp_path, settings).skipped
    assert len(calls) == 2


def test_editing_a_dem_world_file_redoes_georeference(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import damagemap.georeference as georeference_mod

    work = WorkDir(tmp_path / "out")
    dem = tmp_path / "dem[1].tif"
    dem.write_bytes(b"tiff bytes")
    (tmp_path / "dem[1].tfw").write_text("1\n0\n0\n-1\n0\n0\n")
    calls: list[int] = []
    monkeypatch.setattr(georeference_mod, "georeference", lambda *a, **k: calls.append(1) or {})
    settings = Settings.load(None, {"georeference.dem": str(dem)})
    assert not pipeline.stage_georeference(work, tmp_path, settings).skipped
    assert pipeline.stage_georeference(work, tmp_path, settings).skipped
    (tmp_path / "dem[1].tfw").write_text("2\n0\n0\n-2\n0\n0\n")
    assert not pipeline.stage_georeference(work, tmp_path, settings).skipped
    assert len(calls) == 2


# -- 5. failures recorded, not cached as results -----------------------------------------------


def _detections(entries: list[dict[str, object]]) -> dict[str, object]:
    return {"model": {"name": "manual"}, "images": entries}


def _entry(image: str, **overrides: object) -> dict[str, object]:
    return {
        "image": image,
        "probability": 0.9,
        "is_damage": True,
        "width": 64,
        "height": 48,
        "polygons": [{"exterior": [[2, 2], [40, 2], [40, 30]], "holes": []}],
        **overrides,
    }


def test_photos_missing_from_imported_detections_are_counted(
    tmp_path: Path, photos: Path, caplog: pytest.LogCaptureFixture
) -> None:
    work = WorkDir(tmp_path / "out")
    settings = Settings()
    pipeline.stage_ingest(work, photos, settings)
    det = tmp_path / "det.json"
    det.write_text(json.dumps(_detections([_entry("IMG_0.jpg")])))
    with caplog.at_level("WARNING", logger="damagemap"):
        result = pipeline.stage_detect(work, photos, settings, det)
    assert result.summary["missing"] == 1
    assert any(
        "1 missing count as not damaged (e.g. IMG_1.jpg)" in r.message for r in caplog.records
    )
    assert json.loads(work.detections_json.read_text())["missing_images"] == ["IMG_1.jpg"]
    counts = write_report_json(work)["counts"]["detect"]
    assert counts["detections_missing"] == 1
    assert counts["detections_missing_images"] == ["IMG_1.jpg"]
    assert counts["photos"] == 1


@pytest.mark.parametrize(
    ("entry", "fragment"),
    [
        (_entry("IMG_0.jpg", polygons={"exterior": []}), "IMG_0.jpg).polygons must be a list"),
        (_entry("IMG_0.jpg", probability=math.nan), "probability must be a number in [0, 1]"),
        (_entry("IMG_0.jpg", width="64"), "width/height must be positive integers"),
        (_entry("somewhere/else.jpg"), "somewhere/else.jpg is not a usable photo of this run"),
    ],
    ids=["polygons-not-list", "nan-probability", "width-string", "unknown-image"],
)
def test_wrongly_typed_detections_are_one_line(
    tmp_path: Path, photos: Path, entry: dict[str, object], fragment: str
) -> None:
    det = tmp_path / "det.json"
    det.write_text(json.dumps(_detections([entry])))  # NaN is written as the literal NaN
    before = det.read_bytes()
    out = tmp_path / "out"
    line = assert_one_line_error(invoke("run", photos, "--out", out, "--detections", det), fragment)
    assert str(det) in line
    assert det.read_bytes() == before
    assert not (out / ".stages" / "detect.json").exists() and temporaries(out) == []


def test_non_utf8_detections_file_is_one_line(tmp_path: Path, photos: Path) -> None:
    det = tmp_path / "det.json"
    det.write_bytes(b'{"images": ["\xe9"]}')
    line = assert_one_line_error(
        invoke("run", photos, "--out", tmp_path / "out", "--detections", det), "is not UTF-8 text"
    )
    assert str(det) in line


def _geojson(path: Path, coords: list[list[float]], crs: str | None = None) -> Path:
    doc: dict[str, object] = {
        "type": "FeatureCollection",
        "features": [
            {
                "type": "Feature",
                "properties": {},
                "geometry": {"type": "Polygon", "coordinates": [coords]},
            }
        ],
    }
    if crs:
        doc["crs"] = {"type": "name", "properties": {"name": crs}}
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize(
    ("coords", "crs", "source"),
    [
        ([[1e12, 1e12], [1e12 + 10, 1e12], [1e12 + 10, 1e12 + 10]], "EPSG::32616", "EPSG:32616"),
        ([[-91.2, 95.0], [-91.1, 95.0], [-91.1, 96.0]], "EPSG::4326", "EPSG:4326"),
    ],
    ids=["utm-out-of-domain", "latitude-beyond-90"],
)
def test_reference_that_reprojects_to_nothing_finite_is_an_input_error(
    tmp_path: Path, coords: list[list[float]], crs: str, source: str
) -> None:
    bad = _geojson(tmp_path / "bad.geojson", [*coords, coords[0]], f"urn:ogc:def:crs:{crs}")
    message = (
        f"reference {bad}: 4 of 4 vertices do not reproject from {source} to EPSG:32615 "
        "(not finite): its CRS is probably wrong (or it lies outside that CRS's area)"
    )
    with pytest.raises(InputError) as info:
        load_extent(bad, LocalFrame(32615), "reference")
    assert str(info.value) == message


def test_reference_far_from_the_photos_is_flagged_as_a_likely_crs_mistake(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from shapely.geometry import Point, box

    photos = VectorData([Point(670_000, 3_370_000)], {}, None, "photos")
    footprints = VectorData([box(669_500, 3_369_500, 670_500, 3_370_500)], {}, None, "footprints")

    def extent(geom: object) -> Extent:
        return Extent(geom, "ref.shp", "EPSG:32615", 1, 0, 0, 0)  # type: ignore[arg-type]

    near = reference_distance_check(
        extent(box(670_000, 3_370_000, 671_000, 3_371_000)), photos, footprints, 50.0
    )
    assert near == {"distance_to_photos_km": 0.0, "likely_crs_mistake": False}
    # Lon/lat degrees read as metres: a polygon near the UTM origin, ~3000 km away.
    with caplog.at_level("WARNING", logger="damagemap"):
        far = reference_distance_check(
            extent(box(-91.2, 30.4, -91.1, 30.5)), photos, footprints, 50.0
        )
    assert far["likely_crs_mistake"] is True and far["distance_to_photos_km"] > 3000
    assert any("likely a CRS mistake" in r.message for r in caplog.records)


def test_check_output_folder_reads_only(tmp_path: Path, photos: Path) -> None:
    before = digest(tmp_path)
    for out in (photos, photos / "new", tmp_path):
        with pytest.raises(InputError):
            check_output_folder(out, photos)
    check_output_folder(tmp_path / "new", photos)  # accepted, not created
    assert digest(tmp_path) == before


def test_name_too_long_out_is_one_line(tmp_path: Path, photos: Path) -> None:
    out = tmp_path / ("x" * 300) / "run"
    line = assert_one_line_error(
        invoke("ingest", photos, "--out", out), "file name too long: use a shorter --out path"
    )
    assert "x" * 300 in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["images"]
