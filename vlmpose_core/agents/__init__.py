"""Agents that play the loop's roles: VLMs through litellm and the offline built-ins."""

from vlmpose_core.engine.agent import Agent, AgentReply, AgentRequest, Attempt, ImageInput, MemoryTurn, make_agent

__all__ = ["Agent", "AgentReply", "AgentRequest", "Attempt", "ImageInput", "MemoryTurn", "make_agent"]
