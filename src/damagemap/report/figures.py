"""The paper's figures for a run, as PNGs in ``OUT/figures/`` (matplotlib, Agg backend).

- ``polygon_tracing.png`` (paper Fig. 1 and the appendix sample): original photo, damage
  mask (CAM or segmentation) and traced damage polygons for a few damage photos;
- ``photos_map.png`` (Fig. 2): the photos' GPS tags coloured by damage probability, with
  the evaluation boundary and the reference extent when evaluated;
- ``estimates.png`` (Fig. 3): the three estimates (GPS tags, image footprints, SfM + the
  detector) against the reference, precision in each title when evaluated;
- ``sensitivity_grid.png`` (Table 1): precision of the two footprint-based estimates over
  the gamma_aspect x gamma_area grid, when evaluation.json has the grid.

The close-up of true/false-positive areas (appendix) is written by the evaluate stage as
``figures/closeup.png`` and is not redrawn here.

Maps are drawn in the run's local UTM frame (metres), so shapes are not stretched by
longitude convergence.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")  # Headless: no display on a server, and no GUI toolkit import cost.

import numpy as np  # noqa: E402
from matplotlib import pyplot as plt  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.collections import PatchCollection  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import PathPatch  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402
from shapely.geometry.base import BaseGeometry  # noqa: E402

from damagemap.evaluate.figure import polygon_path  # noqa: E402
from damagemap.geo import LocalFrame, feature_geometry  # noqa: E402
from damagemap.localize import estimate_c_label  # noqa: E402
from damagemap.progress import log  # noqa: E402
from damagemap.report.inputs import RunOutputs, run_frame  # noqa: E402
from damagemap.report.summary import estimates, fmt_share  # noqa: E402
from damagemap.report.webmap import PROBABILITY_CMAP  # noqa: E402

#: Photos shown in polygon_tracing.png.
SAMPLE_PHOTOS = 4
REFERENCE_STYLE = {"facecolor": "#4a90d9", "edgecolor": "#1f4e9c", "alpha": 0.35, "linewidth": 0.6}
ESTIMATE_STYLE = {"facecolor": "#de2d26", "edgecolor": "#a50f15", "alpha": 0.6, "linewidth": 0.6}


def write_figures(out: RunOutputs) -> list[str]:
    """Write every figure the run's outputs allow; returns the paths written."""
    written: list[str] = []
    frame = run_frame(out)
    makers = [
        ("polygon_tracing.png", lambda: _polygon_tracing(out)),
        ("photos_map.png", lambda: _photos_map(out, frame) if frame else None),
        ("estimates.png", lambda: estimates_figure(out, frame) if frame else None),
        ("sensitivity_grid.png", lambda: _sensitivity_grid(out)),
    ]
    for name, make in makers:
        try:
            fig = make()
        except Exception as exc:  # One unexpected input must not cost the other figures.
            log.warning("report: figure %s not drawn (%s: %s)", name, type(exc).__name__, exc)
            continue
        if fig is None:
            continue
        target = out.work.figures_dir / name
        with out.work.atomic_path(target) as tmp:
            fig.savefig(tmp, dpi=120, format="png")
        plt.close(fig)
        written.append(str(target))
    return written


# -- geometry drawing ---------------------------------------------------------------------


def _draw_geometry(
    ax: Axes, out: RunOutputs, geom: BaseGeometry | None, frame: LocalFrame, **style: Any
) -> None:
    if geom is None or geom.is_empty:
        return
    # The same layers are drawn in several panels and again for the PDF: their paths once.
    paths, points = out.memoized(
        f"local_paths:{id(geom)}", (geom, frame), lambda: _local_paths(geom, frame)
    )
    if paths:
        patches = [PathPatch(path) for path in paths]
        ax.add_collection(PatchCollection(patches, match_original=False, **style))
    if points:
        ax.scatter(
            [p.x for p in points],
            [p.y for p in points],
            s=10,
            c=style.get("facecolor", "k"),
            zorder=3,
        )


def _local_paths(geom: BaseGeometry, frame: LocalFrame) -> tuple[list[Any], list[Any]]:
    """``geom`` in the local frame: the paths of its polygons and its points."""
    local = frame.geometry_to_local(geom)
    polys = [
        g for g in getattr(local, "geoms", [local]) if g.geom_type in ("Polygon", "MultiPolygon")
    ]
    paths = [path for path in (polygon_path(p) for p in polys) if path is not None]
    points = [g for g in getattr(local, "geoms", [local]) if g.geom_type == "Point"]
    return paths, points


