"""LADI crowd answers -> binary labels with the paper's schemes A, B and C (its appendix).

The aggregated responses file has one row per worker and photo with the columns ``img_url``,
``WorkerId`` and ``Answer``; ``Answer`` is a list of ``category:label`` strings, for example
``['damage:flood/water', 'damage:rubble/debris']``, ``['damage:none']`` or ``[]``.

For photo i and label j (e.g. ``damage:flood/water``):

- ``B_ij``: number of distinct workers whose answer contains j;
- ``w_i``: number of distinct workers who answered j's category for photo i, i.e. gave at
  least one label of that category (``damage:none`` included). An empty answer cannot be tied
  to a category; it is counted for j's category only when the file holds a single category.

Schemes: A ``B_ij > 1``; B ``B_ij > 2``; C ``B_ij > 1 and B_ij / w_i > median_i(B_ij / w_i)``,
the median taken over the photos with ``w_i > 0``.
"""

from __future__ import annotations

import ast
import csv
import statistics
import typing
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

from damagemap.config import LabelledDataSettings
from damagemap.errors import InputError

#: The label schemes and the default positive label (one source: config.py).
SCHEMES: tuple[str, ...] = typing.get_args(
    typing.get_type_hints(LabelledDataSettings)["ladi_scheme"]
)
DEFAULT_LABEL = LabelledDataSettings.ladi_label


@dataclass
class LabelCounts:
    """Per-photo counts for one target label."""

    #: B_ij per photo URL.
    votes: dict[str, int]
    #: w_i per photo URL.
    workers: dict[str, int]
    #: median_i(B_ij / w_i) over photos with w_i > 0.
    median_ratio: float


def parse_answer(text: str) -> list[str]:
    """``"['damage:flood/water', 'damage:none']"`` -> the labels (empty for ``[]`` or blank)."""
    text = (text or "").strip()
    if text in ("", "[]", "nan", "None"):
        return []
    if text.startswith("["):
        try:
            value = ast.literal_eval(text)  # a literal only: never evaluates code
        except (ValueError, SyntaxError):
            value = [s.strip(" '\"") for s in text.strip("[]").split(",")]
        return [str(v).strip() for v in value if str(v).strip()]
    return [s.strip() for s in text.split(",") if s.strip()]


def read_responses(path: str | Path) -> dict[str, dict[str, set[str]]]:
    """``{img_url: {WorkerId: labels}}`` from a LADI aggregated-responses TSV."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"LADI responses file not found: {path}")
    out: dict[str, dict[str, set[str]]] = defaultdict(lambda: defaultdict(set))
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            reader = csv.DictReader(fh, delimiter="\t")
            need = {"img_url", "WorkerId", "Answer"}
            if reader.fieldnames is None or not need <= set(reader.fieldnames):
                raise InputError(
                    f"{path}: expected tab-separated columns img_url, WorkerId, Answer; got {reader.fieldnames}"
                )
            for row in reader:
                url = (row["img_url"] or "").strip()
                if not url:
                    continue
                worker = (row["WorkerId"] or "").strip()
                out[url][worker].update(parse_answer(row["Answer"] or ""))
    except (UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path} is not a readable UTF-8 TSV file: {exc}") from None
    if not out:
        raise InputError(f"{path} has no responses")
    return {u: dict(w) for u, w in out.items()}


def label_counts(
    responses: dict[str, dict[str, set[str]]], label: str = DEFAULT_LABEL
) -> LabelCounts:
    """B_ij, w_i and the median ratio for ``label`` (see the module docstring)."""
    category = label.split(":", 1)[0] if ":" in label else ""
    categories = {
        lab.split(":", 1)[0]
        for workers in responses.values()
        for labs in workers.values()
        for lab in labs
        if ":" in lab
    }
    single_category = categories <= {category}
    votes: dict[str, int] = {}
    answered: dict[str, int] = {}
    for url, workers in responses.items():
        b = sum(1 for labs in workers.values() if label in labs)
        w = 0
        for labs in workers.values():
            in_cat = (
                any(lab.split(":", 1)[0] == category for lab in labs) if category else bool(labs)
            )
            if in_cat or (not labs and single_category):
                w += 1
        votes[url] = b
        answered[url] = w
    ratios = [votes[u] / answered[u] for u in responses if answered[u] > 0]
    median = statistics.median(ratios) if ratios else 0.0
    return LabelCounts(votes, answered, float(median))


def scheme_label(counts: LabelCounts, url: str, scheme: str) -> int:
    """1 when photo ``url`` is positive under ``scheme`` (A, B or C), else 0."""
    b = counts.votes.get(url, 0)
    w = counts.workers.get(url, 0)
    if scheme == "A":
        return int(b > 1)
    if scheme == "B":
        return int(b > 2)
    if scheme == "C":
        return int(b > 1 and w > 0 and b / w > counts.median_ratio)
    raise InputError(f"unknown label scheme {scheme!r} (A, B or C)")


def all_scheme_labels(counts: LabelCounts, url: str) -> dict[str, int]:
    return {s: scheme_label(counts, url, s) for s in SCHEMES}
