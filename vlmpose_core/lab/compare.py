"""``vlmpose prompts compare``: a prompt variant re-run on recorded steps, concurrently and resumably.

Every recorded step of the role that a model answered is asked again on its recorded inputs
(:mod:`vlmpose_core.lab.inputs`) with the variant's templates. Worker threads (one agent each)
make the calls; the main thread appends one row per step to ``compare.jsonl`` (flushed per
line) and draws the progress line. A re-run with the same ``--out`` skips the steps already
there. Output folder::

    <out>/lab.json        the settings (role, model, the agent options that change answers such as
                          --api-base, the variant's prompt versions); a re-run must match
    <out>/compare.jsonl   one row per step (see :func:`make_row`)
    <out>/summary.json, report.md   written by :mod:`vlmpose_core.lab.summary`

A model that stops answering (a transport failure after the agent's retries) stops the run:
rows already written stay, no row is written for the failed step, and the error says to run
the same command again. An answer that does not parse (after the agent's re-asks) is a row
with ``parse_error`` and no variant answer.
"""

from __future__ import annotations

import dataclasses
import json
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence, TypeGuard

from vlmpose_core.bench.status_line import StatusLine
from vlmpose_core.engine.records import StepRecord
from vlmpose_core.errors import StepError, VlmposeError
from vlmpose_core.lab.sources import RecordedSession
from vlmpose_core.secrets import redact_deep

TRANSLATION_TOLERANCE = 0.25
"""Two actions agree when every translation component differs by at most this (axis-length units) ..."""
ANGLE_TOLERANCE_DEG = 10.0
"""... and the rotations differ by at most this many degrees (single-axis: the same axis too)."""


@dataclass
class Case:
    """One recorded step to ask again: its session, its record and the truth judge of its goal."""

    session: RecordedSession
    record: StepRecord
    judge: Any = None
    truth_source: str = ""

    @property
    def key(self) -> tuple[str, int]:
        """(resolved session folder, step index): how a row names its step (see :func:`row_key`).

        The session's root is resolved when it is opened; resolving it again for every row cost
        ~2 ms of file system calls per step on a loaded machine.
        """
        return str(self.session.root), self.record.index


def source_key(folder: str | Path) -> str:
    """The one spelling of a session folder in rows: resolved, so a relative and an absolute SOURCE match."""
    return str(Path(folder).expanduser().resolve())


def row_key(row: dict) -> tuple[str, int]:
    """(resolved session folder, step index) of a ``compare.jsonl`` row."""
    return source_key(row["source"]), row["step"]


def find_cases(sessions: Sequence[RecordedSession], role: str) -> list[Case]:
    """Steps of ``role`` that a model answered, in every session (see :func:`session_cases`)."""
    return [case for session in sessions for case in session_cases(session, role)]


def session_cases(session: RecordedSession, role: str) -> list[Case]:
    """Steps of ``role`` that a model answered (a person's own answers and apply steps are not re-run)."""
    from vlmpose_core.lab.truth import judge_for

    steps = [
        rec for rec in session.engine.steps if rec.role == role and rec.kind != "apply" and rec.attempts and rec.user
    ]
    if not steps:
        return []
    judge, source = judge_for(session) if role in ("evaluator", "proposer") else (None, "no truth for this role")
    return [Case(session, rec, judge, source) for rec in steps]


# ---- one row ---------------------------------------------------------------------------


def answers_agree(role: str, a: Any, b: Any) -> bool | None:
    """Equal verdicts / image numbers / labels, or actions within the tolerances; None when one is missing."""
    from vlmpose_core.engine.answers import EulerProposal

    if a is None or b is None:
        return None
    if role == "evaluator":
        return a.faithful == b.faithful
    if role == "view_choice":
        return a.image_number == b.image_number
    if role == "target_selection":
        return a.target_label == b.target_label
    if max(abs(x - y) for x, y in zip(a.translation, b.translation)) > TRANSLATION_TOLERANCE:
        return False
    if isinstance(a, EulerProposal) or isinstance(b, EulerProposal):
        return max(abs(x - y) for x, y in zip(a.rotation, b.rotation)) <= ANGLE_TOLERANCE_DEG
    both_still = abs(a.angle) <= ANGLE_TOLERANCE_DEG and abs(b.angle) <= ANGLE_TOLERANCE_DEG
    return both_still or (
        a.dominant_rotation_axis == b.dominant_rotation_axis and abs(a.angle - b.angle) <= ANGLE_TOLERANCE_DEG
    )


