"""The paper's three estimates on a simulated flight, scored against the simulator's truth.

    .venv/bin/python benchmarks/localize_evaluate.py [--out bench-out/localize_evaluate]
        [--images 24] [--width 1200] [--lines 3] [--seed 7] [--georeference sfm|truth|both]
        [--model MODEL.safetensors]

1. Simulates a flight (``damagemap.simulate``; the demo's survey site, seed and photo size,
   on three flight lines) and reuses it when the same parameters were simulated before.
2. Detections: with ``--model``, the real classifier + CAM (``detect``); without, the
   simulator's **true flood masks** traced to polygons (a photo is "damage" when >= 5 % of it
   is flood water, the demo's labelling rule). True masks isolate the georeferencing and
   localization from the classifier: CAM then has perfect pixel masks, so its precision is an
   upper bound for a real classifier, and GPS / footprints are scored on the same photos.
3. Georeferencing: ``sfm`` runs the real pipeline (``damagemap run --detections``: pycolmap
   SfM with GPS priors, upright plane, homographies, footprint filters); ``truth`` uses the
   simulator's true pixel -> ground homographies with the same footprint filters (so the
   difference between the two rows is the SfM error).
4. Localize + evaluate (``truth/flood.geojson`` inside ``truth/boundary.geojson``) and prints
   precision, recall and IoU of the three estimates side by side, with the paper's numbers;
   everything is also written to ``OUT/results.json`` (``OUT/results_model.json`` with
   ``--model``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

#: The paper's precisions (Fig. 4, EBR 2016, gamma_area = 5 km2, gamma_aspect = 4).
PAPER = {"gps": 0.52, "footprints": 0.80, "cam": 0.88}


def simulate(sim_dir: Path, params: dict[str, Any]) -> float:
    """Render the flight unless the same parameters already sit in ``sim_dir``."""
    from damagemap.simulate import FlightSpec, simulate_flight

    stamp = sim_dir / "bench_params.json"
    if (
        stamp.exists()
        and json.loads(stamp.read_text()) == params
        and (sim_dir / "truth" / "cameras.json").exists()
    ):
        return 0.0
    t0 = time.perf_counter()
    simulate_flight(sim_dir, FlightSpec(**params))
    stamp.write_text(json.dumps(params))
    return time.perf_counter() - t0


def truth_detections(sim_dir: Path, target: Path) -> dict[str, int]:
    """detections.json from the simulator's true flood masks (``truth/masks/STEM.png``)."""
    import cv2

    from damagemap.cam import mask_to_polygons
    from damagemap.simulate import load_truth
    from damagemap.workdir import write_json_atomic

    truth = load_truth(sim_dir)
    entries = []
    for camera in truth.cameras:
        mask = cv2.imread(str(truth.mask_path(camera.image)), cv2.IMREAD_GRAYSCALE)
        if mask is None:
            raise SystemExit(f"missing truth mask for {camera.image}")
        share = float((mask > 0).mean())
        damage = share >= 0.05
        polys = (
            mask_to_polygons(mask, min_area_px=0.001 * mask.size, simplify_tolerance_px=2.0)
            if damage
            else []
        )
        entries.append(
            {
                "image": camera.image,
                "probability": round(share, 4),
                "is_damage": damage,
                "width": camera.width,
                "height": camera.height,
                "polygons": [{"exterior": p.exterior, "holes": p.holes} for p in polys],
            }
        )
    write_json_atomic(
        target, {"model": {"name": "simulator truth masks", "threshold": 0.05}, "images": entries}
    )
    return {"photos": len(entries), "damage": sum(e["is_damage"] for e in entries)}


def true_footprints(work: Any, sim_dir: Path, settings: Any) -> dict[str, int]:
    """footprints.geojson from the true homographies, through the georeference filters."""
    from collections import Counter

    from damagemap.geo import feature, write_geojson
    from damagemap.georeference.footprint import FootprintFilters, assess
    from damagemap.simulate import load_truth

    truth = load_truth(sim_dir)
    frame = truth.frame
    g = settings.georeference
    filters = FootprintFilters(
        g.min_inlier_ratio,
        g.max_footprint_area_km2,
        g.max_footprint_aspect,
        g.horizon,
        g.clip_min_depression_deg,
        g.clip_max_range_m,
    )
    feats = []
    for camera in truth.cameras:
        h = camera.pixel_to_ground_homography(truth.ground_elevation_m)
        fp = assess(
            h,
            camera.width,
            camera.height,
            1.0,
            filters,
            camera.center_local[:2],
            float(camera.center_local[2] - truth.ground_elevation_m),
        )
        props = {
            "image": camera.image,
            "status": fp.status,
            "inlier_ratio": 1.0,
            "n_correspondences": 0,
            "area_km2": fp.area_km2,
            "aspect_ratio": fp.aspect_ratio,
            "reprojection_error_px": 0.0,
            "homography": h.tolist(),
            "crs": frame.crs_name,
        }
        geom = frame.geometry_to_wgs84(fp.geometry) if fp.geometry is not None else None
        feats.append(feature(geom, props))
    write_geojson(work.footprints_geojson, feats)
    return dict(Counter(f["properties"]["status"] for f in feats))


