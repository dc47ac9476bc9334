"""Damage layers before / after the cleaning (snap grid + minimum piece area), side by side.

    .venv/bin/python benchmarks/gis_outputs.py RUN_DIR [--baseline OLD_RUN_DIR] [--repeat 3]

``RUN_DIR`` is a finished run (e.g. ``benchmarks/localize_evaluate.py --georeference truth``
writes ``OUT/truth``). Localize is rerun in copies of it with ``localize.min_region_area_m2 = 0``
(every face of the partition kept) and with the default; ``--baseline`` adds a run folder written
by an earlier version of the code, read as it is. For the ``damage`` and ``damage_footprints``
GeoPackage layers it prints features, parts, vertices, features and parts under the minimum
area, null / empty geometries in the GeoJSON, the GeoJSON size and the time matplotlib takes
to draw the layer (median of ``--repeat``, Agg, 1600 x 1200 px).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

LAYERS = ("damage", "damage_footprints")


def draw_seconds(geoms: list[Any], repeat: int) -> float:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import shapely
    from matplotlib.collections import PathCollection
    from matplotlib.path import Path as MplPath

    from damagemap.evaluate.figure import polygon_path

    def paths() -> list[MplPath]:
        parts = [poly for g in geoms for poly in shapely.get_parts(g)]
        return [p for p in map(polygon_path, parts) if p is not None]

    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fig, ax = plt.subplots(figsize=(8, 6), dpi=200)
        ax.add_collection(PathCollection(paths(), facecolor="#de2d26", edgecolor="#a50f15", lw=0.3))
        ax.autoscale()
        fig.canvas.draw()
        plt.close(fig)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def layer_stats(run: Path, layer: str, min_area: float, repeat: int) -> dict[str, Any]:
    import shapely

    from damagemap.gis import read_vector

    data = read_vector(run / "damagemap.gpkg", layer=layer)
    geoms = [g for g in data.geometries if g is not None and not g.is_empty]
    parts = [p for g in geoms for p in shapely.get_parts(g)]
    name = {"damage": "damage.geojson", "damage_footprints": "damage_footprints.geojson"}[layer]
    fc = json.loads((run / name).read_text())
    nulls = sum(1 for f in fc["features"] if not f.get("geometry"))
    return {
        "features": len(data.geometries),
        "parts": len(parts),
        "vertices": int(sum(shapely.get_num_coordinates(g) for g in geoms)),
        "features_below_min": sum(1 for g in geoms if g.area < min_area),
        "parts_below_min": sum(1 for p in parts if p.area < min_area),
        "null_geometries": nulls + (len(data.geometries) - len(geoms)),
        "geojson_kb": round((run / name).stat().st_size / 1024, 1),
        "draw_s": round(draw_seconds(geoms, repeat), 3),
    }


def relocalize(src: Path, dst: Path, min_area: float) -> None:
    from damagemap.config import Settings
    from damagemap.localize import localize
    from damagemap.workdir import WorkDir

    shutil.copytree(src, dst)
    settings = Settings.load(overrides={"localize.min_region_area_m2": min_area})
    localize(WorkDir(dst), settings.localize)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--baseline", type=Path, help="a run folder written by older code")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    from damagemap.config import LocalizeSettings
    from damagemap.progress import configure

    configure(quiet=True)
    min_area = LocalizeSettings().min_region_area_m2
    rows: dict[str, dict[str, dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        if args.baseline:
            rows["baseline (given folder)"] = {
                layer: layer_stats(args.baseline, layer, min_area, args.repeat) for layer in LAYERS
            }
        for label, area in (
            ("no cleaning (min area 0)", 0.0),
            (f"cleaned ({min_area:g} m2)", min_area),
        ):
            dst = Path(tmp) / label.split()[0]
            relocalize(args.run, dst, area)
            rows[label] = {
                layer: layer_stats(dst, layer, min_area, args.repeat) for layer in LAYERS
            }
    keys = list(next(iter(next(iter(rows.values())).values())))
    for layer in LAYERS:
        print(f"\n{layer} (minimum area {min_area:g} m2)")
        print("| variant | " + " | ".join(keys) + " |")
        print("|---|" + "---:|" * len(keys))
        for label, per_layer in rows.items():
            print(f"| {label} | " + " | ".join(str(per_layer[layer][k]) for k in keys) + " |")


if __name__ == "__main__":
    main()
