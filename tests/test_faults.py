"""Faults and hostile folders, end to end (issue 10): nothing crashes, nothing is lost.

* SIGKILL at seeded points inside EVERY stage of ``damagemap run`` (extends
  ``tests/test_run_resume.py``, whose nadir SfM double is reused: everything but SfM is the
  production code; one slow test kills real SfM), then a rerun of the same command gives the
  outputs of a clean run and the photos are byte-identical.
* A full disk (``RLIMIT_FSIZE`` with SIGXFSZ ignored, and a tiny tmpfs when mounting is
  allowed), failing ``fsync`` / ``os.replace``: one line, exit 2, previous outputs intact, and
  a rerun with space completes.
* Two commands on one OUT; a photo edited in place with its mtime restored.
* File names with non-UTF-8 bytes, newlines, ``<script>``, ``..``, case-only differences;
  symlink loops, FIFOs, unreadable files; OUT equal to, inside or above the photo folder.

CLI runs are subprocesses under a memory cap and a timeout (``fuzz_helpers.run_cli``).
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner
from shapely.geometry import box

from conftest import BATON_ROUGE, SmallFlight
from damagemap import workdir as workdir_module
from damagemap.cli import cli
from damagemap.geo import feature, write_geojson
from damagemap.workdir import STAGES, WorkDir, write_json_atomic
from fuzz_helpers import (
    CENSUS_ENV,
    HOLD_ENV,
    KILL_ENV,
    assert_clean_exit,
    assert_one_error,
    error_lines,
    long_run,
    outputs_snapshot,
    popen_cli,
    run_cli,
    tree_digest,
)
from helpers import make_photo

SIZE = (64, 48)
SEED = 20161015  # the kill points are drawn from it: reruns of the suite kill at the same points


def _temporaries(out: Path) -> list[Path]:
    return [p for p in out.rglob(".*") if workdir_module._TEMPORARY.match(p.name)]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Three GPS-tagged photos, a detections.json for them and a reference extent."""
    root = tmp_path_factory.mktemp("fault-inputs")
    images = root / "images"
    entries = []
    for i, (lat, lon, alt) in enumerate(BATON_ROUGE):
        name = f"IMG_{i:04d}.jpg"
        make_photo(images / name, lat, lon, alt, time=f"2016:08:15 12:00:0{i}", seed=i, size=SIZE)
        square = {"exterior": [[0, 0], [32, 0], [32, 48], [0, 48], [0, 0]], "holes": []}
        entries.append(
            {
                "image": name,
                "probability": 0.9 if i < 2 else 0.1,
                "is_damage": i < 2,
                "width": SIZE[0],
                "height": SIZE[1],
                "polygons": [square] if i < 2 else [],
            }
        )
    det = root / "annotator.json"
    det.write_text(json.dumps({"model": {"name": "human annotator"}, "images": entries}))
    ref = root / "flood.geojson"
    write_geojson(ref, [feature(box(-91.19, 30.44, -91.1868, 30.46), {"name": "flood"})])
    return {"images": images, "detections": det, "reference": ref}


def run_args(inputs: dict[str, Path], out: Path, *extra: str) -> list[Any]:
    return [
        "-q",
        "run",
        inputs["images"],
        "--out",
        out,
        "--detections",
        inputs["detections"],
        "--reference",
        inputs["reference"],
        *extra,
    ]


