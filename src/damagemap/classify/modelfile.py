"""Model files: weights as safetensors plus a JSON metadata file beside them.

``NAME.safetensors`` holds the tensors only (safetensors cannot carry code, so loading never
unpickles anything); ``NAME.json`` holds what is needed to rebuild and use the network
(backbone, classes, positive class, input size, normalisation, decision threshold) and what
describes it (training data, split sizes, metrics, damagemap version). Weights may be stored
as float16 to keep the shipped model small; they are cast back to float32 on load.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from damagemap.errors import InputError
from damagemap.workdir import atomic_path, write_json_atomic

FORMAT = "damagemap-classifier"
FORMAT_VERSION = 1


METHODS = ("cam", "segment")


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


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
    #: "cam" (classifier + class activation map, the paper's) or "segment" (a pixel head).
    method: str = "cam"
    #: segment: a pixel is flood when its probability is >= this.
    pixel_threshold: float = 0.5
    #: segment: the photo's probability: "head" (the photo head), "quantile" (the
    #: ``photo_quantile`` quantile of its pixel probabilities), "max" (the larger of both) or
    #: "area" (min(head, share of pixels >= 0.5 / ``photo_area``)).
    photo_score: str = "head"
    photo_quantile: float = 0.99
    photo_area: float = 0.1
    #: segment: decoder name (see :mod:`damagemap.classify.segment`).
    decoder: str = ""
    #: segment: the test-time augmentation the thresholds were chosen with and ``detect``
    #: uses by default (:data:`damagemap.classify.segmenter.TTA_MODES`).
    tta: str = "none"

    def to_json(self) -> dict[str, Any]:
        from damagemap import __version__

        out: dict[str, Any] = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "method": self.method,
            "backbone": self.backbone,
            "classes": self.classes,
            "positive_index": self.positive_index,
            "positive_class": self.classes[self.positive_index],
            "input_size": self.input_size,
            "normalization": {"mean": self.mean, "std": self.std, "input_range": [0.0, 1.0]},
            "threshold": self.threshold,
        }
        if self.method == "cam":
            out["cam"] = (
                "M_c = sum_k (w_pos - w_neg)_k f_k(x, y) on the last feature map; mask = M_c >= 0"
            )
        else:
            out["decoder"] = self.decoder
            out["pixel_threshold"] = self.pixel_threshold
            out["photo_score"] = self.photo_score
            out["photo_quantile"] = self.photo_quantile
            out["photo_area"] = self.photo_area
            out["tta"] = self.tta
            out["segment"] = (
                "per-pixel flood/water probability (sigmoid of one logit); photo probability = "
                "the photo head's sigmoid (photo_score head), the photo_quantile quantile of "
                "the pixel probabilities (photo_score quantile), the larger of the two "
                "(photo_score max) or min(head, share of pixels >= 0.5 / photo_area) "
                "(photo_score area); mask = pixel probability >= "
                "pixel_threshold when the photo probability >= threshold, else empty; "
                "probabilities are the mean of the tta passes (none: one pass, flip: + the "
                "left-right mirror, flip+scale: both also at 1.25x), mapped back"
            )
        out.update(
            {
                "training": self.training,
                "metrics": self.metrics,
                "version": self.version or __version__,
            }
        )
        return out

    @classmethod
    def from_json(cls, data: Any, where: str) -> ModelMeta:
        """Validate a model description; every problem is an :class:`InputError` naming
        ``where`` and the field (never a traceback, never a silently useless model)."""
        _check_header(data, where)
        method, backbone, classes, pos, size = _check_network(data, where)
        mean, std = _check_normalization(data["normalization"], where)
        threshold = _prob_field(data, where, "threshold", 0.5)
        pixel_threshold = _prob_field(data, where, "pixel_threshold", 0.5)
        quantile = _prob_field(data, where, "photo_quantile", 0.99, lo_open=True)
        area = _prob_field(data, where, "photo_area", 0.1, lo_open=True)
        for name in ("training", "metrics"):
            if not isinstance(data.get(name, {}), dict):
                raise _bad(where, name, "must be an object")
        decoder = data.get("decoder", "")
        photo_score = data.get("photo_score", "head")
        if method == "segment":
            _check_segment(data, where, classes, photo_score, decoder)
        return cls(
            backbone=str(backbone),
            classes=[str(c) for c in classes],
            positive_index=int(pos),
            input_size=int(size),
            mean=mean,
            std=std,
            threshold=threshold,
            training=dict(data.get("training", {})),
            metrics=dict(data.get("metrics", {})),
            version=str(data.get("version", "")),
            method=str(method),
            pixel_threshold=pixel_threshold,
            photo_score=str(photo_score),
            photo_quantile=quantile,
            photo_area=area,
            decoder=str(decoder),
            tta=str(data.get("tta", "none")) if method == "segment" else "none",
        )


def _bad(where: str, name: str, why: str) -> InputError:
    return InputError(f"{where}: field {name!r} {why}")


def _check_header(data: Any, where: str) -> None:
    """A JSON object whose ``format`` is :data:`FORMAT`."""
    if not isinstance(data, dict):
        raise InputError(
            f"{where}: a model description must be a JSON object, not {type(data).__name__}"
        )
    if data.get("format") != FORMAT:
        raise InputError(
            f"{where} is not a damagemap classifier description (format {data.get('format')!r})"
        )


def _check_network(data: dict[str, Any], where: str) -> tuple[Any, Any, Any, Any, Any]:
    """(method, backbone, classes, positive_index, input_size), each present and valid."""
    from damagemap.classify.backbones import BACKBONES

    for name in ("backbone", "classes", "positive_index", "input_size", "normalization"):
        if name not in data:
            raise _bad(where, name, "is missing")
    method = data.get("method", "cam")
    if method not in METHODS:
        raise _bad(where, "method", f"must be one of {', '.join(METHODS)}, got {method!r}")
    backbone = data["backbone"]
    if backbone not in BACKBONES:
        raise _bad(where, "backbone", f"must be one of {', '.join(BACKBONES)}, got {backbone!r}")
    classes = data["classes"]
    if (
        not isinstance(classes, list)
        or len(classes) < 2
        or not all(isinstance(c, str) and c for c in classes)
        or len(set(classes)) != len(classes)
    ):
        raise _bad(where, "classes", "must be a list of at least 2 distinct class names")
    pos = data["positive_index"]
    if not isinstance(pos, int) or isinstance(pos, bool) or not 0 <= pos < len(classes):
        raise _bad(
            where, "positive_index", f"must be an index into classes (0..{len(classes) - 1})"
        )
    size = data["input_size"]
    if not isinstance(size, int) or isinstance(size, bool) or size < 32:
        raise _bad(where, "input_size", "must be an integer >= 32")
    return method, backbone, classes, pos, size


def _check_normalization(norm: Any, where: str) -> tuple[list[float], list[float]]:
    """(mean, std): 3 finite numbers each, std > 0."""
    if not isinstance(norm, dict):
        raise _bad(where, "normalization", "must be an object with mean and std")
    for name in ("mean", "std"):
        v = norm.get(name)
        if not (isinstance(v, list) and len(v) == 3 and all(_num(x) for x in v)):
            raise _bad(
                where, f"normalization.{name}", "must be a list of 3 finite numbers (R, G, B)"
            )
    if not all(x > 0 for x in norm["std"]):
        raise _bad(where, "normalization.std", "must be > 0")
    return [float(v) for v in norm["mean"]], [float(v) for v in norm["std"]]


def _prob_field(
    data: dict[str, Any], where: str, name: str, default: float, lo_open: bool = False
) -> float:
    """``data[name]`` (``default`` when absent): a number in [0, 1], or (0, 1] if ``lo_open``."""
    v = data.get(name, default)
    ok = _num(v) and (v > 0.0 if lo_open else v >= 0.0) and v <= 1.0
    if not ok:
        raise _bad(
            where, name, f"must be a finite number in {'(0' if lo_open else '[0'}, 1], got {v!r}"
        )
    return float(v)


def _check_segment(
    data: dict[str, Any], where: str, classes: list[Any], photo_score: Any, decoder: Any
) -> None:
    """The fields only a segment model has: photo score, 2 classes, decoder, tta."""
    from damagemap.classify.segmenter import DECODERS, PHOTO_SCORES, TTA_MODES

    if photo_score not in PHOTO_SCORES:
        raise _bad(
            where,
            "photo_score",
            f"must be one of {', '.join(PHOTO_SCORES)}, got {photo_score!r}",
        )
    if len(classes) != 2:
        raise _bad(where, "classes", "a segment model has exactly 2 classes")
    if decoder not in DECODERS:
        raise _bad(where, "decoder", f"must be one of {', '.join(DECODERS)}, got {decoder!r}")
    if data.get("tta", "none") not in TTA_MODES:
        raise _bad(where, "tta", f"must be one of {', '.join(TTA_MODES)}, got {data.get('tta')!r}")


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
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{mp} is not valid JSON: {exc}") from None
    except RecursionError:  # e.g. [[[[...]]]] 100 000 deep
        raise InputError(f"{mp} is not valid JSON: nested too deeply") from None
    return ModelMeta.from_json(data, str(mp))


def load_model(path: str | Path, device: str | torch.device = "cpu") -> tuple[Any, ModelMeta]:
    """(network in eval mode, metadata) from a model file: a :class:`FloodClassifier` for
    method ``cam``, a :class:`~damagemap.classify.segmenter.FloodSegmenter` for ``segment``.

    The weights must match the description exactly (names and shapes) and be finite.
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    from damagemap.classify.backbones import FloodClassifier

    path = Path(path)
    if not path.is_file():
        raise InputError(f"model file not found: {path}")
    meta = load_meta(path)
    model: Any
    if meta.method == "segment":
        from damagemap.classify.segmenter import FloodSegmenter

        model = FloodSegmenter(meta.backbone, decoder=meta.decoder)
    else:
        model = FloodClassifier(meta.backbone, num_classes=len(meta.classes))
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as exc:
        raise InputError(f"cannot read model weights {path}: {exc}") from None
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in state.items()}
    nonfinite = [
        k for k, v in state.items() if v.is_floating_point() and not torch.isfinite(v).all()
    ]
    if nonfinite:
        raise InputError(f"{path}: weights {nonfinite[:3]} contain NaN or infinite values")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(
            f"{path} does not match its description {meta_path(path).name} "
            f"({meta.method}, {meta.backbone}, {len(meta.classes)} classes): {str(exc)[:300]}"
        ) from None
    model.mean.copy_(torch.tensor(meta.mean).view(1, 3, 1, 1))
    model.std.copy_(torch.tensor(meta.std).view(1, 3, 1, 1))
    model.eval().to(device)
    return model, meta
