"""Several endpoints serving one model behind litellm's Router (``--api-base`` more than once, ``--router FILE``).

The Router balances calls across the endpoints ("simple-shuffle"), and when one fails it
puts that endpoint in a cooldown, so the next attempt goes to another: a dead or failing vLLM
node costs one failed call, not the run. The Router itself never retries nor falls back to the
next ``order`` (``num_retries`` and ``max_fallbacks`` 0, whatever a ``--router`` file says): the
agent's own retry loop makes the next attempt, at once while the pool has endpoints left to try,
so every attempt takes its turn from the shared rate limiter (:mod:`vlmpose_core.agents.rate_limits`). The endpoint that answered
is read back from the response (:func:`answered_by`) and recorded per call
(``Attempt.endpoint``).

``--router FILE`` is a litellm Router config (YAML or JSON): ``model_list`` (deployments, the
agent's model name as their ``model_name``) and optional ``router_settings`` (Router keyword
arguments). Keys in it are written litellm's way, ``api_key: os.environ/NAME``, never as values.

One Router per (model, endpoints or file) per process (:func:`shared_pool`), so every episode
of a benchmark worker shares the cooldowns it learned.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any, Sequence

from vlmpose_core.errors import VlmposeError

COOLDOWN_SECONDS = 10.0
"""How long an endpoint that failed is left out of the pool (several ``--api-base``)."""

_POOLS: dict[tuple, "EndpointPool"] = {}
_POOLS_LOCK = threading.Lock()


class EndpointPool:
    """litellm's Router over one model's endpoints; :meth:`complete` is ``litellm.completion`` through it."""

    def __init__(self, litellm: Any, model: str, model_list: list[dict], settings: dict) -> None:
        self.model = model
        self.endpoints = [d.get("litellm_params", {}).get("api_base") for d in model_list]
        options = {"routing_strategy": "simple-shuffle", "allowed_fails": 0, "cooldown_time": COOLDOWN_SECONDS,
                   "retry_after": 0, **settings,
                   "num_retries": 0, "max_fallbacks": 0}  # every next attempt is the agent's, through the limiter
        self.router = litellm.Router(model_list=model_list, **options)

    @property
    def size(self) -> int:
        """How many endpoints (deployments) the pool has."""
        return len(self.endpoints)

    def complete(self, kwargs: dict[str, Any]) -> Any:
        """One chat completion (``kwargs`` as for ``litellm.completion``; the pool's endpoints and keys are used)."""
        call = {k: v for k, v in kwargs.items() if k not in ("api_base", "api_key", "max_retries", "num_retries")}
        return self.router.completion(**call)


def answered_by(response: Any) -> str | None:
    """The API base of the endpoint that sent ``response`` (None when litellm did not say)."""
    hidden = getattr(response, "_hidden_params", None) or {}
    base = hidden.get("api_base")
    return str(base) if base else None


def shared_pool(litellm: Any, model: str, *, api_bases: Sequence[str] = (), router_file: str | None = None,
                key_ref: str | None = None) -> EndpointPool:
    """This process's pool for ``model`` over ``api_bases`` (or the Router config ``router_file``).

    key_ref : the ``api_key`` of every ``api_bases`` deployment: litellm's ``os.environ/NAME``
        reference (the Router reads the variable) or a placeholder for local servers; never a key.
        A key sent with each call instead would make the Router treat every call as a new
        deployment, and no failed endpoint would ever be left out.
    """
    key = (model, tuple(api_bases), router_file, key_ref)
    with _POOLS_LOCK:
        if key not in _POOLS:
            if router_file:
                model_list, settings = read_router_file(router_file, model)
            else:
                params = {"model": model, **({"api_key": key_ref} if key_ref else {})}
                model_list = [{"model_name": model, "litellm_params": {**params, "api_base": base}} for base in api_bases]
                settings = {}
            _POOLS[key] = EndpointPool(litellm, model, model_list, settings)
        return _POOLS[key]


def read_router_file(path: str, model: str) -> tuple[list[dict], dict]:
    """(``model_list``, ``router_settings``) of a litellm Router config; one line when it does not fit."""
    file = Path(path).expanduser()
    try:
        text = file.read_text()
    except OSError as exc:
        raise VlmposeError(f"--router {path}: cannot read it ({exc.strerror or exc})") from None
    try:
        if file.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # noqa: BLE001 - json and yaml raise their own errors
        raise VlmposeError(f"--router {path}: not valid {'JSON' if file.suffix == '.json' else 'YAML'} "
                           f"({str(exc).splitlines()[0]})") from None
    deployments = data.get("model_list") if isinstance(data, dict) else None
    if not isinstance(deployments, list) or not deployments:
        raise VlmposeError(f"--router {path}: needs a 'model_list' of deployments (litellm's Router config)")
    mine = [d for d in deployments if isinstance(d, dict) and d.get("model_name") == model]
    if not mine:
        names = sorted({str(d.get("model_name")) for d in deployments if isinstance(d, dict)})
        raise VlmposeError(f"--router {path} has no deployment named '{model}' (it has: {', '.join(names)}); "
                           "give --model one of those")
    settings = data.get("router_settings") or {}
    if not isinstance(settings, dict):
        raise VlmposeError(f"--router {path}: 'router_settings' must be a mapping of Router options")
    return mine, settings
