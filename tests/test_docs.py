"""The repository stands alone: its docs link only to files it has, and nothing points outside it."""

from __future__ import annotations

import re
import subprocess
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE = re.compile(r"\.\./shared|shared/DESIGN|DESIGN\.md|paper\.tex|\bthe issue\b|\bissue \d+")
LINK = re.compile(r"\]\(([^)\s]+)\)")


def tracked_text_files() -> list[Path]:
    names = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    files = [ROOT / n.decode() for n in names if n]
    return [f for f in files if f.is_file() and f.suffix in (".py", ".md", ".txt", ".toml", ".sh", ".json", "")]


def anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    heads = re.findall(r"^#+ (.+)$", markdown, re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in heads}


def test_no_file_points_outside_the_repository():
    hits = [
        f"{f.relative_to(ROOT)}:{n}: {line.strip()[:80]}"
        for f in tracked_text_files()
        if f.name != "test_docs.py"
        for n, line in enumerate(f.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
        if OUTSIDE.search(line)
    ]
    assert not hits, "\n".join(hits)


def test_every_relative_link_in_the_docs_resolves():
    broken = []
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for target in LINK.findall(page.read_text(encoding="utf-8")):
            if re.match(r"[a-z]+:", target):
                continue  # a web address
            path, _, anchor = target.partition("#")
            dest = (page.parent / path).resolve() if path else page
            if not dest.exists():
                broken.append(f"{page.name}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest.read_text(encoding="utf-8")):
                broken.append(f"{page.name}: {target} (no such heading)")
    assert not broken, "\n".join(broken)


def test_the_licence_is_declared_and_shipped():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["license"] == "MIT" and project["license-files"] == ["LICENSE"]
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


ARCHITECTURE = ROOT / "docs" / "ARCHITECTURE.md"
CODE_MAP = {"app": "vlmpose_viewer", "vlmpose_core/engine": "vlmpose_core.engine"}
"""The packages whose every module the code map names (folder -> import name)."""


def _modules_of(folder: str) -> list[str]:
    return sorted(p.stem for p in (ROOT / folder).glob("*.py") if p.name != "__init__.py")


def test_the_code_map_names_every_module_of_the_viewer_and_the_engine_and_no_other():
    text = ARCHITECTURE.read_text(encoding="utf-8")
    missing = [
        f"{short}/{name}.py"
        for folder, short in (("app", "app"), ("vlmpose_core/engine", "engine"))
        for name in _modules_of(folder)
        if f"{short}/{name}.py" not in text and not (short == "engine" and name.startswith("session"))
    ]  # engine/session*.py: one row
    gone = []
    for path, name in sorted(set(re.findall(r"`([\w/]+\.py)(?:::(\w+))?`", text))):  # app/x.py, agents/y.py::f
        found = next((f for f in (ROOT / path, ROOT / "vlmpose_core" / path) if f.is_file()), None)
        if (
            found is None
            or name
            and not re.search(rf"^(\s*(def|class) {name}\b|{name}\s*[:=])", found.read_text(), re.M)
        ):
            gone.append(f"{path}::{name}" if name else path)
    assert not missing and not gone, f"not in docs/ARCHITECTURE.md: {missing}; named there, not in the code: {gone}"


def _names_of_the_code() -> tuple[dict[str, type], dict[str, object]]:
    """(class name -> class, module name -> module) of the viewer and the engine (a name two define is left out)."""
    import importlib
    import inspect

    classes: dict[str, type] = {}
    modules: dict[str, object] = {}
    twice: set[str] = set()
    for folder, package in CODE_MAP.items():
        for name in _modules_of(folder):
            module = importlib.import_module(f"{package}.{name}")
            twice |= {name} & set(modules)
            modules[name] = module
            for value in vars(module).values():
                if inspect.isclass(value) and value.__module__ == module.__name__:
                    twice |= {value.__name__} & set(classes)
                    classes[value.__name__] = value
    return ({k: v for k, v in classes.items() if k not in twice}, {k: v for k, v in modules.items() if k not in twice})


FILE_SUFFIXES = ("jsonl", "json", "py", "md", "txt", "html", "glb")
"""``steps.jsonl`` names a file, not ``steps``'s attribute ``jsonl``."""


def test_the_trace_of_a_click_names_functions_that_exist():
    """Each ``Class.name`` and ``module.name`` of "How a change flows" is there to go to (a rename breaks this)."""
    import inspect

    text = ARCHITECTURE.read_text(encoding="utf-8")
    section = text[text.index("## How a change flows") :]
    section = section[: section.index("\n## ", 3)]
    classes, modules = _names_of_the_code()
    unknown = []
    for owner, attr in re.findall(r"`([A-Za-z_]\w*)\.([A-Za-z_]\w*)", section):
        holder = classes.get(owner) or modules.get(owner)
        if holder is None or attr in FILE_SUFFIXES or hasattr(holder, attr):
            continue
        if owner in classes and re.search(rf"self\.{attr}\b\s*(:[^=]*)?=", inspect.getsource(holder)):
            continue  # an attribute each instance sets
        unknown.append(f"{owner}.{attr}")
    assert "Panels" in classes and "Engine" in classes and "EngineWorker" in classes
    assert not unknown, f"docs/ARCHITECTURE.md names what the code does not have: {unknown}"
