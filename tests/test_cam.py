"""CAM identity, mask tracing and rasterisation (tiny random networks, synthetic masks)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from damagemap import cam as camlib
from damagemap.classify.backbones import FloodClassifier, build_model
from damagemap.classify.train import choose_threads
from damagemap.config import DetectSettings, Settings
from damagemap.errors import ConfigError

torch.set_num_threads(choose_threads())  # 1 on a busy machine: faster than 2


@pytest.mark.parametrize("backbone", ["efficientnet_lite0", "resnet50"])
def test_cam_mean_plus_bias_is_the_logit_difference(backbone: str) -> None:
    torch.manual_seed(0)
    model = FloodClassifier(backbone).eval()
    with torch.no_grad():
        model.head.weight.normal_(0, 0.05)  # a non-trivial head
        model.head.bias.copy_(torch.tensor([0.3, -0.2]))
        x = torch.randint(0, 256, (2, 3, 64, 96), dtype=torch.uint8)
        logits, feats = model.forward_with_features(x)
        assert torch.allclose(logits, model(x), atol=1e-5)
    w, b = camlib.cam_weights(
        model.head.weight.detach().numpy(), model.head.bias.detach().numpy(), positive_index=1
    )
    for i in range(2):
        m = camlib.class_activation_map(feats[i].numpy(), w)
        assert m.shape == feats.shape[2:]
        diff = float(logits[i, 1] - logits[i, 0])
        assert m.mean() + b == pytest.approx(diff, abs=1e-4)
        # Independent computation: the paper's M_c per class, then the difference.
        f = feats[i].double()
        wt = model.head.weight.detach().double()
        per_class = torch.einsum("ck,kyx->cyx", wt, f)
        expected = (per_class[1] - per_class[0]).numpy()
        np.testing.assert_allclose(m, expected, rtol=1e-6, atol=1e-6)
        # And per class: S_c = mean M_c + b_c (Zhou et al.).
        for c in range(2):
            assert float(per_class[c].mean() + model.head.bias[c].detach()) == pytest.approx(
                float(logits[i, c]), abs=1e-4
            )


def test_cam_weights_single_logit_and_multiclass() -> None:
    w = np.arange(6, dtype=float).reshape(2, 3)
    b = np.array([1.0, 3.0])
    w1, b1 = camlib.cam_weights(w, b, 0)
    np.testing.assert_allclose(w1, w[0] - w[1])
    assert b1 == -2.0
    w3 = np.arange(9, dtype=float).reshape(3, 3)
    ww, bb = camlib.cam_weights(w3, np.array([0.0, 1.0, 2.0]), 2)
    np.testing.assert_allclose(ww, w3[2])
    assert bb == 2.0
    ws, bs = camlib.cam_weights(w[:1], b[:1], 0)
    np.testing.assert_allclose(ws, w[0])


def test_mask_to_polygons_keeps_holes_and_drops_specks() -> None:
    mask = np.zeros((200, 300), np.uint8)
    mask[20:180, 30:250] = 1  # big block
    mask[60:140, 80:200] = 0  # with a hole
    mask[90:110, 120:150] = 1  # and an island inside the hole
    mask[5:7, 290:292] = 1  # a 4-pixel speck
    polys = camlib.mask_to_polygons(mask, min_area_px=50, simplify_tolerance_px=1.0)
    assert len(polys) == 2
    big = max(polys, key=lambda p: len(p.holes))
    assert len(big.holes) == 1
    for p in polys:
        pts = np.asarray(p.exterior)
        assert pts.min() >= 0 and pts[:, 0].max() <= 300 and pts[:, 1].max() <= 200
    raster = camlib.polygons_to_mask(polys, 300, 200)
    assert set(np.unique(raster)) <= {0, 255}
    expected = mask.copy()
    expected[5:7, 290:292] = 0
    inter = np.logical_and(raster > 0, expected > 0).sum()
    union = np.logical_or(raster > 0, expected > 0).sum()
    assert inter / union > 0.99


def test_pixel_convention_full_mask() -> None:
    polys = camlib.mask_to_polygons(np.ones((40, 60), np.uint8), 0, 0)
    assert len(polys) == 1
    pts = np.asarray(polys[0].exterior)
    assert pts[:, 0].min() == 0.5 and pts[:, 0].max() == 59.5
    assert pts[:, 1].min() == 0.5 and pts[:, 1].max() == 39.5
    assert camlib.polygons_to_mask(polys, 60, 40).min() == 255


def test_cam_polygons_threshold_and_upsampling() -> None:
    grid = np.array([[2.0, -1.0, -1.0], [-1.0, -1.0, -1.0]])  # positive top-left cell only
    polys, mask = camlib.cam_polygons(
        grid, 300, 200, threshold=0.0, min_area_fraction=0.0, simplify_tolerance_px=1.0
    )
    assert len(polys) == 1 and not polys[0].holes
    ys, xs = np.nonzero(mask)
    # Cell centres at 50 and 150 px with values 2 and -1: the bilinear map crosses 0 at 116.7.
    assert 114 <= xs.max() <= 118 and 114 <= ys.max() <= 118
    assert mask[10, 10] == 255 and mask[150, 250] == 0
    none, empty = camlib.cam_polygons(grid, 300, 200, threshold=5.0)
    assert none == [] and empty.max() == 0


def test_overlay_shape() -> None:
    img = np.zeros((48, 64, 3), np.uint8)
    polys = camlib.mask_to_polygons(np.ones((480, 640), np.uint8), 0, 1)
    panel = camlib.overlay(img, (640, 480), np.zeros((2, 2)), polys, 0.9, True)
    assert panel.shape == (48, 192, 3)


# -- finer CAM: output stride, multi-scale / flip averaging, refinement ------------------------


def _tiny_model(backbone: str, seed: int = 0) -> FloodClassifier:
    """A network with non-trivial features: EfficientNet with its ImageNet weights (they ship
    with the package; at random init its features are ~1e-8), ResNet-50 at random init."""
    torch.manual_seed(seed)
    pretrained = "imagenet" if backbone == "efficientnet_lite0" else "none"
    model = build_model(backbone, pretrained).eval()
    with torch.no_grad():
        model.head.weight.normal_(0, 0.05)
        model.head.bias.copy_(torch.tensor([0.3, -0.2]))
    return model


@pytest.mark.parametrize("backbone", ["efficientnet_lite0", "resnet50"])
def test_output_stride_16_and_8_give_2x_and_4x_finer_grids(backbone: str) -> None:
    model = _tiny_model(backbone)
    x = torch.randint(0, 256, (1, 3, 128, 192), dtype=torch.uint8)
    with torch.no_grad():
        f32 = model.feature_map(x)
        assert f32.shape[2:] == (4, 6) and model.output_stride == 32
        n_params = sum(p.numel() for p in model.parameters())
        for stride, factor in ((16, 2), (8, 4)):
            model.set_output_stride(stride)
            assert model.output_stride == stride
            logits, f = model.forward_with_features(x)
            assert f.shape[2:] == (4 * factor, 6 * factor)
            # Same weights, same pooling + head: the logits come from the finer map.
            assert torch.allclose(logits, model.head(f.mean(dim=(2, 3))), atol=1e-5)
        assert sum(p.numel() for p in model.parameters()) == n_params
        model.set_output_stride(32)  # reversible: the built network, bit for bit
        assert torch.equal(model.feature_map(x), f32)
    with pytest.raises(ValueError):
        model.set_output_stride(4)


@pytest.mark.parametrize("backbone", ["efficientnet_lite0", "resnet50"])
def test_cam_identity_holds_per_scale_flip_and_stride(backbone: str) -> None:
    model = _tiny_model(backbone, seed=1)
    x = torch.randint(0, 256, (2, 3, 96, 128), dtype=torch.uint8)
    settings = DetectSettings(cam_output_stride=16, cam_scales=[0.75, 1.0], cam_flip=True)
    scores = camlib.cam_score_maps(model, x, settings, positive_index=1)
    w, b = camlib.cam_weights(
        model.head.weight.detach().numpy(), model.head.bias.detach().numpy(), positive_index=1
    )
    mean_logits = torch.zeros(2, 2)
    with torch.no_grad():
        for scale in (0.75, 1.0):
            xs = camlib._resize_batch(x, scale) if scale != 1.0 else x
            for flipped in (False, True):
                mean_logits += model(torch.flip(xs, dims=[3]) if flipped else xs) / 4
    for i, s in enumerate(scores):
        assert [(p.scale, p.flipped) for p in s.passes] == [
            (0.75, False),
            (0.75, True),
            (1.0, False),
            (1.0, True),
        ]
        for p in s.passes:
            assert p.grid.mean() + b == pytest.approx(p.logit, abs=1e-4)
        assert s.passes[2].grid.shape == (96 // 16, 128 // 16)
        assert s.grid == (128 // 16, 96 // 16) and s.output_stride == 16
        # Averaged over passes: mean CAM + b = mean logit difference; p = softmax(mean logits).
        assert s.logit == pytest.approx(float(mean_logits[i, 1] - mean_logits[i, 0]), abs=1e-4)
        assert s.probability == pytest.approx(float(torch.softmax(mean_logits[i], 0)[1]), abs=1e-5)
        assert s.score_map.shape == (96, 128)  # two grid sizes: averaged at inference size
        assert abs(float(s.score_map.mean()) + b - s.logit) < 0.05 * (1 + abs(s.logit))


def test_default_settings_are_the_paper_cam_exactly() -> None:
    """cam_score_maps at the defaults equals the inline CAM detect used before, bit for bit."""
    model = _tiny_model("efficientnet_lite0", seed=2)
    x = torch.randint(0, 256, (3, 3, 96, 128), dtype=torch.uint8)
    scores = camlib.cam_score_maps(model, x, DetectSettings(), positive_index=1)
    w, b = camlib.cam_weights(
        model.head.weight.detach().cpu().numpy(), model.head.bias.detach().cpu().numpy(), 1
    )
    with torch.no_grad():
        logits, feats = model.forward_with_features(x)
    probs = torch.softmax(logits.float(), dim=1)[:, 1].cpu().numpy()
    for i, s in enumerate(scores):
        cam = camlib.class_activation_map(feats[i].float().numpy(), w)
        assert np.array_equal(s.score_map, cam.astype(np.float32))
        assert s.probability == float(probs[i])
        assert s.logit == float(cam.mean() + b)
        assert s.grid == (cam.shape[1], cam.shape[0]) and len(s.passes) == 1
        m_old = camlib.cam_polygons(cam, 1000, 750)[1]
        m_new = camlib.cam_polygons(s.score_map, 1000, 750)[1]
        assert np.array_equal(m_old, m_new)


@pytest.mark.parametrize("scales", [[1.0], [0.75, 1.0, 1.25]])
def test_flip_averaging_is_symmetric(scales: list[float]) -> None:
    model = _tiny_model("efficientnet_lite0", seed=3)
    x = torch.randint(0, 256, (1, 3, 96, 160), dtype=torch.uint8)
    settings = DetectSettings(cam_output_stride=16, cam_scales=scales, cam_flip=True)
    a = camlib.cam_score_map(model, x[0], settings, positive_index=1)
    m = camlib.cam_score_map(model, torch.flip(x[0], dims=[2]), settings, positive_index=1)
    scale = float(np.abs(a.score_map).max())
    assert scale > 1e-3
    np.testing.assert_allclose(m.score_map, a.score_map[:, ::-1], atol=1e-5 * scale)
    assert m.probability == pytest.approx(a.probability, abs=1e-6)
    # Without flip averaging the network itself is not mirror-symmetric.
    plain = DetectSettings(cam_output_stride=16, cam_scales=scales)
    a1 = camlib.cam_score_map(model, x[0], plain, 1).score_map
    m1 = camlib.cam_score_map(model, torch.flip(x[0], dims=[2]), plain, 1).score_map
    assert float(np.abs(m1 - a1[:, ::-1]).max()) > 1e-3 * scale


def _edge_scene(crossing: float) -> tuple[np.ndarray, np.ndarray, int]:
    """A photo with a sharp vertical edge (dark water left of x = 100, bright land right)
    and a smooth CAM that crosses 0 at x = ``crossing`` (a coarse, misplaced boundary)."""
    h, w, edge = 120, 200, 100
    rng = np.random.default_rng(0)
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, :edge] = (40, 60, 90)
    rgb[:, edge:] = (170, 160, 120)
    rgb = np.clip(rgb + rng.normal(0, 4, rgb.shape), 0, 255).astype(np.uint8)
    xs = np.arange(w, dtype=np.float64)
    score = np.tile((crossing - xs) / 20.0, (h, 1))
    return rgb, score, edge


def test_superpixel_refinement_moves_only_boundaries_onto_image_edges() -> None:
    # The CAM boundary 8 px off the edge, within a superpixel (~20 px here) of it.
    rgb, score, edge = _edge_scene(92.0)
    n_segments = 60
    refined = camlib.superpixel_refine(score, rgb, n_segments)
    assert refined.shape == score.shape and np.isfinite(refined).all()
    before, after = score >= 0, refined >= 0
    # Only boundaries change: pixels farther than a superpixel's size from the old boundary
    # keep their label (a superpixel that lies on one side keeps that side).
    cell = int(np.ceil(np.sqrt(score.size / n_segments)))
    dist = np.abs(np.arange(score.shape[1]) - 92.0)[None, :].repeat(score.shape[0], 0)
    far = dist > 2 * cell
    assert np.array_equal(before[far], after[far])
    assert (before != after).any()
    # ...and the new boundary follows the image edge at x = 100 better than the CAM's at 80.
    truth = np.zeros_like(before)
    truth[:, :edge] = True
    assert (after != truth).sum() < 0.5 * (before != truth).sum()
    # Traced at a photo resolution 5x the inference size, polygons stay within the photo.
    polys, mask = camlib.cam_polygons(refined, 1000, 600, min_area_fraction=0.0)
    assert polys and mask.shape == (600, 1000)
    for p in polys:
        pts = np.asarray(p.exterior)
        assert pts.min() >= 0 and pts[:, 0].max() <= 1000 and pts[:, 1].max() <= 600


def test_superpixel_refinement_through_cam_score_maps() -> None:
    model = _tiny_model("efficientnet_lite0", seed=4)
    x = torch.randint(0, 256, (1, 3, 96, 128), dtype=torch.uint8)
    settings = DetectSettings(cam_refine="superpixel", cam_superpixels=40)
    s = camlib.cam_score_maps(model, x, settings, positive_index=1)[0]
    plain = camlib.cam_score_maps(model, x, DetectSettings(), positive_index=1)[0]
    assert s.score_map.shape == (96, 128)  # refined at inference size
    assert s.probability == plain.probability  # refinement changes pixels, not the decision
    # Piecewise constant: far fewer distinct values than pixels.
    assert len(np.unique(s.score_map)) <= 60


def test_crf_refinement_snaps_to_the_image_edge() -> None:
    pytest.importorskip("pydensecrf.densecrf", reason="pydensecrf2 is not installed (extra: crf)")
    rgb, score, edge = _edge_scene(85.0)
    refined = camlib.crf_refine(score, rgb, threshold=0.0)
    assert refined.shape == score.shape and np.isfinite(refined).all()
    truth = np.zeros(score.shape, bool)
    truth[:, :edge] = True
    assert ((refined >= 0) != truth).sum() < 0.5 * ((score >= 0) != truth).sum()
    # Far from the boundary, confident pixels keep their side.
    assert (refined[:, :40] >= 0).all() and (refined[:, 160:] < 0).all()


def test_crf_without_its_extra_is_one_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """A runtime-only install has no pydensecrf2 (the optional ``crf`` extra): asking for the
    CRF refinement names the extra to install instead of failing with an ImportError."""
    monkeypatch.setitem(sys.modules, "pydensecrf", None)  # import fails as when absent
    monkeypatch.setitem(sys.modules, "pydensecrf.densecrf", None)
    rgb, score, _ = _edge_scene(85.0)
    with pytest.raises(ConfigError, match=r"pip install 'damagemap\[crf\]'"):
        camlib.crf_refine(score, rgb)


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("cam_output_stride", 4),
        ("cam_output_stride", 64),
        ("cam_scales", []),
        ("cam_scales", [0.0]),
        ("cam_scales", [1.0, 1.0]),
        ("cam_scales", [10.0]),
        ("cam_refine", "dense"),
        ("cam_superpixels", 1),
    ],
)
def test_cam_settings_are_validated(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"detect.{key}"):
        Settings.load(overrides={f"detect.{key}": value})


def test_cam_settings_load_from_overrides() -> None:
    s = Settings.load(
        overrides={
            "detect.cam_output_stride": 8,
            "detect.cam_scales": [0.75, 1, 1.25],
            "detect.cam_flip": True,
            "detect.cam_refine": "superpixel",
        }
    ).detect
    assert (s.cam_output_stride, s.cam_scales, s.cam_flip, s.cam_refine) == (
        8,
        [0.75, 1.0, 1.25],
        True,
        "superpixel",
    )
    d = DetectSettings()
    assert (d.cam_output_stride, d.cam_scales, d.cam_flip, d.cam_refine) == (
        32,
        [1.0],
        False,
        "none",
    )


def test_detect_with_finer_cam_settings(tmp_path: Path) -> None:
    """detect() runs the variants end to end: 2x finer grid, valid detections.json, masks."""
    from PIL import Image

    from damagemap import detect
    from damagemap.classify.modelfile import ModelMeta, save_model
    from damagemap.geo import feature, write_geojson
    from damagemap.ingest import PhotoRecord
    from damagemap.workdir import WorkDir

    model = _tiny_model("efficientnet_lite0", seed=5)
    meta = ModelMeta(
        "efficientnet_lite0", ["not_flooded", "flooded"], 1, 64, [0.5] * 3, [0.5] * 3, threshold=0.5
    )
    model_file = save_model(model, meta, tmp_path / "m.safetensors")
    photos = tmp_path / "photos"
    photos.mkdir()
    rng = np.random.default_rng(2)
    feats = []
    for name in ("a.jpg", "b.jpg"):
        Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(photos / name)
        rec = PhotoRecord(name, "ok", lat=30.0, lon=-91.0, width=128, height=96)
        feats.append(feature(None, rec.properties()))
    grids = {}
    for stride, refine in ((32, "none"), (16, "superpixel")):
        work = WorkDir(tmp_path / f"out{stride}")
        write_geojson(work.images_geojson, feats)
        settings = DetectSettings(
            model=str(model_file),
            long_side=128,
            threshold=0.0,  # every photo is damage: polygons are traced for both
            cam_output_stride=stride,
            cam_flip=stride == 16,
            cam_refine=refine,
            cam_superpixels=30,
            write_overlays=True,
            num_threads=1,
        )
        detect.detect(work, photos, settings)
        data = json.loads(work.detections_json.read_text())
        assert detect.validate_detections(data) == []
        assert data["model"]["cam"]["output_stride"] == stride
        assert data["model"]["cam"]["refine"] == refine
        grids[stride] = data["images"][0]["cam_grid"]
        for e in data["images"]:
            mask = np.asarray(Image.open(work.mask_png(e["image"])))
            assert mask.shape == (96, 128) and set(np.unique(mask)) <= {0, 255}
    assert grids[32] == [4, 3] and grids[16] == [8, 6]
