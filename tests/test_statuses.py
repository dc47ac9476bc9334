"""The status words of images.geojson and footprints.geojson have one definition.

:mod:`damagemap.statuses` spells them; every other module uses its constants, so a renamed
or added status cannot leave a reader (the styles, the report, evaluate) behind.
"""

from __future__ import annotations

import ast
from collections import Counter
from pathlib import Path

from damagemap import statuses

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "damagemap"

#: Status words that are no ordinary English word elsewhere in the code ("ok", "horizon" and
#: "ignored" are also dictionary keys and option values of other meanings).
WORDS = {
    statuses.STATUS_USED,
    statuses.STATUS_LOW_INLIERS,
    statuses.STATUS_TOO_LARGE,
    statuses.STATUS_TOO_ELONGATED,
    statuses.STATUS_NO_GPS,
    statuses.STATUS_UNREADABLE,
    statuses.STATUS_DUPLICATE,
    statuses.STATUS_NAME_CONFLICT,
}
#: ``module: count`` of string constants that spell a status word with another meaning: the
#: name of a column or a count key, not a status value. Exact: a new literal fails, so does a
#: removed one.
KNOWN: dict[str, int] = {
    "demo.py": 1,  # reads the run summary's "used" count
    "localize/layers.py": 2,  # the photos layer's boolean "used" column
    "localize/summary.py": 2,  # report.json's "used" counts
}


def status_literals(package: Path = PACKAGE) -> Counter[str]:
    """``{module: number of string constants that are a status word}``, docstrings left out."""
    found: Counter[str] = Counter()
    for path in sorted(package.rglob("*.py")):
        if path.name == "statuses.py" and path.parent == package:
            continue
        tree = ast.parse(path.read_text(encoding="utf-8"))
        docstrings = {
            id(node.value)
            for node in ast.walk(tree)
            if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
        }
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Constant)
                and node.value in WORDS
                and id(node) not in docstrings
            ):
                found[path.relative_to(package).as_posix()] += 1
    return found


def test_status_words_are_spelled_only_in_statuses() -> None:
    assert dict(status_literals()) == KNOWN


def test_the_reader_sees_a_literal(tmp_path: Path) -> None:
    (tmp_path / "mod.py").write_text('"""used"""\nX = {"used": 1}\nY = "no_gps"\n')
    assert status_literals(tmp_path) == Counter({"mod.py": 2})


def test_ingest_and_footprint_statuses_are_the_contract_words() -> None:
    assert statuses.IMAGE_STATUSES == (
        "ok", "no_gps", "unreadable", "duplicate", "name_conflict", "ignored",
    )  # fmt: skip
    assert statuses.IMAGE_STATUSES[:-1] == statuses.PHOTO_STATUSES
    from damagemap import ingest

    assert ingest.STATUSES is statuses.IMAGE_STATUSES
