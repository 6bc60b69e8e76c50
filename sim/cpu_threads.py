"""World-parallel launches on the CPU.

Warp runs a CPU kernel's threads one after another on the calling core, and releases Python's GIL while it runs
(measured: two threads each launching a kernel on the 2-core CPU took half the time of the two launches in a row).
Worlds are independent, so a launch over W worlds split into contiguous chunks, each launched from its own thread on
views of the per-world arrays, uses the machine's cores and gives the same result bit for bit (``over_worlds``).
``in_parallel`` runs other independent work items the same way, e.g. grasp selection's chunks of copies.

``TISSUE_MPPI_CPU_THREADS`` sets the number of threads (default: the cores, at most ``MAX_THREADS``; 1: no threads).
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")

MAX_THREADS = 8
ENV = "TISSUE_MPPI_CPU_THREADS"

_pool_lock = threading.Lock()
# one pool per kind of work: over_worlds' chunks ("worlds") and in_parallel's items ("tasks"), so that a task may call
# over_worlds without waiting on its own pool's threads
_pools: dict[str, tuple[ThreadPoolExecutor, int]] = {}
_loaded: set[Hashable] = set()  # work that ran once in one piece (Warp loads a kernel's module on its first launch)


def _forget_pools() -> None:  # a forked child has none of the parent's threads: it starts its own pools
    _pools.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pools)


def cpu_threads() -> int:
    """Threads for world-parallel CPU launches: ``$TISSUE_MPPI_CPU_THREADS``, else the cores (at most 8)."""
    value = os.environ.get(ENV)
    if value:
        try:
            n = int(value)
        except ValueError:
            raise ValueError(f"{ENV}={value!r}: give a whole number of threads >= 1") from None
        if n < 1:
            raise ValueError(f"{ENV}={value!r}: give a whole number of threads >= 1")
        return n
    return max(1, min(MAX_THREADS, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                      else os.cpu_count() or 1))  # fmt: skip


def world_chunks(num_worlds: int, parts: int) -> list[tuple[int, int]]:
    """``parts`` contiguous ranges ``[w0, w1)`` covering ``0..num_worlds`` with sizes differing by at most one."""
    parts = max(1, min(parts, num_worlds))
    q, r = divmod(num_worlds, parts)
    bounds = [0]
    for i in range(parts):
        bounds.append(bounds[-1] + q + (1 if i < r else 0))
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def _run(pool_name: str, calls: Sequence[Callable[[], R]]) -> list[R]:
    """Every call's result, in order: the first call on this thread, the others on the pool ``pool_name`` (grown to
    ``len(calls) - 1`` workers); an exception in any call is raised here once all have ended."""
    with _pool_lock:
        pool, size = _pools.get(pool_name, (None, 0))
        if pool is None or size < len(calls) - 1:
            if pool is not None:
                pool.shutdown(wait=False)
            pool = ThreadPoolExecutor(len(calls) - 1, thread_name_prefix=f"tissue-mppi-{pool_name}")
            _pools[pool_name] = (pool, len(calls) - 1)
    futures = [pool.submit(call) for call in calls[1:]]
    try:
        first = calls[0]()
    finally:
        errors = [f.exception() for f in futures]
    for e in errors:
        if e is not None:
            raise e
    return [first] + [f.result() for f in futures]


def over_worlds(num_worlds: int, launch: Callable[[int, int], None], key: Hashable) -> None:
    """Call ``launch(w0, w1)`` for chunks of the worlds, one per thread (the first chunk on this thread), and wait
    for all; an exception in any chunk is raised here. ``key`` names the launch: its first call runs in one piece,
    so that Warp loads the kernel's module once, on this thread."""
    n = cpu_threads()
    if n <= 1 or num_worlds < 2 or key not in _loaded:
        launch(0, num_worlds)
        _loaded.add(key)
        return
    _run("worlds", [functools.partial(launch, w0, w1) for w0, w1 in world_chunks(num_worlds, n)])


def in_parallel(items: Sequence[T], fn: Callable[[T], R], key: Hashable) -> list[R]:
    """``[fn(item) for item in items]``, the items on threads of their own (the first on this thread), for work
    that is independent per item and spends its time in CPU kernel launches (Warp releases the GIL in them).
    ``key`` names the work: its first call runs the items one after another, so that Warp loads every kernel
    module it launches once, on this thread. An exception in any item is raised here."""
    if len(items) < 2 or key not in _loaded:
        out = [fn(item) for item in items]
        _loaded.add(key)
        return out
    return _run("tasks", [functools.partial(fn, item) for item in items])


def cut_with_worlds(entries: Sequence[int], num_worlds: int) -> list[bool] | None:
    """How arrays of per-world values (a material: ``entries`` values each, world w taking entry w % entries) go
    with a split of ``num_worlds`` worlds: True where an array has one entry per world (cut with the worlds),
    False where it has one for all (passed whole); None where any other count forbids a split."""
    if any(e not in (1, num_worlds) for e in entries):
        return None
    return [e == num_worlds > 1 for e in entries]
