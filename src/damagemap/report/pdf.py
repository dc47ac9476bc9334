"""``OUT/report.pdf``: one file to send, drawn with matplotlib's PdfPages (no new dependency).

Pages: (1) the run at a glance: the three estimates with their areas (m², ha, acres) and,
when evaluated, precision / recall / IoU / F1, the photo counts per status and the method
in a paragraph; (2) the map figure (the three estimates over the reference); (3) when
evaluated, the evaluation tables (the estimates, ``votes >= k``, the paper's gamma grid);
(4) the settings the run used (``OUT/config.toml``) and the software version.
"""

from __future__ import annotations

import datetime as _dt
import io
import math
import textwrap
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.backends.backend_pdf import PdfPages  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from damagemap import __version__  # noqa: E402
from damagemap.progress import log  # noqa: E402
from damagemap.report.inputs import RunOutputs, run_frame  # noqa: E402
from damagemap.report.summary import estimates, fmt_share  # noqa: E402

A4 = (8.27, 11.69)
M2_PER_ACRE = 4046.8564224

#: The method, as the PDF states it.
METHOD = (
    "Method (Garcia Franceschini, Liu & Amin 2021, extended). Each photo is classified as "
    "flood damage or not by a CNN; its class activation map, thresholded, gives damage "
    "polygons in the photo. Structure from motion (pycolmap) with the photos' GPS as pose "
    "priors registers the photos; an upright ground plane fitted by RANSAC and a fit of yaw, "
    "scale and translation to GPS georeference the model; one RANSAC homography per photo "
    "maps its pixels to the ground. Photos with few homography inliers, that see the horizon, "
    "or whose footprint is too large or too elongated are filtered. Three estimates follow: "
    "(a) the GPS points of the damage photos; (b) the whole ground footprints of the used "
    "damage photos; (c) the damage polygons mapped through the homographies and clipped to "
    "the footprints. (b) and (c) are partitioned into regions with 'votes', the number of "
    "damage photos that cover each region; votes >= 2 keeps what two photos agree on. "
    "Precision is measured inside the evaluation boundary; recall, IoU and F1 within the "
    "area the used photos see."
)


def _area(km2: Any) -> str:
    if not isinstance(km2, int | float) or isinstance(km2, bool) or not math.isfinite(km2):
        return "n/a"
    m2 = float(km2) * 1e6
    return f"{m2:,.0f} m² = {m2 / 1e4:,.2f} ha = {m2 / M2_PER_ACRE:,.2f} acres"


def _text_page(pdf: PdfPages, title: str, blocks: list[tuple[str, str]]) -> None:
    """A page of headed text blocks ("h" heading, "p" wrapped paragraph, "m" monospace)."""
    fig = plt.figure(figsize=A4)
    y = 0.95
    fig.text(0.07, y, title, fontsize=15, weight="bold", va="top")
    y -= 0.045
    for kind, text in blocks:
        if kind == "h":
            y -= 0.01
            fig.text(0.07, y, text, fontsize=11.5, weight="bold", va="top")
            y -= 0.028
        elif kind == "p":
            wrapped = textwrap.fill(text, 100)
            fig.text(0.07, y, wrapped, fontsize=8.8, va="top", linespacing=1.35)
            y -= 0.0158 * (wrapped.count("\n") + 1) + 0.008
        else:
            fig.text(0.05, y, text, fontsize=7.0, va="top", family="monospace", linespacing=1.3)
            y -= 0.0128 * (text.count("\n") + 1) + 0.008
        if y < 0.05:
            pdf.savefig(fig)
            plt.close(fig)
            fig = plt.figure(figsize=A4)
            y = 0.95
    pdf.savefig(fig)
    plt.close(fig)


def _table(rows: list[list[str]], widths: list[int]) -> str:
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=False)) for r in rows)


def _estimates_table(out: RunOutputs) -> str:
    areas = (out.report.get("localize") or {}).get("area_km2") or out.report.get("areas_km2") or {}
    head = ["estimate", "area", "precision", "recall", "IoU", "F1"]
    rows = [head]
    for key, label in estimates(out.model):
        m = (out.evaluation or {}).get(key) or {}
        if key == "gps":
            area = f"{len(out.damage_points)} GPS points"
        else:
            area = _area(areas.get(key, m.get("area_km2")))
        rows.append(
            [
                label,
                area,
                fmt_share(m.get("precision")),
                fmt_share(m.get("recall")),
                fmt_share(m.get("iou")),
                fmt_share(m.get("f1")),
            ]
        )
    return _table(rows, [32, 44, 10, 8, 7, 7])


def _counts(out: RunOutputs) -> str:
    counts = out.report.get("counts") or {}
    lines = []
    names = {
        "ingest": "Photos (ingest status)",
        "georeference": "Footprints (georeference status)",
        "detect": "Classification",
        "localize": "Localize",
    }
    for stage, title in names.items():
        c = counts.get(stage)
        if not isinstance(c, dict) or not c:
            continue
        if stage == "ingest":
            lines.append(_ingest_counts(out, c))
            continue
        lines.append(f"{title}: " + ", ".join(f"{k} {v}" for k, v in c.items()))
    if not lines:
        lines.append(f"Photos: {len(out.images)}; footprints: {len(out.footprints)}")
    return "\n".join(lines)