def step_reason(case: Case) -> str | None:
    """Why the goal is (not) met at the step's poses, in words (what holds and by how much), or None."""
    from vlmpose_core.lab.inputs import target_pose_before
    from vlmpose_core.lab.truth import truth_reason

    if case.record.role != "evaluator":
        return None
    return truth_reason(case.judge, target_pose_before(case.session, case.record))


def step_truth(case: Case, recorded: Any, variant: Any) -> tuple[Any, dict[str, bool | None]]:
    """(truth, {"recorded": right?, "variant": right?}) of one step; a missing answer is not right.

    evaluator: truth is whether the goal is met at the step's poses; proposer: the goal distance
    before and after each action (right = closer); None and Nones where no truth is known.
    """
    from vlmpose_core.lab.inputs import target_pose_before
    from vlmpose_core.lab.truth import action_closer, evaluator_truth

    rec = case.record
    judge = case.judge
    poses = target_pose_before(case.session, rec)
    if rec.role == "evaluator" and judge is not None:
        truth = evaluator_truth(judge, poses)
        if truth is None:  # the task's evaluator gives no verdict: the step is unscored
            return None, {"recorded": None, "variant": None}
        return truth, {
            side: (answer is not None and answer.faithful == truth)
            for side, answer in (("recorded", recorded), ("variant", variant))
        }
    if rec.role == "proposer" and judge is not None and judge.distance is not None and rec.target is not None:
        engine = case.session.engine
        r_ok, before, r_after = action_closer(judge, engine, rec.target, poses, recorded)
        v_ok, before_v, v_after = action_closer(judge, engine, rec.target, poses, variant)
        before = before if before is not None else before_v
        if before is None:  # neither side proposed anything
            before = float(judge.distance(poses))
        return (
            {"before": before, "recorded_after": r_after, "variant_after": v_after},
            {"recorded": bool(r_ok), "variant": bool(v_ok)},
        )
    return None, {"recorded": None, "variant": None}


def make_row(
    case: Case, variant: Any, attempts: Sequence[Any], error: str | None, versions: dict[str, str], seconds: float
) -> dict[str, Any]:
    """One ``compare.jsonl`` row.

    Keys: ``source`` (session folder, resolved), ``step`` (index), ``kind``, ``role``, ``recorded`` /
    ``variant`` (wire answers or None), ``agree``, ``truth`` (evaluator: the goal met at the
    step's poses; proposer: the goal distance ``before`` and after each action), ``truth_reason``
    (evaluator: why, in words: each failing constraint and by how much; None where unknown), ``correct``
    (``recorded`` / ``variant``: bool or None where no truth is known), ``truth_source``,
    ``tokens`` / ``cost_usd`` / ``seconds`` (the variant's call; ``recorded_*`` the recorded one),
    ``parse_errors`` (one line per answer that did not parse, re-asks included), ``parse_failed``
    (asked, and no variant answer after the tries: an empty or blocked answer counts), ``error``,
    ``recorded_transport_failed`` (the recorded call got no answer at all: such a row is not scored),
    ``prompt_versions`` (variant) and ``recorded_prompt_versions``.
    """
    from vlmpose_core.engine.answers import to_wire
    from vlmpose_core.engine.steps import attempt_json
    from vlmpose_core.lab.inputs import recorded_model_answer

    rec = case.record
    assert rec.role is not None, "a case is a step of its role (session_cases)"
    recorded = recorded_model_answer(rec)
    truth, correct = step_truth(case, recorded, variant)
    recorded_transport = recorded_transport_failure(rec)
    if recorded_transport:  # the recorded model never answered: not a wrong answer, and no pair to score
        correct = {"recorded": None, "variant": None}
    tried = [attempt_json(a) for a in attempts]
    recorded_use = rec.usage()
    variant_use = dataclasses.replace(rec, attempts=tried).usage()  # the same sums as the recorded step's
    parse_errors = [a["error"] for a in tried if a.get("error")]  # an empty answer (e.g. blocked) included
    return {
        "source": case.key[0],
        "step": rec.index,
        "kind": rec.kind,
        "role": rec.role,
        "recorded": to_wire(recorded),
        "variant": to_wire(variant),
        "agree": answers_agree(rec.role, recorded, variant),
        "truth": truth,
        "correct": correct,
        "truth_source": case.truth_source,
        "truth_reason": step_reason(case),
        "tokens": {"prompt": variant_use["prompt_tokens"], "completion": variant_use["completion_tokens"]},
        "cost_usd": variant_use["cost_usd"],
        "seconds": round(float(variant_use["seconds"] if variant_use["seconds"] is not None else seconds), 4),
        "recorded_tokens": {"prompt": recorded_use["prompt_tokens"], "completion": recorded_use["completion_tokens"]},
        "recorded_cost_usd": recorded_use["cost_usd"],
        "recorded_seconds": recorded_use["seconds"],
        "parse_errors": parse_errors,
        "parse_failed": variant is None and bool(tried),
        "error": error,
        "recorded_transport_failed": recorded_transport,
        "prompt_versions": versions,
        "recorded_prompt_versions": dict(rec.prompt_versions),
    }


