"""The concurrent benchmark runner behind ``vlmpose bench``.

Tasks run on a bounded pool of worker threads (model calls are I/O; each worker drives one
:class:`vlmpose_core.engine.engine.Engine` step by step, and the renderer serialises its own GL
work). The main thread only collects finished rows, appends them to ``results.jsonl`` (one
writer, flushed per line) and draws the progress line, so one slow or failing task never
blocks the others. Ctrl-C sets a stop flag: running tasks stop at their next step and are
*not* recorded (a re-run does them again), queued tasks never start, and every finished
row is already on disk. Worker threads are daemons, so a model call in flight cannot hold
the process after Ctrl-C.

Output folder::

    <out>/bench.json                  the run's settings (a re-run must match them)
    <out>/suite/                      the generated synthetic suite (``--suite synthetic``)
    <out>/results.jsonl               one row per finished task (see :func:`make_row`)
    <out>/sessions/<config>/<task>/   the loop's session folder of each task
    <out>/summary.json, report.md     written by :mod:`vlmpose_core.bench.report`

A row has the fields ``task_id, track, level, status, error, success,
position_success, rotation_success, rotation_deviation_deg, strict_success, iterations,
calls {evaluator, proposer}, seconds`` and, for the reports, ``config``, ``call_seconds``
(per role, the wall seconds of every call including its rendering, as the paper counts),
``model_seconds`` (the model's own seconds per call), ``tokens``, ``cost_usd``, ``physical`` and
``success_at`` (success had the run been capped at 1..max iterations, replayed from the
session's steps), ``rules`` (the Open6DOR scoring rules of the verdict: ``vlmpose bench --rules``;
``corrected`` for synthetic tasks, whose criteria have no reference variant) and ``by_rules``
(Open6DOR tasks: the verdict under each rules and why they differ). Rows of ``--executor ray`` also
have ``node``: the id of the Ray node that ran the episode (it differs between two runs; not compared).
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from vlmpose_core.errors import VlmposeError, writing
from vlmpose_core.secrets import redact
from vlmpose_core.open6dor.criteria import Score, score_goal
from vlmpose_core.open6dor.evaluate import CONFIG_NAME, walk_task_folders
from vlmpose_core.bench.suite import Task, load_task
from vlmpose_core.bench.status_line import StatusLine

ROLES = ("view_choice", "target_selection", "evaluator", "proposer")
STOP_GRACE_S = 3.0
"""After Ctrl-C, how long running tasks get to reach their next step before the process exits."""

_SCENE_LOADS = threading.BoundedSemaphore(os.cpu_count() or 1)
"""Scenes loading at once in this process. Lifting an Open6DOR folder's 2160x1440 depth image
takes ~120 MB for a few seconds of CPU, and keeps ~5 MB: loading more scenes at once than there
are cores gains no time but multiplies that peak by ``--concurrency``."""


def limit_scene_loads(n: int) -> None:
    """At most ``n`` scenes load at once in this process (a Ray worker process: its one CPU)."""
    global _SCENE_LOADS
    _SCENE_LOADS = threading.BoundedSemaphore(max(1, int(n)))


@dataclass
class TaskRef:
    """One task to run: a synthetic task folder or an Open6DOR V2 task folder."""

    task_id: str
    kind: str  # "synthetic" | "open6dor"
    path: Path
    track: str
    level: int | None
    task: Task | None = None
    config: dict | None = None
    problem: str | None = None  # why the folder could not be read (the task becomes an error row)


@dataclass
class BenchConfig:
    """One configuration of the loop (the paper's ablations are switches of ``loop``)."""

    name: str
    loop: Any  # vlmpose_core.engine.engine.LoopConfig
    model: str
    agent_options: dict = field(default_factory=dict)
    oracle_target: bool = False
    rules: str = "corrected"  # Open6DOR scoring rules (vlmpose_core.open6dor.evaluate.RULES)


def _task_of(ref: TaskRef) -> Task:
    """The task of a synthetic ref (every one without a ``problem`` has it: :func:`make_ref`)."""
    assert ref.task is not None, f"synthetic ref {ref.task_id} has no task"
    return ref.task


def _config_of(ref: TaskRef) -> dict:
    """The task config of an Open6DOR ref (every one without a ``problem`` has it: :func:`make_ref`)."""
    assert ref.config is not None, f"Open6DOR ref {ref.task_id} has no config"
    return ref.config


# ----------------------------------------------------------------------------- one task


def score_synthetic(ref: TaskRef, scene, poses: dict, *, physical: bool = True) -> tuple[Score, dict | None]:
    """Open6DOR-style score of the task's target at ``poses`` and (optionally) the physical check."""
    from vlmpose_core.bench.physical import physical_check

    task = _task_of(ref)
    target = task.target
    final = np.asarray(poses.get(target, scene[target].pose), dtype=float)
    centre = scene[target].world_aabb(final).mean(axis=0)
    refs = (
        []
        if task.position is None
        else [scene[r].world_aabb(scene[r].pose).mean(axis=0) for r in task.position.references]
    )
    rotation = (
        None
        if task.rotation is None
        else task.rotation.aimed(
            scene.frame, centre, {o.name: o.world_aabb(o.pose).mean(axis=0) for o in scene.objects if o.name != target}
        )
    )
    score = score_goal(
        task.position,
        rotation,
        frame=scene.frame,
        target_center=centre,
        reference_centers=refs,
        final_rotation=final[:3, :3],
    )
    return score, physical_check(scene, target, poses).to_json() if physical else None


def _score_open6dor(
    ref: TaskRef, result_json: dict, session_dir: Path, rules: str = "corrected"
) -> tuple[Score, dict | None, dict]:
    """(score under ``rules``, no physical check, the verdicts under every rules with ``why`` they differ)."""
    from vlmpose_core.open6dor.predictions import write_prediction

    path = write_prediction(session_dir, result_json)
    pred = None if path is None else json.loads(Path(path).read_text())
    line, by_rules = _open6dor_verdicts(
        ref, pred, None if pred is not None else "the run produced no target pose", rules
    )
    return Score(line["position_success"], line["rotation_success"], line["rotation_deviation_deg"]), None, by_rules


def _open6dor_verdicts(ref: TaskRef, pred: dict | None, error: str | None, rules: str) -> tuple[dict, dict]:
    """(the score line under ``rules``, ``by_rules``: the verdict fields under every rules and ``why`` they differ).

    pred : the prediction dict, or None when the run left none (``error`` says why): corrected
        rules fail it, reference rules score it as the reference scores a missing ``output/result.json``.
    """
    from vlmpose_core.open6dor.evaluate import RULES, score_prediction, why_rules_differ

    config = _config_of(ref)
    lines = {r: score_prediction(config, pred, track=ref.track, name=ref.task_id, rules=r, error=error) for r in RULES}
    by_rules: dict[str, Any] = {
        r: {k: lines[r][k] for k in ("success", "position_success", "rotation_success", "rotation_deviation_deg")}
        for r in RULES
    }
    by_rules["why"] = why_rules_differ(config, lines["corrected"], lines["reference"])
    return lines[rules], by_rules


def _error_verdicts(ref: TaskRef, error: str | None, rules: str) -> dict | None:
    """``by_rules`` of an Open6DOR task that ended in an error (no prediction), or None (synthetic,
    or a task config even the evaluator cannot read: a failure under both rules)."""
    if ref.kind != "open6dor" or ref.config is None:
        return None
    try:
        return _open6dor_verdicts(ref, None, f"the run ended in an error ({error})", rules)[1]
    except VlmposeError:
        return None


def _success_at(ref: TaskRef, scene, engine, max_iterations: int, rules: str = "corrected") -> dict[str, bool | None]:
    """Success had the run stopped after at most m actions, m = 1..max (from the chain), under ``rules``."""
    from vlmpose_core.open6dor.evaluate import score_prediction

    chain = engine.state().chain
    target = engine.target
    applies = [rec for rec in chain if rec.kind == "apply" and rec.pose_after is not None]
    out: dict[str, bool | None] = {}
    for m in range(1, max_iterations + 1):
        poses = scene.initial_poses()
        if target is not None and applies:
            k = min(m, len(applies))
            poses[target] = np.asarray(applies[k - 1].pose_after, dtype=float)
        if ref.kind == "synthetic":
            score, _ = score_synthetic(ref, scene, poses, physical=False)
            out[str(m)] = score.success
        elif target is not None:
            final, initial = poses[target], np.asarray(scene[target].pose, dtype=float)
            # as open6dor.write_prediction: the final origin (the points' centroid) and the delta rotation
            delta = final @ np.linalg.inv(initial)
            pred = {"target_position": final[:3, 3].tolist(), "transform_matrix": delta[:3, :3]}
            out[str(m)] = score_prediction(_config_of(ref), pred, track=ref.track, name=ref.task_id, rules=rules)[
                "success"
            ]
    return out


def _percall(result_calls: Sequence[dict]) -> tuple[dict, dict, dict, float | None]:
    secs: dict[str | None, list[float]] = {r: [] for r in ROLES}  # None: a call record naming no role
    tokens: dict[str, int | None] = {"prompt": None, "completion": None}
    cost = None
    for c in result_calls:
        role = c.get("role")
        secs.setdefault(role, []).append(round(float(c.get("seconds") or 0.0), 4))
        for key, name in (("prompt", "prompt_tokens"), ("completion", "completion_tokens")):
            if c.get(name) is not None:
                tokens[key] = (tokens[key] or 0) + int(c[name])
        if c.get("cost_usd") is not None:
            cost = (cost or 0.0) + float(c["cost_usd"])
    calls = {"evaluator": len(secs.get("evaluator", [])), "proposer": len(secs.get("proposer", []))}
    return calls, secs, tokens, cost


def make_row(
    ref: TaskRef,
    cfg: BenchConfig,
    *,
    status: str,
    error: str | None,
    score: Score | None,
    physical: dict | None,
    iterations: int | None,
    result_calls: Sequence[dict],
    seconds: float,
    success_at: dict | None = None,
    wall: dict | None = None,
    by_rules: dict | None = None,
    failure: str | None = None,
) -> dict:
    """One ``results.jsonl`` row (see the module docstring).

    wall : role -> wall seconds of each of its steps, rendering and model call included
        (the paper's seconds per call); the model-only seconds go to ``model_seconds``.
    by_rules : Open6DOR tasks: ``{"corrected": {...}, "reference": {...}, "why"}`` (the verdict
        fields under each rules; ``why`` the departure that makes them differ, or None). An error
        row of an Open6DOR task gets them too (no prediction: a failure under corrected, the
        reference's fallback under reference), and its own verdict is the one of ``cfg.rules``.
    ``rules`` names the rules the row's own verdict used (``corrected`` for synthetic tasks).
    failure : the episode's failure class (``result.json``'s ``failure``; ``error`` for an error row).
    """
    calls, secs, tokens, cost = _percall(result_calls)
    is_error = status == "error"
    if is_error and by_rules is None:
        by_rules = _error_verdicts(ref, error, cfg.rules)
    success: bool | None = False if is_error or score is None else score.success
    if (
        not is_error
        and score is not None
        and ref.kind == "open6dor"
        and score.rotation_success is None
        and ref.track in ("rotation", "6dof")
    ):
        success = None  # the reference evaluator skips this task (no usable annotation)
    pos = None if score is None else score.position_success
    rot = None if score is None else score.rotation_success
    if is_error:
        pos = False if ref.track in ("position", "6dof") else None
        rot = False if ref.track in ("rotation", "6dof") else None
        if by_rules is not None:  # reference rules: scored as the reference scores a missing prediction
            own = by_rules[cfg.rules]
            success, pos, rot = own["success"], own["position_success"], own["rotation_success"]
    strict: bool | None = None
    if success is not None:
        strict = bool(success and (physical is None or physical.get("ok") is not False))
    return {
        "task_id": ref.task_id,
        "track": ref.track,
        "level": ref.level,
        "status": status,
        "error": redact(error),
        "success": success,
        "position_success": pos,
        "rotation_success": rot,
        "rotation_deviation_deg": None if score is None else score.rotation_deviation_deg,
        "strict_success": strict,
        "iterations": iterations,
        "calls": calls,
        "seconds": round(float(seconds), 3),
        "config": cfg.name,
        "call_seconds": _wall_or(wall, secs),
        "model_seconds": secs,
        "tokens": tokens,
        "cost_usd": cost,
        "physical": physical,
        "success_at": success_at or {},
        "rules": cfg.rules if ref.kind == "open6dor" else "corrected",
        "by_rules": by_rules,
        "failure": "error" if is_error else failure,
    }


def _wall_or(wall: dict | None, secs: dict) -> dict:
    if not wall:
        return secs
    out = {r: [round(float(x), 4) for x in wall.get(r, [])] for r in ROLES}
    for r in ROLES:  # a role the stream did not see (e.g. resumed steps): fall back to model seconds
        if len(out[r]) != len(secs.get(r, [])):
            out[r] = secs.get(r, [])
    return out


def run_task(ref: TaskRef, cfg: BenchConfig, session_dir: Path, stop: threading.Event) -> dict | None:
    """Run one task to the end and score it; returns its row, or None when stopped by ``stop``.

    Never raises for a bad task: a scene that fails to load, a model that fails, an
    evaluator error all become a row with ``status: "error"`` and the reason.
    """
    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.agents.registry import Engine

    t0 = time.monotonic()
    engine = None
    if ref.problem:
        return error_row(ref, cfg, ref.problem, None, t0)
    try:
        if session_dir.exists():
            shutil.rmtree(session_dir)  # an unfinished earlier attempt: start it again
        if ref.kind == "synthetic":
            task = _task_of(ref)
            scene_path = ref.path / task.scene_file
            frame = task.frame.to_json()
            with _SCENE_LOADS:
                scene = load_scene(scene_path, up=frame["up"], front=frame["front"])
            instruction = task.instruction
            scene_args = {"scene": str(scene_path), "up": frame["up"], "front": frame["front"]}
            target = task.target if cfg.oracle_target else None
            related = list(task.related) if cfg.oracle_target else []
        else:
            with _SCENE_LOADS:
                scene = load_scene(ref.path)
            instruction = scene.metadata.get("instruction") or str(_config_of(ref).get("instruction") or "")
            scene_args = {"scene": str(ref.path)}
            target = scene.metadata.get("open6dor", {}).get("target") if cfg.oracle_target else None
            related = []
        if stop.is_set():
            return None
        engine = Engine.create(
            scene,
            instruction,
            model=cfg.model,
            agent_options=cfg.agent_options,
            config=cfg.loop,
            target=target,
            related=related,
            session_dir=session_dir,
            scene_args=scene_args,
        )
        wall: dict[str, list[float]] = {r: [] for r in ROLES}
        t_prev = time.monotonic()
        for rec in engine.stream():
            now = time.monotonic()
            if rec.role in wall and rec.attempts:
                wall[rec.role].append(now - t_prev)  # preparing (rendering) + the call
            t_prev = now
            if stop.is_set():
                engine.stop("benchmark stopped by the user")
                return None
        result = engine.result()
        result_json = result.to_json()
        engine.write_result()
        status, error = result.status, result.error
        if status == "error":
            return make_row(
                ref,
                cfg,
                status="error",
                error=error,
                score=None,
                physical=None,
                iterations=result.iterations,
                result_calls=result.calls,
                seconds=time.monotonic() - t0,
                wall=wall,
            )
        if ref.kind == "synthetic":
            score, physical = score_synthetic(ref, scene, engine.poses)
            success_at, by_rules = _success_at(ref, scene, engine, cfg.loop.max_iterations), None
        else:
            score, physical, by_rules = _score_open6dor(ref, result_json, session_dir, cfg.rules)
            success_at = _success_at(ref, scene, engine, cfg.loop.max_iterations, cfg.rules)
        return make_row(
            ref,
            cfg,
            status=status,
            error=error,
            score=score,
            physical=physical,
            iterations=result.iterations,
            result_calls=result.calls,
            seconds=time.monotonic() - t0,
            success_at=success_at,
            wall=wall,
            by_rules=by_rules,
            failure=result.failure,
        )
    except VlmposeError as exc:
        return error_row(ref, cfg, str(exc), engine, t0)
    except Exception as exc:  # a bad task must never stop the run; the reason is kept
        return error_row(ref, cfg, failure_reason(exc), engine, t0)
    finally:
        if engine is not None:
            try:
                engine.close()
            except Exception:
                pass


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message, or its type's name when it has none."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def failure_reason(exc: BaseException) -> str:
    """One line for an error row: a VlmposeError's own message, else the exception's type and first line."""
    if isinstance(exc, VlmposeError):
        return first_line(exc)
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0] if text else ''}"


