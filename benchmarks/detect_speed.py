"""Speed and correctness of ``detect``'s inference variants on real FloodNet photos.

For both methods (the CAM classifier ``floodnet_efficientnet_lite0`` and the segmenter
``floodnet_segment_lite0``, or ``--cam-model`` / ``--segment-model``) at their default
inference sizes, on every photo of the model's saved test split (``NAME.split.json``), side
by side in one run:

- ``fp32 no_grad``: the network as ``detect`` ran it before (``torch.no_grad``, fp32, NCHW),
  the reference every other variant is compared with;
- ``fp32 inference_mode``, ``fp32 channels_last``, ``bf16 autocast``, ``bf16 channels_last``
  (``detect.precision`` / ``detect.channels_last``, through ``damagemap.detect``'s own
  ``inference_context`` / ``prepare_for_inference`` / ``inference_batch``);
- ``onnxruntime fp32`` when ``onnxruntime`` and ``onnx`` import (the network exported with
  ``torch.onnx.export``; the CAM and probabilities then computed by the same damagemap code).

Per variant: photos/s of the network forward (batches of ``detect.batch_size``, photos decoded
beforehand; for CAM this includes the CAM arithmetic of ``cam_score_maps``), the median of
``--repeats`` runs, and its CPU seconds; the ratio to the reference; the IoU of each photo's
traced mask (the polygons ``detect`` traces and rasterises into ``masks/``, CAM >= 0 or pixel
probability >= the model's pixel threshold, traced on every photo whatever its decision)
against the reference's (min and median; two empty masks count 1.0); the largest absolute
difference of the photo probability; and how many photo decisions (probability >= the
model's threshold) differ. The photos/s per CPU second and its ratio are printed too: on a
loaded machine they are the stable figure. A variant is *correct* when every photo's mask
keeps IoU >= 0.98, no decision flips and the probabilities stay within ``PROB_TOLERANCE``;
the fastest correct one (by CPU time) is printed per method. ``--e2e`` adds ``damagemap detect`` end to end (ingest once, then
the stage per setting: decode, network, tracing, masks and overlays written), photos/s
median of ``--repeats``.

Everything runs on one thread (``torch.set_num_threads(1)``, ORT ``intra_op_num_threads=1``).
The machine's load average is printed before and after: on a shared machine, wall times are
noisy, CPU seconds less so.

Usage::

    nice -n 10 .venv/bin/python benchmarks/detect_speed.py [--repeats 3] [--e2e] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from damagemap import cam as camlib  # noqa: E402
from damagemap.classify.modelfile import load_model  # noqa: E402
from damagemap.classify.segmenter import photo_probability  # noqa: E402
from damagemap.classify.train import load_rgb, split_path  # noqa: E402
from damagemap.config import DetectSettings  # noqa: E402
from damagemap.detect import (  # noqa: E402
    OnnxNetwork,
    inference_batch,
    inference_context,
    native_bf16_cpu,
    onnxruntime_available,
    prepare_for_inference,
    resolve_model_path,
)

DATA = ROOT.parent / "shared" / "data" / "floodnet"


#: Largest photo-probability difference from fp32 a correct variant may show.
PROB_TOLERANCE = 1e-4


@dataclass
class Variant:
    name: str
    #: "no_grad" (the old path), "torch" (detect's inference_context) or "onnxruntime".
    runner: str
    precision: str = "fp32"
    channels_last: bool = False


VARIANTS = [
    Variant("fp32 no_grad (before)", "no_grad"),
    Variant("fp32 inference_mode", "torch"),
    Variant("fp32 channels_last", "torch", channels_last=True),
    Variant("bf16 autocast", "torch", precision="bf16"),
    Variant("bf16 channels_last", "torch", precision="bf16", channels_last=True),
    Variant("onnxruntime fp32", "onnxruntime"),
]


@dataclass
class Output:
    """One photo's result: probability and traced full-resolution mask (bool)."""

    probability: float
    mask: np.ndarray


def _cpu_s() -> float:
    return time.process_time()


def _traced(score: np.ndarray, w: int, h: int, threshold: float, s: DetectSettings) -> np.ndarray:
    _, mask = camlib.cam_polygons(
        score, w, h, threshold, s.min_polygon_area_fraction, s.simplify_tolerance_px
    )
    return mask > 0