def recorded_transport_failure(rec) -> bool:
    """Whether the recorded step failed because its model call got no answer at all (its last attempt
    says ``transport``, as the LiteLLM agent records it), as opposed to an answer that did not parse.
    Steps recorded before attempts said so read as answers that did not parse."""
    return rec.error is not None and bool(rec.attempts) and bool(rec.attempts[-1].get("transport"))


def is_transport_failure(exc: StepError) -> bool:
    """The model did not answer at all (connection, timeout, 5xx after retries), as opposed to answering badly.

    Told by what the agent raised, never guessed from the attempts (an empty answer without usage,
    e.g. one a content filter blocked, is an answer that did not parse): the LiteLLM agent raises
    its StepError while handling its :class:`~vlmpose_core.agents.vlm_failures.TransportFailure`,
    so that failure is the StepError's context.
    """
    from vlmpose_core.agents.vlm_failures import TransportFailure

    return isinstance(exc.__context__, TransportFailure)


# ---- the run ---------------------------------------------------------------------------


def _row_fits(row: Any) -> TypeGuard[dict[str, Any]]:
    """A row as :func:`make_row` writes it, in the fields readers index (a rows file may come from elsewhere:
    one that does not fit is skipped like a torn line, and a resume compares that step again)."""
    return (
        isinstance(row, dict)
        and isinstance(row.get("source"), str)
        and isinstance(row.get("step"), int)
        and isinstance(row.get("role"), str)
        and isinstance(row.get("correct"), dict)
        and all(isinstance(row.get(k), (dict, type(None))) for k in ("recorded", "variant"))
    )


def read_rows(path: Path) -> list[dict]:
    """Rows of a ``compare.jsonl``, one per step (the first written; a torn line from a crash is ignored).

    A row's ``source`` is given resolved (:func:`row_key`), also in files written before rows were.
    """
    rows: dict[tuple[str, int], dict] = {}
    if not path.exists():
        return []
    from vlmpose_core.engine.session_files import MAX_EVENTS_BYTES, MAX_LINE_BYTES, json_value, read_limited

    for line in read_limited(path, MAX_EVENTS_BYTES, "prompt-lab rows file").decode("utf-8", "replace").splitlines():
        try:
            row = json_value(line) if len(line) <= MAX_LINE_BYTES else None
        except ValueError:  # a torn line, or one nested too deep
            continue
        if _row_fits(row):
            key = row_key(row)
            rows.setdefault(key, {**row, "source": key[0]})
    return list(rows.values())


