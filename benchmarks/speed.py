"""Georeference speed side by side: wall and CPU seconds per sub-step, peak memory, accuracy.

Each configuration runs in its own process (``resource.getrusage`` of that process: CPU =
user + system over all its threads, COLMAP's included; peak resident memory), on its own work
folder under ``--work`` so nothing is shared between them, and its result is kept in
``WORK/NAME/speed.json``: a configuration that already ran is read back, not rerun (the
previous defaults took 34 min on Seneca; delete the folder to measure again).

Seneca (``../shared/data/seneca``, 167 photos), configurations:

- ``new``: today's defaults (SIFT 1024 px, octave 0, peak 0.003; pairs by view overlap;
  tuned global-BA schedule).
- ``previous``: the previous code with the settings of the documented 34-min run
  (``--previous-src DIR``: a ``src`` folder of the previous version, e.g. from
  ``git worktree add /tmp/prev COMMIT``; its result is cached like the others).
- ``previous-settings``: the previous SIFT / pairing-window / BA values on today's code
  (octave -1, COLMAP's peak threshold, 4 + 10 neighbours, COLMAP's BA schedule).
- ``pycolmap``: pycolmap's own defaults (its SIFT, exhaustive matching, incremental mapper,
  no GPS priors); registered photos and cost only (no footprints: it is not georegistered).

Printed per configuration: wall / CPU seconds per sub-step (extract, match, map, register),
total, peak memory, registered photos, GPS residual median (horizontal), pairs, and the
footprints against the reference configuration (``--reference``, default ``previous``): the
median and 5th-percentile IoU per photo and the share with IoU >= 0.97.

Simulated flights (``--sim 200,800,1600``, comma list of photo counts): a response of several
sorties over one area (``damagemap simulate --sorties``: 2 lines of ~50 photos each, 200 m
apart, 1.5 h apart; ``--sim-sorties 0`` = one sortie per 100 photos, so every flight covers
the same kind of area more densely), rendered once into ``WORK/sim[-small]-N-sS`` (render wall
/ CPU seconds kept in ``render.json``). On each: ``georeference`` alone (``--sim-stage geo``)
and/or the whole ``damagemap run`` (``--sim-stage run``: the CLI command in-process, each stage
timed in wall and CPU seconds; detect and georeference side by side or not per
``--sim-parallel``, comma list of ``true``/``false``/``auto``). Printed: wall / CPU seconds
per stage and georeference sub-step, peak memory, registered and georeferenced (``used``
footprint) share, median footprint centroid error and IoU against the simulator's truth
(horizon photos left out), cost per photo and its growth from the first size to the last
(target <= 1.5x), and for tiled flights the seams: centroid error of photos in 2+ tiles (the
overlap, at tile borders) against the tiles' interiors.

Usage::

    .venv/bin/python benchmarks/speed.py --seneca new,previous --previous-src /tmp/prev/src
    .venv/bin/python benchmarks/speed.py --seneca new,previous,pycolmap
    .venv/bin/python benchmarks/speed.py --sim 200 --seneca ""
    .venv/bin/python benchmarks/speed.py --seneca "" --sim 48,96 --sim-small --sim-tile-size 40
    nice -n 10 .venv/bin/python benchmarks/speed.py --seneca "" --sim-small --sim 200 \
        --sim-stage run --sim-parallel false,true
    nice -n 10 .venv/bin/python benchmarks/speed.py --seneca "" --sim-small \
        --sim 200,800,1600 --sim-stage run --sim-parallel true
    .venv/bin/python benchmarks/speed.py --seneca "" --sim-small --sim 1600 --sim-stage run \
        --sim-parallel true --sim-set georeference.match_num_threads=-1 \
        --sim-set georeference.mapper_num_threads=-1     # SfM on all cores, not reproducible

Numbers are for the 2 shared cores here: run with nothing else on the machine for clean
timings (the configurations of one call run one after the other).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SENECA = ROOT.parent / "shared" / "data" / "seneca" / "images"

#: Settings of the documented 34-min Seneca run (docs/notes/georeference.md, before issue 12).
PREVIOUS_RUN = {
    "sift_max_image_size": 1024,
    "sift_max_num_features": 4096,
    "sequential_overlap": 4,
    "gps_max_neighbors": 10,
}
#: The same on today's code, with the previous SIFT octave/peak and COLMAP's BA schedule.
PREVIOUS_SETTINGS = {
    **PREVIOUS_RUN,
    "sift_first_octave": -1,
    "sift_peak_threshold": 0.02 / 3,
    "pair_min_verified": 0,
    "mapper_ba_ratio": 1.1,
    "mapper_ba_max_iterations": -1,
    "mapper_ba_max_refinements": 5,
    "mapper_ignore_redundant_points": False,
}


# -- one configuration, in a child process ------------------------------------------------


def _georeference_counts(doc: dict[str, Any]) -> dict[str, Any]:
    """Registered / used photos, GPS residual and pairs from a georeference.json."""
    sfm = doc.get("sfm") or {}
    return {
        "registered": doc["registered"],
        "total": doc["total"],
        "used": doc["statuses"].get("used", 0),
        "gps_residual_h_median_m": doc["gps_residual_horizontal_m"]["median"],
        "pairs": sfm.get("pairs"),
        "verified_pairs": sfm.get("verified_pairs"),
    }


def _child_georeference(images: Path, out: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    from damagemap.config import Settings
    from damagemap.pipeline import stage_georeference, stage_ingest
    from damagemap.progress import configure
    from damagemap.workdir import WorkDir

    configure(quiet=True)
    work = WorkDir(out)
    settings = Settings.load(overrides={f"georeference.{k}": v for k, v in overrides.items()})
    stage_ingest(work, images, settings)
    result = stage_georeference(work, images, settings, force=True)
    doc = json.loads(work.georeference_json.read_text())
    sfm = doc.get("sfm") or {}
    return {
        **_georeference_counts(doc),
        "models": sfm.get("models"),
        "timings": doc.get("timings")
        or {
            # The previous code had no per-step CPU times: wall seconds only.
            "extract": {"wall_s": sfm.get("features_s")},
            "match": {"wall_s": sfm.get("matching_s")},
            "map": {"wall_s": sfm.get("mapping_s")},
        },
        "stage_s": result.seconds,
        "footprints": str(work.footprints_geojson),
    }


def _child_pycolmap(images: Path, out: Path) -> dict[str, Any]:
    """pycolmap's defaults: its SIFT, exhaustive matching, incremental mapper, no priors."""
    import pycolmap

    out.mkdir(parents=True, exist_ok=True)
    db = out / "database.db"
    db.unlink(missing_ok=True)
    timings: dict[str, dict[str, float]] = {}

    def step(name: str, func: Any) -> Any:
        w, c = time.perf_counter(), time.process_time()
        value = func()
        timings[name] = {"wall_s": time.perf_counter() - w, "cpu_s": time.process_time() - c}
        return value

    step("extract", lambda: pycolmap.extract_features(db, images, device=pycolmap.Device.cpu))
    step("match", lambda: pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu))
    (out / "models").mkdir(exist_ok=True)
    recs = step("map", lambda: pycolmap.incremental_mapping(db, images, out / "models"))
    sizes = sorted((r.num_reg_images() for r in recs.values()), reverse=True)
    return {
        "registered": sizes[0] if sizes else 0,
        "models": sizes,
        "total": len(list(images.glob("*.jpg"))),
        "timings": timings,
    }


