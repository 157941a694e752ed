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
    "Engine": "loop", "LoopConfig": "records", "LoopResult": "records", "StepRecord": "records",
    "PendingStep": "steps", "StepAbandoned": "steps",
    "load_scene": "loaders", "Scene": "scene", "SceneObject": "scene", "Renderer": "render",
    "Agent": "agents.base", "AgentRequest": "agents.base", "AgentReply": "agents.base", "make_agent": "agents.base",
    "register_agent": "agents.base",
    "ViewChoice": "answers", "TargetSelection": "answers", "Evaluation": "answers", "Proposal": "answers",
    "EulerProposal": "answers", "parse_answer": "answers",
    "VlmposeError": "errors", "ROLES": "vocab", "STEP_KINDS": "vocab",
}
__all__ = sorted(_EXPORTS)

if TYPE_CHECKING:  # for type checkers and IDEs; at run time names load lazily below
    from vlmpose_core.agents.base import Agent, AgentReply, AgentRequest, make_agent, register_agent
    from vlmpose_core.answers import EulerProposal, Evaluation, Proposal, TargetSelection, ViewChoice, parse_answer
    from vlmpose_core.errors import VlmposeError
    from vlmpose_core.loaders import load_scene
    from vlmpose_core.loop import Engine
    from vlmpose_core.records import LoopConfig, LoopResult, StepRecord
    from vlmpose_core.render import Renderer
    from vlmpose_core.scene import Scene, SceneObject
    from vlmpose_core.steps import PendingStep, StepAbandoned
    from vlmpose_core.vocab import ROLES, STEP_KINDS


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
