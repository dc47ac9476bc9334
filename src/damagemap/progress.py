"""Progress bars and logging shared by every stage (the CLI sets the verbosity once)."""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")

_state = {"quiet": False}
log = logging.getLogger("damagemap")


def configure(verbose: bool = False, quiet: bool = False) -> None:
    """Set the log level and whether progress bars are drawn."""
    _state["quiet"] = quiet
    level = logging.DEBUG if verbose else (logging.WARNING if quiet else logging.INFO)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(
        logging.Formatter("%(message)s" if not verbose else "%(levelname)s %(name)s: %(message)s")
    )
    root = logging.getLogger("damagemap")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False


def is_quiet() -> bool:
    return _state["quiet"]


def track(
    items: Iterable[T], desc: str, total: int | None = None, unit: str = "photo"
) -> Iterator[T]:
    """Iterate with a progress bar on stderr (hidden with --quiet)."""
    yield from tqdm(
        items,
        desc=desc,
        total=total,
        unit=unit,
        disable=_state["quiet"],
        leave=False,
        file=sys.stderr,
    )