def _finish_map(ax: Axes, out: RunOutputs, extent: BaseGeometry | None, frame: LocalFrame) -> None:
    ax.set_aspect("equal")
    if extent is not None and not extent.is_empty:
        minx, miny, maxx, maxy = out.memoized(
            f"local_bounds:{id(extent)}",
            (extent, frame),
            lambda: frame.geometry_to_local(extent).bounds,
        )
        pad = 0.05 * max(maxx - minx, maxy - miny, 50.0)
        ax.set_xlim(minx - pad, maxx + pad)
        ax.set_ylim(miny - pad, maxy + pad)
    else:
        ax.autoscale_view()
    # Kilometres without an offset: UTM northings in metres need a "+3.37e6" offset label
    # that collides with the title.
    km = FuncFormatter(lambda v, _pos: f"{v / 1000:.1f}")
    ax.xaxis.set_major_formatter(km)
    ax.yaxis.set_major_formatter(km)
    ax.set_xlabel(f"easting (km, {frame.crs_name})")
    ax.set_ylabel("northing (km)")
    ax.tick_params(labelsize=7)


def _map_extent(out: RunOutputs) -> BaseGeometry | None:
    import shapely

    # The evaluation boundary when there is one; else what the used photos see (filtered
    # footprints can be kilometres long and would shrink everything else to a dot).
    if out.boundary is not None:
        return out.boundary
    parts = [
        g
        for g in (out.union("used_footprints"), out.union("damage"), out.union("images"))
        if g is not None
    ]
    if not parts:
        return out.reference
    extent: BaseGeometry = out.memoized(
        "map_extent", tuple(parts), lambda: shapely.union_all(parts)
    )
    return extent


# -- the figures --------------------------------------------------------------------------


def _damage_share(det: dict[str, Any]) -> float:
    """Share of the photo covered by its damage polygons (holes subtracted)."""
    from shapely.geometry import Polygon

    w, h = float(det.get("width") or 0), float(det.get("height") or 0)
    if w <= 0 or h <= 0:
        return 0.0
    area = 0.0
    for poly in det.get("polygons") or []:
        try:
            area += Polygon(poly.get("exterior") or [], poly.get("holes") or []).area
        except (ValueError, TypeError):
            continue
    return min(1.0, area / (w * h))


def _sample_images(out: RunOutputs) -> list[dict[str, Any]]:
    """Damage photos whose polygons cover part of the frame (what the figure is meant to
    show: where in the photo the damage is), most confident first; then the other damage
    photos; then the rest."""
    dets = sorted(out.detections.values(), key=lambda d: -float(d.get("probability") or 0.0))
    damage = [d for d in dets if d.get("is_damage") and d.get("polygons")]
    partial = [d for d in damage if 0.1 <= _damage_share(d) <= 0.85]
    rest = [d for d in damage if d not in partial] + [d for d in dets if d not in damage]
    return (partial + rest)[:SAMPLE_PHOTOS]


#: The detector's mask per method (detections.json ``model.method``): panel title and the
#: name in the figure's title.
_MASK_NAMES = {
    "cam": ("CAM mask", "class activation map"),
    "segment": ("Segmentation mask", "segmentation mask"),
}


def _polygon_tracing(out: RunOutputs) -> Figure | None:
    samples = _sample_images(out)
    if not samples:
        return None
    mask_title, mask_name = _MASK_NAMES.get(
        str(out.model.get("method")), ("Damage mask", "damage mask")
    )
    fig, axes = plt.subplots(len(samples), 3, figsize=(11, 2.6 * len(samples)), squeeze=False)
    for row, det in zip(axes, samples, strict=True):
        _tracing_row(out, row, det, mask_title)
    fig.suptitle(f"Stages of polygon tracing: photo, {mask_name}, damage polygons")
    fig.tight_layout()
    return fig


