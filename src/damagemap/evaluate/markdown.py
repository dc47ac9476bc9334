"""Evaluate, step 5: ``evaluation.md``, the three estimates side by side for a reader."""

from __future__ import annotations

from typing import Any


def pct(value: float | None) -> str:
    """A share as ``12.3%`` (``n/a`` when undefined)."""
    return "n/a" if value is None else f"{100 * value:.1f}%"


def evaluation_markdown(result: dict[str, Any], label: str = "SfM + CAM") -> str:
    """``evaluation.md``: the three estimates side by side, the vote levels and the gamma grid.

    ``label`` names estimate (c) after the detector (``SfM + segment``, ``SfM + CAM``,
    ``SfM + detections``: :func:`damagemap.localize.estimate_c_label`).
    """
    gps, fps, cam = result["gps"], result["footprints"], result["cam"]
    short = label.removeprefix("SfM + ")
    lines = [
        "# Evaluation",
        "",
        f"Reference: `{result['reference']['path']}` ({result['reference']['crs']}, "
        f"{result['reference']['area_km2']:.3f} km2; {result['reference']['empty_records']} empty records, "
        f"{result['reference']['repaired']} repaired)."
        + (
            f" Boundary: `{result['boundary']['path']}`."
            if result["boundary"]
            else " No boundary (all estimates count)."
        ),
        f"Area the used photos see: {result['seen_km2']:.3f} km2, of which {result['reference']['area_seen_km2']:.3f} km2 is in the reference.",
        "",
        "| estimate | precision | recall | IoU | F1 | size |",
        "|---|---:|---:|---:|---:|---:|",
        f"| (a) GPS points | {pct(gps['precision'])} | {pct(gps['recall'])} | {pct(gps['iou'])} | {pct(gps['f1'])} | {gps['points']} points |",
        f"| (b) footprints (SfM + classification) | {pct(fps['precision'])} | {pct(fps['recall'])} | {pct(fps['iou'])} | {pct(fps['f1'])} | {fps['area_km2']:.3f} km2 |",
        f"| (c) {label} | {pct(cam['precision'])} | {pct(cam['recall'])} | {pct(cam['iou'])} | {pct(cam['f1'])} | {cam['area_km2']:.3f} km2 |",
        "",
        "Precision as in the paper (inside the boundary); recall, IoU and F1 within the area the "
        "used photos see. For GPS, photos are the units (FN = no-damage photo inside the reference).",
    ]
    order = result.get("paper_order_holds")
    lines += [
        "",
        f"Paper's order ({short} > footprints > GPS precision): {'holds' if order else ('undefined' if order is None else 'does NOT hold')}.",
    ]
    lines += _votes_table(fps, cam, short)
    grid = result["grid"]
    for key, title in (("footprints", "SfM + binary classification"), ("cam", label)):
        lines += [
            "",
            f"## Precision grid: {title}",
            "",
            "rows: max aspect ratio (gamma_aspect); columns: max footprint area (gamma_area, km2)",
            "",
        ]
        lines.append(
            "| aspect \\ area | " + " | ".join(f"{a:g}" for a in grid["max_area_km2"]) + " |"
        )
        lines.append("|---|" + "---:|" * len(grid["max_area_km2"]))
        for r, row in zip(grid["max_aspect"], grid["precision"][key], strict=True):
            lines.append(f"| {r:g} | " + " | ".join(pct(v) for v in row) + " |")
    if result.get("figure"):
        lines += ["", f"![close-up of true and false positives]({result['figure']})"]
    return "\n".join(lines) + "\n"


def _votes_table(fps: dict[str, Any], cam: dict[str, Any], short: str) -> list[str]:
    levels = sorted({k for est in (fps, cam) for k in est.get("votes", {})}, key=int)
    if not levels:
        return []
    lines = [
        "",
        "## Regions seen as damage by at least k photos",
        "",
        "| k | estimate | precision | recall | IoU | area |",
        "|---:|---|---:|---:|---:|---:|",
    ]
    for k in levels:
        for name, est in (("footprints", fps), (short, cam)):
            m = est["votes"][k]
            lines.append(
                f"| {k} | {name} | {pct(m['precision'])} | {pct(m['recall'])} | {pct(m['iou'])} | {m['area_km2']:.3f} km2 |"
            )
    return lines
