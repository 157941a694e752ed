"""The recorded sessions behind a SOURCE and the task each one ran.

A SOURCE is a session folder (``session.json``) or a ``vlmpose bench`` output folder
(``bench.json``; its sessions are ``sessions/<config>/<task>/``). A bench session's task is
found again from ``bench.json``'s suite: ``<out>/suite/tasks/<task>`` for the synthetic suite,
the task folder of that id under the suite folder otherwise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlmpose_core.errors import VlmposeError


@dataclass
class RecordedSession:
    """One session folder opened for reading, with the task it ran (None for a free session).

    root : the folder, resolved (absolute, links followed): the one spelling rows are keyed by, so
        ``bench`` and ``/abs/bench`` name the same steps.
    engine : the reopened :class:`~vlmpose_core.engine.engine.Engine` (read only here).
    task : the bench :class:`~vlmpose_core.bench.runner.TaskRef`, or None.
    configs : step index -> the LoopConfig in force when that step ran (``config`` events replayed).
    """

    root: Path
    engine: Any
    task: Any = None
    configs: dict[int, Any] = field(default_factory=dict)

    def config_at(self, index: int):
        return self.configs.get(index, self.engine.config)

    def close(self) -> None:
        self.engine.close()


def session_folders(source: str | Path) -> tuple[list[Path], Path | None]:
    """(session folders, bench output folder or None) of one SOURCE; VlmposeError when it is neither kind."""
    root = Path(source).expanduser()
    if (root / "session.json").is_file():
        return [root], None
    if (root / "bench.json").is_file():
        found = sorted(p.parent for p in (root / "sessions").glob("*/*/session.json"))
        if not found:
            raise VlmposeError(f"{root} is a vlmpose bench output with no task sessions under sessions/")
        return found, root
    raise VlmposeError(
        f"{root} is neither a session folder (session.json) nor a vlmpose bench output folder (bench.json)"
    )


def bench_tasks(bench_root: Path) -> dict[str, Any]:
    """Task id -> TaskRef of the suite a bench output ran (empty when the suite is gone)."""
    from vlmpose_core.bench.runner import collect_refs

    from vlmpose_core.engine.session_files import MAX_HEADER_BYTES, json_value, read_limited

    path = bench_root / "bench.json"
    try:
        settings = json_value(read_limited(path, MAX_HEADER_BYTES, "bench settings"))
    except ValueError as exc:
        raise VlmposeError(f"{path} is not JSON ({exc}); the bench output is damaged") from None
    suite = settings.get("suite") if isinstance(settings, dict) else None
    if suite is not None and not isinstance(suite, str):
        raise VlmposeError(f"{path} names the suite {str(suite)[:80]!r}, not a folder; the bench output is damaged")
    if suite == "synthetic":
        dirs = sorted(p.parent for p in (bench_root / "suite" / "tasks").glob("*/task.json"))
        refs = collect_refs(dirs)
    elif suite and Path(suite).is_dir():
        root = Path(suite)
        refs = collect_refs(_task_dirs(root, path), root=root)
    else:
        refs = []
    return {r.task_id: r for r in refs}


MAX_SUITE_ENTRIES = 500_000
"""Most files and folders walked in a suite folder a ``bench.json`` names (a suite of 2,000 Open6DOR
task folders holds about 20,000): a shared bench output cannot make the lab walk a whole disk."""


def _task_dirs(root: Path, settings_file: Path) -> list[Path]:
    """The task folders below ``root``, as ``vlmpose bench`` finds them (links not followed), refused past
    :data:`MAX_SUITE_ENTRIES` entries."""
    from vlmpose_core.bench.runner import iter_task_folders
    from vlmpose_core.open6dor.evaluate import TooManyEntries

    try:
        return list(iter_task_folders(root, follow_links=False, max_entries=MAX_SUITE_ENTRIES))
    except TooManyEntries:
        raise VlmposeError(
            f"{settings_file} names the suite {root}, which holds more than {MAX_SUITE_ENTRIES:,} "
            "files and folders: no task suite; the bench output is damaged or was made so"
        ) from None


def open_sources(sources: list[str | Path]) -> list[RecordedSession]:
    """Every session of every SOURCE, opened (see :func:`iter_sessions`)."""
    return list(iter_sessions(sources))


def iter_sessions(sources: list[str | Path]):
    """Open the sessions of every SOURCE one by one (a folder named twice is opened once).

    Every SOURCE is checked before the first session is opened, so a wrong one is one line at once.
    """
    from vlmpose_core.agents.registry import Engine

    found = [session_folders(source) for source in sources]
    seen: set[Path] = set()
    for folders, bench_root in found:
        tasks = bench_tasks(bench_root) if bench_root is not None else {}
        for folder in (f.resolve() for f in folders):
            if folder in seen:
                continue
            seen.add(folder)
            engine = Engine.open(folder)
            yield RecordedSession(folder, engine, tasks.get(folder.name), configs_at_steps(engine))


def configs_at_steps(engine) -> dict[int, Any]:
    """Step index -> LoopConfig in force when it ran (the header's, changed by ``config`` events in order)."""
    import dataclasses

    from vlmpose_core.engine.records import LoopConfig

    session = engine.session
    config = LoopConfig.from_json(session.header["config"])
    out: dict[int, Any] = {}
    for _line, event in session.numbered_events():
        kind = event.get("event")
        if kind == "config":
            config = dataclasses.replace(
                config, **{k: v for k, v in (event.get("changes") or {}).items() if hasattr(config, k)}
            )
        elif kind == "step" and isinstance(event.get("index"), int):
            out[event["index"]] = config
    return out
