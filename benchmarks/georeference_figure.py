"""Figure of a georeference run: footprints (coloured by status) over the photos' GPS points.

Usage::

    .venv/bin/python benchmarks/georeference_figure.py OUT docs/figures/seneca_footprints.png \\
        [--truth SIM]   # a simulated flight: also draws the true footprints (dashed)

Everything is drawn in the run's local UTM frame (metres).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from shapely.geometry import shape  # noqa: E402

from damagemap.geo import LocalFrame, read_geojson  # noqa: E402
from damagemap.workdir import WorkDir, atomic_path  # noqa: E402

COLOURS = {
    "used": "tab:green",
    "low_inliers": "tab:orange",
    "too_large": "tab:red",
    "too_elongated": "tab:purple",
    "horizon": "tab:gray",
}


def _draw(ax, geom, **kw) -> None:  # type: ignore[no-untyped-def]
    polys = getattr(geom, "geoms", [geom])
    for poly in polys:
        if poly.geom_type == "Polygon":
            x, y = poly.exterior.xy
            ax.plot(x, y, **kw)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", type=Path, help="output folder of a georeference run")
    ap.add_argument("png", type=Path)
    ap.add_argument("--truth", type=Path, help="simulated flight folder (draws true footprints)")
    ap.add_argument("--title", default=None)
    args = ap.parse_args()
    work = WorkDir(args.out, create=False)
    doc = json.loads(work.georeference_json.read_text())
    frame = LocalFrame(int(doc["crs"].split(":")[1]))
    fig, ax = plt.subplots(figsize=(8, 8))
    if args.truth:
        from damagemap.simulate import load_truth

        for geom in load_truth(args.truth).footprints().values():
            _draw(ax, geom, color="k", lw=0.6, ls="--", alpha=0.5)
    seen = set()
    for f in read_geojson(work.footprints_geojson):
        if f["geometry"] is None:
            continue
        status = f["properties"]["status"]
        geom = frame.geometry_to_local(shape(f["geometry"]))
        label = status if status not in seen else None
        seen.add(status)
        _draw(ax, geom, color=COLOURS.get(status, "tab:blue"), lw=1.0, label=label)
    pts = [f for f in read_geojson(work.images_geojson) if f["geometry"] is not None]
    xs, ys = frame.to_local(
        [f["geometry"]["coordinates"][0] for f in pts],
        [f["geometry"]["coordinates"][1] for f in pts],
    )
    registered = [
        f["properties"].get("georeference_status")
        not in (None, "not_registered", "no_overlap", "no_features", "not_usable")
        for f in pts
    ]
    ax.scatter(xs[registered], ys[registered], s=10, c="k", zorder=3, label="GPS (registered)")
    ax.scatter(
        xs[[not r for r in registered]],
        ys[[not r for r in registered]],
        s=16,
        c="r",
        marker="x",
        zorder=3,
        label="GPS (not registered)",
    )
    ax.set_aspect("equal")
    ax.set_xlabel(f"easting (m, {doc['crs']})")
    ax.set_ylabel("northing (m)")
    res = doc["gps_residual_m"]["median"]
    ax.set_title(
        args.title or f"{doc['registered']}/{doc['total']} registered, GPS residual median {res} m"
    )
    ax.legend(loc="best", fontsize=8)
    ax.ticklabel_format(useOffset=False, style="plain")
    args.png.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.png) as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png")
    print(args.png)


if __name__ == "__main__":
    main()
