"""The agent a model name stands for: a built-in, one registered with :func:`register_agent`, or litellm.

Built-ins: ``heuristic`` (rule-based, offline), ``human`` (a person answers in the viewer) and
``replay:<session dir>`` (a recorded session's answers); every other name is a
:class:`~vlmpose_core.agents.vlm.LiteLLMAgent`. The engine layer knows no agent: its callers hand it
:data:`AGENT_FACTORY`, and :class:`Engine` (``vlmpose_core.Engine``) is the engine that has it by default.
"""

from __future__ import annotations

import threading
from typing import Any, Callable

from vlmpose_core.agents.heuristic.agent import make_heuristic
from vlmpose_core.agents.human import make_human
from vlmpose_core.agents.replay import make_replay
from vlmpose_core.agents.vlm import LiteLLMAgent, litellm_module, start_litellm_import
from vlmpose_core.engine.agent import Agent, AgentFactory
from vlmpose_core.engine.engine import Engine as _BareEngine
from vlmpose_core.errors import VlmposeError

BuiltinFactory = Callable[..., Agent]
"""``factory(name=..., arg=<text after "prefix:"> or None, **options) -> Agent``."""

BUILTIN_AGENTS: dict[str, BuiltinFactory] = {"heuristic": make_heuristic, "human": make_human, "replay": make_replay}
_REGISTRY: dict[str, BuiltinFactory] = dict(BUILTIN_AGENTS)


def register_agent(prefix: str) -> Callable[[BuiltinFactory], BuiltinFactory]:
    """Register an agent factory for names equal to ``prefix`` or ``prefix:<arg>`` (a decorator)."""

    def deco(factory: BuiltinFactory) -> BuiltinFactory:
        _REGISTRY[prefix] = factory
        return factory

    return deco


def is_builtin(name: str) -> bool:
    """True for the names of built-in (registered) agents: ``heuristic``, ``human``, ``replay:DIR`` ..."""
    prefix, _, arg = name.partition(":")
    return prefix in _REGISTRY and (bool(arg) or prefix == name)


def make_agent(name: str, **options: Any) -> Agent:
    """Agent for a model name: a built-in (``heuristic``, ``human``, ``replay:DIR``) or litellm.

    ``options`` are passed to the factory (e.g. ``api_base``, ``api_key_env``, ``timeout``).
    """
    if is_builtin(name):
        prefix, _, arg = name.partition(":")
        return _REGISTRY[prefix](name=name, arg=arg or None, **options)
    return LiteLLMAgent(name=name, **options)


def check_model_name(name: str) -> None:
    """Raise VlmposeError for a name that is neither built in nor routable by litellm (no network call)."""
    if is_builtin(name):
        return
    litellm = litellm_module()
    try:
        litellm.get_llm_provider(name)
    except Exception:  # noqa: BLE001 - litellm raises BadRequestError for an unknown provider
        raise VlmposeError(
            f"'{name}' is not a model name litellm can route; use a built-in (heuristic, human, "
            "replay:DIR), a known name such as gpt-5.2, or 'provider/name', e.g. "
            "openai/<served-name> with an API base"
        ) from None


def import_litellm_in_background(model: str) -> threading.Thread | None:
    """Start importing litellm on a daemon thread (3.5 s on an idle machine) if ``model`` will need it.

    A command calls this first thing, so the import runs while it checks its arguments and opens
    its inputs; the first call then finds litellm loaded (or waits for the import in progress).
    Returns the thread, or None for the built-in agents, which never load litellm.
    """
    if is_builtin(model):
        return None
    return start_litellm_import()


AGENT_FACTORY = AgentFactory(make=make_agent, is_builtin=is_builtin)
"""The built-in and registered agents, and litellm for every other name."""


class Engine(_BareEngine):
    """The engine (:class:`vlmpose_core.engine.engine.Engine`) that makes its agents with :data:`AGENT_FACTORY`."""

    agent_factory = AGENT_FACTORY
