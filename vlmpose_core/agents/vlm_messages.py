"""The chat a VLM is sent for one request: OpenAI-format messages, images as data URLs.

One user message holds the context memory as text, the filled prompt, then the numbered
images; the system prompt (when not blank) comes first. With an image cap an evenly
spaced subset is attached (the first image always) and the prompt names the numbers left
out; an answer naming a left-out image is re-asked (:func:`check_kept`). A re-ask sends
the bad answer back as an assistant message and the validation error as a user message
(:func:`reask_turns`).
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from typing import Any, Callable

import numpy as np

from vlmpose_core.engine.agent import AgentRequest, ImageInput
from vlmpose_core.engine.answers import AnswerError


@lru_cache(maxsize=None)
def vlm_template(name: str) -> str:
    """The text of a shipped ``vlmpose_prompts`` file (memory, dropped images, re-ask wording)."""
    return resources.files("vlmpose_prompts").joinpath(name).read_text(encoding="utf-8").strip()


def chat_messages(
    request: AgentRequest, max_images: int | None, encode: Callable[[ImageInput], str]
) -> tuple[list[dict[str, Any]], tuple[int, ...]]:
    """OpenAI-format messages for ``request`` and the image numbers actually attached.

    max_images : attach at most this many images (None: all). encode : image -> data URL
    (called for the attached ones only).
    """
    images = list(request.images)
    kept = select_images(images, max_images)
    text = request.user
    if request.memory:
        turns = "\n".join(f"- [{t.role}] {one_line(t.text)}" for t in request.memory)
        text = vlm_template("vlm_memory.txt").format(turns=turns) + "\n" + text
    if len(kept) < len(images):
        dropped = [im.number for im in images if im.number not in kept]
        text += "\n\n" + vlm_template("vlm_images_dropped.txt").format(
            kept=_numbers(kept), dropped=_numbers(dropped), limit=max_images
        )
    content: list[dict[str, Any]] = [{"type": "text", "text": text}]
    for im in images:
        if im.number in kept:
            content.append({"type": "image_url", "image_url": {"url": encode(im)}})
    messages: list[dict[str, Any]] = []
    if request.system.strip():
        messages.append({"role": "system", "content": request.system})
    messages.append({"role": "user", "content": content})
    return messages, tuple(kept)


def sent_request(messages: list[dict[str, Any]], params: dict[str, Any], prepared: list[Any]) -> dict[str, Any]:
    """What one attempt sends, for the record: ``messages`` in order with each image part replaced by a
    reference (its place among the attached images, media type, pixel size, base64 bytes) and ``params``
    (every parameter beside them, the schema included; never the key). ``prepared``: the attached images
    as sent (``image_policy.PreparedImage``), in the order their parts appear."""
    images = iter(enumerate(prepared, start=1))
    out: list[dict[str, Any]] = []
    for message in messages:
        content = message.get("content")
        if isinstance(content, list):
            parts = []
            for part in content:
                if part.get("type") != "image_url":
                    parts.append(dict(part))
                    continue
                url = str((part.get("image_url") or {}).get("url", ""))
                place, image = next(images, (0, None))
                parts.append(
                    {
                        "type": "image_url",
                        "image": {
                            "attached": place,
                            "media_type": url[5 : url.index(";")] if url.startswith("data:") and ";" in url else None,
                            "size": list(image.size) if image is not None else None,
                            "bytes": image.data_bytes if image is not None else None,
                        },
                    }
                )
            message = {**message, "content": parts}
        out.append(dict(message))
    return {"messages": out, "params": dict(params)}


def reask_turns(answer: str, error: str) -> list[dict[str, Any]]:
    """The two messages appended for a re-ask: the bad ``answer`` and the one-line ``error``."""
    return [
        {"role": "assistant", "content": answer.strip() or "(empty answer)"},
        {"role": "user", "content": vlm_template("vlm_reask.txt").format(error=error)},
    ]


def select_images(images: list[ImageInput], cap: int | None) -> list[int]:
    """Numbers of the images to attach: all, or ``cap`` evenly spaced ones (first included)."""
    numbers = [im.number for im in images]
    if cap is None or len(numbers) <= cap:
        return numbers
    picks = sorted({int(round(i)) for i in np.linspace(0, len(numbers) - 1, cap)})
    return [numbers[i] for i in picks]


def check_kept(answer: Any, kept: tuple[int, ...], n_images: int) -> None:
    number = getattr(answer, "image_number", None)
    if number is not None and len(kept) < n_images and number not in kept:
        raise AnswerError(
            f'"Image number" {number} was not attached to this request; '
            f"choose one of the attached images {_numbers(kept)}"
        )


def _numbers(numbers: list[int] | tuple[int, ...]) -> str:
    return ", ".join(str(n) for n in numbers)


def one_line(text: str) -> str:
    """``text`` with every run of whitespace (newlines too) collapsed to one space."""
    return " ".join(str(text).split())