def run_variant(
    variant: Variant,
    model_path: Path,
    method: str,
    batches: list[tuple[Any, list[tuple[int, int]]]],
    settings: DetectSettings,
    repeats: int,
    tmp: Path,
) -> dict[str, Any]:
    """Times the forward passes of every batch ``repeats`` times; returns the timings and
    the outputs of the first pass."""
    import torch

    device = torch.device("cpu")
    model, meta = load_model(model_path, device)
    pixel_threshold = (
        meta.pixel_threshold if settings.pixel_threshold is None else settings.pixel_threshold
    )
    net: Any = model
    if variant.runner == "onnxruntime":
        net = OnnxNetwork(model, method, 1)  # what detect.runtime = onnxruntime runs
    else:
        prepare_for_inference(model, variant.channels_last)

    def forward(x: Any) -> list[tuple[float, np.ndarray]]:
        """(probability, score map to threshold) per photo of a batch."""
        xb = x.contiguous(memory_format=torch.channels_last) if variant.channels_last else x
        if method == "segment":
            probs, heads = net.predict(xb)
            probs_np = probs.float().cpu().numpy()
            return [
                (
                    photo_probability(
                        probs_np[i], float(heads[i]), meta.photo_score, meta.photo_quantile
                    ),
                    probs_np[i] - np.float32(pixel_threshold),
                )
                for i in range(len(probs_np))
            ]
        scores = camlib.cam_score_maps(net, xb, settings, meta.positive_index)
        return [(s.probability, s.score_map) for s in scores]

    def context() -> Any:
        if variant.runner == "no_grad":
            return torch.no_grad()
        if variant.runner == "torch":
            return inference_context(variant.precision, device)
        return inference_context("fp32", device)  # onnxruntime: as detect runs it

    walls, cpus = [], []
    first: list[tuple[float, np.ndarray]] = []
    # One warm-up pass (oneDNN primitive creation, ORT graph optimisation) not timed.
    with context():
        forward(batches[0][0])
    for r in range(repeats):
        w0, c0 = time.perf_counter(), _cpu_s()
        results = []
        with context():
            for x, _sizes in batches:
                results.extend(forward(x))
        walls.append(time.perf_counter() - w0)
        cpus.append(_cpu_s() - c0)
        if r == 0:
            first = results
    sizes = [s for _, ss in batches for s in ss]
    threshold = 0.0 if method == "segment" else settings.cam_threshold
    outputs = [
        Output(p, _traced(score, w, h, threshold, settings))
        for (p, score), (w, h) in zip(first, sizes, strict=True)
    ]
    n = len(outputs)
    wall = statistics.median(walls)
    return {
        "variant": variant.name,
        "photos": n,
        "wall_s": round(wall, 3),
        "cpu_s": round(statistics.median(cpus), 3),
        "photos_per_s": round(n / wall, 3),
        "photos_per_cpu_s": round(n / max(statistics.median(cpus), 1e-9), 3),
        "outputs": outputs,
        "threshold": meta.threshold if settings.threshold is None else settings.threshold,
    }


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = int(np.logical_or(a, b).sum())
    return 1.0 if union == 0 else int(np.logical_and(a, b).sum()) / union


def compare(ref: dict[str, Any], row: dict[str, Any]) -> dict[str, Any]:
    t = ref["threshold"]
    pairs = list(zip(ref["outputs"], row["outputs"], strict=True))
    ious = [iou(a.mask, b.mask) for a, b in pairs]
    # What detect writes to masks/: the traced mask of a photo judged damage, else empty.
    gated = [
        iou(
            a.mask if a.probability >= t else np.zeros_like(a.mask),
            b.mask if b.probability >= t else np.zeros_like(b.mask),
        )
        for a, b in pairs
        if a.probability >= t or b.probability >= t
    ]
    diffs = [abs(a.probability - b.probability) for a, b in pairs]
    flips = sum((a.probability >= t) != (b.probability >= t) for a, b in pairs)
    return {
        "ratio": round(row["photos_per_s"] / ref["photos_per_s"], 3),
        "cpu_ratio": round(row["photos_per_cpu_s"] / ref["photos_per_cpu_s"], 3),
        "iou_min": round(min(ious), 4),
        "iou_median": round(statistics.median(ious), 4),
        # Over the photos either run judges damage (the others' masks are empty in both).
        "damage_photos": len(gated),
        "iou_min_damage": round(min(gated), 4) if gated else None,
        "prob_max_abs_diff": float(f"{max(diffs):.3g}"),
        "decision_flips": int(flips),
    }


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.4f}"


