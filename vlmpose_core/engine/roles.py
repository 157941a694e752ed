"""The agents playing an engine's roles: made on first use from the models in use, or the caller's own.

A part of :class:`vlmpose_core.engine.engine.Engine`; it reads the models in use from the
:class:`~vlmpose_core.engine.log.EngineLog` it is handed.
"""

from __future__ import annotations

from typing import Any, Collection, Mapping

from vlmpose_core.engine.agent import Agent, AgentFactory
from vlmpose_core.engine.log import EngineLog
from vlmpose_core.engine.session_header import routing_not_given, routing_words, without_routing
from vlmpose_core.engine.steps import locked
from vlmpose_core.engine.vocab import ROLES
from vlmpose_core.errors import VlmposeError


class Roles:
    """Role -> agent, and the options each is made with in this process.

    agents : the agents made or given so far.  given : the caller's agent objects (a replayed
    ``set_agent`` keeps them).  runtime_options : role -> options not recorded (a key, an object).
    routing_to_confirm : role -> recorded routing this process lacks (no agent until chosen again).
    """

    def __init__(self, log: EngineLog, factory: AgentFactory, agents: Mapping[str, Agent]) -> None:
        self._log = log
        self._lock = log.lock
        self.factory = factory
        self.agents: dict[str, Agent] = dict(agents)
        self.given: dict[str, Agent] = dict(agents)
        self.runtime_options: dict[str, dict[str, Any]] = {}
        self.routing_to_confirm: dict[str, dict[str, Any]] = {}

    @locked
    def agent(self, role: str) -> Agent:
        """The agent playing ``role`` (made from the model in use on first use)."""
        if role not in self.agents:
            self.check_routing(role)
            model = self._log.state.models[role].model
            try:
                self.agents[role] = self.factory.make(model, **self.options(role))
            except VlmposeError as exc:  # e.g. a session recorded with --retries 100000
                raise VlmposeError(
                    f"the {role} model {model} cannot be made with its options ({exc}); options "
                    "this command line does not give come from the session: give them on the "
                    "command line"
                ) from None
        return self.agents[role]

    @locked
    def check_routing(self, role: str) -> None:
        """Raise VlmposeError (one line) while ``role`` has recorded routing this process was not given
        (:attr:`routing_to_confirm`): a session's files never choose where requests go."""
        if role in self.routing_to_confirm:
            raise VlmposeError(
                f"the session's {role} model {self._log.state.models[role].model} was recorded "
                f"with {routing_words({role: self.routing_to_confirm[role]})}, and a session's "
                "files never choose where requests go: give the option on the command line "
                "(or confirm the model in the viewer's Model tab)"
            )

    def options(self, role: str) -> dict[str, Any]:
        """The options the role's agent is made with: the recorded ones but their routing
        (:data:`~vlmpose_core.engine.session_header.ROUTING_OPTIONS`), then those this process has."""
        return {**without_routing(self._log.state.models[role].options), **self.runtime_options.get(role, {})}

    def chosen(self, role: str, agent: Agent | None, options: Mapping[str, Any]) -> None:
        """After a recorded ``set_agent``: the caller's options (and agent object) for ``role``; its routing
        is the caller's now."""
        self.runtime_options[role] = dict(options)
        self.routing_to_confirm.pop(role, None)
        if agent is not None:
            self.agents[role] = agent

    def forget(self, role: str) -> None:
        """A ``set_agent`` event: ``role``'s agent is made again (from the model it names) on next use."""
        self.agents.pop(role, None)
        self.runtime_options.pop(role, None)

    def reopened(self, agent_options: Mapping[str, Any], named_models: Collection[str]) -> None:
        """After a reopen's events: the caller's agents again, this process's options for every role, and
        the recorded routing this process was not given (:attr:`routing_to_confirm`)."""
        self.agents.update(self.given)
        for role in ROLES:  # e.g. a longer timeout for this process; never recorded
            self.runtime_options[role] = dict(agent_options)
        models = {
            role: {"model": spec.model, "options": dict(spec.options)} for role, spec in self._log.state.models.items()
        }
        self.routing_to_confirm = {
            role: options
            for role, options in routing_not_given(models, agent_options, self.factory.is_builtin, named_models).items()
            if role not in self.given
        }

    def waits_for_person(self, role: str) -> bool:
        """Whether ``role``'s next answer comes from a person (model ``human``, or an agent that says so)."""
        return self._log.state.models[role].model == "human" or bool(
            getattr(self.agents.get(role), "waits_for_person", False)
        )
