"""Is the demo's fine-tuning reproducible? Train it again and compare with a demo's model.

    .venv/bin/python benchmarks/demo_train_reproducible.py DEMO_OUT [--out DIR]

``DEMO_OUT`` is a finished ``damagemap demo --out DEMO_OUT``. Trains the demo's classifier
again (same settings, ``damagemap.demo._train``) on DEMO_OUT's training flight into
``--out`` (default ``DEMO_OUT-repro``), then prints whether the weights are bitwise equal
(and the largest difference), and the survey photos' flood probabilities (448 px, the
detect stage's size) of both models with 1 and 2 torch threads against model A / 1 thread.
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
    args = ap.parse_args()
    src = args.demo_out
    dst = args.out or src.with_name(src.name + "-repro")
    dst.mkdir(parents=True, exist_ok=True)
    link = dst / "training-flight"
    if not link.exists():
        link.symlink_to((src / "training-flight").resolve())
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


if __name__ == "__main__":
    main()
