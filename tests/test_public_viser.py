"""The viewer uses viser's public API only, and every package it (or the test client) imports is declared.

A private viser name (``viser._messages``, a handle's ``_impl`` or ``_marks``, ``_websock_interface``) or
viser's file layout (``viser.__file__``) can change in any viser release without notice; the pin
``viser>=1.1.1,<1.2`` would not protect a viewer that leans on them. The check parses the code (``ast``),
so a comment or a docstring naming such a thing does not count.
"""

from __future__ import annotations

import ast
import re
import sys
import tomllib
from functools import lru_cache
from importlib.metadata import packages_distributions
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
APP = ROOT / "app"
LAYOUT_NAMES = {"__file__", "__path__"}  # where viser's files are: its layout, not its API


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _defined_names(tree: ast.AST, *, with_reads: bool = False) -> set[str]:
    """The names a module defines: functions, classes, variables, its own attributes (``self._y = ...``),
    arguments (``with_reads``: also every attribute name it reads). ``handle._y = ...`` sets someone
    else's attribute: not a definition."""
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Attribute) and (
            with_reads
            or (
                isinstance(node.ctx, ast.Store)
                and isinstance(node.value, ast.Name)
                and node.value.id in ("self", "cls")
            )
        ):
            names.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.arg):
            names.add(node.arg)
    return names


@lru_cache(maxsize=1)
def viser_private_names() -> frozenset[str]:
    """The private names of the installed viser: its ``_modules`` and every ``_name`` its code defines or reads."""
    import viser

    names: set[str] = set()
    for path in Path(viser.__file__).parent.rglob("*.py"):
        names.add(path.stem)
        names |= _defined_names(ast.parse(path.read_text(encoding="utf-8")), with_reads=True)
    return frozenset(n for n in names if _is_private(n))


def private_viser_uses(source: str, filename: str, own: set[str]) -> list[str]:
    """``file:line: what`` for each private viser name ``source`` imports or touches.

    own : the private names the viewer defines itself (its ``self._moves`` is not viser's)."""
    tree = ast.parse(source, filename)
    private = viser_private_names() - own
    found: list[str] = []

    def say(node: ast.AST, what: str) -> None:
        found.append(f"{filename}:{getattr(node, 'lineno', '?')}: {what}")

    viser_aliases = {"viser"}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "viser":
                    if any(_is_private(p) for p in parts):
                        say(node, f"import {alias.name}")
                    if len(parts) == 1:
                        viser_aliases.add(alias.asname or "viser")
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            parts = node.module.split(".")
            if parts[0] == "viser":
                if any(_is_private(p) for p in parts):
                    say(node, f"from {node.module} import ...")
                for alias in node.names:
                    if _is_private(alias.name):
                        say(node, f"from {node.module} import {alias.name}")
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute):
            if node.attr in private:
                say(node, f".{node.attr}")
            elif node.attr in LAYOUT_NAMES and isinstance(node.value, ast.Name) and node.value.id in viser_aliases:
                say(node, f"{node.value.id}.{node.attr} (viser's file layout)")
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in ("getattr", "setattr", "hasattr", "delattr")
        ):
            if len(node.args) > 1 and isinstance(node.args[1], ast.Constant) and node.args[1].value in private:
                say(node, f"{node.func.id}(..., {node.args[1].value!r})")
        elif isinstance(node, ast.Constant) and isinstance(node.value, str) and re.match(r"viser\._", node.value):
            say(node, f"{node.value!r} (a private viser module by name)")
    return sorted(found, key=lambda line: int(line.split(":")[1]) if line.split(":")[1].isdigit() else 0)


def _app_sources() -> dict[str, str]:
    return {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8") for p in sorted(APP.rglob("*.py"))}


def test_the_check_finds_private_viser_names_in_code_and_not_in_comments():
    snippet = '''
"""Docstring naming viser._messages and handle._impl: words, not code."""
# a comment naming ._marks
import viser as v
from viser._messages import GuiSliderMark
from viser import _messages
def resend(handle):
    handle._impl.gui_api._websock_interface.queue_message(None)
    slider._marks = None
    page = v.__file__
    return getattr(handle, "_impl")
'''
    found = private_viser_uses(snippet, "x.py", own=set())
    assert found == [
        "x.py:5: from viser._messages import ...",
        "x.py:6: from viser import _messages",
        "x.py:8: ._websock_interface",
        "x.py:8: ._impl",
        "x.py:9: ._marks",
        "x.py:10: v.__file__ (viser's file layout)",
        "x.py:11: getattr(..., '_impl')",
    ], found
    # a private name the viewer defines itself is its own, not viser's
    own = _defined_names(ast.parse("self._children = {}\nx = self._children\nslider._marks = None\n"))
    assert own == {"_children", "x"}
    assert private_viser_uses("self._children = {}\nx = self._children\n", "y.py", own=own) == []


def test_the_viewer_touches_no_private_viser_name():
    sources = _app_sources()
    own = {n for name, text in sources.items() for n in _defined_names(ast.parse(text, name)) if _is_private(n)}
    found = [use for name, text in sources.items() for use in private_viser_uses(text, name, own)]
    assert not found, "the viewer uses private viser names (use viser's public API):\n" + "\n".join(found)


def _declared(extra: str | None = None) -> set[str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    requirements = list(project["dependencies"]) + (list(project["optional-dependencies"][extra]) if extra else [])
    return {_normal(re.match(r"[A-Za-z0-9_.\-]+", r).group(0)) for r in requirements}


def _normal(distribution: str) -> str:
    return re.sub(r"[-_.]+", "-", distribution).lower()


def _third_party_imports(path: Path) -> set[str]:
    """Top-level modules ``path`` imports that are neither the standard library nor this project's."""
    modules: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            modules |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            modules.add(node.module.split(".")[0])
    project = {"vlmpose_core", "vlmpose_viewer", "vlmpose_prompts", "vlmpose_samples"}
    return {m for m in modules if m not in sys.stdlib_module_names and m not in project}


def _undeclared(paths: list[Path], declared: set[str]) -> list[str]:
    distributions = packages_distributions()
    missing = []
    for path in paths:
        for module in sorted(_third_party_imports(path)):
            names = {_normal(d) for d in distributions.get(module, [module])}
            if not names & declared:
                missing.append(f"{path.relative_to(ROOT)} imports {module} ({', '.join(sorted(names))})")
    return missing


def test_every_package_the_viewer_imports_is_a_dependency():
    missing = _undeclared(sorted(APP.rglob("*.py")), _declared())
    assert not missing, "not in pyproject.toml's [project] dependencies:\n" + "\n".join(missing)


def test_every_package_the_test_client_imports_is_declared_for_tests():
    missing = _undeclared([ROOT / "tests" / "viser_client.py"], _declared("test"))
    assert not missing, "not in pyproject.toml's dependencies or its test extra:\n" + "\n".join(missing)
