"""The public Python API: the README's notebook example runs as written; names import lazily."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("### From Python") :]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_notebook_example_runs(tmp_path):
    code = readme_example()
    assert len([ln for ln in code.splitlines() if ln.strip()]) <= 12
    (tmp_path / "sample_scenes").symlink_to(ROOT / "sample_scenes")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert lines[0].startswith("0 select_view heuristic")
    assert lines[-1].split()[0] in ("faithful", "max_iterations")
    assert (tmp_path / "runs" / "notebook" / "steps.jsonl").is_file()


def test_a_custom_agent_from_the_example_plays_a_role(tmp_path):
    namespace: dict = {}
    code = readme_example()
    exec(code.split("scene = ")[0], namespace)  # the imports and the agent class only
    from vlmpose_core import Engine, LoopConfig, load_scene

    engine = Engine.create(
        load_scene(ROOT / "sample_scenes" / "kitchen.glb"),
        "Put the teacup behind the bowl",
        agents={"evaluator": namespace["AlwaysFaithful"]()},
        config=LoopConfig(views=2, size=64),
    )
    result = engine.run()
    assert result.status == "faithful" and result.models["evaluator"] == ["AlwaysFaithful"]


def test_import_is_lazy_and_every_exported_name_resolves():
    code = (
        "import sys, vlmpose_core as v; assert 'numpy' not in sys.modules, 'eager'; "
        "missing = [n for n in v.__all__ if getattr(v, n, None) is None]; print(missing)"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
    assert (ROOT / "vlmpose_core" / "py.typed").is_file()


def test_an_engine_makes_its_agents_with_the_factory_it_is_handed():
    import pytest

    from vlmpose_core import Engine, LoopConfig, VlmposeError, load_scene, make_agent
    from vlmpose_core.engine.agent import AgentFactory
    from vlmpose_core.engine.engine import Engine as BareEngine

    scene = load_scene(ROOT / "sample_scenes" / "kitchen.glb")
    asked: list[str] = []

    def factory(name, **options):
        asked.append(name)
        return make_agent("heuristic", **options)

    config = LoopConfig(views=2, size=64, max_iterations=1)
    engine = BareEngine.create(
        scene,
        "Put the teacup behind the bowl",
        model="my-model",
        config=config,
        agent_factory=AgentFactory(make=factory),
    )
    engine.step()
    assert asked == ["my-model"] and engine.models["view_choice"]["model"] == "my-model"
    bare = BareEngine.create(scene, "Put the teacup behind the bowl", config=config)  # the engine layer knows no agent
    with pytest.raises(VlmposeError, match="no agent factory") as refused:
        bare.step()
    assert "\n" not in str(refused.value)
    assert Engine.create(scene, "Put the teacup behind the bowl", config=config).agent("proposer").name == "heuristic"
