"""Bad input through the real CLI: a clear one-line error (exit 2, no traceback) or a run
that succeeds and records the reason; never a modified input, never a half-written file.

Complements test_cli.py (ingest-level errors), test_ingest.py (per-photo reasons),
test_evaluate.py (reference handling in the library) and test_run_resume.py (resume).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pyogrio
import pytest
from click.testing import Result

from damagemap.workdir import _tmp_beside
from helpers import (
    assert_one_line_error,
    invoke,
    make_photo,
    noise_photo,
    tree_digest,
    truncate,
    write_polygon_geojson,
)

LAT, LON = 30.45, -91.19
FAST = ["--set", "georeference.sift_max_image_size=400", "--set", "georeference.num_threads=2"]


def leftover_temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp" in p.name]


def images_by_name(out: Path) -> dict[str, dict[str, object]]:
    features = json.loads((out / "images.geojson").read_text())["features"]
    return {f["properties"]["image"]: f["properties"] for f in features}


# -- folders with no usable photo -----------------------------------------------------------


def test_run_on_an_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("not a photo")
    result = invoke("run", tmp_path / "empty", "--out", tmp_path / "out")
    assert_one_line_error(result, "no photos")
    assert tree_digest(tmp_path / "empty") == {
        "notes.txt": tree_digest(tmp_path / "empty")["notes.txt"]
    }


def test_run_on_only_corrupt_photos(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    folder.mkdir()
    (folder / "garbage.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a JPEG")
    truncate(make_photo(folder / "cut.jpg", LAT, LON, 300.0, size=(320, 240)), 0.5)
    before = tree_digest(folder)
    out = tmp_path / "out"
    result = invoke("run", folder, "--out", out)
    line = assert_one_line_error(result, "no usable photos")
    assert "2 unreadable" in line and "images.geojson" in line
    recs = images_by_name(out)
    assert {n: r["status"] for n, r in recs.items()} == {
        "garbage.jpg": "unreadable",
        "cut.jpg": "unreadable",
    }
    assert all(r["reason"] for r in recs.values())
    assert tree_digest(folder) == before
    assert not (out / ".stages" / "ingest.json").exists()  # a failed stage is not "done"


@pytest.mark.parametrize("ladi", [False, True])
def test_run_on_photos_without_gps(tmp_path: Path, ladi: bool) -> None:
    folder = tmp_path / "images"
    make_photo(folder / "a.jpg", seed=1)
    make_photo(folder / "b.jpg", seed=2)
    out = tmp_path / "out"
    args: list[str | Path] = ["run", folder, "--out", out]
    if ladi:
        # A LADI CSV that lists other photos only.
        csv = tmp_path / "meta.csv"
        csv.write_text(
            "url,gps_lat,gps_lon,gps_alt,timestamp\n"
            "https://x/y/other.jpg,30.5,-91.1,500,2016-08-15 10:00:00\n"
        )
        args += ["--ladi-metadata", csv]
    line = assert_one_line_error(invoke(*args), "no usable photos")
    assert "2 no_gps" in line
    if not ladi:
        assert "--ladi-metadata" in line  # the fix is named
    reasons = {n: str(r["reason"]) for n, r in images_by_name(out).items()}
    assert set(reasons) == {"a.jpg", "b.jpg"}
    for reason in reasons.values():
        assert "no GPS" in reason
        assert ("not listed in the LADI metadata" in reason) == ladi


# -- a run that succeeds with bad photos in it ----------------------------------------------


@dataclass
class MixedRun:
    folder: Path
    out: Path
    before: dict[str, str]
    result: Result


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> MixedRun:
    """Three GPS photos that overlap nothing, one corrupt photo, one without GPS."""
    root = tmp_path_factory.mktemp("mixed")
    folder = root / "images"
    for i in range(3):
        noise_photo(folder / f"n{i}.jpg", LAT + 0.01 * i, LON, seed=i)
    truncate(noise_photo(folder / "corrupt.jpg", LAT, LON + 0.01, seed=10), 0.4)
    noise_photo(folder / "nogps.jpg", None, None, seed=11)
    before = tree_digest(folder)
    out = root / "out"
    return MixedRun(folder, out, before, invoke(*FAST, "run", folder, "--out", out))


def test_mixed_run_succeeds_and_lists_the_bad_photos(mixed: MixedRun) -> None:
    assert mixed.result.exit_code == 0, mixed.result.output
    recs = images_by_name(mixed.out)
    assert recs["corrupt.jpg"]["status"] == "unreadable"
    assert "truncated" in str(recs["corrupt.jpg"]["reason"])
    assert recs["nogps.jpg"]["status"] == "no_gps"
    assert "no GPS" in str(recs["nogps.jpg"]["reason"])
    assert all(recs[f"n{i}.jpg"]["status"] == "ok" for i in range(3))
    # The GPKG photos layer keeps every photo, the bad ones with their status.
    _, _, _, fields = pyogrio.raw.read(mixed.out / "damagemap.gpkg", layer="photos")
    info = pyogrio.read_info(mixed.out / "damagemap.gpkg", layer="photos")
    columns = dict(zip(info["fields"], fields, strict=True))
    assert sorted(zip(columns["image"], columns["status"], strict=True)) == [
        ("corrupt.jpg", "unreadable"),
        ("n0.jpg", "ok"),
        ("n1.jpg", "ok"),
        ("n2.jpg", "ok"),
        ("nogps.jpg", "no_gps"),
    ]


def test_photos_that_overlap_nothing_are_recorded(mixed: MixedRun) -> None:
    assert mixed.result.exit_code == 0, mixed.result.output
    georef = json.loads((mixed.out / "georeference.json").read_text())
    status = {e["image"]: (e["status"], e.get("reason")) for e in georef["images"]}
    for i in range(3):
        assert status[f"n{i}.jpg"][0] == "no_overlap"
        assert "overlap" in str(status[f"n{i}.jpg"][1])
    # localize and the GPKG carry SfM's reason, not a generic "not registered".
    marker = json.loads((mixed.out / ".stages" / "localize.json").read_text())
    assert marker["summary"]["footprint_status"] == {"no_overlap": 3}
    info = pyogrio.read_info(mixed.out / "damagemap.gpkg", layer="photos")
    _, _, _, fields = pyogrio.raw.read(mixed.out / "damagemap.gpkg", layer="photos")
    columns = dict(zip(info["fields"], fields, strict=True))
    by_image = dict(zip(columns["image"], columns["footprint_status"], strict=True))
    assert [by_image[f"n{i}.jpg"] for i in range(3)] == ["no_overlap"] * 3
    assert (mixed.out / "map.html").is_file()
    assert "no georeferenced photo" in mixed.result.stderr  # said, not silent


def test_mixed_run_never_touches_the_photo_folder(mixed: MixedRun) -> None:
    assert mixed.result.exit_code == 0, mixed.result.output
    assert tree_digest(mixed.folder) == mixed.before
    assert leftover_temporaries(mixed.out) == []


def test_references_for_a_run_without_footprints(mixed: MixedRun, tmp_path: Path) -> None:
    ring = [[LON, LAT], [LON + 0.01, LAT], [LON, LAT + 0.01], [LON, LAT]]
    ref = write_polygon_geojson(tmp_path / "ref.geojson", ring)
    result = invoke("evaluate", mixed.out, "--reference", ref)
    assert result.exit_code == 0, result.output
    doc = json.loads((mixed.out / "evaluation.json").read_text())
    # Nothing was georeferenced: nothing to score, and evaluation.json says why.
    for estimate in ("cam", "footprints"):
        assert doc[estimate]["precision"] is None and doc[estimate]["recall"] is None
        assert "empty estimate" in doc[estimate]["reason"]


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (b"\xff\xd8\xff\xe0 a JPEG, not a vector file", "cannot read reference"),
        (b"url,gps_lat\nx,1\n", "no coordinate reference system"),
    ],
    ids=["jpeg", "csv"],
)
def test_non_vector_reference(
    mixed: MixedRun, tmp_path: Path, content: bytes, fragment: str
) -> None:
    ref = tmp_path / ("ref.jpg" if content.startswith(b"\xff") else "ref.csv")
    ref.write_bytes(content)
    before = tree_digest(mixed.out)
    assert_one_line_error(invoke("evaluate", mixed.out, "--reference", ref), fragment)
    after = tree_digest(mixed.out)
    # No output is replaced or half written, and the refused reference is not recorded as
    # this run's (only the finished-evaluation marker may go: that stage is not done).
    changed = {k for k in set(before) | set(after) if before.get(k) != after.get(k)}
    assert changed <= {".stages/evaluate.json"}, changed
    assert ref.name not in (mixed.out / "run.json").read_text()
    assert leftover_temporaries(mixed.out) == []


def test_run_with_an_unreadable_reference_fails_before_any_stage(tmp_path: Path) -> None:
    folder = tmp_path / "images"
    noise_photo(folder / "n0.jpg", LAT, LON, seed=0)
    ref = tmp_path / "flood.geojson"
    ref.write_text("{")
    out = tmp_path / "out"
    result = invoke("run", folder, "--out", out, "--reference", ref)
    assert_one_line_error(result, "cannot read reference")
    assert not (out / "images.geojson").exists()  # no stage ran (SfM would take hours)
    boundary = tmp_path / "boundary.csv"
    boundary.write_text("a,b\n1,2\n")
    empty = tmp_path / "empty.geojson"
    empty.write_text('{"type": "FeatureCollection", "features": []}')
    result = invoke("run", folder, "--out", out, "--reference", empty)
    assert_one_line_error(result, "has no polygons")
    assert not (out / "images.geojson").exists()
    good = tmp_path / "good.geojson"
    good.write_text(
        '{"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {},'
        ' "geometry": {"type": "Polygon", "coordinates": [[[0, 0], [1, 0], [0, 1], [0, 0]]]}}]}'
    )
    result = invoke("run", folder, "--out", out, "--reference", good, "--boundary", boundary)
    assert_one_line_error(result, "boundary")
    assert not (out / "images.geojson").exists()


# -- bad detections -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        ("{not json", "is not valid JSON"),
        ('[{"image": "n0.jpg"}]', "not a valid detections file"),
        (
            json.dumps({"images": [{"image": "n0.jpg", "probability": "high"}]}),
            "probability must be a number",
        ),
        (
            json.dumps(
                {
                    "images": [
                        {
                            "image": "elsewhere.jpg",
                            "probability": 0.9,
                            "is_damage": True,
                            "width": 320,
                            "height": 240,
                            "polygons": [],
                        }
                    ]
                }
            ),
            "elsewhere.jpg",
        ),
    ],
    ids=["not-json", "not-an-object", "bad-field", "unknown-photo"],
)
def test_bad_detections_file(tmp_path: Path, content: str, fragment: str) -> None:
    folder = tmp_path / "images"
    noise_photo(folder / "n0.jpg", LAT, LON, seed=0)
    det = tmp_path / "det.json"
    det.write_text(content)
    out = tmp_path / "out"
    assert_one_line_error(invoke("run", folder, "--out", out, "--detections", det), fragment)
    assert not (out / ".stages" / "detect.json").exists()
    assert not (out / "detections.json").exists()
    assert leftover_temporaries(out) == []


# -- bad settings -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "toml", "fragment"),
    [
        (["--set", "georeference.sift_max_image_size=abc"], None, "must be an integer"),
        (["--set", "georeference.sift_max_image_size=50"], None, "must be >= 200"),
        (["--set", "georeference.no_such_key=1"], None, "no_such_key"),
        (["--set", "nosuch.key=1"], None, "unknown setting nosuch"),
        (["--set", "novalue"], None, "section.key=value"),
        ([], "[georeference\nmapper = 'incremental'\n", "invalid TOML"),
        ([], "[georeference]\nmapper = 'magic'\n", "georeference.mapper"),
        ([], "georeference = 5\n", "georeference"),
    ],
    ids=[
        "not-int",
        "too-small",
        "unknown-key",
        "unknown-section",
        "no-equals",
        "toml-syntax",
        "toml-choice",
        "toml-not-table",
    ],
)
def test_bad_settings_fail_before_writing(
    tmp_path: Path, args: list[str], toml: str | None, fragment: str
) -> None:
    folder = tmp_path / "images"
    noise_photo(folder / "n0.jpg", LAT, LON, seed=0)
    if toml is not None:
        (tmp_path / "bad.toml").write_text(toml)
        args = [*args, "--config", str(tmp_path / "bad.toml")]
    out = tmp_path / "out"
    assert_one_line_error(invoke(*args, "run", folder, "--out", out), fragment)
    assert not out.exists()  # nothing is written with settings that do not parse


# -- evaluate where no run finished -------------------------------------------------------


def test_evaluate_on_a_folder_that_never_ran(tmp_path: Path) -> None:
    ref = tmp_path / "ref.geojson"
    ref.write_text('{"type": "FeatureCollection", "features": []}')
    never = tmp_path / "never"
    never.mkdir()
    assert_one_line_error(invoke("evaluate", never, "--reference", ref), "no finished run")
    assert list(never.iterdir()) == []  # nothing written into a folder that is not a run
    # The photo folder given by mistake as OUT: refused, untouched.
    photos = tmp_path / "photos"
    noise_photo(photos / "n0.jpg", LAT, LON, seed=0)
    before = tree_digest(photos)
    assert_one_line_error(invoke("evaluate", photos, "--reference", ref), "damagemap run")
    assert tree_digest(photos) == before


def test_interrupted_run_leaves_no_half_written_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C while the GPKG is being written: one line, exit 130, no temporary left; the
    temporaries a SIGKILL would leave are removed by the resumed run."""
    import damagemap.gis

    real = damagemap.gis._write_all

    def interrupted(tmp: Path, layers: list[object], driver: str, crs: str) -> None:
        real(tmp, layers[:1], driver, crs)  # type: ignore[arg-type]
        assert leftover_temporaries(tmp.parent)  # the half-written GPKG exists ...
        raise KeyboardInterrupt

    folder = tmp_path / "images"
    for i in range(2):
        noise_photo(folder / f"n{i}.jpg", LAT + 0.01 * i, LON, seed=i)
    out = tmp_path / "out"
    monkeypatch.setattr(damagemap.gis, "_write_all", interrupted)
    result = invoke(*FAST, "run", folder, "--out", out)
    assert result.exit_code == 130, result.output
    assert "Traceback" not in result.output
    assert "rerun the same command to resume" in result.stderr
    assert leftover_temporaries(out) == []  # ... and is gone
    assert not (out / "damagemap.gpkg").exists()
    assert not (out / ".stages" / "localize.json").exists()
    monkeypatch.undo()
    # What a SIGKILL (no cleanup possible) leaves: temporaries named as atomic writes make them.
    gpkg_tmp = _tmp_beside(out / "damagemap.gpkg")
    orphans = [
        _tmp_beside(out / "detections.json"),
        _tmp_beside(out / "masks" / "n0.png"),
        gpkg_tmp,
        gpkg_tmp.with_name(gpkg_tmp.name + "-journal"),
    ]
    sfm_tmp = _tmp_beside(out / "sfm" / "cache-0123456789abcdef")
    sfm_tmp.unlink()
    (sfm_tmp / "models").mkdir(parents=True)
    (sfm_tmp / "database.db").write_bytes(b"half a database")
    for orphan in orphans:
        orphan.touch()
    assert len(leftover_temporaries(out)) >= len(orphans) + 1
    again = invoke(*FAST, "run", folder, "--out", out)
    assert again.exit_code == 0, again.output
    assert "georeference (cached):" in again.stdout and "localize:" in again.stdout
    assert pyogrio.list_layers(out / "damagemap.gpkg").size > 0
    assert leftover_temporaries(out) == []  # the resumed run removed every orphan


def test_stale_temporary_sweep_spares_other_files(tmp_path: Path) -> None:
    from damagemap.workdir import WorkDir

    work = WorkDir(tmp_path / "out")
    keep = [
        work.root / ".stages" / "ingest.json",
        work.root / ".hidden_notes.txt",
        work.root / "masks" / "IMG_0001.png",
        work.root / "user.tmp.json",
        work.root / "sfm" / "cache-0123" / ".inside.abcd1234.tmp.db",  # too deep: not OUT's
    ]
    for path in keep:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("keep")
    stale = [_tmp_beside(work.root / "report.json"), _tmp_beside(work.root / "cam" / "a.jpg.jpg")]
    removed = work.remove_stale_temporaries()
    assert sorted(removed) == sorted(stale)
    assert all(p.exists() for p in keep) and not any(p.exists() for p in stale)
