"""Shared fixtures. ``tests/helpers.py`` holds the photo writer (``make_photo``)."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from damagemap.config import Settings  # noqa: E402
from damagemap.workdir import WorkDir  # noqa: E402
from helpers import SHARED_DATA, make_photo  # noqa: E402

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
