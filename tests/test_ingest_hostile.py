"""Ingest on hostile photo folders: odd names, links, special files, PNG/TIFF, header lies,
broken EXIF, photos edited in place, and training tables whose paths leave their root.

Every file is generated in ``tmp_path``; no input file is ever modified (checked).
"""

from __future__ import annotations

import hashlib
import json
import os
import socket
import stat
import struct
import subprocess
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image

from damagemap import ingest as ingest_mod
from damagemap import pipeline
from damagemap.classify import datasets
from damagemap.cli import cli
from damagemap.config import IngestSettings, Settings
from damagemap.errors import InputError
from damagemap.ingest import PhotoRecord, ingest, load_photos, usable_photos
from damagemap.workdir import WorkDir
from helpers import make_photo

LAT, LON = 30.4515, -91.1871


def _records(work: WorkDir) -> dict[str, PhotoRecord]:
    return {r.image: r for r in load_photos(work)}


def _snapshot(folder: Path) -> dict[bytes, tuple[str, int]]:
    """sha256 and mtime_ns of every regular file below ``folder`` (links not followed)."""
    out = {}
    for dirpath, _dirs, files in os.walk(os.fsencode(folder)):
        for name in files:
            path = os.path.join(dirpath, name)
            st = os.lstat(path)
            if stat.S_ISREG(st.st_mode):
                with open(path, "rb") as fh:
                    out[path] = (hashlib.sha256(fh.read()).hexdigest(), st.st_mtime_ns)
    return out


@pytest.fixture
def unchanged() -> Iterator[Callable[..., None]]:
    """``unchanged(folder, ...)``: the files below must be byte- and mtime-identical at the end."""
    before: dict[Path, dict[bytes, tuple[str, int]]] = {}

    def watch(*folders: Path) -> None:
        for folder in folders:
            before[folder] = _snapshot(folder)

    yield watch
    for folder, snap in before.items():
        assert _snapshot(folder) == snap, f"an input file under {folder} changed"


def _photo_bytes(lat: float = LAT, lon: float = LON, fmt: str = "JPEG", seed: int = 0) -> bytes:
    tmp = Path(os.environ.get("TMPDIR", "/tmp"))
    path = make_photo(
        tmp / f"damagemap-test-{os.getpid()}-{seed}.{fmt.lower()}",
        lat,
        lon,
        20.0,
        seed=seed,
        fmt=fmt,
    )
    try:
        return path.read_bytes()
    finally:
        path.unlink()


# -- names --------------------------------------------------------------------------------


def test_non_utf8_and_control_character_names_are_unreadable(
    tmp_path: Path, work: WorkDir, unchanged: Callable[..., None]
) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "good.jpg", LAT, LON, seed=1)
    raw = os.fsencode(folder)
    for i, name in enumerate([b"\xff\xfe.jpg", b"new\nline.jpg", b"tab\t.jpg", b"bell\x07.jpg"]):
        with open(os.path.join(raw, name), "wb") as fh:
            fh.write(_photo_bytes(seed=10 + i))
    os.mkdir(os.path.join(raw, b"dir\xe9"))  # Latin-1 folder name: not UTF-8.
    with open(os.path.join(raw, b"dir\xe9", b"inside.jpg"), "wb") as fh:
        fh.write(_photo_bytes(seed=20))
    unchanged(folder)

    summary = ingest(folder, work, IngestSettings())
    # images.geojson is strict UTF-8 JSON with printable names.
    data = json.loads(work.images_geojson.read_bytes().decode("utf-8"))
    names = {f["properties"]["image"]: f["properties"] for f in data["features"]}
    assert set(names) == {
        "good.jpg",
        "\\xff\\xfe.jpg",
        "new\\x0aline.jpg",
        "tab\\x09.jpg",
        "bell\\x07.jpg",
        "dir\\xe9/",
    }
    for name, props in names.items():
        if name == "good.jpg":
            assert props["status"] == "ok"
            continue
        assert props["status"] == "unreadable", name
        assert "rename the" in props["reason"], props["reason"]
    assert "not valid UTF-8" in names["\\xff\\xfe.jpg"]["reason"]
    assert "control characters" in names["new\\x0aline.jpg"]["reason"]
    assert "folder name is not valid UTF-8" in names["dir\\xe9/"]["reason"]
    assert [p.image for p in usable_photos(work)] == ["good.jpg"]
    assert summary["unreadable"] == 5 and summary["ok"] == 1 and summary["photos"] == 6


