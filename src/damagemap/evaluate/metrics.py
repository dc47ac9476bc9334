"""Evaluate, step 3: precision, recall, IoU and F1 of an estimate against the reference.

- **precision** (the paper's metric), inside the boundary B (everywhere without one):
  (a) GPS: share of the damage photos' GPS points inside the reference R;
  (b), (c): share of the estimated area inside R.
- Beyond the paper, measured within the area the used photos actually see (S, the union of
  the used footprints, clipped to B), because nothing outside S could have been found:
  **recall** = |E ∩ R ∩ S| / |R ∩ S|, **IoU** = |E ∩ R ∩ S| / |(E ∪ R) ∩ S| and **F1**.
  For (a), photos are the units: TP = damage photo whose GPS point is in R, FP = damage
  photo outside R, FN = photo classified as no damage whose GPS point is in R.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from damagemap.polygons import EMPTY


def _ratio(num: float, den: float) -> float | None:
    return None if den <= 0 else round(num / den, 6)


def area_metrics(
    estimate: BaseGeometry,
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
    seen: BaseGeometry,
) -> dict[str, Any]:
    """Precision inside the boundary; recall, IoU and F1 within the seen area (see module doc)."""
    est_b = estimate if boundary is None else estimate.intersection(boundary)
    seen_b = seen if boundary is None else seen.intersection(boundary)
    area = est_b.area
    tp = est_b.intersection(reference).area if area > 0 else 0.0
    ref_s = reference.intersection(seen_b)
    est_s = est_b.intersection(seen_b) if area > 0 else EMPTY
    tp_s = est_s.intersection(reference).area if not est_s.is_empty else 0.0
    ref_area = ref_s.area
    out: dict[str, Any] = {
        "precision": _ratio(tp, area),
        "recall": _ratio(tp_s, ref_area),
        "iou": _ratio(tp_s, est_s.area + ref_area - tp_s),
        "f1": _ratio(2 * tp_s, est_s.area + ref_area),
        "area_km2": round(area / 1e6, 6),
        "true_positive_km2": round(tp / 1e6, 6),
        "false_positive_km2": round((area - tp) / 1e6, 6),
        "reference_seen_km2": round(ref_area / 1e6, 6),
        "false_negative_km2": round((ref_area - tp_s) / 1e6, 6),
    }
    reasons = []
    if area <= 0:
        reasons.append("empty estimate inside the boundary: precision undefined")
    if ref_area <= 0:
        reasons.append(
            "the reference does not overlap the area the used photos see: recall undefined"
        )
    if reasons:
        out["reason"] = "; ".join(reasons)
    return out


def point_metrics(
    damage_points: list[BaseGeometry],
    other_points: list[BaseGeometry],
    reference: BaseGeometry,
    boundary: BaseGeometry | None,
) -> dict[str, Any]:
    """Estimate (a): photos as units, GPS point inside the reference or not."""

    def inside(points: list[BaseGeometry], region: BaseGeometry) -> np.ndarray:
        if not points:
            return np.zeros(0, dtype=bool)
        return np.asarray(shapely.intersects(region, np.array(points, dtype=object)), dtype=bool)

    if boundary is not None:
        damage_points = [
            p for p, ok in zip(damage_points, inside(damage_points, boundary), strict=True) if ok
        ]
        other_points = [
            p for p, ok in zip(other_points, inside(other_points, boundary), strict=True) if ok
        ]
    tp = int(inside(damage_points, reference).sum())
    fp = len(damage_points) - tp
    fn = int(inside(other_points, reference).sum())
    out: dict[str, Any] = {
        "precision": _ratio(tp, tp + fp),
        "recall": _ratio(tp, tp + fn),
        "iou": _ratio(tp, tp + fp + fn),
        "f1": _ratio(2 * tp, 2 * tp + fp + fn),
        "points": len(damage_points),
        "true_positive": tp,
        "false_positive": fp,
        "false_negative": fn,
    }
    if not damage_points:
        out["reason"] = "no damage photo with a GPS point inside the boundary: precision undefined"
    return out