@pytest.fixture(scope="module")
def clean(inputs: dict[str, Path], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """One uninterrupted run: its outputs, its folder, and how many writes each stage makes."""
    root = tmp_path_factory.mktemp("fault-clean")
    census = root / "census.json"
    out = root / "out"
    start = time.monotonic()
    proc = run_cli(run_args(inputs, out), nadir=True, env={CENSUS_ENV: str(census)})
    assert assert_clean_exit(proc) == 0
    counts = json.loads(census.read_text())
    assert set(counts) == set(STAGES), counts
    return {
        "snapshot": outputs_snapshot(out),
        "out": out,
        "counts": counts,
        "seconds": time.monotonic() - start,
        "photos": tree_digest(inputs["images"]),
    }


def copy_run(clean: dict[str, Any], target: Path) -> Path:
    shutil.copytree(clean["out"], target, symlinks=True)
    return target


#: Files a failed command may rewrite or remove: stage markers, the recorded inputs, the lock.
def _bookkeeping(name: str) -> bool:
    return name.startswith(".stages/") or name in ("run.json", "config.toml", ".lock")


def _assert_outputs_intact(before: dict[str, bytes], after: dict[str, bytes]) -> None:
    changed = [k for k in before if k in after and after[k] != before[k]]
    assert all(_bookkeeping(k) for k in changed), f"outputs changed: {changed}"
    gone = set(before) - set(after)
    assert all(_bookkeeping(k) for k in gone), f"outputs lost: {gone}"


def _file_bytes(out: Path) -> dict[str, bytes]:
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in out.rglob("*") if p.is_file()}


# -- SIGKILL inside every stage ----------------------------------------------------------------


def kill_points(counts: dict[str, int], per_stage: int) -> list[tuple[str, int]]:
    """Seeded write events (temporary made, fsync, replace) to die at, per stage."""
    rng = random.Random(SEED)
    points = []
    for stage in STAGES:
        n = counts[stage]
        picks = sorted(rng.sample(range(n), min(per_stage, n)))
        points += [(stage, i) for i in picks]
    return points


def _kill_and_resume(
    stage: str, index: int, inputs: dict[str, Path], clean: dict[str, Any], out: Path
) -> None:
    proc = run_cli(run_args(inputs, out), nadir=True, env={KILL_ENV: f"{stage}:{index}"})
    assert proc.returncode == -signal.SIGKILL, (
        f"not killed at {stage}:{index} (exit {proc.returncode}): {proc.stderr[-2000:]}"
    )
    assert tree_digest(inputs["images"]) == clean["photos"], "a killed run changed the photos"
    again = run_cli(run_args(inputs, out), nadir=True)
    assert assert_clean_exit(again, f"rerun after kill at {stage}:{index}") == 0
    assert outputs_snapshot(out) == clean["snapshot"], (
        f"resumed outputs differ (kill at {stage}:{index})"
    )
    assert not _temporaries(out), _temporaries(out)
    assert tree_digest(inputs["images"]) == clean["photos"]


def test_sigkill_in_every_stage_in_turn_then_rerun_equals_clean_run(
    inputs: dict[str, Path], clean: dict[str, Any], tmp_path: Path
) -> None:
    """The fast subset: one OUT, killed at a seeded point inside ingest, then (resuming) inside
    detect, georeference, localize, evaluate and report; the last rerun equals a clean run."""
    out = tmp_path / "out"
    for stage, index in kill_points(clean["counts"], 1):
        proc = run_cli(run_args(inputs, out), nadir=True, env={KILL_ENV: f"{stage}:{index}"})
        assert proc.returncode == -signal.SIGKILL, (
            f"not killed at {stage}:{index} (exit {proc.returncode}): {proc.stderr[-2000:]}"
        )
    assert tree_digest(inputs["images"]) == clean["photos"], "a killed run changed the photos"
    again = run_cli(run_args(inputs, out), nadir=True)
    assert assert_clean_exit(again, "rerun after six kills") == 0
    assert outputs_snapshot(out) == clean["snapshot"]
    assert not _temporaries(out), _temporaries(out)
    assert tree_digest(inputs["images"]) == clean["photos"]


@pytest.mark.slow
@pytest.mark.parametrize("stage", STAGES)
def test_sigkill_inside_each_stage_then_rerun_equals_clean_run(
    stage: str, inputs: dict[str, Path], clean: dict[str, Any], tmp_path: Path
) -> None:
    """One seeded kill point per stage (the fast subset)."""
    (point,) = [p for p in kill_points(clean["counts"], 1) if p[0] == stage]
    _kill_and_resume(*point, inputs, clean, tmp_path / "out")


