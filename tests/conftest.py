"""Shared fixtures. ``tests/helpers.py`` holds the photo writer (``make_photo``)."""

from __future__ import annotations

import logging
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
