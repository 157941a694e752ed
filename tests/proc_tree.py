"""The processes below a process, read from /proc (Linux), for tests and benchmarks that check
what a command started (Ray's raylet, GCS and workers) and whether it is gone."""

from __future__ import annotations

import os
from pathlib import Path


def cmdline(pid: int) -> str:
    """A process's command line ('' once it is gone)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def descendants(root: int) -> set[int]:
    """Every process below ``root`` (children, their children, ...), not ``root`` itself."""
    children: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                ppid = int(Path(f"/proc/{name}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(name))
    out, todo = set(), [root]
    while todo:
        for child in children.get(todo.pop(), []):
            out.add(child)
            todo.append(child)
    return out


def sigint_as_in_a_terminal() -> None:
    """``preexec_fn`` of a command a test stops with SIGINT: Ctrl-C reaches it as it would a terminal's
    foreground command, whatever this process inherited. (A suite started with ``&`` from a script ignores
    SIGINT; a command started from it would too, and Python then raises no KeyboardInterrupt.)"""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


STACKS_ENV = {"PYTHONFAULTHANDLER": "1"}
"""Start a Python command with these for :func:`communicate_or_stacks`: on SIGABRT it writes every thread's stack."""


def communicate_or_stacks(proc, timeout: float, what: str) -> tuple[str, str]:
    """``proc.communicate(timeout=timeout)`` (a text-mode Popen with piped output, started with
    :data:`STACKS_ENV`); when it has not ended by then: SIGABRT, so it writes where each of its threads
    is, and an AssertionError naming ``what`` with those stacks and what else of it still runs."""
    import signal
    import subprocess

    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        left = {pid: line for pid in descendants(proc.pid) if (line := cmdline(pid))}
        proc.send_signal(signal.SIGABRT)
        try:
            _, stderr = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, stderr = proc.communicate()
        raise AssertionError(
            f"{what} did not end within {timeout:g} s; its stderr, then its threads' stacks:\n{stderr[-8000:]}\n"
            f"its processes still running: {left}"
        ) from None
