"""map_in_threads: the plain loop's results and errors, on several threads."""

from __future__ import annotations

import threading
import time

import pytest

from damagemap.threads import available_cores, map_in_threads


def test_results_come_in_the_items_order_whatever_finishes_first():
    # Later items finish first: the results still follow the items.
    def slow_first(i: int) -> int:
        time.sleep(0.01 * (5 - i))
        return i * i

    assert map_in_threads(slow_first, list(range(6)), workers=3) == [i * i for i in range(6)]


def test_runs_side_by_side_on_at_most_the_workers_asked():
    running, peak, lock = [0], [0], threading.Lock()
    both = threading.Barrier(2, timeout=10)

    def job(i: int) -> str:
        with lock:
            running[0] += 1
            peak[0] = max(peak[0], running[0])
        if i < 2:
            both.wait()  # the first two can only pass together: they do run at once
        time.sleep(0.01)
        with lock:
            running[0] -= 1
        return threading.current_thread().name

    names = map_in_threads(job, list(range(6)), workers=2, name="tile")
    assert peak[0] == 2
    assert all(n.startswith("damagemap-tile-") for n in names)


def test_one_worker_is_the_plain_loop_in_this_thread():
    here = threading.current_thread().name
    assert map_in_threads(lambda _: threading.current_thread().name, [1, 2], 1) == [here, here]
    assert map_in_threads(lambda x: x, [], 4) == []


def test_every_item_runs_and_the_first_failed_one_in_order_is_raised():
    ran: list[int] = []
    lock = threading.Lock()

    def job(i: int) -> int:
        with lock:
            ran.append(i)
        if i in (1, 3):
            time.sleep(0.05 if i == 1 else 0.0)  # item 3 fails first in time
            raise ValueError(f"item {i}")
        return i

    with pytest.raises(ValueError, match="item 1"):
        map_in_threads(job, list(range(5)), workers=2)
    assert sorted(ran) == [0, 1, 2, 3, 4]  # the others' results were still computed


def test_available_cores_is_at_least_one():
    assert available_cores() >= 1


def test_labels_name_the_thread_while_it_runs_that_item():
    both = threading.Barrier(2, timeout=10)

    def job(i: int) -> str:
        both.wait()  # two threads, one item each
        return threading.current_thread().name

    assert map_in_threads(job, [0, 1], 2, labels=["detect", "georeference"]) == [
        "damagemap-detect",
        "damagemap-georeference",
    ]


def test_on_failure_hears_each_failure_as_it_arrives_with_the_unfinished_items():
    heard: list[tuple[int, str, list[int]]] = []
    first_failed = threading.Event()

    def job(i: int) -> int:
        if i == 0:
            raise ValueError("item 0")
        assert first_failed.wait(10)  # still running when item 0's failure is heard
        if i == 2:
            time.sleep(0.05)
            raise KeyError("item 2")
        return i

    def on_failure(i: int, exc: BaseException, unfinished: list[int]) -> None:
        heard.append((i, str(exc), unfinished))
        first_failed.set()

    with pytest.raises(ValueError, match="item 0"):
        map_in_threads(job, [0, 1, 2], 3, on_failure=on_failure)
    assert heard[0] == (0, "item 0", [1, 2])
    assert [h[0] for h in heard] == [0, 2]
