"""Several endpoints serving one model behind litellm's Router (``--api-base`` more than once, ``--router FILE``).

The agent's retry loop (:meth:`vlmpose_core.agents.vlm.LiteLLMAgent._attempts`) picks the endpoint
of each attempt with :meth:`EndpointPool.choose` and sends it through the Router by its deployment
id, so every attempt, a failover too, takes its own turn from the shared rate limiter
(:mod:`vlmpose_core.agents.rate_limits`); the Router itself never retries, falls back nor cools
down (``num_retries`` and ``max_fallbacks`` 0, ``disable_cooldowns``, whatever a ``--router`` file
says). The choice: an endpoint that has not failed in this call and is not resting, the lowest
``order`` first, at random among equals (weighted by ``weight``: litellm's "simple-shuffle"); an
endpoint that failed rests for its 429's ``Retry-After``, else for ``cooldown_time``, so a dead,
failing or overloaded vLLM node costs one failed attempt, not the run, and its 429 does not
hold back the endpoints that have room. A ``--router`` file that asks for another
``routing_strategy`` is refused in one line (:data:`FOLLOWED_STRATEGIES`). The endpoint that
answered is read back from the response (:func:`answered_by`) and recorded per call
(``Attempt.endpoint``).

``--router FILE`` is a litellm Router config (YAML or JSON): ``model_list`` (deployments, the
agent's model name as their ``model_name``) and optional ``router_settings`` (Router keyword
arguments). Keys in it are written litellm's way, ``api_key: os.environ/NAME``, never as values.

One Router per (model, endpoints or file) per process (:func:`shared_pool`), so every episode
of a benchmark worker shares what the pool learned about resting endpoints.
"""

from __future__ import annotations

import json
import math
import random
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from vlmpose_core.errors import VlmposeError

COOLDOWN_SECONDS = 10.0
"""How long an endpoint that failed is left out of the pool (several ``--api-base``)."""

_POOLS: dict[tuple, "EndpointPool"] = {}
_POOLS_LOCK = threading.Lock()


class EndpointPool:
    """litellm's Router over one model's endpoints; :meth:`complete` is ``litellm.completion`` to one of them."""

    def __init__(self, litellm: Any, model: str, model_list: list[dict], settings: dict) -> None:
        self.model = model
        model_list = [_with_id(d, n) for n, d in enumerate(model_list)]
        self.deployments = [_deployment(d) for d in model_list]
        self.cooldown = float(settings.get("cooldown_time", COOLDOWN_SECONDS))
        self._resting: dict[str, float] = {}  # deployment id -> monotonic time it may be tried again
        self._lock = threading.Lock()
        options = {
            "routing_strategy": "simple-shuffle",
            **settings,
            "retry_after": 0,
            "num_retries": 0,
            "max_fallbacks": 0,
            "disable_cooldowns": True,
        }  # every attempt and its choice are the agent's
        self.router = litellm.Router(model_list=model_list, **options)

    @property
    def size(self) -> int:
        """How many endpoints (deployments) the pool has."""
        return len(self.deployments)

    def choose(self, failed: set[str]) -> str | None:
        """The deployment id for the next attempt of a call whose attempts failed on ``failed`` (ids);
        None when every deployment has. Awake ones first (lowest ``order``, then at random by ``weight``);
        when all left are resting, the one that wakes first."""
        left = [d for d in self.deployments if d.id not in failed]
        if not left:
            return None
        now = time.monotonic()
        with self._lock:
            awake = [d for d in left if self._resting.get(d.id, 0.0) <= now]
            if not awake:
                return min(left, key=lambda d: self._resting[d.id]).id
        first = min(d.order for d in awake)
        candidates = [d for d in awake if d.order == first]
        return random.choices(candidates, weights=[d.weight for d in candidates])[0].id

    def rest(self, deployment: str, seconds: float | None = None) -> None:
        """Leave ``deployment`` out for ``seconds`` (its 429's Retry-After; None: the pool's ``cooldown_time``)."""
        with self._lock:
            self._resting[deployment] = time.monotonic() + (self.cooldown if seconds is None else float(seconds))

    def api_base_of(self, deployment: str) -> str | None:
        """The API base of the deployment with id ``deployment`` (None: unknown, or the provider's default)."""
        return next((d.api_base for d in self.deployments if d.id == deployment), None)

    def complete(self, kwargs: dict[str, Any], deployment: str) -> Any:
        """One chat completion to ``deployment`` (an id from :meth:`choose`; ``kwargs`` as for
        ``litellm.completion``, the deployment's endpoint and key are used)."""
        call = {k: v for k, v in kwargs.items() if k not in ("api_base", "api_key", "max_retries", "num_retries")}
        return self.router.completion(**{**call, "model": deployment})


