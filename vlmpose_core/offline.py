"""Environment defaults that keep vlmpose offline; called before litellm can be imported."""

from __future__ import annotations

import os


def ensure_offline_defaults() -> None:
    """Make litellm use its bundled cost map (no remote fetch at import) and keep hubs offline.

    Without ``LITELLM_LOCAL_MODEL_COST_MAP`` litellm fetches a remote file at import time;
    on a machine with no network that warns and, with litellm 1.111, aborts the process at
    exit (code 134). Users may still override these by setting them themselves.
    """
    os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("LITELLM_TELEMETRY", "False")
    # litellm's own fetches (Anthropic beta-header table, tokenizers): bundled copies only
    os.environ.setdefault("LITELLM_OFFLINE_MODE", "True")
    os.environ.setdefault("LITELLM_LOCAL_ANTHROPIC_BETA_HEADERS", "True")


ensure_offline_defaults()