class LabProgress(StatusLine):
    """One line on stderr: steps done/total (total "?" while sessions are still being opened), agreement
    so far, parse failures, elapsed, ETA. Not a terminal: a line at most every 2 s, and the last one."""

    def __init__(self, total: int | None, already: int, stream=None) -> None:
        super().__init__(total, already, stream)
        self.agree = self.compared = self.parse_failures = 0

    def skip(self) -> None:
        """A step already in compare.jsonl (a resumed run)."""
        self.done += 1
        self.started += 1

    def add(self, row: dict) -> None:
        self.done += 1
        if row["agree"] is not None:
            self.compared += 1
            self.agree += bool(row["agree"])
        self.parse_failures += bool(row["parse_failed"])
        self.draw()

    def line(self) -> str:
        ran, elapsed = self.done - self.started, time.monotonic() - self.t0
        total = "?" if self.total is None else str(self.total)
        eta = "--" if ran == 0 or self.total is None else f"{elapsed / ran * (self.total - self.done):.0f}s"
        agree = f"{self.agree / self.compared:.0%}" if self.compared else "--"
        return (
            f"{self.done}/{total} steps | agree {agree} | parse failures {self.parse_failures} | "
            f"elapsed {elapsed:.0f}s | ETA {eta}"
        )

    def draw(self, force: bool = False) -> None:
        if self.tty or force or self.done == self.total:
            self._last = time.monotonic()
        elif not self._due(2.0):
            return
        self._write(as_line=True)


def variant_versions(prompts, role: str) -> dict[str, str]:
    """Template name -> version of every template the variant holds for ``role``'s requests."""
    from vlmpose_core.engine.prompts import template_version
    from vlmpose_core.engine.vocab import PROMPT_TEMPLATES

    names = [n for n in PROMPT_TEMPLATES if n.startswith(role) or n.startswith(("axes_", "memory_"))]
    return {n: template_version(prompts.text(n)) for n in names}


CALL_ONLY_OPTIONS = frozenset({"timeout", "max_retries", "retry_base_seconds", "cache_dir", "api_key_env"})
"""Agent options that change how a call is made, not what is asked or of whom: a resumed run may change them."""


def answer_options(options: dict) -> dict:
    """The agent options a resumed comparison must keep (server, images, re-asks, reasoning ...)."""
    return {k: v for k, v in sorted(options.items()) if k not in CALL_ONLY_OPTIONS}


def _changed_setting(old: dict, new: dict) -> str | None:
    """The first setting that differs, in words, or None."""
    for key in ("role", "model", "agent", "versions"):
        before, now = old.get(key, {} if key == "agent" else None), new.get(key)
        if before == now:
            continue
        if key == "versions":
            return "the variant's templates changed"
        if key == "agent":
            if not isinstance(before, dict) or not isinstance(now, dict):
                return f"agent options: {before!r} there, {now!r} now"
            name = next(k for k in sorted({*before, *now}) if before.get(k) != now.get(k))
            return f"{name}: {before.get(name)!r} there, {now.get(name)!r} now"
        return f"{key}: {before!r} there, {now!r} now"
    return None


MAX_SETTINGS_BYTES = 1 << 20
"""Largest ``lab.json`` read (a comparison's settings are a few hundred bytes)."""


def _recorded_settings(path: Path) -> dict:
    """The settings in ``lab.json``; a file that holds no settings object is refused in one line (and kept)."""
    from vlmpose_core.engine.session_files import json_value, read_limited

    try:
        old = json_value(read_limited(path, MAX_SETTINGS_BYTES, "prompt-lab settings file"))
    except ValueError:
        old = None
    if not isinstance(old, dict):
        raise VlmposeError(
            f"{path} holds no comparison's settings (not a JSON object); delete it to resume "
            "with these arguments, or use a new --out"
        )
    return old


def check_settings(out: Path, settings: dict) -> bool:
    """Refuse when ``out`` holds a comparison with other settings; write ``lab.json``. True if it is new.

    The settings that must match: role, model, the answer-changing agent options
    (:func:`answer_options`, e.g. ``--api-base``) and the variant's template versions.
    """
    path = out / "lab.json"
    if path.exists():
        what = _changed_setting(_recorded_settings(path), settings)
        if what is not None:
            raise VlmposeError(
                f"--out {out} holds a comparison with other settings ({what}); use the same "
                "arguments to resume, or a new --out"
            )
    new = not path.exists()
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(settings, indent=1))
    return new


