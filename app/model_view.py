"""The Model tab's text: each role's model and settings in use, and the model a reopened session suggests."""

from __future__ import annotations

from vlmpose_core.cli.fields import as_flags
from vlmpose_core.engine.session_header import routing_words

from .sessions import call_settings, with_call_settings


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
        text += (
            "\n\n**Recorded, not used:** this session was recorded with "
            f"`{as_flags(routing_words(engine.routing_to_confirm))}`. A session's files never choose where requests go: "
            "nothing is called until you press **Use this model** (the fields below suggest the recorded "
            "model) or start the viewer with these options."
        )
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
    same = all(
        engine.models[r]["model"] == model and missing[r].get("api_base") == missing[first].get("api_base")
        for r in missing
    )
    return ("all roles" if same and len(missing) == len(engine.models) else first), model, base
