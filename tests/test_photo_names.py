"""Photo names that COLMAP's text files split on (spaces, '#', leading dashes) or that are not
ASCII still register: structure from motion knows them by safe aliases and every result that
leaves ``damagemap.georeference.sfm`` carries the real names."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from damagemap.config import GeoreferenceSettings, IngestSettings
from damagemap.georeference import georeference
from damagemap.georeference.sfm import colmap_names
from damagemap.ingest import PhotoRecord, ingest
from damagemap.simulate import FlightSpec, simulate_flight
from damagemap.workdir import WorkDir
from helpers import SMALL_FLIGHT

#: Real names a user's folder may hold: each breaks a whitespace-split line, starts a comment
#: in COLMAP's pair lists, looks like an option, or is not ASCII.
HOSTILE = [
    "flight 1 photo.jpg",
    "# first.jpg",
    "--help.jpg",
    "-r photo.JPG",
    "café über 写真.jpg",
    "$HOME & (1).jpg",
    "a  double  space.jpeg",
    "plain_name.jpg",
]


def _record(name: str) -> PhotoRecord:
    return PhotoRecord(image=name, status="ok")


def test_aliases_are_safe_deterministic_and_keep_plain_names():
    plain = ["IMG_0001.jpg", "sub/dir/DSC-2.JPG", "a.b+c.tif"]
    names = colmap_names([_record(n) for n in [*plain, *HOSTILE]])
    for n in plain + ["plain_name.jpg"]:
        assert names[n] == n  # plain names are their own alias: old caches stay valid
    aliases = list(names.values())
    assert len(set(aliases)) == len(aliases)
    for real in HOSTILE[:-1]:
        alias = names[real]
        assert alias != real and alias.isascii() and alias[0] not in "-#"
        assert not any(c.isspace() for c in alias)
    # Deterministic, and independent of which other photos are in the set (tiles, subsets).
    again = colmap_names([_record(n) for n in reversed(HOSTILE)])
    assert all(again[n] == names[n] for n in HOSTILE)
    assert names["-r photo.JPG"].endswith(".jpg")


def test_alias_that_matches_a_real_name_is_disambiguated():
    hostile = "x y.jpg"
    alias = colmap_names([_record(hostile)])[hostile]
    names = colmap_names([_record(alias), _record(hostile)])
    assert names[alias] == alias and names[hostile] != alias
    assert len(set(names.values())) == 2


def _georeference(images: Path, out: Path) -> tuple[dict[str, str], dict[str, object]]:
    work = WorkDir(out)
    ingest(images, work, IngestSettings())
    summary = georeference(work, images, GeoreferenceSettings(sift_max_image_size=600))
    doc = json.loads(work.georeference_json.read_text(encoding="utf-8"))
    return {i["image"]: i["status"] for i in doc["images"]}, summary


@pytest.mark.slow
def test_hostile_names_register_like_plain_names(tmp_path):
    sim = tmp_path / "sim"
    simulate_flight(sim, FlightSpec(**{**SMALL_FLIGHT, "images": len(HOSTILE)}))  # type: ignore[arg-type]
    photos = sorted((sim / "images").glob("*.jpg"))
    assert len(photos) == len(HOSTILE)
    renamed = tmp_path / "renamed"
    renamed.mkdir()
    real_of: dict[str, str] = {}
    for src, name in zip(photos, HOSTILE, strict=True):
        shutil.copy2(src, renamed / name)
        real_of[src.name] = name

    plain_status, plain = _georeference(sim / "images", tmp_path / "out-plain")
    hostile_status, hostile = _georeference(renamed, tmp_path / "out-hostile")
    assert plain["registered"] >= 6, plain
    assert hostile["registered"] == plain["registered"]
    # Photo by photo, under its real name, the same status as with plain names.
    assert hostile_status == {real_of[k]: v for k, v in plain_status.items()}
    work = WorkDir(tmp_path / "out-hostile")
    feats = json.loads(work.footprints_geojson.read_text(encoding="utf-8"))["features"]
    assert {f["properties"]["image"] for f in feats} <= set(HOSTILE)
    assert len(feats) == hostile["registered"]
    # A rerun reuses the SfM cache under the same keys (the aliases are deterministic).
    again = georeference(work, renamed, GeoreferenceSettings(sift_max_image_size=600))
    assert again["sfm_cached"] and again["registered"] == hostile["registered"]
