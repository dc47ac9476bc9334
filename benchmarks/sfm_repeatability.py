"""Is COLMAP's matching the same from run to run? And how far apart are two runs' footprints?

Two measurements behind ``georeference.match_num_threads = 1`` (README, "Reproducible SfM"):

1. ``matches``: the first ``--pairs`` pairs of a finished run's ``pairs.txt`` are matched and
   verified ``--repeats`` times on fresh copies of its features database, once per thread
   count in ``--threads``, with the options ``damagemap.georeference.sfm`` uses; printed per
   run: wall and CPU seconds and the total of verified inliers (runs that agree print the
   same total), and per thread count whether all runs agreed. ``--brute-force`` also runs
   COLMAP's exact CPU matcher (``sift.cpu_brute_force_matcher``).
2. ``databases``: two OUT folders of the same photos: do their features databases give each
   photo the same id and keypoints, and how many pairs have other matches (count of raw
   matches or verified inliers) in their matches databases?
3. ``footprints``: two ``footprints.geojson`` files (two OUT folders of the same photos):
   photos in both, median and 5th-percentile IoU of their ``used`` footprints, the share with
   IoU >= 0.97, and whether the files are byte-identical.

Usage::

    .venv/bin/python benchmarks/sfm_repeatability.py matches \\
        --run bench-out/seneca-r5b/seneca-new/out --pairs 200 --threads 2,1 --repeats 2
    .venv/bin/python benchmarks/sfm_repeatability.py databases OUT_A OUT_B
    .venv/bin/python benchmarks/sfm_repeatability.py footprints OUT_A OUT_B

(``--run``: an OUT folder of a finished georeference, e.g. one ``benchmarks/speed.py
--seneca new`` writes under ``WORK/seneca-new/out``.)
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap
import shapely

from damagemap.geo import LocalFrame, read_geojson
from damagemap.georeference.sfm import match_pair_list
from damagemap.statuses import STATUS_USED
from damagemap.workdir import SFM_DATABASE, SFM_PAIRS


def _only(pattern: str, run: Path) -> Path:
    found = sorted((run / "sfm").glob(pattern))
    if len(found) != 1:
        sys.exit(f"{run}: expected one {pattern} under sfm/, found {len(found)}")
    return found[0]


def match_once(features_db: Path, pairs: Path, threads: int, brute_force: bool) -> dict[str, float]:
    """Match and verify ``pairs`` on a copy of ``features_db``: seconds and total inliers."""
    with tempfile.TemporaryDirectory() as tmp:
        db_path = Path(tmp) / SFM_DATABASE
        shutil.copy2(features_db, db_path)
        w0 = time.perf_counter()
        c0 = resource.getrusage(resource.RUSAGE_SELF)
        match_pair_list(db_path, pairs, threads, seed=0, brute_force=brute_force)
        c1 = resource.getrusage(resource.RUSAGE_SELF)
        db = pycolmap.Database.open(db_path)
        try:
            _, inliers = db.read_two_view_geometry_num_inliers()
        finally:
            db.close()
    cpu = (c1.ru_utime - c0.ru_utime) + (c1.ru_stime - c0.ru_stime)
    return {"wall_s": time.perf_counter() - w0, "cpu_s": cpu, "inliers": int(np.sum(inliers))}


def matches(args: argparse.Namespace) -> None:
    features_db = _only("features-*", args.run) / SFM_DATABASE
    lines = (_only("matches-*", args.run) / SFM_PAIRS).read_text(encoding="utf-8").splitlines()
    with tempfile.TemporaryDirectory() as tmp:
        pairs = Path(tmp) / "pairs.txt"
        pairs.write_text("\n".join(lines[: args.pairs]) + "\n", encoding="utf-8")
        print(f"{min(args.pairs, len(lines))} pairs of {args.run}")
        modes = [(int(t), False) for t in args.threads.split(",")]
        if args.brute_force:
            modes += [(int(t), True) for t in args.threads.split(",")]
        for threads, brute in modes:
            runs = [match_once(features_db, pairs, threads, brute) for _ in range(args.repeats)]
            for r in runs:
                print(
                    f"  threads {threads:2d} {'brute force' if brute else 'FLANN      '}: "
                    f"{r['wall_s']:6.1f} s wall {r['cpu_s']:6.1f} s CPU, inliers {r['inliers']}"
                )
            same = len({r["inliers"] for r in runs}) == 1
            print(f"  threads {threads:2d}: {'all runs agree' if same else 'RUNS DIFFER'}")


def _database_rows(out: Path) -> tuple[dict[str, tuple[int, bytes]], dict[int, tuple[int, int]]]:
    """(photo name -> (image id, keypoint bytes)) of the features database, and (pair id ->
    (raw matches, verified inliers)) of the matches database."""
    db = pycolmap.Database.open(_only("features-*", out) / SFM_DATABASE)
    try:
        images = {
            im.name: (im.image_id, db.read_keypoints(im.image_id).tobytes())
            for im in db.read_all_images()
        }
    finally:
        db.close()
    db = pycolmap.Database.open(_only("matches-*", out) / SFM_DATABASE)
    try:
        raw_ids, raw = db.read_num_matches()
        verified_ids, inliers = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    verified = dict(zip(verified_ids, inliers, strict=True))
    pairs = {int(i): (int(n), int(verified.get(i, 0))) for i, n in zip(raw_ids, raw, strict=True)}
    return images, pairs


def databases(args: argparse.Namespace) -> None:
    (images_a, pairs_a), (images_b, pairs_b) = (_database_rows(o) for o in (args.out_a, args.out_b))
    same_ids = {n: r[0] for n, r in images_a.items()} == {n: r[0] for n, r in images_b.items()}
    same_kp = images_a == images_b
    differ = sorted(k for k in pairs_a.keys() | pairs_b.keys() if pairs_a.get(k) != pairs_b.get(k))
    print(
        f"features: same ids {same_ids}, same keypoints {same_kp}; matches: "
        f"{len(differ)} of {len(pairs_a.keys() | pairs_b.keys())} pairs differ"
    )
    for k in differ[:10]:
        print(f"  pair {k}: (matches, inliers) {pairs_a.get(k)} vs {pairs_b.get(k)}")


def _used_footprints(path: Path) -> dict[str, shapely.Geometry]:
    return {
        f["properties"]["image"]: shapely.geometry.shape(f["geometry"])
        for f in read_geojson(path)
        if f.get("geometry") and f["properties"].get("status") == STATUS_USED
    }


def footprints(args: argparse.Namespace) -> None:
    paths = [Path(out) / "footprints.geojson" for out in (args.out_a, args.out_b)]
    a, b = (_used_footprints(p) for p in paths)
    common = sorted(a.keys() & b.keys())
    if not common:
        sys.exit("no photo has a used footprint in both")
    first = a[common[0]].centroid
    frame = LocalFrame.for_points([first.x], [first.y])
    ious = []
    for name in common:
        pa, pb = frame.geometry_to_local(a[name]), frame.geometry_to_local(b[name])
        ious.append(pa.intersection(pb).area / pa.union(pb).area)
    values = np.array(ious)
    same = paths[0].read_bytes() == paths[1].read_bytes()
    print(
        f"{len(common)} photos used in both ({len(a)} / {len(b)}): footprint IoU median "
        f"{np.median(values):.3f}, p5 {np.percentile(values, 5):.3f}, "
        f">= 0.97: {100 * np.mean(values >= 0.97):.0f} %; files byte-identical: {same}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    m = sub.add_parser("matches", help="match the same pairs several times")
    m.add_argument("--run", type=Path, required=True, help="OUT folder of a finished run")
    m.add_argument("--pairs", type=int, default=200, help="first N pairs of its pairs.txt")
    m.add_argument("--threads", default="2,1", help="comma list of thread counts")
    m.add_argument("--repeats", type=int, default=2)
    m.add_argument("--brute-force", action="store_true", help="also the exact CPU matcher")
    for name, text in (
        ("databases", "compare two runs' features and matches databases"),
        ("footprints", "compare two runs' footprints"),
    ):
        two = sub.add_parser(name, help=text)
        two.add_argument("out_a", type=Path)
        two.add_argument("out_b", type=Path)
    args = ap.parse_args()
    {"matches": matches, "databases": databases, "footprints": footprints}[args.what](args)


if __name__ == "__main__":
    main()