def end_to_end(
    images: Path, paths: list[Path], method: str, repeats: int, tmp: Path
) -> list[dict[str, Any]]:
    """``detect`` as the stage runs it, per (precision, channels_last), photos/s."""
    from damagemap.config import IngestSettings
    from damagemap.detect import detect, onnxruntime_available
    from damagemap.errors import InputError
    from damagemap.ingest import ingest
    from damagemap.workdir import WorkDir

    work = WorkDir(tmp / f"e2e-{method}")
    # FloodNet photos carry no GPS: ingest lists them (and refuses the run), detect needs none.
    with contextlib.suppress(InputError):
        ingest(images, work, IngestSettings())
    rows = []
    setups = [("torch", "fp32", False), ("torch", "fp32", True), ("torch", "bf16", True)]
    if onnxruntime_available():
        setups.append(("onnxruntime", "fp32", False))
    for runtime, precision, cl in setups:
        s = DetectSettings(
            method=method, runtime=runtime, precision=precision, channels_last=cl, num_threads=1
        )
        walls, cpus = [], []
        for _ in range(repeats):
            w0, c0 = time.perf_counter(), _cpu_s()
            detect(work, images, s)
            walls.append(time.perf_counter() - w0)
            cpus.append(_cpu_s() - c0)
        wall = statistics.median(walls)
        rows.append(
            {
                "runtime": runtime,
                "precision": precision,
                "channels_last": cl,
                "wall_s": round(wall, 3),
                "cpu_s": round(statistics.median(cpus), 3),
                "photos_per_s": round(len(paths) / wall, 3),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--cam-model", default="default")
    ap.add_argument("--segment-model", default="default")
    ap.add_argument("--methods", default="cam,segment")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--limit", type=int, default=0, help="first N test photos only (0 = all)")
    ap.add_argument("--e2e", action="store_true", help="also time damagemap detect end to end")
    ap.add_argument("--no-onnx", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if not (args.data / "images").is_dir():
        print(f"FloodNet not found at {args.data}: nothing to measure")
        return 0
    import torch

    torch.set_num_threads(1)
    load0 = os.getloadavg()
    have_ort = onnxruntime_available() and not args.no_onnx
    print(
        f"torch {torch.__version__}, 1 thread, native bf16 CPU: {native_bf16_cpu()}, "
        f"onnxruntime: {'yes' if have_ort else 'not installed'}; "
        f"load average {load0[0]:.2f} {load0[1]:.2f} {load0[2]:.2f}"
    )
    settings = DetectSettings()
    report: dict[str, Any] = {"load_average_start": load0, "methods": {}}
    with tempfile.TemporaryDirectory(prefix="detect-speed-") as tmpdir:
        tmp = Path(tmpdir)
        for method in [m for m in args.methods.split(",") if m]:
            model_path = resolve_model_path(
                args.cam_model if method == "cam" else args.segment_model, method
            )
            _, meta = load_model(model_path)
            split = json.loads(split_path(model_path).read_text())
            ids = split["test"][: args.limit or None]
            paths = [args.data / "images" / f"{k}.jpg" for k in ids]
            paths = [p for p in paths if p.is_file()]
            long_side = (
                (settings.segment_long_side or meta.input_size)
                if method == "segment"
                else settings.long_side
            )
            batches: list[tuple[Any, list[tuple[int, int]]]] = []
            from PIL import Image

            # Batches of one inference size, as detect makes them (a few photos differ).
            groups: dict[tuple[int, ...], list[tuple[Any, tuple[int, int]]]] = {}
            for p in paths:
                img = load_rgb(p, long_side)
                with Image.open(p) as im:
                    groups.setdefault(tuple(img.shape), []).append((img, (im.width, im.height)))
            for members in groups.values():
                for start in range(0, len(members), settings.batch_size):
                    chunk = members[start : start + settings.batch_size]
                    x = inference_batch([c[0] for c in chunk], torch.device("cpu"), False)
                    batches.append((x, [c[1] for c in chunk]))
            print(
                f"\n{method}: {model_path.name}, FloodNet test split {len(paths)} photos, "
                f"long side {long_side}, batch {settings.batch_size}, median of {args.repeats}"
            )
            rows = []
            for v in VARIANTS:
                if v.runner == "onnxruntime" and not have_ort:
                    continue
                try:
                    rows.append(
                        run_variant(v, model_path, method, batches, settings, args.repeats, tmp)
                    )
                except Exception as exc:  # an export that fails is a result, not a crash
                    print(f"  {v.name}: failed: {type(exc).__name__}: {str(exc)[:200]}")
            ref = rows[0]
            header = (
                f"  {'variant':<24} {'photos/s':>9} {'x fp32':>7} {'wall s':>7} {'cpu s':>7} "
                f"{'x fp32 cpu':>10} "
                f"{'IoU min':>8} {'IoU med':>8} {'dmg IoU':>8} {'|dp| max':>9} {'flips':>5}"
            )
            print(header)
            print(
                "  (IoU min/med: traced masks of every photo; dmg IoU: min over the photos "
                "judged damage, the masks detect writes; flips: photo decisions that differ)"
            )
            table = []
            for row in rows:
                c = compare(ref, row)
                print(
                    f"  {row['variant']:<24} {row['photos_per_s']:>9.2f} {c['ratio']:>7.2f} "
                    f"{row['wall_s']:>7.2f} {row['cpu_s']:>7.2f} {c['cpu_ratio']:>10.2f} "
                    f"{c['iou_min']:>8.4f} "
                    f"{c['iou_median']:>8.4f} {_fmt(c['iou_min_damage']):>8} "
                    f"{c['prob_max_abs_diff']:>9.2g} "
                    f"{c['decision_flips']:>5d}"
                )
                table.append({k: v for k, v in row.items() if k != "outputs"} | c)
            # Correct: every photo's traced mask within IoU 0.98 of fp32, no decision flipped,
            # probabilities within PROB_TOLERANCE. Fastest by CPU time (wall is load noise).
            correct = [
                r
                for r in table
                if r["iou_min"] >= 0.98
                and r["decision_flips"] == 0
                and r["prob_max_abs_diff"] <= PROB_TOLERANCE
            ]
            best = max(correct, key=lambda r: r["photos_per_cpu_s"])
            print(
                f"  correct (IoU >= 0.98 on every photo, no flip, |dp| <= {PROB_TOLERANCE:g}): "
                f"{', '.join(r['variant'] for r in correct)}; fastest: {best['variant']}"
            )
            entry: dict[str, Any] = {
                "model": model_path.name,
                "forward": table,
                "fastest_correct": best["variant"],
            }
            if args.e2e:
                images = tmp / f"photos-{method}"
                images.mkdir()
                for p in paths:
                    (images / p.name).symlink_to(p)
                e2e = end_to_end(images, paths, method, args.repeats, tmp)
                base = e2e[0]["photos_per_s"]
                print(f"  damagemap detect end to end ({len(paths)} photos, 1 thread):")
                for r in e2e:
                    print(
                        f"    {r['runtime']:<11} {r['precision']} channels_last "
                        f"{str(r['channels_last']):<5}"
                        f" {r['photos_per_s']:>7.2f} photos/s ({r['photos_per_s'] / base:.2f}x)"
                        f"  wall {r['wall_s']:.2f} s  cpu {r['cpu_s']:.2f} s"
                    )
                entry["end_to_end"] = e2e
            report["methods"][method] = entry
    load1 = os.getloadavg()
    report["load_average_end"] = load1
    print(f"\nload average at the end {load1[0]:.2f} {load1[1]:.2f} {load1[2]:.2f}")
    if args.json:
        args.json.write_text(json.dumps(report, indent=1), encoding="utf-8")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
