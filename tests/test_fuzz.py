"""Property-based fuzzing of every text input a user hands damagemap (issue 10).

The invariant, everywhere: an input is accepted (and every photo is listed with a status),
or it is refused with a :class:`DamagemapError` — which the CLI prints as ONE line
``damagemap: error: ...`` with exit 2. Never another exception, a traceback, a signal or a
hang. Library-level properties run in-process (fast, many examples); a few CLI-level cases
per input run in a subprocess under a 4 GiB address-space cap and a timeout
(``fuzz_helpers.run_cli``). Photo bytes and EXIF IFDs are fuzzed in ``tests/test_ingest.py``.

Fixed seed (``derandomize``) and small budgets in ``make test``; the long run is
``HYPOTHESIS_PROFILE=long .venv/bin/python -m pytest tests/test_fuzz.py`` (docs/notes/robustness.md).
"""

from __future__ import annotations

import copy
import csv
import io
import json
import math
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

hypothesis = pytest.importorskip(
    "hypothesis", reason="hypothesis is a dev extra (pip install -e .[dev])"
)

import shapely  # noqa: E402
from hypothesis import example, given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from shapely.geometry import LineString, Point, Polygon, box  # noqa: E402

from conftest import BATON_ROUGE  # noqa: E402
from damagemap import detect, ingest  # noqa: E402
from damagemap.classify import datasets, labels, modelfile  # noqa: E402
from damagemap.config import IngestSettings, Settings  # noqa: E402
from damagemap.errors import DamagemapError, InputError  # noqa: E402
from damagemap.evaluate import load_extent  # noqa: E402
from damagemap.geo import LocalFrame, feature, write_geojson  # noqa: E402
from damagemap.workdir import WorkDir  # noqa: E402
from fuzz_helpers import (  # noqa: E402
    assert_clean_exit,
    assert_one_error,
    budget,
    invoke_in_process,
    run_cli,
)
from helpers import make_photo, write_polygon_geojson  # noqa: E402

SIZE = (64, 48)
NAMES = [f"IMG_{i:04d}.jpg" for i in range(3)]

# -- strategies shared by the text formats -------------------------------------------------

#: Text that breaks parsers: separators, quotes, newlines, NUL, BOM, RTL marks, long runs.
nasty_text = st.one_of(
    st.text(max_size=30),
    st.sampled_from(
        [
            "",
            " ",
            "nan",
            "NaN",
            "inf",
            "-inf",
            "1e400",
            "-0",
            "0x1F",
            "1,5",
            '"',
            '""',
            "'",
            "\n",
            "\r\n",
            "\t",
            "\x00",
            "\ufeff",
            "\u202e",
            "../../etc/passwd",
            "/etc/passwd",
            "C:\\x.jpg",
            "[]",
            "{}",
            "None",
            "null",
            "x" * 5000,
        ]
    ),
)
numbers = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.sampled_from([0, -0.0, 90, -90, 180, -180, 90.0000001, 1e-320]),
)
number_text = st.one_of(numbers.map(repr), numbers.map(str), nasty_text)