def test_photo_folder_path_that_is_not_utf8_is_one_input_error(tmp_path: Path) -> None:
    folder = os.path.join(os.fsencode(tmp_path), b"fotos\xe9")
    os.mkdir(folder)
    with open(os.path.join(folder, b"a.jpg"), "wb") as fh:
        fh.write(_photo_bytes())
    result = CliRunner().invoke(
        cli, ["ingest", os.fsdecode(folder), "--out", str(tmp_path / "out")]
    )
    assert result.exit_code == 2, result.output
    assert "not valid UTF-8; rename it" in result.output


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from damagemap.classify.backbones import FloodClassifier
    from damagemap.classify.modelfile import ModelMeta, save_model

    torch.manual_seed(0)
    model = FloodClassifier("efficientnet_lite0").eval()
    meta = ModelMeta(
        "efficientnet_lite0", ["not_flooded", "flooded"], 1, 64, [0.5] * 3, [0.5] * 3, threshold=0.0
    )
    return save_model(model, meta, tmp_path_factory.mktemp("model") / "tiny.safetensors", half=True)


def test_awkward_names_and_png_tiff_go_end_to_end(
    tmp_path: Path, tiny_model: Path, unchanged: Callable[..., None]
) -> None:
    """Ingest + detect through the CLI: every usable photo gets its own mask and overlay."""
    folder = tmp_path / "images"
    names = [
        "<script>alert(1)</script>.jpg",
        "a b.jpg",
        "é ü 東京.jpg",
        "a.jpg",
        "a.png",  # same stem as a.jpg
        "x/a.jpg",  # same name as a.jpg in sub-folders
        "y/a.jpg",
        "t.tif",
        "with~tilde.jpg",
        "-dash.jpg",
        "l" * 230 + ".jpg",  # a long name: its overlay name would pass NAME_MAX
    ]
    for i, name in enumerate(names):
        fmt = {".png": "PNG", ".tif": "TIFF"}.get(Path(name).suffix, "JPEG")
        make_photo(folder / name, LAT + i * 1e-4, LON, 20.0, seed=i, fmt=fmt)
    # Real sets come as PNG of other modes too: RGBA and 16-bit grey.
    rng = np.random.default_rng(5)
    Image.fromarray(rng.integers(0, 255, (48, 64, 4), dtype=np.uint8), "RGBA").save(
        folder / "rgba.png"
    )
    Image.fromarray(rng.integers(0, 65535, (48, 64), dtype=np.uint16)).save(folder / "grey16.png")
    make_photo(folder / "..foo.jpg", LAT, LON + 1e-3, seed=40)  # hidden: listed, not read
    unchanged(folder)
    out = tmp_path / "out"

    runner = CliRunner()
    result = runner.invoke(cli, ["-q", "ingest", str(folder), "--out", str(out)])
    assert result.exit_code == 0, result.output
    work = WorkDir(out)
    recs = _records(work)
    assert recs["..foo.jpg"].status == "ignored" and "hidden" in (recs["..foo.jpg"].reason or "")
    # PNGs without EXIF have no GPS; everything else is usable.
    assert recs["rgba.png"].status == "no_gps" and recs["grey16.png"].status == "no_gps"
    usable = [p.image for p in usable_photos(work)]
    assert sorted(usable) == sorted(names)
    # Usable, with a clear note: COLMAP's pair list splits names at spaces.
    assert recs["a b.jpg"].reason and "contains a space" in recs["a b.jpg"].reason
    assert recs["a.jpg"].reason is None

    result = runner.invoke(
        cli,
        [
            "-q",
            "--set",
            "detect.long_side=64",
            "--set",
            "detect.num_threads=1",
            "detect",
            str(folder),
            "--out",
            str(out),
            "--model",
            str(tiny_model),
        ],
    )
    assert result.exit_code == 0, result.output
    detections = json.loads(work.detections_json.read_text())
    # Photos without GPS are classified too (rgba.png, grey16.png: PNG of other modes).
    assert sorted(e["image"] for e in detections["images"]) == sorted(
        [*names, "rgba.png", "grey16.png"]
    )
    names += ["rgba.png", "grey16.png"]
    masks = {work.mask_png(n) for n in names}
    overlays = {work.cam_overlay(n) for n in names}
    assert len(masks) == len(names) and len(overlays) == len(names)  # no two share a file
    assert masks == set(work.masks_dir.iterdir())
    assert overlays == set(work.cam_dir.iterdir())
    for n in names:
        with Image.open(work.mask_png(n)) as m:
            assert m.size == (64, 48)
    # The common case keeps the documented masks/STEM.png.
    assert work.mask_png("a.jpg") == work.masks_dir / "a.png"
    assert work.cam_overlay("a.jpg") == work.cam_dir / "a.jpg.jpg"


