"""vlmpose engine: scenes, rendering, the closed VLM loop, agents, sessions and the benchmark."""

from . import offline as _offline  # noqa: F401  (sets offline defaults before anything imports litellm)

__version__ = "0.1.0"
