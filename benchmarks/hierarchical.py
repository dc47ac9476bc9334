"""pycolmap's ``hierarchical_mapping`` vs our incremental mapper with GPS priors (issue 12).

For each cached simulated flight (``--flight DIR``: photos in ``DIR/images``, truth in
``DIR/truth``), the whole flight is ONE SfM unit (no GPS tiles):

1. our features + pairs + matches (``damagemap.georeference.sfm``, default settings; small
   600 px flights get ``sift_max_image_size = 600`` as ``benchmarks/speed.py`` gives them),
   timed once: both mappers start from the same verified matches;
2. mapping, each mapper in a child process of its own, side by side: our default
   incremental mapper with its GPS pose priors (``sfm._map``, as ``run_sfm`` calls it) and
   ``pycolmap.hierarchical_mapping`` with ``HierarchicalPipelineOptions()`` (no GPS priors:
   they are cleared from its database; threads and seed set to ours; one run per
   ``--leaf-max``, its ``clustering_options.leaf_max_num_images``, pycolmap's default 500);
3. per mapper: wall and CPU seconds of the mapping call (the child's process time, COLMAP's
   threads included), peak memory, registered photos, models, and the camera-centre error
   against the truth after aligning every model on its own to the GPS positions with
   ``pycolmap.align_reconstruction_to_locations`` (RANSAC, 3 GPS sigmas) -- the same for both.

The tiled default's numbers for the same flight (a finished ``benchmarks/speed.py`` run:
``FLIGHT_PARENT/TAG-*/out`` and ``/tmp/L-speed/TAG-*/out``, or ``--baseline OUT``) are printed
as the baseline, read-only; their camera error is that of the final georegistered models.

Usage::

    nice -n 10 .venv/bin/python benchmarks/hierarchical.py \\
        --flight bench-out/speed/sim-small-200-s2 --json bench-out/hierarchical/results.json

Work folders go under ``--work`` (default ``bench-out/hierarchical``); a rerun reuses the
cached features and matches (their timings then come from the cache's manifest).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import resource
import shutil
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from damagemap.config import GeoreferenceSettings, Settings
from damagemap.georeference import sfm
from damagemap.georeference.stage import flight_frame, sfm_photos
from damagemap.ingest import load_photos
from damagemap.pipeline import stage_ingest
from damagemap.progress import configure
from damagemap.simulate import load_truth
from damagemap.workdir import SFM_DATABASE, WorkDir

BASELINE_ROOTS = [Path("/tmp/L-speed")]


# -- mappers, each in a child process -----------------------------------------------------------


def _child(kind: str, args: dict[str, Any], result_path: str) -> None:
    """Run one mapper; write its models to ``args['out']/K`` and its numbers to JSON."""
    configure(quiet=True)  # a spawned child starts with the default (bars on)
    pycolmap.logging.minloglevel = 2
    out = Path(args["out"])
    w0, c0 = time.perf_counter(), time.process_time()
    error = None
    recs: list[pycolmap.Reconstruction] = []
    try:
        if kind == "ours":
            settings: GeoreferenceSettings = args["settings"]
            recs = sfm._map(
                Path(args["db"]), Path(args["images"]), out / "raw", settings, args["n"]
            )
        else:
            opts = pycolmap.HierarchicalPipelineOptions()
            opts.num_threads = args["threads"]
            opts.incremental_options.num_threads = args["threads"]
            opts.incremental_options.random_seed = args["seed"]
            opts.incremental_options.extract_colors = False
            opts.clustering_options.leaf_max_num_images = args["leaf_max"]
            (out / "raw").mkdir(parents=True, exist_ok=True)
            got = pycolmap.hierarchical_mapping(
                Path(args["db"]), Path(args["images"]), out / "raw", options=opts
            )
            recs = [r for r in got.values() if r.num_reg_images() >= 2]
    except Exception as exc:  # noqa: BLE001 -- recorded, the benchmark goes on
        error = f"{type(exc).__name__}: {exc}"
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    recs.sort(key=lambda r: r.num_reg_images(), reverse=True)
    for k, rec in enumerate(recs):
        (out / str(k)).mkdir(parents=True, exist_ok=True)
        rec.write(str(out / str(k)))
    shutil.rmtree(out / "raw", ignore_errors=True)
    doc = {
        "wall_s": round(wall, 3),
        "cpu_s": round(cpu, 3),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        "models_written": len(recs),
        "error": error,
    }
    Path(result_path).write_text(json.dumps(doc), encoding="utf-8")


def run_mapper(kind: str, args: dict[str, Any]) -> tuple[dict[str, Any], list[Any]]:
    out = Path(args["out"])
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    result_path = out / "result.json"
    w0 = time.perf_counter()
    proc = mp.get_context("spawn").Process(target=_child, args=(kind, args, str(result_path)))
    proc.start()
    proc.join()
    outer_wall = time.perf_counter() - w0
    if not result_path.exists():
        doc: dict[str, Any] = {"error": f"child exited with code {proc.exitcode}", "models": 0}
        return {**doc, "child_wall_s": round(outer_wall, 3)}, []
    doc = json.loads(result_path.read_text(encoding="utf-8"))
    doc["child_wall_s"] = round(outer_wall, 3)  # + the child's start (imports)
    recs = []
    for k in range(doc["models_written"]):
        rec = pycolmap.Reconstruction()
        rec.read(str(out / str(k)))
        recs.append(rec)
    return doc, recs


# -- scoring ---------------------------------------------------------------------------------


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values else None


def score_models(
    recs: list[Any],
    gps_rel: dict[str, np.ndarray],
    truth_rel: dict[str, np.ndarray],
    sigma_h: float,
    seed: int,
) -> dict[str, Any]:
    """Align every model to GPS on its own; camera-centre error against the truth."""
    ransac = pycolmap.RANSACOptions()
    ransac.max_error = 3.0 * sigma_h
    ransac.random_seed = seed
    seen: set[str] = set()
    err3: list[float] = []
    errh: list[float] = []
    res_h: list[float] = []
    aligned = 0
    not_aligned_photos = 0
    for rec in recs:  # largest first: a photo in several models counts in the largest
        ims = [im for im in rec.images.values() if im.has_pose and im.name not in seen]
        names = [im.name for im in ims if im.name in gps_rel]
        seen.update(im.name for im in ims)
        sim = None
        if len(names) >= 3:
            sim = pycolmap.align_reconstruction_to_locations(
                rec, names, np.array([gps_rel[n] for n in names]), 3, ransac
            )
        if sim is None:
            not_aligned_photos += len(ims)
            continue
        aligned += 1
        for im in ims:
            c = np.asarray(sim * np.asarray(im.projection_center(), float), float)
            if im.name in gps_rel:
                res_h.append(float(np.linalg.norm(c[:2] - gps_rel[im.name][:2])))
            if im.name in truth_rel:
                d = c - truth_rel[im.name]
                err3.append(float(np.linalg.norm(d)))
                errh.append(float(np.linalg.norm(d[:2])))
    return {
        "registered": len(seen),
        "models": len(recs),
        "model_sizes": [int(r.num_reg_images()) for r in recs],
        "aligned_models": aligned,
        "unaligned_photos": not_aligned_photos,
        "cam_err_median_m": _pct(err3, 50),
        "cam_err_p90_m": _pct(err3, 90),
        "cam_err_h_median_m": _pct(errh, 50),
        "gps_residual_h_median_m": _pct(res_h, 50),
    }


# -- the tiled default (speed.py's finished runs), read-only ---------------------------------


def baseline_runs(flight: Path, extra: list[Path]) -> list[Path]:
    tag = flight.name
    outs = list(extra)
    for root in [flight.parent, *BASELINE_ROOTS]:
        outs += sorted(p.parent for p in root.glob(f"{tag}-*/out/georeference.json"))
    seen: list[Path] = []
    for p in outs:
        if (p / "georeference.json").is_file() and p.resolve() not in [s.resolve() for s in seen]:
            seen.append(p)
    return seen


def baseline(out: Path, truth_rel_abs: dict[str, np.ndarray]) -> dict[str, Any]:
    doc = json.loads((out / "georeference.json").read_text(encoding="utf-8"))
    t = doc.get("timings") or {}
    row: dict[str, Any] = {
        "path": str(out),
        "mtime": time.strftime(
            "%Y-%m-%d %H:%M", time.gmtime((out / "georeference.json").stat().st_mtime)
        ),
        "registered": doc.get("registered"),
        "total": doc.get("total"),
        "tiles": len(doc.get("tiles") or []),
        "models": len((doc.get("sfm") or {}).get("models") or doc.get("models") or []),
        "gps_residual_h_median_m": (doc.get("gps_residual_horizontal_m") or {}).get("median"),
        "timings": {k: {kk: v.get(kk) for kk in ("wall_s", "cpu_s")} for k, v in t.items()},
    }
    # Camera error of the final georegistered models (model coordinates = local - origin).
    frame_path = out / "sfm" / "georegistered" / "frame.json"
    if frame_path.is_file():
        frame = json.loads(frame_path.read_text(encoding="utf-8"))
        wanted = {
            im["image"]: im["model"] for im in doc.get("images", []) if im.get("model") is not None
        }
        err3: list[float] = []
        errh: list[float] = []
        for key, origin in frame.get("origins", {}).items():
            mdir = frame_path.parent / key
            if not mdir.is_dir():
                continue
            rec = pycolmap.Reconstruction()
            rec.read(str(mdir))
            for im in rec.images.values():
                if im.has_pose and wanted.get(im.name) == int(key) and im.name in truth_rel_abs:
                    c = np.asarray(im.projection_center(), float) + np.asarray(origin, float)
                    d = c - truth_rel_abs[im.name]
                    err3.append(float(np.linalg.norm(d)))
                    errh.append(float(np.linalg.norm(d[:2])))
        row.update(
            cam_err_median_m=_pct(err3, 50),
            cam_err_p90_m=_pct(err3, 90),
            cam_err_h_median_m=_pct(errh, 50),
        )
    return row


# -- one flight ------------------------------------------------------------------------------


def run_flight(
    flight: Path, work_root: Path, threads: int | None, leaf_maxes: list[int], extra: list[Path]
) -> dict[str, Any]:
    tag = flight.name
    images = flight / "images"
    overrides: dict[str, Any] = {"georeference.tile_min_photos": 0}
    if "-small-" in tag or tag.startswith("sim-small"):
        overrides["georeference.sift_max_image_size"] = 600  # as benchmarks/speed.py
    if threads is not None:
        overrides["georeference.num_threads"] = threads
    settings = Settings.load(overrides=overrides)
    geo = settings.georeference
    work = WorkDir(work_root / tag)
    stage_ingest(work, images, settings)
    _, photos = sfm_photos(load_photos(work), images)
    frame = flight_frame(photos)
    assert frame is not None, f"{tag}: no photos with GPS"
    truth = load_truth(flight)
    if truth.epsg != frame.epsg:
        print(f"[{tag}] truth EPSG {truth.epsg} != flight EPSG {frame.epsg}", file=sys.stderr)
    positions = sfm._local_positions(photos, frame)
    origin = np.round(positions.mean(axis=0), 0)
    gps_rel = {p.image: positions[i] - origin for i, p in enumerate(photos)}
    truth_abs = {c.image: np.asarray(c.center_local, float) for c in truth.cameras}
    truth_rel = {k: v - origin for k, v in truth_abs.items()}

    # 1. Shared: features + pairs + matches for the whole flight as one unit.
    print(f"[{tag}] features + matches for {len(photos)} photos (one unit) ...", file=sys.stderr)
    work.sfm_dir.mkdir(parents=True, exist_ok=True)
    timings: dict[str, dict[str, Any]] = {}
    load0 = os.getloadavg()
    feats = sfm._features(work, images, photos, geo, timings)
    matches = sfm._matches(work, feats, photos, positions, geo, timings)
    m = matches.manifest
    shared = {
        "extract": timings["extract"],
        "match": timings["match"],
        "pairs": m["pairs"],
        "verified_pairs": m["verified_pairs"],
        "pairs_per_photo": m["pairs_per_photo"],
    }
    rows: dict[str, dict[str, Any]] = {}
    mapping_root = work.root / "mappers"

    # 2a. Ours: incremental with the GPS priors (as run_sfm's mapping level does).
    db = mapping_root / "ours.db"
    db.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy2(matches.folder / SFM_DATABASE, db)
    sfm._write_priors(db, photos, positions - origin, geo)
    print(f"[{tag}] mapping: ours (incremental + GPS priors) ...", file=sys.stderr)
    args = {
        "db": str(db),
        "images": str(images),
        "out": str(mapping_root / "ours"),
        "settings": geo,
        "n": len(photos),
    }
    doc, recs = run_mapper("ours", args)
    sfm._real_names(recs, photos)
    rows["incremental+GPS (ours)"] = {
        **doc,
        **score_models(recs, gps_rel, truth_rel, geo.gps_sigma_horizontal_m, geo.seed),
    }

    # 2b. pycolmap's hierarchical mapper, no priors.
    hdb = mapping_root / "hierarchical.db"
    shutil.copy2(matches.folder / SFM_DATABASE, hdb)
    d = pycolmap.Database.open(hdb)
    try:
        d.clear_pose_priors()
    finally:
        d.close()
    for leaf in leaf_maxes:
        print(f"[{tag}] mapping: hierarchical (leaf_max_num_images={leaf}) ...", file=sys.stderr)
        args = {
            "db": str(hdb),
            "images": str(images),
            "out": str(mapping_root / f"hier-{leaf}"),
            "threads": geo.num_threads,
            "seed": geo.seed,
            "leaf_max": leaf,
        }
        doc, recs = run_mapper("hierarchical", args)
        sfm._real_names(recs, photos)
        rows[f"hierarchical leaf{leaf}"] = {
            **doc,
            **score_models(recs, gps_rel, truth_rel, geo.gps_sigma_horizontal_m, geo.seed),
        }

    base = [baseline(p, truth_abs) for p in baseline_runs(flight, extra)]
    return {
        "flight": tag,
        "photos": len(photos),
        "threads": geo.num_threads,
        "cpu_count": os.cpu_count(),
        "load_avg_start": [round(x, 2) for x in load0],
        "load_avg_end": [round(x, 2) for x in os.getloadavg()],
        "shared": shared,
        "mappers": rows,
        "baseline_tiled_default": base,
    }


def fmt(v: Any, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec) if isinstance(v, float) else str(v)


def print_flight(res: dict[str, Any]) -> None:
    s = res["shared"]
    n = res["photos"]
    print(
        f"\n## {res['flight']}: {n} photos as one SfM unit, threads {res['threads']}, "
        f"load {res['load_avg_start']} -> {res['load_avg_end']}"
    )
    print(
        f"shared: extract {fmt(s['extract']['wall_s'])} s wall / {fmt(s['extract']['cpu_s'])} "
        f"s CPU{' (cached)' if s['extract'].get('cached') else ''}; match "
        f"{fmt(s['match']['wall_s'])} s / {fmt(s['match']['cpu_s'])} s CPU"
        f"{' (cached)' if s['match'].get('cached') else ''}; {s['pairs']} pairs, "
        f"{s['verified_pairs']} verified"
    )
    head = (
        "mapper",
        "wall s",
        "CPU s",
        "RSS MB",
        "reg",
        "models",
        "largest",
        "cam err med",
        "p90",
        "horiz med",
        "GPS res h",
    )
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for name, r in res["mappers"].items():
        cells = [
            name,
            fmt(r.get("wall_s")),
            fmt(r.get("cpu_s")),
            fmt(r.get("peak_rss_mb"), ".0f"),
            f"{r.get('registered', 0)}/{n}",
            fmt(r.get("models")),
            fmt((r.get("model_sizes") or [None])[0]),
            fmt(r.get("cam_err_median_m"), ".2f"),
            fmt(r.get("cam_err_p90_m"), ".2f"),
            fmt(r.get("cam_err_h_median_m"), ".2f"),
            fmt(r.get("gps_residual_h_median_m"), ".2f"),
        ]
        print("| " + " | ".join(cells) + " |")
        if r.get("error"):
            print(f"  {name}: ERROR {r['error']}")
    # The two most recent finished runs (all of them are in the JSON).
    for b in sorted(res["baseline_tiled_default"], key=lambda b: b["mtime"])[-2:]:
        t = b["timings"]

        def w(k: str, t: dict[str, Any] = t) -> str:
            return f"{fmt((t.get(k) or {}).get('wall_s'))}/{fmt((t.get(k) or {}).get('cpu_s'))}"

        print(
            f"baseline (tiled default, {b['tiles']} tiles, {b['mtime']} UTC) {b['path']}: "
            f"{b['registered']}/{b['total']} reg, {b['models']} models, GPS res h "
            f"{fmt(b['gps_residual_h_median_m'], '.2f')} m, cam err med "
            f"{fmt(b.get('cam_err_median_m'), '.2f')} m (p90 {fmt(b.get('cam_err_p90_m'), '.2f')},"
            f" horiz {fmt(b.get('cam_err_h_median_m'), '.2f')}); wall/CPU s: extract "
            f"{w('extract')}, match {w('match')}, map {w('map')}, register {w('register')}"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--flight",
        type=Path,
        action="append",
        required=True,
        help="simulated flight folder (images/, truth/); repeatable",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="threads for extraction, matching and both mappers "
        "(default: georeference.num_threads, -1 = all cores)",
    )
    ap.add_argument(
        "--leaf-max",
        type=int,
        action="append",
        default=None,
        help="hierarchical leaf_max_num_images; repeatable (default 500)",
    )
    ap.add_argument(
        "--baseline",
        type=Path,
        action="append",
        default=[],
        help="a finished run's OUT folder to print as the tiled baseline",
    )
    ap.add_argument("--work", type=Path, default=Path("bench-out/hierarchical"))
    ap.add_argument("--json", type=Path, default=None, help="write the results here")
    args = ap.parse_args()
    configure(quiet=True)
    leaf_maxes = args.leaf_max or [
        pycolmap.HierarchicalPipelineOptions().clustering_options.leaf_max_num_images
    ]  # noqa: E501
    results = []
    for flight in args.flight:
        res = run_flight(flight, args.work, args.threads, leaf_maxes, args.baseline)
        print_flight(res)
        results.append(res)
        if args.json:
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(results, indent=1, default=str), encoding="utf-8")


if __name__ == "__main__":
    main()
