"""The demo command: registration, the georeference error against the simulator's truth,
and (opt-in, minutes) the whole demo end to end."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from click.testing import CliRunner

from damagemap.cli import cli
from damagemap.demo import choose_pixel_threshold, georeference_error, print_summary
from damagemap.errors import InputError
from damagemap.geo import feature, write_geojson
from damagemap.workdir import WorkDir


def test_demo_is_a_command() -> None:
    result = CliRunner().invoke(cli, ["demo", "--help"])
    assert result.exit_code == 0, result.output
    assert "--open" in result.output and "--out" in result.output


def test_demo_rejects_bad_budget(tmp_path: Path) -> None:
    result = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "d"), "--train-budget", "0"])
    assert result.exit_code == 2 and "--train-budget" in result.output


def _table(rows: dict[str, tuple[float, float]]) -> dict[str, dict[str, float]]:
    return {t: {"precision": p, "recall": r} for t, (p, r) in rows.items()}


def test_pixel_threshold_is_the_f1_optimum() -> None:
    # Precision rises and recall falls with the threshold; F1 peaks at 0.5, while the most
    # precise threshold with recall >= 0.7 would be 0.9.
    table = _table({"0.1": (0.60, 0.98), "0.5": (0.90, 0.90), "0.9": (0.99, 0.72)})
    choice = choose_pixel_threshold(table)
    assert choice["pixel_threshold"] == 0.5
    assert choice["scores"]["precision"] == 0.90 and choice["scores"]["f1"] == 0.9
    assert choice["rule"] == "max pooled pixel F1"
    # A precision-weighted F-beta moves to the stricter threshold, a recall-weighted one down.
    assert choose_pixel_threshold(table, beta=0.25)["pixel_threshold"] == 0.9
    assert choose_pixel_threshold(table, beta=4.0)["pixel_threshold"] == 0.1


def test_pixel_threshold_ties_go_to_the_more_precise_threshold() -> None:
    table = _table({"0.3": (0.8, 0.9), "0.6": (0.9, 0.8)})  # equal F1
    assert choose_pixel_threshold(table)["pixel_threshold"] == 0.6


def test_pixel_threshold_needs_scores() -> None:
    with pytest.raises(InputError, match="no pixel scores"):
        choose_pixel_threshold({})
    with pytest.raises(ValueError, match="beta"):
        choose_pixel_threshold(_table({"0.5": (0.9, 0.9)}), beta=0.0)


def _result(method: str) -> dict[str, object]:
    m = {"precision": 0.9, "recall": 0.7, "iou": 0.65}
    return {
        "timings_s": {"total": 200.0},
        "run": {
            "photos": 24,
            "with_gps": 24,
            "georeferenced": 24,
            "used": 23,
            "classified_damage": 12,
            "metrics": {"gps": {"precision": 0.5}, "footprints": {"precision": 0.3}, "cam": m},
        },
        "reasons": {},
        "classifier": {"base": "ImageNet", "photos": 72, "cached": True},
        "method": method,
        "segmenter": {"base": "LR-ASPP", "photos": 72, "cached": True}
        if method == "segment"
        else None,
        "pixel_threshold": (
            {
                "rule": "max pooled pixel F1 on the calibration flight",
                "pixel_threshold": 0.25,
                "scores": {"precision": 0.96, "recall": 0.95},
            }
            if method == "segment"
            else None
        ),
        "cam_estimate": {"precision": 0.55, "recall": 0.77, "iou": 0.46}
        if method == "segment"
        else None,
        "georeference_error": {
            "photos": 23,
            "camera_position_m": {"median": 1.6, "max": 4.2},
            "footprint_iou": {"median": 0.99, "max": 1.0},
            "footprint_centroid_m": {"median": 3.3, "max": 9.0},
        },
        "map": "/x/map.html",
        "figures": "/x/figures",
    }


def test_summary_prints_the_papers_three_estimates_and_the_cam_one_with_segment(
    capsys: pytest.CaptureFixture[str],
) -> None:
    print_summary(_result("segment"))
    out = capsys.readouterr().out
    for label in ("(a) GPS tags", "(b) footprints", "(c) SfM + segment", "SfM + CAM (the paper's)"):
        assert label in out, label
    assert "pixel threshold 0.25: max pooled pixel F1 on the calibration flight" in out
    assert "55.0%" in out and "90.0%" in out  # the CAM estimate and the segment one


def test_summary_with_cam_prints_three_estimates(capsys: pytest.CaptureFixture[str]) -> None:
    print_summary(_result("cam"))
    out = capsys.readouterr().out
    assert "(c) SfM + CAM" in out and "SfM + segment" not in out and "the paper's" not in out
    assert "pixel threshold" not in out


@pytest.fixture(scope="module")
def tiny_flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from damagemap.simulate import FlightSpec, simulate_flight

    root = tmp_path_factory.mktemp("tiny")
    simulate_flight(
        root, FlightSpec(seed=3, images=3, width=160, ground_resolution_m=4.0, agl_m=300.0)
    )
    return root


def test_georeference_error_is_zero_for_the_true_georeference(
    tiny_flight: Path, tmp_path: Path
) -> None:
    from damagemap.simulate import load_truth

    truth = load_truth(tiny_flight)
    frame = truth.frame
    work = WorkDir(tmp_path / "run")
    feats = []
    for i, (image, fp) in enumerate(sorted(truth.footprints().items())):
        cam = truth.camera(image)
        status = "used" if i < 2 else "too_large"
        feats.append(
            feature(
                frame.geometry_to_wgs84(fp),
                {
                    "image": image,
                    "status": status,
                    "crs": frame.crs_name,
                    "camera_local": [float(v) for v in cam.center_local],
                },
            )
        )
    write_geojson(work.footprints_geojson, feats)
    err = georeference_error(work.root, tiny_flight)
    assert err["photos"] == 2
    assert err["camera_position_m"]["max"] == pytest.approx(0.0, abs=0.01)
    assert err["footprint_iou"]["median"] == pytest.approx(1.0, abs=1e-3)
    assert err["footprint_centroid_m"]["max"] == pytest.approx(0.0, abs=0.05)


@pytest.mark.slow
@pytest.mark.skipif(
    not os.environ.get("DAMAGEMAP_RUN_DEMO"),
    reason="the full demo takes minutes: .ci/run runs it through `make demo` (runtime-only install) and tests/test_demo_output.py checks its outputs; set DAMAGEMAP_RUN_DEMO=1 to run it here too",
)
def test_demo_end_to_end(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli, ["demo", "--out", str(tmp_path / "demo"), "--train-budget", "60", "--epochs", "3"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "demo" / "demo.json").read_text())
    assert Path(summary["map"]).is_file()
    assert summary["run"]["used"] > 0
    assert "cam" in summary["run"]["metrics"]


def test_pixel_table_scores_a_segmenter_on_a_simulated_flight(
    tiny_flight: Path, tmp_path: Path
) -> None:
    import torch

    from damagemap.classify import segment, segmenter
    from damagemap.classify.modelfile import save_model
    from damagemap.demo import pixel_table
    from test_segment import seg_meta

    torch.manual_seed(0)
    model = segmenter.FloodSegmenter("efficientnet_lite0").eval()
    with torch.no_grad():  # pixel probabilities spread over (0, 1)
        model.cls_low.bias.fill_(0.0)
        model.cls_low.weight.normal_(0, 2.0)
    meta = seg_meta(input_size=96)  # threshold 0: every photo passes the gate
    path = save_model(model, meta, tmp_path / "seg.safetensors")
    threads = torch.get_num_threads()
    out = pixel_table(path, tiny_flight)
    assert torch.get_num_threads() == threads  # the demo's 1 thread is not left behind
    assert out["photos"] == 3 and out["photo"]["n"] == 3
    table = out["gated_by_pixel_threshold"]
    assert list(table) == [str(t) for t in segment.PIXEL_THRESHOLDS]
    recalls = [table[t]["recall"] for t in table]
    assert all(0.0 <= v <= 1.0 for row in table.values() for v in row.values())
    # A stricter threshold marks a subset of the pixels: recall never rises.
    assert all(a >= b for a, b in zip(recalls, recalls[1:], strict=False))
    assert recalls[0] > recalls[-1]
