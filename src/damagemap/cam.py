"""Class activation maps -> binary masks -> polygons, all in full-resolution pixel space.

CAM (Zhou et al. 2016; the paper's appendix): with the last feature map f_k(x, y) and the
linear head's weights w_k^c, ``M_c(x, y) = sum_k w_k^c f_k(x, y)``. Because the network pools
by the spatial mean, ``logit_c = mean_xy M_c(x, y) + b_c`` exactly. For a two-logit (softmax)
head the map of the positive class against the other is built from the difference of the two
weight rows, so ``mean M + (b_pos - b_neg)`` is the logit difference whose sign is the
decision (softmax probability = sigmoid of it).

Mask: ``M_c >= threshold`` (the paper: 0) after bilinear upsampling of M_c to the photo's
full resolution. Polygons: ``cv2.findContours`` (Suzuki-Abe border following) with the
two-level hierarchy (outer borders and their holes; islands inside holes come out as outer
borders again), specks below a minimum area dropped, each ring simplified by Douglas-Peucker.

Finer variants (:func:`cam_score_maps`, settings ``detect.cam_*``): the backbone at output
stride 16 or 8 (dilated last stage(s), same weights: a test-time change for a model trained
at stride 32), multi-scale and horizontal-flip averaging (each pass's CAM mapped back onto
the photo and averaged; the probability is the softmax of the passes' mean logits, and the
mean of each pass's CAM plus the bias is that pass's logit difference), and a refinement of
the averaged map: ``superpixel`` (the mean score within each SLIC superpixel, so boundaries
follow image edges) or ``crf`` (a fully connected CRF, Kraehenbuehl and Koltun 2011, through
``pydensecrf2``, on the per-pixel probability ``sigmoid(M - threshold)``).

Pixel convention (``detections.json``): x right, y down, origin at the top-left *corner* of
the stored image as PIL loads it without applying the EXIF orientation; pixel (col, row)
covers [col, col+1) x [row, row+1). Traced vertices are the centres of boundary pixels, i.e.
``(col + 0.5, row + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import numpy.typing as npt

from damagemap.errors import ConfigError

if TYPE_CHECKING:
    import torch

    from damagemap.classify.backbones import FloodClassifier
    from damagemap.config import DetectSettings

FloatArray = npt.NDArray[np.floating[Any]]
Ring = list[list[float]]


@dataclass
class PolygonPx:
    """A polygon in pixel coordinates (``detections.json``'s ``{"exterior", "holes"}``)."""

    exterior: Ring
    holes: list[Ring]

    def to_json(self) -> dict[str, Any]:
        return {"exterior": self.exterior, "holes": self.holes}


def cam_weights(
    weight: FloatArray, bias: FloatArray, positive_index: int
) -> tuple[FloatArray, float]:
    """Weight vector and bias whose CAM matches the decision of the head.

    One logit (weight (1, K)): that row. Two or more logits: the positive row minus the
    strongest other row would depend on the input, so for exactly two logits the difference
    of the rows is used (exact: the logit difference decides softmax), and for more classes
    the positive row alone (the paper's M_c).
    """
    weight = np.asarray(weight, dtype=np.float64)
    bias = np.asarray(bias, dtype=np.float64).reshape(-1)
    if weight.ndim != 2:
        raise ValueError("head weight must be (classes, features)")
    if weight.shape[0] == 2:
        other = 1 - positive_index
        return weight[positive_index] - weight[other], float(bias[positive_index] - bias[other])
    return weight[positive_index], float(bias[positive_index])


def class_activation_map(features: FloatArray, w: FloatArray) -> FloatArray:
    """``M(y, x) = sum_k w_k f_k(y, x)`` for a feature map (K, h, w) and weights (K,)."""
    f = np.asarray(features, dtype=np.float64)
    if f.ndim != 3 or f.shape[0] != len(w):
        raise ValueError(f"features {f.shape} do not match weights {np.shape(w)}")
    return np.tensordot(np.asarray(w, dtype=np.float64), f, axes=(0, 0))


def upsample(cam: FloatArray, width: int, height: int) -> npt.NDArray[np.float32]:
    """Bilinear upsampling of a CAM grid to ``width`` x ``height`` (cell centres aligned)."""
    out = cv2.resize(
        np.asarray(cam, dtype=np.float32), (int(width), int(height)), interpolation=cv2.INTER_LINEAR
    )
    return np.asarray(out, dtype=np.float32)


def cam_mask(
    cam: FloatArray, width: int, height: int, threshold: float = 0.0
) -> npt.NDArray[np.uint8]:
    """Binary mask (0/1, uint8) of ``M >= threshold`` at full resolution."""
    return (upsample(cam, width, height) >= threshold).astype(np.uint8)


@dataclass
class CamPass:
    """One forward pass of :func:`cam_score_maps`: its CAM grid and logit difference.

    ``grid`` is in the photo's orientation (un-flipped), at the pass's own feature-map size;
    ``mean(grid) + bias == logit`` (the CAM identity, per pass).
    """

    scale: float
    flipped: bool
    grid: npt.NDArray[np.float64]
    #: The network's logit difference for this pass (what ``mean(grid) + bias`` equals).
    logit: float
    #: The network's logits (float32) and the CAM bias (``cam_weights``).
    logits: npt.NDArray[np.float32]
    bias: float


@dataclass
class CamScore:
    """What :func:`cam_score_maps` returns per photo.

    ``score_map`` is the CAM to threshold at ``detect.cam_threshold`` after bilinear
    upsampling to the photo's resolution (:func:`cam_polygons`): the raw feature grid when a
    single pass and no refinement are asked (the paper's CAM, exactly as before), else a map
    at inference size (the averaged passes, refined).
    """

    probability: float
    #: Mean over the passes of ``mean(grid) + bias``: the logit difference the CAM
    #: decomposes (equal to the network's, up to float rounding, by the CAM identity).
    logit: float
    score_map: npt.NDArray[np.float32]
    #: (width, height) of the feature grid at scale 1 (cells of ``output_stride`` pixels).
    grid: tuple[int, int]
    output_stride: int
    passes: list[CamPass] = field(default_factory=list)


def _resize_batch(images: torch.Tensor, scale: float) -> torch.Tensor:
    """uint8 (N, 3, H, W) scaled by ``scale`` (bilinear, antialiased when shrinking) to float
    RGB in [0, 1] (what :meth:`FloodClassifier.normalize` takes). Not rounded back to uint8,
    which would break the mirror symmetry of the resampling at rounding ties."""
    import torch

    h, w = images.shape[-2:]
    size = (max(32, round(h * scale)), max(32, round(w * scale)))
    out = torch.nn.functional.interpolate(
        images.float() / 255.0, size=size, mode="bilinear", align_corners=False, antialias=scale < 1
    )
    return out.clamp(0.0, 1.0)


def superpixel_refine(
    score: FloatArray, rgb: npt.NDArray[np.uint8], n_segments: int, compactness: float = 10.0
) -> npt.NDArray[np.float32]:
    """Mean of ``score`` (H, W) within each SLIC superpixel of ``rgb`` (H, W, 3).

    Superpixels entirely on one side of the threshold keep their side; those straddling a
    boundary take the side of their mean, so the boundary moves onto image edges.
    """
    from skimage.segmentation import slic

    score = np.asarray(score, dtype=np.float64)
    if score.shape != rgb.shape[:2]:
        raise ValueError(f"score map {score.shape} and image {rgb.shape[:2]} differ in size")
    labels = slic(
        rgb, n_segments=n_segments, compactness=compactness, start_label=0, channel_axis=-1
    )
    sums = np.bincount(labels.ravel(), weights=score.ravel())
    counts = np.bincount(labels.ravel())
    means = sums / np.maximum(counts, 1)
    return np.asarray(means[labels], dtype=np.float32)


def crf_refine(
    score: FloatArray,
    rgb: npt.NDArray[np.uint8],
    threshold: float = 0.0,
    iterations: int = 5,
) -> npt.NDArray[np.float32]:
    """Dense CRF (``pydensecrf2``) on ``p = sigmoid(score - threshold)``; returns
    ``threshold + log(Q_fg / Q_bg)``, so ``>= threshold`` is the CRF's MAP foreground.

    Kernels at inference size (the DeepLab defaults scaled to a ~450 px image): a smoothness
    Gaussian (3 px, weight 3) and an appearance kernel (60 px, 10 RGB levels, weight 5).
    """
    try:
        import pydensecrf.densecrf as dcrf
        from pydensecrf.utils import unary_from_softmax
    except ImportError:
        raise ConfigError(
            "detect.cam_refine = crf needs the pydensecrf2 package "
            "(pip install 'damagemap[crf]', or pip install pydensecrf2; it compiles C++)"
        ) from None
    score = np.asarray(score, dtype=np.float64)
    h, w = score.shape
    if rgb.shape[:2] != (h, w):
        raise ValueError(f"score map {score.shape} and image {rgb.shape[:2]} differ in size")
    p = 1.0 / (1.0 + np.exp(-np.clip(score - threshold, -30, 30)))
    p = np.clip(p, 1e-4, 1 - 1e-4)
    probs = np.stack([1 - p, p]).astype(np.float32)
    crf = dcrf.DenseCRF2D(w, h, 2)
    crf.setUnaryEnergy(np.ascontiguousarray(unary_from_softmax(probs)))
    crf.addPairwiseGaussian(sxy=3, compat=3)
    crf.addPairwiseBilateral(sxy=60, srgb=10, rgbim=np.ascontiguousarray(rgb), compat=5)
    q = np.asarray(crf.inference(iterations), dtype=np.float64).reshape(2, h, w)
    q = np.clip(q, 1e-6, None)
    return np.asarray(threshold + np.log(q[1] / q[0]), dtype=np.float32)


def cam_passes(
    model: FloodClassifier,
    images: torch.Tensor,
    output_stride: int,
    scales: list[float],
    flip: bool,
    positive_index: int,
) -> list[list[CamPass]]:
    """The forward passes of :func:`cam_score_maps` (per photo: one per scale, and per flip).

    ``images``: uint8 RGB (N, 3, H, W) at inference size, on the model's device. The model is
    switched to ``output_stride`` in place (cheap, reversible).
    """
    import torch

    if images.ndim != 4 or images.shape[1] != 3 or images.dtype != torch.uint8:
        raise ValueError("images must be uint8 (N, 3, H, W)")
    model.set_output_stride(output_stride)
    w_cam, b_cam = cam_weights(
        model.head.weight.detach().float().cpu().numpy(),
        model.head.bias.detach().float().cpu().numpy(),
        positive_index,
    )
    n = images.shape[0]
    passes: list[list[CamPass]] = [[] for _ in range(n)]
    with torch.no_grad():
        for scale in scales:
            x = images if scale == 1.0 else _resize_batch(images, scale)
            for flipped in (False, True) if flip else (False,):
                xi = torch.flip(x, dims=[3]) if flipped else x
                logits, feats = model.forward_with_features(xi)
                logits = logits.float()
                diff = _logit_difference(logits, positive_index)
                logits_np = logits.cpu().numpy()
                feats_np = feats.float().cpu().numpy()
                for i in range(n):
                    g = np.asarray(class_activation_map(feats_np[i], w_cam), np.float64)
                    if flipped:
                        g = np.ascontiguousarray(g[:, ::-1])
                    passes[i].append(
                        CamPass(float(scale), flipped, g, float(diff[i]), logits_np[i], b_cam)
                    )
    return passes


def combine_passes(
    passes: list[CamPass],
    rgb: npt.NDArray[np.uint8],
    refine: str,
    positive_index: int,
    output_stride: int,
    superpixels: int = 300,
    threshold: float = 0.0,
) -> CamScore:
    """Average one photo's passes into a :class:`CamScore` and refine it.

    ``rgb``: the photo (H, W, 3) at inference size (the refinement follows its edges). One
    grid size (one scale, with or without flip) and no refinement: averaged on the feature
    grid (a single pass is the paper's CAM unchanged); otherwise each pass is upsampled to
    H x W first.
    """
    import torch

    if not passes:
        raise ValueError("no passes to combine")
    h, w = rgb.shape[:2]
    same_grid = all(p.grid.shape == passes[0].grid.shape for p in passes)
    score: npt.NDArray[np.float32]
    if refine == "none" and same_grid:
        score = np.asarray(np.mean([p.grid for p in passes], axis=0), dtype=np.float32)
    else:
        score = np.asarray(np.mean([upsample(p.grid, w, h) for p in passes], axis=0), np.float32)
    if refine == "superpixel":
        score = superpixel_refine(score, rgb, superpixels)
    elif refine == "crf":
        score = crf_refine(score, rgb, threshold)
    elif refine != "none":
        raise ConfigError(f"unknown detect.cam_refine {refine!r} (none, superpixel or crf)")
    logits = torch.from_numpy(np.stack([p.logits for p in passes]))
    mean_logits = logits[0] if len(passes) == 1 else logits.mean(dim=0)
    probability = float(torch.softmax(mean_logits[None], dim=1)[0, positive_index])
    unit = next((p for p in passes if p.scale == 1.0 and not p.flipped), passes[0])
    return CamScore(
        probability=probability,
        logit=float(np.mean([p.grid.mean() for p in passes]) + passes[0].bias),
        score_map=score,
        grid=(int(unit.grid.shape[1]), int(unit.grid.shape[0])),
        output_stride=output_stride,
        passes=passes,
    )


def cam_score_maps(
    model: FloodClassifier,
    images: torch.Tensor,
    settings: DetectSettings,
    positive_index: int,
) -> list[CamScore]:
    """Probability and CAM score map of each photo of a batch, with the ``detect.cam_*``
    variants: output stride, scales, flip averaging, refinement.

    ``images``: uint8 RGB (N, 3, H, W) at inference size, on the model's device. The model is
    switched to ``settings.cam_output_stride`` in place. With the default settings (stride
    32, scales [1], no flip, no refinement) this is exactly the paper's CAM.
    """
    passes = cam_passes(
        model,
        images,
        settings.cam_output_stride,
        list(settings.cam_scales),
        settings.cam_flip,
        positive_index,
    )
    rgb = images.permute(0, 2, 3, 1).cpu().numpy() if settings.cam_refine != "none" else None
    blank = np.zeros((images.shape[2], images.shape[3], 3), np.uint8)
    return [
        combine_passes(
            ps,
            np.ascontiguousarray(rgb[i]) if rgb is not None else blank,
            settings.cam_refine,
            positive_index,
            settings.cam_output_stride,
            settings.cam_superpixels,
            settings.cam_threshold,
        )
        for i, ps in enumerate(passes)
    ]


def _logit_difference(logits: torch.Tensor, positive_index: int) -> npt.NDArray[np.float64]:
    """Per photo, the quantity the CAM decomposes: the logit difference for two logits, the
    positive logit otherwise (``mean M + b``, see :func:`cam_weights`)."""
    lg = logits.detach().cpu().double().numpy()
    if lg.shape[1] == 2:
        return lg[:, positive_index] - lg[:, 1 - positive_index]
    if lg.shape[1] == 1:
        return lg[:, 0]
    return lg[:, positive_index]


def cam_score_map(
    model: FloodClassifier,
    image: torch.Tensor,
    settings: DetectSettings,
    positive_index: int,
) -> CamScore:
    """:func:`cam_score_maps` for one uint8 (3, H, W) photo."""
    return cam_score_maps(model, image[None], settings, positive_index)[0]


def _ring(contour: Any, tolerance: float) -> Ring | None:
    if tolerance > 0:
        contour = cv2.approxPolyDP(contour, tolerance, True)
    pts = contour.reshape(-1, 2).astype(np.float64) + 0.5
    if len(pts) < 3:
        return None
    return [[float(x), float(y)] for x, y in pts]


def mask_to_polygons(
    mask: npt.NDArray[Any], min_area_px: float = 0.0, simplify_tolerance_px: float = 2.0
) -> list[PolygonPx]:
    """Trace a binary mask into polygons with holes (Suzuki-Abe, ``cv2.RETR_CCOMP``).

    Outer borders whose area (contour area + half the border, roughly the pixel count) is
    below ``min_area_px`` are dropped; holes below it are filled.
    """
    m = (np.asarray(mask) > 0).astype(np.uint8)
    if not m.any():
        return []
    contours, hierarchy = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    if hierarchy is None:
        return []
    hier = hierarchy[0]
    out: list[PolygonPx] = []

    def area(c: Any) -> float:
        # The contour runs through boundary pixel centres; add half a pixel of border.
        return float(cv2.contourArea(c)) + 0.5 * float(cv2.arcLength(c, True)) + 1.0

    for i, c in enumerate(contours):
        if hier[i][3] != -1:  # a hole: handled with its parent
            continue
        if area(c) < min_area_px:
            continue
        ext = _ring(c, simplify_tolerance_px)
        if ext is None:
            continue
        holes: list[Ring] = []
        child = hier[i][2]
        while child != -1:
            hc = contours[child]
            # Holes are traced around the zero pixels' surrounding foreground; their area
            # (minus the border) approximates the hole's pixel count.
            if float(cv2.contourArea(hc)) - 0.5 * float(cv2.arcLength(hc, True)) >= max(
                min_area_px, 1.0
            ):
                ring = _ring(hc, simplify_tolerance_px)
                if ring is not None:
                    holes.append(ring)
            child = hier[child][0]
        out.append(PolygonPx(ext, holes))
    return out


def polygons_to_mask(
    polygons: list[dict[str, Any]] | list[PolygonPx], width: int, height: int
) -> npt.NDArray[np.uint8]:
    """Rasterise polygons (pixel-corner convention) to a 0/255 mask of ``height`` x ``width``.

    Exteriors are filled, then holes cleared, polygon by polygon from the largest, so a polygon
    inside another polygon's hole stays filled.
    """
    mask = np.zeros((int(height), int(width)), dtype=np.uint8)

    def ext_area(poly: dict[str, Any] | PolygonPx) -> float:
        ring = poly.exterior if isinstance(poly, PolygonPx) else poly["exterior"]
        return abs(float(cv2.contourArea(np.asarray(ring, dtype=np.float32))))

    # Largest first: an island inside another polygon's hole is smaller than that polygon,
    # so clearing the hole never erases the island.
    for poly in sorted(polygons, key=ext_area, reverse=True):
        ext = poly.exterior if isinstance(poly, PolygonPx) else poly["exterior"]
        holes = poly.holes if isinstance(poly, PolygonPx) else poly.get("holes", [])
        pts = np.round(np.asarray(ext, dtype=np.float64) - 0.5).astype(np.int32)
        cv2.fillPoly(mask, [pts], 255)
        for h in holes:
            hp = np.round(np.asarray(h, dtype=np.float64) - 0.5).astype(np.int32)
            # Hole rings run through the foreground pixels around the hole; clearing the
            # inside only (not the ring itself) keeps those pixels.
            hole = np.zeros_like(mask)
            cv2.fillPoly(hole, [hp], 255)
            cv2.polylines(hole, [hp], True, 0, 1)
            mask[hole > 0] = 0
    return mask


def cam_polygons(
    cam: FloatArray,
    width: int,
    height: int,
    threshold: float = 0.0,
    min_area_fraction: float = 0.001,
    simplify_tolerance_px: float = 2.0,
) -> tuple[list[PolygonPx], npt.NDArray[np.uint8]]:
    """CAM grid -> (polygons, 0/255 mask rasterised from those polygons) at full resolution."""
    mask = cam_mask(cam, width, height, threshold)
    polys = mask_to_polygons(mask, min_area_fraction * width * height, simplify_tolerance_px)
    return polys, polygons_to_mask(polys, width, height)


def overlay(
    image: npt.NDArray[np.uint8],
    full_size: tuple[int, int],
    cam: FloatArray,
    polygons: list[PolygonPx],
    probability: float,
    is_damage: bool,
    max_width: int = 1800,
) -> npt.NDArray[np.uint8]:
    """Photo | CAM heat map | traced polygons side by side (BGR, for cv2.imwrite), like the
    paper's Figure 1. ``image`` is RGB (H, W, 3) at any scale of the photo whose full
    resolution is ``full_size`` = (width, height); polygons are in full-resolution pixels."""
    full_w, full_h = full_size
    sw = max(1, min(image.shape[1], max_width // 3))
    sh = max(1, round(sw * full_h / full_w))
    scale = sw / full_w
    photo = cv2.cvtColor(
        cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA), cv2.COLOR_RGB2BGR
    )
    m = upsample(cam, sw, sh)
    # Symmetric colour scale around 0, the mask threshold: red = damage evidence, blue = against.
    lim = float(np.abs(m).max()) or 1.0
    heat = cv2.applyColorMap(
        np.clip((m / lim + 1) * 127.5, 0, 255).astype(np.uint8), cv2.COLORMAP_JET
    )
    heat = cv2.addWeighted(photo, 0.45, heat, 0.55, 0)
    traced = photo.copy()
    if polygons:
        fill = traced.copy()
        for p in polygons:
            pts = (np.asarray(p.exterior) * scale).astype(np.int32)
            cv2.fillPoly(fill, [pts], (255, 160, 0))
        traced = cv2.addWeighted(traced, 0.6, fill, 0.4, 0)
        for p in polygons:
            cv2.polylines(
                traced, [(np.asarray(p.exterior) * scale).astype(np.int32)], True, (0, 255, 255), 2
            )
            for hole in p.holes:
                cv2.polylines(
                    traced, [(np.asarray(hole) * scale).astype(np.int32)], True, (0, 0, 255), 1
                )
    label = f"p(flood)={probability:.2f} {'DAMAGE' if is_damage else 'no damage'}"
    for panel, text in ((photo, label), (heat, "CAM"), (traced, f"{len(polygons)} polygon(s)")):
        cv2.putText(panel, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(
            panel, text, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA
        )
    return np.hstack([photo, heat, traced])
