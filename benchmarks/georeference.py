"""Georeference accuracy on simulated flights: our upright method vs the plain GPS similarity.

For each simulated flight (rendered once, then reused from ``--work``), the georeference stage
runs three times on the same cached SfM: ``upright`` (our default: up from the ground plane,
then yaw + scale + translation to GPS, the paper's method), ``auto`` (the plane only for
near-collinear tracks, else the full 7-DOF GPS similarity) and ``plain`` (only pycolmap's
``align_reconstruction_to_locations``); flights with relief (``truth/dem.tif``) also run
``dem`` (ours with that DEM as the ground). Printed side by side per flight:

- photos georeferenced (with a homography) and used (passed the filters), in % of photos;
- median footprint centroid error (m) and median IoU against the true footprints, over the
  photos whose true view does not reach the horizon and that got a footprint;
- median camera-centre error (m); time per photo (SfM shared + that method's own part).

Usage::

    .venv/bin/python benchmarks/georeference.py --quick          # 24-photo single line
    .venv/bin/python benchmarks/georeference.py                  # + two lines, 48 photos
    .venv/bin/python benchmarks/georeference.py --flights single-24,two-48,single-100,two-200
    .venv/bin/python benchmarks/georeference.py --quick --global-mapper   # + GLOMAP mapper
    .venv/bin/python benchmarks/georeference.py --flights dem-24   # relief: + ours on the DEM

Rendering and SfM are CPU-heavy: on 2 shared cores, 24 photos take minutes; 200 photos may
take an hour or more.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import shape

from damagemap.config import Settings
from damagemap.geo import LocalFrame, read_geojson
from damagemap.georeference import georeference
from damagemap.pipeline import stage_ingest
from damagemap.simulate import FlightSpec, load_truth, simulate_flight
from damagemap.workdir import WorkDir

FLIGHTS: dict[str, dict[str, Any]] = {
    "single-24": {"images": 24, "lines": 1},
    "two-48": {"images": 48, "lines": 2},
    "single-100": {"images": 100, "lines": 1},
    "two-200": {"images": 200, "lines": 2},
    # Relief for the DEM benchmark (truth/dem.tif): 30 m amplitude, lower near the river.
    "dem-24": {"images": 24, "lines": 1, "dem_relief_m": 30.0},
}


def ensure_flight(root: Path, name: str, seed: int) -> Path:
    sim = root / f"sim-{name}"
    if not (sim / "truth" / "cameras.json").exists():
        print(f"[{name}] rendering the simulated flight (once) ...", file=sys.stderr)
        simulate_flight(sim, FlightSpec(seed=seed, gps_sigma_h_m=4.0, **FLIGHTS[name]))
    return sim


def score(work: WorkDir, sim: Path) -> dict[str, Any]:
    truth = load_truth(sim)
    frame = LocalFrame(truth.epsg)
    true_fp = truth.footprints()
    cams = {c.image: c for c in truth.cameras}
    doc = json.loads(work.georeference_json.read_text())
    feats = read_geojson(work.footprints_geojson)
    n = len(truth.cameras)
    centroid_err, ious, cam_err, horizon_ious = [], [], [], []
    for f in feats:
        p = f["properties"]
        cam = cams.get(p["image"])
        if cam is None:
            continue
        if p.get("camera_local") is not None:
            cam_err.append(float(np.linalg.norm(np.asarray(p["camera_local"]) - cam.center_local)))
        if f["geometry"] is None or p["image"] not in true_fp:
            continue
        ours = frame.geometry_to_local(shape(f["geometry"]))
        ref = true_fp[p["image"]]
        union = ours.union(ref).area
        iou = float(ours.intersection(ref).area / union) if union > 0 else 0.0
        if cam.horizon:  # Only with --horizon clip; the truth is clipped at max_range_m.
            horizon_ious.append(iou)
            continue
        centroid_err.append(float(ours.centroid.distance(ref.centroid)))
        ious.append(iou)
    used = sum(1 for f in feats if f["properties"]["status"] == "used")
    return {
        "photos": n,
        "georeferenced_pct": 100.0 * len(feats) / n,
        "used_pct": 100.0 * used / n,
        "compared": len(ious),
        "centroid_err_m": float(np.median(centroid_err)) if centroid_err else None,
        "iou": float(np.median(ious)) if ious else None,
        "camera_err_m": float(np.median(cam_err)) if cam_err else None,
        "horizon_photos_truth": sum(1 for c in truth.cameras if c.horizon),
        "horizon_compared": len(horizon_ious),
        "horizon_iou": float(np.median(horizon_ious)) if horizon_ious else None,
        "gps_residual_median_m": doc["gps_residual_m"]["median"],
        "tilt_after_deg": doc["plane_tilt_after_deg"],
        "collinearity": doc["collinearity"],
        "sfm": doc["sfm"],
        "seconds": doc["seconds"],
    }


def run_flight(root: Path, name: str, args: argparse.Namespace) -> dict[str, Any]:
    sim = ensure_flight(root, name, args.seed)
    work = WorkDir(root / f"run-{name}")
    base = Settings.load(
        overrides={
            "georeference.sift_max_image_size": args.sift_size,
            "georeference.sift_max_num_features": args.features,
            "georeference.seed": args.seed,
        }
    )
    stage_ingest(work, sim / "images", base)
    out: dict[str, Any] = {}
    methods: dict[str, dict[str, Any]] = {
        "upright": {"registration": "upright", "up_vector": "plane"},
        "auto": {"registration": "upright", "up_vector": "auto"},
        "plain": {"registration": "plain"},
    }
    # Beyond the paper: keep horizon photos, clipped like the truth (range <= max_range_m; a
    # 5 degree depression limit is farther than that from 450 m up).
    methods["clip"] = {
        "registration": "upright",
        "up_vector": "plane",
        "horizon": "clip",
        "clip_min_depression_deg": 5.0,
    }
    dem = sim / "truth" / "dem.tif"
    if dem.is_file():
        # Flights with relief: ours again with the true DEM as the ground (ray-cast footprints).
        methods["dem"] = {"registration": "upright", "up_vector": "plane", "dem": str(dem)}
        methods["dem-clip"] = {**methods["clip"], "dem": str(dem)}
    if args.global_mapper:
        methods["global"] = {"registration": "upright", "up_vector": "plane", "mapper": "global"}
    for method, kw in methods.items():
        settings = replace(base.georeference, **kw)
        t0 = time.perf_counter()
        georeference(work, sim / "images", settings)
        wall = time.perf_counter() - t0
        res = score(work, sim)
        sfm = res["sfm"] or {}
        sfm_s = float(sum(sfm.get(k, 0.0) for k in ("features_s", "matching_s", "mapping_s")))
        if sfm.get("cached"):
            own_s = wall
        elif sfm.get("reused_matches"):  # Features + matches copied from the incremental run.
            own_s = wall - float(sfm.get("mapping_s", 0.0))
        else:
            own_s = wall - sfm_s
        res["time_per_photo_s"] = (sfm_s + own_s) / res["photos"]
        res["own_seconds"] = own_s
        out[method] = res
    return out


def fmt(v: Any, spec: str) -> str:
    return "-" if v is None else format(v, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="only the 24-photo single-line flight")
    ap.add_argument(
        "--flights", default="single-24,two-48", help=f"comma list of {', '.join(FLIGHTS)}"
    )
    ap.add_argument(
        "--work",
        type=Path,
        default=Path("bench-out/georeference"),
        help="cache of flights and runs",
    )
    ap.add_argument("--sift-size", type=int, default=1024, help="SIFT image size (long side, px)")
    ap.add_argument("--features", type=int, default=4096, help="SIFT features per photo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--global-mapper",
        action="store_true",
        help="also: our method on the global (GLOMAP) mapper",
    )
    args = ap.parse_args()
    names = (
        ["single-24"] if args.quick else [n.strip() for n in args.flights.split(",") if n.strip()]
    )
    unknown = [n for n in names if n not in FLIGHTS]
    if unknown:
        ap.error(f"unknown flight {unknown[0]} (known: {', '.join(FLIGHTS)})")
    args.work.mkdir(parents=True, exist_ok=True)
    results = {name: run_flight(args.work, name, args) for name in names}
    (args.work / "results.json").write_text(json.dumps(results, indent=1, default=str))

    header = f"{'flight':<11} {'method':<8} {'georef%':>7} {'used%':>6} {'centroid m':>10} {'IoU':>6} {'camera m':>8} {'tilt':>6} {'s/photo':>7}"
    print(header)
    print("-" * len(header))
    for name, per in results.items():
        for method, r in per.items():
            print(
                f"{name:<11} {method:<8} {r['georeferenced_pct']:>7.1f} {r['used_pct']:>6.1f} "
                f"{fmt(r['centroid_err_m'], '>10.2f')} {fmt(r['iou'], '>6.3f')} {fmt(r['camera_err_m'], '>8.2f')} "
                f"{fmt(r['tilt_after_deg'], '>6.2f')} {r['time_per_photo_s']:>7.2f}"
            )
        clip = per["clip"]
        print(
            f"{'':<11} horizon clip: {clip['horizon_compared']}/{clip['horizon_photos_truth']} horizon photos kept, "
            f"median IoU {fmt(clip['horizon_iou'], '.3f')}"
        )
        if "dem-clip" in per:
            dc = per["dem-clip"]
            print(
                f"{'':<11} horizon clip on the DEM: {dc['horizon_compared']}/{dc['horizon_photos_truth']} kept, "
                f"median IoU {fmt(dc['horizon_iou'], '.3f')}"
            )
        up, pl = per["upright"], per["plain"]
        if "global" in per:
            sp = per["upright"]["time_per_photo_s"] / max(per["global"]["time_per_photo_s"], 1e-9)
            print(f"{'':<11} global mapper: {sp:.2f}x the speed of incremental")
        if up["centroid_err_m"] and pl["centroid_err_m"]:
            print(
                f"{'':<11} ratio plain/upright centroid error: {pl['centroid_err_m'] / up['centroid_err_m']:.1f}x"
            )
    print(
        f"(SIFT {args.sift_size} px, {args.features} features; details in {args.work / 'results.json'})"
    )


if __name__ == "__main__":
    main()