def _child_run(images: Path, out: Path, overrides: dict[str, Any]) -> dict[str, Any]:
    """``damagemap run IMAGES --out OUT`` through the CLI, in this process, every stage timed.

    Each stage function of :mod:`damagemap.pipeline` is wrapped to record its wall and CPU
    seconds (``time.process_time``: the whole process, so for stages that ran side by side
    only their common window is meaningful, reported as ``detect+georeference``).
    """
    from damagemap import pipeline
    from damagemap.cli import cli

    spans: dict[str, tuple[float, float, float, float]] = {}
    for stage in ("ingest", "detect", "georeference", "localize", "report"):
        real = getattr(pipeline, f"stage_{stage}")

        def wrapped(*a: Any, _real: Any = real, _stage: str = stage, **k: Any) -> Any:
            w0, c0 = time.perf_counter(), time.process_time()
            try:
                return _real(*a, **k)
            finally:
                spans[_stage] = (w0, c0, time.perf_counter(), time.process_time())

        setattr(pipeline, f"stage_{stage}", wrapped)
    args = ["-q"]
    for key, value in overrides.items():
        args += ["--set", f"{key}={json.dumps(value)}"]
    w0 = time.perf_counter()
    cli.main(args=[*args, "run", str(images), "--out", str(out)], standalone_mode=False)
    wall = time.perf_counter() - w0
    stages = {s: {"wall_s": w1 - a, "cpu_s": c1 - c} for s, (a, c, w1, c1) in spans.items()}
    d, g = spans["detect"], spans["georeference"]
    first, last = (d, g) if d[0] <= g[0] else (g, d)
    end = d if d[2] >= g[2] else g
    window = {"wall_s": end[2] - first[0], "cpu_s": end[3] - first[1]}
    overlapped = last[0] < first[2]
    doc = json.loads((out / "georeference.json").read_text())
    return {
        **_georeference_counts(doc),
        "tiles": doc.get("tiles") and len(doc["tiles"]),
        "tile_size": int(overrides.get("georeference.tile_size", 0)) or None,
        "timings": doc.get("timings"),
        "stages": stages,
        "detect+georeference": {**window, "side_by_side": overlapped},
        "run_s": wall,
        "footprints": str(out / "footprints.geojson"),
    }


