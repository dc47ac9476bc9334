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

Pixel convention (``detections.json``): x right, y down, origin at the top-left *corner* of
the stored image as PIL loads it without applying the EXIF orientation; pixel (col, row)
covers [col, col+1) x [row, row+1). Traced vertices are the centres of boundary pixels, i.e.
``(col + 0.5, row + 0.5)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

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
