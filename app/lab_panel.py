"""The Prompt lab tab: score a prompt variant on this session's recorded steps, from the page.

A lab run calls :func:`vlmpose_core.lab.compare.run_compare` (the code behind ``vlmpose prompts
compare``) on its own thread, one thread per run, never on the engine worker: the lab makes many
model calls with its own concurrency while the tab stays usable. Its output folder is
``SESSION/lab/<YYYYmmdd-HHMMSS>/`` with the files the CLI writes (``lab.json``, ``compare.jsonl``,
``summary.json``, ``report.md``) and ``prompts/``, the variant's templates when the variant is the
Prompts tab's text box. Choosing a changed step selects it in this tab's timeline and shows both
answers and the template diff: the exact text the step was asked with (its session keeps each
template text once, by version) against the variant's.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

from vlmpose_core.engine.vocab import ROLES
from vlmpose_core.errors import VlmposeError

from .diffs import diff_html
from .state import people_text

SCOPES = ("This branch", "All branches", "A folder")
"""Which recorded steps a lab run asks again: the branch this tab shows, every branch, or a SOURCE folder."""
NO_STEP = "(choose a changed step)"


class LabPanel:
    """The controls and results of the Prompt lab tab; ``tab`` is the :class:`.tab.Tab` it belongs to."""

    def __init__(self, gui: Any, tab: Any) -> None:
        self.tab = tab
        self.run_thread: threading.Thread | None = None
        self.stop_event = threading.Event()
        self.out: Path | None = None
        self.rows: dict[str, dict] = {}  # dropdown label -> compare.jsonl row of a changed step
        self.variant: dict[str, str] = {}  # the last run's variant: template name -> text
        self.in_use: dict[str, str] = {}  # the templates in use when it started (for steps that kept no text)
        self.recorded_texts: dict[str, dict[str, tuple[str, str]]] = {}  # source -> version -> (name, text)
        gui.add_markdown(
            "Ask the recorded steps of one role again with a prompt variant and compare the answers "
            "(the same as `vlmpose prompts compare`). The variant is the **Prompts** tab's template "
            "text, or a folder of templates."
        )
        self.scope = gui.add_dropdown("Lab steps", SCOPES, initial_value=SCOPES[0])
        self.source = gui.add_text("Lab source folder", "", hint="a session or vlmpose bench folder (for 'A folder')")
        self.role = gui.add_dropdown("Lab role", ROLES, initial_value="evaluator")
        self.folder = gui.add_text(
            "Lab template folder",
            "",
            hint="blank: the Prompts tab's template text; templates missing from a folder are the shipped ones",
        )
        self.model = gui.add_text("Lab model", "", hint="blank: the role's model in use")
        self.api_base = gui.add_text("Lab API base", "", hint="blank: the role's API base in use")
        self.concurrency = gui.add_number("Lab concurrency", 8, min=1, max=64, step=1)
        self.run = gui.add_button(
            "Run lab",
            hint="Ask every chosen step again with the variant (a thread of its own: the timeline stays usable)",
        )
        self.stop = gui.add_button(
            "Stop lab",
            disabled=True,
            hint="No new calls; answers in flight are written and the summary covers what finished",
        )
        self.status = gui.add_markdown("_No lab run yet._")
        self.summary = gui.add_markdown("")
        self.changed = gui.add_dropdown(
            "Lab changed step",
            (NO_STEP,),
            initial_value=NO_STEP,
            hint="the steps whose answers changed; choosing one selects it in the timeline",
        )
        self.answers = gui.add_markdown("")
        self.diff = gui.add_html("")
        self.run.on_click(lambda _e: self.start())
        self.stop.on_click(lambda _e: self.stop_event.set())
        self.changed.on_update(lambda _e: self.show_changed(self.changed.value))

    # ---- a run ---------------------------------------------------------------------------
    def start(self) -> None:
        """Read this tab's choices (under the app lock) and start the run's thread; bad input is one line."""
        if self.run_thread is not None and self.run_thread.is_alive():
            return
        try:
            with self.tab.app.lock:
                job = self._job()
        except VlmposeError as exc:
            self._say(f"**Lab:** {people_text(str(exc))}", error=True)
            return
        self.stop_event = threading.Event()
        self.out, self.rows, self.variant, self.in_use = job["out"], {}, job.pop("variant"), job.pop("in_use")
        self.recorded_texts = {}
        self.changed.options, self.changed.value = (NO_STEP,), NO_STEP
        self.summary.content = self.answers.content = self.diff.content = ""
        self.run.disabled, self.stop.disabled = True, False
        self.status.content = f"**Lab running** ({job['model']}): opening the steps… Results go to `{job['out']}`."
        self.run_thread = threading.Thread(target=self._run, args=(job,), name="vlmpose-lab", daemon=True)
        self.run_thread.start()

    def _job(self) -> dict[str, Any]:
        """What the run needs, read now (the run's thread never touches the engine in use)."""
        from vlmpose_core.lab.compare import source_key

        engine = self.tab.engine
        if engine is None or engine.session_dir is None:
            raise VlmposeError("no session to compare on yet")
        session = Path(engine.session_dir)
        role = self.role.value
        scope = self.scope.value
        if scope == "A folder":
            if not self.source.value.strip():
                raise VlmposeError("type a session or vlmpose bench folder in 'Lab source folder'")
            sources, keep = [Path(self.source.value.strip()).expanduser()], None
        else:
            sources = [session]
            keep = None
            if scope == "This branch":
                here, ids = source_key(session), {int(r.index) for r in self.tab.chain()}
                keep = lambda case: case.key[0] == here and case.record.index in ids  # noqa: E731
        from vlmpose_core.engine.session_files import confined

        out = confined(session, ".", "lab", "the session's lab folder") / time.strftime("%Y%m%d-%H%M%S")
        while out.exists():
            out = out.with_name(out.name + "+")
        model, options = lab_model(engine, role, self.model.value, self.api_base.value)
        if self.folder.value.strip():
            prompts = Path(self.folder.value.strip()).expanduser()
            texts = {p.stem: p.read_text(encoding="utf-8") for p in sorted(prompts.glob("*.txt"))}
        else:
            name = self.tab.panels.prompt_role.value
            texts, prompts = {name: self.tab.panels.template.value}, out / "prompts"
        return {
            "sources": sources,
            "keep": keep,
            "role": role,
            "model": model,
            "options": options,
            "out": out,
            "prompts": prompts,
            "texts": texts if not self.folder.value.strip() else None,
            "concurrency": int(self.concurrency.value),
            "session": source_key(session),
            "variant": texts,
            "in_use": {name: engine.template(name) for name in texts},
        }

    def _run(self, job: dict[str, Any]) -> None:
        """The run's thread: the lab's own pool makes the calls; the progress line and the summary land here."""
        from vlmpose_core.lab.compare import read_rows, run_compare
        from vlmpose_core.lab.summary import changed_rows

        try:
            if job["texts"] is not None:
                job["prompts"].mkdir(parents=True, exist_ok=True)
                for name, text in job["texts"].items():
                    (job["prompts"] / f"{name}.txt").write_text(text, encoding="utf-8")
            summary = run_compare(
                job["sources"],
                role=job["role"],
                prompts_dir=job["prompts"],
                model=job["model"],
                options=job["options"],
                out=job["out"],
                concurrency=job["concurrency"],
                stream=_ProgressLine(self._progress),
                keep=job["keep"],
                stop=self.stop_event,
            )
        except VlmposeError as exc:
            self._say(f"**Lab run failed:** {people_text(str(exc))}", error=True)
            self._done()
            return
        except Exception as exc:  # noqa: BLE001 - a bug ends this lab run, never the tab
            self._say(f"**Lab failed:** {type(exc).__name__}: {exc}", error=True)
            self._done()
            return
        rows = changed_rows(read_rows(job["out"] / "compare.jsonl"))
        self.rows = {changed_label(r, job["session"]): r for r in rows}
        stopped = " (stopped early: the figures cover the steps that finished)" if self.stop_event.is_set() else ""
        self.status.content = f"**Lab done**{stopped}: results in `{job['out']}` (summary.json, report.md)."
        self.summary.content = summary_markdown(summary)
        self.changed.options = (NO_STEP, *self.rows) if self.rows else (NO_STEP,)
        self._done()

    def _progress(self, line: str) -> None:
        self.status.content = f"**Lab running:** {line}. Results go to `{self.out}`."

    def _done(self) -> None:
        self.run.disabled, self.stop.disabled = False, True

    def _say(self, text: str, *, error: bool = False) -> None:
        self.status.content = text
        if error:
            self.tab.notify("Prompt lab", text.split(":**", 1)[-1].strip(), error=True)

    # ---- a changed step ------------------------------------------------------------------
    def show_changed(self, label: str) -> None:
        """Both answers of a changed step and the template diff; a step of this session is selected in the timeline."""
        row = self.rows.get(label)
        if row is None:
            self.answers.content = self.diff.content = ""
            return
        self.answers.content = answers_markdown(row)
        self.diff.content = self.step_diff(row)
        engine = self.tab.engine
        from vlmpose_core.lab.compare import source_key

        if engine is not None and engine.session_dir is not None and row["source"] == source_key(engine.session_dir):
            self.tab.select_step(int(row["step"]))
        else:
            self.answers.content += (
                f"\n\nA step of another session: `vlmpose-viewer --session {row['source']} --step {row['step']}`"
            )

    def step_diff(self, row: dict) -> str:
        """HTML: for each template of the variant the step used, the exact text it was asked with
        (kept in its session, by version) -> the variant's text."""
        from vlmpose_core.engine.prompts import template_version
        from vlmpose_core.lab.versions import redaction_note, shipped_template_text

        recorded = row.get("recorded_prompt_versions") or {}
        texts = self._texts_of(row["source"])
        parts = []
        for name, variant in self.variant.items():
            if recorded and name not in recorded:
                continue  # a template of the variant this step was not filled from
            version = recorded.get(name)
            known = (texts.get(version) or shipped_template_text(version)) if isinstance(version, str) else None
            new = f"variant (version {template_version(variant)})"
            if known is not None and isinstance(version, str):
                note = redaction_note(version, known[1])
                title = f"Template {name}: recorded (version {version}{'; ' + note if note else ''}) → {new}"
                parts.append(diff_html(title, known[1], variant, (f"recorded {version}", "variant")))
                continue
            why = (
                f"its text (version {version}) is not in the session"
                if version
                else "the step names no template version"
            ) + " (recorded before template texts were kept)"
            parts.append(
                diff_html(
                    f"Template {name}: {why}; in use at the run's start → {new}",
                    self.in_use.get(name, ""),
                    variant,
                    ("in use", "variant"),
                )
            )
        return "".join(parts)

    def _texts_of(self, source: str) -> dict[str, tuple[str, str]]:
        """Version -> (name, text) of one session's kept template texts (read once per run)."""
        from vlmpose_core.lab.versions import recorded_template_texts

        if source not in self.recorded_texts:
            try:
                self.recorded_texts[source] = recorded_template_texts(source)
            except VlmposeError:  # the folder went away or is damaged: the note says no text was found
                self.recorded_texts[source] = {}
        return self.recorded_texts[source]

    def close(self) -> None:
        """The tab closed: a lab run in flight stops making calls (what finished stays in its folder)."""
        self.stop_event.set()


class _ProgressLine:
    """A text stream for the lab's progress line that shows each line in the tab."""

    def __init__(self, show) -> None:
        self.show = show

    def write(self, text: str) -> None:
        text = text.replace("\r", "").replace("\x1b[K", "").strip()
        if text:
            self.show(text.splitlines()[-1])

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def changed_label(row: dict, session: str) -> str:
    """A changed step's dropdown label: "#N: recorded → variant" (with the session's name when it is another one)."""
    from vlmpose_core.lab.summary import answer_words, typed_answer

    where = "" if row["source"] == session else f" ({Path(row['source']).name})"
    return (
        f"#{row['step']}{where}: {answer_words(typed_answer(row, 'recorded'))} → "
        f"{answer_words(typed_answer(row, 'variant'))}"
    )


def summary_markdown(summary: dict) -> str:
    """The figures of a lab run's summary.json as a table (the same numbers, rounded for reading)."""

    def pct(x: float | None) -> str:
        return "n/a" if x is None else f"{x:.1%}"

    rows = [
        f"| steps | {summary['steps']} |",
        f"| agreement | {pct(summary['agreement'])} (of {summary['agreement_of']}) |",
    ]
    if summary["flips"] is not None:
        rows.append(
            f"| flips Yes → No / No → Yes | {summary['flips']['yes_to_no']} / {summary['flips']['no_to_yes']} |"
        )
    pf = summary["parse_failures"]
    rows.append(f"| parse failures recorded / variant | {pf['recorded']} / {pf['variant']} |")
    acc = summary["accuracy"]
    if acc is None:
        rows.append(f"| accuracy | not scored: {summary['truth']} |")
    else:
        ci = "n/a" if acc["ci95"] is None else f"[{acc['ci95'][0]:+.1%}, {acc['ci95'][1]:+.1%}]"
        rows.append(
            f"| accuracy recorded / variant | {pct(acc['recorded'])} / {pct(acc['variant'])} "
            f"(n = {acc['n']}; difference {acc['difference']:+.1%}, 95% interval {ci}) |"
        )
    tokens = summary["tokens"]
    rows.append(f"| tokens prompt / completion | {tokens['prompt']} / {tokens['completion']} |")
    cost = summary["cost"]
    rows.append(f"| cost | {'n/a' if cost is None else f'${cost:.4f}'} |")
    return "**Lab summary**\n\n| figure | value |\n| --- | --- |\n" + "\n".join(rows)


def answers_markdown(row: dict) -> str:
    """The recorded and the variant answer of one compare.jsonl row, with their reasoning."""
    from vlmpose_core.lab.summary import answer_words, typed_answer

    def cell(side: str) -> str:
        answer = typed_answer(row, side)
        if answer is None:
            return "(no answer)" + (f": {row['error']}" if side == "variant" and row.get("error") else "")
        reason = answer.reasoning.replace("|", "/").replace("\n", " ")
        return f"{answer_words(answer)}<br>{reason}" if reason else answer_words(answer)

    return (
        f"**Step #{row['step']}** ({row['kind']})\n\n| recorded | variant |\n| --- | --- |\n"
        f"| {cell('recorded')} | {cell('variant')} |"
    )


def lab_model(engine, role: str, name: str = "", api_base: str = "") -> tuple[str, dict]:
    """(model, agent options) for a prompt-lab run of ``role``: the role's model and options in use unless a
    name or an API base is given (a given name drops the role's options, a given API base replaces its own)."""
    role = role if role in engine.models else next(iter(engine.models))
    spec = engine.models[role]
    model = name.strip() or spec["model"]
    options = engine.agent_options(role) if model == spec["model"] else {}  # routing: this process's only
    if api_base.strip():
        options["api_base"] = api_base.strip()
    elif model == spec["model"]:
        engine.check_routing(role)  # the recorded routing is not used: the person chooses it first
    return model, options