def error_row(ref: TaskRef, cfg: BenchConfig, reason: str, engine: Any = None, t0: float | None = None) -> dict:
    """The ``results.jsonl`` row of a task that failed for ``reason`` (one line): the calls and iterations
    its engine got to, if it had one; ``seconds`` from ``t0`` (monotonic), 0 when not given."""
    calls, iterations = [], None
    if engine is not None:
        try:
            res = engine.result()
            calls, iterations = res.calls, res.iterations
        except Exception:
            pass
    return make_row(
        ref,
        cfg,
        status="error",
        error=reason,
        score=None,
        physical=None,
        iterations=iterations,
        result_calls=calls,
        seconds=0.0 if t0 is None else time.monotonic() - t0,
    )


# ----------------------------------------------------------------------------- the pool


def read_results(path: Path) -> list[dict]:
    """Rows of a ``results.jsonl`` (a torn line from a crash, or a line that is not a row, is ignored)."""
    rows: list[dict] = []
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line:
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and {"task_id", "track", "level", "status", "success"} <= set(row):
            rows.append(row)
    return rows


class Progress(StatusLine):
    """One status line on stderr: done/total, success so far, errors, ETA."""

    def __init__(self, total: int, already: int, stream=None) -> None:
        super().__init__(total, already, stream)
        self.ok = self.failed = self.errors = 0

    def add(self, row: dict) -> None:
        self.done += 1
        if row["status"] == "error":
            self.errors += 1
        elif row["success"]:
            self.ok += 1
        else:
            self.failed += 1
        self.draw(force=True)

    def line(self) -> str:
        ran = self.done - self.started
        elapsed = time.monotonic() - self.t0
        assert self.total is not None, "a benchmark's progress knows its total (Progress takes it)"
        left = self.total - self.done
        eta = "--" if ran == 0 else _fmt_seconds(elapsed / ran * left)
        scored = self.ok + self.failed + self.errors
        rate = f"{self.ok / scored:.0%}" if scored else "--"
        width = 24
        filled = int(width * self.done / self.total) if self.total else width
        return (
            f"[{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} tasks | success {rate} "
            f"({self.ok}/{scored}) | errors {self.errors} | elapsed {_fmt_seconds(elapsed)} | ETA {eta}"
        )

    def draw(self, force: bool = False) -> None:
        if force:
            self._last = time.monotonic()
        elif not self._due(1.0):
            return
        self._write(as_line=force)


