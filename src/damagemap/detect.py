"""The detect stage: flood probability and CAM damage polygons for every usable photo.

Writes ``OUT/detections.json`` (a public contract; ``run --detections`` accepts the same file
from any other detector)::

    {"model": {...},
     "pixel_convention": "...",
     "images": [{"image": "DSC_0001.jpg", "probability": 0.93, "is_damage": true,
                 "width": 6000, "height": 4000,
                 "polygons": [{"exterior": [[x, y], ...], "holes": [[[x, y], ...], ...]}]}]}

``image`` is the photo's path relative to the photo folder (``PhotoRecord.image``);
``width``/``height`` and all coordinates are pixels of the stored image as PIL loads it,
*without* applying the EXIF orientation (the pixels structure from motion sees): x right,
y down, origin at the top-left corner. Also ``OUT/masks/STEM.png`` (0/255 mask at photo
resolution, rasterised from the polygons) and ``OUT/cam/NAME.jpg`` overlays.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from damagemap import cam as camlib
from damagemap.config import DetectSettings
from damagemap.digest import file_digest
from damagemap.errors import ConfigError, InputError
from damagemap.ingest import PhotoRecord, classifiable_photos, usable_photos
from damagemap.progress import log, track
from damagemap.workdir import WorkDir

if TYPE_CHECKING:
    import torch

#: The shipped model of each method inside ``damagemap/models/``.
DEFAULT_MODELS = {
    "cam": "floodnet_efficientnet_lite0.safetensors",
    "segment": "floodnet_segment_lite0.safetensors",
}
#: File name of the shipped default model: the method that measured best on the validation
#: photos (``benchmarks/damage_pixels.py``, see models/MODEL_CARD.md).
DEFAULT_MODEL = DEFAULT_MODELS["segment"]
PIXEL_CONVENTION = (
    "pixels of the stored image without EXIF orientation applied; x right, y down, origin at "
    "the top-left corner; pixel (col, row) covers [col, col+1) x [row, row+1)"
)


def models_dir() -> Path:
    return Path(__file__).resolve().parent / "models"


def resolve_model_path(name: str, method: str | None = None) -> Path:
    """``"default"`` -> the shipped FloodNet model (of ``method`` when given); otherwise a
    model file path.

    ``NAME``, ``NAME.json`` and ``NAME.safetensors`` all name the same model.
    """
    if name == "default":
        path = models_dir() / (DEFAULT_MODELS[method] if method else DEFAULT_MODEL)
        if not path.is_file():
            raise InputError(
                f"the shipped default model {path} is missing; reinstall damagemap or pass --model "
                "(train one with 'damagemap train --floodnet DIR --out MODEL.safetensors')"
            )
        return path
    path = Path(name).expanduser()
    if path.suffix == ".json":
        path = path.with_suffix(".safetensors")
    elif path.suffix != ".safetensors" and not path.is_file():
        path = path.with_name(path.name + ".safetensors")
    if not path.is_file():
        raise InputError(f"model file not found: {name} (a model is NAME.safetensors + NAME.json)")
    return path


def _check_unique_stems(photos: list[PhotoRecord]) -> None:
    """masks/STEM.png must not collide for two photos in different sub-folders."""
    seen: dict[str, str] = {}
    for p in photos:
        stem = WorkDir.mask_name(p.image)[: -len(".png")]  # Unique by construction (ingest).
        if stem in seen:
            raise InputError(
                f"photos {seen[stem]} and {p.image} share the name {stem!r}; their masks/{stem}.png "
                "would collide: rename one"
            )
        seen[stem] = p.image


def _stored_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    try:
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except OSError as exc:
        raise InputError(f"cannot read photo {path}: {exc}") from None


def _inference_size(width: int, height: int, long_side: int) -> tuple[int, int]:
    scale = long_side / max(width, height)
    return max(32, round(width * scale)), max(32, round(height * scale))


def _clear_stale(folder: Path, keep: set[str], suffix: str) -> None:
    """Remove outputs of photos that are no longer part of the run."""
    if not folder.is_dir():
        return
    for f in folder.glob(f"*{suffix}"):
        if f.name not in keep:
            f.unlink(missing_ok=True)


def _write_mask(work: WorkDir, image: str, mask: np.ndarray) -> None:
    with work.atomic_path(work.mask_png(image)) as tmp:
        if not cv2.imwrite(str(tmp), mask):
            raise InputError(f"cannot write {work.mask_png(image)}")


def native_bf16_cpu() -> bool:
    """Whether this CPU computes bfloat16 natively (AMX tiles or AVX512-BF16), where bf16
    autocast is faster than fp32; elsewhere oneDNN emulates it and it is slower."""
    import torch

    cpu: Any = torch.cpu
    try:
        return bool(cpu._is_amx_tile_supported() or cpu._is_avx512_bf16_supported())
    except AttributeError:  # an older torch: read the flags the kernel reports
        try:
            flags = Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace").split()
        except OSError:
            return False
        return "amx_bf16" in flags or "avx512_bf16" in flags


def onnxruntime_available() -> bool:
    """Whether ONNX Runtime and the ``onnx`` package (torch.onnx.export needs it) import."""
    import importlib.util

    return all(importlib.util.find_spec(m) is not None for m in ("onnxruntime", "onnx"))


def resolve_runtime(settings: DetectSettings, device: torch.device) -> str:
    """``detect.runtime`` -> ``"torch"`` or ``"onnxruntime"``.

    ``auto`` is ONNX Runtime on the CPU when it is installed and the arithmetic is fp32
    (bf16 autocast is torch's); torch otherwise (CUDA included).
    """
    if settings.runtime == "onnxruntime":
        if device.type != "cpu":
            raise ConfigError(
                "detect.runtime = onnxruntime runs on the CPU: set detect.device = cpu"
            )
        if not onnxruntime_available():
            raise ConfigError(
                "detect.runtime = onnxruntime needs the onnxruntime and onnx packages "
                "(runtime dependencies of damagemap: reinstall it, e.g. 'make install')"
            )
        return "onnxruntime"
    if (
        settings.runtime == "auto"
        and device.type == "cpu"
        and settings.precision == "fp32"
        and onnxruntime_available()
    ):
        return "onnxruntime"
    return "torch"


class OnnxNetwork:
    """A detect network exported to ONNX (in memory) and run by ONNX Runtime.

    Stands in for the torch module where detect and :mod:`damagemap.cam` call it:
    ``forward_with_features`` (CAM classifier) or ``predict`` (segmenter) take and return torch
    tensors; ``head`` and ``set_output_stride`` are the torch module's. One graph per output
    stride and input dtype (uint8 photos; float when ``detect.cam_scales`` resamples), batch,
    height and width dynamic, exported on first use.
    """

    def __init__(self, model: Any, method: str, threads: int, fallback: bool = False) -> None:
        self.model = model
        self.method = method
        self.threads = threads
        #: On a failed export: run torch (runtime auto) instead of raising ConfigError.
        self.fallback = fallback
        self.failed: str | None = None
        self._sessions: dict[tuple[int, str], Any] = {}

    @classmethod
    def of(cls, model: Any, method: str, threads: int, fallback: bool = False) -> OnnxNetwork:
        """The one kept on ``model`` (a model detect reuses across calls exports once)."""
        kept = getattr(model, "_damagemap_onnx", None)
        if not isinstance(kept, cls) or (kept.method, kept.threads, kept.fallback) != (
            method,
            threads,
            fallback,
        ):
            kept = cls(model, method, threads, fallback)
            model.__dict__["_damagemap_onnx"] = kept
        return kept

    @property
    def head(self) -> Any:
        return self.model.head

    @property
    def output_stride(self) -> int:
        return int(getattr(self.model, "output_stride", 32))

    def set_output_stride(self, output_stride: int) -> None:
        self.model.set_output_stride(output_stride)

    def _session(self, x: torch.Tensor) -> Any:
        """The session for ``x``'s output stride and dtype; None once an export failed and
        ``fallback`` allows torch (the reason is kept in ``failed``)."""
        key = (self.output_stride, str(x.dtype))
        if key not in self._sessions and self.failed is None:
            try:
                self._sessions[key] = self._export(x)
            except Exception as exc:  # torch.onnx and onnxruntime raise many kinds
                reason = (
                    f"{type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''}"
                )
                if not self.fallback:
                    raise ConfigError(
                        f"detect.runtime = onnxruntime: exporting the network failed ({reason}); "
                        "use detect.runtime = torch"
                    ) from None
                log.warning("ONNX export failed (%s); detect runs on torch", reason)
                self.failed = reason
        return self._sessions.get(key)

    def _export(self, x: torch.Tensor) -> Any:
        import tempfile
        import warnings

        import onnxruntime as ort
        import torch

        method, net = self.method, self.model

        class Graph(torch.nn.Module):
            def __init__(self) -> None:
                super().__init__()
                self.net = net

            def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                if method == "cam":
                    logits, feats = self.net.forward_with_features(images)
                    return logits, feats
                probs, heads = self.net.predict(images)
                return probs, heads

        out_axes = (
            {"a": {0: "n"}, "b": {0: "n", 2: "fh", 3: "fw"}}
            if method == "cam"
            else {"a": {0: "n", 1: "h", 2: "w"}, "b": {0: "n"}}
        )
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = self.threads
        opts.inter_op_num_threads = 1
        opts.log_severity_level = 3
        with tempfile.TemporaryDirectory(prefix="damagemap-onnx-") as tmp:
            path = Path(tmp) / f"{method}.onnx"
            with warnings.catch_warnings():
                # The TorchScript exporter warns about its own deprecation and constant folding.
                warnings.simplefilter("ignore")
                torch.onnx.export(
                    Graph().eval(),
                    (x[:1].contiguous(),),
                    str(path),
                    input_names=["images"],
                    output_names=["a", "b"],
                    dynamic_axes={"images": {0: "n", 2: "h", 3: "w"}, **out_axes},
                    dynamo=False,
                )
            return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])

    def _run(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        import torch

        session = self._session(x)
        if session is None:  # the export failed (runtime auto): the torch module runs
            torch_net = (
                self.model.forward_with_features if self.method == "cam" else self.model.predict
            )
            first, second = torch_net(x)
            return first, second
        a, b = session.run(None, {"images": x.detach().cpu().contiguous().numpy()})
        return torch.from_numpy(a), torch.from_numpy(b)

    def forward_with_features(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(logits, feature map) of a CAM classifier's batch."""
        return self._run(images)

    def predict(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(pixel probabilities, photo-head probabilities) of a segmenter's batch."""
        return self._run(images)


def runtime_version(runtime: str) -> str:
    """``"onnxruntime 1.x"`` or ``"torch 2.x"``: recorded in detections.json."""
    if runtime == "onnxruntime":
        import onnxruntime

        return f"onnxruntime {onnxruntime.__version__}"
    import torch

    return f"torch {torch.__version__}"


@contextmanager
def inference_context(precision: str, device: torch.device) -> Iterator[None]:
    """No autograd bookkeeping (``torch.inference_mode``) and, for ``"bf16"``, autocast:
    convolutions and matrix products in bfloat16, everything downstream of the network
    (``.float()`` in the CAM and segment paths) in float32. ``"fp32"`` also for ONNX Runtime
    (its export runs inside: tracing needs no autograd either)."""
    import torch

    with torch.inference_mode():
        if precision == "bf16":
            with torch.autocast(device_type=device.type, dtype=torch.bfloat16):
                yield
        else:
            yield


def prepare_for_inference(model: Any, channels_last: bool) -> Any:
    """The network in the memory layout ``channels_last`` asks for (in place; returns it)."""
    import torch

    if channels_last:
        model.to(memory_format=torch.channels_last)
    return model


def inference_batch(imgs: list[Any], device: torch.device, channels_last: bool) -> torch.Tensor:
    """uint8 (3, H, W) photos of one size -> a (N, 3, H, W) batch on ``device`` in the layout
    the network runs in."""
    import torch

    x = torch.stack(imgs).to(device)
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x


@dataclass
class DetectPart:
    """One part of a distributed detect (:mod:`damagemap.cluster`): the photos of whole
    inference batches (:func:`inference_groups`, so every batch is the one a single process
    forms, bit for bit), and the model the worker loaded once (``(model, meta)``)."""

    images: list[str]
    model: tuple[Any, Any] | None = None


def detect_long_side(settings: DetectSettings, meta: Any) -> int:
    """The long side (pixels) photos are scaled to for the network."""
    # A segment model runs at the size it was calibrated at unless told otherwise.
    return int(
        (settings.segment_long_side or meta.input_size)
        if meta.method == "segment"
        else settings.long_side
    )


def segment_tta(settings: DetectSettings, meta: Any) -> str:
    """The test-time augmentation of a segment model: ``detect.segment_tta``, else the one
    its thresholds were chosen with (the model file's ``tta``)."""
    return str(settings.segment_tta or meta.tta)


def inference_groups(sizes: list[tuple[int, int]], long_side: int, batch_size: int) -> list[int]:
    """How many photos each inference batch takes, photos (full-resolution ``sizes``) in run
    order: consecutive photos of equal inference size, at most ``batch_size``."""
    counts: list[int] = []
    last: tuple[int, int] | None = None
    for w, h in sizes:
        size = _inference_size(w, h, long_side)
        if counts and counts[-1] < batch_size and size == last:
            counts[-1] += 1
        else:
            counts.append(1)
        last = size
    return counts


#: One photo to detect: its record, its path and its stored (full-resolution) width, height.
_Job = tuple[PhotoRecord, Path, int, int]


@dataclass
class _Inference:
    """How detect runs: the model, the engine and arithmetic it runs with, the thresholds
    and the size photos are scaled to."""

    model_path: Path
    meta: Any
    #: The torch module, or its :class:`OnnxNetwork` stand-in.
    net: Any
    device: torch.device
    runtime: str
    precision: str
    channels_last: bool
    threads: int
    threshold: float
    pixel_threshold: float
    long_side: int


def _select_photos(work: WorkDir, part: DetectPart | None) -> list[PhotoRecord]:
    """The photos to classify (of ``part`` when given), in run order."""
    # Classifying needs no position: photos without GPS are detected too.
    photos = classifiable_photos(work)
    _check_unique_stems(photos)
    if part is not None:
        wanted = set(part.images)
        photos = [p for p in photos if p.image in wanted]
    return photos


def _prepare_inference(settings: DetectSettings, part: DetectPart | None) -> _Inference:
    """Threads, device, the model (``part``'s when it has one), the engine it runs on, its
    thresholds; raises InputError when the model's method is not ``detect.method``."""
    import torch

    from damagemap.classify.modelfile import load_model
    from damagemap.classify.train import choose_threads, resolve_device

    # Float reductions (so probabilities in their last bits) depend on the thread count:
    # it is recorded in detections.json; set detect.num_threads for reproducible runs.
    threads = choose_threads(settings.num_threads)
    torch.set_num_threads(threads)
    device = resolve_device(settings.device)
    model_path = resolve_model_path(settings.model, settings.method)
    preloaded = part.model if part is not None else None
    model, meta = preloaded if preloaded is not None else load_model(model_path, device)
    runtime = resolve_runtime(settings, device)
    precision = settings.precision if runtime == "torch" else "fp32"
    channels_last = settings.channels_last and runtime == "torch"
    net: Any = model
    if runtime == "onnxruntime":
        net = OnnxNetwork.of(model, meta.method, threads, fallback=settings.runtime == "auto")
    else:
        prepare_for_inference(model, channels_last)
        if precision == "bf16" and device.type == "cpu" and not native_bf16_cpu():
            log.warning("detect.precision = bf16 on a CPU without native bf16: emulated, slower")
    if settings.method is not None and settings.method != meta.method:
        raise InputError(
            f"model {model_path.name} is a {meta.method} model; detect.method {settings.method} "
            f"needs a {settings.method} model (or leave the method to the model file)"
        )
    threshold = meta.threshold if settings.threshold is None else settings.threshold
    pixel_threshold = (
        meta.pixel_threshold if settings.pixel_threshold is None else settings.pixel_threshold
    )
    return _Inference(
        model_path=model_path,
        meta=meta,
        net=net,
        device=device,
        runtime=runtime,
        precision=precision,
        channels_last=channels_last,
        threads=threads,
        threshold=threshold,
        pixel_threshold=pixel_threshold,
        long_side=detect_long_side(settings, meta),
    )


def _size_jobs(work: WorkDir, images_dir: Path, photos: list[PhotoRecord]) -> list[_Job]:
    """Every photo with its full-resolution size (cheap header reads); a size that differs
    from ``images.geojson``'s is warned about and the file's is used."""
    jobs: list[_Job] = []
    for p in photos:
        path = images_dir / p.image
        if not path.is_file():
            raise InputError(f"photo {path} listed in {work.images_geojson} is missing")
        w, h = _stored_size(path)
        if p.width and p.height and (p.width, p.height) != (w, h):
            log.warning(
                "%s: images.geojson says %dx%d, file is %dx%d; using the file",
                p.image,
                p.width,
                p.height,
                w,
                h,
            )
        jobs.append((p, path, w, h))
    return jobs


def _batches(jobs: list[_Job], long_side: int, batch_size: int) -> list[list[_Job]]:
    """The jobs in inference batches of equal inference size (:func:`inference_groups`)."""
    batches: list[list[_Job]] = []
    for count in inference_groups([(j[2], j[3]) for j in jobs], long_side, batch_size):
        start = sum(len(b) for b in batches)
        batches.append(jobs[start : start + count])
    return batches


def _load_batch(batch: list[_Job], size: tuple[int, int], long_side: int) -> list[torch.Tensor]:
    """The batch's photos as uint8 (3, H, W) tensors, all resampled to ``size`` (W, H)."""
    import torch

    from damagemap.classify.train import load_rgb

    imgs = []
    for _, path, _, _ in batch:
        img = load_rgb(path, long_side)
        if (img.shape[2], img.shape[1]) != size:
            img = (
                torch.nn.functional.interpolate(
                    img[None].float(),
                    size=(size[1], size[0]),
                    mode="bilinear",
                    align_corners=False,
                )[0]
                .round()
                .clamp(0, 255)
                .to(torch.uint8)
            )
        imgs.append(img)
    return imgs


def _cam_batch(
    work: WorkDir,
    inf: _Inference,
    x: Any,
    imgs: list[Any],
    batch: list[_Job],
    settings: DetectSettings,
    entries: list[dict[str, Any]],
) -> int:
    """The CAM method on one batch: photo probability and CAM score map -> polygons, masks/
    and cam/ overlays. Appends to ``entries``; returns the number of polygons."""
    # Stride, scales, flip and refinement per detect.cam_* (defaults: the paper's CAM).
    scores = camlib.cam_score_maps(inf.net, x, settings, inf.meta.positive_index)
    n = 0
    for i, (rec, _path, w, h) in enumerate(batch):
        cam = scores[i].score_map
        prob = scores[i].probability
        if not math.isfinite(prob):
            raise InputError(f"{rec.image}: the model returned a non-finite probability")
        is_damage = prob >= inf.threshold
        entry = _trace_and_write(
            work,
            rec.image,
            imgs[i],
            (w, h),
            cam,
            settings.cam_threshold,
            prob,
            is_damage,
            settings,
        )
        n += len(entry["polygons"])
        entries.append(
            {
                **entry,
                # Extra, informative fields (not part of the contract): the CAM grid
                # size and the logit difference the CAM decomposes.
                "cam_grid": list(scores[i].grid),
                "logit": round(scores[i].logit, 6),
            }
        )
    return n


def _run_batches(
    work: WorkDir, batches: list[list[_Job]], settings: DetectSettings, inf: _Inference
) -> tuple[list[dict[str, Any]], int]:
    """Every batch through the network and the tracing (with progress): the
    ``detections.json`` entries in run order and the number of polygons."""
    entries: list[dict[str, Any]] = []
    n_polygons = 0
    with inference_context(inf.precision, inf.device):
        for batch in track(batches, "detect", total=len(batches), unit="batch"):
            size = _inference_size(batch[0][2], batch[0][3], inf.long_side)
            imgs = _load_batch(batch, size, inf.long_side)
            x = inference_batch(imgs, inf.device, inf.channels_last)
            if inf.meta.method == "segment":
                n_polygons += _segment_batch(
                    work, inf.net, inf.meta, x, imgs, batch, settings, inf.threshold,
                    inf.pixel_threshold, entries,
                )  # fmt: skip
            else:
                n_polygons += _cam_batch(work, inf, x, imgs, batch, settings, entries)
    return entries, n_polygons


def _model_info(settings: DetectSettings, inf: _Inference) -> dict[str, Any]:
    """``detections.json``'s ``model``: the model file, its thresholds and how it ran."""
    meta, model_path = inf.meta, inf.model_path
    export_error = inf.net.failed if isinstance(inf.net, OnnxNetwork) else None
    return {
        "name": model_path.name,
        "path": str(model_path),
        "sha256": file_digest(model_path),
        "method": meta.method,
        "backbone": meta.backbone,
        "classes": meta.classes,
        "positive_class": meta.classes[meta.positive_index],
        "threshold": inf.threshold,
        "cam_threshold": settings.cam_threshold,
        "cam": {
            "output_stride": settings.cam_output_stride,
            "scales": settings.cam_scales,
            "flip": settings.cam_flip,
            "refine": settings.cam_refine,
        },
        **(
            {
                "pixel_threshold": inf.pixel_threshold,
                "photo_score": meta.photo_score,
                "photo_quantile": meta.photo_quantile,
                "photo_area": meta.photo_area,
                "decoder": meta.decoder,
                "tta": segment_tta(settings, meta),
            }
            if meta.method == "segment"
            else {}
        ),
        "long_side": inf.long_side,
        "device": str(inf.device),
        # How the network ran: the engine (detect.runtime resolved for this machine), its
        # arithmetic ("fp32" or torch's "bf16" autocast) and torch's memory layout.
        "runtime": runtime_version("torch" if export_error else inf.runtime),
        # runtime auto: why the ONNX export failed and torch ran instead (else absent).
        **({"onnx_export_error": export_error} if export_error else {}),
        "precision": inf.precision,
        "channels_last": inf.channels_last,
        "num_threads": inf.threads,
        "version": meta.version,
        "training_data": meta.training.get("data", {}).get("kind"),
    }


def detect(
    work: WorkDir, images_dir: Path, settings: DetectSettings, part: DetectPart | None = None
) -> dict[str, Any]:
    """Classify every usable photo, trace CAM polygons of the damaged ones, write the outputs.

    With ``part`` (a cluster task): only its photos, with its model when given; their
    ``masks/`` and ``cam/`` files are written and ``{"document": ...}`` (their part of
    ``detections.json``) is returned for :func:`write_detections` to merge.
    """
    images_dir = Path(images_dir)
    photos = _select_photos(work, part)
    inf = _prepare_inference(settings, part)
    jobs = _size_jobs(work, images_dir, photos)
    batches = _batches(jobs, inf.long_side, settings.batch_size)
    entries, n_polygons = _run_batches(work, batches, settings, inf)
    model_info = _model_info(settings, inf)
    document = {"model": model_info, "pixel_convention": PIXEL_CONVENTION, "images": entries}
    if part is not None:
        return {"document": document, "polygons": n_polygons}
    return write_detections(work, document, settings)


def write_detections(
    work: WorkDir, document: dict[str, Any], settings: DetectSettings
) -> dict[str, Any]:
    """The end of detect (in one process, or the merge of a cluster's parts): remove the
    masks and overlays of photos no longer in the run, write ``detections.json``, return the
    stage summary. ``document["images"]`` lists every photo of the run, in run order."""
    entries = document["images"]
    _clear_stale(work.masks_dir, {work.mask_png(e["image"]).name for e in entries}, ".png")
    if settings.write_overlays:
        _clear_stale(work.cam_dir, {work.cam_overlay(e["image"]).name for e in entries}, ".jpg")
    work.write_json(work.detections_json, document)
    return {
        "photos": len(entries),
        "damage": sum(bool(e["is_damage"]) for e in entries),
        "polygons": sum(len(e["polygons"]) for e in entries),
        "model": document["model"]["name"],
        "threshold": document["model"]["threshold"],
    }


def _trace_and_write(
    work: WorkDir,
    image: str,
    img: Any,
    size: tuple[int, int],
    score: np.ndarray,
    score_threshold: float,
    prob: float,
    is_damage: bool,
    settings: DetectSettings,
) -> dict[str, Any]:
    """One photo's outputs, whichever method made ``score`` (CAM or pixel probability minus
    its threshold): polygons traced where ``score >= score_threshold`` when the photo is
    damage, ``masks/`` and the ``cam/`` overlay; returns its ``detections.json`` entry."""
    w, h = size
    if is_damage:
        polys, mask = camlib.cam_polygons(
            score,
            w,
            h,
            score_threshold,
            settings.min_polygon_area_fraction,
            settings.simplify_tolerance_px,
        )
    else:
        polys, mask = [], np.zeros((h, w), dtype=np.uint8)
    _write_mask(work, image, mask)
    if settings.write_overlays:
        rgb = img.permute(1, 2, 0).numpy()
        panel = camlib.overlay(rgb, (w, h), score, polys, prob, is_damage)
        with work.atomic_path(work.cam_overlay(image)) as tmp:
            cv2.imwrite(str(tmp), panel, [cv2.IMWRITE_JPEG_QUALITY, 88])
    return {
        "image": image,
        "probability": round(prob, 6),
        "is_damage": bool(is_damage),
        "width": w,
        "height": h,
        "polygons": [p.to_json() for p in polys],
    }


def _segment_batch(
    work: WorkDir,
    model: Any,
    meta: Any,
    x: Any,
    imgs: list[Any],
    batch: list[tuple[PhotoRecord, Path, int, int]],
    settings: DetectSettings,
    threshold: float,
    pixel_threshold: float,
    entries: list[dict[str, Any]],
) -> int:
    """The segment method on one batch: pixel probabilities -> photo probability -> mask ->
    polygons (the same tracing as CAM), masks/ and cam/ overlays (the probability map minus
    the pixel threshold as heat map: red = flood). Appends to ``entries``; returns the
    number of polygons."""
    from damagemap.classify.segmenter import photo_probability, predict_tta

    probs, heads = predict_tta(model.predict, x, segment_tta(settings, meta))
    probs_np = probs.float().cpu().numpy()
    n = 0
    for i, (rec, _path, w, h) in enumerate(batch):
        prob_map = probs_np[i]
        prob = photo_probability(
            prob_map, float(heads[i]), meta.photo_score, meta.photo_quantile, meta.photo_area
        )
        if not math.isfinite(prob) or not np.isfinite(prob_map).all():
            raise InputError(f"{rec.image}: the model returned a non-finite probability")
        is_damage = prob >= threshold
        score = prob_map - np.float32(pixel_threshold)
        entry = _trace_and_write(
            work, rec.image, imgs[i], (w, h), score, 0.0, prob, is_damage, settings
        )
        n += len(entry["polygons"])
        entries.append(
            {
                **entry,
                # Informative: the share of the photo's pixels at or above the pixel threshold.
                "flood_fraction": round(float((score >= 0).mean()), 6),
            }
        )
    return n


# -- detections.json from another detector ---------------------------------------------------


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _check_ring(
    ring: Any, where: str, width: int | None, height: int | None, errors: list[str]
) -> None:
    if not isinstance(ring, list) or len(ring) < 3:
        errors.append(f"{where}: a ring needs at least 3 [x, y] points")
        return
    for pt in ring:
        if not (isinstance(pt, list | tuple) and len(pt) == 2 and all(_is_number(c) for c in pt)):
            errors.append(f"{where}: points must be [x, y] numbers, got {pt!r}")
            return
        # Half a pixel of slack: vertices may sit on the outer pixel edges.
        if (
            width is not None
            and height is not None
            and not (-0.5 <= pt[0] <= width + 0.5 and -0.5 <= pt[1] <= height + 0.5)
        ):
            errors.append(f"{where}: point {pt} lies outside the {width}x{height} photo")
            return


def validate_detections(data: Any) -> list[str]:
    """Schema errors of a detections.json document (empty when valid)."""
    errors: list[str] = []
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        return ['top level must be an object with an "images" list']
    if "model" in data and not isinstance(data["model"], dict):
        errors.append('"model" must be an object')
    seen: set[str] = set()
    for n, e in enumerate(data["images"]):
        where = f"images[{n}]"
        if not isinstance(e, dict):
            errors.append(f"{where} must be an object")
            continue
        image = e.get("image")
        if not isinstance(image, str) or not image:
            errors.append(f"{where}.image must be a non-empty string")
            continue
        where = f"images[{n}] ({image})"
        if image in seen:
            errors.append(f"{where}: listed twice")
        seen.add(image)
        if not (_is_number(e.get("probability")) and 0.0 <= e["probability"] <= 1.0):
            errors.append(f"{where}.probability must be a number in [0, 1]")
        if not isinstance(e.get("is_damage"), bool):
            errors.append(f"{where}.is_damage must be true or false")
        w, h = e.get("width"), e.get("height")
        if not (
            isinstance(w, int)
            and isinstance(h, int)
            and not isinstance(w, bool)
            and w > 0
            and h > 0
        ):
            errors.append(f"{where}.width/height must be positive integers")
            w = h = None
        polys = e.get("polygons")
        if not isinstance(polys, list):
            errors.append(f"{where}.polygons must be a list")
            continue
        if polys and e.get("is_damage") is False:
            errors.append(f"{where}: has polygons but is_damage is false")
        for k, poly in enumerate(polys):
            pw = f"{where}.polygons[{k}]"
            if not isinstance(poly, dict) or "exterior" not in poly:
                errors.append(f"{pw} must be an object with exterior (and holes)")
                continue
            _check_ring(poly["exterior"], f"{pw}.exterior", w, h, errors)
            holes = poly.get("holes", [])
            if not isinstance(holes, list):
                errors.append(f"{pw}.holes must be a list of rings")
                continue
            for j, hole in enumerate(holes):
                _check_ring(hole, f"{pw}.holes[{j}]", w, h, errors)
    return errors


def import_detections(work: WorkDir, path: Path, images_dir: Path) -> dict[str, Any]:
    """Validate a detections.json from any detector against the schema and the run's photos,
    copy it to ``OUT/detections.json`` and write the masks its polygons describe."""
    path = Path(path)
    data = work.read_json(path)
    errors = validate_detections(data)
    if errors:
        more = f" (and {len(errors) - 3} more)" if len(errors) > 3 else ""
        raise InputError(f"{path} is not a valid detections file: {'; '.join(errors[:3])}{more}")
    photos = usable_photos(work)
    _check_unique_stems(photos)
    by_image = {p.image: p for p in photos}
    names: dict[str, list[PhotoRecord]] = {}
    for p in photos:
        names.setdefault(Path(p.image).name, []).append(p)
    entries = []
    for e in data["images"]:
        rec = by_image.get(e["image"])
        if rec is None:  # another detector may list bare file names
            cands = names.get(Path(e["image"]).name, [])
            rec = cands[0] if len(cands) == 1 else None
        if rec is None:
            raise InputError(
                f"{path}: {e['image']} is not a usable photo of this run (see {work.images_geojson})"
            )
        photo = Path(images_dir) / rec.image
        # The file itself is the authority on its size; the record is a fallback.
        w, h = _stored_size(photo) if photo.is_file() else (rec.width, rec.height)
        if (e["width"], e["height"]) != (w, h):
            raise InputError(
                f"{path}: {e['image']} is {e['width']}x{e['height']} in the file but the photo is {w}x{h} "
                "(pixel coordinates must be of the stored image, without EXIF rotation)"
            )
        entries.append({**e, "image": rec.image})
    listed = {e["image"] for e in entries}
    missing = [p.image for p in photos if p.image not in listed]
    if missing:
        # Recorded (detections.json "missing_images", report.json counts.detect), not only logged.
        log.warning(
            "%s lists %d of %d usable photos; %d missing count as not damaged (e.g. %s)",
            path.name,
            len(entries),
            len(photos),
            len(missing),
            missing[0],
        )
    n_polygons = 0
    for e in entries:
        polys = e["polygons"] if e["is_damage"] else []
        n_polygons += len(polys)
        _write_mask(work, e["image"], camlib.polygons_to_mask(polys, e["width"], e["height"]))
    _clear_stale(work.masks_dir, {work.mask_png(e["image"]).name for e in entries}, ".png")
    model = data.get("model") or {}
    work.write_json(
        work.detections_json,
        {
            **data,
            "model": {**model, "imported_from": str(path)},
            "pixel_convention": data.get("pixel_convention", PIXEL_CONVENTION),
            "images": entries,
            "missing_images": missing,
        },
    )
    return {
        "photos": len(entries),
        "damage": sum(bool(e["is_damage"]) for e in entries),
        "polygons": n_polygons,
        "missing": len(missing),
        "imported": path.name,
    }
