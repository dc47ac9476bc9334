"""The detect stage: detections.json schema, masks, overlays, imports from other detectors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from damagemap import cam as camlib
from damagemap import detect
from damagemap.classify.backbones import FloodClassifier
from damagemap.classify.modelfile import ModelMeta, save_model
from damagemap.classify.train import choose_threads
from damagemap.config import DetectSettings
from damagemap.errors import InputError
from damagemap.geo import feature, write_geojson
from damagemap.ingest import PhotoRecord
from damagemap.workdir import WorkDir

torch.set_num_threads(choose_threads())  # 1 on a busy machine: faster than 2
SIZES = {"a.jpg": (96, 64), "sub/b.jpg": (96, 64), "c.jpg": (50, 80)}


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    model = FloodClassifier("efficientnet_lite0").eval()
    with torch.no_grad():
        model.head.weight.normal_(0, 0.05)
    meta = ModelMeta(
        "efficientnet_lite0", ["not_flooded", "flooded"], 1, 64, [0.5] * 3, [0.5] * 3, threshold=0.5
    )
    return save_model(model, meta, tmp_path_factory.mktemp("model") / "tiny.safetensors", half=True)


def make_run(tmp_path: Path) -> tuple[WorkDir, Path]:
    photos = tmp_path / "photos"
    rng = np.random.default_rng(1)
    feats = []
    for name, (w, h) in SIZES.items():
        (photos / name).parent.mkdir(parents=True, exist_ok=True)
        Image.fromarray(rng.integers(0, 255, (h, w, 3), dtype=np.uint8)).save(photos / name)
        feats.append(
            feature(
                None, PhotoRecord(name, "ok", lat=30.0, lon=-91.0, width=w, height=h).properties()
            )
        )
    feats.append(feature(None, PhotoRecord("broken.jpg", "unreadable", reason="test").properties()))
    work = WorkDir(tmp_path / "out")
    write_geojson(work.images_geojson, feats)
    return work, photos


def test_detect_writes_schema_masks_and_overlays(tmp_path: Path, model_path: Path) -> None:
    work, photos = make_run(tmp_path)
    summary = detect.detect(
        work,
        photos,
        DetectSettings(
            model=str(model_path), long_side=64, threshold=0.0, min_polygon_area_fraction=0.0
        ),
    )
    assert summary["photos"] == 3 and summary["damage"] == 3
    data = json.loads(work.detections_json.read_text())
    assert detect.validate_detections(data) == []
    assert data["model"]["name"] == "tiny.safetensors" and data["model"]["threshold"] == 0.0
    assert [e["image"] for e in data["images"]] == list(SIZES)
    for e in data["images"]:
        w, h = SIZES[e["image"]]
        assert (
            (e["width"], e["height"]) == (w, h)
            and 0.0 <= e["probability"] <= 1.0
            and e["is_damage"]
        )
        mask = np.asarray(Image.open(work.mask_png(e["image"])))
        assert mask.shape == (h, w) and set(np.unique(mask)) <= {0, 255}
        # The mask is the raster of the polygons.
        np.testing.assert_array_equal(mask, camlib.polygons_to_mask(e["polygons"], w, h))
        assert work.cam_overlay(e["image"]).is_file()
        # The reported logit is the CAM mean plus the bias (sign = decision at p = 0.5).
        assert (e["logit"] >= 0) == (e["probability"] >= 0.5)


def test_threshold_one_means_no_polygons_and_stale_outputs_go(
    tmp_path: Path, model_path: Path
) -> None:
    work, photos = make_run(tmp_path)
    work.masks_dir.mkdir(parents=True)
    (work.masks_dir / "old.png").write_bytes(b"x")
    detect.detect(
        work,
        photos,
        DetectSettings(model=str(model_path), long_side=64, threshold=1.0, write_overlays=False),
    )
    data = json.loads(work.detections_json.read_text())
    assert all(not e["is_damage"] and e["polygons"] == [] for e in data["images"])
    assert np.asarray(Image.open(work.mask_png("c.jpg"))).max() == 0
    assert not (work.masks_dir / "old.png").exists() and not work.cam_dir.exists()


def test_import_detections_validates_and_writes_masks(tmp_path: Path) -> None:
    work, photos = make_run(tmp_path)
    square = {
        "exterior": [[10, 10], [40, 10], [40, 40], [10, 40]],
        "holes": [[[20, 20], [30, 20], [30, 30], [20, 30]]],
    }
    doc = {
        "model": {"name": "human"},
        "images": [
            {
                "image": "a.jpg",
                "probability": 1.0,
                "is_damage": True,
                "width": 96,
                "height": 64,
                "polygons": [square],
            },
            {
                "image": "b.jpg",
                "probability": 0.1,
                "is_damage": False,
                "width": 96,
                "height": 64,
                "polygons": [],
            },
        ],
    }
    src = tmp_path / "det.json"
    src.write_text(json.dumps(doc))
    summary = detect.import_detections(work, src, photos)
    assert summary == {
        "photos": 2,
        "damage": 1,
        "polygons": 1,
        "missing": 1,
        "imported": "det.json",
    }
    out = json.loads(work.detections_json.read_text())
    assert [e["image"] for e in out["images"]] == ["a.jpg", "sub/b.jpg"]  # bare name resolved
    mask = np.asarray(Image.open(work.mask_png("a.jpg")))
    assert mask[15, 15] == 255 and mask[25, 25] == 0 and mask[50, 50] == 0

    def bad(change: dict[str, object], match: str) -> None:
        d = json.loads(json.dumps(doc))
        d["images"][0].update(change)
        src.write_text(json.dumps(d))
        with pytest.raises(InputError, match=match):
            detect.import_detections(work, src, photos)

    bad({"probability": 1.5}, "probability")
    bad({"width": 100}, "100x64")
    bad({"image": "zzz.jpg"}, "not a usable photo")
    bad({"polygons": [{"exterior": [[0, 0], [1, 1]]}]}, "at least 3")
    bad({"polygons": [{"exterior": [[0, 0], [500, 0], [0, 5]]}]}, "outside")
    src.write_text("[1, 2]")
    with pytest.raises(InputError, match="images"):
        detect.import_detections(work, src, photos)


def test_resolve_model_path(tmp_path: Path, model_path: Path) -> None:
    assert detect.resolve_model_path(str(model_path.with_suffix(".json"))) == model_path
    assert detect.resolve_model_path(str(model_path.with_suffix(""))) == model_path
    with pytest.raises(InputError, match="not found"):
        detect.resolve_model_path(str(tmp_path / "nope.safetensors"))


def test_default_model_is_shipped() -> None:
    path = detect.models_dir() / detect.DEFAULT_MODEL
    if not path.is_file():
        pytest.skip("default model not trained yet")
    assert detect.resolve_model_path("default") == path
    assert path.stat().st_size <= 12 * 1024 * 1024
    meta = json.loads(path.with_suffix(".json").read_text())
    assert (
        meta["backbone"] == "efficientnet_lite0" and meta["training"]["data"]["kind"] == "floodnet"
    )
    assert (detect.models_dir() / "MODEL_CARD.md").is_file()


def test_same_stem_in_two_folders_gets_two_masks(tmp_path: Path, model_path: Path) -> None:
    """a.jpg and x/a.jpg: distinct mask files (workdir names them), both detected."""
    work, photos = make_run(tmp_path)
    (photos / "x").mkdir()
    Image.open(photos / "a.jpg").save(photos / "x" / "a.jpg")
    feats = [
        feature(None, PhotoRecord(n, "ok", width=96, height=64).properties())
        for n in ("a.jpg", "x/a.jpg")
    ]
    write_geojson(work.images_geojson, feats)
    detect.detect(
        work, photos, DetectSettings(model=str(model_path), long_side=64, write_overlays=False)
    )
    assert work.mask_png("a.jpg") != work.mask_png("x/a.jpg")
    assert work.mask_png("a.jpg").is_file() and work.mask_png("x/a.jpg").is_file()


@pytest.mark.real_data
def test_default_model_separates_real_floodnet_test_photos(tmp_path: Path) -> None:
    """The shipped model on its own FloodNet test photos (4 flooded + 4 not flooded)."""
    root = Path(__file__).resolve().parents[2] / "shared" / "data" / "floodnet"
    path = detect.models_dir() / detect.DEFAULT_MODEL
    if not (root / "labels.csv").is_file() or not path.is_file():
        pytest.skip(f"FloodNet ({root}) or the default model is not available")
    import csv

    split = json.loads(path.with_suffix(".split.json").read_text())
    with open(root / "labels.csv", newline="") as fh:
        flooded = {r["image_id"]: r["flooded"] == "1" for r in csv.DictReader(fh)}
    pos = [k for k in split["test"] if flooded[k]][:4]
    neg = [k for k in split["test"] if not flooded[k]][:4]
    work = WorkDir(tmp_path / "out")
    write_geojson(
        work.images_geojson,
        [feature(None, PhotoRecord(f"{k}.jpg", "ok").properties()) for k in pos + neg],
    )
    detect.detect(work, root / "images", DetectSettings(write_overlays=False))
    data = json.loads(work.detections_json.read_text())
    probs = {e["image"]: e["probability"] for e in data["images"]}
    assert (
        np.mean([probs[f"{k}.jpg"] for k in pos]) > np.mean([probs[f"{k}.jpg"] for k in neg]) + 0.2
    )
    threshold = data["model"]["threshold"]  # the model's own, chosen on validation
    # Test photos: the default segment model has one false positive among the 32 (precision
    # 67 % on the 4 flooded ones, see MODEL_CARD.md); most negatives stay below threshold.
    assert sum(probs[f"{k}.jpg"] < threshold for k in neg) >= len(neg) - 1


def test_detect_command_works_on_photos_without_gps(tmp_path: Path, model_path: Path) -> None:
    """Classifying needs no position: `damagemap detect` on a folder without GPS EXIF."""
    from click.testing import CliRunner

    from damagemap.cli import cli

    photos = tmp_path / "nogps"
    photos.mkdir()
    rng = np.random.default_rng(3)
    for name in ("p1.jpg", "p2.jpg"):
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(photos / name)
    out = tmp_path / "out"
    args = ["detect", str(photos), "--out", str(out), "--model", str(model_path)]
    args += ["--long-side", "64", "--threshold", "0"]
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    data = json.loads((out / "detections.json").read_text())
    assert sorted(e["image"] for e in data["images"]) == ["p1.jpg", "p2.jpg"]
    assert all(e["is_damage"] for e in data["images"])
    # The same folder still cannot be georeferenced: `run` re-checks GPS and says why.
    result = CliRunner().invoke(cli, ["run", str(photos), "--out", str(out)])
    assert result.exit_code == 2 and "GPS" in result.output


def _write_meta(path: Path, data: object) -> Path:
    path.with_suffix(".json").write_text(json.dumps(data) if not isinstance(data, str) else data)
    return path


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda d: [d], "JSON object"),
        (lambda d: {**d, "normalization": {**d["normalization"], "mean": [0.5, 0.5]}}, "mean"),
        (lambda d: {**d, "threshold": float("nan")}, "threshold"),
        (lambda d: {**d, "threshold": 1.5}, "threshold"),
        (lambda d: {**d, "threshold": "high"}, "threshold"),
        (lambda d: {**d, "backbone": "vgg16"}, "backbone"),
        (lambda d: {**d, "method": "magic"}, "method"),
        (lambda d: {k: v for k, v in d.items() if k != "classes"}, "classes"),
        (lambda d: {**d, "positive_index": 5}, "positive_index"),
        (lambda d: {**d, "input_size": "big"}, "input_size"),
        (lambda d: {**d, "normalization": {**d["normalization"], "std": [0.5, 0.0, 0.5]}}, "std"),
        (lambda d: {**d, "classes": ["a", "b", "c"]}, "does not match"),
        (lambda d: {**d, "method": "segment", "decoder": "lraspp"}, "does not match"),
        (lambda d: {**d, "method": "segment", "decoder": "unet"}, "decoder"),
        (lambda d: {**d, "method": "segment", "decoder": "lraspp", "tta": "spin"}, "tta"),
    ],
)
def test_bad_model_files_are_input_errors_naming_file_and_field(
    tmp_path: Path, model_path: Path, change: object, field: str
) -> None:
    import shutil

    from damagemap.classify.modelfile import load_model

    dst = tmp_path / "m.safetensors"
    shutil.copy(model_path, dst)
    good = json.loads(model_path.with_suffix(".json").read_text())
    _write_meta(dst, change(good))  # type: ignore[operator]
    with pytest.raises(InputError) as err:
        load_model(dst)
    assert field in str(err.value) and "m." in str(err.value)


def test_bad_weights_are_input_errors(tmp_path: Path, model_path: Path) -> None:
    import shutil

    from safetensors.torch import load_file, save_file

    from damagemap.classify.modelfile import load_model

    dst = tmp_path / "m.safetensors"
    shutil.copy(model_path.with_suffix(".json"), dst.with_suffix(".json"))
    state = load_file(str(model_path))
    state["head.weight"] = torch.full_like(state["head.weight"], float("nan"))
    save_file(state, str(dst))
    with pytest.raises(InputError, match="NaN"):
        load_model(dst)
    del state["head.weight"]
    save_file(state, str(dst))
    with pytest.raises(InputError, match="does not match"):
        load_model(dst)
    dst.write_bytes(b"not a safetensors file")
    with pytest.raises(InputError, match="cannot read"):
        load_model(dst)
    _write_meta(dst, "{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        load_model(dst)


def test_detect_cli_refuses_a_broken_model_with_one_line(tmp_path: Path, model_path: Path) -> None:
    import shutil

    from click.testing import CliRunner

    from damagemap.cli import cli

    dst = tmp_path / "m.safetensors"
    shutil.copy(model_path, dst)
    _write_meta(dst, [1, 2])
    work, photos = make_run(tmp_path)
    result = CliRunner().invoke(
        cli, ["detect", str(photos), "--out", str(tmp_path / "o2"), "--model", str(dst)]
    )
    assert result.exit_code == 2 and "m.json" in result.output and "Traceback" not in result.output


# -- inference runtimes: torch fp32 / channels-last / bf16 and ONNX Runtime --------------------


@pytest.fixture(scope="module")
def seg_model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from damagemap.classify.segmenter import FloodSegmenter

    torch.manual_seed(0)
    model = FloodSegmenter("efficientnet_lite0").eval()
    with torch.no_grad():  # a pixel logit that is positive on part of any photo
        model.cls_low.weight.normal_(0, 2.0)
    meta = ModelMeta(
        "efficientnet_lite0",
        ["not_flooded", "flooded"],
        1,
        64,
        [0.5] * 3,
        [0.5] * 3,
        threshold=0.0,
        method="segment",
        pixel_threshold=0.5,
        decoder="lraspp",
    )
    return save_model(model, meta, tmp_path_factory.mktemp("seg") / "seg.safetensors")


def _detections(tmp_path: Path, name: str, settings: DetectSettings) -> dict[str, object]:
    work, photos = make_run(tmp_path / name)
    detect.detect(work, photos, settings)
    data: dict[str, object] = json.loads(work.detections_json.read_text())
    return data


def _masks_iou(a: dict[str, object], b: dict[str, object]) -> list[float]:
    out = []
    for ea, eb in zip(a["images"], b["images"], strict=True):  # type: ignore[call-overload]
        w, h = ea["width"], ea["height"]
        ma = camlib.polygons_to_mask(ea["polygons"], w, h) > 0
        mb = camlib.polygons_to_mask(eb["polygons"], w, h) > 0
        union = np.logical_or(ma, mb).sum()
        out.append(1.0 if union == 0 else float(np.logical_and(ma, mb).sum() / union))
    return out


RUNTIMES = [
    {"runtime": "torch", "channels_last": True},
    {"runtime": "onnxruntime"},  # a runtime dependency: never skipped
]


@pytest.mark.parametrize("variant", RUNTIMES)
@pytest.mark.parametrize("method", ["cam", "segment"])
def test_runtimes_match_torch_fp32_and_are_recorded(
    tmp_path: Path,
    model_path: Path,
    seg_model_path: Path,
    method: str,
    variant: dict[str, object],
) -> None:
    common = {
        "model": str(model_path if method == "cam" else seg_model_path),
        "long_side": 64,
        "threshold": 0.0,
        "min_polygon_area_fraction": 0.0,
        "write_overlays": False,
        "num_threads": 1,
    }
    ref = _detections(
        tmp_path, "ref", DetectSettings(**common, runtime="torch", channels_last=False)
    )
    got = _detections(tmp_path, "got", DetectSettings(**common, **variant))  # type: ignore[arg-type]
    model = got["model"]
    assert isinstance(model, dict) and ref["model"]["runtime"].startswith("torch ")  # type: ignore[index]
    assert model["runtime"].startswith(f"{variant['runtime']} ") and model["precision"] == "fp32"
    assert model["channels_last"] is (variant["runtime"] == "torch")
    probs = [
        (ea["probability"], eb["probability"])
        for ea, eb in zip(ref["images"], got["images"], strict=True)  # type: ignore[call-overload]
    ]
    assert all(abs(pa - pb) <= 1e-5 for pa, pb in probs)
    for ea, eb in zip(ref["images"], got["images"], strict=True):  # type: ignore[call-overload]
        # What the mask is cut from: the CAM's logit (its mean + bias), the flooded share.
        key = "logit" if method == "cam" else "flood_fraction"
        assert abs(ea[key] - eb[key]) <= 1e-4
    if method == "segment":
        assert any(e["polygons"] for e in ref["images"])  # type: ignore[attr-defined]
    assert min(_masks_iou(ref, got)) >= 0.99


def test_segment_tta_runs_the_same_on_both_runtimes(tmp_path: Path, seg_model_path: Path) -> None:
    """flip+scale feeds the network mirrored and resized uint8 batches: ONNX Runtime (its
    graph has dynamic sizes) gives torch's probabilities and masks; detections.json says so."""
    common = {
        "model": str(seg_model_path),
        "threshold": 0.0,
        "min_polygon_area_fraction": 0.0,
        "write_overlays": False,
        "num_threads": 1,
        "segment_tta": "flip+scale",
    }
    ref = _detections(tmp_path, "ref", DetectSettings(**common, runtime="torch"))  # type: ignore[arg-type]
    got = _detections(tmp_path, "got", DetectSettings(**common, runtime="onnxruntime"))  # type: ignore[arg-type]
    for doc in (ref, got):
        assert doc["model"]["tta"] == "flip+scale"  # type: ignore[index]
    for ea, eb in zip(ref["images"], got["images"], strict=True):  # type: ignore[call-overload]
        assert abs(ea["probability"] - eb["probability"]) <= 1e-5
        assert abs(ea["flood_fraction"] - eb["flood_fraction"]) <= 1e-4
    assert min(_masks_iou(ref, got)) >= 0.99


