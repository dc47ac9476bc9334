"""Classifier and CAM accuracy on real FloodNet photos (``../shared/data/floodnet``).

For a model trained with ``damagemap train --floodnet`` it scores, on the model's saved test
split (or ``--split val+test`` for more photos):

- photo classification: accuracy, precision, recall, F1, ROC AUC at the model's threshold;
- CAM pixels on the flooded photos with masks: the mask ``M_c >= 0`` (as ``detect`` traces
  it, at ``--long-side``) against the FloodNet flood/water classes 1, 3 and 5, as pooled
  (micro) and per-photo mean (macro) pixel precision/recall/IoU, beside the trivial baseline
  of marking the whole photo (precision = water share, recall = 1); "gated" counts a photo's
  pixels only when its probability passes the threshold, which is what ``detect`` writes.

``--variants`` scores the finer CAM variants of ``detect.cam_*`` side by side: output stride
32 / 16 / 8 x averaging (single pass, horizontal flip, scales 0.75/1/1.25 + flip) x
refinement (none, SLIC superpixels, dense CRF when ``pydensecrf2`` is installed): photo
classification on every photo of the split (the probability moves with stride and
averaging), pixel precision/recall/IoU of the traced polygons (as ``detect`` rasterises them
into ``masks/``) on the flooded photos with masks, ungated and gated by the photo's
probability, the whole-photo baselines, and the time per photo (JPEG decode + network
passes + averaging/refinement + tracing, one thread). The network passes are run once per
stride and scale and shared by the variants that use them (their time is counted for each).
``--flooded-only`` skips the photos without flood masks (pixel metrics only), e.g. for the
train split, whose masks no model used (its image labels were).

Usage::

    .venv/bin/python benchmarks/classifier_cam.py [--model default] [--split test] [--json out.json]
    nice -n 5 .venv/bin/python benchmarks/classifier_cam.py --variants --split val [--json v.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from damagemap import cam as camlib  # noqa: E402
from damagemap.classify.datasets import FLOODNET_WATER_CLASSES, load_floodnet  # noqa: E402
from damagemap.classify.modelfile import load_model  # noqa: E402
from damagemap.classify.train import binary_metrics, choose_threads, load_rgb, split_path  # noqa: E402
from damagemap.detect import resolve_model_path  # noqa: E402

DATA = ROOT.parent / "shared" / "data" / "floodnet"


def pixel_scores(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    tp = float(np.logical_and(pred, truth).sum())
    p, t = float(pred.sum()), float(truth.sum())
    union = float(np.logical_or(pred, truth).sum())
    return {"tp": tp, "pred": p, "truth": t, "union": union}


def pixel_auc(score: np.ndarray, truth: np.ndarray) -> float:
    """ROC AUC of ``score`` for the ``truth`` pixels (Mann-Whitney, ties averaged); NaN when a
    photo has only one class."""
    from scipy.stats import rankdata

    y = np.asarray(truth, bool).ravel()
    npos = int(y.sum())
    nneg = y.size - npos
    if npos == 0 or nneg == 0:
        return float("nan")
    ranks = rankdata(np.asarray(score, np.float64).ravel())
    return float((ranks[y].sum() - npos * (npos + 1) / 2) / (npos * nneg))


def summarise(rows: list[dict[str, float]]) -> dict[str, float | None]:
    tp = sum(r["tp"] for r in rows)
    pred = sum(r["pred"] for r in rows)
    truth = sum(r["truth"] for r in rows)
    union = sum(r["union"] for r in rows)

    def mean(values: list[float]) -> float | None:
        return float(np.mean(values)) if values else None

    return {
        "photos": len(rows),
        "precision_micro": tp / pred if pred else None,
        "recall_micro": tp / truth if truth else None,
        "iou_micro": tp / union if union else None,
        "precision_macro": mean([r["tp"] / r["pred"] for r in rows if r["pred"]]),
        "recall_macro": mean([r["tp"] / r["truth"] for r in rows if r["truth"]]),
    }


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--model", default="default")
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--split", choices=["test", "val", "val+test", "train"], default="test")
    ap.add_argument("--long-side", type=int, default=448)
    ap.add_argument("--cam-threshold", type=float, default=0.0)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--variants", action="store_true", help="score the detect.cam_* variants")
    ap.add_argument("--strides", default="32,16,8", help="--variants: output strides")
    ap.add_argument(
        "--refine", default="none,superpixel,crf", help="--variants: refinements to score"
    )
    ap.add_argument(
        "--flooded-only", action="store_true", help="--variants: only flooded photos with masks"
    )
    args = ap.parse_args()
    if not (args.data / "labels.csv").is_file():
        print(f"FloodNet not found at {args.data}: nothing to measure")
        return 0
    import torch

    torch.set_num_threads(choose_threads())
    model_path = resolve_model_path(args.model, "cam")  # "default": the shipped CAM model
    model, meta = load_model(model_path)
    w_cam, b_cam = camlib.cam_weights(
        model.head.weight.detach().numpy(), model.head.bias.detach().numpy(), meta.positive_index
    )
    split = json.loads(split_path(model_path).read_text())
    keys = (
        set(split["val"]) | set(split["test"])
        if args.split == "val+test"
        else set(split[args.split])
    )
    ds = load_floodnet(args.data)
    samples = [s for s in ds.samples if s.key in keys]
    if args.variants:
        return run_variants(args, model, meta, model_path, samples)
    started = time.perf_counter()
    probs, cam_rows, gated_rows, base_rows, base_gated_rows = [], [], [], [], []
    for s in samples:
        img = load_rgb(s.path, args.long_side)
        with torch.no_grad():
            logits, feats = model.forward_with_features(img[None])
        prob = float(torch.softmax(logits, 1)[0, meta.positive_index])
        probs.append(prob)
        if not (s.label == 1 and s.mask is not None):
            continue
        truth = np.isin(np.asarray(Image.open(s.mask)), FLOODNET_WATER_CLASSES)
        h, w = truth.shape
        cam = camlib.class_activation_map(feats[0].numpy(), w_cam)
        pred = camlib.cam_mask(cam, w, h, args.cam_threshold).astype(bool)
        cam_rows.append(pixel_scores(pred, truth))
        gated_rows.append(
            pixel_scores(pred if prob >= meta.threshold else np.zeros_like(pred), truth)
        )
        base_rows.append(pixel_scores(np.ones_like(truth), truth))
        # The paper's "footprint" estimate: the whole photo when it is classified flooded.
        whole = np.ones_like(truth) if prob >= meta.threshold else np.zeros_like(truth)
        base_gated_rows.append(pixel_scores(whole, truth))
    seconds = time.perf_counter() - started
    cls = binary_metrics([s.label for s in samples], probs, meta.threshold)
    result = {
        "model": model_path.name,
        "split": args.split,
        "long_side": args.long_side,
        "classification": cls,
        "cam_pixels": summarise(cam_rows),
        "cam_pixels_gated": summarise(gated_rows),
        "whole_photo_baseline": summarise(base_rows),
        "whole_photo_gated": summarise(base_gated_rows),
        "seconds": round(seconds, 1),
    }

    def pct(v: float | None) -> str:
        return "   -" if v is None else f"{100 * v:4.0f}"

    print(
        f"model {model_path.name}, FloodNet {args.split} split: {len(samples)} photos ({cls['positives']} flooded), long side {args.long_side}"
    )
    print(
        f"classification: accuracy {pct(cls['accuracy'])}%  precision {pct(cls['precision'])}%  recall {pct(cls['recall'])}%  "
        f"F1 {pct(cls['f1'])}%  ROC AUC {cls['roc_auc'] if cls['roc_auc'] is None else round(cls['roc_auc'], 3)}"
    )
    print(f"pixels vs FloodNet water (classes 1, 3, 5) on {len(cam_rows)} flooded photos:")
    print(
        f"  {'':<22} {'precision':>9} {'recall':>7} {'IoU':>5}   (micro = pooled pixels; macro precision/recall = per-photo mean)"
    )
    for name, key in (
        (f"CAM mask (M >= {args.cam_threshold:g})", "cam_pixels"),
        ("detect output (gated)", "cam_pixels_gated"),
        ("whole photo baseline", "whole_photo_baseline"),
        ("whole photo (gated)", "whole_photo_gated"),
    ):
        r = result[key]
        print(
            f"  {name:<22} {pct(r['precision_micro']):>9} {pct(r['recall_micro']):>7} {pct(r['iou_micro']):>5}   macro {pct(r['precision_macro'])} / {pct(r['recall_macro'])}"
        )
    b, c = result["whole_photo_baseline"], result["cam_pixels"]
    if b["precision_micro"] and c["precision_micro"]:
        print(
            f"  CAM / baseline precision ratio: {c['precision_micro'] / b['precision_micro']:.2f}"
        )
    print(f"{seconds:.1f} s")
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    return 0


AVERAGING: dict[str, tuple[list[float], bool]] = {
    "single": ([1.0], False),
    "flip": ([1.0], True),
    "ms+flip": ([0.75, 1.0, 1.25], True),
}


def run_variants(
    args: argparse.Namespace, model: Any, meta: Any, model_path: Path, samples: list[Any]
) -> int:
    import importlib.util

    import torch

    from damagemap.config import DetectSettings

    settings = DetectSettings()
    strides = [int(v) for v in args.strides.split(",")]
    refines = [r for r in args.refine.split(",") if r]
    if "crf" in refines and importlib.util.find_spec("pydensecrf") is None:
        print("pydensecrf2 is not installed: crf left out (pip install pydensecrf2)")
        refines.remove("crf")
    if args.flooded_only:
        samples = [s for s in samples if s.label == 1 and s.mask is not None]
    names = [(st, av, rf) for st in strides for av in AVERAGING for rf in refines]
    probs: dict[tuple[int, str, str], list[float]] = {n: [] for n in names}
    rows: dict[tuple[int, str, str], list[dict[str, float]]] = {n: [] for n in names}
    gated: dict[tuple[int, str, str], list[dict[str, float]]] = {n: [] for n in names}
    whole_gated: dict[tuple[int, str, str], list[dict[str, float]]] = {n: [] for n in names}
    secs: dict[tuple[int, str, str], list[float]] = {n: [] for n in names}
    aucs: dict[tuple[int, str, str], list[float]] = {n: [] for n in names}
    base_rows: list[dict[str, float]] = []
    decode_s: list[float] = []
    started = time.perf_counter()
    for k, s in enumerate(samples):
        t0 = time.perf_counter()
        img = load_rgb(s.path, args.long_side)
        decode_s.append(time.perf_counter() - t0)
        rgb = np.ascontiguousarray(img.permute(1, 2, 0).numpy())
        has_truth = s.label == 1 and s.mask is not None
        truth = None
        if has_truth:
            truth = np.isin(np.asarray(Image.open(s.mask)), FLOODNET_WATER_CLASSES)
            base_rows.append(pixel_scores(np.ones_like(truth), truth))
        for st in strides:
            pairs: dict[float, tuple[float, list[Any]]] = {}
            for scale in (1.0, 0.75, 1.25):
                t0 = time.perf_counter()
                ps = camlib.cam_passes(model, img[None], st, [scale], True, meta.positive_index)
                pairs[scale] = (time.perf_counter() - t0, ps[0])
            for av, (scales, flip) in AVERAGING.items():
                passes = [p for sc in scales for p in pairs[sc][1] if flip or not p.flipped]
                net_s = sum(pairs[sc][0] for sc in scales) * (1.0 if flip else 0.5)
                for rf in refines:
                    n = (st, av, rf)
                    t0 = time.perf_counter()
                    score = camlib.combine_passes(
                        passes,
                        rgb,
                        rf,
                        meta.positive_index,
                        st,
                        settings.cam_superpixels,
                        settings.cam_threshold,
                    )
                    probs[n].append(score.probability)
                    if truth is None:
                        # Not traced: the time of a traced photo is used for all (below).
                        continue
                    h, w = truth.shape
                    _, mask = camlib.cam_polygons(
                        score.score_map,
                        w,
                        h,
                        settings.cam_threshold,
                        settings.min_polygon_area_fraction,
                        settings.simplify_tolerance_px,
                    )
                    secs[n].append(net_s + time.perf_counter() - t0)
                    pred = mask > 0
                    # Threshold-free: how well the score ranks flood over dry pixels.
                    full = camlib.upsample(score.score_map, w, h)
                    aucs[n].append(pixel_auc(full[::4, ::4], truth[::4, ::4]))
                    ok = score.probability >= meta.threshold
                    rows[n].append(pixel_scores(pred, truth))
                    gated[n].append(pixel_scores(pred if ok else np.zeros_like(pred), truth))
                    whole = np.full_like(truth, ok)
                    whole_gated[n].append(pixel_scores(whole, truth))
        print(f"  {k + 1}/{len(samples)} photos, {time.perf_counter() - started:.0f} s", end="\r")
    print()
    labels = [s.label for s in samples]
    decode = float(np.median(decode_s)) if decode_s else 0.0

    def pct(v: float | None) -> str:
        return "    -" if v is None else f"{100 * v:5.1f}"

    base = summarise(base_rows)
    print(
        f"model {model_path.name}, FloodNet {args.split} split: {len(samples)} photos "
        f"({sum(labels)} flooded, {len(base_rows)} with masks), long side {args.long_side}, "
        f"{torch.get_num_threads()} thread(s)"
    )
    print(
        f"whole photo baseline: pixel precision {pct(base['precision_micro'])} %, recall 100 %, "
        f"IoU {pct(base['iou_micro'])} %; median JPEG decode {decode:.3f} s"
    )
    head = (
        f"{'stride':>6} {'averaging':<8} {'refine':<10} | {'acc':>5} {'prec':>5} {'rec':>5} | "
        f"{'P':>5} {'R':>5} {'IoU':>5} | gated {'P':>5} {'R':>5} {'IoU':>5} | "
        f"whole|p {'P':>5} | {'AUC':>5} | {'s/photo':>7} {'photo/s':>7}"
    )
    print(
        "image classification | polygons vs masks (micro, flooded photos) | pixel ROC AUC of "
        "the score (per-photo mean) | time per photo"
    )
    print(head)
    print("-" * len(head))
    results = []
    for n in names:
        cls = binary_metrics(labels, probs[n], meta.threshold) if not args.flooded_only else {}
        r, g, wg = summarise(rows[n]), summarise(gated[n]), summarise(whole_gated[n])
        per_photo = decode + (float(np.median(secs[n])) if secs[n] else float("nan"))
        valid = [a for a in aucs[n] if np.isfinite(a)]
        auc = float(np.mean(valid)) if valid else None
        results.append(
            {
                "output_stride": n[0],
                "averaging": n[1],
                "scales": AVERAGING[n[1]][0],
                "flip": AVERAGING[n[1]][1],
                "refine": n[2],
                "classification": cls,
                "polygons": r,
                "polygons_gated": g,
                "whole_photo_gated": wg,
                "pixel_auc_macro": auc,
                "seconds_per_photo": per_photo,
            }
        )
        print(
            f"{n[0]:>6} {n[1]:<8} {n[2]:<10} | {pct(cls.get('accuracy'))} "
            f"{pct(cls.get('precision'))} {pct(cls.get('recall'))} | "
            f"{pct(r['precision_micro'])} {pct(r['recall_micro'])} {pct(r['iou_micro'])} | "
            f"      {pct(g['precision_micro'])} {pct(g['recall_micro'])} {pct(g['iou_micro'])} | "
            f"        {pct(wg['precision_micro'])} | {pct(auc)} | {per_photo:7.3f} {1 / per_photo:7.2f}"
        )
    seconds = time.perf_counter() - started
    print(f"{seconds:.0f} s in all")
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "model": model_path.name,
                    "split": args.split,
                    "long_side": args.long_side,
                    "photos": len(samples),
                    "flooded_with_masks": len(base_rows),
                    "whole_photo_baseline": base,
                    "decode_seconds": decode,
                    "variants": results,
                    "seconds": round(seconds, 1),
                },
                indent=1,
            )
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