def run_compare(
    sources: Sequence[str | Path],
    *,
    role: str,
    prompts_dir: str | Path,
    model: str,
    options: dict | None = None,
    out: str | Path,
    concurrency: int = 8,
    stream=None,
    keep: Callable[[Case], bool] | None = None,
    stop: threading.Event | None = None,
) -> dict:
    """Run the comparison (see the module docstring); returns the summary (also written to ``out``).

    stream : where the progress line goes (default stderr; anything with ``write``/``flush``).
    keep : compare only the cases it accepts (e.g. the steps of one branch; default: every case).
    stop : set it (from another thread) to end the run early: no new calls, answers in flight are
        written, and the summary covers the rows written so far.

    Sessions are opened one after the other while the calls for the ones already open run, so
    opening a large bench output overlaps the model calls. Raises VlmposeError, before any model
    call, for an unknown role, a prompt folder with an unknown template or placeholder, a SOURCE
    that is not a session or bench folder, or SOURCEs with no steps of ``role``; after writing
    what finished, when the model stops answering.
    """
    from vlmpose_core.agents.registry import make_agent
    from vlmpose_core.engine.prompts import PromptSet
    from vlmpose_core.engine.vocab import ROLES
    from vlmpose_core.lab.sources import session_folders
    from vlmpose_core.lab.summary import write_outputs

    if role not in ROLES:
        raise VlmposeError(f"unknown role '{role}'; roles are: {', '.join(ROLES)}")
    if concurrency < 1:
        raise VlmposeError(f"--concurrency must be at least 1, got {concurrency}")
    prompts = PromptSet(directory=prompts_dir)  # an unknown template or placeholder: one line, before any call
    for source in sources:
        session_folders(source)  # neither a session nor a bench output: one line, before any call
    make_agent(model, **(options or {}))  # a bad model name or option: one line before any call
    out = Path(out).expanduser()
    settings = redact_deep(
        {
            "version": 1,
            "role": role,
            "model": model,
            "agent": answer_options(options or {}),
            "prompts": str(Path(prompts_dir).resolve()),
            "sources": [str(Path(s).resolve()) for s in sources],
            "versions": variant_versions(prompts, role),
        }
    )
    created = check_settings(out, settings)
    path = out / "compare.jsonl"
    done = {row_key(r) for r in read_rows(path)}
    progress = LabProgress(None, 0, stream)
    pool = _LabPool(
        prompts,
        frozenset(p.stem for p in Path(prompts_dir).glob("*.txt")),
        model,
        options or {},
        concurrency,
        keep,
        stop,
    )
    try:
        failure = pool.run(sources, role, done, path, progress)
        if path.exists() and path.stat().st_size == 0:
            path.unlink()  # no row written: no empty file left behind
        if not pool.wanted:
            if created:  # nothing was compared: leave no trace of this run
                (out / "lab.json").unlink()
            if failure is not None:  # e.g. a damaged session.json: its own reason, not "no steps"
                raise VlmposeError(failure)
            raise VlmposeError(
                f"{', '.join(str(s) for s in sources)} holds no {role} steps answered by a model "
                f"({len(pool.sessions)} session{'s' if len(pool.sessions) != 1 else ''} read)"
            )
        rows = [r for r in read_rows(path) if row_key(r) in pool.wanted]
        summary = write_outputs(out, rows, settings)
        if failure is not None:
            raise VlmposeError(
                f"{failure}; {len(rows)} of {len(pool.wanted)} steps are in {path}, run the same "
                "command again to continue"
            )
        return summary
    finally:
        for s in pool.sessions:
            s.close()