def _fmt_seconds(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def open_results(results_path: Path):
    """``results.jsonl`` opened for appending rows (one JSON object a line, written by :func:`append_row`;
    unbuffered, so a row is on disk when it returns and closing the file writes nothing more).

    A last line cut by a crash is ended first, so the next row starts on its own line; both
    executors (this module's threads, :mod:`vlmpose_core.bench.ray_pool`) write through here.
    """
    with writing(results_path, RESULTS_KEPT):
        end_torn_line(results_path)
        return results_path.open("ab", buffering=0)


RESULTS_KEPT = "results.jsonl keeps every task finished so far"


def end_torn_line(path: Path) -> None:
    """A last line cut by a crash gets its newline, so the next row appended starts on its own line."""
    if path.exists() and path.stat().st_size:
        with path.open("rb") as fh:
            fh.seek(-1, 2)
            torn = fh.read(1) != b"\n"
        if torn:
            with path.open("a") as fh:
                fh.write("\n")


def append_row(fh, row: dict, progress: Progress | None, on_row: Callable[[dict], None] | None) -> None:
    """Write one finished row to the open ``results.jsonl`` (:func:`open_results`: it survives a crash right
    after); a failed write (a full disk) is cut back off and is one line naming the file."""
    data = memoryview((json.dumps(row) + "\n").encode())
    with writing(fh.name, RESULTS_KEPT):
        size = os.fstat(fh.fileno()).st_size
        try:
            while data:
                data = data[fh.write(data) :]
        except OSError:
            os.ftruncate(fh.fileno(), size)
            raise
    if progress:
        progress.add(row)
    if on_row:
        on_row(row)


def run_pool(
    jobs: Iterable[tuple[TaskRef, BenchConfig]],
    out_dir: Path,
    *,
    concurrency: int,
    done_keys: set[tuple[str, str]],
    progress: Progress | None = None,
    on_row: Callable[[dict], None] | None = None,
) -> tuple[int, bool]:
    """Run ``jobs`` on ``concurrency`` daemon threads; append rows to ``results.jsonl``.

    Returns (rows written, interrupted). Jobs whose (config, task_id) is in ``done_keys``
    are skipped. ``jobs`` is read lazily, one job as a thread becomes free (a generator such as
    :func:`stream_jobs` builds each task's ref only then), so thousands of tasks cost no more
    memory than the ones running. KeyboardInterrupt in the main thread stops the pool cleanly.
    When reading ``jobs`` raises, no new job starts, the running ones finish and are written, then
    :class:`JobsFailed` says why (one line; a re-run resumes).
    """
    if concurrency < 1:
        raise VlmposeError(f"--concurrency must be at least 1, got {concurrency}")
    todo = GuardedJobs((r, c) for r, c in jobs if (c.name, r.task_id) not in done_keys)
    todo_lock = threading.Lock()  # a generator is not safe to advance from two threads at once
    stop = threading.Event()
    finished: queue.Queue = queue.Queue()

    def next_job():
        with todo_lock:
            return next(todo, None)

    def worker() -> None:
        while not stop.is_set():
            item = next_job()
            if item is None:
                return
            ref, cfg = item
            session = out_dir / "sessions" / cfg.name / ref.task_id
            try:
                row = run_task(ref, cfg, session, stop)
            except BaseException as exc:  # pragma: no cover - run_task already catches Exception
                row = error_row(ref, cfg, f"{type(exc).__name__}: {exc}")
            finished.put(row)

    threads = [threading.Thread(target=worker, name=f"bench-{i}", daemon=True) for i in range(concurrency)]
    for t in threads:
        t.start()
    written = 0
    interrupted = False
    with open_results(out_dir / "results.jsonl") as fh:
        try:
            while True:
                try:
                    row = finished.get(timeout=0.5)
                except queue.Empty:
                    if progress:
                        progress.draw()
                    if not any(t.is_alive() for t in threads) and finished.empty():
                        break
                    continue
                if row is None:
                    continue
                append_row(fh, row, progress, on_row)
                written += 1
        except KeyboardInterrupt:
            interrupted = True
            stop.set()
            deadline = time.monotonic() + STOP_GRACE_S  # let workers leave native code between steps
            for t in threads:
                t.join(timeout=max(0.0, deadline - time.monotonic()))
            while True:  # rows that finished while we were stopping are kept too
                try:
                    row = finished.get_nowait()
                except queue.Empty:
                    break
                if row is not None:
                    append_row(fh, row, None, None)
                    written += 1
    if progress:
        progress.finish()
    if not interrupted:
        todo.raise_if_failed()
    return written, interrupted


class JobsFailed(VlmposeError):
    """Listing the next task raised: the run took no new task (those running finished and are kept)."""


class GuardedJobs:
    """An iterator over ``jobs`` that ends, instead of raising, when advancing ``jobs`` raises.

    A generator that raised is finished: every later ``next`` would quietly say "no more", so the
    rest of the run would vanish with exit 0. Here the first failure is kept, the iteration ends
    (workers take no new task; the ones running finish and their rows are written) and
    :meth:`raise_if_failed` turns it into one line (:class:`JobsFailed`) once the pool is done.
    """

    def __init__(self, jobs: Iterable) -> None:
        self._jobs = iter(jobs)
        self.failure: BaseException | None = None

    def __iter__(self) -> "GuardedJobs":
        return self

    def __next__(self):
        if self.failure is not None:
            raise StopIteration
        try:
            return next(self._jobs)
        except StopIteration:
            raise
        except Exception as exc:  # noqa: BLE001 - reported by raise_if_failed
            self.failure = exc
            raise StopIteration from None

    def raise_if_failed(self) -> None:
        if self.failure is not None:
            raise JobsFailed(
                f"the run stopped early: listing the next task failed ({failure_reason(self.failure)}); "
                "the finished tasks are kept, run the same command again to resume"
            ) from None


TASK_MARKS = ("task.json", CONFIG_NAME)
"""A task folder holds one of these: a synthetic task (:mod:`vlmpose_core.bench.suite`) or an Open6DOR V2 one."""


def iter_task_folders(root: Path, *, follow_links: bool = True, max_entries: int | None = None) -> Iterator[Path]:
    """Task folders under ``root`` one by one, in sorted order, found lazily: synthetic or Open6DOR V2
    (:data:`TASK_MARKS`); see :func:`~vlmpose_core.open6dor.evaluate.walk_task_folders` (raises its
    :class:`~vlmpose_core.open6dor.evaluate.TooManyEntries` past ``max_entries``)."""
    return walk_task_folders(root, TASK_MARKS, follow_links=follow_links, max_entries=max_entries)


def collect_refs(task_dirs: Iterable[Path], root: Path | None = None) -> list[TaskRef]:
    """TaskRefs for synthetic task folders (task.json) or Open6DOR V2 folders (see :func:`make_ref`), all
    at once; a folder that cannot be read is one line (VlmposeError)."""
    refs = [ref for ref in (make_ref(Path(d), root) for d in task_dirs) if ref is not None]
    for ref in refs:
        if ref.problem:
            raise VlmposeError(ref.problem)
    return refs


def task_id_of(d: Path, root: Path | None = None) -> str | None:
    """The task id of folder ``d`` (None: not a task folder) without reading an Open6DOR folder's files.

    Open6DOR task ids are the folder's path below ``root`` (or from its ``task_refine_*``
    part) with ``/`` written as ``__``, so equal folder names in different tags stay apart;
    a synthetic folder's id is in its (small) ``task.json``.
    """
    if (d / "task.json").exists():
        return load_task(d).task_id
    if (d / CONFIG_NAME).exists():
        return _open6dor_id(d, root)
    return None


def make_ref(d: Path, root: Path | None = None) -> TaskRef | None:
    """The TaskRef of one task folder (None: not a task folder).

    An Open6DOR folder whose config cannot be read is a ref with a ``problem``: the run records
    it as one error row and goes on (a bad folder met mid-run never stops the others).
    """
    from vlmpose_core.open6dor.evaluate import detect_track, read_json_object

    if (d / "task.json").exists():
        task = load_task(d)
        return TaskRef(task.task_id, "synthetic", d, task.track, task.level, task=task)
    if not (d / CONFIG_NAME).exists():
        return None
    try:
        config = read_json_object(d / CONFIG_NAME, "")
    except VlmposeError as exc:
        return TaskRef(_open6dor_id(d, root), "open6dor", d, detect_track(d, {}), None, problem=str(exc))
    track = detect_track(d, config)
    level = (
        config.get("rot_tag_level")
        if track != "position"
        else (1 if str(config.get("position_tag")) in ("between", "center") else 0)
    )
    return TaskRef(_open6dor_id(d, root), "open6dor", d, track, level, config=config)


@dataclass
class TaskIndex:
    """The cheap first pass over a suite's folders: their task ids in order, nothing read from an
    Open6DOR folder but its path (a few hundred bytes a folder, whatever its images weigh)."""

    ids: list[str]

    @classmethod
    def of(cls, folders: Iterable[Path], root: Path | None = None) -> "TaskIndex":
        """The ids of ``folders``; one line when two folders have the same id."""
        ids: list[str] = []
        seen: dict[str, Path] = {}
        for d in folders:
            task_id = task_id_of(Path(d), root)
            if task_id is None:
                continue
            if task_id in seen:
                raise VlmposeError(
                    f"two task folders have the id '{task_id}' ({seen[task_id]} and {d}); "
                    "give --suite a folder where task ids are unique"
                )
            seen[task_id] = Path(d)
            ids.append(task_id)
        return cls(ids)


def stream_jobs(
    folders: Callable[[], Iterable[Path]], configs: Sequence[BenchConfig], done_keys: set, root: Path | None = None
) -> Iterator[tuple[TaskRef, BenchConfig]]:
    """(ref, config) for every configuration and folder not yet done, each ref built only when asked for.

    folders : called once per configuration for a fresh walk (e.g. ``lambda: iter_task_folders(root)``),
        so the folders are never all held at once.
    A done (config, task) is skipped from its path alone: a resume reads no finished task's files.
    A folder whose files cannot be read into a ref (whatever the error: a config the evaluator
    cannot parse, an unreadable file, a task.json changed mid-run) is that task's error row.
    """
    for cfg in configs:
        for d in folders():
            d = Path(d)
            task_id = task_id_of(d, root)
            if task_id is None or (cfg.name, task_id) in done_keys:
                continue
            try:
                ref = make_ref(d, root)
            except Exception as exc:  # noqa: BLE001 - the task's error row says why
                ref = unreadable_ref(d, task_id, failure_reason(exc))
            if ref is not None:
                yield ref, cfg


def unreadable_ref(d: Path, task_id: str, problem: str) -> TaskRef:
    """The ref of a task folder that could not be read: it runs as one error row saying ``problem``."""
    from vlmpose_core.open6dor.evaluate import detect_track

    if (d / "task.json").exists():
        return TaskRef(task_id, "synthetic", d, "unknown", None, problem=problem)
    return TaskRef(task_id, "open6dor", d, detect_track(d, {}), None, problem=problem)


def _open6dor_id(d: Path, root: Path | None) -> str:
    parts = d.resolve().parts
    for i, p in enumerate(parts):
        if p.startswith("task_refine_"):
            return "__".join(parts[i:])
    if root is not None:
        try:
            rel = d.resolve().relative_to(Path(root).resolve()).parts
            if rel:
                return "__".join(rel)
        except ValueError:
            pass
    return d.name
