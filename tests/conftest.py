"""Shared fixtures; ``tests/helpers.py`` holds the helpers (photo writers, CLI, digests).

The suite simulates ONE small flight (``small_flight``: helpers.SMALL_FLIGHT, 8 photos) and
runs the real pipeline on it ONCE (``small_run``: ``damagemap run`` with real SfM on true-mask
detections, then ``evaluate``), both per session. Tests read them and never write to them
(teardown checks that); a test that changes a run works on ``small_run_copy``.
"""

from __future__ import annotations

import logging
import os
import shutil
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import Result

sys.path.insert(0, str(Path(__file__).resolve().parent))

from damagemap.config import Settings  # noqa: E402
from damagemap.workdir import WorkDir  # noqa: E402
from helpers import (  # noqa: E402
    FAST_SFM,
    SHARED_DATA,
    SMALL_FLIGHT,
    invoke,
    make_photo,
    tree_digest,
    truth_detections,
)

#: A small flight over Baton Rouge: (lat, lon, alt) of three photos about 30 m apart.
BATON_ROUGE = [(30.4515, -91.1871, 300.0), (30.4518, -91.1868, 301.0), (30.4521, -91.1865, 302.5)]


# -- fuzzing (tests/test_fuzz.py, tests/test_faults.py) ----------------------------------------
# The default profile is the fixed-seed fast subset `make test` runs; the long run is
# `HYPOTHESIS_PROFILE=long .venv/bin/python -m pytest tests/test_fuzz.py` (more examples per
# test, and the `fuzz_long` tests; see docs/notes/robustness.md). Budgets: fuzz_helpers.budget().
try:
    from hypothesis import HealthCheck
    from hypothesis import settings as _hyp_settings

    _SLOW_OK = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture]
    _hyp_settings.register_profile(
        "fast", derandomize=True, deadline=None, max_examples=20, suppress_health_check=_SLOW_OK
    )
    _hyp_settings.register_profile(
        "long", derandomize=False, deadline=None, max_examples=400, suppress_health_check=_SLOW_OK
    )
    _hyp_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "fast"))
except ImportError:  # hypothesis is a dev extra; the fuzz modules skip without it
    pass


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """``fuzz_long`` tests run only when asked for (``-m fuzz_long`` or HYPOTHESIS_PROFILE=long)."""
    asked = "fuzz_long" in (config.getoption("markexpr") or "")
    if asked or os.environ.get("HYPOTHESIS_PROFILE") == "long":
        return
    skip = pytest.mark.skip(reason="long fuzz run: use -m fuzz_long (docs/notes/robustness.md)")
    for item in items:
        if "fuzz_long" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def settings() -> Settings:
    return Settings()


@pytest.fixture
def work(tmp_path: Path) -> WorkDir:
    return WorkDir(tmp_path / "out")


@pytest.fixture
def photo_dir(tmp_path: Path) -> Path:
    """Three GPS-tagged JPEGs, one second apart, in ``tmp_path/images``."""
    folder = tmp_path / "images"
    for i, (lat, lon, alt) in enumerate(BATON_ROUGE):
        make_photo(
            folder / f"IMG_{i:04d}.jpg", lat, lon, alt, time=f"2016:08:15 12:00:0{i}", seed=i
        )
    return folder


@pytest.fixture
def photo_factory(tmp_path: Path) -> Callable[..., Path]:
    """``photo_factory("a.jpg", lat, lon, ...)`` writes into ``tmp_path/images``."""

    def factory(name: str, *args: object, **kwargs: object) -> Path:
        return make_photo(tmp_path / "images" / name, *args, **kwargs)  # type: ignore[arg-type]

    return factory


@pytest.fixture
def shared_data() -> Path:
    """``../shared/data``; skips the test when the real data is not there."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data not available ({SHARED_DATA} is absent)")
    return SHARED_DATA


@pytest.fixture(autouse=True)
def _restore_logging() -> Iterator[None]:
    """The CLI points the damagemap logger at the runner's stderr; put it back afterwards."""
    logger = logging.getLogger("damagemap")
    saved = (logger.handlers[:], logger.level, logger.propagate)
    yield
    logger.handlers[:], logger.level, logger.propagate = saved[0], saved[1], saved[2]


# -- the suite's one simulated flight and its one real run ---------------------------------------


@dataclass(frozen=True)
class SmallFlight:
    """helpers.SMALL_FLIGHT simulated once per session; read it, never write to it."""

    sim: Path
    #: detections.json traced from the true flood masks (helpers.truth_detections).
    detections: Path
    #: Photos the true masks mark as damage.
    damage_photos: int
    #: tree_digest of ``sim/images`` right after simulating.
    photos: dict[str, str]

    @property
    def images(self) -> Path:
        return self.sim / "images"

    def run_args(self, out: Path, *extra: str) -> list[str]:
        """``run`` with the fast SfM settings and the true-mask detections (``extra`` before
        the command: global options such as ``--set``)."""
        det = str(self.detections)
        return [*FAST_SFM, *extra, "run", str(self.images), "--out", str(out), "--detections", det]

    def evaluate_args(self, out: Path) -> list[str]:
        truth = self.sim / "truth"
        flood, boundary = str(truth / "flood.geojson"), str(truth / "boundary.geojson")
        return ["evaluate", str(out), "--reference", flood, "--boundary", boundary]


@dataclass(frozen=True)
class SmallRun:
    """``damagemap run`` (real SfM) and ``evaluate`` on the session's flight, once."""

    flight: SmallFlight
    out: Path
    run: Result
    evaluate: Result

    @property
    def run_args(self) -> list[str]:
        return self.flight.run_args(self.out)


@pytest.fixture(scope="session")
def small_flight(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SmallFlight]:
    from damagemap.simulate import FlightSpec, simulate_flight

    root = tmp_path_factory.mktemp("small_flight")
    sim = root / "sim"
    simulate_flight(sim, FlightSpec(**SMALL_FLIGHT))  # type: ignore[arg-type]
    detections = root / "detections.json"
    damage = truth_detections(sim, detections)
    flight = SmallFlight(sim, detections, damage, tree_digest(sim / "images"))
    yield flight
    assert tree_digest(sim / "images") == flight.photos, "a test changed the shared photos"


def _run_digest(out: Path) -> dict[str, str]:
    # OUT/.lock holds the pid of the last command that locked it (one per process here).
    return {k: v for k, v in tree_digest(out).items() if k != ".lock"}


@pytest.fixture(scope="session")
def small_run(
    small_flight: SmallFlight, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[SmallRun]:
    out = tmp_path_factory.mktemp("small_run") / "out"
    run = invoke(*small_flight.run_args(out))
    # Without the run's --set: config.toml must keep recording them.
    evaluate = invoke(*small_flight.evaluate_args(out))
    shared = SmallRun(small_flight, out, run, evaluate)
    before = _run_digest(out)
    yield shared
    assert _run_digest(out) == before, "a test changed the shared run (use small_run_copy)"


@pytest.fixture
def small_run_copy(small_run: SmallRun, tmp_path: Path) -> Path:
    """A private copy of the shared run's OUT (``tmp_path/out``), free to change."""
    assert small_run.run.exit_code == 0, small_run.run.output
    out = tmp_path / "out"
    shutil.copytree(small_run.out, out, symlinks=True)
    return out
