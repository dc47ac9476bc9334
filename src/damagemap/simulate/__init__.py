"""Simulated oblique flights over a procedural flooded landscape, with exact ground truth.

``simulate_flight(out_dir, FlightSpec(...))`` writes ``out_dir/images/*.jpg`` (with EXIF like
a real camera) and ``out_dir/truth/`` (cameras.json, footprints, flood extent, boundary,
per-photo flood masks); ``load_truth(sim_dir)`` reads the truth back for scoring.
"""

from damagemap.simulate.camera import Camera, look_rotation
from damagemap.simulate.flight import FlightSpec, SimulatedFlight, plan_flight, simulate_flight
from damagemap.simulate.truth import TrueCamera, Truth, load_truth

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
