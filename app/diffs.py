"""A re-run's comparison (old and new answers side by side, unified diffs of prompt and raw answer) and
the coloured diff the prompt lab shows too."""

from __future__ import annotations

from vlmpose_core.engine.answers import summary


def compare_markdown(old, new) -> str:
    """Old and new answers of a re-run step side by side (an HTML-free markdown table)."""
    table = _compare_table(old, new)
    if getattr(new, "templates", None):
        names = ", ".join(f"`{n}`" for n in new.templates)
        table += (
            f"\n\nThe edited {names} template was used **for this step only**; the template in use is "
            "unchanged (press **Use edited template** to keep the edit)."
        )
    return table


def _compare_table(old, new) -> str:
    def cell(rec) -> str:
        body = (rec.error or "—") if rec.answer is None else summary(rec.answer).replace("|", "/")
        reason = ("" if rec.answer is None else rec.answer.reasoning).replace("|", "/").replace("\n", " ")
        return f"{body}<br>{reason}" if reason else body

    return (
        f"**Re-run of step #{old.index}** ({old.kind}) → new step #{new.index} on branch {new.branch}\n\n"
        f"| before (`{old.model}`) | after (`{new.model}`) |\n| --- | --- |\n| {cell(old)} | {cell(new)} |"
    )


def compare_diff_html(old, new) -> str:
    """Unified diffs of a re-run: the prompt sent (the filled template, before -> after) and the raw answers."""

    def prompt(rec) -> str:
        return (rec.system + "\n\n" + rec.user).strip()

    names = (f"#{old.index}", f"#{new.index}")
    return diff_html("Prompt (template as filled), before → after", prompt(old), prompt(new), names) + diff_html(
        "Raw answer, before → after", old.raw or "", new.raw or "", names
    )


def diff_html(title: str, a: str, b: str, names: tuple[str, str] = ("before", "after")) -> str:
    """A coloured unified diff of two texts under ``title`` (``names``: the two sides' labels), or "no difference"."""
    import difflib
    import html

    lines = list(difflib.unified_diff(a.splitlines(), b.splitlines(), *names, lineterm="", n=2))
    if not lines:
        return f"<div><b>{html.escape(title)}</b>: no difference</div>"
    colour = {"+": "#1a7f37", "-": "#cf222e", "@": "#6f42c1"}
    rows = "".join(f"<span style='color:{colour.get(ln[:1], 'inherit')}'>{html.escape(ln)}</span>\n" for ln in lines)
    return (
        f"<div><b>{html.escape(title)}</b></div><pre style='white-space: pre-wrap; overflow-wrap: anywhere; "
        f"font-size: 0.75em; margin: 0 0 6px 0'>{rows}</pre>"
    )
