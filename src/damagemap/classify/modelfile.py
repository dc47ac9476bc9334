"""Model files: weights as safetensors plus a JSON metadata file beside them.

``NAME.safetensors`` holds the tensors only (safetensors cannot carry code, so loading never
unpickles anything); ``NAME.json`` holds what is needed to rebuild and use the network
(backbone, classes, positive class, input size, normalisation, decision threshold) and what
describes it (training data, split sizes, metrics, damagemap version). Weights may be stored
as float16 to keep the shipped model small; they are cast back to float32 on load.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from damagemap.errors import InputError
from damagemap.workdir import atomic_path, write_json_atomic

FORMAT = "damagemap-classifier"
FORMAT_VERSION = 1


@dataclass
class ModelMeta:
    """The JSON half of a model file."""

    backbone: str
    classes: list[str]
    #: Index in ``classes`` of the class whose CAM is traced (the damage class).
    positive_index: int
    #: Long side (pixels) of the training crops; inference may use a larger size.
    input_size: int
    mean: list[float]
    std: list[float]
    #: Probability of the positive class above which a photo counts as damaged.
    threshold: float = 0.5
    training: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    version: str = ""

    def to_json(self) -> dict[str, Any]:
        from damagemap import __version__

        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "backbone": self.backbone,
            "classes": self.classes,
            "positive_index": self.positive_index,
            "positive_class": self.classes[self.positive_index],
            "input_size": self.input_size,
            "normalization": {"mean": self.mean, "std": self.std, "input_range": [0.0, 1.0]},
            "threshold": self.threshold,
            "cam": "M_c = sum_k (w_pos - w_neg)_k f_k(x, y) on the last feature map; mask = M_c >= 0",
            "training": self.training,
            "metrics": self.metrics,
            "version": self.version or __version__,
        }

    @classmethod
    def from_json(cls, data: dict[str, Any], where: str) -> ModelMeta:
        if data.get("format") != FORMAT:
            raise InputError(
                f"{where} is not a damagemap classifier description (format {data.get('format')!r})"
            )
        try:
            norm = data["normalization"]
            meta = cls(
                backbone=str(data["backbone"]),
                classes=[str(c) for c in data["classes"]],
                positive_index=int(data["positive_index"]),
                input_size=int(data["input_size"]),
                mean=[float(v) for v in norm["mean"]],
                std=[float(v) for v in norm["std"]],
                threshold=float(data.get("threshold", 0.5)),
                training=dict(data.get("training", {})),
                metrics=dict(data.get("metrics", {})),
                version=str(data.get("version", "")),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(
                f"{where}: missing or bad field in model description ({exc})"
            ) from None
        if not 0 <= meta.positive_index < len(meta.classes):
            raise InputError(f"{where}: positive_index out of range")
        return meta


def meta_path(weights_path: Path) -> Path:
    """``NAME.json`` beside ``NAME.safetensors``."""
    return Path(weights_path).with_suffix(".json")


def save_model(
    model: torch.nn.Module, meta: ModelMeta, path: str | Path, half: bool = False
) -> Path:
    """Write ``path`` (.safetensors) and its ``.json``, each atomically."""
    from safetensors.torch import save_file

    path = Path(path)
    if path.suffix != ".safetensors":
        raise InputError(f"model file must end in .safetensors: {path}")
    state = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if half and v.is_floating_point():
            v = v.half()
        state[k] = v.contiguous()
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata={"format": FORMAT, "backbone": meta.backbone})
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; a model file is meant to be shared
    write_json_atomic(meta_path(path), meta.to_json())
    return path


def load_meta(path: str | Path) -> ModelMeta:
    path = Path(path)
    mp = meta_path(path)
    if not mp.is_file():
        raise InputError(
            f"model description {mp} not found (a model is NAME.safetensors + NAME.json)"
        )
    try:
        data = json.loads(mp.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise InputError(f"{mp} is not valid JSON: {exc}") from None
    return ModelMeta.from_json(data, str(mp))


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[Any, ModelMeta]:
    """(FloodClassifier in eval mode, metadata) from a model file."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from damagemap.classify.backbones import FloodClassifier

    path = Path(path)
    if not path.is_file():
        raise InputError(f"model file not found: {path}")
    meta = load_meta(path)
    model = FloodClassifier(meta.backbone, num_classes=len(meta.classes))
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise InputError(f"cannot read model weights {path}: {exc}") from None
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(
            f"{path} does not match its description ({meta.backbone}): {str(exc)[:300]}"
        ) from None
    model.mean.copy_(torch.tensor(meta.mean).view(1, 3, 1, 1))
    model.std.copy_(torch.tensor(meta.std).view(1, 3, 1, 1))
    model.eval().to(device)
    return model, meta