def child_main(argv: list[str]) -> None:
    kind, images, out, overrides, result_path = argv
    if kind == "pycolmap":
        res = _child_pycolmap(Path(images), Path(out))
    elif kind == "run":
        res = _child_run(Path(images), Path(out), json.loads(overrides))
    else:
        res = _child_georeference(Path(images), Path(out), json.loads(overrides))
    usage = resource.getrusage(resource.RUSAGE_SELF)
    res["cpu_s"] = usage.ru_utime + usage.ru_stime
    res["peak_rss_mb"] = usage.ru_maxrss / 1024.0
    Path(result_path).write_text(json.dumps(res, indent=1, default=str))


def run_config(
    name: str,
    kind: str,
    images: Path,
    work: Path,
    overrides: dict[str, Any],
    src: Path | None = None,
) -> dict[str, Any]:
    folder = work / name
    result_path = folder / "speed.json"
    if result_path.exists():
        print(f"[{name}] cached result {result_path}", file=sys.stderr)
        cached: dict[str, Any] = json.loads(result_path.read_text())
        return cached
    # A run that crashed left caches: measure from scratch, never a resumed run.
    shutil.rmtree(folder / "out", ignore_errors=True)
    folder.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if src is not None:
        env["PYTHONPATH"] = str(src)
    print(f"[{name}] running ...", file=sys.stderr)
    t0 = time.perf_counter()
    subprocess.run(
        [
            sys.executable,
            __file__,
            "_child",
            kind,
            str(images),
            str(folder / "out"),
            json.dumps(overrides),
            str(result_path),
        ],
        env=env,
        check=True,
    )
    res: dict[str, Any] = json.loads(result_path.read_text())
    res["wall_s"] = time.perf_counter() - t0
    res["overrides"] = overrides
    result_path.write_text(json.dumps(res, indent=1, default=str))
    return res


# -- comparison ------------------------------------------------------------------------------


def footprint_ious(ours_path: str, ref_path: str) -> dict[str, Any]:
    from shapely.geometry import shape

    from damagemap.geo import read_geojson

    def polys(path: str) -> dict[str, Any]:
        return {
            f["properties"]["image"]: shape(f["geometry"])
            for f in read_geojson(Path(path))
            if f.get("geometry") is not None
        }

    ours, ref = polys(ours_path), polys(ref_path)
    ious = []
    for name, r in ref.items():
        o = ours.get(name)
        if o is None or not o.is_valid or not r.is_valid:
            ious.append(0.0)
            continue
        union = o.union(r).area
        ious.append(float(o.intersection(r).area / union) if union > 0 else 0.0)
    arr = np.asarray(ious) if ious else np.zeros(1)
    return {
        "compared": len(ious),
        "median": float(np.median(arr)),
        "p5": float(np.percentile(arr, 5)),
        "share_ge_0.97": float(np.mean(arr >= 0.97)),
    }