def run_variant(
    name: str, sim_dir: Path, out: Path, detections: Path | None, model: str | None
) -> dict[str, Any]:
    from damagemap import pipeline
    from damagemap.config import Settings
    from damagemap.workdir import WorkDir

    settings = Settings.load(overrides={"detect.model": model} if model else None)
    work = WorkDir(out / name)
    reference, boundary = (
        sim_dir / "truth" / "flood.geojson",
        sim_dir / "truth" / "boundary.geojson",
    )
    t0 = time.perf_counter()
    stages: dict[str, float] = {}
    if name == "sfm":
        run = pipeline.RunInputs(
            sim_dir / "images", detections=detections, reference=reference, boundary=boundary
        )
        for r in pipeline.run_all(work, run, settings):
            stages[r.stage] = round(r.seconds, 1)
    else:
        pipeline.stage_ingest(work, sim_dir / "images", settings)
        pipeline.stage_detect(work, sim_dir / "images", settings, detections)
        statuses = true_footprints(work, sim_dir, settings)
        # Footprints were rewritten outside the stage runner: redo localize and evaluate
        # (through the runner, which records them in report.json).
        pipeline.stage_localize(work, settings, force=True)
        pipeline.stage_evaluate(work, settings, reference, boundary, force=True)
        stages["footprint_status"] = statuses  # type: ignore[assignment]
    result = json.loads(work.evaluation_json.read_text())
    report = json.loads(work.report_json.read_text())
    return {
        "seconds": round(time.perf_counter() - t0, 1),
        "stages": stages,
        "evaluation": result,
        "counts": report.get("counts", {}),
        "out": str(work.root),
    }


def pct(v: float | None) -> str:
    return "  n/a" if v is None else f"{100 * v:5.1f}"


def print_table(results: dict[str, Any], detector: str, label_c: str) -> None:
    """The three estimates per variant; ``label_c`` names (c) after the detector."""
    print(f"\nDetections: {detector}")
    print(
        f"{'georeference':<14}{'estimate':<22}{'precision':>10}{'recall':>8}{'IoU':>7}{'F1':>7}   size"
    )
    for variant, res in results.items():
        ev = res["evaluation"]
        for key, label in (
            ("gps", "(a) GPS"),
            ("footprints", "(b) footprints"),
            ("cam", f"(c) {label_c}"),
        ):
            m = ev[key]
            size = f"{m['points']} pts" if key == "gps" else f"{m['area_km2']:.3f} km2"
            print(
                f"{variant:<14}{label:<22}{pct(m['precision']):>10}{pct(m['recall']):>8}{pct(m['iou']):>7}{pct(m['f1']):>7}   {size}"
            )
        order = ev.get("paper_order_holds")
        print(
            f"{'':<14}paper's order (c) > footprints > GPS: {'holds' if order else 'does NOT hold' if order is False else 'undefined'}"
        )
    print(
        f"{'paper (EBR)':<14}{'(a) / (b) / (c)':<22}  {PAPER['gps']:.0%} / {PAPER['footprints']:.0%} / {PAPER['cam']:.0%} precision"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "bench-out" / "localize_evaluate")
    ap.add_argument("--images", type=int, default=24)
    ap.add_argument("--width", type=int, default=1200)
    ap.add_argument("--seed", type=int, default=7)
    # Three lines, each displaced toward the side the camera looks at: later lines fly over
    # the ground earlier lines photographed, so camera GPS points fall inside the simulated
    # area and the GPS baseline can be scored (with one line every camera position lies
    # outside the area the truth covers).
    ap.add_argument("--lines", type=int, default=3)
    ap.add_argument("--georeference", choices=["sfm", "truth", "both"], default="both")
    ap.add_argument(
        "--model", help="classifier model file; default: the simulator's true masks as detections"
    )
    args = ap.parse_args()

    from damagemap.progress import configure

    configure(quiet=True)
    params = {
        "seed": args.seed,
        "images": args.images,
        "width": args.width,
        "lines": args.lines,
        "lat": 30.45,
        "lon": -91.19,
        "heading_deg": 75.0,
    }
    sim_dir = args.out / "sim"
    sim_s = simulate(sim_dir, params)
    detections = None
    detector = f"classifier {args.model}"
    if not args.model:
        detections = args.out / "truth_detections.json"
        det = truth_detections(sim_dir, detections)
        detector = f"simulator truth masks ({det['damage']} of {det['photos']} photos >= 5% flood)"
    variants = ["sfm", "truth"] if args.georeference == "both" else [args.georeference]
    results = {v: run_variant(v, sim_dir, args.out, detections, args.model) for v in variants}
    summary = {
        "params": params,
        "simulate_s": round(sim_s, 1),
        "detector": detector,
        "results": results,
    }
    # The run folders are shared between detectors (SfM is cached there and does not depend
    # on the detections), the results are not.
    results_path = args.out / ("results_model.json" if args.model else "results.json")
    results_path.write_text(json.dumps(summary, indent=1))
    from damagemap.localize import estimate_c_label

    model = json.loads((Path(results[variants[0]]["out"]) / "detections.json").read_text())
    print_table(results, detector, estimate_c_label(model.get("model")))
    for v, r in results.items():
        print(
            f"{v}: {r['seconds']} s, counts {json.dumps(r['counts'].get('georeference', r['stages'].get('footprint_status')))}"
        )
    print(f"simulate: {sim_s:.1f} s; results in {results_path}")


if __name__ == "__main__":
    main()