@pytest.mark.slow
def test_sigkill_at_many_points_then_rerun_equals_clean_run(
    inputs: dict[str, Path], clean: dict[str, Any], tmp_path: Path
) -> None:
    """Two seeded kill points per stage (six under HYPOTHESIS_PROFILE=long), each on a fresh
    OUT, and two kills in a row before resuming.

    The cases are independent (own OUT, the photos only read), so they run two at a time: each
    is a chain of subprocesses, and a second core halves the wall time of the longest test of
    the suite. Every case still runs; the first failure is raised as it was.
    """
    from concurrent.futures import ThreadPoolExecutor

    def twice() -> None:
        out = tmp_path / "twice"
        for stage, index in (("detect", 1), ("localize", 2)):
            proc = run_cli(run_args(inputs, out), nadir=True, env={KILL_ENV: f"{stage}:{index}"})
            assert proc.returncode == -signal.SIGKILL
        assert assert_clean_exit(run_cli(run_args(inputs, out), nadir=True)) == 0
        assert outputs_snapshot(out) == clean["snapshot"]

    points = kill_points(clean["counts"], 6 if long_run() else 2)
    with ThreadPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as pool:
        cases = [
            pool.submit(_kill_and_resume, stage, index, inputs, clean, tmp_path / f"out{n}")
            for n, (stage, index) in enumerate(points)
        ]
        cases.append(pool.submit(twice))
        for case in cases:
            case.result()


@pytest.mark.slow
@pytest.mark.parametrize("fraction", [0.15, 0.45, 0.75])
def test_sigkill_at_a_random_time_then_rerun_equals_clean_run(
    fraction: float, inputs: dict[str, Path], clean: dict[str, Any], tmp_path: Path
) -> None:
    """Kill by the clock (not at a write): anywhere, including inside GDAL or matplotlib."""
    out = tmp_path / "out"
    proc = popen_cli(run_args(inputs, out), nadir=True)
    try:
        proc.wait(timeout=clean["seconds"] * fraction)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    finally:
        proc.communicate()
    again = run_cli(run_args(inputs, out), nadir=True)
    assert assert_clean_exit(again) == 0
    assert outputs_snapshot(out) == clean["snapshot"]
    assert tree_digest(inputs["images"]) == clean["photos"]


@pytest.mark.slow
def test_sigkill_during_real_sfm_then_rerun_completes(
    small_flight: SmallFlight, tmp_path: Path
) -> None:
    """Real pycolmap SfM on the suite's small simulated flight (its photos only read; a new
    OUT): killed mid-georeference, resumed."""
    sim = small_flight.sim
    photos = small_flight.photos
    out = tmp_path / "out"
    args = ["-q", *small_flight.run_args(out)]
    # Killed at georeference's first and (resuming) its third write: after SfM's features,
    # matches and models, while its cache and outputs are being written.
    for index in (0, 2):
        proc = run_cli(args, env={KILL_ENV: f"georeference:{index}"}, timeout=900)
        assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    assert WorkDir(out).marker("georeference") is None
    again = run_cli(args, timeout=900)
    assert assert_clean_exit(again) == 0
    feats = json.loads((out / "footprints.geojson").read_text())["features"]
    assert sum(f["properties"]["status"] == "used" for f in feats) >= 6
    assert not _temporaries(out)
    assert tree_digest(sim / "images") == photos


# -- a full disk ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "limit",
    [
        pytest.param(600, marks=pytest.mark.slow),
        8_000,
        pytest.param(60_000, marks=pytest.mark.slow),
    ],
)
def test_full_disk_rlimit_fsize_one_line_and_outputs_intact(
    limit: int, inputs: dict[str, Path], clean: dict[str, Any], tmp_path: Path
) -> None:
    """Files may not grow past ``limit`` bytes (EFBIG, as a full disk): redoing localize fails
    with one line, the previous outputs stay byte-identical, and a rerun completes."""
    out = copy_run(clean, tmp_path / "out")
    before = _file_bytes(out)
    proc = run_cli(run_args(inputs, out, "--force", "localize"), nadir=True, fsize=limit)
    assert_one_error(proc)
    _assert_outputs_intact(before, _file_bytes(out))
    assert not _temporaries(out), _temporaries(out)
    again = run_cli(run_args(inputs, out), nadir=True)
    assert assert_clean_exit(again) == 0
    assert outputs_snapshot(out) == clean["snapshot"]


