"""The package layout is a contract: layers import only downward, and no modules import each other in a circle.

The layers (pyproject.toml, ``[tool.importlinter]``), bottom up: errors < offline, secrets < geometry <
scene < render < engine < agents < open6dor < bench < cli < the viewer. A plugin loaded by name
(built-in agents, the Open6DOR scene loader) is a string, not an import, so it does not count.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_layer_contract_holds():
    lint = Path(sys.executable).with_name("lint-imports")
    proc = subprocess.run([str(lint), "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    assert "1 kept, 0 broken" in proc.stdout


def test_no_import_cycles():
    import grimp

    graph = grimp.build_graph("vlmpose_core", "vlmpose_viewer", exclude_type_checking_imports=True)  # run-time imports
    modules = sorted(graph.modules)
    edges = {m: {i for i in graph.find_modules_directly_imported_by(m) if i in graph.modules and i != m}
             for m in modules}
    # a package's __init__ re-exporting its own modules is not a cycle of concepts: skip edges into parents
    edges = {m: {i for i in targets if not m.startswith(i + ".")} for m, targets in edges.items()}
    cycles, state = [], {}

    def visit(m: str, path: list[str]) -> None:
        state[m] = "open"
        for n in sorted(edges[m]):
            if state.get(n) == "open":
                cycles.append(path[path.index(n):] + [n] if n in path else [m, n])
            elif n not in state:
                visit(n, path + [n])
        state[m] = "done"

    for m in modules:
        if m not in state:
            visit(m, [m])
    assert not cycles, "import cycles: " + "; ".join(" -> ".join(c) for c in cycles[:10])
