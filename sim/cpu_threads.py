"""World-parallel launches on the CPU.

Warp runs a CPU kernel's threads one after another on the calling core, and releases Python's GIL while it runs
(measured: two threads each launching a kernel on the 2-core CPU took half the time of the two launches in a row).
Worlds are independent, so a launch over W worlds split into contiguous chunks, each launched from its own thread on
views of the per-world arrays, uses the machine's cores and gives the same result bit for bit (``over_worlds``).
``in_parallel`` runs other independent work items the same way, e.g. grasp selection's chunks of copies.

``TISSUE_MPPI_CPU_THREADS`` sets the number of threads (default: the cores, at most ``MAX_THREADS``; 1: no threads).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Hashable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

T = TypeVar("T")
R = TypeVar("R")

MAX_THREADS = 8
ENV = "TISSUE_MPPI_CPU_THREADS"

_pool: ThreadPoolExecutor | None = None
_pool_size = 0
_pool_lock = threading.Lock()
_loaded: set[Hashable] = set()  # launches that ran once in one piece (Warp loads a kernel's module on its first one)
# in_parallel's tasks have a pool of their own: a task may call over_worlds, which waits on the worlds' pool
_task_pool: ThreadPoolExecutor | None = None
_task_pool_size = 0


def _forget_pool() -> None:  # a forked child has none of the parent's threads: it starts its own pools
    global _pool, _pool_size, _task_pool, _task_pool_size
    _pool, _pool_size, _task_pool, _task_pool_size = None, 0, None, 0


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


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


def over_worlds(num_worlds: int, launch: Callable[[int, int], None], key: Hashable) -> None:
    """Call ``launch(w0, w1)`` for chunks of the worlds, one per thread (the first chunk on this thread), and wait
    for all; an exception in any chunk is raised here. ``key`` names the launch: its first call runs in one piece,
    so that Warp loads the kernel's module once, on this thread."""
    global _pool, _pool_size
    n = cpu_threads()
    if n <= 1 or num_worlds < 2 or key not in _loaded:
        launch(0, num_worlds)
        _loaded.add(key)
        return
    chunks = world_chunks(num_worlds, n)
    with _pool_lock:
        if _pool is None or _pool_size < n - 1:
            _pool, _pool_size = ThreadPoolExecutor(n - 1, thread_name_prefix="tissue-mppi-worlds"), n - 1
        pool = _pool
    futures = [pool.submit(launch, w0, w1) for w0, w1 in chunks[1:]]
    try:
        launch(*chunks[0])
    finally:
        errors = [f.exception() for f in futures]
    for e in errors:
        if e is not None:
            raise e


def in_parallel(items: Sequence[T], fn: Callable[[T], R], key: Hashable) -> list[R]:
    """``[fn(item) for item in items]``, the items on threads of their own (the first on this thread), for work
    that is independent per item and spends its time in CPU kernel launches (Warp releases the GIL in them).
    ``key`` names the work: its first call runs the items one after another, so that Warp loads every kernel
    module it launches once, on this thread. An exception in any item is raised here."""
    global _task_pool, _task_pool_size
    if len(items) < 2 or key not in _loaded:
        out = [fn(item) for item in items]
        _loaded.add(key)
        return out
    with _pool_lock:
        if _task_pool is None or _task_pool_size < len(items) - 1:
            if _task_pool is not None:
                _task_pool.shutdown(wait=False)
            _task_pool = ThreadPoolExecutor(len(items) - 1, thread_name_prefix="tissue-mppi-tasks")
            _task_pool_size = len(items) - 1
        pool = _task_pool
    futures = [pool.submit(fn, item) for item in items[1:]]
    try:
        first = fn(items[0])
    finally:
        errors = [f.exception() for f in futures]
    for e in errors:
        if e is not None:
            raise e
    return [first] + [f.result() for f in futures]