class _LabPool:
    """Worker threads asking the cases a feeder thread finds while it opens the sessions."""

    def __init__(
        self,
        prompts,
        supplied: frozenset[str],
        model: str,
        options: dict,
        concurrency: int,
        keep: Callable[[Case], bool] | None = None,
        stop: threading.Event | None = None,
    ) -> None:
        self.prompts, self.supplied, self.model, self.options = prompts, supplied, model, options
        self.concurrency = concurrency
        self.sessions: list[RecordedSession] = []
        self.wanted: set[tuple[str, int]] = set()
        self.work: queue.Queue = queue.Queue()
        self.finished: queue.Queue = queue.Queue()
        self.stop = stop if stop is not None else threading.Event()
        self.keep = keep or (lambda _case: True)

    def run(self, sources, role: str, done: set, path: Path, progress: LabProgress) -> str | None:
        """Feed, ask and write every case; the first failure's message (rows written so far stay), or None."""
        feeder = threading.Thread(
            target=self._feed, args=(sources, role, done, progress), name="lab-feeder", daemon=True
        )
        feeder.start()
        threads = [threading.Thread(target=self._worker, name=f"lab-{i}", daemon=True) for i in range(self.concurrency)]
        for t in threads:
            t.start()
        failure, warming = None, None
        from vlmpose_core.bench.runner import end_torn_line

        end_torn_line(path)
        exited = 0
        with path.open("a", encoding="utf-8") as fh:
            while exited < len(threads):  # a worker's "exit" comes after its last row (one queue, in order)
                try:
                    kind, value = self.finished.get(timeout=0.2)
                except queue.Empty:
                    if not any(t.is_alive() for t in threads) and self.finished.empty():
                        break  # a worker ended without its "exit" (a bug): nothing more can come
                    continue
                if kind == "exit":
                    exited += 1
                elif kind == "failed":
                    failure = failure or value
                    self.stop.set()  # no new calls; answers already in flight are still written
                elif kind == "row":
                    fh.write(json.dumps(value) + "\n")
                    fh.flush()
                    progress.add(value)
                    warming = warming or _start_plot_warm_up()
        feeder.join()  # done: the workers ended on the stop marks it queues last
        progress.finish()
        if warming:
            warming.join()
        return failure

    def _feed(self, sources, role: str, done: set, progress: LabProgress) -> None:
        """Open the sessions and queue their cases; after the first session with work, wait for a litellm
        import in progress (the first calls need it; opening more sessions beside it only slows it down)."""
        from vlmpose_core.agents.vlm import wait_for_litellm_import
        from vlmpose_core.lab.sources import iter_sessions

        total, queued = 0, False
        try:
            for session in iter_sessions(list(sources)):
                self.sessions.append(session)
                for case in filter(self.keep, session_cases(session, role)):
                    self.wanted.add(case.key)
                    total += 1
                    if case.key in done:
                        progress.skip()
                    else:
                        self.work.put(case)
                        queued = True
                if self.stop.is_set():
                    break
                if queued:
                    wait_for_litellm_import()
        except VlmposeError as exc:
            self.finished.put(("failed", str(exc).splitlines()[0]))
        except Exception as exc:  # a damaged session must not hang the run
            self.finished.put(("failed", f"{type(exc).__name__}: {exc}"))
        finally:
            progress.total = total
            for _ in range(self.concurrency):
                self.work.put(None)

    def _worker(self) -> None:
        from vlmpose_core.agents.registry import make_agent

        try:
            self._ask_each(make_agent(self.model, **self.options))
        finally:
            self.finished.put(("exit", None))

    def _ask_each(self, agent) -> None:
        """Answer the queued cases until the stop mark (None); results and failures go to ``finished``."""
        while True:
            case = self.work.get()
            if case is None:
                return
            if self.stop.is_set():
                continue
            try:
                self.finished.put(self._ask(agent, case))
            except VlmposeError as exc:
                self.finished.put(("failed", f"step {case.record.index} of {case.session.root}: {exc}"))
            except Exception as exc:  # a bug must not hang the main thread; it ends the run with its reason
                self.finished.put(
                    ("failed", f"step {case.record.index} of {case.session.root}: {type(exc).__name__}: {exc}")
                )

    def _ask(self, agent, case: Case) -> tuple[str, Any]:
        from vlmpose_core.engine.prompts import prompt_versions
        from vlmpose_core.lab.inputs import recorded_request

        rec = case.record
        request = recorded_request(case.session, rec, self.prompts, variant_dir_has=self.supplied)
        versions = prompt_versions(self.prompts, rec.kind, case.session.config_at(rec.index), request.memory)
        started = time.perf_counter()
        try:
            reply = agent.answer(request)
            variant, attempts, error = reply.answer, reply.attempts, None
        except StepError as exc:
            if is_transport_failure(exc):
                return "failed", f"the model failed on step {rec.index} of {case.session.root}: {exc}"
            variant, attempts, error = None, getattr(exc, "attempts", None) or [], str(exc).splitlines()[0]
        return "row", make_row(case, variant, attempts, error, versions, time.perf_counter() - started)


def _start_plot_warm_up() -> threading.Thread:
    """Load matplotlib for the report's figure on a thread while the calls wait on the model (the
    figure is drawn after the last answer; a cold matplotlib made that wait 0.5-1 s longer)."""
    from vlmpose_core.bench.plots import warm_up

    thread = threading.Thread(target=warm_up, name="lab-plot-warm-up", daemon=True)
    thread.start()
    return thread
