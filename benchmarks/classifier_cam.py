"""Classifier and CAM accuracy on real FloodNet photos (``../shared/data/floodnet``).

For a model trained with ``damagemap train --floodnet`` it scores, on the model's saved test
split (or ``--split val+test`` for more photos):

- photo classification: accuracy, precision, recall, F1, ROC AUC at the model's threshold;
- CAM pixels on the flooded photos with masks: the mask ``M_c >= 0`` (as ``detect`` traces
  it, at ``--long-side``) against the FloodNet flood/water classes 1, 3 and 5, as pooled
  (micro) and per-photo mean (macro) pixel precision/recall/IoU, beside the trivial baseline
  of marking the whole photo (precision = water share, recall = 1); "gated" counts a photo's
  pixels only when its probability passes the threshold, which is what ``detect`` writes.

Usage::

    .venv/bin/python benchmarks/classifier_cam.py [--model default] [--split test] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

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
    ap.add_argument("--split", choices=["test", "val", "val+test"], default="test")
    ap.add_argument("--long-side", type=int, default=448)
    ap.add_argument("--cam-threshold", type=float, default=0.0)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if not (args.data / "labels.csv").is_file():
        print(f"FloodNet not found at {args.data}: nothing to measure")
        return 0
    import torch

    torch.set_num_threads(choose_threads())
    model_path = resolve_model_path(args.model)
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


if __name__ == "__main__":
    raise SystemExit(main())