@dataclass(frozen=True)
class Deployment:
    """One endpoint of a pool: its Router id, API base, ``order`` (lower first) and ``weight``."""

    id: str
    api_base: str | None
    order: float
    weight: float


def _with_id(deployment: dict, n: int) -> dict:
    """``deployment`` with a ``model_info.id`` (its own, else ``vlmpose-<n>``): the name attempts are sent to."""
    info = dict(deployment.get("model_info") or {})
    info["id"] = str(info.get("id") or f"vlmpose-{n}")
    return {**deployment, "model_info": info}


def _deployment(entry: dict) -> Deployment:
    params = entry.get("litellm_params") or {}
    order, weight = params.get("order"), params.get("weight")
    return Deployment(
        entry["model_info"]["id"],
        params.get("api_base"),
        float(order) if order is not None else math.inf,
        float(weight) if weight is not None else 1.0,
    )


def answered_by(response: Any) -> str | None:
    """The API base of the endpoint that sent ``response`` (None when litellm did not say)."""
    hidden = getattr(response, "_hidden_params", None) or {}
    base = hidden.get("api_base")
    return str(base) if base else None


def shared_pool(
    litellm: Any,
    model: str,
    *,
    api_bases: Sequence[str] = (),
    router_file: str | None = None,
    key_ref: str | None = None,
) -> EndpointPool:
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
                model_list = [
                    {"model_name": model, "litellm_params": {**params, "api_base": base}} for base in api_bases
                ]
                settings = {}
            _POOLS[key] = EndpointPool(litellm, model, model_list, settings)
        return _POOLS[key]


FOLLOWED_STRATEGIES = ("simple-shuffle", "shuffle")
"""The Router ``routing_strategy`` values whose choice :meth:`EndpointPool.choose` makes (litellm's default)."""


def read_router_file(path: str, model: str) -> tuple[list[dict], dict]:
    """(``model_list``, ``router_settings``) of a litellm Router config; one line when it does not fit."""
    file = Path(path).expanduser()
    try:
        text = file.read_text()
    except OSError as exc:
        raise VlmposeError(f"`router` {path}: cannot read it ({exc.strerror or exc})") from None
    try:
        if file.suffix.lower() == ".json":
            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # noqa: BLE001 - json and yaml raise their own errors
        raise VlmposeError(
            f"`router` {path}: not valid {'JSON' if file.suffix == '.json' else 'YAML'} ({str(exc).splitlines()[0]})"
        ) from None
    deployments = data.get("model_list") if isinstance(data, dict) else None
    if not isinstance(deployments, list) or not deployments:
        raise VlmposeError(f"`router` {path}: needs a 'model_list' of deployments (litellm's Router config)")
    mine = [d for d in deployments if isinstance(d, dict) and d.get("model_name") == model]
    if not mine:
        names = sorted({str(d.get("model_name")) for d in deployments if isinstance(d, dict)})
        raise VlmposeError(
            f"`router` {path} has no deployment named '{model}' (it has: {', '.join(names)}); give `model` one of those"
        )
    settings = data.get("router_settings") or {}
    if not isinstance(settings, dict):
        raise VlmposeError(f"`router` {path}: 'router_settings' must be a mapping of Router options")
    strategy = settings.get("routing_strategy", FOLLOWED_STRATEGIES[0])
    if strategy not in FOLLOWED_STRATEGIES:
        raise VlmposeError(
            f"`router` {path}: routing_strategy {strategy!r} is not followed here (vlmpose picks each "
            "attempt's endpoint itself: lowest 'order' first, shuffled by 'weight' among equals); "
            "remove it or set 'simple-shuffle'"
        )
    return mine, settings