def mangle(data: bytes, draw: Any) -> bytes:
    """Byte-level damage: truncation, a flipped byte, invalid UTF-8, a NUL."""
    how = draw(st.sampled_from(["none", "none", "truncate", "flip", "latin1", "nul", "bom"]))
    if how == "truncate" and data:
        return data[: draw(st.integers(0, len(data) - 1))]
    if how == "flip" and data:
        i = draw(st.integers(0, len(data) - 1))
        return data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1 :]
    if how == "latin1":
        return data + b"caf\xe9\xff\xfe"
    if how == "nul":
        return data[: len(data) // 2] + b"\x00" + data[len(data) // 2 :]
    if how == "bom":
        return b"\xef\xbb\xbf" + data
    return data


@pytest.fixture(scope="module")
def no_gps_photos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three photos without GPS EXIF (placed by the LADI metadata, if at all)."""
    folder = tmp_path_factory.mktemp("nogps") / "images"
    for i, name in enumerate(NAMES):
        make_photo(folder / name, time=f"2016:08:15 12:00:0{i}", seed=i, size=SIZE)
    return folder


@pytest.fixture(scope="module")
def gps_photos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("gps") / "images"
    for i, (lat, lon, alt) in enumerate(BATON_ROUGE):
        make_photo(
            folder / NAMES[i], lat, lon, alt, time=f"2016:08:15 12:00:0{i}", seed=i, size=SIZE
        )
    return folder


@pytest.fixture
def scratch() -> Iterator[Path]:
    """A folder per test; each Hypothesis example makes its own sub-folders with fresh()."""
    with tempfile.TemporaryDirectory(prefix="damagemap-fuzz-") as d:
        yield Path(d)


def fresh(parent: Path) -> Path:
    return Path(tempfile.mkdtemp(dir=parent))


# -- LADI images metadata (ingest: GPS for photos without EXIF GPS) -------------------------

LADI_COLUMNS = [
    "url",
    "s3_path",
    "gps_lat",
    "gps_lon",
    "gps_alt",
    "timestamp",
    "local_path",
    "uuid",
]


@st.composite
def ladi_csv(draw: Any) -> bytes:
    columns = draw(st.lists(st.sampled_from(LADI_COLUMNS), min_size=0, max_size=8, unique=True))
    header = [draw(st.sampled_from([c, f" {c} ", c.upper()])) for c in columns]
    delimiter = draw(st.sampled_from([",", ",", "\t", ";"]))
    rows = []
    for _ in range(draw(st.integers(0, 6))):
        row = []
        for c in columns:
            if c in ("url", "s3_path"):
                name = draw(st.sampled_from([*NAMES, "other.jpg", "IMG_0000.JPG"]))
                row.append(
                    draw(
                        st.sampled_from(
                            [
                                f"https://ladi.s3.amazonaws.com/Images/{name}",
                                f"s3://ladi/Images/FEMA/{name}",
                                name,
                                f"https://x/y/{name.replace('_', '%5F')}?q=1#f",
                            ]
                        )
                        | nasty_text
                    )
                )
            elif c in ("gps_lat", "gps_lon", "gps_alt"):
                row.append(
                    draw(
                        st.one_of(
                            st.floats(-91, 91, allow_nan=False).map(str),
                            st.floats(-181, 181, allow_nan=False).map(str),
                            number_text,
                        )
                    )
                )
            elif c == "timestamp":
                row.append(
                    draw(
                        st.one_of(
                            st.datetimes().map(lambda d: d.isoformat()),
                            st.sampled_from(
                                ["2016-08-15 12:00:00", "2016-13-45T99:99", "0000-00-00"]
                            ),
                            nasty_text,
                        )
                    )
                )
            else:
                row.append(draw(nasty_text))
        if draw(st.booleans()):  # ragged rows
            row = row[: draw(st.integers(0, len(row)))] + draw(st.lists(nasty_text, max_size=2))
        rows.append(row)
    buf = io.StringIO()
    writer = csv.writer(buf, delimiter=delimiter)
    writer.writerow(header)
    writer.writerows(rows)
    encoding = draw(st.sampled_from(["utf-8", "utf-8", "utf-16", "latin-1"]))
    try:
        data = buf.getvalue().encode(encoding)
    except UnicodeEncodeError:
        data = buf.getvalue().encode("utf-8", "surrogatepass")
    return mangle(data, draw)


@budget(40)
@given(data=ladi_csv())
def test_ladi_metadata_csv_gives_statuses_or_one_error(
    data: bytes, no_gps_photos: Path, scratch: Path
) -> None:
    """Through the real ingest stage: every photo listed with a status, or an InputError."""
    csv_path = fresh(scratch) / "ladi_images_metadata.csv"
    csv_path.write_bytes(data)
    work = WorkDir(fresh(scratch) / "out")
    try:
        ingest.ingest(no_gps_photos, work, IngestSettings(), ladi_metadata=csv_path)
    except InputError:
        if not work.images_geojson.exists():
            return  # refused before anything was written
    props = [f["properties"] for f in json.loads(work.images_geojson.read_text())["features"]]
    assert sorted(p["image"] for p in props) == NAMES
    for f in json.loads(work.images_geojson.read_text())["features"]:
        p = f["properties"]
        assert p["status"] in ingest.STATUSES
        if p["status"] == "ok":
            lon, lat = f["geometry"]["coordinates"][:2]
            assert math.isfinite(lat) and -90 <= lat <= 90
            assert math.isfinite(lon) and -180 <= lon <= 180
            assert p["alt"] is None or math.isfinite(p["alt"])
        else:
            assert p["reason"], p


# -- LADI crowd responses and training metadata (damagemap train --ladi-responses) ----------


@st.composite
def responses_tsv(draw: Any) -> bytes:
    columns = draw(
        st.sampled_from(
            [
                ["img_url", "WorkerId", "Answer"],
                ["img_url", "WorkerId", "Answer", "Question"],
                ["Answer", "img_url", "WorkerId"],
                ["img_url", "Answer"],
            ]
        )
    )
    answer = st.one_of(
        st.lists(
            st.sampled_from(["damage:flood/water", "damage:none", "infrastructure:bridge", "x"]),
            max_size=4,
        ).map(str),
        st.sampled_from(
            ["[]", "['damage:flood/water'", "[1, 2]", "[[[[", "__import__('os')", "{}"]
        ),
        nasty_text,
    )
    rows = []
    for _ in range(draw(st.integers(0, 12))):
        url = f"https://ladi.s3.amazonaws.com/Images/{draw(st.sampled_from(NAMES))}"
        values = {"img_url": url, "WorkerId": draw(st.sampled_from(["w1", "w2", "w3", ""]))}
        values["Answer"] = draw(answer)
        values["Question"] = "q"
        rows.append([values[c] for c in columns])
    buf = io.StringIO()
    writer = csv.writer(buf, delimiter="\t")
    writer.writerow(columns)
    writer.writerows(rows)
    return mangle(buf.getvalue().encode("utf-8"), draw)


#: Replaced by the absolute path of a photo outside the LADI root when the file is written.
OUTSIDE = "{OUTSIDE}"


@st.composite
def training_metadata_csv(draw: Any) -> bytes:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["url", "s3_path", "local_path"])
    for name in NAMES:
        local = draw(
            st.sampled_from(
                [
                    name,
                    f"Images/{name}",
                    "../secret.jpg",
                    "Images/../../secret.jpg",
                    OUTSIDE,
                    "/etc/passwd",
                    "",
                ]
            )
            | nasty_text
        )
        s3 = draw(st.sampled_from([f"s3://ladi/Images/{name}", "", "s3://", "/../../secret.jpg"]))
        writer.writerow([f"https://ladi.s3.amazonaws.com/Images/{name}", s3, local])
    return mangle(buf.getvalue().encode("utf-8"), draw)


GOOD_RESPONSES = (
    "img_url\tWorkerId\tAnswer\n"
    + "".join(
        f"https://ladi.s3.amazonaws.com/Images/{n}\t{w}\t['damage:flood/water']\n"
        for n in NAMES
        for w in ("w1", "w2", "w3")
    )
).encode()


@pytest.fixture(scope="module")
def ladi_root(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A LADI photo root with the three photos, and a photo OUTSIDE it (must never be used)."""
    base = tmp_path_factory.mktemp("ladi")
    root = base / "root"
    for i, name in enumerate(NAMES):
        make_photo(root / "Images" / name, seed=i, size=SIZE)
    outside = make_photo(base / "secret.jpg", seed=9, size=SIZE)
    return root, outside


@budget(40)
@given(responses=responses_tsv() | st.just(GOOD_RESPONSES), metadata=training_metadata_csv())
@example(
    responses=GOOD_RESPONSES,
    metadata=b"url,s3_path,local_path\nhttps://ladi.s3.amazonaws.com/Images/IMG_0000.jpg,,../secret.jpg\n",
)
@example(  # found by the long run: a name too long for the file system (ENAMETOOLONG)
    responses=GOOD_RESPONSES,
    metadata=b"url,s3_path,local_path\nhttps://ladi.s3.amazonaws.com/Images/IMG_0000.jpg,,"
    + b"x" * 5000
    + b"\n",
)
@example(
    responses=GOOD_RESPONSES,
    metadata=f"url,s3_path,local_path\nhttps://ladi.s3.amazonaws.com/Images/IMG_0001.jpg,,{OUTSIDE}\n".encode(),
)
@example(
    responses=GOOD_RESPONSES,
    metadata=b"url,s3_path,local_path\nhttps://ladi.s3.amazonaws.com/Images/IMG_0002.jpg,/../../secret.jpg,\n",
)
def test_ladi_training_inputs_label_or_refuse(
    responses: bytes, metadata: bytes, ladi_root: tuple[Path, Path], scratch: Path
) -> None:
    """read_responses -> label schemes, and load_ladi: labels are 0/1, photos stay in the root
    (a ``local_path`` or ``s3_path`` of ``../x.jpg`` or an absolute path must not escape it)."""
    root, outside = ladi_root
    tsv = fresh(scratch) / "responses.tsv"
    tsv.write_bytes(responses)
    meta = fresh(scratch) / "metadata.csv"
    meta.write_bytes(metadata.replace(OUTSIDE.encode(), str(outside).encode()))
    try:
        answers = labels.read_responses(tsv)
        counts = labels.label_counts(answers)
        for url in answers:
            assert set(labels.all_scheme_labels(counts, url).values()) <= {0, 1}
        assert math.isfinite(counts.median_ratio)
        ds = datasets.load_ladi(tsv, root, meta)
    except DamagemapError:
        return
    for s in ds.samples:
        assert s.path.resolve().is_relative_to(root.resolve()), f"{s.path} escapes {root}"
        assert s.label in (0, 1)


# -- detections.json ---------------------------------------------------------------------------


def valid_detections() -> dict[str, Any]:
    square = {"exterior": [[0, 0], [32, 0], [32, 48], [0, 48], [0, 0]], "holes": []}
    return {
        "model": {"name": "annotator"},
        "images": [
            {
                "image": name,
                "probability": 0.9 if i < 2 else 0.1,
                "is_damage": i < 2,
                "width": SIZE[0],
                "height": SIZE[1],
                "polygons": [square] if i < 2 else [],
            }
            for i, name in enumerate(NAMES)
        ],
    }


json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    numbers,
    nasty_text,
    st.sampled_from(["IMG_0000.jpg", "sub/IMG_0001.jpg", "../IMG_0002.jpg", "/abs/IMG_0000.jpg"]),
)
json_value = st.recursive(
    json_leaf,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(nasty_text, inner, max_size=4),
    max_leaves=12,
)