def _ingest_counts(out: RunOutputs, c: dict[str, Any]) -> str:
    """'Photos (ingest status): 5 photos: ok 3, no_gps 1, unreadable 1; 1 other file ignored'.

    ``ignored`` entries are not photos: they are named apart, never in the photo total (the
    total is the one the map's summary and ingest's log give: the photos of images.geojson).
    """
    statuses = {k: v for k, v in c.items() if k not in ("photos", "ignored")}
    photos = len(out.images) if out.images or out.ignored else c.get("photos")
    if not isinstance(photos, int):
        photos = sum(v for v in statuses.values() if isinstance(v, int))
    text = f"Photos (ingest status): {photos} photos"
    if statuses:
        text += ": " + ", ".join(f"{k} {v}" for k, v in statuses.items())
    ignored = c.get("ignored") or len(out.ignored)
    if ignored:
        text += f"; {ignored} other file(s) ignored (not photos)"
    return text


def _evaluation_blocks(
    ev: dict[str, Any], labels: tuple[tuple[str, str], ...]
) -> list[tuple[str, str]]:
    """The evaluation page: reference, the estimates (``labels``) and the gamma grids."""
    blocks: list[tuple[str, str]] = []
    ref = ev.get("reference") or {}
    bnd = ev.get("boundary") or {}
    blocks.append(
        (
            "p",
            f"Reference: {ref.get('path', 'n/a')} ({_area(ref.get('area_km2'))}). "
            f"Boundary: {bnd.get('path', 'none') if bnd else 'none'}. "
            f"Area the used photos see: {_area(ev.get('seen_km2'))}.",
        )
    )
    rows = [["estimate", "precision", "recall", "IoU", "F1"]]
    for key, label in labels:
        m = ev.get(key) or {}
        rows.append([label, *(fmt_share(m.get(k)) for k in ("precision", "recall", "iou", "f1"))])
        for k, vm in sorted(((m.get("votes") or {}) if isinstance(m, dict) else {}).items()):
            if isinstance(vm, dict):
                rows.append(
                    [
                        f"  votes >= {k}",
                        *(fmt_share(vm.get(x)) for x in ("precision", "recall", "iou", "f1")),
                    ]
                )
    blocks += [
        ("h", "The three estimates against the reference"),
        ("m", _table(rows, [34, 10, 10, 10, 10])),
    ]
    from damagemap.report.figures import grid_cells

    cells = grid_cells(ev.get("grid") or {})
    if cells:
        aspects = sorted({k[0] for k in cells})
        areas = sorted({k[1] for k in cells})
        for est in ("footprints", "cam"):
            head = ["aspect \\ area km2", *(f"{a:g}" for a in areas)]
            body = [
                [f"{r:g}", *(fmt_share((cells.get((r, a)) or {}).get(est)) for a in areas)]
                for r in aspects
            ]
            blocks += [
                (
                    "h",
                    f"Precision per gamma_area x gamma_aspect: {dict(labels)[est]}",
                ),
                ("m", _table([head, *body], [18] + [9] * len(areas))),
            ]
    return blocks


def _map_page(pdf: PdfPages, out: RunOutputs) -> bool:
    from damagemap.report.figures import estimates_figure

    frame = run_frame(out)
    fig: Figure | None = estimates_figure(out, frame) if frame is not None else None
    if fig is None:
        return False
    # Landscape A4: the three maps side by side.
    fig.set_size_inches(11.69, 8.27)
    fig.tight_layout(rect=(0.02, 0.05, 0.98, 0.95))
    fig.text(
        0.02,
        0.02,
        "Map figure: the three estimates (red) over the reference (blue) and the boundary.",
        fontsize=9,
    )
    pdf.savefig(fig)
    plt.close(fig)
    return True


def write_pdf(out: RunOutputs) -> dict[str, Any]:
    """Write ``OUT/report.pdf``; returns its path and the sections it holds."""
    sections: list[str] = []
    settings_text = ""
    if out.work.config_toml.exists():
        settings_text = out.work.config_toml.read_text(encoding="utf-8")
    buf = io.BytesIO()
    with PdfPages(buf) as pdf:
        created = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
        blocks: list[tuple[str, str]] = [
            (
                "p",
                f"Run folder: {out.work.root.resolve()}  |  damagemap {__version__}  |  {created}",
            ),
            ("h", "The three estimates"),
            ("m", _estimates_table(out)),
            (
                "p",
                "Precision, recall, IoU and F1 are shown when the run was evaluated against a "
                "reference extent ('damagemap evaluate'); n/a otherwise.",
            ),
            ("h", "Counts per status"),
            ("m", _counts(out)),
            ("h", "Method"),
            ("p", METHOD),
        ]
        sections += ["estimates", "counts", "method"]
        _text_page(pdf, "damagemap report", blocks)
        if _map_page(pdf, out):
            sections.append("map")
        if out.evaluation is not None:
            _text_page(pdf, "Evaluation", _evaluation_blocks(out.evaluation, estimates(out.model)))
            sections.append("evaluation")
        settings_blocks: list[tuple[str, str]] = [
            ("p", f"damagemap version {__version__}. Settings from {out.work.config_toml.name}:"),
        ]
        lines = settings_text.splitlines() or ["(no config.toml in the run folder)"]
        for i in range(0, len(lines), 70):
            settings_blocks.append(("m", "\n".join(lines[i : i + 70])))
        _text_page(pdf, "Settings and software version", settings_blocks)
        sections += ["settings", "version"]
        info = pdf.infodict()
        info["Title"] = f"damagemap report: {out.work.root.resolve().name}"
        info["Creator"] = f"damagemap {__version__}"
    out.work.write_bytes(out.work.report_pdf, buf.getvalue())
    log.info("report: wrote %s (%s)", out.work.report_pdf, ", ".join(sections))
    return {"pdf": str(out.work.report_pdf), "pdf_sections": sections}
