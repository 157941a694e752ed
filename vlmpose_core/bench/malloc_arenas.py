"""How many malloc heaps a bench process keeps (imports nothing heavy: the command calls it first thing)."""

from __future__ import annotations

import os
import sys

MALLOC_ARENAS = 2
"""glibc malloc heaps ("arenas") of a bench process; its default is one per allocating thread up to 8 per
core, and the ~120 MB a scene load takes stays spread over them once freed. The local executor sets it
when the command starts (:func:`limit_malloc_arenas`), Ray workers start with ``MALLOC_ARENA_MAX``
(``vlmpose_core.bench.ray_pool.WORKER_MALLOC_ENV``). Measured in benchmarks/bench_ray.py ``--open6dor``."""


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> None:
    """At most ``n`` malloc heaps for the threads this process starts from now on (glibc's
    ``mallopt(M_ARENA_MAX)``); nothing when ``MALLOC_ARENA_MAX`` is set already or libc is not glibc."""
    if os.environ.get("MALLOC_ARENA_MAX") or not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None).mallopt(-8, int(n))  # -8: M_ARENA_MAX in glibc's malloc.h
    except (OSError, AttributeError):  # musl and others have no mallopt
        pass