def _tracing_row(out: RunOutputs, row: Any, det: dict[str, Any], mask_title: str) -> None:
    """One photo: the photo, the detector's mask and the traced polygons over the photo."""
    from PIL import Image

    image = str(det.get("image"))
    w, h = int(det.get("width") or 0), int(det.get("height") or 0)
    photo_path = out.photo_path(image)
    photo = None
    if photo_path is not None:
        with Image.open(photo_path) as img:
            if not (w and h):
                w, h = img.size
            img.thumbnail((900, 900))  # polygons stay in full-resolution pixels (extent)
            photo = np.asarray(img.convert("RGB"))
    mask_path = out.work.mask_png(image)
    mask = None
    if mask_path.is_file():
        with Image.open(mask_path) as m:
            mask = np.asarray(m.convert("L"), dtype=float) / 255.0
    extent = (0, w, h, 0) if w and h else None
    for ax, title in zip(row, ("Original image", mask_title, "Polygon tracing"), strict=True):
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(title, fontsize=9)
    if photo is not None:
        row[0].imshow(photo, extent=extent)
        row[2].imshow(photo, extent=extent)
    else:
        # The photo folder moved: show the detect stage's overlay instead, if any.
        overlay = out.work.cam_overlay(image)
        if overlay.is_file():
            with Image.open(overlay) as img:
                row[0].imshow(np.asarray(img.convert("RGB")))
        else:
            row[0].text(
                0.5, 0.5, "photo not found", ha="center", va="center", transform=row[0].transAxes
            )
    if mask is not None:
        row[1].imshow(mask, cmap="inferno", vmin=0, vmax=1, extent=extent)
    else:
        row[1].text(0.5, 0.5, "no mask", ha="center", va="center", transform=row[1].transAxes)
    _draw_pixel_polygons(row[2], det.get("polygons") or [])
    if extent is not None:
        # Photo, mask and polygons share full-resolution pixel coordinates (not the overlay).
        for ax, has_pixels in zip(row, (photo is not None, mask is not None, True), strict=True):
            if has_pixels:
                ax.set_xlim(0, w)
                ax.set_ylim(h, 0)
    prob = det.get("probability")
    label = f"{image}\np = {prob:.2f}" if isinstance(prob, int | float) else image
    row[0].set_ylabel(label, fontsize=7, rotation=0, ha="right", va="center", labelpad=8)


def _draw_pixel_polygons(ax: Axes, polygons: list[dict[str, Any]]) -> None:
    """detections.json polygons (pixels): filled exteriors, outlined holes."""
    for poly in polygons:
        ext = np.asarray(poly.get("exterior") or [], dtype=float)
        if len(ext) >= 3:
            ax.fill(
                ext[:, 0],
                ext[:, 1],
                facecolor="#ff2020",
                alpha=0.35,
                edgecolor="#ff2020",
                linewidth=1.2,
            )
        for hole in poly.get("holes") or []:
            hxy = np.asarray(hole, dtype=float)
            if len(hxy) >= 3:
                ax.plot(hxy[:, 0], hxy[:, 1], color="#ffff00", linewidth=0.8)


def _photos_map(out: RunOutputs, frame: LocalFrame) -> Figure | None:
    pts: list[tuple[dict[str, Any], BaseGeometry]] = []
    for f in out.images:
        g = feature_geometry(f)
        if g is not None and g.geom_type == "Point":
            pts.append((f, g))
    if not pts:
        return None
    fig, ax = plt.subplots(figsize=(7, 6))
    _draw_context(ax, out, frame, boundary_width=1.2)
    xs, ys, cs = [], [], []
    for f, g in pts:
        x, y = frame.to_local(g.x, g.y)
        xs.append(float(x))
        ys.append(float(y))
        det = out.detections.get(str(f["properties"].get("image")))
        p = det.get("probability") if det else None
        cs.append(float(p) if isinstance(p, int | float) else math.nan)
    cs_arr = np.asarray(cs)
    cmap = matplotlib.colormaps[PROBABILITY_CMAP].with_extremes(bad="#8c8c8c")
    sc = ax.scatter(
        xs,
        ys,
        c=np.ma.masked_invalid(cs_arr),
        cmap=cmap,
        vmin=0,
        vmax=1,
        s=28,
        edgecolors="k",
        linewidths=0.4,
        zorder=4,
    )
    fig.colorbar(sc, ax=ax, label="damage probability", fraction=0.046, pad=0.04)
    _finish_map(ax, out, _map_extent(out), frame)
    title = f"Photo GPS tags ({len(pts)} photos)"
    if out.reference is not None:
        title += ", reference extent in blue"
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return fig


def _draw_context(ax: Axes, out: RunOutputs, frame: LocalFrame, boundary_width: float) -> None:
    """The reference extent (filled) and the evaluation boundary (dashed) under a map."""
    _draw_geometry(ax, out, out.reference, frame, **REFERENCE_STYLE)
    _draw_geometry(
        ax,
        out,
        out.boundary,
        frame,
        facecolor="none",
        edgecolor="#222222",
        linewidth=boundary_width,
        linestyle="--",
    )


