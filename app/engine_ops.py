"""Thin adapter between the viewer and :class:`vlmpose_core.engine.engine.Engine`.

Two kinds of functions live here:

- read-only helpers the page uses to display the engine's state (chain, branches, models,
  templates, what can be overridden), called under the app lock; the Engine's accessors take
  its own lock, so these are safe from viser's callback threads too;
- commands, ``op(app, engine, **kwargs) -> [(event, data), ...]``, which run only on the
  engine worker thread and return events for the page; each is what one typed command of
  :mod:`.commands` runs (the page posts those, :meth:`ViewerApp.post`).

The viewer never applies a pose update itself: actions go to the engine (``override`` /
``step``); a gizmo drag only fills a tab's override form (``Engine.action_to``).
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from vlmpose_core.engine.answers import build, is_action, skeleton, summary
from vlmpose_core.engine.session_header import routing_words
from vlmpose_core.errors import VlmposeError
from vlmpose_core.engine.vocab import step_answer_kind

# ---- construction ------------------------------------------------------------------------

def create_engine(scene, instruction: str, model: str, session_dir: Path, config, *,
                  agent_options: dict | None = None, scene_args: dict | None = None, models: dict | None = None):
    """A new engine. ``agent_options``: the viewer's command-line agent options (``loop_options.agent_options``);
    ``models`` (role -> {"model", "options"}, e.g. the old engine's on Reset) keeps every role's model and
    options, with the command line's call settings (:func:`with_call_settings`) over them."""
    from vlmpose_core.agents.registry import Engine

    options = dict(agent_options or {})
    if not models:
        return Engine.create(scene, instruction, model=model, agent_options=options, session_dir=session_dir,
                             config=config, scene_args=scene_args)
    role_options = {role: with_call_settings(spec.get("options") or {}, options) for role, spec in models.items()}
    first_role, first = next(iter(models.items()))
    engine = Engine.create(scene, instruction, model=first["model"],
                           role_models={r: spec["model"] for r, spec in models.items()},
                           agent_options=role_options[first_role], session_dir=session_dir,
                           config=config, scene_args=scene_args)
    for role, spec in models.items():
        if role_options[role] != role_options[first_role] and role in engine.models:
            engine.set_agent(role, spec["model"], **role_options[role])
    return engine


def models_to_keep(engine, model: str, command_line: dict) -> dict:
    """Role -> {"model", "options"} a Reset keeps: each role's model with the options it is made with here
    (routing only from this process); a role whose recorded routing waits for the person
    (``Engine.routing_to_confirm``) gets the command line's ``model`` and options instead."""
    waiting = engine.routing_to_confirm
    return {role: ({"model": model, "options": dict(command_line)} if role in waiting else
                   {"model": spec["model"], "options": engine.agent_options(role)})
            for role, spec in engine.models.items()}


def call_settings(options: dict) -> dict:
    """The agent's call settings among ``options`` (image policy, format, timeout, ... : the shared
    ``AGENT_FLAGS``), not its connection (model, API base, key variable, router), which the Model tab may change."""
    from vlmpose_core.cli.commands.loop_options import AGENT_FLAGS

    names = {opt for _flag, _dest, opt, *_rest in AGENT_FLAGS}
    return {key: value for key, value in options.items() if key in names}


def with_call_settings(role_options: dict, command_line: dict | None) -> dict:
    """A role's options with the command line's call settings over them (as ``Engine.open`` merges them)."""
    return {**dict(role_options), **call_settings(command_line or {})}


def open_engine(session_dir: Path, scene, agent_options: dict | None = None) -> tuple[Any, str | None]:
    """Reopen a session: (engine, None), or (engine, why it is read-only) when another process writes it
    (a viewer or ``vlmpose run``: readers never lock, so its steps are shown; running it is refused).
    ``agent_options`` (the command line's) go over the recorded ones for this process only, never recorded
    (as ``vlmpose run`` does on resume)."""
    from vlmpose_core.agents.registry import Engine

    engine = Engine.open(session_dir, scene=scene, agent_options=agent_options or None)
    try:
        engine.session.repair()  # a torn last line is cut now, so the page can say so before the first step
    except VlmposeError:
        if not written_elsewhere(session_dir):
            raise
        return engine, read_only_reason(session_dir)
    return engine, None


def written_elsewhere(session_dir: Path) -> bool:
    """True when another process holds the session's write lock (``flock`` on its lock file, which every
    writer takes and the system drops when that process ends); this process's own lock never counts."""
    import fcntl

    from vlmpose_core.engine.session import LOCK_FILE

    try:
        fd = os.open(Path(session_dir) / LOCK_FILE, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)  # closing drops the probe's own shared lock
    return False


def read_only_reason(session_dir: Path) -> str:
    """The one line a read-only viewer answers Step, Run and every other change with."""
    return (f"another process (a viewer or vlmpose run) is writing this session, so this viewer shows it "
            f"read-only; to run it here, end that process and open it again with vlmpose-viewer --session "
            f"{session_dir}")


def new_session_dir(old: Path) -> Path:
    """A fresh sibling folder for a new run (Reset), e.g. ``kitchen-20261212-080000+081502``."""
    old = Path(old)
    base = old.name.split("+")[0]
    candidate = old.parent / f"{base}+{time.strftime('%H%M%S')}"
    n = 2
    while candidate.exists():
        candidate = old.parent / f"{base}+{time.strftime('%H%M%S')}-{n}"
        n += 1
    return candidate


def is_session(path: Path) -> bool:
    return (Path(path) / "session.json").is_file()


def session_instruction(path: Path) -> str | None:
    """The session's instruction; its whole folder is read and checked, so a damaged session is refused in
    one line before anything is served (the engine, opened in the background, reads it again)."""
    from vlmpose_core.engine.session import Session

    return Session.open(Path(path)).header.get("instruction")


def session_header(path: Path) -> dict:
    """The header (session.json) of session folder ``path``, checked as ``Session.open`` checks it, without
    reading its steps (a long session's events take seconds to parse)."""
    from vlmpose_core.engine.session import Session
    from vlmpose_core.engine.session_files import confined
    from vlmpose_core.engine.session_header import HEADER_FILE, clean_header, read_header

    root = Path(path)
    if not (root / HEADER_FILE).is_file():
        return Session.open(root).header  # refused in one line, as Session.open says it
    return clean_header(read_header(confined(root, ".", HEADER_FILE, "session header")))


# ---- read-only views ---------------------------------------------------------------------

def branches(engine) -> list[int]:
    return [b.branch for b in engine.branches] if engine is not None else [0]


def target_and_length(engine) -> tuple[str | None, float | None]:
    return engine.target, engine.axis_length


def axis_length(engine) -> float | None:
    return None if engine is None else engine.axis_length


def step_images(engine, record, max_px: int | None = None) -> list[np.ndarray]:
    """The images step ``record`` showed the model (:meth:`Engine.step_images`), or [] when they cannot be
    read (no session, a damaged file): the page shows the step without them; ``max_px``: each shrunk to
    that longest side (the full-size images are not kept)."""
    if engine is None:
        return []
    try:
        images = engine.step_images(record)
    except VlmposeError:
        return []
    if max_px is None:
        return images
    from .scene_view import cap_image

    return [cap_image(pixels, max_px) for pixels in images]


def camera_from_dict(data: dict) -> Any:
    from vlmpose_core.geometry.camera import Camera

    return Camera.from_json(data)


def current_target_pose(engine) -> np.ndarray | None:
    return engine.pose


def candidate_pose(engine, record) -> np.ndarray | None:
    """(4, 4) pose a proposal's (applied or overriding) answer gives the target, from its ``pose_before``.

    Computed by the engine (:meth:`Engine.pose_after`, Eq. 5), for the ghost of a proposal that
    is not applied yet.
    """
    if record.kind != "propose" or record.pose_before is None or not is_action(record.answer) or not record.target:
        return None
    return engine.pose_after(record.target, np.asarray(record.pose_before, dtype=float), record.answer)


def proposal_ghost(record, pose_of) -> tuple[int, np.ndarray] | None:
    """``(iteration - 1, candidate pose)`` for a proposal's ghost (0-based iteration: its colour), else None.

    pose_of : ``record -> (4, 4) | None``, e.g. a cache of :func:`candidate_pose`.
    """
    cand = pose_of(record) if record.kind == "propose" else None
    return None if cand is None else (int(record.iteration) - 1, cand)


def template_text(engine, name: str) -> str:
    return engine.template(name)


def models_markdown(engine, command_line: dict | None = None) -> str:
    """The Model tab's table: each role's model, API base and call settings in use, spelled as the flags
    that set them (``command_line``: the viewer's agent options, over the recorded ones)."""
    from vlmpose_core.cli.commands.loop_options import AGENT_FLAGS

    from vlmpose_core.secrets import redact

    flag_of = {opt: flag for flag, _dest, opt, *_rest in AGENT_FLAGS}
    rows = ["| role | model | settings |", "| --- | --- | --- |"]
    for role, spec in engine.models.items():
        options = with_call_settings(engine.agent_options(role), command_line)  # routing: this process's only
        base = options.get("api_base")
        settings = " ".join(f"`{flag_of[key]} {value}`" for key, value in call_settings(options).items())
        rows.append(f"| {role} | `{spec['model']}`{f' @ {redact(base)}' if base else ''} | {settings or 'defaults'} |")
    text = "**Models in use** (changes apply from the next step):\n\n" + "\n".join(rows)
    if engine.routing_to_confirm:
        text += ("\n\n**Recorded, not used:** this session was recorded with "
                 f"`{routing_words(engine.routing_to_confirm)}`. A session's files never choose where requests go: "
                 "nothing is called until you press **Use this model** (the fields below suggest the recorded "
                 "model) or start the viewer with these options.")
    return text


def routing_suggestion(engine) -> tuple[str, str, str] | None:
    """(role choice, model name, API base) the Model tab suggests for a reopened session whose recorded
    routing this process was not given (``Engine.routing_to_confirm``); None when there is none."""
    missing = engine.routing_to_confirm
    if not missing:
        return None
    first = next(iter(missing))
    model = engine.models[first]["model"]
    base = missing[first].get("api_base") or ""
    base = str(base[0] if isinstance(base, (list, tuple)) and base else base)
    same = all(engine.models[r]["model"] == model and missing[r].get("api_base") == missing[first].get("api_base")
               for r in missing)
    return ("all roles" if same and len(missing) == len(engine.models) else first), model, base


def override_state(engine) -> dict[str, Any]:
    """What the Override tab may do now: {"action", "verdict", "answer": wire | None, "text"}.

    Read without preparing (rendering) the next step: a redraw never waits for a render."""
    nxt = engine.next_step()
    next_kind = None if nxt is None else nxt[0]
    head = engine.steps[engine.head] if engine.head is not None else None
    if next_kind is not None and engine.waiting_for_person:
        kind = next_kind
        return {"action": kind == "propose", "verdict": kind == "evaluate", "answer": None, "person": True,
                "text": f"**The {kind.replace('_', ' ')} step waits for your answer.** "
                        + {"propose": "Set t̂ / axis / angle (or drag the target) and press **Override action**.",
                           "evaluate": "Choose the verdict and the supporting view, then **Override verdict**."}
                        .get(kind, "Type the answer as JSON below and press **Send answer**.")}
    if head is not None and head.kind == "propose" and head.error is None and next_kind == "apply":
        return {"action": True, "verdict": False, "answer": head.answer, "person": False,
                "text": "The proposer's action is **not applied yet**: edit it (or drag the target) and press "
                        "**Override action** to apply your version, or press Step to apply it as it is."}
    if head is not None and head.kind == "evaluate" and head.error is None and next_kind is not None:
        return {"action": False, "verdict": True, "answer": head.answer, "person": False,
                "text": "The last verdict has not taken effect yet: you may override it."}
    return {"action": False, "verdict": False, "answer": None, "person": False,
            "text": "_Nothing to override now: an action can be edited after the proposer answers and before "
                    "it is applied; a verdict right after the evaluation._"}


def answer_stub(engine) -> str:
    """A JSON answer skeleton for the step waiting for a person (shown in the answer box)."""
    nxt = engine.next_step()
    if nxt is None or not engine.waiting_for_person:
        return ""
    return json.dumps(skeleton(step_answer_kind(nxt[0], euler=engine.config.euler)))


def compare_markdown(old, new) -> str:
    """Old and new answers of a re-run step side by side (an HTML-free markdown table)."""
    table = _compare_table(old, new)
    if getattr(new, "templates", None):
        names = ", ".join(f"`{n}`" for n in new.templates)
        table += (f"\n\nThe edited {names} template was used **for this step only**; the template in use is "
                  "unchanged (press **Use edited template** to keep the edit).")
    return table


def _compare_table(old, new) -> str:
    def cell(rec) -> str:
        body = (rec.error or "—") if rec.answer is None else summary(rec.answer).replace("|", "/")
        reason = ("" if rec.answer is None else rec.answer.reasoning).replace("|", "/").replace("\n", " ")
        return f"{body}<br>{reason}" if reason else body

    return (f"**Re-run of step #{old.index}** ({old.kind}) → new step #{new.index} on branch {new.branch}\n\n"
            f"| before (`{old.model}`) | after (`{new.model}`) |\n| --- | --- |\n| {cell(old)} | {cell(new)} |")


def compare_diff_html(old, new) -> str:
    """Unified diffs of a re-run: the prompt sent (the filled template, before -> after) and the raw answers."""
    def prompt(rec) -> str:
        return (rec.system + "\n\n" + rec.user).strip()

    names = (f"#{old.index}", f"#{new.index}")
    return (diff_html("Prompt (template as filled), before → after", prompt(old), prompt(new), names)
            + diff_html("Raw answer, before → after", old.raw or "", new.raw or "", names))


def diff_html(title: str, a: str, b: str, names: tuple[str, str] = ("before", "after")) -> str:
    """A coloured unified diff of two texts under ``title`` (``names``: the two sides' labels), or "no difference"."""
    import difflib
    import html

    lines = list(difflib.unified_diff(a.splitlines(), b.splitlines(), *names, lineterm="", n=2))
    if not lines:
        return f"<div><b>{html.escape(title)}</b>: no difference</div>"
    colour = {"+": "#1a7f37", "-": "#cf222e", "@": "#6f42c1"}
    rows = "".join(f"<span style='color:{colour.get(ln[:1], 'inherit')}'>{html.escape(ln)}</span>\n"
                   for ln in lines)
    return (f"<div><b>{html.escape(title)}</b></div><pre style='white-space: pre-wrap; overflow-wrap: anywhere; "
            f"font-size: 0.75em; margin: 0 0 6px 0'>{rows}</pre>")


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


# ---- text for people ----------------------------------------------------------------------

_MODEL_FACING = re.compile(r"\s*\.?\s*Reply with one JSON object[^.]*\.?")
_PROVIDER = re.compile(r"LLM Provider NOT provided\..*?(?=\s—\s|$)", re.S)
MAX_LINE = 320


def people_text(text: str) -> str:
    """An error text for the page: without the sentence meant for the model, litellm's advice shortened
    to one line, a repeated "<role> step failed:" prefix dropped."""
    out = _MODEL_FACING.sub(".", str(text)).replace("..", ".")
    out = _PROVIDER.sub("litellm knows no provider for this model name (check the spelling, or use "
                        "'provider/name', e.g. 'openai/<served-name>' with an API base)", out)
    out = re.sub(r"^(evaluator|proposer|view_choice|target_selection) step failed: ", "", out)
    out = " ".join(out.split())
    if len(out) > MAX_LINE:
        advice = out.rfind(" — ")
        tail = out[advice:] if advice > 0 and len(out) - advice < 160 else ""
        out = out[: MAX_LINE - len(tail)].rstrip() + "…" + tail
    return out




def check_model_name(name: str) -> None:
    """Refuse a model name litellm cannot route (no network call; see ``engine.agent.check_model_name``)."""
    from vlmpose_core.agents.registry import check_model_name as check

    check(name)


# ---- commands (engine thread only) -------------------------------------------------------

def set_model(app, engine, *, role: str, name: str, api_base: str = "") -> list:
    if not name:
        raise VlmposeError("type a model name (or pick a preset) first")
    if name.startswith("openai/") and not api_base and name == "openai/local-model":
        raise VlmposeError("'openai/<served-name>' needs the API base of your local server, "
                           "e.g. http://127.0.0.1:1234/v1")
    check_model_name(name)
    roles = "all" if role == "all roles" else role
    engine.set_agent(roles, name, api_base=api_base or None)  # an empty field clears the old API base
    return [("timeline", None), ("notice", {"title": "Model changed",
                                            "body": f"{roles}: {name} (from the next step)", "error": False})]


def _answer_or_override(engine, answer: Any, expect: str) -> list:
    """A person's answer through the engine's policy (``Engine.answer_as_person``), as page events."""
    records = engine.answer_as_person(answer, kind=expect, by="person")
    events: list = [("timeline", None)]
    for rec in records:
        events.append(("record", rec))
    return events + (_after_step(engine) if records else [])


def _after_step(engine) -> list:
    nxt = engine.pending()
    if nxt is None:
        engine.write_result()
        return [("done", engine.result().to_json())]
    if nxt.waits_for_person:
        return [("waiting", nxt)]
    return []


PERSON_REASONING = "set by a person in the viewer"
"""The reasoning recorded with an action or verdict typed in the page."""


def person_action(engine, *, translation, axis: str, angle: float, euler=None):
    """The typed proposer action the override fields give (Euler angles when the engine's config uses
    them, else an axis and an angle); translation in axis units, angles in degrees."""
    t_hat = tuple(float(x) for x in translation)
    if engine.config.euler:
        rotation = tuple(float(x) for x in (euler if euler is not None else (0.0, 0.0, 0.0)))
        return build("proposer_euler", translation=t_hat, rotation=rotation, reasoning=PERSON_REASONING)
    return build("proposer", translation=t_hat, dominant_rotation_axis=axis, angle=float(angle),
                 reasoning=PERSON_REASONING)


def override_action(app, engine, *, translation, axis: str, angle: float, euler=None) -> list:
    action = person_action(engine, translation=translation, axis=axis, angle=angle, euler=euler)
    return _answer_or_override(engine, action, "propose")


def override_verdict(app, engine, *, faithful: bool, view: int) -> list:
    verdict = build("evaluator", faithfulness="Yes" if faithful else "No", image_number=int(view),
                    reasoning=PERSON_REASONING)
    return _answer_or_override(engine, verdict, "evaluate")


def send_answer(app, engine, *, text: str) -> list:
    pending = engine.pending()
    if pending is None or not pending.waits_for_person:
        raise VlmposeError("no step is waiting for a person's answer")
    rec = engine.step(answer=text, by="person")
    return [("record", rec)] + _after_step(engine)


def rewind(app, engine, *, index: int) -> list:
    branch = engine.rewind(int(index))
    return [("timeline", None), ("notice", {"title": "New branch",
                                            "body": f"branch {branch} continues from just before step #{index}",
                                            "error": False})]


def switch_branch(app, engine, *, branch: int) -> list:
    if int(branch) == int(engine.branch):
        return []
    engine.checkout(int(branch))
    return [("timeline", None)]


def set_template(app, engine, *, role: str, text: str) -> list:
    engine.set_template(role, text)
    return [("notice", {"title": "Template in use", "body": f"the edited {role} template is used from the next step",
                        "error": False})]


def reset_template(app, engine, *, role: str) -> list:
    engine.set_template(role, None)
    return [("template", engine.template(role)),
            ("notice", {"title": "Template reset", "body": f"{role} is the shipped template again", "error": False})]


def rerun(app, engine, *, index: int, role: str, text: str) -> list:
    """Re-run step ``index`` with the edited template as a new branch; returns old and new records."""
    old = engine.records()[int(index)]
    if old.kind == "apply":
        raise VlmposeError("an apply step has no prompt; select an evaluation or a proposal to re-run")
    from vlmpose_core.engine.prompts import PromptSet

    if text.strip():  # check the edit before opening a branch
        PromptSet(overrides={role: text})
    was_on = int(engine.branch)
    engine.rewind(int(index))
    nxt = engine.next_step()
    if nxt is None or nxt[0] != old.kind:  # back where the run was, with no edited template left behind
        engine.checkout(was_on)
        raise VlmposeError(f"step #{index} cannot be re-run from here (the next step would be "
                           f"{nxt[0] if nxt else 'none'})")
    engine.set_step_templates({role: text} if text.strip() else None)  # this step only
    pending = engine.pending()
    if pending.waits_for_person:
        return [("timeline", None), ("waiting", pending)]
    new = engine.step()
    return [("record", new), ("rerun", (old, new))]


def rename_object(app, engine, *, old: str, new: str) -> list:
    """Rename a scene object (before the first step); the page re-labels it everywhere."""
    new = str(new).strip()
    if not old or not new:
        raise VlmposeError("choose an object and type its new name first")
    engine.rename_object(old, new)
    return [("renamed", (old, new)), ("timeline", None),
            ("notice", {"title": "Object renamed", "body": f"'{old}' is now '{new}' in the prompts and the timeline",
                        "error": False})]


def add_note(app, engine, *, index: int, text: str, score: int | None) -> list:
    """Record a person's note on step #index (the step list and the exported recording show it)."""
    engine.add_note(index, text, score)
    return [("timeline", None), ("notice", {"title": "Note added", "body": f"on step #{index}", "error": False})]


def notes_by_step(engine) -> dict[int, list]:
    """Step id -> the notes on it (``events.NoteEvent``), oldest first."""
    notes: dict[int, list] = {}
    for note in engine.notes:
        notes.setdefault(int(note.step), []).append(note)
    return notes


def export_glb(app, engine, *, client_id: Any = None) -> list:
    """Write ``final_scene.glb`` in the session folder and send it to the tab as a download."""
    from vlmpose_core.scene.io import save_scene_glb

    folder = engine.session_dir or app.session_dir
    path = Path(save_scene_glb(engine.scene, Path(folder) / "final_scene.glb", engine.poses))
    return [("download", (client_id, path.name, path.read_bytes())),
            ("export", f"Final scene written to `{path}` and sent to your browser as a download")]


def export_result(app, engine, *, client_id: Any = None) -> list:
    """Write ``result.json``, copy the scene into the session (so the folder reopens anywhere), send the file."""
    from vlmpose_core.engine.session_scene import embed_scene

    if engine.session is None:
        raise VlmposeError("this run has no session folder to write result.json to")
    note = ""
    if engine.scene.source is not None:
        embed_scene(engine.session, engine.scene.source)
        note = "; the scene is copied into the session folder, so the folder alone reopens on another machine"
    result = engine.result().to_json()
    path = engine.write_result()
    path = Path(path)
    return [("download", (client_id, "result.json", path.read_bytes())),
            ("export", f"`result.json` ({result['status']}) written to `{path}` and sent to your browser "
                       f"as a download{note}")]