@pytest.fixture
def tiny_tmpfs(tmp_path: Path, clean: dict[str, Any]) -> Iterator[Path]:
    """A tmpfs just larger than a finished run (root only; skips with the reason otherwise)."""
    mnt = tmp_path / "tmpfs"
    mnt.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command")
    pages = sum(-(-p.stat().st_size // 4096) for p in clean["out"].rglob("*") if p.is_file())
    size_k = pages * 4 + 2048  # the run, page by page, and 2 MiB to spare
    res = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_k}k", "tmpfs", str(mnt)],
        capture_output=True,
        text=True,
    )
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip() or res.returncode}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_full_disk_tmpfs_one_line_outputs_intact_then_rerun(
    tiny_tmpfs: Path, inputs: dict[str, Path], clean: dict[str, Any]
) -> None:
    out = copy_run(clean, tiny_tmpfs / "out")
    before = _file_bytes(out)
    filler = tiny_tmpfs / "filler"
    with open(filler, "wb", buffering=0) as fh:  # fill the disk up to the last few KiB
        try:
            while True:
                fh.write(b"\0" * 4096)
                fh.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    os.truncate(filler, max(0, filler.stat().st_size - 6000))  # a few KiB stay free
    proc = run_cli(run_args(inputs, out, "--force", "localize"), nadir=True)
    assert_one_error(proc)
    _assert_outputs_intact(before, _file_bytes(out))
    filler.unlink()
    assert not _temporaries(out), _temporaries(out)
    again = run_cli(run_args(inputs, out), nadir=True)
    assert assert_clean_exit(again) == 0
    assert outputs_snapshot(out) == clean["snapshot"]


