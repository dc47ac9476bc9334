"""Cross-scheme evaluation of classifiers (the paper's Table 3).

Each model is scored on the photos of its saved test split (``NAME.split.json``) against
every label scheme the dataset carries: rows = the scheme a model was trained with, columns =
the scheme it is tested against. Models trained with the same seed on the same LADI photos
share their test photos, because LADI splits are stratified by scheme A for every scheme.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from damagemap.classify.datasets import PhotoDataset, split_dataset
from damagemap.classify.modelfile import load_model
from damagemap.errors import InputError
from damagemap.progress import log


def _split_keys(
    model_path: Path, meta_training: dict[str, Any], dataset: PhotoDataset, split_name: str
) -> list[str]:
    from damagemap.classify.train import split_path

    if split_name == "all":
        return [s.key for s in dataset.samples]
    sp = split_path(model_path)
    if sp.is_file():
        split = json.loads(sp.read_text(encoding="utf-8"))
    else:
        settings = meta_training.get("settings", {})
        log.warning("%s not found: recomputing the split with seed %s", sp, settings.get("seed", 0))
        split = split_dataset(
            dataset.samples,
            int(settings.get("seed", 0)),
            float(settings.get("val_fraction", 0.1)),
            float(settings.get("test_fraction", 0.1)),
        )
    return list(split[split_name])


def evaluate_models(
    model_paths: list[Path], dataset: PhotoDataset, split_name: str = "test", device: str = "auto"
) -> dict[str, Any]:
    """``{"split", "schemes", "rows": [{"model", "train_scheme", "cells": {scheme: metrics}}]}``."""
    import torch

    from damagemap.classify.train import (
        PhotoCache,
        binary_metrics,
        choose_threads,
        predict_probabilities,
        resolve_device,
    )

    dev = resolve_device(device)
    torch.set_num_threads(choose_threads())
    by_key = {s.key: s for s in dataset.samples}
    schemes = sorted(dataset.samples[0].labels) if dataset.samples[0].labels else ["label"]
    rows = []
    for path in model_paths:
        model, meta = load_model(path, dev)
        keys = _split_keys(Path(path), meta.training, dataset, split_name)
        samples = [by_key[k] for k in keys if k in by_key]
        if len(samples) < len(keys):
            log.warning(
                "%s: %d of the %d %s photos are not in this dataset",
                path,
                len(keys) - len(samples),
                len(keys),
                split_name,
            )
        if not samples:
            raise InputError(f"{path}: none of its {split_name} photos are in the given dataset")
        cache = PhotoCache(meta.input_size)
        probs = predict_probabilities(model, samples, cache, dev, meta.positive_index)
        cells = {}
        for sch in schemes:
            truth = [s.labels[sch] if sch != "label" else s.label for s in samples]
            cells[sch] = binary_metrics(truth, probs, meta.threshold)
        train_scheme = meta.training.get("data", {}).get("scheme") or Path(path).stem
        rows.append({"model": str(path), "train_scheme": train_scheme, "cells": cells})
    return {"split": split_name, "schemes": schemes, "rows": rows}


def format_table(table: dict[str, Any]) -> str:
    """Plain-text table: one block per train scheme, one line per test scheme (as in Table 3)."""
    lines = [
        f"{'Train':<12} {'Test':<6} {'Accuracy':>9} {'Precision':>10} {'Recall':>7} {'F1':>6} {'ROC AUC':>8} {'n':>6}"
    ]

    def pct(v: Any) -> str:
        return "-" if v is None else f"{100 * v:.0f}"

    for row in table["rows"]:
        for i, sch in enumerate(table["schemes"]):
            m = row["cells"][sch]
            auc = "-" if m["roc_auc"] is None else f"{m['roc_auc']:.3f}"
            lines.append(
                f"{(row['train_scheme'] if i == 0 else ''):<12} {sch:<6} {pct(m['accuracy']):>9} {pct(m['precision']):>10} {pct(m['recall']):>7} {pct(m['f1']):>6} {auc:>8} {m['n']:>6}"
            )
    return "\n".join(lines)
