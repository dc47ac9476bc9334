"""SfM features are a function of the input: the same photos give the same database ids.

COLMAP's extractor threads write each photo when it is done, so with two threads the image ids
came out in completion order and changed from run to run, and with them the pairs, the view
ranges and the models. ``sfm._canonical_ids`` renumbers the database in extraction order;
these tests extract the suite's simulated flight twice, scramble and restore a database, and
run the whole georeference on a renumbered one.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pycolmap
import pytest

from conftest import SmallFlight
from damagemap.config import GeoreferenceSettings
from damagemap.georeference import georeference, sfm
from damagemap.ingest import PhotoRecord, usable_photos
from damagemap.workdir import SFM_DATABASE, WorkDir
from helpers import invoke

#: As helpers.FAST_SFM: small SIFT images and both threads (the case that raced).
FAST = {"num_threads": 2, "sift_max_image_size": 600}


@pytest.fixture(scope="module")
def flight(small_flight: SmallFlight, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An ingested OUT of the session's simulated flight (its images.geojson)."""
    out = tmp_path_factory.mktemp("determinism") / "out"
    result = invoke("-q", "ingest", small_flight.images, "--out", out)
    assert result.exit_code == 0, result.output
    return out


def extract(folder: Path, images: Path, photos: list[PhotoRecord]) -> Path:
    db_path = folder / SFM_DATABASE
    folder.mkdir(parents=True)
    sfm._extract(db_path, images, photos, GeoreferenceSettings(**FAST))
    return db_path


def contents(db_path: Path) -> dict[str, Any]:
    """Per photo name: its ids, its frame's images, keypoints, descriptors and pose prior."""
    db = pycolmap.Database.open(db_path)
    try:
        images = db.read_all_images()
        name_of = {im.image_id: im.name for im in images}
        priors = {
            name_of[p.corr_data_id.id]: (p.pose_prior_id, p.position.tolist())
            for p in db.read_all_pose_priors()
        }
        return {
            "cameras": sorted(str(c) for c in db.read_all_cameras()),
            "rigs": sorted(str(r) for r in db.read_all_rigs()),
            "frames": db.num_frames(),
            "images": {
                im.name: (
                    im.image_id,
                    im.camera_id,
                    im.frame_id,
                    sorted(d.id for d in db.read_frame(im.frame_id).data_ids),
                    db.read_keypoints(im.image_id).tobytes(),
                    db.read_descriptors(im.image_id).data.tobytes(),
                    priors.get(im.name),  # (id, position) from the EXIF GPS
                )
                for im in images
            },
        }
    finally:
        db.close()


def ids(found: dict[str, Any]) -> dict[str, int]:
    return {name: row[0] for name, row in found["images"].items()}


def test_two_extractions_with_two_threads_give_the_same_ids_and_features(
    small_flight: SmallFlight, flight: Path, tmp_path: Path
) -> None:
    photos = usable_photos(WorkDir(flight, create=False))
    assert len(photos) == 8
    first = contents(extract(tmp_path / "a", small_flight.images, photos))
    second = contents(extract(tmp_path / "b", small_flight.images, photos))
    # One camera group: the ids follow the photos (capture) order; each photo is its frame.
    assert ids(first) == {p.image: i for i, p in enumerate(photos, start=1)}
    assert all(row[2] == row[0] and row[3] == [row[0]] for row in first["images"].values())
    assert first == second


def test_a_scrambled_database_is_renumbered_in_extraction_order(
    small_flight: SmallFlight, flight: Path, tmp_path: Path
) -> None:
    photos = usable_photos(WorkDir(flight, create=False))
    names = [p.image for p in photos]
    original = extract(tmp_path / "a", small_flight.images, photos)
    db_path = tmp_path / "b" / SFM_DATABASE
    db_path.parent.mkdir()
    shutil.copy2(original, db_path)
    assert sfm._canonical_ids(db_path, names[::-1])
    scrambled = contents(db_path)
    assert ids(scrambled) == {n: i for i, n in enumerate(names[::-1], start=1)}
    # Everything but the ids travelled with its photo.
    before = contents(original)
    for name, row in scrambled["images"].items():
        assert row[3] == [row[2]] and row[4:6] == before["images"][name][4:6]
        assert row[6][1] == before["images"][name][6][1]
    assert sfm._canonical_ids(db_path, names)
    assert contents(db_path) == before
    # Already in order: left as it is (a rewrite is a new file); no temporary file left.
    inode = db_path.stat().st_ino
    assert not sfm._canonical_ids(db_path, names)
    assert db_path.stat().st_ino == inode
    assert sorted(p.name for p in db_path.parent.iterdir()) == [SFM_DATABASE]


def test_georeference_runs_on_a_renumbered_database(
    small_flight: SmallFlight, flight: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = sfm._canonical_ids
    rewrites: list[bool] = []

    def scrambled_then_canonical(db_path: Path, names: list[str]) -> bool:
        # Whatever order the threads finished in: two rewrites, the second one kept.
        rewrites.append(real(db_path, names[::-1]))
        rewrites.append(real(db_path, names))
        return rewrites[-1]

    monkeypatch.setattr(sfm, "_canonical_ids", scrambled_then_canonical)
    out = tmp_path / "out"
    shutil.copytree(flight, out)
    work = WorkDir(out)
    summary = georeference(work, small_flight.images, GeoreferenceSettings(**FAST))
    assert rewrites == [True, True]
    assert summary["registered"] >= 6, summary
    (features,) = work.sfm_dir.glob("features-*")
    photos = usable_photos(work)
    assert ids(contents(features / SFM_DATABASE)) == {
        p.image: i for i, p in enumerate(photos, start=1)
    }


def test_two_georeference_runs_give_the_same_footprints(
    small_flight: SmallFlight, flight: Path, tmp_path: Path
) -> None:
    """From the photos to the footprints, twice in fresh folders: byte-identical footprints
    (ids in order; one matching and one mapper thread: ``georeference.match_num_threads``,
    ``mapper_num_threads``)."""
    defaults = GeoreferenceSettings()
    assert defaults.match_num_threads == defaults.mapper_num_threads == 1
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        shutil.copytree(flight, out)
        work = WorkDir(out)
        georeference(work, small_flight.images, GeoreferenceSettings(**FAST))
        runs.append(work.footprints_geojson.read_bytes())
    assert runs[0] == runs[1]
