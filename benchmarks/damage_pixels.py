"""Damage photos and damage pixels, every detector side by side, on nadir and oblique photos.

For each method — the paper's CAM at output stride 32 / 16 / 8 with and without refinement
(the ``detect.cam_*`` settings, feature-detected: variants this build lacks are reported as
unavailable) and the segmentation model (``--method segment``) — on FloodNet photos of a
split the models never trained on (``val`` to choose, ``test`` reported once), and on oblique
renders of those photos only (:mod:`damagemap.classify.oblique`, the same cached render set
as training, views of the split's photos only):

- photos: accuracy, precision, recall of "flooded" at the model's threshold;
- pixels: pooled precision, recall and IoU of the masks ``detect`` writes (polygons traced
  and rasterised, empty for photos classified not flooded) against the flood truth (FloodNet
  classes 1, 3, 5 in photos labelled flooded; nothing in photos labelled not flooded), at the
  photo's full resolution (renders: their own size);
- the whole-photo baseline: marking every flooded photo entirely (precision = flood share,
  recall 100 %), and marking a photo entirely when the method classifies it flooded;
- photos per second: decode + resize + network + polygons, as ``detect`` does (no disk
  writes), on this machine under its current load (shown), one thread unless --threads;
- how far the set can tell methods apart: each method's pixel IoU with a 95 % interval from
  a bootstrap over the set's source photos (a photo's renders drawn with it), and the
  interval of its difference from ``--compare-to`` (paired: the same draws).

``--photo-rules f1,recall,...`` instead cross-validates the segment model's photo rules
(:func:`damagemap.classify.segment.cross_validate`, leave one source photo out) on the
split's photos and their ``--views`` renders at the model's own size, as calibration sees
them, and prints the out-of-fold photo and pixel scores of each rule (no polygons, no CAM).

Usage::

    .venv/bin/python benchmarks/damage_pixels.py [--splits val,test] [--views 2]
        [--cam-model default] [--segment-model PATH] [--json out.json]
    .venv/bin/python benchmarks/damage_pixels.py --splits val --views 6 \
        --photo-rules recall,fixed,floor,area --segment-model PATH
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from damagemap import cam as camlib  # noqa: E402
from damagemap.classify.datasets import Sample, flood_truth, load_floodnet  # noqa: E402
from damagemap.classify.modelfile import load_model  # noqa: E402
from damagemap.classify.oblique import RenderSettings, render_set, split_renders  # noqa: E402
from damagemap.classify.train import binary_metrics, load_rgb, split_path  # noqa: E402
from damagemap.config import DetectSettings  # noqa: E402
from damagemap.detect import DEFAULT_MODELS, models_dir, resolve_model_path  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "floodnet"

#: (name, DetectSettings overrides) of the CAM variants, in the order printed.
CAM_VARIANTS: list[tuple[str, dict[str, Any]]] = [
    ("CAM s32", {"cam_output_stride": 32}),
    ("CAM s16", {"cam_output_stride": 16}),
    ("CAM s8", {"cam_output_stride": 8}),
    ("CAM s32 +superpixel", {"cam_output_stride": 32, "cam_refine": "superpixel"}),
    ("CAM s8 +superpixel", {"cam_output_stride": 8, "cam_refine": "superpixel"}),
    ("CAM s8 +crf", {"cam_output_stride": 8, "cam_refine": "crf"}),
    (
        "CAM s8 flip+3 scales",
        {"cam_output_stride": 8, "cam_flip": True, "cam_scales": [0.75, 1.0, 1.25]},
    ),
]


@dataclasses.dataclass
class Photo:
    key: str
    label: int
    truth: np.ndarray  # bool (H, W) at full resolution
    image: Any  # uint8 tensor (3, h, w) at inference size
    decode_s: float
    path: Path | None = None
    resized: dict[int, tuple[Any, float]] = dataclasses.field(default_factory=dict)

    def at(self, long_side: int) -> tuple[Any, float]:
        """(image, decode seconds) at another inference size (cached)."""
        if long_side == max(self.image.shape[1:]):
            return self.image, self.decode_s
        if long_side not in self.resized:
            assert self.path is not None
            t = time.perf_counter()
            img = load_rgb(self.path, long_side)
            self.resized[long_side] = (img, time.perf_counter() - t)
        return self.resized[long_side]


def load_photos(samples: list[Sample], long_side: int) -> list[Photo]:
    out = []
    for s in samples:
        t = time.perf_counter()
        img = load_rgb(s.path, long_side)
        dt = time.perf_counter() - t
        from PIL import Image

        with Image.open(s.path) as im:
            w, h = im.size
        truth = flood_truth(s, (w, h)).astype(bool)
        if truth.shape != (h, w):
            import cv2

            truth = cv2.resize(truth.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
        out.append(Photo(s.key, s.label, truth, img, dt, s.path))
    return out


def load_renders(renders: list[Any], labels: dict[str, int], long_side: int) -> list[Photo]:
    import cv2

    out = []
    for r in renders:
        t = time.perf_counter()
        img = load_rgb(r.image, long_side)
        dt = time.perf_counter() - t
        m = cv2.imread(str(r.mask), cv2.IMREAD_GRAYSCALE) > 0
        truth = m if labels[r.source] == 1 else np.zeros_like(m)
        out.append(Photo(f"{r.source}#v{r.index}", labels[r.source], truth, img, dt, r.image))
    return out


def cam_runner(model: Any, meta: Any, overrides: dict[str, Any]) -> Any:
    settings = DetectSettings(**overrides)

    def run(photo: Photo) -> tuple[float, np.ndarray]:
        h, w = photo.truth.shape
        score = camlib.cam_score_maps(model, photo.image[None], settings, meta.positive_index)[0]
        prob = float(score.probability)
        if prob < meta.threshold:
            return prob, np.zeros((h, w), bool)
        _, mask = camlib.cam_polygons(
            score.score_map,
            w,
            h,
            settings.cam_threshold,
            settings.min_polygon_area_fraction,
            settings.simplify_tolerance_px,
        )
        return prob, mask > 0

    return run


def segment_runner(
    model: Any,
    meta: Any,
    long_side: int | None,
    cam_gate: tuple[Any, Any, str] | None = None,
    tta: str | None = None,
) -> Any:
    """As detect runs a segment model: at its own input size unless ``long_side``, with
    test-time augmentation ``tta`` (None: the model file's own, as detect does).

    ``cam_gate = (cam model, cam meta, rule)``: the combined method, segment pixels with the
    photo decided by the CAM classifier (``rule`` ``cam``: its probability >= its threshold)
    or by either model (``either``: CAM or the segment model's own decision); the returned
    probability is then 1 / 0 for flooded / not (score() thresholds it at 0.5)."""
    from damagemap.classify.segmenter import photo_probability, predict_tta

    settings = DetectSettings()
    size = long_side or meta.input_size
    tta = tta or meta.tta

    def decide(photo: Photo, seg_prob: float) -> float:
        if cam_gate is None:
            return seg_prob
        cam_model, cam_meta, rule = cam_gate
        score = camlib.cam_score_maps(
            cam_model, photo.image[None], settings, cam_meta.positive_index
        )[0]
        flooded = float(score.probability) >= cam_meta.threshold
        if rule == "either":
            flooded = flooded or seg_prob >= meta.threshold
        return 1.0 if flooded else 0.0

    def run(photo: Photo) -> tuple[float, np.ndarray]:
        h, w = photo.truth.shape
        cached = size in photo.resized or size == max(photo.image.shape[1:])
        image, decode_s = photo.at(size)
        # Time = this method's own decode, not the shared one score() adds: a decode done
        # here is inside the timed call already.
        own = decode_s if cached else 0.0
        run.extra_s += own - photo.decode_s  # type: ignore[attr-defined]
        probs, heads = predict_tta(model.predict, image[None], tta)
        pm = probs[0].numpy()
        prob = photo_probability(
            pm, float(heads[0]), meta.photo_score, meta.photo_quantile, meta.photo_area
        )
        prob = decide(photo, prob)
        if prob < (meta.threshold if cam_gate is None else 0.5):
            return prob, np.zeros((h, w), bool)
        _, mask = camlib.cam_polygons(
            pm - np.float32(meta.pixel_threshold),
            w,
            h,
            0.0,
            settings.min_polygon_area_fraction,
            settings.simplify_tolerance_px,
        )
        return prob, mask > 0

    run.extra_s = 0.0  # type: ignore[attr-defined]
    return run


def score(run: Any, photos: list[Photo], threshold: float) -> dict[str, Any]:
    import torch

    tp = fp = fn = 0
    whole_tp = whole_pred = 0
    probs = []
    per_photo = []  # (source photo, tp, fp, fn): what the bootstrap resamples
    seconds = 0.0
    with torch.no_grad():
        for p in photos:
            t = time.perf_counter()
            prob, mask = run(p)
            seconds += time.perf_counter() - t + p.decode_s
            probs.append(prob)
            counts = (
                int((mask & p.truth).sum()),
                int((mask & ~p.truth).sum()),
                int((~mask & p.truth).sum()),
            )
            per_photo.append((p.key.split("#")[0], *counts))
            tp, fp, fn = tp + counts[0], fp + counts[1], fn + counts[2]
            if prob >= threshold:
                whole_tp += int(p.truth.sum())
                whole_pred += p.truth.size
    # A method that decodes at its own size: count that decode, not the shared one.
    seconds += getattr(run, "extra_s", 0.0)
    if hasattr(run, "extra_s"):
        run.extra_s = 0.0
    truth_total = sum(int(p.truth.sum()) for p in photos)
    cls = binary_metrics([p.label for p in photos], probs, threshold)
    return {
        "photos": cls,
        "pixel_precision": tp / (tp + fp) if tp + fp else None,
        "pixel_recall": tp / (tp + fn) if tp + fn else None,
        "pixel_iou": tp / (tp + fp + fn) if tp + fp + fn else None,
        "whole_photo_gated_precision": whole_tp / whole_pred if whole_pred else None,
        "whole_photo_gated_recall": whole_tp / truth_total if truth_total else None,
        "photos_per_s": len(photos) / seconds if seconds else None,
        "per_photo": per_photo,
    }


def bootstrap_iou(
    rows: Sequence[Sequence[Any]],
    other: Sequence[Sequence[Any]] | None = None,
    resamples: int = 2000,
) -> dict[str, Any]:
    """Pooled pixel IoU over source photos drawn with replacement (a photo's renders move
    with it): its 2.5-97.5 % interval, and with ``other`` (the same photos, another method)
    the interval of the difference (this minus other, points) and how often this one is
    higher. Seeded: the same rows give the same interval."""
    sources = sorted({r[0] for r in rows})
    index = {src: i for i, src in enumerate(sources)}

    def per_source(rs: Sequence[Sequence[Any]]) -> np.ndarray:
        out = np.zeros((len(sources), 3))
        for src, *counts in rs:
            out[index[src]] += counts
        return out

    draws = np.random.default_rng(0).integers(0, len(sources), (resamples, len(sources)))

    def ious(rs: Sequence[Sequence[Any]]) -> np.ndarray:
        tp, fp, fn = per_source(rs)[draws].sum(axis=1).T
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(tp + fp + fn > 0, tp / (tp + fp + fn), np.nan)

    mine = ious(rows)
    out: dict[str, Any] = {
        "sources": len(sources),
        "iou_interval": [float(v) for v in np.nanpercentile(mine, [2.5, 97.5])],
    }
    if other is not None:
        diff = 100 * (mine - ious(other))
        out["diff_points_interval"] = [float(v) for v in np.nanpercentile(diff, [2.5, 97.5])]
        out["higher_share"] = float(np.nanmean(diff > 0))
    return out


def baseline(photos: list[Photo]) -> dict[str, Any]:
    flooded = [p for p in photos if p.label == 1]
    px = sum(p.truth.size for p in flooded)
    return {
        "whole_photo_precision": sum(int(p.truth.sum()) for p in flooded) / px if px else None,
        "flooded": len(flooded),
        "photos": len(photos),
    }


def detect_speed(
    model: Path, samples: list[Sample], threads: int, tta: str | None = None
) -> dict[str, Any]:
    """photos/s of the real detect stage (default settings, overlays and masks written)."""
    import tempfile

    from damagemap import detect
    from damagemap.geo import feature, write_geojson
    from damagemap.ingest import PhotoRecord
    from damagemap.workdir import WorkDir

    with tempfile.TemporaryDirectory() as tmp:
        work = WorkDir(Path(tmp) / "out")
        folder = samples[0].path.parent
        feats = [
            feature(None, PhotoRecord(s.path.name, "ok").properties())
            for s in samples
            if s.path.parent == folder
        ]
        write_geojson(work.images_geojson, feats)
        import resource

        t = time.perf_counter()
        cpu = resource.getrusage(resource.RUSAGE_SELF)
        summary = detect.detect(
            work, folder, DetectSettings(model=str(model), num_threads=threads, segment_tta=tta)
        )
        seconds = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_SELF)
        cpu_s = after.ru_utime - cpu.ru_utime + after.ru_stime - cpu.ru_stime
    return {
        "photos": summary["photos"],
        "seconds": round(seconds, 2),
        "cpu_seconds": round(cpu_s, 2),
        "photos_per_s": summary["photos"] / seconds,
        # What one free core would do: photos per CPU second (the machine is shared).
        "photos_per_cpu_s": summary["photos"] / cpu_s if cpu_s else None,
    }


def cross_validate_rules(
    args: Any, seg_paths: list[Path], by_key: dict[str, Sample], split: Any, by_part: Any
) -> int:
    """Out-of-fold (leave one source photo out) scores of each photo rule per segment model."""
    import resource

    import torch

    from damagemap.classify.segment import (
        cross_validate,
        nadir_item,
        predict_items,
        render_item,
    )

    rules = args.photo_rules.split(",")
    results: dict[str, Any] = {"settings": vars(args) | {"data": str(args.data)}, "models": {}}
    for sp in seg_paths:
        model, meta = load_model(resolve_model_path(str(sp)))
        for part, tta in [(p, t) for p in args.splits.split(",") for t in ttas(args, meta)]:
            items = [nadir_item(by_key[k], meta.input_size) for k in split[part]]
            items += [
                render_item(r, by_key[r.source], meta.input_size)
                for r in by_part[part]
                if r.index < args.views
            ]
            cpu0 = resource.getrusage(resource.RUSAGE_SELF)
            t0 = time.perf_counter()
            with torch.no_grad():
                preds = predict_items(model, items, tta=tta)
            n_obl = sum(it.oblique for it in items)
            print(
                f"\n== {sp.name} tta {tta} on {part}: {len(items) - n_obl} photos + {n_obl} renders "
                f"({sum(it.label for it in items)} flooded items), leave one source photo out; "
                f"load average {os.getloadavg()[0]:.1f}"
            )
            print(
                f"{'rule':<8} {'set':<8} {'photo prec':>10} {'rec':>6} (tp/fp/fn) | "
                f"{'px prec':>7} {'px rec':>6} {'IoU':>6}"
            )
            rows = {}
            for rule in rules:
                cv = cross_validate(items, preds, rule)
                rows[rule] = cv
                for k in ("nadir", "oblique", "all"):
                    r = cv[k]
                    print(
                        f"{rule:<8} {k:<8} {pct(r['photo_precision']):>10} "
                        f"{pct(r['photo_recall']):>6} ({r['tp']}/{r['fp']}/{r['fn']}) | "
                        f"{pct(r['pixel_precision']):>7} {pct(r['pixel_recall']):>6} "
                        f"{pct(r['pixel_iou']):>6}"
                    )
                mean_iou = ((cv["nadir"]["pixel_iou"] or 0) + (cv["oblique"]["pixel_iou"] or 0)) / 2
                cv["mean_iou_nadir_oblique"] = mean_iou
                print(f"{rule:<8} mean of nadir and oblique IoU: {pct(mean_iou)}")
                sys.stdout.flush()
            cpu1 = resource.getrusage(resource.RUSAGE_SELF)
            cpu = cpu1.ru_utime - cpu0.ru_utime + cpu1.ru_stime - cpu0.ru_stime
            print(f"({time.perf_counter() - t0:.0f} s wall, {cpu:.0f} CPU s)")
            results["models"][f"{sp} {part} tta={tta}"] = rows
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=str))
        print(f"\nwritten: {args.json}")
    return 0


def ttas(args: Any, meta: Any) -> list[str]:
    """The ``--segment-tta`` modes to score (default: the model file's own)."""
    return args.segment_tta.split(",") if args.segment_tta else [meta.tta]


def print_bootstrap(rows: dict[str, dict[str, Any]], reference: str) -> dict[str, Any]:
    """Each method's IoU interval and, against ``reference``, the interval of the
    difference: how far a set of this size can tell two methods apart."""
    if not rows:
        return {}
    ref = rows.get(reference)
    out = {}
    versus = f"difference vs {reference}" if ref is not None else f"no {reference} row to compare"
    print(f"  bootstrap over source photos (2000 draws; {versus}):")
    for label, r in rows.items():
        other = ref["per_photo"] if ref is not None and label != reference else None
        b = bootstrap_iou(r["per_photo"], other)
        out[label] = b
        lo, hi = b["iou_interval"]
        line = f"    {label:<32} IoU {pct(r['pixel_iou'])} % [{100 * lo:.1f}, {100 * hi:.1f}]"
        if other is not None:
            dlo, dhi = b["diff_points_interval"]
            line += (
                f"; minus {reference}: [{dlo:+.1f}, {dhi:+.1f}] points, higher in "
                f"{100 * b['higher_share']:.0f} % of draws"
            )
        print(line)
    return out


def pct(v: float | None) -> str:
    return "    -" if v is None else f"{100 * v:5.1f}"


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--cam-model", default=str(models_dir() / DEFAULT_MODELS["cam"]))
    ap.add_argument(
        "--segment-model",
        action="append",
        help="segment model file(s); default: the shipped segment model when present",
    )
    ap.add_argument("--splits", default="val,test")
    ap.add_argument("--views", type=int, default=2, help="oblique views per photo scored")
    ap.add_argument("--render-cache", type=Path, default=Path("/tmp/damagemap-renders"))
    ap.add_argument("--render-views", type=int, default=6, help="views in the cached render set")
    ap.add_argument("--long-side", type=int, default=448, help="CAM inference size")
    ap.add_argument(
        "--segment-long-side",
        type=int,
        help="segment inference size (default: the model's own, as detect does)",
    )
    ap.add_argument(
        "--segment-tta",
        help="comma-separated test-time augmentations of the segment model(s) to score "
        "(none, flip, flip+scale; default: the model file's own, as detect does)",
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-speed", action="store_true", help="skip the detect-stage timing")
    ap.add_argument("--variants", default="all", help="comma-separated CAM variant names or all")
    ap.add_argument(
        "--combined",
        action="store_true",
        help="also score the combined methods: segment pixels gated by the CAM classifier "
        "(CAM gate) or by either model (CAM or segment gate)",
    )
    ap.add_argument(
        "--photo-rules",
        help="comma-separated segment photo rules to cross-validate instead (leave one source "
        "photo out, on the split's photos + --views renders at the model's size)",
    )
    ap.add_argument("--json", type=Path)
    ap.add_argument(
        "--compare-to",
        default="CAM s32",
        help="the method the bootstrap intervals of the IoU differences are taken against",
    )
    args = ap.parse_args()
    if not (args.data / "labels.csv").is_file():
        print(f"FloodNet not found at {args.data}: nothing to measure")
        return 0
    import torch

    torch.set_num_threads(args.threads)
    ds = load_floodnet(args.data)
    by_key = {s.key: s for s in ds.samples}
    labels = {s.key: s.label for s in ds.samples}
    cam_path = resolve_model_path(args.cam_model)
    split = json.loads(split_path(cam_path).read_text())
    seg_paths = [Path(p) for p in (args.segment_model or [])]
    shipped_seg = models_dir() / DEFAULT_MODELS["segment"]
    if not seg_paths and shipped_seg.is_file():
        seg_paths = [shipped_seg]
    for sp in seg_paths:
        other = json.loads(split_path(resolve_model_path(str(sp))).read_text())
        for part in ("val", "test"):
            if sorted(other[part]) != sorted(split[part]):
                print(f"warning: {sp.name} has another {part} split than {cam_path.name}")

    default = DetectSettings()
    available, missing = [], []
    wanted = None if args.variants == "all" else set(args.variants.split(","))
    for name, over in CAM_VARIANTS:
        if wanted is not None and name not in wanted:
            continue
        if all(hasattr(default, k) for k in over):
            try:
                DetectSettings(**over)
                available.append((name, over))
                continue
            except Exception as exc:  # noqa: BLE001 - a variant this build refuses
                missing.append(f"{name} ({exc})")
        else:
            missing.append(
                f"{name} (no detect.{', detect.'.join(k for k in over if not hasattr(default, k))})"
            )
    cam_model, cam_meta = load_model(cam_path)
    methods: list[tuple[str, Any, float]] = [
        (name, cam_runner(cam_model, cam_meta, over), cam_meta.threshold)
        for name, over in available
    ]
    seg_runs: list[tuple[str, Path, str]] = []  # (label, model, tta) of the detect timing
    for sp in seg_paths:
        m, meta = load_model(resolve_model_path(str(sp)))
        for tta in ttas(args, meta):
            label = "segment" if len(seg_paths) == 1 else f"segment {sp.parent.name}/{sp.stem}"
            label += f" tta {tta}" if args.segment_tta else ""
            run = segment_runner(m, meta, args.segment_long_side, tta=tta)
            methods.append((label, run, meta.threshold))
            seg_runs.append((label, sp, tta))
            if args.combined:
                for rule, what in (("cam", "CAM gate"), ("either", "CAM or seg gate")):
                    gate = (cam_model, cam_meta, rule)
                    run = segment_runner(m, meta, args.segment_long_side, gate, tta)
                    methods.append((f"{label} {what}", run, 0.5))

    rs = RenderSettings(views_per_photo=args.render_views, seed=0)
    renders = render_set(ds.samples, args.render_cache, rs)
    by_part = split_renders(renders, {k: split[k] for k in ("train", "val", "test")})
    if args.photo_rules:
        return cross_validate_rules(args, seg_paths, by_key, split, by_part)
    load = os.getloadavg()[0]
    print(
        f"damage_pixels: CAM model {cam_path.name}, segment {[p.name for p in seg_paths]}, "
        f"long side {args.long_side}, {args.threads} thread(s), load average {load:.1f} "
        f"on {os.cpu_count()} cores"
    )
    print(f"CAM variants available: {', '.join(n for n, _ in available) or 'none'}")
    if missing:
        print(f"CAM variants not available in this build: {'; '.join(missing)}")
    results: dict[str, Any] = {
        "settings": vars(args) | {"data": str(args.data), "render_cache": str(args.render_cache)},
        "available_variants": [n for n, _ in available],
        "missing_variants": missing,
        "load_average": load,
        "sets": {},
    }
    failed: dict[str, str] = {}
    results["failed_variants"] = failed
    for part in args.splits.split(","):
        nadir = load_photos([by_key[k] for k in split[part]], args.long_side)
        views = [r for r in by_part[part] if r.index < args.views]
        obl = load_renders(views, labels, args.long_side)
        for domain, photos in (("nadir", nadir), ("oblique", obl)):
            base = baseline(photos)
            name = f"{part} {domain}"
            print(
                f"\n== {name}: {base['photos']} photos ({base['flooded']} flooded); marking every "
                f"flooded photo whole: pixel precision {pct(base['whole_photo_precision'])} %, recall 100 %"
            )
            print(
                f"{'method':<34} {'acc':>6} {'prec':>6} {'rec':>6} | {'px prec':>7} {'px rec':>6} "
                f"{'IoU':>6} | {'whole if flooded':>16} | {'photos/s':>8}"
            )
            rows = {}
            for label, run, thr in methods:
                if label in failed:
                    continue
                try:
                    r = score(run, photos, thr)
                except Exception as exc:  # noqa: BLE001 - e.g. the CRF package is not installed
                    failed[label] = f"{type(exc).__name__}: {exc}"
                    print(f"{label:<34} not available: {failed[label]}")
                    continue
                rows[label] = r
                c = r["photos"]
                print(
                    f"{label:<34} {pct(c['accuracy']):>6} {pct(c['precision']):>6} {pct(c['recall']):>6} | "
                    f"{pct(r['pixel_precision']):>7} {pct(r['pixel_recall']):>6} {pct(r['pixel_iou']):>6} | "
                    f"{pct(r['whole_photo_gated_precision']):>16} | {r['photos_per_s'] or 0:8.2f}"
                )
                sys.stdout.flush()
            results["sets"][name] = {"baseline": base, "methods": rows}
            results["sets"][name]["bootstrap"] = print_bootstrap(rows, args.compare_to)
    speed_samples = [by_key[k] for k in split["test"]]
    print(
        f"\ndetect stage end to end (default settings, {len(speed_samples)} FloodNet test photos, writes masks + overlays):"
    )
    results["detect_speed"] = {}
    for label, path, tta in [("cam (default settings)", cam_path, None)] + [
        (lab, p, t) for lab, p, t in seg_runs
    ]:
        if args.no_speed:
            break
        sp = detect_speed(resolve_model_path(str(path)), speed_samples, args.threads, tta)
        results["detect_speed"][label] = sp
        print(
            f"  {label:<40} {sp['photos_per_s']:.2f} photos/s ({sp['seconds']} s wall, "
            f"{sp['cpu_seconds']} CPU s: {sp['photos_per_cpu_s'] or 0:.2f} photos per CPU s)"
        )
    print(f"load average now {os.getloadavg()[0]:.1f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=1, default=str))
        print(f"\nwritten: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