@pytest.mark.skipif(not detect.onnxruntime_available(), reason="onnxruntime/onnx not importable")
def test_onnxruntime_cam_variants_match_torch(tmp_path: Path, model_path: Path) -> None:
    """Multi-scale (float input graphs), flip and output stride 16 through ONNX Runtime."""
    common = {
        "model": str(model_path),
        "long_side": 64,
        "threshold": 0.0,
        "min_polygon_area_fraction": 0.0,
        "write_overlays": False,
        "num_threads": 1,
        "cam_scales": [0.75, 1.0],
        "cam_flip": True,
        "cam_output_stride": 16,
    }
    ref = _detections(tmp_path, "ref", DetectSettings(**common, runtime="torch"))  # type: ignore[arg-type]
    got = _detections(tmp_path, "got", DetectSettings(**common, runtime="onnxruntime"))  # type: ignore[arg-type]
    for ea, eb in zip(ref["images"], got["images"], strict=True):  # type: ignore[call-overload]
        assert abs(ea["probability"] - eb["probability"]) <= 1e-5
        assert ea["cam_grid"] == eb["cam_grid"]
    assert min(_masks_iou(ref, got)) >= 0.99


def test_bf16_autocast_runs_on_torch_and_is_recorded(tmp_path: Path, model_path: Path) -> None:
    settings = DetectSettings(
        model=str(model_path), long_side=64, write_overlays=False, precision="bf16", num_threads=1
    )
    data = _detections(tmp_path, "bf16", settings)
    model = data["model"]
    assert isinstance(model, dict)
    # runtime auto: bf16 autocast is torch's, whatever is installed.
    assert model["runtime"].startswith("torch ") and model["precision"] == "bf16"
    ref = _detections(
        tmp_path, "fp32", DetectSettings(model=str(model_path), long_side=64, runtime="torch")
    )
    for ea, eb in zip(ref["images"], data["images"], strict=True):  # type: ignore[call-overload]
        assert abs(ea["probability"] - eb["probability"]) < 0.05


