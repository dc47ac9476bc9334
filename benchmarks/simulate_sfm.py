"""Does pycolmap register a simulated flight? Prints the registered count (README figure).

    .venv/bin/python benchmarks/simulate_sfm.py [SIM_DIR] [--threads 2]

Without SIM_DIR a default flight (``damagemap simulate`` defaults) is rendered first into a
temporary folder. Plain COLMAP (SIFT, sequential matching (8 following photos; --overlap 0 = exhaustive), incremental mapping, no GPS
priors), so the number measures the texture, not the georeferencing code.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def register(sim_dir: Path, threads: int, overlap: int = 8) -> dict[str, float]:
    import pycolmap

    from damagemap.simulate import load_truth

    images = sim_dir / "images"
    work = Path(tempfile.mkdtemp(prefix="sfm_", dir=sim_dir))
    db = work / "database.db"
    t0 = time.perf_counter()
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = threads
    ext.sift.max_num_features = 8192
    ext.max_image_size = 1600
    reader = pycolmap.ImageReaderOptions()
    pycolmap.extract_features(
        db,
        images,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=ext,
        device=pycolmap.Device.cpu,
    )
    t1 = time.perf_counter()
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = threads
    if overlap > 0:
        # Capture order, like georeference's sequential pairing (much cheaper on a CPU).
        po = pycolmap.SequentialPairingOptions()
        po.overlap = overlap
        po.quadratic_overlap = False
        pycolmap.match_sequential(
            db, matching_options=mo, pairing_options=po, device=pycolmap.Device.cpu
        )
    else:
        pycolmap.match_exhaustive(db, matching_options=mo, device=pycolmap.Device.cpu)
    t2 = time.perf_counter()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.num_threads = threads
    recs = pycolmap.incremental_mapping(db, images, work, options=opts)
    t3 = time.perf_counter()
    n_images = len(list(images.glob("*.jpg")))
    best = max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None
    truth = load_truth(sim_dir)
    out = {
        "images": n_images,
        "registered": best.num_reg_images() if best else 0,
        "models": len(recs),
        "points3D": best.num_points3D() if best else 0,
        "mean_reproj_px": float(best.compute_mean_reprojection_error()) if best else float("nan"),
        "horizon_photos": sum(c.horizon for c in truth.cameras),
        "s_extract": t1 - t0,
        "s_match": t2 - t1,
        "s_map": t3 - t2,
    }
    if best is not None:
        reg = {img.name for img in best.images.values() if img.has_pose}
        out["unregistered"] = ", ".join(sorted({c.image for c in truth.cameras} - reg)) or "-"  # type: ignore[assignment]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("sim_dir", nargs="?", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--overlap", type=int, default=8, help="sequential pairs per photo; 0 = exhaustive"
    )
    args = ap.parse_args()
    sim_dir = args.sim_dir
    if sim_dir is None:
        from damagemap.simulate import FlightSpec, simulate_flight

        sim_dir = Path(tempfile.mkdtemp(prefix="simflight_"))
        simulate_flight(sim_dir, FlightSpec(seed=args.seed))
    res = register(sim_dir, args.threads, args.overlap)
    np.set_printoptions(precision=3)
    for k, v in res.items():
        print(f"{k:16s} {v:.2f}" if isinstance(v, float) else f"{k:16s} {v}")


if __name__ == "__main__":
    main()
