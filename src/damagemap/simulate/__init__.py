"""Simulated oblique flights over a procedural flooded landscape, with exact ground truth.

``simulate_flight(out_dir, FlightSpec(...))`` writes ``out_dir/images/*.jpg`` (with EXIF like
a real camera) and ``out_dir/truth/`` (cameras.json, footprints, flood extent, boundary,
per-photo flood masks); ``load_truth(sim_dir)`` reads the truth back for scoring.

The names below load their module on first use, so ``damagemap --help`` and every command
that registers ``damagemap simulate`` do not pay for the renderer's imports (scipy, pyproj).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from damagemap.simulate.camera import Camera, look_rotation
    from damagemap.simulate.flight import FlightSpec, SimulatedFlight, plan_flight, simulate_flight
    from damagemap.simulate.truth import TrueCamera, Truth, load_truth

#: Public name -> the submodule that defines it.
_EXPORTS = {
    "Camera": "camera",
    "look_rotation": "camera",
    "FlightSpec": "flight",
    "SimulatedFlight": "flight",
    "plan_flight": "flight",
    "simulate_flight": "flight",
    "TrueCamera": "truth",
    "Truth": "truth",
    "load_truth": "truth",
}

__all__ = [
    "Camera",
    "FlightSpec",
    "SimulatedFlight",
    "TrueCamera",
    "Truth",
    "load_truth",
    "look_rotation",
    "plan_flight",
    "simulate_flight",
]


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value