def test_read_only_disk_one_line_outputs_intact(
    tiny_tmpfs: Path, inputs: dict[str, Path], clean: dict[str, Any]
) -> None:
    """A finished run on a disk remounted read-only: a new OUT there and a rerun of the
    finished one both end in one line (or succeed from the cache), nothing is lost."""
    out = copy_run(clean, tiny_tmpfs / "out")
    before = _file_bytes(out)
    res = subprocess.run(["mount", "-o", "remount,ro", str(tiny_tmpfs)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot remount read-only: {res.stderr.decode().strip()}")
    proc = run_cli(run_args(inputs, tiny_tmpfs / "new"), nadir=True)
    assert "read-only" in assert_one_error(proc)
    proc = run_cli(run_args(inputs, out, "--force", "report"), nadir=True)
    assert assert_clean_exit(proc) in (0, 2)
    _assert_outputs_intact(before, _file_bytes(out))


# -- failing fsync / os.replace (in-process) -------------------------------------------------


def _fail(*args: Any, **kwargs: Any) -> None:
    raise OSError(errno.EIO, "Input/output error (injected)")


@pytest.mark.parametrize("call", ["fsync", "replace"])
def test_failing_fsync_or_replace_keeps_the_previous_file(
    call: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "report.json"
    write_json_atomic(target, {"version": 1})
    monkeypatch.setattr(os, call, _fail)
    with pytest.raises(OSError):
        write_json_atomic(target, {"version": 2})
    monkeypatch.undo()
    assert json.loads(target.read_text()) == {"version": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report.json"], "temporary left behind"


@pytest.mark.parametrize(
    "call,nth",
    [
        pytest.param("fsync", 0, marks=pytest.mark.slow),
        pytest.param("replace", 0, marks=pytest.mark.slow),
        ("replace", 3),
    ],
)
def test_failing_fsync_or_replace_in_a_run_one_line_outputs_intact(
    call: str,
    nth: int,
    inputs: dict[str, Path],
    clean: dict[str, Any],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The CLI in-process, redoing localize with the nth fsync/replace failing."""
    import damagemap.georeference
    from test_run_resume import nadir_georeference

    monkeypatch.setattr(damagemap.georeference, "georeference", nadir_georeference)
    out = copy_run(clean, tmp_path / "out")
    before = _file_bytes(out)
    real = getattr(os, call)
    calls = {"n": 0}

    def flaky(*args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == nth + 1:
            _fail()
        return real(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(os, call, flaky)
        res = CliRunner().invoke(
            cli, [str(a) for a in run_args(inputs, out, "--force", "localize")]
        )
    text = res.output
    assert res.exit_code == 2 and "Traceback" not in text, (res.exit_code, text, res.exception)
    assert len(error_lines(text)) == 1, text
    _assert_outputs_intact(before, _file_bytes(out))
    assert not _temporaries(out), _temporaries(out)
    res = CliRunner().invoke(cli, [str(a) for a in run_args(inputs, out)])
    assert res.exit_code == 0, res.output
    assert outputs_snapshot(out) == clean["snapshot"]


# -- two commands on one OUT ----------------------------------------------------------------


@pytest.mark.parametrize(
    "second",
    [
        pytest.param("run", marks=pytest.mark.slow),
        "evaluate",
        pytest.param("ingest", marks=pytest.mark.slow),
    ],
)
def test_second_command_on_a_busy_out_is_refused(
    second: str, inputs: dict[str, Path], clean: dict[str, Any], tmp_path: Path
) -> None:
    out, ready, release = tmp_path / "out", tmp_path / "ready", tmp_path / "release"
    # The first run pauses when it reaches localize, holding OUT (after ingest/detect wrote).
    first = popen_cli(
        run_args(inputs, out), nadir=True, env={HOLD_ENV: f"localize:{ready}:{release}"}
    )
    try:
        deadline = time.monotonic() + 120
        while not ready.exists():
            assert first.poll() is None, f"first run ended early: {first.communicate()[1][-2000:]}"
            assert time.monotonic() < deadline, "first run never reached localize"
            time.sleep(0.05)
        if second == "run":
            args: list[Any] = run_args(inputs, out)
        elif second == "evaluate":
            args = ["-q", "evaluate", out, "--reference", inputs["reference"]]
        else:
            args = ["-q", "ingest", inputs["images"], "--out", out]
        proc = run_cli(args, nadir=True, timeout=120)
        line = assert_one_error(proc)
        assert any(w in line.lower() for w in ("in use", "another", "lock", "busy")), line
        release.write_text("go")
        _, stderr = first.communicate(timeout=180)
    finally:
        if first.poll() is None:
            first.kill()
            first.communicate()
    assert first.returncode == 0, stderr[-2000:]
    assert outputs_snapshot(out) == clean["snapshot"]


# -- in-place edits -------------------------------------------------------------------------


def test_photo_edited_in_place_with_mtime_kept_is_reread(tmp_path: Path) -> None:
    """`exiftool -P` re-tags a photo and restores its mtime: the rerun must see the new GPS."""
    images = tmp_path / "images"
    lat, lon, alt = BATON_ROUGE[0]
    photo = make_photo(images / "IMG_0000.jpg", lat, lon, alt, seed=1, size=SIZE)
    make_photo(images / "IMG_0001.jpg", *BATON_ROUGE[1], seed=2, size=SIZE)
    retagged = make_photo(tmp_path / "retagged.jpg", lat + 0.0011, lon, alt, seed=1, size=SIZE)
    assert retagged.stat().st_size == photo.stat().st_size  # same size: only content differs
    out = tmp_path / "out"
    assert assert_clean_exit(run_cli(["-q", "ingest", images, "--out", out])) == 0
    st = photo.stat()
    with open(photo, "r+b") as fh:  # in place: same inode, same size
        fh.write(retagged.read_bytes())
    os.utime(photo, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert assert_clean_exit(run_cli(["-q", "ingest", images, "--out", out])) == 0
    feats = json.loads((out / "images.geojson").read_text())["features"]
    (f,) = [f for f in feats if f["properties"]["image"] == "IMG_0000.jpg"]
    assert abs(f["geometry"]["coordinates"][1] - (lat + 0.0011)) < 1e-6, "stale record kept"


# -- hostile folders ------------------------------------------------------------------------

HOSTILE_NAMES: list[bytes] = [
    b"caf\xe9.jpg",  # Latin-1 byte: not valid UTF-8
    b"new\nline.jpg",
    b"<script>alert(1)</script>.jpg",  # a folder "<script>alert(1)<" with "script>.jpg" in it
    b"..jpg",
    b"a..b.jpg",
    b"IMG_A.jpg",
    b"img_a.JPG",  # differs from IMG_A.jpg by case only
    "Überflutung 日本.jpg".encode(),
    b"quote\"'; rm -rf.jpg",
    b"tab\there.jpeg",
]


def _hostile_folder(root: Path) -> tuple[Path, list[bytes]]:
    images = root / "images"
    images.mkdir(parents=True)
    lat0, lon0, _ = BATON_ROUGE[0]
    for i, name in enumerate(HOSTILE_NAMES):
        tmp = make_photo(
            root / f"tmp{i}.jpg",
            lat0 + 0.0003 * i,
            lon0 + 0.0003 * i,
            300.0,
            seed=i + 10,
            size=SIZE,
        )
        target = os.path.join(os.fsencode(images), name)
        os.makedirs(os.path.dirname(target), exist_ok=True)
        os.rename(tmp, target)
    sub = images / "sub"
    make_photo(sub / "IMG_SUB.jpg", lat0 - 0.0004, lon0, 300.0, seed=99, size=SIZE)
    (sub / "loop").symlink_to("..", target_is_directory=True)  # a symlink loop
    (images / "dangling.jpg").symlink_to(root / "nowhere.jpg")
    os.mkfifo(images / "fifo.jpg")  # reading it would hang
    (images / "folder.jpg").mkdir()
    (images / "empty.jpg").write_bytes(b"")
    # A 3.7 kB-style JPEG whose header claims 12000 x 12000 pixels (decoding would take 432 MB).
    liar = make_photo(images / "liar.jpg", lat0 + 0.0004, lon0, 300.0, seed=55, size=SIZE)
    data = bytearray(liar.read_bytes())
    sof = data.index(b"\xff\xc0")
    data[sof + 5 : sof + 9] = (12000).to_bytes(2, "big") * 2
    liar.write_bytes(bytes(data))
    locked = make_photo(images / "locked.jpg", lat0, lon0 - 0.0004, 300.0, seed=77, size=SIZE)
    locked.chmod(0)
    # Names starting with "." are hidden files (macOS "._IMG.jpg" resource forks): skipped by
    # design, like every hidden file; "..jpg" is one of them.
    shown = [n for n in HOSTILE_NAMES if not n.startswith(b".")]
    expected = [*shown, b"sub/IMG_SUB.jpg", b"empty.jpg", b"locked.jpg", b"liar.jpg"]
    return images, expected


def test_hostile_file_names_run_end_to_end(tmp_path: Path) -> None:
    """`damagemap run` (the shipped classifier, nadir SfM double) on a folder of hostile names:
    exit 0, every photo listed with a status, the good ones mapped, the folder unchanged."""
    images, expected = _hostile_folder(tmp_path)
    before = tree_digest(images)
    out = tmp_path / "out"
    # torch + pycolmap + GDAL in one process map more than 4 GiB of address space: 8 GiB cap.
    proc = run_cli(["-q", "run", images, "--out", out], nadir=True, timeout=400, memory=8 << 30)
    assert assert_clean_exit(proc, "hostile names") == 0, proc.stderr
    assert tree_digest(images) == before, "the photo folder changed"
    feats = json.loads((out / "images.geojson").read_text())["features"]
    listed = [f["properties"]["image"] for f in feats]
    refused = [f["properties"] for f in feats if "rename" in (f["properties"]["reason"] or "")]
    for name in expected:
        text = name.decode("utf-8", "replace")
        if "\ufffd" in text or any(ord(c) < 32 for c in text):
            continue  # not valid UTF-8 or a control character: counted below
        assert text in listed, f"{text!r} not listed in images.geojson"
    awkward = [
        n for n in expected if n != n.decode("utf-8", "replace").encode() or any(c < 32 for c in n)
    ]
    # Each such name is listed (escaped) and refused with "rename the file", never mapped.
    assert sum(p["status"] != "ok" for p in refused) >= len(awkward), (awkward, listed)
    for f in feats:
        p = f["properties"]
        assert p["status"] and (p["status"] == "ok" or p["reason"]), p
    assert sum(f["properties"]["status"] == "ok" for f in feats) >= 6
    html = (out / "map.html").read_text(encoding="utf-8")
    assert "<script>alert(1)</script>" not in html, "a photo name is injected into the map as HTML"
    assert (out / "damagemap.gpkg").is_file() and (out / "report.json").is_file()


def test_unreadable_file_is_listed_as_unreadable(tmp_path: Path) -> None:
    if os.geteuid() == 0:
        pytest.skip("running as root: chmod 000 does not make a file unreadable")
    images = tmp_path / "images"
    make_photo(images / "IMG_0.jpg", *BATON_ROUGE[0], seed=1, size=SIZE)
    make_photo(images / "IMG_1.jpg", *BATON_ROUGE[1], seed=2, size=SIZE).chmod(0)
    proc = run_cli(["-q", "ingest", images, "--out", tmp_path / "out"])
    assert assert_clean_exit(proc) == 0
    feats = json.loads((tmp_path / "out" / "images.geojson").read_text())["features"]
    (locked,) = [f["properties"] for f in feats if f["properties"]["image"] == "IMG_1.jpg"]
    assert locked["status"] == "unreadable" and locked["reason"]


@pytest.mark.parametrize("where", ["equal", "inside", "above", "file", "foreign"])
def test_out_placed_badly_is_refused_and_photos_untouched(where: str, tmp_path: Path) -> None:
    root = tmp_path / "survey"
    images = root / "images"
    for i, (lat, lon, alt) in enumerate(BATON_ROUGE):
        make_photo(images / f"IMG_{i:04d}.jpg", lat, lon, alt, seed=i, size=SIZE)
    if where == "equal":
        out = images
    elif where == "inside":
        out = images / "out"
    elif where == "above":
        out = root
    elif where == "file":
        out = tmp_path / "out.txt"
        out.write_text("not a folder")
    else:  # a FloodNet-like folder that already has masks/
        out = tmp_path / "floodnet"
        (out / "masks").mkdir(parents=True)
        (out / "masks" / "IMG_0000.png").write_bytes(b"foreign mask")
    before = tree_digest(tmp_path)
    proc = run_cli(["-q", "ingest", images, "--out", out])
    status = assert_clean_exit(proc, where)
    if where != "above":
        assert status == 2, f"--out {where} the photos was accepted"
    after = tree_digest(tmp_path)
    assert {k: v for k, v in after.items() if k in before} == before, "an existing file changed"
    if status == 2:
        new = set(after) - set(before)
        assert all(after[k] == "dir" for k in new), f"a refused command wrote {new}"


@pytest.mark.slow
def test_reference_with_glob_characters_edited_in_place_is_rescored(
    inputs: dict[str, Path], clean: dict[str, Any], tmp_path: Path
) -> None:
    """`flood[2016].shp` re-written in place (mtime kept): `run --reference` re-evaluates."""
    import pyogrio
    import shapely

    out = copy_run(clean, tmp_path / "out")
    shp = tmp_path / "ref" / "flood[2016].shp"
    shp.parent.mkdir()

    def write(geom: Any) -> None:
        pyogrio.raw.write(
            shp,
            [shapely.to_wkb(geom)],
            [],
            [],
            driver="ESRI Shapefile",
            geometry_type="Polygon",
            crs="EPSG:4326",
        )

    write(box(-91.19, 30.44, -91.1868, 30.46))
    args = [*run_args(inputs, out)[:-1], shp]
    assert assert_clean_exit(run_cli(args, nadir=True)) == 0
    first = json.loads((out / "evaluation.json").read_text())
    stamps = {p: p.stat() for p in shp.parent.iterdir()}
    write(box(-91.19, 30.44, -91.1875, 30.46))  # a smaller flood, same file names
    for p, st in stamps.items():
        os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert assert_clean_exit(run_cli(args, nadir=True)) == 0
    second = json.loads((out / "evaluation.json").read_text())
    assert second["cam"] != first["cam"], "the edited reference was not re-evaluated"


@pytest.mark.slow
def test_model_json_threshold_edited_redoes_detect(tmp_path: Path) -> None:
    """Editing only a model's .json (its threshold) redoes detect."""
    from damagemap.detect import models_dir

    images = tmp_path / "images"
    for i, (lat, lon, alt) in enumerate(BATON_ROUGE):
        make_photo(images / f"IMG_{i}.jpg", lat, lon, alt, seed=i, size=SIZE)
    model = tmp_path / "model.safetensors"
    shipped = Path(models_dir()) / "floodnet_efficientnet_lite0.safetensors"
    shutil.copy(shipped, model)
    meta = json.loads(shipped.with_suffix(".json").read_text())
    model.with_suffix(".json").write_text(json.dumps(meta))
    out = tmp_path / "out"
    args = ["-q", "detect", images, "--out", out, "--model", model]
    assert assert_clean_exit(run_cli(args)) == 0
    first = json.loads((out / "detections.json").read_text())
    meta["threshold"] = 0.0  # everything counts as damage now
    model.with_suffix(".json").write_text(json.dumps(meta))
    assert assert_clean_exit(run_cli(args)) == 0
    second = json.loads((out / "detections.json").read_text())
    assert all(e["is_damage"] for e in second["images"]), "detect was not redone"
    assert [e["probability"] for e in second["images"]] == [
        e["probability"] for e in first["images"]
    ]


# -- special files named as inputs ------------------------------------------------------------

#: (--dem is not here: the nadir SfM double never reads it.)
SPECIAL_INPUTS = ["reference", "boundary", "ladi-metadata", "config", "detections", "model"]


@pytest.mark.parametrize("option", SPECIAL_INPUTS)
def test_fifo_given_as_an_input_file_is_refused_not_read(
    option: str, inputs: dict[str, Path], clean: dict[str, Any], tmp_path: Path
) -> None:
    """A named pipe where a file is expected: reading it blocks for ever. One line, exit 2."""
    suffix = {"model": ".safetensors", "config": ".toml", "ladi-metadata": ".csv"}
    fifo = tmp_path / f"input{suffix.get(option, '.geojson')}"
    os.mkfifo(fifo)
    out = tmp_path / "out"
    images = inputs["images"]
    if option == "reference":
        args: list[Any] = ["-q", "evaluate", copy_run(clean, out), "--reference", fifo]
    elif option == "boundary":
        args = ["-q", "evaluate", copy_run(clean, out), "--reference", inputs["reference"]]
        args += ["--boundary", fifo]
    elif option == "config":
        args = ["--config", fifo, "ingest", images, "--out", out]
    elif option == "model":
        args = ["-q", "detect", images, "--out", out, "--model", fifo]
    else:
        args = ["-q", "run", images, "--out", out, f"--{option}", fifo]
    proc = run_cli(args, nadir=True, timeout=60)
    assert_one_error(proc)


def test_out_that_cannot_be_created_one_line(inputs: dict[str, Path]) -> None:
    """mkdir fails with ENOENT on special file systems (/proc, /sys, a dead automount)."""
    if not Path("/proc/self").is_dir():
        pytest.skip("no /proc here")
    proc = run_cli(["-q", "ingest", inputs["images"], "--out", "/proc/damagemap-out"])
    assert_one_error(proc)