def test_case_only_differences_are_flagged(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    for i, name in enumerate(["a.jpg", "a.JPG", "A.jpg", "b.jpg", "sub/a.jpg", "SUB/a.jpg"]):
        make_photo(folder / name, LAT + i * 1e-4, LON, seed=i)
    summary = ingest(folder, work, IngestSettings())
    recs = _records(work)
    # Path order: A.jpg first; a.JPG and a.jpg would share masks/a.png (or, on a
    # case-insensitive disk, masks/A.png).
    assert recs["A.jpg"].ok
    for name in ("a.JPG", "a.jpg"):
        assert recs[name].status == "name_conflict"
        assert "A.jpg" in (recs[name].reason or "") and "rename one" in (recs[name].reason or "")
    # Sub-folders get hashed, distinct outputs: both usable.
    assert recs["sub/a.jpg"].ok and recs["SUB/a.jpg"].ok and recs["b.jpg"].ok
    assert summary["name_conflict"] == 2


@pytest.mark.parametrize(
    "names",
    [
        ["a.jpg", "a.png", "a.jpeg", "a.tif", "x/a.jpg", "x_a.jpg", "x/a.png"],
        ["a~1.jpg", "a_1.jpg", "a~1.png", "<a>.jpg", "_a_.jpg", ":a:.jpg", ".a.jpg"],
        ["..jpg", "...jpg", "a..jpg", "a.", "a", "a.JPG.png", "a.jpg.jpg"],
    ],
)
def test_output_names_are_unique_and_safe(names: list[str]) -> None:
    for form in (WorkDir.mask_name, WorkDir.cam_overlay_name):
        outs = [form(n) for n in names]
        assert len({o.casefold() for o in outs}) == len(names), outs
        for o in outs:
            assert "/" not in o and not o.startswith(".") and len(o.encode()) <= 255


# -- links, special files, permissions ---------------------------------------------------


def test_links_loops_and_special_files_are_listed_never_opened(
    tmp_path: Path, work: WorkDir, monkeypatch: pytest.MonkeyPatch, unchanged: Callable[..., None]
) -> None:
    folder = tmp_path / "images"
    elsewhere = tmp_path / "elsewhere"
    make_photo(folder / "good.jpg", LAT, LON, seed=1)
    make_photo(elsewhere / "sub" / "b.jpg", LAT + 1e-4, LON, seed=2)
    make_photo(elsewhere / "c.jpg", LAT + 2e-4, LON, seed=3)
    (folder / "linked").symlink_to(elsewhere / "sub", target_is_directory=True)
    (folder / "again").symlink_to(elsewhere / "sub", target_is_directory=True)
    (elsewhere / "sub" / "loop").symlink_to(folder, target_is_directory=True)
    (folder / "up").symlink_to(tmp_path, target_is_directory=True)
    (folder / "alias.jpg").symlink_to(elsewhere / "c.jpg")
    (folder / "gone.jpg").symlink_to(tmp_path / "nowhere.jpg")
    (folder / "self.jpg").symlink_to(folder / "self.jpg")
    os.mkfifo(folder / "pipe.jpg")
    (folder / "zero.jpg").symlink_to("/dev/zero")
    (folder / "null").symlink_to("/dev/null")
    monkeypatch.chdir(folder)  # AF_UNIX paths are limited to 107 bytes: bind a relative one.
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind("sock.jpg")
    (folder / "notes.txt").write_text("flight notes")
    (folder / ".DS_Store").write_bytes(b"\0\0\0\1Bud1")
    (folder / "._good.jpg").write_bytes(b"\0\5\26\7 AppleDouble")
    unchanged(folder, elsewhere)

    opened: list[str] = []
    real_open = ingest_mod.open_photo

    def spy(path: Path) -> Any:
        opened.append(path.name)
        return real_open(path)

    monkeypatch.setattr(ingest_mod, "open_photo", spy)
    try:
        summary = ingest(folder, work, IngestSettings())
    finally:
        sock.close()
    recs = _records(work)
    expect = {
        "good.jpg": ("ok", None),
        "again/b.jpg": ("ok", None),
        "alias.jpg": ("ok", None),
        "linked/": ("ignored", "already scanned (again/)"),
        "again/loop/": ("ignored", "already scanned (.)"),
        "up/": ("ignored", "contains the photo folder"),
        "gone.jpg": ("unreadable", "broken symbolic link"),
        "self.jpg": ("unreadable", "symbolic link loop"),
        "pipe.jpg": ("unreadable", "named pipe"),
        "sock.jpg": ("unreadable", "socket"),
        "zero.jpg": ("unreadable", "character device"),
        "null": ("unreadable", "character device"),
        "notes.txt": ("ignored", "not a photo (.txt"),
        "._good.jpg": ("ignored", "hidden file"),
    }
    assert set(recs) == set(expect)
    for name, (status, fragment) in expect.items():
        assert recs[name].status == status, (name, recs[name])
        if fragment:
            assert fragment in (recs[name].reason or ""), (name, recs[name].reason)
    assert sorted(opened) == ["alias.jpg", "b.jpg", "good.jpg"]  # nothing else was opened
    assert summary["ok"] == 3 and summary["ignored"] == 5 and summary["unreadable"] == 6
    assert summary["photos"] == 9 and summary["entries"] == 14


def test_output_folder_inside_the_photos_is_left_out(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", LAT, LON, seed=1)
    work = WorkDir(folder / "run")
    make_photo(work.cam_dir / "a.jpg.jpg", LAT, LON, seed=2)
    (tmp_path / "link-to-run").symlink_to(work.root, target_is_directory=True)
    (folder / "run-alias").symlink_to(work.root, target_is_directory=True)
    ingest(folder, work, IngestSettings())
    assert set(_records(work)) == {"a.jpg"}


def test_unreadable_file_and_folder(
    tmp_path: Path, work: WorkDir, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Permission errors on open and on listing (simulated: this also runs as root)."""
    folder = tmp_path / "images"
    make_photo(folder / "good.jpg", LAT, LON, seed=1)
    make_photo(folder / "locked.jpg", LAT, LON + 1e-4, seed=2)
    make_photo(folder / "closed" / "inside.jpg", LAT, LON + 2e-4, seed=3)
    real_open, real_scandir = ingest_mod.open_photo, os.scandir

    def deny_open(path: Path) -> Any:
        if path.name == "locked.jpg":
            raise PermissionError(13, "Permission denied")
        return real_open(path)

    def deny_scandir(path: Any = ".") -> Any:
        if Path(path).name == "closed":
            raise PermissionError(13, "Permission denied")
        return real_scandir(path)

    monkeypatch.setattr(ingest_mod, "open_photo", deny_open)
    monkeypatch.setattr(os, "scandir", deny_scandir)
    ingest(folder, work, IngestSettings())
    monkeypatch.undo()
    recs = _records(work)
    assert recs["locked.jpg"].status == "unreadable"
    assert "Permission denied" in (recs["locked.jpg"].reason or "")
    assert recs["closed/"].status == "unreadable"
    assert "cannot list folder: Permission denied" in (recs["closed/"].reason or "")
    assert recs["good.jpg"].ok


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads chmod 000 files and folders")
def test_chmod_000_file_and_folder(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "good.jpg", LAT, LON, seed=1)
    locked = make_photo(folder / "locked.jpg", LAT, LON + 1e-4, seed=2)
    closed = folder / "closed"
    make_photo(closed / "inside.jpg", LAT, LON + 2e-4, seed=3)
    locked.chmod(0)
    closed.chmod(0)
    try:
        ingest(folder, work, IngestSettings())
    finally:
        locked.chmod(0o644)
        closed.chmod(0o755)
    recs = _records(work)
    assert recs["locked.jpg"].status == "unreadable" and recs["closed/"].status == "unreadable"


def test_unlistable_photo_folder_is_one_input_error(
    tmp_path: Path, work: WorkDir, monkeypatch: pytest.MonkeyPatch
) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", LAT, LON)

    def deny(path: Any = ".") -> Any:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "scandir", deny)
    with pytest.raises(InputError, match="cannot list the photo folder"):
        ingest(folder, work, IngestSettings())


# -- PNG and TIFF -------------------------------------------------------------------------


def test_png_and_tiff_gps_are_read(
    tmp_path: Path, work: WorkDir, unchanged: Callable[..., None]
) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "p.png", -33.8568, 151.2153, 12.5, fmt="PNG", seed=1)
    make_photo(folder / "t.tif", 51.5007, -0.1246, 30.0, fmt="TIFF", seed=2)
    make_photo(folder / "T2.TIFF", 35.6586, 139.7454, None, fmt="TIFF", seed=3)
    Image.fromarray(np.zeros((48, 64, 3), np.uint8)).save(folder / "plain.png")
    unchanged(folder)
    ingest(folder, work, IngestSettings())
    recs = _records(work)
    png, tif, tif2 = recs["p.png"], recs["t.tif"], recs["T2.TIFF"]
    assert png.ok and png.gps_source == "exif"
    assert png.lat == pytest.approx(-33.8568, abs=1e-6)
    assert png.lon == pytest.approx(151.2153, abs=1e-6)
    assert png.alt == pytest.approx(12.5) and png.time == "2016-08-15T12:00:00"
    assert (png.make, png.focal_mm, png.width, png.height) == ("TestCam", 4.3, 64, 48)
    assert tif.ok and tif.lat == pytest.approx(51.5007, abs=1e-6)
    assert tif.lon == pytest.approx(-0.1246, abs=1e-6) and tif.alt == pytest.approx(30.0)
    assert tif2.ok and tif2.lon == pytest.approx(139.7454, abs=1e-6)
    assert recs["plain.png"].status == "no_gps"
    assert recs["plain.png"].reason == "no GPS tags in EXIF"


# -- stale results ------------------------------------------------------------------------


def test_photo_retagged_in_place_with_mtime_kept_is_reread(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    photo = make_photo(folder / "a.jpg", 30.1, -91.1, 20.0, seed=1)
    make_photo(folder / "b.jpg", 30.1, -91.2, 20.0, seed=2)
    work, settings = WorkDir(tmp_path / "out"), Settings()
    first = pipeline.stage_ingest(work, folder, settings)
    assert not first.skipped
    assert pipeline.stage_ingest(work, folder, settings).skipped
    before = os.stat(photo)
    # exiftool -P: the same file (inode) rewritten with a new GPS, the mtime put back.
    retagged = make_photo(tmp_path / "new.jpg", 30.2, -91.1, 20.0, seed=1).read_bytes()
    assert len(retagged) == before.st_size  # same size too: only ctime tells
    with open(photo, "r+b") as fh:
        fh.write(retagged)
    os.utime(photo, ns=(before.st_atime_ns, before.st_mtime_ns))
    after = os.stat(photo)
    assert (after.st_size, after.st_mtime_ns, after.st_ino) == (
        before.st_size,
        before.st_mtime_ns,
        before.st_ino,
    )
    again = pipeline.stage_ingest(work, folder, settings)
    assert not again.skipped
    assert _records(work)["a.jpg"].lat == pytest.approx(30.2, abs=1e-6)
    # A photo replaced by a rename (new inode, same size and mtime) is re-read too.
    (tmp_path / "new.jpg").unlink()
    replacement = make_photo(tmp_path / "c.jpg", 30.3, -91.1, 20.0, seed=1)
    os.utime(replacement, ns=(before.st_atime_ns, before.st_mtime_ns))
    os.replace(replacement, photo)
    assert not pipeline.stage_ingest(work, folder, settings).skipped
    assert _records(work)["a.jpg"].lat == pytest.approx(30.3, abs=1e-6)


def test_new_non_photo_file_and_new_link_change_the_key(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", LAT, LON, seed=1)
    work, settings = WorkDir(tmp_path / "out"), Settings()
    pipeline.stage_ingest(work, folder, settings)
    (folder / "gone.jpg").symlink_to(tmp_path / "missing.jpg")
    assert not pipeline.stage_ingest(work, folder, settings).skipped
    assert _records(work)["gone.jpg"].status == "unreadable"
    assert pipeline.stage_ingest(work, folder, settings).skipped


# -- header lies, pixel limit ------------------------------------------------------------


def _claim_size(jpeg: bytes, width: int, height: int) -> bytes:
    """The JPEG with its SOF0 header rewritten to claim ``width`` x ``height``."""
    at = jpeg.index(b"\xff\xc0")
    return jpeg[: at + 5] + struct.pack(">HH", height, width) + jpeg[at + 9 :]


def test_header_claiming_a_huge_image_is_unreadable(
    tmp_path: Path, work: WorkDir, unchanged: Callable[..., None]
) -> None:
    folder = tmp_path / "images"
    folder.mkdir()
    make_photo(folder / "good.jpg", LAT, LON, seed=1)
    liar = _claim_size(_photo_bytes(seed=2), 12000, 12000)
    assert len(liar) < 4000
    (folder / "liar.jpg").write_bytes(liar)
    huge = _claim_size(_photo_bytes(seed=3), 65000, 65000)  # over twice max_pixels
    (folder / "huge.jpg").write_bytes(huge)
    unchanged(folder)
    limit_before = Image.MAX_IMAGE_PIXELS
    ingest(folder, work, IngestSettings())
    assert limit_before == Image.MAX_IMAGE_PIXELS  # restored after ingest
    recs = _records(work)
    assert recs["liar.jpg"].status == "unreadable"
    assert "12000 x 12000" in (recs["liar.jpg"].reason or "")
    assert "forged header" in (recs["liar.jpg"].reason or "")
    assert recs["huge.jpg"].status == "unreadable"
    assert "ingest.max_pixels" in (recs["huge.jpg"].reason or "")
    assert recs["good.jpg"].ok


def test_max_pixels_setting(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", LAT, LON, seed=1, size=(64, 48))
    make_photo(folder / "b.jpg", LAT, LON + 1e-4, seed=2, size=(32, 24))
    work = WorkDir(tmp_path / "out")
    ingest(folder, work, IngestSettings(max_pixels=1000))
    recs = _records(work)
    assert recs["a.jpg"].status == "unreadable"
    assert "ingest.max_pixels" in (recs["a.jpg"].reason or "")
    assert recs["b.jpg"].ok
    result = CliRunner().invoke(
        cli, ["--set", "ingest.max_pixels=0", "ingest", str(folder), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 2 and "ingest.max_pixels" in result.output


def test_garbage_and_truncated_photos_of_every_format(tmp_path: Path, work: WorkDir) -> None:
    folder = tmp_path / "images"
    folder.mkdir()
    make_photo(folder / "good.jpg", LAT, LON, seed=1)
    for fmt, ext in (("JPEG", "jpg"), ("PNG", "png"), ("TIFF", "tif")):
        data = _photo_bytes(fmt=fmt, seed=5)
        (folder / f"half.{ext}").write_bytes(data[: len(data) // 2])
        (folder / f"head.{ext}").write_bytes(data[:40])
        (folder / f"noise.{ext}").write_bytes(np.random.default_rng(1).bytes(3000))
    ingest(folder, work, IngestSettings())
    recs = _records(work)
    for name, rec in recs.items():
        if name != "good.jpg":
            assert rec.status == "unreadable", (name, rec.reason)
            assert rec.reason


# -- EXIF GPS edge cases ------------------------------------------------------------------

#: TIFF field types -> bytes per value.
TYPE_SIZE = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 6: 1, 7: 1, 8: 2, 9: 4, 10: 8, 11: 4, 12: 8}


Entry = tuple[int, int, int, bytes]


def raw_exif(
    gps: list[Entry],
    gps_offset: int | None = None,
    ifd0: list[Entry] | None = None,
    exif: list[Entry] | None = None,
) -> bytes:
    """An ``Exif\\0\\0`` APP1 payload (little-endian TIFF) with exactly these
    ``(tag, type, count, payload)`` entries, however wrong they are: ``gps`` in the GPS IFD,
    ``ifd0`` in IFD0 (beside the GPS pointer), ``exif`` in an EXIF IFD.

    Payloads over 4 bytes go to a data area after the IFDs; ``gps_offset`` overrides the
    pointer to the GPS IFD (to point it anywhere)."""
    ifd0 = list(ifd0 or [])
    n0 = len(ifd0) + 1 + (exif is not None)
    ifd0_at = 8
    gps_at = ifd0_at + 2 + 12 * n0 + 4
    exif_at = gps_at + 2 + 12 * len(gps) + 4
    data_at = exif_at + (2 + 12 * len(exif) + 4 if exif is not None else 0)
    data = b""

    def block(entries: list[Entry]) -> bytes:
        nonlocal data
        out = struct.pack("<H", len(entries))
        for tag, typ, count, payload in entries:
            if len(payload) <= 4:
                value = payload.ljust(4, b"\0")
            else:
                value = struct.pack("<I", data_at + len(data))
                data += payload + (b"\0" if len(payload) % 2 else b"")
            out += struct.pack("<HHI", tag & 0xFFFF, typ & 0xFFFF, count & 0xFFFFFFFF) + value
        return out + struct.pack("<I", 0)

    pointer = gps_at if gps_offset is None else gps_offset
    pointers: list[Entry] = [(0x8825, 4, 1, struct.pack("<I", pointer & 0xFFFFFFFF))]
    if exif is not None:
        pointers.append((0x8769, 4, 1, struct.pack("<I", exif_at)))
    body = block(ifd0 + pointers) + block(gps) + (block(exif) if exif is not None else b"")
    return b"Exif\0\0" + b"II*\0" + struct.pack("<I", ifd0_at) + body + data


def rationals(*pairs: tuple[int, int], signed: bool = False) -> bytes:
    return b"".join(struct.pack("<ii" if signed else "<II", n, d) for n, d in pairs)


def dms_entry(tag: int, degrees: float) -> tuple[int, int, int, bytes]:
    d = int(degrees)
    m = int((degrees - d) * 60)
    s = round(((degrees - d) * 60 - m) * 60 * 10000)
    return (tag, 5, 3, rationals((d, 1), (m, 1), (s, 10000)))


GOOD = [(1, 2, 2, b"N\0"), dms_entry(2, 30.5), (3, 2, 2, b"W\0"), dms_entry(4, 91.25)]


def write_with_exif(path: Path, blob: bytes, fmt: str = "JPEG") -> Path:
    return make_photo(path, size=(32, 24), seed=len(blob), fmt=fmt, exif=blob)


@pytest.mark.parametrize(
    ("gps", "status", "fragment"),
    [
        (GOOD, "ok", None),
        ([GOOD[0], (2, 5, 3, rationals((0, 0), (0, 0), (0, 0))), *GOOD[2:]], "no_gps", "number"),
        (
            [GOOD[0], (2, 10, 3, rationals((-30, 1), (0, 1), (0, 1), signed=True)), *GOOD[2:]],
            "no_gps",
            "negative",
        ),
        ([GOOD[0], (2, 12, 1, struct.pack("<d", float("inf"))), *GOOD[2:]], "no_gps", "infinite"),
        ([GOOD[0], (2, 2, 6, b"30.5N\0"), *GOOD[2:]], "no_gps", "text"),
        ([GOOD[0], (2, 5, 5, rationals(*[(1, 1)] * 5)), *GOOD[2:]], "no_gps", "1-3 numbers"),
        ([GOOD[0], (2, 5, 3, b"\x08\0\0\0"), *GOOD[2:]], "no_gps", None),  # count past the end
        ([GOOD[0], (2, 5, 0, b""), *GOOD[2:]], "no_gps", None),
        ([*GOOD[:3]], "no_gps", "no latitude/longitude"),
        ([(1, 2, 2, b"X\0"), *GOOD[1:]], "no_gps", "GPSLatitudeRef"),
        ([GOOD[0], (2, 5, 3, rationals((200, 1), (0, 1), (0, 1))), *GOOD[2:]], "no_gps", "range"),
        ([*GOOD, (6, 5, 1, rationals((0, 0)))], "ok", "altitude left out"),
        ([*GOOD, (6, 12, 1, struct.pack("<d", float("-inf")))], "ok", "altitude left out"),
        ([*GOOD, (6, 2, 4, b"abc\0")], "ok", "altitude left out"),
        ([*GOOD, (5, 3, 7, b"\1\0")], "ok", None),  # altitude ref with a wrong count
        ([*GOOD, (7, 5, 3, rationals((99, 0), (1, 1), (1, 1)))], "ok", None),  # bad GPS time
        ([*GOOD, (29, 2, 11, b"2016:13:45\0")], "ok", None),  # bad GPS date
    ],
)
@pytest.mark.parametrize("fmt", ["JPEG", "PNG"])
def test_broken_gps_ifds_never_raise(
    tmp_path: Path,
    gps: list[tuple[int, int, int, bytes]],
    status: str,
    fragment: str | None,
    fmt: str,
) -> None:
    folder = tmp_path / "images"
    write_with_exif(folder / f"p.{fmt.lower()}", raw_exif(gps), fmt)
    work = WorkDir(tmp_path / "out")
    try:
        ingest(folder, work, IngestSettings())
    except InputError as exc:
        assert status != "ok" and "no usable photos" in str(exc)
    (rec,) = load_photos(work)
    assert rec.status == status, rec.reason
    if fragment:
        assert fragment in (rec.reason or ""), rec.reason
    if rec.ok:
        assert rec.lat == pytest.approx(30.5, abs=1e-6) and rec.lon == pytest.approx(-91.25)


def test_gps_pointer_anywhere_is_no_gps(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    for i, offset in enumerate([0, 3, 10_000, 0xFFFFFFFF]):
        write_with_exif(folder / f"p{i}.jpg", raw_exif(GOOD, gps_offset=offset))
    make_photo(folder / "good.jpg", LAT, LON, seed=9)
    work = WorkDir(tmp_path / "out")
    ingest(folder, work, IngestSettings())
    for name, rec in _records(work).items():
        assert rec.status == ("ok" if name == "good.jpg" else "no_gps"), (name, rec.reason)


# -- training paths -------------------------------------------------------------------------


def test_ladi_paths_must_stay_inside_the_root(tmp_path: Path) -> None:
    root = tmp_path / "root"
    secret = tmp_path / "secret.jpg"
    Image.new("RGB", (40, 30), (9, 9, 9)).save(secret)
    urls = [f"https://ladi.s3.amazonaws.com/Images/IMG_{i}.jpg" for i in range(6)]
    for url in urls:
        key = url.split(".com/", 1)[1]
        (root / key).parent.mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (40, 30), (0, 0, 200)).save(root / key)
    (root / "Images" / "link_out.jpg").symlink_to(secret)
    tsv = tmp_path / "responses.tsv"
    tsv.write_text(
        "img_url\tWorkerId\tAnswer\n"
        + "".join(f"{u}\tW{j}\t['damage:flood/water']\n" for u in urls for j in range(2))
    )
    meta = tmp_path / "meta.csv"
    meta.write_text(
        "url,s3_path,local_path\n"
        f"{urls[0]},,../secret.jpg\n"
        f"{urls[1]},,{secret}\n"
        f"{urls[2]},s3://ladi/../../secret.jpg,\n"
        f"{urls[3]},/../../secret.jpg,\n"
        f"{urls[4]},,Images/link_out.jpg\n"
        f"{urls[5]},,Images/IMG_5.jpg\n"
    )
    ds = datasets.load_ladi(tsv, root, meta)
    assert ds.source["paths_outside_root"] == 5
    assert [s.path for s in ds.samples] == [root / "Images" / "IMG_5.jpg"]
    for s in ds.samples:
        assert s.path.resolve().is_relative_to(root.resolve())


def test_floodnet_ids_must_stay_inside_the_root(tmp_path: Path) -> None:
    root = tmp_path / "floodnet"
    (root / "images").mkdir(parents=True)
    Image.new("RGB", (40, 30)).save(tmp_path / "secret.jpg")
    Image.new("RGB", (40, 30)).save(root / "images" / "7.jpg")
    Image.new("RGB", (40, 30)).save(root / "labels.jpg")
    (root / "labels.csv").write_text(
        f"image_id,flooded\n../../secret,1\n{tmp_path / 'secret'},1\n../labels,0\n,1\n7,0\n"
    )
    ds = datasets.load_floodnet(root)
    assert ds.source["paths_outside_root"] == 4
    assert [s.path for s in ds.samples] == [root / "images" / "7.jpg"]


def test_later_stages_accept_what_ingest_accepted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Pillow's decompression-bomb limit follows ingest.max_pixels: a photo ingest accepted is
    never refused by a later stage's Pillow (here with Pillow's limit made tiny)."""
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", LAT, LON, seed=1, size=(64, 48))
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)
    work = WorkDir(tmp_path / "out")
    ingest(folder, work, IngestSettings(max_pixels=5000))
    assert Image.MAX_IMAGE_PIXELS == 1000  # ingest restores it after reading
    assert [p.image for p in usable_photos(work)] == ["a.jpg"]
    assert Image.MAX_IMAGE_PIXELS == 64 * 48  # raised for the photos accepted
    with Image.open(folder / "a.jpg") as im:
        im.load()


def test_deep_folder_tree_has_no_depth_limit(tmp_path: Path, work: WorkDir) -> None:
    """1200 nested folders (deeper than Python's recursion limit) are scanned."""
    folder = tmp_path / "images"
    deep = os.fsencode(folder)
    os.makedirs(deep)
    fd = os.open(deep, os.O_RDONLY)
    try:
        for _ in range(1200):  # relative steps: the full path would pass PATH_MAX
            os.mkdir("d", dir_fd=fd)
            nxt = os.open("d", os.O_RDONLY, dir_fd=fd)
            os.close(fd)
            fd = nxt
        with open(os.open("a.jpg", os.O_WRONLY | os.O_CREAT, 0o644, dir_fd=fd), "wb") as fh:
            fh.write(_photo_bytes())
    finally:
        os.close(fd)
    make_photo(folder / "top.jpg", LAT, LON + 1e-3, seed=4)
    try:
        ingest(folder, work, IngestSettings())
    finally:
        # Python 3.11's shutil.rmtree (pytest's tmp_path clean-up) recurses per level.
        subprocess.run(["rm", "-rf", "--", os.path.join(deep, b"d")], check=True)
    recs = _records(work)
    assert recs["top.jpg"].ok
    assert len(recs) == 2
    (deep_rec,) = (r for n, r in recs.items() if n != "top.jpg")
    assert deep_rec.image.count("/") == 1200
