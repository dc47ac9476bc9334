"""Is the demo's fine-tuning reproducible? Train it again and compare with a demo's model.

    .venv/bin/python benchmarks/demo_train_reproducible.py DEMO_OUT [--out DIR] [--segment]

``DEMO_OUT`` is a finished ``damagemap demo --out DEMO_OUT``. Trains the demo's classifier
again (same settings, ``damagemap.demo._train``) on DEMO_OUT's training flight into
``--out`` (default ``DEMO_OUT-repro``), then prints whether the weights are bitwise equal
(and the largest difference), and the survey photos' flood probabilities (448 px, the
detect stage's size) of both models with 1 and 2 torch threads against model A / 1 thread.
``--segment`` trains the demo's segmenter again instead (``damagemap.demo._train_segment``,
both training flights) and compares its weights and the pixel threshold the demo's rule
picks for it on DEMO_OUT's calibration flight.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def main() -> None:
    import torch
    from safetensors.torch import load_file

    from damagemap import demo
    from damagemap.classify.modelfile import load_model
    from damagemap.classify.train import load_rgb

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("demo_out", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--segment", action="store_true", help="check the segmenter instead")
    args = ap.parse_args()
    src = args.demo_out
    dst = args.out or src.with_name(src.name + "-repro")
    dst.mkdir(parents=True, exist_ok=True)
    for flight in ("training-flight", "training-flight-2", "calibration-flight"):
        link = dst / flight
        if not link.exists() and (src / flight).exists():
            link.symlink_to((src / flight).resolve())
    if args.segment:
        segment(src, dst)
        return
    a_path = demo.DemoLayout(src).model
    layout = demo.DemoLayout(dst)
    t = time.perf_counter()
    result = demo._train(layout, demo.DEMO_TRAIN_CAP_S, 10, "imagenet")
    print(
        f"training B: {time.perf_counter() - t:.1f} s, {result['epochs_run']} epochs, "
        f"stopped by {result['stopped_by']}, cached {result['cached']}"
    )
    wa, wb = load_file(str(a_path)), load_file(str(layout.model))
    same = wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    diff = max(float((wa[k].float() - wb[k].float()).abs().max()) for k in wa)
    print(f"weights bitwise equal: {same}, max |diff| {diff:g}")

    images = sorted((src / "survey-flight" / "images").glob("*.jpg"))
    x = torch.stack([load_rgb(p, 448) for p in images])
    probs: dict[tuple[str, int], torch.Tensor] = {}
    for name, path in (("A", a_path), ("B", layout.model)):
        model, meta = load_model(path, torch.device("cpu"))
        for threads in (1, 2):
            torch.set_num_threads(threads)
            with torch.no_grad():
                p = torch.cat(
                    [
                        torch.softmax(model(x[i : i + 4]).float(), 1)[:, meta.positive_index]
                        for i in range(0, len(x), 4)
                    ]
                )
            probs[(name, threads)] = p
            print(f"model {name}, {threads} thread(s): {int((p >= meta.threshold).sum())} damage")
    ref = probs[("A", 1)]
    for (name, threads), p in probs.items():
        print(
            f"model {name}, {threads} thread(s) vs A/1: bitwise equal {torch.equal(p, ref)}, "
            f"max |diff| {float((p - ref).abs().max()):g}"
        )


def segment(src: Path, dst: Path) -> None:
    """Train the demo's segmenter again into ``dst`` and compare it with ``src``'s."""
    import torch
    from safetensors.torch import load_file

    from damagemap import demo

    a, b = demo.DemoLayout(src), demo.DemoLayout(dst)
    t = time.perf_counter()
    cpu = time.process_time()
    result = demo._train_segment(b, demo.DEMO_TRAIN_CAP_S)
    print(
        f"segmenter B: {time.perf_counter() - t:.1f} s wall, {time.process_time() - cpu:.1f} s "
        f"CPU, {result['epochs_run']} epochs, stopped by {result['stopped_by']}, "
        f"cached {result['cached']}"
    )
    wa, wb = load_file(str(a.segment_model)), load_file(str(b.segment_model))
    same = wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    diff = max(float((wa[k].float() - wb[k].float()).abs().max()) for k in wa)
    print(f"segmenter weights bitwise equal: {same}, max |diff| {diff:g}")
    for name, layout in (("A", a), ("B", b)):
        choice = demo._calibrate_segmenter(layout)
        print(f"segmenter {name}: pixel threshold {choice['pixel_threshold']} {choice['scores']}")


if __name__ == "__main__":
    main()