def _paths(value: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


@st.composite
def mutated_json(draw: Any, base: Any) -> Any:
    """``base`` with a few sub-values replaced, deleted or duplicated."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 4))):
        paths = _paths(doc)
        path = draw(st.sampled_from(paths))
        if not path:
            if draw(st.integers(0, 9)) == 0:
                doc = draw(json_value)
            continue
        parent = doc
        for key in path[:-1]:
            parent = parent[key]
        how = draw(st.sampled_from(["replace", "replace", "delete", "duplicate", "number"]))
        if how == "delete":
            del parent[path[-1]]
        elif how == "duplicate" and isinstance(parent, list):
            parent.append(copy.deepcopy(parent[path[-1]]))
        elif how == "number":
            parent[path[-1]] = draw(numbers)
        else:
            parent[path[-1]] = draw(json_value)
    return doc


@st.composite
def json_bytes(draw: Any, base: Any) -> bytes:
    kind = draw(st.sampled_from(["mutated"] * 6 + ["deep", "raw", "nonobject"]))
    if kind == "deep":
        depth = draw(st.sampled_from([100, 3000, 100_000]))
        return b"[" * depth + b"]" * depth
    if kind == "raw":
        return draw(st.binary(max_size=200))
    if kind == "nonobject":
        return json.dumps(draw(st.lists(json_value, max_size=3))).encode()
    text = json.dumps(draw(mutated_json(base)), allow_nan=True)
    return mangle(text.encode("utf-8"), draw)


@pytest.fixture(scope="module")
def ingested(gps_photos: Path, tmp_path_factory: pytest.TempPathFactory) -> WorkDir:
    work = WorkDir(tmp_path_factory.mktemp("ingested") / "out")
    ingest.ingest(gps_photos, work, IngestSettings())
    return work


@budget(60)
@given(data=json_bytes(valid_detections()))
def test_detections_json_imported_or_refused(
    data: bytes, ingested: WorkDir, gps_photos: Path, scratch: Path
) -> None:
    path = fresh(scratch) / "detections.json"
    path.write_bytes(data)
    work = WorkDir(fresh(scratch) / "out")
    shutil.copy(ingested.images_geojson, work.images_geojson)
    try:
        summary = detect.import_detections(work, path, gps_photos)
    except InputError:
        assert not work.detections_json.exists()
        return
    written = json.loads(work.detections_json.read_text())
    assert detect.validate_detections(written) == []
    assert summary["photos"] == len(written["images"]) <= len(NAMES)
    for e in written["images"]:
        assert e["image"] in NAMES
        assert work.mask_png(e["image"]).is_file()


# -- model .json ----------------------------------------------------------------------------

SHIPPED_MODEL = Path(detect.models_dir()) / "floodnet_efficientnet_lite0.safetensors"


def _check_meta(meta: modelfile.ModelMeta) -> None:
    """What detect relies on: a threshold that classifies, 3-channel normalisation, a class."""
    assert math.isfinite(meta.threshold) and 0.0 <= meta.threshold <= 1.0, meta.threshold
    assert len(meta.mean) == len(meta.std) == 3, (meta.mean, meta.std)
    assert all(math.isfinite(v) for v in meta.mean)
    assert all(math.isfinite(v) and v > 0 for v in meta.std), meta.std
    assert len(meta.classes) >= 2 and 0 <= meta.positive_index < len(meta.classes)
    assert meta.input_size > 0


@budget(60)
@given(data=json_bytes(json.loads(modelfile.meta_path(SHIPPED_MODEL).read_text())))
def test_model_json_validated_when_loaded(data: bytes, scratch: Path) -> None:
    weights = fresh(scratch) / "m.safetensors"
    modelfile.meta_path(weights).write_bytes(data)
    try:
        meta = modelfile.load_meta(weights)
    except InputError:
        return
    _check_meta(meta)


# -- settings TOML ----------------------------------------------------------------------------

_SECTIONS = {name: list(Settings().to_dict()[name]) for name in Settings().to_dict()}
toml_leaf = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    nasty_text,
    st.datetimes(),
    st.sampled_from(
        ["incremental", "global", "drop", "clip", "gpkg", "gdb", "cpu", "auto", "upright"]
    ),
)
toml_value = st.recursive(
    toml_leaf,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=8,
)


@st.composite
def settings_toml(draw: Any) -> bytes:
    import tomli_w

    doc: dict[str, Any] = {}
    for _ in range(draw(st.integers(0, 4))):
        section = draw(st.sampled_from([*_SECTIONS, "unknown", ""]))
        keys = _SECTIONS.get(section) or ["x"]
        if draw(st.integers(0, 9)) == 0:
            doc[section] = draw(toml_leaf)  # `ingest = 5`
            continue
        table = doc.setdefault(section, {})
        if not isinstance(table, dict):
            continue
        for _ in range(draw(st.integers(1, 3))):
            table[draw(st.sampled_from([*keys, "bogus"]))] = draw(toml_value)
    try:
        text = tomli_w.dumps(doc)
    except (TypeError, ValueError):
        text = draw(st.text(max_size=100))
    extra = draw(st.sampled_from(["", "", "[ingest\n", "x = \n", 'a = "\\x"\n', "[[detect]]\n"]))
    return mangle((text + extra).encode("utf-8", "surrogatepass"), draw)


def _floats(value: Any) -> Iterator[float]:
    if isinstance(value, float):
        yield value
    elif isinstance(value, dict):
        for v in value.values():
            yield from _floats(v)
    elif isinstance(value, list):
        for v in value:
            yield from _floats(v)


@budget(80)
@given(data=settings_toml())
@example(data=b"[georeference]\nground_elevation_m = nan\n")
@example(data=b"[evaluate]\ngrid_aspect = [2.0, nan]\n")
@example(data=b"a = " + b"[" * 5000 + b"]" * 5000 + b"\n")
def test_settings_toml_loads_or_config_error(data: bytes, scratch: Path) -> None:
    path = fresh(scratch) / "settings.toml"
    path.write_bytes(data)
    try:
        loaded = Settings.load(path)
    except DamagemapError:
        return
    # No NaN reaches a threshold (NaN compares false with everything: filters silently pass).
    assert not any(math.isnan(v) for v in _floats(loaded.to_dict()))
    # What a run records in OUT/config.toml loads back to the same settings.
    again = fresh(scratch) / "again.toml"
    again.write_text(loaded.to_toml())
    assert Settings.load(again) == loaded


_KNOWN_KEYS = [f"{s}.{k}" for s, keys in _SECTIONS.items() for k in keys]


@budget(80)
@given(
    key=st.sampled_from([*_KNOWN_KEYS, "ingest", "x.y", ".a", "ingest.", "a.b.c"]),
    raw=st.one_of(
        nasty_text,
        number_text,
        st.sampled_from(
            ["[1, 2]", "[", "{a = 1}", "true", '"gdb"', "['gpkg', 'gdb']", "1979-05-27"]
        ),
    ),
)
def test_set_override_parses_or_config_error(key: str, raw: str) -> None:
    """``--set SECTION.KEY=VALUE`` with any value: a Settings or one ConfigError."""
    from damagemap.config import parse_override

    try:
        dotted, value = parse_override(f"{key}={raw}")
        loaded = Settings.load(overrides={dotted: value})
    except DamagemapError:
        return
    assert not any(math.isnan(v) for v in _floats(loaded.to_dict()))


# -- reference geometries (evaluate) ----------------------------------------------------------

FRAME = LocalFrame(32615)
LON0, LAT0 = BATON_ROUGE[0][1], BATON_ROUGE[0][0]
coord = st.one_of(
    st.floats(-0.02, 0.02, allow_nan=False),  # near the photos (offset in degrees)
    st.floats(-400, 400, allow_nan=False),  # anywhere, even off the globe
    st.sampled_from([0.0, 1e-12, 89.9999, 179.9999, -179.9999, 1e15, -1e300]),
)


@st.composite
def reference_geometry(draw: Any) -> Any:
    kind = draw(
        st.sampled_from(
            [
                "poly",
                "poly",
                "bowtie",
                "antimeridian",
                "far",
                "point",
                "line",
                "empty",
                "multi",
                "hole",
            ]
        )
    )
    near = draw(st.booleans())
    ox, oy = (LON0, LAT0) if near else (0.0, 0.0)
    pts = draw(st.lists(st.tuples(coord, coord), min_size=3, max_size=8))
    ring = [(ox + x, oy + y) for x, y in pts]
    if kind == "bowtie":
        return Polygon(
            [(LON0, LAT0), (LON0 + 0.01, LAT0 + 0.01), (LON0 + 0.01, LAT0), (LON0, LAT0 + 0.01)]
        )
    if kind == "antimeridian":
        return Polygon([(179.5, 10), (-179.5, 10), (-179.5, 11), (179.5, 11)])
    if kind == "far":
        return box(151.0, -34.0, 151.01, -33.99)  # Sydney, not Baton Rouge
    if kind == "point":
        return Point(ring[0])
    if kind == "line":
        return LineString(ring)
    if kind == "empty":
        return Polygon()
    if kind == "hole":
        return box(LON0 - 0.01, LAT0 - 0.01, LON0 + 0.01, LAT0 + 0.01).difference(
            box(LON0 - 0.001, LAT0 - 0.001, LON0 + 0.001, LAT0 + 0.001)
        )
    poly = Polygon(ring)
    if kind == "multi":
        return shapely.MultiPolygon([poly, box(LON0, LAT0, LON0 + 0.001, LAT0 + 0.001)])
    return poly


@budget(60)
@given(
    geoms=st.lists(st.one_of(reference_geometry(), st.none()), min_size=0, max_size=4),
    crs=st.sampled_from(["EPSG:4326", "EPSG:3857", "EPSG:32615", None]),
    driver=st.sampled_from(["GeoJSON", "GPKG", "ESRI Shapefile"]),
)
def test_reference_extent_loads_or_one_error(
    geoms: list[Any], crs: str | None, driver: str, scratch: Path
) -> None:
    import pyogrio

    folder = fresh(scratch)
    suffix = {"GeoJSON": ".geojson", "GPKG": ".gpkg", "ESRI Shapefile": ".shp"}[driver]
    path = folder / f"flood[2016]{suffix}"
    import numpy as np

    wkb = np.array([None if g is None else shapely.to_wkb(g) for g in geoms], dtype=object)
    try:
        pyogrio.raw.write(
            path, wkb, [], [], driver=driver, geometry_type="Unknown", crs=crs
        ) if len(geoms) else path.write_text('{"type": "FeatureCollection", "features": []}')
    except Exception:  # noqa: BLE001  the writer itself refuses (not the code under test)
        hypothesis.assume(False)
    try:
        extent = load_extent(path, FRAME, "reference")
    except InputError:
        return
    g = extent.geometry
    assert not g.is_empty and g.is_valid and g.geom_type in ("Polygon", "MultiPolygon")
    assert np.isfinite(shapely.get_coordinates(g)).all(), (
        "non-finite coordinates after reprojection"
    )


# -- CLI level: the same inputs through `damagemap`, in a subprocess ------------------------


@pytest.fixture(scope="module")
def finished_run(gps_photos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished run of the three photos (nadir SfM double, imported detections)."""
    root = tmp_path_factory.mktemp("finished")
    det = root / "detections.json"
    det.write_text(json.dumps(valid_detections()))
    out = root / "out"
    proc = run_cli(["-q", "run", gps_photos, "--out", out, "--detections", det], nadir=True)
    assert assert_clean_exit(proc) == 0
    return out


def _curved_reference(folder: Path, driver: str) -> Path:
    """A CURVEPOLYGON (a circle of ~1 km) over the photos: as CSV/WKT, or in a GeoPackage
    (written as a polygon by pyogrio, then its blob replaced by ISO WKB type 10 with sqlite)."""
    import sqlite3
    import struct

    import pyogrio

    lon, lat = LON0, LAT0
    pts = [
        (lon - 0.01, lat),
        (lon, lat + 0.01),
        (lon + 0.01, lat),
        (lon, lat - 0.01),
        (lon - 0.01, lat),
    ]
    if driver == "CSV":
        wkt = "CURVEPOLYGON(CIRCULARSTRING(" + ", ".join(f"{x} {y}" for x, y in pts) + "))"
        src = folder / "curve.csv"
        src.write_text(f'WKT,name\n"{wkt}",flood\n')
        return src
    out = folder / "curve.gpkg"
    pyogrio.raw.write(
        out,
        [shapely.to_wkb(box(lon - 0.01, lat - 0.01, lon + 0.01, lat + 0.01))],
        [],
        [],
        driver="GPKG",
        geometry_type="Polygon",
        crs="EPSG:4326",
        layer="flood",
        layer_options={"SPATIAL_INDEX": "NO"},  # its triggers need SpatiaLite functions
    )
    ring = struct.pack("<BII", 1, 8, len(pts)) + b"".join(struct.pack("<dd", *p) for p in pts)
    wkb = struct.pack("<BII", 1, 10, 1) + ring  # CurvePolygon with one CircularString
    blob = b"GP" + bytes([0, 1]) + struct.pack("<i", 4326) + wkb  # GPKG header, no envelope
    with sqlite3.connect(out) as db:
        (column,) = db.execute("SELECT column_name FROM gpkg_geometry_columns").fetchone()
        db.execute(f'UPDATE flood SET "{column}" = ?', (blob,))
        db.execute("UPDATE gpkg_geometry_columns SET geometry_type_name = 'CURVEPOLYGON'")
    return out


def _reference_case(name: str, folder: Path) -> Path:
    near = box(LON0 - 0.01, LAT0 - 0.01, LON0 + 0.01, LAT0 + 0.01)
    if name == "bowtie":  # self-intersecting: written by hand (our writer only takes valid ones)
        path = folder / "bowtie.geojson"
        ring = [[LON0 - 0.01, LAT0 - 0.01], [LON0 + 0.01, LAT0 + 0.01], [LON0 + 0.01, LAT0 - 0.01]]
        ring += [[LON0 - 0.01, LAT0 + 0.01], [LON0 - 0.01, LAT0 - 0.01]]
        geom = {"type": "Polygon", "coordinates": [ring]}
        feat = {"type": "Feature", "geometry": geom, "properties": {}}
        path.write_text(json.dumps({"type": "FeatureCollection", "features": [feat]}))
    elif name in ("curved-gpkg", "curved-csv"):
        path = _curved_reference(folder, "GPKG" if name == "curved-gpkg" else "CSV")
    elif name == "empty":
        path = folder / "empty.geojson"
        path.write_text(
            '{"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": null, "properties": {}}]}'
        )
    elif name == "antimeridian":
        path = folder / "anti.geojson"
        write_geojson(
            path, [feature(box(179.5, 10, 180, 11), {}), feature(box(-180, 10, -179.5, 11), {})]
        )
    elif name == "far":
        path = folder / "far.geojson"
        write_geojson(path, [feature(box(151.0, -34.0, 151.01, -33.99), {})])
    elif name == "no-crs-utm":
        import pyogrio

        path = folder / "nocrs.shp"
        x, y = FRAME.to_local(LON0, LAT0)
        pyogrio.raw.write(
            path,
            [shapely.to_wkb(box(float(x) - 500, float(y) - 500, float(x) + 500, float(y) + 500))],
            [],
            [],
            driver="ESRI Shapefile",
            geometry_type="Polygon",
            crs=None,
        )
    elif name == "points-lines":
        path = folder / "points.geojson"
        write_geojson(
            path,
            [
                feature(Point(LON0, LAT0), {}),
                feature(LineString([(LON0, LAT0), (LON0 + 0.01, LAT0)]), {}),
            ],
        )
    elif name == "odd-shapefile-name":
        import pyogrio

        path = folder / "flood[2016] é *?.shp"
        pyogrio.raw.write(
            path,
            [shapely.to_wkb(near)],
            [],
            [],
            driver="ESRI Shapefile",
            geometry_type="Polygon",
            crs="EPSG:4326",
        )
    elif name == "shp-without-dbf":
        import pyogrio

        path = folder / "flood[2016].shp"
        pyogrio.raw.write(
            path,
            [shapely.to_wkb(near)],
            [],
            [],
            driver="ESRI Shapefile",
            geometry_type="Polygon",
            crs="EPSG:4326",
        )
        (folder / "flood[2016].shx").unlink()
    elif name in ("nan-coords", "inf-coords"):  # JSON extensions GDAL accepts
        bad = "NaN" if name == "nan-coords" else "Infinity"
        path = folder / f"{name}.geojson"
        ring = (
            f"[[{bad}, {LAT0}], [{LON0}, {bad}], [{LON0 + 0.01}, {LAT0 + 0.01}], [{bad}, {LAT0}]]"
        )
        geom = f'{{"type": "Polygon", "coordinates": [{ring}]}}'
        path.write_text(
            f'{{"type": "FeatureCollection", "features": [{{"type": "Feature", "properties": {{}}, "geometry": {geom}}}]}}'
        )
    elif name == "random-bytes":
        path = folder / "flood.geojson"
        path.write_bytes(bytes(range(256)) * 4)
    elif name == "zero-bytes":
        path = folder / "flood.gpkg"
        path.write_bytes(b"")
    elif name == "folder":
        path = folder / "refs"
        path.mkdir()
    elif name == "huge-coords":
        ring = [[1e308, 1e308], [-1e308, 1e308], [0, -1e308], [1e308, 1e308]]
        path = write_polygon_geojson(folder / "huge.geojson", ring)
    else:
        raise AssertionError(name)
    return path


REFERENCE_CASES = [
    "bowtie",
    "curved-gpkg",
    "curved-csv",
    "empty",
    "antimeridian",
    "far",
    "no-crs-utm",
    "points-lines",
    "odd-shapefile-name",
    "shp-without-dbf",
    "random-bytes",
    "zero-bytes",
    "folder",
    "huge-coords",
    "nan-coords",
    "inf-coords",
]
#: Cases run in a subprocess under the memory cap (the rest in-process, through CliRunner).
SUBPROCESS = {
    "curved-gpkg",
    "huge-coords",
    "random-bytes",
    "deep",
    "huge-size",
    "binary",
    "non-utf8",
    "list",
}
#: Cases whose only right answer is a refusal.
MUST_REFUSE = {
    "empty",
    "no-crs-utm",
    "points-lines",
    "random-bytes",
    "zero-bytes",
    "folder",
    "huge-coords",
    "nan-coords",
    "inf-coords",
}


#: Accepted cases redo the report (map, figures, PDF): a few seconds each, so some are slow.
SLOW_REFERENCE_CASES = {"curved-csv", "antimeridian", "shp-without-dbf"}


@pytest.mark.parametrize(
    "case",
    [
        pytest.param(c, marks=pytest.mark.slow) if c in SLOW_REFERENCE_CASES else c
        for c in REFERENCE_CASES
    ],
)
def test_evaluate_cli_reference_cases(case: str, finished_run: Path, tmp_path: Path) -> None:
    ref = _reference_case(case, tmp_path)
    before = (finished_run / "damage.geojson").read_bytes()
    args = ["-q", "evaluate", finished_run, "--reference", ref]
    proc = run_cli(args) if case in SUBPROCESS else invoke_in_process(args)
    status = assert_clean_exit(proc, case)
    if case in MUST_REFUSE:
        assert status == 2, f"{case}: accepted, stderr: {proc.stderr}"
    if case == "far":
        assert "far" in proc.stderr.lower() or status == 2, (
            "no warning for a reference far from the photos"
        )
    if status == 0:
        result = json.loads((finished_run / "evaluation.json").read_text())
        for estimate in ("gps", "footprints", "cam"):
            for metric in ("precision", "recall", "iou", "f1"):
                v = result[estimate][metric]
                assert v is None or (math.isfinite(v) and 0.0 <= v <= 1.0), (estimate, metric, v)
    assert (finished_run / "damage.geojson").read_bytes() == before  # evaluate never rewrites it


CLI_DETECTIONS = {
    "non-utf8": b'{"images": [{"image": "caf\xe9.jpg"}]}',
    "list": b"[1, 2, 3]",
    "deep": b"[" * 100_000 + b"]" * 100_000,
    "nan-probability": json.dumps(
        {
            **valid_detections(),
            "images": [{**valid_detections()["images"][0], "probability": float("nan")}],
        }
    ).encode(),
    "huge-size": json.dumps(
        {
            **valid_detections(),
            "images": [{**valid_detections()["images"][0], "width": 10**12, "height": 10**12}],
        }
    ).encode(),
    "empty-file": b"",
}


@pytest.mark.parametrize("case", list(CLI_DETECTIONS))
def test_run_cli_bad_detections_one_line(case: str, gps_photos: Path, tmp_path: Path) -> None:
    det = tmp_path / "det.json"
    det.write_bytes(CLI_DETECTIONS[case])
    args = ["run", gps_photos, "--out", tmp_path / "out", "--detections", det]
    proc = run_cli(args, nadir=True) if case in SUBPROCESS else invoke_in_process(args)
    assert_one_error(proc, "det.json")


CLI_SETTINGS = {
    "non-utf8": b"[ingest]\nrecursive = true # caf\xe9\n",
    "section-not-table": b"ingest = 5\n",
    "nan-threshold": b"[detect]\nthreshold = nan\n",
    "unknown-key": b"[localize]\nnot_a_setting = 1\n",
    "binary": bytes(range(256)),
    "bad-toml": b"[ingest\n",
    "list-for-bool": b"[ingest]\nrecursive = [1, 2]\n",
}


@pytest.mark.parametrize("case", list(CLI_SETTINGS))
def test_cli_bad_config_one_line(case: str, gps_photos: Path, tmp_path: Path) -> None:
    cfg = tmp_path / "settings.toml"
    cfg.write_bytes(CLI_SETTINGS[case])
    args = ["--config", cfg, "ingest", gps_photos, "--out", tmp_path / "out"]
    proc = run_cli(args) if case in SUBPROCESS else invoke_in_process(args)
    assert_one_error(proc)
    assert not (tmp_path / "out" / "images.geojson").exists()


@pytest.mark.parametrize(
    "case,meta",
    [
        ("list", [1, 2]),
        ("two-means", "mean2"),
        ("nan-threshold", "nan"),
        ("non-utf8", b"\xff\xfe{"),
        ("threshold-string", "str"),
    ],
)
def test_detect_cli_bad_model_json_one_line(
    case: str, meta: Any, gps_photos: Path, tmp_path: Path
) -> None:
    weights = tmp_path / "model.safetensors"
    shutil.copy(SHIPPED_MODEL, weights)
    base = json.loads(modelfile.meta_path(SHIPPED_MODEL).read_text())
    if meta == "mean2":
        base["normalization"]["mean"] = [0.5, 0.5]
        text: bytes = json.dumps(base).encode()
    elif meta == "nan":
        base["threshold"] = float("nan")
        text = json.dumps(base).encode()
    elif meta == "str":
        base["threshold"] = "high"
        text = json.dumps(base).encode()
    elif isinstance(meta, bytes):
        text = meta
    else:
        text = json.dumps(meta).encode()
    modelfile.meta_path(weights).write_bytes(text)
    args = ["detect", gps_photos, "--out", tmp_path / "out", "--model", weights]
    proc = run_cli(args) if case in SUBPROCESS else invoke_in_process(args)
    assert_one_error(proc, "model.json")


@pytest.mark.fuzz_long
@budget(3, 60)
@given(data=json_bytes(valid_detections()))
def test_run_cli_detections_fuzz_long(data: bytes, gps_photos: Path, scratch: Path) -> None:
    """The long run: fuzzed detections through `damagemap run`, one subprocess per example."""
    det = fresh(scratch) / "det.json"
    det.write_bytes(data)
    proc = run_cli(
        ["-q", "run", gps_photos, "--out", fresh(scratch) / "out", "--detections", det], nadir=True
    )
    assert_clean_exit(proc)


CLI_RESPONSES = {
    "non-utf8": b"img_url\tWorkerId\tAnswer\nhttps://x/caf\xe9.jpg\tw1\t[]\n",
    "comma-separated": b"img_url,WorkerId,Answer\nhttps://x/a.jpg,w1,[]\n",
    "header-only": b"img_url\tWorkerId\tAnswer\n",
    "binary": bytes(range(256)) * 8,
}


@pytest.mark.parametrize("case", list(CLI_RESPONSES))
def test_train_cli_bad_ladi_responses_one_line(
    case: str, ladi_root: tuple[Path, Path], tmp_path: Path
) -> None:
    tsv = tmp_path / "responses.tsv"
    tsv.write_bytes(CLI_RESPONSES[case])
    args = [
        "train",
        "--ladi-responses",
        tsv,
        "--images",
        ladi_root[0],
        "--out",
        tmp_path / "m.safetensors",
    ]
    proc = invoke_in_process(args)
    assert_one_error(proc)
    assert not (tmp_path / "m.safetensors").exists()
