"""vlmpose: text-guided 6D object pose rearrangement with closed-loop VLM agents.

The public Python API (everything a notebook needs)::

    from vlmpose_core import Engine, LoopConfig, load_scene

    scene = load_scene("sample_scenes/kitchen.glb")
    engine = Engine.create(scene, "Put the teacup behind the bowl", model="heuristic",
                           config=LoopConfig(views=4, size=256))
    for record in engine.stream():          # one StepRecord per finished step
        print(record.index, record.kind, record.answer)
    engine.result().status                  # "faithful", "max_iterations", "stopped" or "error"

Names are imported on first use, so ``import vlmpose_core`` (and ``vlmpose --help``) stays fast.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from vlmpose_core import offline as _offline  # noqa: F401  (sets offline defaults before anything imports litellm)

__version__ = "0.2.0"

_EXPORTS = {
    "Engine": "agents.registry",
    "LoopConfig": "engine.records",
    "LoopResult": "engine.records",
    "StepRecord": "engine.records",
    "PendingStep": "engine.steps",
    "StepAbandoned": "engine.steps",
    "load_scene": "scene.io",
    "Scene": "scene.model",
    "SceneObject": "scene.model",
    "Renderer": "render.renderer",
    "Agent": "engine.agent",
    "AgentRequest": "engine.agent",
    "AgentReply": "engine.agent",
    "make_agent": "agents.registry",
    "register_agent": "agents.registry",
    "ViewChoice": "engine.answers",
    "TargetSelection": "engine.answers",
    "Evaluation": "engine.answers",
    "Proposal": "engine.answers",
    "EulerProposal": "engine.answers",
    "parse_answer": "engine.answers",
    "VlmposeError": "errors",
    "ROLES": "engine.vocab",
    "STEP_KINDS": "engine.vocab",
}
__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:  # for type checkers and IDEs; at run time names load lazily below
    from vlmpose_core.agents.registry import Engine, make_agent, register_agent
    from vlmpose_core.engine.agent import Agent, AgentReply, AgentRequest
    from vlmpose_core.engine.answers import (
        EulerProposal,
        Evaluation,
        Proposal,
        TargetSelection,
        ViewChoice,
        parse_answer,
    )
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.scene.io import load_scene
    from vlmpose_core.engine.records import LoopConfig, LoopResult, StepRecord
    from vlmpose_core.render.renderer import Renderer
    from vlmpose_core.scene.model import Scene, SceneObject
    from vlmpose_core.engine.steps import PendingStep, StepAbandoned
    from vlmpose_core.engine.vocab import ROLES, STEP_KINDS


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vlmpose_core' has no attribute '{name}'")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
