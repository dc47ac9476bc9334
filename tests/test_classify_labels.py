"""LADI label schemes A/B/C and the dataset loaders (fixture: tests/data/ladi_*)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from damagemap.classify import datasets, labels
from damagemap.errors import InputError

DATA = Path(__file__).resolve().parent / "data"
RESPONSES = DATA / "ladi_aggregated_responses.tsv"
METADATA = DATA / "ladi_images_metadata.csv"
SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def _urls() -> list[str]:
    return list(datasets.read_ladi_metadata(METADATA))


def test_parse_answer() -> None:
    assert labels.parse_answer("['damage:flood/water', 'damage:rubble/debris']") == [
        "damage:flood/water",
        "damage:rubble/debris",
    ]
    assert labels.parse_answer("[]") == []
    assert labels.parse_answer("") == []
    assert labels.parse_answer("['damage:none']") == ["damage:none"]


def test_counts_and_schemes_match_the_paper_definitions() -> None:
    answers = labels.read_responses(RESPONSES)
    counts = labels.label_counts(answers, "damage:flood/water")
    u = _urls()
    # B_ij and w_i per fixture photo (the infrastructure answer and the empty one are not
    # answers to the damage category).
    assert [counts.votes[x] for x in u] == [3, 2, 1, 0, 4, 2]
    assert [counts.workers[x] for x in u] == [4, 3, 5, 3, 4, 2]
    ratios = sorted([3 / 4, 2 / 3, 1 / 5, 0, 1, 1])
    assert counts.median_ratio == pytest.approx((ratios[2] + ratios[3]) / 2)
    a = [labels.scheme_label(counts, x, "A") for x in u]
    b = [labels.scheme_label(counts, x, "B") for x in u]
    c = [labels.scheme_label(counts, x, "C") for x in u]
    assert a == [1, 1, 0, 0, 1, 1]
    assert b == [1, 0, 0, 0, 1, 0]
    assert c == [1, 0, 0, 0, 1, 1]
    # Any label can be the target.
    rubble = labels.label_counts(answers, "damage:rubble/debris")
    assert [rubble.votes[x] for x in u] == [1, 0, 0, 1, 0, 0]
    with pytest.raises(InputError):
        labels.scheme_label(counts, u[0], "D")


def test_bad_responses_file(tmp_path: Path) -> None:
    bad = tmp_path / "r.tsv"
    bad.write_text("url\tworker\nx\ty\n")
    with pytest.raises(InputError, match="img_url"):
        labels.read_responses(bad)


def _jpg(path: Path, colour: tuple[int, int, int], size: tuple[int, int] = (40, 30)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, colour).save(path, quality=90)


def test_load_ladi_matches_s3_keys_and_file_names(tmp_path: Path) -> None:
    rows = datasets.read_ladi_metadata(METADATA)
    keys = [datasets._s3_key(r["s3_path"]) for r in rows.values()]
    # Four photos at their S3 key path, one by file name only, one missing.
    for k in keys[:4]:
        _jpg(tmp_path / k, (10, 20, 200))
    _jpg(tmp_path / "flat" / Path(keys[4]).name, (10, 200, 20))
    ds = datasets.load_ladi(RESPONSES, tmp_path, METADATA, scheme="B")
    assert len(ds.samples) == 5
    assert ds.source["missing_photos"] == 1 and ds.source["scheme"] == "B"
    assert ds.classes == ["not_flood/water", "damage:flood/water"]
    by_key = {s.key: s for s in ds.samples}
    first = by_key[keys[0]]
    assert first.label == 1 and first.labels == {"A": 1, "B": 1, "C": 1}
    assert by_key[keys[1]].label == 0 and by_key[keys[1]].stratum == 1  # B negative, A positive
    # Works without the metadata file too (the key comes from the URL).
    assert len(datasets.load_ladi(RESPONSES, tmp_path, None).samples) == 5


def test_folders_simulated_and_split(tmp_path: Path) -> None:
    for i in range(6):
        _jpg(tmp_path / "f" / "flooded" / f"a{i}.jpg", (0, 0, 200))
        _jpg(tmp_path / "f" / "not_flooded" / f"b{i}.jpg", (0, 200, 0))
    ds = datasets.load_folders(tmp_path / "f")
    assert ds.counts() == {"photos": 12, "positive": 6, "negative": 6}
    split = datasets.split_dataset(ds.samples, seed=3)
    assert sorted(split["train"] + split["val"] + split["test"]) == sorted(
        s.key for s in ds.samples
    )
    by_key = {s.key: s.label for s in ds.samples}
    for part in ("val", "test"):  # stratified: each class in each part
        assert {by_key[k] for k in split[part]} == {0, 1}
    assert split == datasets.split_dataset(ds.samples, seed=3)  # seeded
    with pytest.raises(InputError, match="class folder"):
        datasets.load_folders(tmp_path)

    sim = tmp_path / "sim"
    for i, frac in enumerate([0.0, 0.04, 0.06, 0.5]):
        _jpg(sim / "images" / f"IMG_{i:04d}.jpg", (100, 100, 100), (50, 20))
        m = np.zeros((20, 50), np.uint8)
        m.reshape(-1)[: int(round(frac * m.size))] = 255
        (sim / "truth" / "masks").mkdir(parents=True, exist_ok=True)
        Image.fromarray(m).save(sim / "truth" / "masks" / f"IMG_{i:04d}.png")
    sds = datasets.load_simulated(sim)
    assert [s.label for s in sds.samples] == [0, 0, 1, 1]
    assert [s.label for s in datasets.load_simulated(sim, 0.01).samples] == [0, 1, 1, 1]


@pytest.mark.real_data
def test_floodnet_real_labels(tmp_path: Path) -> None:
    root = SHARED / "floodnet"
    if not (root / "labels.csv").is_file():
        pytest.skip(f"FloodNet not available at {root}")
    ds = datasets.load_floodnet(root)
    assert ds.counts()["photos"] == 319 and ds.positives == 38
    assert all(s.mask is not None for s in ds.samples if s.label == 1)
    # A copy with one photo missing still loads (the missing one is skipped).
    shutil.copy(root / "labels.csv", tmp_path / "labels.csv")
    (tmp_path / "images").mkdir()
    first = ds.samples[0]
    shutil.copy(first.path, tmp_path / "images" / first.path.name)
    assert len(datasets.load_floodnet(tmp_path).samples) == 1