def estimates_figure(out: RunOutputs, frame: LocalFrame) -> Figure | None:
    """The three estimates side by side (paper Fig. 3), with their precision and recall."""
    layers = {"gps": "damage_points", "footprints": "damage_footprints", "cam": "damage"}
    if not any(getattr(out, layer) for layer in layers.values()):
        return None
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2))
    extent = _map_extent(out)
    for ax, (key, label) in zip(axes, estimates(out.model), strict=True):
        _draw_context(ax, out, frame, boundary_width=1.0)
        # The union, not each region: the vote regions partition it, and their shared edges
        # would hide the fill.
        _draw_geometry(ax, out, out.union(layers[key]), frame, **ESTIMATE_STYLE)
        _finish_map(ax, out, extent, frame)
        metrics = (out.evaluation or {}).get(key)
        if isinstance(metrics, dict):
            label += f"\nPrec: {fmt_share(metrics.get('precision'))}, Rec: {fmt_share(metrics.get('recall'))}"
        ax.set_title(label, fontsize=10)
    caption = "Damage estimates (red)"
    if out.reference is not None:
        caption += " against the reference extent (blue)"
    fig.suptitle(caption)
    fig.tight_layout()
    return fig


# -- sensitivity grid ---------------------------------------------------------------------

_AREA_KEYS = ("max_area_km2", "gamma_area", "max_footprint_area_km2", "area_km2", "area")
_ASPECT_KEYS = ("max_aspect", "gamma_aspect", "max_footprint_aspect", "aspect")


def _first(d: dict[str, Any], keys: tuple[str, ...]) -> Any:
    for k in keys:
        if k in d:
            return d[k]
    return None


def _precision(cell: dict[str, Any], estimate: str) -> float | None:
    value = cell.get(estimate)
    if isinstance(value, dict):
        value = value.get("precision")
    if value is None:
        value = cell.get(f"{estimate}_precision", cell.get(f"precision_{estimate}"))
    return float(value) if isinstance(value, int | float) else None


def grid_cells(grid: Any) -> dict[tuple[float, float], dict[str, float | None]]:
    """evaluation.json ``grid`` as {(gamma_aspect, gamma_area): {"footprints": p, "cam": p}}."""
    rows = grid
    if isinstance(grid, dict):
        rows = grid.get("cells") or grid.get("rows") or grid.get("results") or []
    cells: dict[tuple[float, float], dict[str, float | None]] = {}
    for row in rows if isinstance(rows, list) else []:
        if not isinstance(row, dict):
            continue
        area, aspect = _first(row, _AREA_KEYS), _first(row, _ASPECT_KEYS)
        if not isinstance(area, int | float) or not isinstance(aspect, int | float):
            continue
        cells[(float(aspect), float(area))] = {e: _precision(row, e) for e in ("footprints", "cam")}
    return cells


def _sensitivity_grid(out: RunOutputs) -> Figure | None:
    if out.evaluation is None:
        return None
    cells = grid_cells(out.evaluation.get("grid"))
    if not cells:
        return None
    aspects = sorted({a for a, _ in cells})
    areas = sorted({r for _, r in cells})
    fig, axes = plt.subplots(1, 2, figsize=(11, 1.2 + 0.45 * len(aspects)))
    cmap = matplotlib.colormaps["Greens"]
    for ax, (estimate, title) in zip(
        axes,
        (("footprints", "SfM + binary classification"), ("cam", estimate_c_label(out.model))),
        strict=True,
    ):
        ax.axis("off")
        text, colours = [], []
        for a in aspects:
            trow, crow = [], []
            for r in areas:
                p = cells.get((a, r), {}).get(estimate)
                trow.append("–" if p is None else f"{100 * p:.0f}")
                crow.append("#ffffff" if p is None else cmap(0.05 + 0.45 * p))
            text.append(trow)
            colours.append(crow)
        table = ax.table(
            cellText=text,
            cellColours=colours,
            rowLabels=[f"γ_aspect {a:g}" for a in aspects],
            colLabels=[f"{r:g} km²" for r in areas],
            loc="center",
            cellLoc="center",
        )
        table.scale(1, 1.4)
        table.auto_set_font_size(False)
        table.set_fontsize(9)
        ax.set_title(title, fontweight="bold", fontsize=10)
    fig.suptitle(
        "Precision (%) for footprint filters: rows γ_aspect (max aspect ratio), "
        "columns γ_area (max footprint area)",
        fontsize=10,
    )
    fig.tight_layout()
    return fig


def figure_paths(figures_dir: Path) -> list[Path]:
    return sorted(figures_dir.glob("*.png"))
