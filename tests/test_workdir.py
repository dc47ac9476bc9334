"""WorkDir: atomic writes, stage markers, keys and invalidation."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from damagemap.errors import InputError
from damagemap.workdir import STAGES, WorkDir, downstream_of


def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".tmp" in p.name]


def test_atomic_write_replaces_and_leaves_no_temp(work: WorkDir) -> None:
    target = work.root / "a.json"
    work.write_json(target, {"v": 1})
    work.write_json(target, {"v": 2})
    assert json.loads(target.read_text()) == {"v": 2}
    work.write_text(work.root / "sub" / "b.txt", "hello")  # parent folders are created
    assert (work.root / "sub" / "b.txt").read_text() == "hello"
    assert _leftovers(work.root) == []


def test_writer_that_raises_leaves_the_old_file(work: WorkDir) -> None:
    target = work.root / "data.bin"
    work.write_bytes(target, b"old content")

    class Boom(Exception):
        pass

    with pytest.raises(Boom), work.atomic_path(target) as tmp:
        tmp.write_bytes(b"half of the new")
        raise Boom
    assert target.read_bytes() == b"old content"
    assert _leftovers(work.root) == []

    fresh = work.root / "never.json"
    with pytest.raises(Boom), work.atomic_path(fresh) as tmp:
        tmp.write_text("{")
        raise Boom
    assert not fresh.exists()
    assert _leftovers(work.root) == []


def test_json_with_nan_is_refused_before_writing(work: WorkDir) -> None:
    target = work.root / "x.json"
    work.write_json(target, {"ok": True})
    with pytest.raises(ValueError):
        work.write_json(target, {"bad": float("nan")})
    assert json.loads(target.read_text()) == {"ok": True}
    assert _leftovers(work.root) == []


def test_atomic_path_keeps_suffix_and_handles_folders(work: WorkDir) -> None:
    target = work.root / "layer.gpkg"
    with work.atomic_path(target) as tmp:
        assert tmp.suffix == ".gpkg" and not tmp.exists()  # GDAL refuses existing files
        tmp.write_bytes(b"x")
    assert target.read_bytes() == b"x"
    folder = work.root / "db.gdb"
    for content in (b"1", b"2"):
        with work.atomic_path(folder) as tmp:
            tmp.mkdir()
            (tmp / "f").write_bytes(content)
    assert (folder / "f").read_bytes() == b"2"
    assert _leftovers(work.root) == []


def test_read_json_errors(work: WorkDir) -> None:
    with pytest.raises(InputError, match="not found"):
        work.read_json(work.root / "missing.json")
    (work.root / "bad.json").write_text("{")
    with pytest.raises(InputError, match="not valid JSON"):
        work.read_json(work.root / "bad.json")


def test_missing_output_folder_without_create(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        WorkDir(tmp_path / "nope", create=False)
    assert not (tmp_path / "nope").exists()


def test_stage_markers(work: WorkDir) -> None:
    assert work.marker("ingest") is None and not work.is_done("ingest", "k")
    work.mark_done("ingest", "k1", {"ok": 3})
    assert work.is_done("ingest", "k1") and not work.is_done("ingest", "k2")
    marker = work.marker("ingest")
    assert marker is not None and marker["summary"] == {"ok": 3} and marker["stage"] == "ingest"
    work.stage_marker("detect").write_text("{broken")  # a damaged marker means not done
    assert work.marker("detect") is None


def test_stage_key_depends_on_dependencies(work: WorkDir) -> None:
    before = work.stage_key("detect", "own")
    work.mark_done("ingest", "ingest-key-1")
    one = work.stage_key("detect", "own")
    work.mark_done("ingest", "ingest-key-2")
    two = work.stage_key("detect", "own")
    assert len({before, one, two}) == 3
    assert work.stage_key("detect", "other") != two


def test_downstream_order() -> None:
    assert downstream_of("ingest") == list(STAGES)
    assert downstream_of("detect") == ["detect", "localize", "evaluate", "report"]
    assert downstream_of("georeference") == ["georeference", "localize", "evaluate", "report"]
    assert downstream_of("evaluate") == ["evaluate"]


def test_invalidate_cascades(work: WorkDir) -> None:
    for stage in STAGES:
        work.mark_done(stage, f"{stage}-key")
    work.invalidate("georeference")
    remaining = {s for s in STAGES if work.marker(s) is not None}
    assert remaining == {"ingest", "detect"}
    work.invalidate("ingest")
    assert all(work.marker(s) is None for s in STAGES)
    work.invalidate("ingest")  # nothing left to remove: still fine


def test_paths_are_inside_the_root(work: WorkDir) -> None:
    assert work.images_geojson == work.root / "images.geojson"
    assert work.mask_png("IMG_1.jpg") == work.masks_dir / "IMG_1.png"
    assert work.mask_png("sub/IMG_1.jpg").parent == work.masks_dir  # unique: see mask_name
    assert work.cam_overlay("sub/IMG_1.jpg").parent == work.cam_dir


# -- damagemap.digest: the one hashing helper ----------------------------------------------------


def test_file_digest_is_sha256_of_the_bytes_and_refuses_what_is_not_a_file(tmp_path: Path) -> None:
    import hashlib
    import io
    import os

    from damagemap.digest import file_digest, stream_digest

    data = os.urandom(3 * 1024 + 7)
    path = tmp_path / "model.safetensors"
    path.write_bytes(data)
    expected = hashlib.sha256(data).hexdigest()
    assert file_digest(path) == expected
    assert file_digest(path, chunk=1000) == expected  # chunking never changes the digest
    stream = io.BytesIO(b"head" + data)
    stream.read(4)
    assert stream_digest(stream, chunk=999) == expected  # hashes what is left to read
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    for not_a_file in (tmp_path, tmp_path / "missing", fifo):  # a FIFO would block for ever
        with pytest.raises(InputError, match="is not a regular file"):
            file_digest(not_a_file)