def fmt(v: Any, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def print_table(title: str, results: dict[str, dict[str, Any]], reference: str | None) -> None:
    print(f"\n{title}")
    steps = ("extract", "match", "map", "register")
    head = (
        f"{'config':<18}"
        + "".join(f"{s + ' wall/cpu s':>20}" for s in steps)
        + f"{'total wall s':>13}{'cpu s':>8}{'peak MB':>9}{'reg':>9}{'GPS m':>7}{'pairs':>7}"
        + f"{'IoU med/p5/>=.97':>20}"
    )
    print(head)
    print("-" * len(head))
    ref = results.get(reference or "")
    for name, r in results.items():
        t = r.get("timings") or {}
        cells = "".join(
            f"{fmt((t.get(s) or {}).get('wall_s')):>10}/{fmt((t.get(s) or {}).get('cpu_s')):<9}"
            for s in steps
        )
        iou = "-"
        if ref is not None and name != reference and r.get("footprints") and ref.get("footprints"):
            c = footprint_ious(r["footprints"], ref["footprints"])
            r["iou_vs_reference"] = c
            iou = f"{c['median']:.3f}/{c['p5']:.3f}/{100 * c['share_ge_0.97']:.0f}%"
        print(
            f"{name:<18}{cells}{r.get('wall_s', 0):>13.1f}{r.get('cpu_s', 0):>8.1f}"
            f"{r.get('peak_rss_mb', 0):>9.0f}{str(r.get('registered')) + '/' + str(r.get('total')):>9}"
            f"{fmt(r.get('gps_residual_h_median_m'), '.2f'):>7}{fmt(r.get('pairs'), 'd'):>7}{iou:>20}"
        )


#: A cheap flight to render (600 px photos, coarse texture, 250 m up): for cost-per-photo
#: growth when the full-size flights do not fit the time.
SMALL_SPEC = {
    "width": 600,
    "agl_m": 250.0,
    "ground_resolution_m": 1.0,
    "max_texels": 4_000_000,
    "fine_resolution_m": 1.0,
    "max_fine_texels": 0,
    "max_range_m": 1500.0,
    "horizon_fraction": 0.0,
}


def _tile_border_photos(out: Path, tile_size: int) -> set[str]:
    """Photos that the stage's partition put in more than one tile (same inputs, same cut)."""
    from damagemap.config import GeoreferenceSettings
    from damagemap.geo import LocalFrame
    from damagemap.georeference.tiles import partition
    from damagemap.ingest import load_photos
    from damagemap.workdir import WorkDir

    photos = [p for p in load_photos(WorkDir(out)) if p.ok and p.lat is not None]
    frame = LocalFrame.for_points(
        [float(p.lon or 0) for p in photos], [float(p.lat or 0) for p in photos]
    )
    x, y = frame.to_local([p.lon for p in photos], [p.lat for p in photos])
    tiles = partition(np.column_stack([x, y]), tile_size, GeoreferenceSettings().tile_overlap)
    count: dict[int, int] = {}
    for t in tiles:
        for i in t.members:
            count[i] = count.get(i, 0) + 1
    return {photos[i].image for i, c in count.items() if c > 1}


def render_flight(
    work: Path, n: int, sorties: int, small: bool
) -> tuple[str, Path, dict[str, Any]]:
    """A flight of ``n`` photos in ``sorties`` sorties of 2 lines, rendered once (cached)."""
    from damagemap.simulate import FlightSpec, simulate_flight

    sorties = sorties or max(1, round(n / 100))
    tag = f"sim{'-small' if small else ''}-{n}-s{sorties}"
    sim = work / tag
    info_path = sim / "render.json"
    if not (sim / "truth" / "cameras.json").exists() or not info_path.exists():
        print(f"[{tag}] rendering {n} photos in {sorties} sorties once ...", file=sys.stderr)
        extra: dict[str, Any] = SMALL_SPEC if small else {}
        w0, c0 = time.perf_counter(), time.process_time()
        spec = FlightSpec(seed=5, images=n, lines=2, sorties=sorties, gps_sigma_h_m=4.0, **extra)
        simulate_flight(sim, spec)
        info = {
            "wall_s": time.perf_counter() - w0,
            "cpu_s": time.process_time() - c0,
            "load_avg": os.getloadavg(),
        }
        info_path.write_text(json.dumps(info, indent=1))
    return tag, sim, json.loads(info_path.read_text())


def score_footprints(res: dict[str, Any], sim: Path, n: int) -> dict[str, Any]:
    """Centroid error / IoU against the truth (horizon photos left out), seams, per photo."""
    from shapely.geometry import shape

    from damagemap.geo import LocalFrame, read_geojson
    from damagemap.simulate import load_truth

    truth = load_truth(sim)
    frame = LocalFrame(truth.epsg)
    true_fp = truth.footprints()
    cams = {c.image: c for c in truth.cameras}
    fp_path = Path(res["footprints"])
    geo_json = fp_path.parent / "georeference.json"
    if not res.get("tiles") and geo_json.exists():
        res["tiles"] = len(json.loads(geo_json.read_text()).get("tiles") or [])
    tile_size = res.get("tile_size") or (res.get("tiles") and _default_tile_size())
    border = _tile_border_photos(fp_path.parent, int(tile_size)) if tile_size else set()
    errs, ious, seam = [], [], []
    for f in read_geojson(fp_path):
        name = f["properties"]["image"]
        if f["geometry"] is None or name not in true_fp or cams[name].horizon:
            continue
        if f["properties"].get("status") != "used":
            continue
        ours = frame.geometry_to_local(shape(f["geometry"]))
        ref = true_fp[name]
        errs.append(ours.centroid.distance(ref.centroid))
        ious.append(ours.intersection(ref).area / ours.union(ref).area)
        seam.append(name in border)
    res["centroid_err_median_m"] = float(np.median(errs)) if errs else None
    res["iou_median"] = float(np.median(ious)) if ious else None
    res["georeferenced_share"] = res["used"] / max(1, res["total"])
    if border:
        # Seams: photos in more than one tile (the overlap) against the tiles' interiors.
        e, i, b = np.asarray(errs), np.asarray(ious), np.asarray(seam, bool)
        res["seam"] = {
            "border_photos": int(b.sum()),
            "border_centroid_err_median_m": float(np.median(e[b])) if b.any() else None,
            "interior_centroid_err_median_m": float(np.median(e[~b])) if (~b).any() else None,
            "border_centroid_err_p90_m": float(np.percentile(e[b], 90)) if b.any() else None,
            "interior_centroid_err_p90_m": float(np.percentile(e[~b], 90)) if (~b).any() else None,
            "border_iou_median": float(np.median(i[b])) if b.any() else None,
            "interior_iou_median": float(np.median(i[~b])) if (~b).any() else None,
        }
    res["per_photo_wall_s"] = res["wall_s"] / n
    res["per_photo_cpu_s"] = res["cpu_s"] / n
    return res


def _default_tile_size() -> int:
    from damagemap.config import GeoreferenceSettings

    return GeoreferenceSettings().tile_size


def simulated(
    work: Path,
    n: int,
    sorties: int,
    small: bool,
    tile_size: int | None = None,
    stage: str = "geo",
    parallel: str = "auto",
    model: Path | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One simulated flight's run; ``extra``: more ``section.key`` settings (``--sim-set``),
    named in the configuration's folder."""
    tag, sim, render = render_flight(work, n, sorties, small)
    geo: dict[str, Any] = {"sift_max_image_size": 600} if small else {}
    if tile_size:
        geo.update({"tile_min_photos": tile_size, "tile_size": tile_size})
    suffix = f"-tiles{tile_size}" if tile_size else ""
    if stage == "run":
        overrides: dict[str, Any] = {f"georeference.{k}": v for k, v in geo.items()}
        overrides["run.parallel_stages"] = {"true": True, "false": False}.get(parallel, parallel)
        if model is not None:
            overrides["detect.model"] = str(model.resolve())
        overrides.update(extra or {})
        name = f"{tag}-run-par{parallel}{suffix}" + (f"-{model.stem}" if model else "")
        name += "".join(f"-{k.rsplit('.', 1)[-1]}={v}" for k, v in (extra or {}).items())
        res = run_config(name, "run", sim / "images", work, overrides)
    else:
        res = run_config(f"{tag}-new{suffix}", "georeference", sim / "images", work, geo)
        res.setdefault("tile_size", tile_size)
    res["render"] = render
    res["flight"] = tag
    return score_footprints(res, sim, n)


def print_run_table(results: dict[str, dict[str, Any]]) -> None:
    """Whole ``damagemap run`` per flight: wall / CPU seconds per stage, accuracy, cost."""
    stages = ("ingest", "detect", "georeference", "localize", "report")
    head = (
        f"{'run':<30}"
        + "".join(f"{s[:5] + ' w/cpu':>16}" for s in stages)
        + f"{'det+geo w/cpu':>16}{'overlap':>8}{'total w/cpu s':>16}{'peak MB':>9}"
        + f"{'geo %':>7}{'reg':>11}{'ctr m':>7}{'IoU':>7}{'s/photo w/cpu':>15}"
    )
    print(head)
    print("-" * len(head))
    for name, r in results.items():
        st = r.get("stages") or {}
        cells = "".join(
            f"{fmt((st.get(s) or {}).get('wall_s')):>8}/{fmt((st.get(s) or {}).get('cpu_s')):<7}"
            for s in stages
        )
        dg = r.get("detect+georeference") or {}
        print(
            f"{name:<30}{cells}{fmt(dg.get('wall_s')):>8}/{fmt(dg.get('cpu_s')):<7}"
            f"{'yes' if dg.get('side_by_side') else 'no':>8}"
            f"{fmt(r.get('wall_s')):>8}/{fmt(r.get('cpu_s')):<7}{r.get('peak_rss_mb', 0):>9.0f}"
            f"{100 * r['georeferenced_share']:>7.1f}"
            f"{str(r.get('registered')) + '/' + str(r.get('total')):>11}"
            f"{fmt(r.get('centroid_err_median_m'), '.2f'):>7}{fmt(r.get('iou_median'), '.3f'):>7}"
            f"{r['per_photo_wall_s']:>8.2f}/{r['per_photo_cpu_s']:<6.2f}"
        )


def report_simulated(sims: dict[str, dict[str, Any]], sizes: list[int], stage: str) -> None:
    if stage == "run":
        print("\nSimulated flights, whole `damagemap run` (2 shared cores)")
        print_run_table(sims)
    else:
        print_table("Simulated flights, new defaults", sims, None)
    for name, r in sims.items():
        rd = r.get("render") or {}
        print(
            f"{name}: {r['per_photo_wall_s']:.2f} s wall / {r['per_photo_cpu_s']:.2f} s CPU "
            f"per photo, georeferenced {100 * r['georeferenced_share']:.1f} %, centroid error "
            f"median {fmt(r['centroid_err_median_m'], '.2f')} m, IoU median "
            f"{fmt(r['iou_median'], '.3f')}; georeference sub-steps wall/CPU s"
            + (" (summed over tiles, which overlap when side by side)" if r.get("tiles") else "")
            + ": "
            + ", ".join(
                f"{k} {fmt(v.get('wall_s'))}/{fmt(v.get('cpu_s'))}"
                for k, v in (r.get("timings") or {}).items()
            )
            + f"; rendering took {fmt(rd.get('wall_s'))} s wall / {fmt(rd.get('cpu_s'))} s CPU"
        )
        if r.get("seam"):
            sm = r["seam"]
            print(
                f"{'':<8}seams ({r.get('tiles')} tiles): {sm['border_photos']} photos in 2+ "
                f"tiles, centroid error median {fmt(sm['border_centroid_err_median_m'], '.2f')}"
                f" m / p90 {fmt(sm['border_centroid_err_p90_m'], '.2f')} m (interior "
                f"{fmt(sm['interior_centroid_err_median_m'], '.2f')} / "
                f"{fmt(sm['interior_centroid_err_p90_m'], '.2f')} m), IoU "
                f"{fmt(sm['border_iou_median'], '.3f')} (interior "
                f"{fmt(sm['interior_iou_median'], '.3f')})"
            )
    by_size: dict[int, dict[str, Any]] = {}
    for r in sims.values():
        by_size.setdefault(int(r["total"]), r)
    if len(sizes) > 1 and sizes[0] in by_size and sizes[-1] in by_size:
        first, last = by_size[sizes[0]], by_size[sizes[-1]]
        print(
            f"cost per photo {sizes[-1]} vs {sizes[0]}: "
            f"{last['per_photo_wall_s'] / first['per_photo_wall_s']:.2f}x wall, "
            f"{last['per_photo_cpu_s'] / first['per_photo_cpu_s']:.2f}x CPU (target <= 1.5x)"
        )
    print(f"load average now: {' '.join(f'{v:.2f}' for v in os.getloadavg())}")


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "_child":
        child_main(sys.argv[2:])
        return
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seneca", default="new,previous", help="comma list of configurations")
    ap.add_argument("--previous-src", type=Path, help="src folder of the previous version")
    ap.add_argument("--reference", default="previous", help="footprints compared against it")
    ap.add_argument("--sim", default="", help="comma list of simulated flight sizes")
    ap.add_argument(
        "--sim-sorties", type=int, default=0, help="sorties of 2 lines (0: one per 100 photos)"
    )
    ap.add_argument("--sim-small", action="store_true", help="600 px photos, coarse texture")
    ap.add_argument(
        "--sim-tile-size", type=int, default=0, help="also run each flight tiled (this size)"
    )
    ap.add_argument(
        "--sim-stage",
        choices=["geo", "run"],
        default="geo",
        help="georeference alone, or the whole damagemap run",
    )
    ap.add_argument(
        "--sim-parallel",
        default="auto",
        help="with --sim-stage run: run.parallel_stages values, comma list (true,false,auto)",
    )
    ap.add_argument(
        "--sim-model",
        type=Path,
        help="with --sim-stage run: detector model (default: the shipped FloodNet one)",
    )
    ap.add_argument(
        "--sim-set",
        action="append",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="with --sim-stage run: one more setting (repeatable; a number is parsed as one)",
    )
    ap.add_argument("--work", type=Path, default=ROOT / "bench-out" / "speed")
    args = ap.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    configs = [c.strip() for c in args.seneca.split(",") if c.strip()]
    if configs:
        if not SENECA.is_dir():
            sys.exit(f"Seneca photos not found at {SENECA}")
        results: dict[str, dict[str, Any]] = {}
        for c in configs:
            if c == "new":
                results[c] = run_config("seneca-new", "georeference", SENECA, args.work, {})
            elif c == "previous":
                if args.previous_src is None and not (args.work / "seneca-previous").exists():
                    sys.exit("--previous-src DIR is needed once for the previous configuration")
                results[c] = run_config(
                    "seneca-previous",
                    "georeference",
                    SENECA,
                    args.work,
                    PREVIOUS_RUN,
                    args.previous_src,
                )
            elif c == "previous-settings":
                results[c] = run_config(
                    "seneca-previous-settings", "georeference", SENECA, args.work, PREVIOUS_SETTINGS
                )
            elif c == "pycolmap":
                results[c] = run_config("seneca-pycolmap", "pycolmap", SENECA, args.work, {})
            else:
                sys.exit(f"unknown configuration {c}")
        print_table("Seneca, 167 photos (2 shared cores)", results, args.reference)
        (args.work / "seneca-results.json").write_text(json.dumps(results, indent=1, default=str))
    extra: dict[str, Any] = {}
    for item in args.sim_set:
        key, _, value = item.partition("=")
        try:
            extra[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            extra[key.strip()] = value
    sizes = [int(s) for s in args.sim.split(",") if s.strip()]
    if sizes:
        modes = [m.strip() for m in args.sim_parallel.split(",") if m.strip()]
        if args.sim_stage != "run":
            modes = ["-"]
        sims = {}
        for n in sizes:
            for mode in modes:
                label = f"sim-{n}" + (f" par={mode}" if args.sim_stage == "run" else "")
                sims[label] = simulated(
                    args.work,
                    n,
                    args.sim_sorties,
                    args.sim_small,
                    None,
                    args.sim_stage,
                    mode,
                    args.sim_model,
                    extra,
                )
                if args.sim_tile_size:
                    sims[f"{label} tiles"] = simulated(
                        args.work,
                        n,
                        args.sim_sorties,
                        args.sim_small,
                        args.sim_tile_size,
                        args.sim_stage,
                        mode,
                        args.sim_model,
                        extra,
                    )
        report_simulated(sims, sizes, args.sim_stage)
        out = args.work / f"sim-results-{args.sim_stage}.json"
        out.write_text(json.dumps(sims, indent=1, default=str))


if __name__ == "__main__":
    main()
