"""Whether a model name points at a server the user runs (vLLM, Ollama, LM Studio, any
OpenAI-compatible server), decided in one place for the agent, the image policy and ``vlmpose doctor``.

A local server gets a placeholder key (never a real provider key), plain-text JSON by default,
and the image limits of its own protocol rather than a hosted provider's.
"""

from __future__ import annotations

LOCAL_PREFIXES = ("openai/", "hosted_vllm/", "lm_studio/", "ollama/", "ollama_chat/")
"""litellm model-name prefixes that local servers are reached by."""


def is_local_server(model: str, api_base: str | None) -> bool:
    """True for ``hosted_vllm/``, ``lm_studio/``, ``ollama/``, ``ollama_chat/`` names, and for
    ``openai/<served name>`` only on an ``api_base`` (without one, ``openai/`` is OpenAI itself)."""
    name = model.strip()
    return name.startswith(LOCAL_PREFIXES) and (bool(api_base) or not name.startswith("openai/"))
