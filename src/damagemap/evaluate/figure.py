"""Evaluate, step 6: ``figures/closeup.png``, true and false positives of (b) and (c)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from damagemap.evaluate.markdown import pct
from damagemap.polygons import polygonal
from damagemap.workdir import WorkDir

#: Runs wider than this (metres) are zoomed on their largest region, as the paper's close-up.
ZOOM_ABOVE_M = 6000.0
ZOOM_HALF_WIDTH_M = 2000.0


def polygon_path(geom: BaseGeometry, unit: float = 1.0) -> Any:
    """A shapely (Multi)Polygon as one matplotlib path with its holes (even-odd fill), the
    coordinates divided by ``unit``; None when it has no ring to draw."""
    from matplotlib.path import Path as MplPath

    rings = [
        np.asarray(ring.coords)[:, :2]
        for poly in shapely.get_parts(geom)
        if poly.geom_type == "Polygon" and not poly.is_empty
        for ring in (poly.exterior, *poly.interiors)
    ]
    rings = [r for r in rings if len(r) >= 4]
    if not rings:
        return None
    codes = [
        code
        for r in rings
        for code in [MplPath.MOVETO] + [MplPath.LINETO] * (len(r) - 2) + [MplPath.CLOSEPOLY]
    ]
    return MplPath(np.concatenate(rings) / unit, codes)


def _draw(ax: Any, geom: BaseGeometry, **kwargs: Any) -> None:
    """Fill a (multi)polygon with holes on a matplotlib axis (coordinates in km)."""
    from matplotlib.patches import PathPatch

    for poly in shapely.get_parts(polygonal(geom)):
        path = polygon_path(poly, unit=1000.0)
        if path is not None:
            ax.add_patch(PathPatch(path, **kwargs))


def _view(footprints: BaseGeometry, cam: BaseGeometry) -> tuple[float, float, float, float]:
    """The figure's extent (metres): the estimates, or their largest region when wide."""
    extent = footprints if not footprints.is_empty else cam
    x0, y0, x1, y1 = extent.bounds
    if max(x1 - x0, y1 - y0) > ZOOM_ABOVE_M:
        # A parish-wide run: zoom on the largest CAM region, as the paper's close-up does.
        parts = list(shapely.get_parts(cam if not cam.is_empty else footprints))
        centre = max(parts, key=lambda g: g.area).centroid
        half = ZOOM_HALF_WIDTH_M
        x0, y0, x1, y1 = centre.x - half, centre.y - half, centre.x + half, centre.y + half
    pad = 0.05 * max(x1 - x0, y1 - y0, 1.0)
    return x0 - pad, y0 - pad, x1 + pad, y1 + pad


def closeup_figure(
    work: WorkDir,
    footprints: BaseGeometry,
    cam: BaseGeometry,
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
    result: dict[str, Any],
    label: str = "SfM + CAM",
) -> Path | None:
    """``figures/closeup.png``: true (dark blue) and false (red) positives of (b) and (c)
    (``label``: estimate (c)'s name)."""
    if footprints.is_empty and cam.is_empty:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    x0, y0, x1, y1 = _view(footprints, cam)

    def clip(g: BaseGeometry) -> BaseGeometry:
        return polygonal(shapely.clip_by_rect(g, x0, y0, x1, y1))

    ref_c = clip(reference)
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.5), constrained_layout=True)
    for ax, (name, key, est) in zip(
        axes,
        (
            ("Image footprints (SfM + classification)", "footprints", footprints),
            (label, "cam", cam),
        ),
        strict=True,
    ):
        est_c = clip(est if boundary is None else est.intersection(boundary))
        _draw(ax, ref_c, facecolor="#d9d9d9", edgecolor="#8c8c8c", linewidth=0.5)
        _draw(ax, est_c.intersection(ref_c), facecolor="#08306b", edgecolor="none")
        _draw(ax, est_c.difference(ref_c), facecolor="#d7301f", edgecolor="none")
        if boundary is not None:
            _draw(
                ax,
                clip(boundary),
                facecolor="none",
                edgecolor="black",
                linewidth=0.8,
                linestyle="--",
            )
        ax.set_xlim(x0 / 1000, x1 / 1000)
        ax.set_ylim(y0 / 1000, y1 / 1000)
        ax.set_aspect("equal")
        ax.ticklabel_format(useOffset=False, style="plain")
        ax.set_title(f"{name}\nprecision {pct(result[key]['precision'])}", fontsize=10)
        ax.set_xlabel(f"easting (km, {result['local_crs']})")
        ax.set_ylabel("northing (km)")
    axes[1].legend(
        handles=[
            Patch(facecolor="#08306b", label="true positive (in reference)"),
            Patch(facecolor="#d7301f", label="false positive"),
            Patch(facecolor="#d9d9d9", edgecolor="#8c8c8c", label="reference extent"),
        ],
        loc="lower right",
        fontsize=8,
    )
    target = work.closeup_png
    with work.atomic_path(target) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    return target
