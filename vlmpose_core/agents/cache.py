"""Opt-in on-disk cache of model answers: identical model + messages -> the stored answer.

Re-running a session with the cache on costs nothing: every call whose model name,
messages (images included, as the data URLs sent) and answer-shaping options
(``response_format``, ``reasoning_effort``) are identical to a stored call gets the
stored raw answer back without any HTTP request. The API base and the key are not
part of the lookup and the key is never stored.

Layout: ``<root>/<key[:2]>/<key>.json``, one small JSON file per answer (the raw text,
token counts and cost of the original call, the model name and a timestamp), written
atomically so concurrent runs sharing a cache never see half a file.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from pydantic import TypeAdapter, ValidationError

from vlmpose_core.errors import VlmposeError
from vlmpose_core.scene.files import atomic_write_bytes

CACHE_VERSION = 1


@dataclass(frozen=True)
class CachedAnswer:
    """A stored answer: the raw text and what the original call cost."""

    raw: str
    model: str
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    cost_usd: float | None = None
    created: float = 0.0


_ENTRY = TypeAdapter(CachedAnswer)
"""A stored entry's fields checked against :class:`CachedAnswer`'s types (the file may come from elsewhere)."""


class ResponseCache:
    """Answers stored under ``root`` (created on first write)."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).expanduser()
        if self.root.exists() and not self.root.is_dir():
            raise VlmposeError(
                f"response cache {self.root} is a file, not a directory; give a directory path for the cache"
            )

    @staticmethod
    def key(model: str, messages: list[dict[str, Any]], **options: Any) -> str:
        """Hex SHA-256 of the model name, the messages and the non-None ``options``."""
        payload = {
            "v": CACHE_VERSION,
            "model": model,
            "messages": messages,
            "options": {k: v for k, v in sorted(options.items()) if v is not None},
        }
        text = json.dumps(payload, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str)
        return hashlib.sha256(text.encode("utf-8")).hexdigest()

    def path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.json"

    def get(self, key: str) -> CachedAnswer | None:
        """The stored answer for ``key``, or None (a missing or unreadable entry, or one whose fields are not
        of their types, e.g. token counts that are not numbers, is a miss)."""
        try:
            data = json.loads(self.path(key).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get("version") != CACHE_VERSION or not isinstance(data.get("raw"), str):
            return None
        fields = {k: data[k] for k in CachedAnswer.__dataclass_fields__ if k in data}
        try:
            return _ENTRY.validate_python(fields)
        except ValidationError:
            return None

    def put(self, key: str, answer: CachedAnswer) -> Path:
        """Store ``answer`` under ``key`` atomically; returns the file written."""
        target = self.path(key)
        try:
            target.parent.mkdir(parents=True, exist_ok=True)
            record = {"version": CACHE_VERSION, **asdict(answer)}
            if not record["created"]:
                record["created"] = time.time()
            atomic_write_bytes(target, json.dumps(record, ensure_ascii=False).encode("utf-8"))
        except OSError as exc:
            raise VlmposeError(
                f"cannot write the response cache at {self.root}: {exc.strerror or exc}; "
                "check the directory is writable or turn the cache off"
            ) from None
        return target

    def __len__(self) -> int:
        return sum(1 for _ in self.root.glob("??/*.json")) if self.root.is_dir() else 0
