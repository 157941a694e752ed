"""The package layout is a contract: layers import only downward, and no modules import each other in a circle.

The layers (pyproject.toml, ``[tool.importlinter]``), bottom up: errors < offline, secrets, process < geometry <
scene < render < truth < engine < agents < open6dor < bench < lab < cli < the viewer. No module names a module
of a higher layer even in a string (a module loaded by name, a docstring pointing up), so nothing
below is written in terms of what sits above it.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_layer_contract_holds():
    lint = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run(
        [str(lint), "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "1 kept, 0 broken" in proc.stdout


def test_no_import_cycles():
    import grimp

    graph = grimp.build_graph("vlmpose_core", "vlmpose_viewer", exclude_type_checking_imports=True)  # run-time imports
    modules = sorted(graph.modules)
    edges = {
        m: {i for i in graph.find_modules_directly_imported_by(m) if i in graph.modules and i != m} for m in modules
    }
    # a package's __init__ re-exporting its own modules is not a cycle of concepts: skip edges into parents
    edges = {m: {i for i in targets if not m.startswith(i + ".")} for m, targets in edges.items()}
    cycles, state = [], {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = "open"
        for n in sorted(edges[m]):
            if state.get(n) == "open":
                cycles.append(path[path.index(n) :] + [n] if n in path else [m, n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = "done"

    for m in modules:
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles[:10])


MODULE_NAME = re.compile(r"\bvlmpose_(?:core(?:\.\w+)+|viewer)\b")


def layer_of(module: str, layers: list[list[str]]) -> int | None:
    """Index of ``module``'s layer in ``layers`` (top first), or None for a module in no layer."""
    for index, names in enumerate(layers):
        if any(module == name or module.startswith(name + ".") for name in names):
            return index
    return None


def upward_names_in_strings(root: Path = ROOT) -> list[str]:
    """``path:line: name`` for each string constant (docstrings too) of a module that names a module of a
    layer above the module's own."""
    config = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    layers = [[name.strip() for name in layer.split("|")] for layer in config[0]["layers"]]
    found = []
    for path in sorted((root / "vlmpose_core").rglob("*.py")):
        module = ".".join(path.relative_to(root).with_suffix("").parts).removesuffix(".__init__")
        own = layer_of(module, layers)
        if own is None:
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Constant) and isinstance(node.value, str):
                for name in MODULE_NAME.findall(node.value):
                    other = layer_of(name, layers)
                    if other is not None and other < own:
                        found.append(f"{path.relative_to(root)}:{node.lineno}: {name}")
    return found


def test_no_lower_layer_names_a_higher_layers_module_in_a_string():
    found = upward_names_in_strings()
    assert not found, "modules naming a higher layer in a string:\n" + "\n".join(found)