def test_runtime_settings_are_checked(monkeypatch: pytest.MonkeyPatch) -> None:
    from damagemap.errors import ConfigError

    for bad in ({"runtime": "tensorrt"}, {"precision": "fp16"}, {"channels_last": "yes"}):
        with pytest.raises(ConfigError):
            DetectSettings(**bad)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="bf16 needs detect.runtime = torch"):
        DetectSettings(runtime="onnxruntime", precision="bf16")
    cpu = torch.device("cpu")
    monkeypatch.setattr(detect, "onnxruntime_available", lambda: False)
    assert detect.resolve_runtime(DetectSettings(), cpu) == "torch"
    with pytest.raises(ConfigError, match="needs the onnxruntime and onnx packages"):
        detect.resolve_runtime(DetectSettings(runtime="onnxruntime"), cpu)
    monkeypatch.setattr(detect, "onnxruntime_available", lambda: True)
    assert detect.resolve_runtime(DetectSettings(), cpu) == "onnxruntime"
    assert detect.resolve_runtime(DetectSettings(precision="bf16"), cpu) == "torch"
    assert detect.resolve_runtime(DetectSettings(), torch.device("cuda")) == "torch"


@pytest.mark.skipif(not detect.onnxruntime_available(), reason="onnxruntime/onnx not importable")
def test_failed_onnx_export_falls_back_to_torch_in_auto_only(
    tmp_path: Path, model_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from damagemap.errors import ConfigError

    def broken(self: object, x: object) -> None:
        raise RuntimeError("unsupported operator aten::frobnicate\nmore lines")

    monkeypatch.setattr(detect.OnnxNetwork, "_export", broken)
    common = {"model": str(model_path), "long_side": 64, "write_overlays": False}
    data = _detections(tmp_path, "auto", DetectSettings(**common))  # type: ignore[arg-type]
    model = data["model"]
    assert isinstance(model, dict) and model["runtime"].startswith("torch ")
    assert model["onnx_export_error"] == "RuntimeError: unsupported operator aten::frobnicate"
    ref = _detections(tmp_path, "torch", DetectSettings(**common, runtime="torch"))  # type: ignore[arg-type]
    assert [e["probability"] for e in data["images"]] == [  # type: ignore[attr-defined]
        e["probability"]
        for e in ref["images"]  # type: ignore[attr-defined]
    ]
    with pytest.raises(ConfigError, match="exporting the network failed"):
        _detections(tmp_path, "explicit", DetectSettings(**common, runtime="onnxruntime"))  # type: ignore[arg-type]
