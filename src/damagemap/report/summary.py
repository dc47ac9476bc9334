"""The run's headline numbers, counted from its output files (shown on the map and by ``demo``).

Counted here from the public files rather than taken from each stage's own summary, so the
numbers mean the same whichever stage implementation or cached run produced the files.
"""

from __future__ import annotations

import math
from typing import Any

from damagemap.localize import estimate_c_label
from damagemap.report.inputs import RunOutputs
from damagemap.statuses import STATUS_OK, STATUS_USED

#: The three estimates of the paper, as evaluation.json names them.
ESTIMATE_KEYS = ("gps", "footprints", "cam")


def estimates(model: dict[str, Any]) -> tuple[tuple[str, str], ...]:
    """(key, display label) of the three estimates; (c) is named after the detector that
    wrote ``model`` (detections.json): "SfM + segment", "SfM + CAM" or "SfM + detections"."""
    return (
        ("gps", "GPS tags"),
        ("footprints", "Image footprints (SfM + binary)"),
        ("cam", f"{estimate_c_label(model)} (ours)"),
    )


def run_summary(out: RunOutputs) -> dict[str, Any]:
    """Photo counts and, when evaluated, precision/recall/IoU of the three estimates.

    ``photos`` counts the photo files ingest listed (every status but ``ignored``, as
    ingest's own summary and ``report.json`` ``counts.ingest.photos`` do); ``ignored`` the
    other entries of the folder (not photos).
    """
    photos = len(out.images)
    with_gps = sum(1 for f in out.images if f["properties"].get("status") == STATUS_OK)
    georeferenced = sum(1 for f in out.footprints if f["properties"].get("homography") is not None)
    used = len(out.used_footprints)
    damaged = sum(1 for d in out.detections.values() if d.get("is_damage"))
    summary: dict[str, Any] = {
        "photos": photos,
        "ignored": len(out.ignored),
        "with_gps": with_gps,
        "georeferenced": georeferenced,
        STATUS_USED: used,
        "classified_damage": damaged,
        "damage_polygons": len(out.damage),
    }
    if out.evaluation is not None:
        metrics: dict[str, Any] = {}
        for key in ESTIMATE_KEYS:
            m = out.evaluation.get(key)
            if isinstance(m, dict):
                metrics[key] = {
                    k: m.get(k) for k in ("precision", "recall", "iou", "f1") if _finite(m.get(k))
                }
        summary["metrics"] = metrics
    return summary


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def fmt_share(value: Any) -> str:
    """0.873 -> '87.3%'; missing or not finite -> 'n/a'."""
    if not _finite(value):
        return "n/a"
    return f"{100.0 * float(value):.1f}%"


def summary_rows(summary: dict[str, Any], model: dict[str, Any]) -> list[list[str]]:
    """[label, value] rows for a small table (``model``: detections.json's, for the labels)."""
    rows = [
        ["Photos", str(summary["photos"])],
    ]
    if summary.get("ignored"):
        rows.append(["Other files (not photos, ignored)", str(summary["ignored"])])
    rows += [
        ["With GPS", str(summary["with_gps"])],
        ["Georeferenced (SfM)", str(summary["georeferenced"])],
        ["Used (after filters)", str(summary[STATUS_USED])],
        ["Classified as damage", str(summary["classified_damage"])],
    ]
    for key, label in estimates(model):
        m = summary.get("metrics", {}).get(key)
        if m:
            rows.append(
                [
                    label,
                    f"precision {fmt_share(m.get('precision'))}, recall {fmt_share(m.get('recall'))}",
                ]
            )
    return rows
