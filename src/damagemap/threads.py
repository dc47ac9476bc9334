"""Independent units of work in threads of this process: results in the order given.

Threads, not processes: the heavy parts (COLMAP, torch) release the GIL, so two units use two
cores, and a unit's error arrives as its own exception. The threads are daemons: COLMAP's
calls cannot be stopped, so Ctrl-C ends the process at once (:func:`exit_at_once_on_interrupt`)
instead of waiting for them; what an interrupted unit leaves is a temporary that the rerun
removes (every output is written atomically).
"""

from __future__ import annotations

import atexit
import contextlib
import contextvars
import os
import queue
import sys
import threading
from collections.abc import Callable, Sequence
from typing import TypeVar, cast

T = TypeVar("T")
R = TypeVar("R")


def exit_at_once(code: int) -> None:
    """End the process now (no interpreter teardown under native threads still running)."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def exit_at_once_on_interrupt() -> None:
    """Once the caller has reported an interrupt (the CLI prints its line), end the process
    at once with code 130: tearing the interpreter down under COLMAP's threads still running
    aborts with a C++ stack dump."""
    atexit.register(exit_at_once, 130)


def available_cores() -> int:
    """Cores this process may use (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def map_in_threads(
    func: Callable[[T], R],
    items: Sequence[T],
    workers: int,
    name: str = "unit",
    *,
    labels: Sequence[str] | None = None,
    on_failure: Callable[[int, BaseException, list[int]], None] | None = None,
) -> list[R]:
    """``[func(item) for item in items]`` on up to ``workers`` threads, in the items' order.

    With one worker (or one item) it is that plain loop, in this thread. Otherwise every item
    runs, even after one has failed, so that the others' results are kept (they are cached by
    the caller for a rerun); then the error of the first failed item, in the items' order, is
    raised. Each thread runs in a copy of the caller's context (its context variables) and is
    named ``damagemap-{name}-{k}``, or ``damagemap-{label}`` while it runs an item that has
    one of ``labels``. ``on_failure(i, error, unfinished)`` is called in the calling thread as
    soon as item ``i`` fails, with the indices of the items not finished yet.
    """
    if workers <= 1 or len(items) <= 1:
        return [func(item) for item in items]
    todo: queue.Queue[int] = queue.Queue()
    for i in range(len(items)):
        todo.put(i)
    done: queue.Queue[tuple[int, R | None, BaseException | None]] = queue.Queue()

    def worker() -> None:
        while True:
            try:
                i = todo.get_nowait()
            except queue.Empty:
                return
            if labels is not None:
                threading.current_thread().name = f"damagemap-{labels[i]}"
            try:
                done.put((i, func(items[i]), None))
            except BaseException as exc:  # handed to the calling thread, raised there
                done.put((i, None, exc))

    for k in range(min(workers, len(items))):
        threading.Thread(
            target=contextvars.copy_context().run,
            args=(worker,),
            name=f"damagemap-{name}-{k}",
            daemon=True,
        ).start()
    results: dict[int, R] = {}
    errors: dict[int, BaseException] = {}
    try:
        for _ in items:
            i, value, exc = done.get()
            if exc is None:
                results[i] = cast(R, value)
                continue
            errors[i] = exc
            if on_failure is not None:
                finished = results.keys() | errors.keys()
                on_failure(i, exc, [k for k in range(len(items)) if k not in finished])
    except KeyboardInterrupt:
        exit_at_once_on_interrupt()
        raise
    if errors:
        raise errors[min(errors)]
    return [results[i] for i in range(len(items))]
