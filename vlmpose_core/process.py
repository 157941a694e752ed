"""The things vlmpose does to its own process, each for a reason measured, and nothing else.

**Two malloc heaps** (:func:`limit_malloc_arenas`, at the start of ``vlmpose bench`` on the local
executor; Ray workers get ``MALLOC_ARENA_MAX`` = :data:`MALLOC_ARENAS` in their environment instead).
glibc keeps one malloc heap ("arena") per allocating thread, up to 8 per core, and the ~120 MB a scene
load takes stays spread over them once freed: a local bench over 100 Open6DOR folders of 2160x1440
peaked at 1,378 MB resident with the default and 851 MB with two heaps (``benchmarks/bench_ray.py
--open6dor 100 --open6dor-size 2160x1440``; docs/ray.md).

**Free memory given back in the viewer** (:func:`give_back_free_memory` after each redraw, and two heaps,
from the start of ``vlmpose-viewer``). Each step at the defaults allocates and frees dozens of images of a
few MB (10 views of 1024 px rendered, written, read back and shrunk); glibc keeps the freed space of its
heaps resident, spread among the blocks still in use, so the viewer's memory stayed near its peak. Pages
of their own for large blocks (``M_MMAP_THRESHOLD``) gave it back too, but made a timeline jump about
0.15 s slower (a fresh mapping, and its page faults, for every image); ``malloc_trim`` after a redraw
costs no measurable time.

**A prompt exit** (:func:`exit_process`, the last thing the ``vlmpose`` and ``vlmpose-viewer`` entry
points do). After a command that imported litellm, CPython's own teardown takes seconds with nothing left to
show for it: the final garbage collections walk every object still alive (``import litellm``
alone leaves ~420 000: its model tables and the openai SDK's pydantic types; a lab or bench run
adds its sessions), then module teardown frees them one by one. Measured after ``vlmpose prompts
compare`` on 200 steps: 3.5 s from the last output line to the exit on a loaded 2-core machine,
nearly all of it in ``gc_collect_main`` (``py-spy dump --native`` during the exit).

:func:`exit_process` does, in the interpreter's order, every part of that shutdown a user can
notice, then ends the process without the teardown:

1. the standard streams are flushed;
2. non-daemon threads are waited for (threading's own shutdown, which also lets
   ``concurrent.futures`` pools finish the work queued on them);
3. the ``atexit`` hooks run (logging's flush, litellm's, ``weakref.finalize`` ones such as
   temporary folders, a notebook user's own);
4. every file object still open for writing is flushed, fsync'ed and closed (a file nobody
   closed would otherwise be flushed by its finalizer during the teardown that is skipped);
5. the standard streams are flushed again and the process ends with the command's exit code.

Files the command closed itself are already with the operating system, as after any exit. What
this skips, and a plain exit would do: C-level exit handlers of extension libraries; the
finalizers of wrappers that are not file objects (a ``NamedTemporaryFile`` left open is closed
but not deleted); and the order between two open files of the same layer that wrap each other (a
``gzip.GzipFile`` left open over a buffered file may be closed after it, cut short). vlmpose itself
closes every file it writes, so none of this touches its outputs.

Steps 2 and 3 call CPython's own shutdown functions (``threading._shutdown``,
``atexit._run_exitfuncs``), private but unchanged from 3.8 through 3.13; where ``_shutdown`` is
missing, :func:`exit_process` falls back to a plain exit, and ``tests/test_process_exit.py`` checks
the whole sequence on the interpreter in use. Only
the ``vlmpose`` and ``vlmpose-viewer`` entry points call this (the console scripts, ``python -m``);
``main()`` called as a function (tests, notebooks) returns as before.
"""

from __future__ import annotations

import atexit
import functools
import gc
import io
import os
import stat
import sys
import threading
from typing import Any

MALLOC_ARENAS = 2
"""glibc malloc heaps of a bench process (see the module doc)."""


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


def give_back_free_memory() -> None:
    """Return the free pages of every malloc heap to the system (glibc's ``malloc_trim(0)``); nothing where
    libc is not glibc."""
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


@functools.lru_cache(maxsize=1)
def _malloc_trim() -> Any:
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        return ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # musl and others have no malloc_trim
        return None


def exit_process(code: int) -> None:
    """End the process with ``code`` once threads, ``atexit`` hooks and open files are done (see the module doc).

    Falls back to an ordinary ``sys.exit`` (with the collector's objects frozen, so the final
    collections have little to walk) where threading has no shutdown hook to call.
    """
    _flush_std_streams()
    shutdown = getattr(threading, "_shutdown", None)
    if shutdown is None or threading.current_thread() is not threading.main_thread():
        gc.freeze()
        sys.exit(code)
    shutdown()
    atexit._run_exitfuncs()
    close_open_files()
    _flush_std_streams()
    os._exit(code)


def close_open_files() -> int:
    """Flush, fsync (regular files) and close every file object still open for writing; returns how many
    (see the module doc for the wrappers this cannot order).

    Text files first, then buffered ones, then raw ones, so a layer is closed by the one above it
    with that one's buffer written. In-memory files and the standard streams are left alone. A
    file that fails to flush (e.g. a full disk) is one line on stderr, as its finalizer would say.
    """
    std = {
        id(layer)
        for stream in (sys.stdin, sys.stdout, sys.stderr, sys.__stdin__, sys.__stdout__, sys.__stderr__)
        for layer in _layers(stream)
    }
    file_types = _file_types()  # by type: isinstance against the io ABCs takes seconds on 600k objects
    files = [obj for obj in gc.get_objects() if type(obj) in file_types and id(obj) not in std]
    closed = 0
    for layer in (io.TextIOBase, io.BufferedIOBase, io.RawIOBase):
        for obj in files:
            if isinstance(obj, layer) and _finish_file(obj):
                closed += 1
    return closed


def _file_types() -> set[type]:
    """Every class of file object: the subclasses of the io base class all of them derive from."""
    base = getattr(sys.modules.get("_io"), "_IOBase", io.IOBase)
    found, todo = set(), [base]
    while todo:
        cls = todo.pop()
        if cls not in found:
            found.add(cls)
            todo.extend(cls.__subclasses__())
    return found


def _layers(stream) -> list:
    """A stream and the buffered and raw files under it."""
    layers = []
    while stream is not None and stream not in layers:
        layers.append(stream)
        stream = getattr(stream, "buffer", None) or getattr(stream, "raw", None)
    return layers


def _finish_file(obj: io.IOBase) -> bool:
    """Flush, fsync and close one open, writable file backed by a descriptor; False if there was none."""
    try:
        if obj.closed or not obj.writable():
            return False
        fd = obj.fileno()
    except (OSError, ValueError):  # in memory (no descriptor), detached, or closed meanwhile
        return False
    try:
        obj.flush()
        if stat.S_ISREG(os.fstat(fd).st_mode):
            os.fsync(fd)
        obj.close()
    except (OSError, ValueError) as exc:
        print(f"vlmpose: could not finish writing {getattr(obj, 'name', fd)}: {exc}", file=sys.stderr)
    return True


def _flush_std_streams() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError):  # a closed pipe (e.g. `| head`): nothing more can reach it
            pass
