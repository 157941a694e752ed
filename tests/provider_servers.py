"""Loopback emulations of the wire protocols litellm speaks, one per provider, for the conformance tests.

Each server is an :class:`openai_server.OpenAIServer` (real HTTP on 127.0.0.1, scripted
:class:`~openai_server.Reply` answers, every request recorded) that speaks one provider's own
protocol: it checks the request body against that provider's documented shape (image parts,
media types, base64 validity, per-image and per-request limits, where the system prompt goes),
refuses a request the provider would refuse with that provider's own error body (and adds the
reasons to ``server.violations``), and answers with the provider's response shape, usage fields,
finish reasons and error bodies; a request that asks for a stream gets the provider's own streaming
format (:meth:`stream_events`: OpenAI and vLLM chat-completion chunks, the usage in the last one when
``stream_options.include_usage`` asks for it; Anthropic Messages events; Gemini
``streamGenerateContent`` server-sent events; Ollama's NDJSON), the :attr:`Reply.reasoning` as each
provider spells thinking text, and :attr:`Reply.stream_break` for a stream cut midway, one with the
provider's error event, or one that never ends. ``server.url`` is what to give as ``--api-base``.

=================  =========================  ==============================================
litellm prefix     server                     where litellm sends the call (api_base = url)
=================  =========================  ==============================================
``openai/``        :class:`OpenAIChatServer`  ``{url}/chat/completions`` (url ends in /v1)
``hosted_vllm/``   :class:`VLLMServer`        ``{url}/chat/completions`` (url ends in /v1)
``anthropic/``     :class:`AnthropicServer`   ``{url}/v1/messages`` (litellm adds the route; the
                                              env overrides are ANTHROPIC_API_BASE / _BASE_URL)
``gemini/``        :class:`GeminiServer`      ``{url}/models/{model}:generateContent`` (url ends
                                              in /v1beta; the env override is GEMINI_API_BASE)
``ollama_chat/``   :class:`OllamaServer`      ``{url}/api/chat``
=================  =========================  ==============================================

The routes are those of litellm's own handlers (``main.py``'s ``_complete_anthropic`` and
``ensure_api_route(api_base, "v1/messages")``; ``VertexBase._check_custom_proxy`` joining
``models/{model}:generateContent`` onto a Gemini api_base; ``ollama/chat`` posting to ``/api/chat``).
"""

from __future__ import annotations

import base64
import binascii
import io
import json
import re
import time
from typing import Any
from urllib.parse import parse_qs, urlsplit

from openai_server import OpenAIServer, RecordedRequest, Reply, split, sse

MB = 1024 * 1024


def image_problems(data: str, media_type: str | None, allowed: tuple[str, ...], where: str) -> tuple[list[str], Any]:
    """Problems with one base64 image (no data-URL prefix) said to be ``media_type``; and its PIL size or None."""
    from PIL import Image

    if media_type not in allowed:
        return [f"{where}: media type {media_type!r} is not one of {', '.join(allowed)}"], None
    if not isinstance(data, str) or data.startswith("data:"):
        return [f"{where}: image data must be bare base64, not a data URL"], None
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError):
        return [f"{where}: image data is not valid base64"], None
    try:
        with Image.open(io.BytesIO(raw)) as im:
            fmt, size = (im.format or "").lower(), im.size
    except Exception:  # noqa: BLE001 - any decoder failure is a bad image
        return [f"{where}: image data does not decode as an image"], None
    declared = media_type.split("/", 1)[1]
    if fmt != declared:
        return [f"{where}: media type says {declared} but the data is {fmt}"], size
    return [], size


def _data_url_parts(url: str) -> tuple[str | None, str]:
    match = re.fullmatch(r"data:([\w/+.-]+);base64,(.*)", url or "", flags=re.S)
    return (match.group(1), match.group(2)) if match else (None, "")


class OpenAIChatServer(OpenAIServer):
    """OpenAI chat completions, strict: the request must have the documented shape.

    Rules: https://platform.openai.com/docs/guides/images-vision (PNG, JPEG, WEBP, non-animated
    GIF; up to 50 MB of payload and 500 images per request) and
    https://platform.openai.com/docs/api-reference/chat/create (roles, content parts,
    ``response_format`` with a ``json_schema`` named by ``^[a-zA-Z0-9_-]{1,64}$``).
    """

    MEDIA_TYPES = ("image/png", "image/jpeg", "image/gif", "image/webp")
    MAX_REQUEST_BYTES = 50 * MB
    MAX_IMAGES = 500
    REASONING_FIELD = None  # chat completions carry no reasoning text (vLLM's do: VLLMServer)
    ROLES = ("system", "developer", "user", "assistant")

    def images_sent(self, request: RecordedRequest) -> list[tuple[str | None, str]]:
        """(media type, base64 data) of every image in ``request``, in order."""
        return [_data_url_parts(url) for url in request.images()]

    def problems(self, request: RecordedRequest) -> list[str]:
        if not request.path.rstrip("/").endswith("/chat/completions"):
            return [f"no route {request.path}"]
        return self.chat_problems(request)

    def chat_problems(self, request: RecordedRequest) -> list[str]:
        body, out = request.json, []
        if not isinstance(body, dict) or not isinstance(body.get("model"), str):
            return ["the body must be a JSON object with a model name"]
        if len(request.body) > self.MAX_REQUEST_BYTES:
            out.append(f"request of {len(request.body)} bytes exceeds {self.MAX_REQUEST_BYTES}")
        messages = body.get("messages")
        if not isinstance(messages, list) or not messages:
            return out + ["messages must be a non-empty list"]
        n_images = 0
        for i, msg in enumerate(messages):
            if msg.get("role") not in self.ROLES:
                out.append(f"messages[{i}].role {msg.get('role')!r} is not a chat role")
            content = msg.get("content")
            if isinstance(content, str):
                continue
            if not isinstance(content, list):
                out.append(f"messages[{i}].content must be a string or a list of parts")
                continue
            for j, part in enumerate(content):
                where = f"messages[{i}].content[{j}]"
                if part.get("type") == "text" and isinstance(part.get("text"), str):
                    continue
                if part.get("type") != "image_url" or msg.get("role") != "user":
                    out.append(f"{where}: type {part.get('type')!r} is not allowed in a {msg.get('role')} message")
                    continue
                n_images += 1
                url = (part.get("image_url") or {}).get("url", "")
                media_type, data = _data_url_parts(url)
                out += image_problems(data, media_type, self.MEDIA_TYPES, where)[0]
        if n_images > self.MAX_IMAGES:
            out.append(f"{n_images} images exceed {self.MAX_IMAGES} per request")
        out += self._response_format_problems(body.get("response_format"))
        return out

    @staticmethod
    def _response_format_problems(fmt: Any) -> list[str]:
        if fmt is None:
            return []
        if not isinstance(fmt, dict) or fmt.get("type") not in ("text", "json_object", "json_schema"):
            return [f"response_format {fmt!r} is not text, json_object or json_schema"]
        if fmt["type"] != "json_schema":
            return []
        spec = fmt.get("json_schema") or {}
        out = []
        if not re.fullmatch(r"[a-zA-Z0-9_-]{1,64}", str(spec.get("name", ""))):
            out.append(f"response_format.json_schema.name {spec.get('name')!r} is not a valid name")
        if not isinstance(spec.get("schema"), dict):
            out.append("response_format.json_schema.schema must be a JSON schema object")
        return out


class VLLMServer(OpenAIChatServer):
    """vLLM's OpenAI-compatible server for one served model.

    It answers only for ``served`` (https://docs.vllm.ai/en/latest/serving/openai_compatible_server.html:
    the ``model`` of a request names ``--served-model-name``), takes at most ``max_images``
    images per prompt (``--limit-mm-per-prompt``), and takes structured output as
    ``response_format`` or the older ``guided_json`` extra parameter. Errors have vLLM's
    ``{"object": "error", "message", "type", "param", "code"}`` body.
    """

    REASONING_FIELD = "reasoning_content"  # --reasoning-parser: in the message and in each delta

    def __init__(
        self,
        *replies: Reply,
        served: str = "Qwen/Qwen2.5-VL-7B-Instruct",
        max_images: int = 16,
        default: Reply | None = None,
    ) -> None:
        super().__init__(*replies, default=default)
        self.served, self.max_images = served, max_images

    def problems(self, request: RecordedRequest) -> list[str]:
        out = super().problems(request)
        body = request.json or {}
        if body.get("model") not in (None, self.served):
            return [f"The model `{body.get('model')}` does not exist."]
        n = sum(
            1
            for m in body.get("messages") or []
            if isinstance(m.get("content"), list)
            for p in m["content"]
            if p.get("type") == "image_url"
        )
        if n > self.max_images:
            out.append(f"At most {self.max_images} image(s) may be provided in one request.")
        if "guided_json" in body and not isinstance(body["guided_json"], (dict, str)):
            out.append("guided_json must be a JSON schema")
        return out

    def rejection(self, request: RecordedRequest, problems: list[str]) -> tuple[int, bytes]:
        status = 404 if problems[0].startswith("The model") else 400
        return status, _vllm_error(status, "; ".join(problems))

    def answer(self, reply: Reply, request: RecordedRequest) -> tuple[int, bytes, dict[str, str]]:
        if reply.status != 200 and reply.body is None:
            return reply.status, _vllm_error(reply.status, reply.content or "scripted error"), dict(reply.headers)
        return super().answer(reply, request)

    def answer_get(self, request: RecordedRequest) -> tuple[int, bytes]:
        return 200, json.dumps(
            {
                "object": "list",
                "data": [{"id": self.served, "object": "model", "owned_by": "vllm", "max_model_len": 32768}],
            }
        ).encode()


def _vllm_error(status: int, message: str) -> bytes:
    kind = {400: "BadRequestError", 404: "NotFoundError"}.get(status, "InternalServerError")
    return json.dumps({"object": "error", "message": message, "type": kind, "param": None, "code": status}).encode()


class AnthropicServer(OpenAIServer):
    """Anthropic's Messages API (``POST /v1/messages``).

    Request rules: https://docs.claude.com/en/api/messages (``x-api-key`` and
    ``anthropic-version`` headers; ``max_tokens`` required; roles ``user``/``assistant`` only, the
    system prompt in the top-level ``system``; image blocks ``{"type": "image", "source": {"type":
    "base64", "media_type", "data"}}``) and https://docs.claude.com/en/docs/build-with-claude/vision
    (JPEG, PNG, GIF, WebP; 5 MB per image; at most 100 images; larger than 8000x8000 px refused,
    2000x2000 px when a request has more than 20 images; 32 MB per request). Structured output
    (``output_format``) needs the ``structured-outputs`` beta header
    (https://docs.claude.com/en/docs/build-with-claude/structured-outputs).
    Response and errors: https://docs.claude.com/en/api/messages (``stop_reason`` end_turn /
    max_tokens / refusal; ``usage.input_tokens``/``output_tokens``) and
    https://docs.claude.com/en/api/errors (``{"type": "error", "error": {"type", "message"}}``;
    529 ``overloaded_error``).
    """

    MEDIA_TYPES = ("image/jpeg", "image/png", "image/gif", "image/webp")
    MAX_IMAGE_BYTES = 5 * MB
    MAX_IMAGES = 100
    MAX_REQUEST_BYTES = 32 * MB
    ERROR_TYPES = {
        400: "invalid_request_error",
        401: "authentication_error",
        403: "permission_error",
        404: "not_found_error",
        413: "request_too_large",
        429: "rate_limit_error",
        500: "api_error",
        529: "overloaded_error",
    }
    STOP_REASONS = {"stop": "end_turn", "length": "max_tokens", "safety": "refusal"}

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def images_sent(self, request: RecordedRequest) -> list[tuple[str | None, str]]:
        return [
            (b["source"].get("media_type"), b["source"].get("data", ""))
            for m in (request.json or {})["messages"]
            if isinstance(m.get("content"), list)
            for b in m["content"]
            if b.get("type") == "image"
        ]

    def problems(self, request: RecordedRequest) -> list[str]:
        if request.path.split("?")[0].rstrip("/") != "/v1/messages":
            return [f"no route {request.path}"]
        out = []
        if not request.headers.get("x-api-key"):
            out.append("the x-api-key header is missing")
        if not request.headers.get("anthropic-version"):
            out.append("the anthropic-version header is missing")
        body = request.json
        if not isinstance(body, dict) or not isinstance(body.get("model"), str):
            return out + ["the body must be a JSON object with a model name"]
        if len(request.body) > self.MAX_REQUEST_BYTES:
            out.append(f"request of {len(request.body)} bytes exceeds the 32 MB request limit")
        if not isinstance(body.get("max_tokens"), int) or body["max_tokens"] < 1:
            out.append("max_tokens: field required (a positive integer)")
        system = body.get("system")
        if system is not None and not (
            isinstance(system, str)
            or all(isinstance(b, dict) and b.get("type") == "text" and isinstance(b.get("text"), str) for b in system)
        ):
            out.append("system must be a string or a list of text blocks")
        messages = body.get("messages")
        if not isinstance(messages, list) or not messages:
            return out + ["messages: at least one message is required"]
        images = []
        for i, msg in enumerate(messages):
            if msg.get("role") not in ("user", "assistant"):
                out.append(
                    f"messages.{i}.role: {msg.get('role')!r} is not user or assistant "
                    "(the system prompt goes in the top-level system field)"
                )
            content = msg.get("content")
            if isinstance(content, str):
                continue
            for j, block in enumerate(content or []):
                where = f"messages.{i}.content.{j}"
                if block.get("type") == "text":
                    if not isinstance(block.get("text"), str):
                        out.append(f"{where}.text: must be a string")
                    continue
                if block.get("type") != "image":
                    out.append(f"{where}.type: {block.get('type')!r} is not text or image")
                    continue
                source = block.get("source") or {}
                if source.get("type") != "base64":
                    out.append(f"{where}.source.type: vlmpose sends base64 images, got {source.get('type')!r}")
                    continue
                data = source.get("data", "")
                if len(data) > self.MAX_IMAGE_BYTES:
                    out.append(
                        f"{where}.source.data: image exceeds 5 MB maximum: {len(data)} bytes > "
                        f"{self.MAX_IMAGE_BYTES} bytes"
                    )
                found, size = image_problems(data, source.get("media_type"), self.MEDIA_TYPES, where)
                out += found
                images.append(size)
        if len(images) > self.MAX_IMAGES:
            out.append(f"too many images: {len(images)} > {self.MAX_IMAGES}")
        side = 2000 if len(images) > 20 else 8000
        out += [f"an image of {w}x{h} px exceeds {side} px" for w, h in (s for s in images if s) if max(w, h) > side]
        if "output_format" in body:
            fmt = body["output_format"] or {}
            if fmt.get("type") != "json_schema" or not isinstance(fmt.get("schema"), dict):
                out.append("output_format must be {type: json_schema, schema: {...}}")
            if "structured-outputs" not in request.headers.get("anthropic-beta", ""):
                out.append("output_format needs the structured-outputs beta header")
        return out

    def rejection(self, request: RecordedRequest, problems: list[str]) -> tuple[int, bytes]:
        status = 404 if problems[0].startswith("no route") else 413 if "32 MB request" in problems[0] else 400
        return status, self._error(status, "; ".join(problems))

    def _error(self, status: int, message: str) -> bytes:
        return json.dumps(
            {
                "type": "error",
                "error": {"type": self.ERROR_TYPES.get(status, "api_error"), "message": message},
                "request_id": f"req_test{len(self.requests)}",
            }
        ).encode()

    def answer(self, reply: Reply, request: RecordedRequest) -> tuple[int, bytes, dict[str, str]]:
        if reply.body is not None:
            return reply.status, reply.body, dict(reply.headers)
        if reply.status != 200:
            default = {529: "Overloaded", 429: "Number of request tokens has exceeded your per-minute rate limit"}
            return (
                reply.status,
                self._error(reply.status, reply.content or default.get(reply.status, "error")),
                dict(reply.headers),
            )
        p, c = reply.usage or (0, 0)
        out = {
            "id": f"msg_test{len(self.requests)}",
            "type": "message",
            "role": "assistant",
            "model": (request.json or {}).get("model"),
            "content": (
                [{"type": "thinking", "thinking": reply.reasoning, "signature": "sig-test"}] if reply.reasoning else []
            )
            + ([{"type": "text", "text": reply.content}] if reply.content else []),
            "stop_reason": self.STOP_REASONS[reply.finish],
            "stop_sequence": None,
            "usage": {
                "input_tokens": p,
                "output_tokens": c,
                "cache_creation_input_tokens": 0,
                "cache_read_input_tokens": 0,
            },
        }
        return 200, json.dumps(out).encode(), dict(reply.headers)

    def stream_events(self, reply: Reply, request: RecordedRequest) -> list[bytes]:
        """Messages streaming (https://docs.claude.com/en/docs/build-with-claude/streaming): message_start
        (input tokens), a thinking block, a text block, message_delta (stop reason, output tokens), message_stop."""
        p, c = reply.usage or (0, 0)
        events = [
            sse(
                {
                    "type": "message_start",
                    "message": {
                        "id": f"msg_test{len(self.requests)}",
                        "type": "message",
                        "role": "assistant",
                        "model": (request.json or {}).get("model"),
                        "content": [],
                        "stop_reason": None,
                        "stop_sequence": None,
                        "usage": {
                            "input_tokens": p,
                            "output_tokens": 1,
                            "cache_creation_input_tokens": 0,
                            "cache_read_input_tokens": 0,
                        },
                    },
                },
                "message_start",
            )
        ]
        blocks = []
        if reply.reasoning:
            blocks.append(
                (
                    "thinking",
                    [{"type": "thinking_delta", "thinking": t} for t in split(reply.reasoning, reply.pieces)]
                    + [{"type": "signature_delta", "signature": "sig-test"}],
                )
            )
        if reply.content:
            blocks.append(("text", [{"type": "text_delta", "text": t} for t in split(reply.content, reply.pieces)]))
        for index, (kind, deltas) in enumerate(blocks):
            start = {"type": "thinking", "thinking": ""} if kind == "thinking" else {"type": "text", "text": ""}
            events.append(
                sse({"type": "content_block_start", "index": index, "content_block": start}, "content_block_start")
            )
            events += [
                sse({"type": "content_block_delta", "index": index, "delta": d}, "content_block_delta") for d in deltas
            ]
            events.append(sse({"type": "content_block_stop", "index": index}, "content_block_stop"))
        events.append(
            sse(
                {
                    "type": "message_delta",
                    "delta": {"stop_reason": self.STOP_REASONS[reply.finish], "stop_sequence": None},
                    "usage": {"output_tokens": c},
                },
                "message_delta",
            )
        )
        return events + [sse({"type": "message_stop"}, "message_stop")]

    def stream_error(self, request: RecordedRequest) -> bytes:
        return sse({"type": "error", "error": {"type": "overloaded_error", "message": "Overloaded"}}, "error")

    def keepalive(self) -> bytes:
        return sse({"type": "ping"}, "ping")

    def answer_get(self, request: RecordedRequest) -> tuple[int, bytes]:
        if not request.headers.get("x-api-key"):
            return 401, self._error(401, "x-api-key header is required")
        return 200, json.dumps(
            {
                "data": [{"type": "model", "id": "claude-sonnet-4-5", "display_name": "Claude Sonnet 4.5"}],
                "has_more": False,
            }
        ).encode()


class GeminiServer(OpenAIServer):
    """Google AI Studio's ``models/{model}:generateContent``.

    Request rules: https://ai.google.dev/api/generate-content (``contents`` of ``user``/``model``
    turns with ``parts``, each part one of ``text`` / ``inline_data``; the system prompt in
    ``system_instruction``, never a ``system`` role; the key in ``x-goog-api-key`` or ``?key=``;
    a ``response_json_schema`` with ``response_mime_type: application/json``) and
    https://ai.google.dev/gemini-api/docs/image-understanding (PNG, JPEG, WEBP, HEIC, HEIF; a
    request with inline data stays under 20 MB in total).
    Response and errors: ``candidates[].content.parts``, ``finishReason`` STOP / MAX_TOKENS / SAFETY,
    ``usageMetadata.promptTokenCount``/``candidatesTokenCount``
    (https://ai.google.dev/api/generate-content#generatecontentresponse); errors
    ``{"error": {"code", "message", "status"}}`` such as 429 RESOURCE_EXHAUSTED
    (https://ai.google.dev/gemini-api/docs/troubleshooting).
    """

    MEDIA_TYPES = ("image/png", "image/jpeg", "image/webp", "image/heic", "image/heif")
    MAX_REQUEST_BYTES = 20 * MB
    STATUSES = {
        400: "INVALID_ARGUMENT",
        403: "PERMISSION_DENIED",
        404: "NOT_FOUND",
        429: "RESOURCE_EXHAUSTED",
        500: "INTERNAL",
        503: "UNAVAILABLE",
        504: "DEADLINE_EXCEEDED",
    }
    FINISH = {"stop": "STOP", "length": "MAX_TOKENS", "safety": "SAFETY"}

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1beta"

    def images_sent(self, request: RecordedRequest) -> list[tuple[str | None, str]]:
        out = []
        for turn in (request.json or {}).get("contents", []):
            for part in turn.get("parts", []):
                inline = part.get("inline_data", part.get("inlineData"))
                if inline:
                    out.append((inline.get("mime_type", inline.get("mimeType")), inline.get("data", "")))
        return out

    def problems(self, request: RecordedRequest) -> list[str]:
        parts = urlsplit(request.path)
        if not re.fullmatch(r"/v1beta/models/[\w.\-]+:(generateContent|streamGenerateContent)", parts.path):
            return [f"no route {parts.path}"]
        out = []
        if not (request.headers.get("x-goog-api-key") or parse_qs(parts.query).get("key")):
            out.append("API key not valid. Please pass a valid API key.")
        body = request.json
        if not isinstance(body, dict):
            return out + ["the body must be a JSON object"]
        if len(request.body) > self.MAX_REQUEST_BYTES:
            out.append(f"request of {len(request.body)} bytes exceeds the 20 MB inline request limit")
        contents = body.get("contents")
        if not isinstance(contents, list) or not contents:
            return out + ["contents is not specified"]
        for i, turn in enumerate(contents):
            if turn.get("role") not in ("user", "model"):
                out.append(f"contents[{i}].role {turn.get('role')!r}: please use a valid role: user, model")
            for j, part in enumerate(turn.get("parts") or []):
                where = f"contents[{i}].parts[{j}]"
                inline = part.get("inline_data", part.get("inlineData"))
                kinds = [k for k in ("text", "inline_data", "inlineData", "file_data", "fileData") if k in part]
                if len(kinds) != 1:
                    out.append(f"{where}: a part holds exactly one of text or inline_data, got {kinds}")
                elif inline is not None:
                    out += image_problems(
                        inline.get("data", ""), inline.get("mime_type", inline.get("mimeType")), self.MEDIA_TYPES, where
                    )[0]
            if not turn.get("parts"):
                out.append(f"contents[{i}].parts must not be empty")
        system = body.get("system_instruction", body.get("systemInstruction"))
        if system is not None and not all("text" in p for p in system.get("parts") or [{}]):
            out.append("system_instruction holds text parts")
        config = body.get("generationConfig", body.get("generation_config")) or {}
        schema_keys = ("response_json_schema", "responseJsonSchema", "response_schema", "responseSchema")
        if (
            any(k in config for k in schema_keys)
            and config.get("response_mime_type", config.get("responseMimeType")) != "application/json"
        ):
            out.append("a response schema needs response_mime_type application/json")
        return out

    def rejection(self, request: RecordedRequest, problems: list[str]) -> tuple[int, bytes]:
        status = 404 if problems[0].startswith("no route") else 400
        return status, self._error(status, "; ".join(problems))

    def _error(self, status: int, message: str) -> bytes:
        return json.dumps(
            {"error": {"code": status, "message": message, "status": self.STATUSES.get(status, "UNKNOWN")}}
        ).encode()

    def answer(self, reply: Reply, request: RecordedRequest) -> tuple[int, bytes, dict[str, str]]:
        if reply.body is not None:
            return reply.status, reply.body, dict(reply.headers)
        if reply.status != 200:
            default = {429: "Resource has been exhausted (e.g. check quota).", 503: "The model is overloaded."}
            return (
                reply.status,
                self._error(reply.status, reply.content or default.get(reply.status, "error")),
                dict(reply.headers),
            )
        p, c = reply.usage or (0, 0)
        candidate: dict[str, Any] = {"finishReason": self.FINISH[reply.finish], "index": 0}
        if reply.finish == "safety":  # a blocked answer has no content, only the ratings that blocked it
            candidate["safetyRatings"] = [
                {"category": "HARM_CATEGORY_DANGEROUS_CONTENT", "probability": "HIGH", "blocked": True}
            ]
        else:
            thought = [{"text": reply.reasoning, "thought": True}] if reply.reasoning else []
            candidate["content"] = {"parts": thought + [{"text": reply.content}], "role": "model"}
        model = urlsplit(request.path).path.split("/models/")[1].split(":")[0]
        out = {
            "candidates": [candidate],
            "usageMetadata": {"promptTokenCount": p, "candidatesTokenCount": c, "totalTokenCount": p + c},
            "modelVersion": model,
            "responseId": f"test{len(self.requests)}",
        }
        return 200, json.dumps(out).encode(), dict(reply.headers)

    def wants_stream(self, request: RecordedRequest) -> bool:
        return urlsplit(request.path).path.endswith(":streamGenerateContent")

    def stream_events(self, reply: Reply, request: RecordedRequest) -> list[bytes]:
        """``streamGenerateContent?alt=sse``: one GenerateContentResponse per event, the prompt's tokens on
        each, the finish reason and the whole usage on the last."""
        p, c = reply.usage or (0, 0)
        model = urlsplit(request.path).path.split("/models/")[1].split(":")[0]
        parts = [{"text": t, "thought": True} for t in split(reply.reasoning, reply.pieces)]
        parts += [{"text": t} for t in split(reply.content, reply.pieces)] if reply.finish != "safety" else []
        events = []
        for i, part in enumerate(parts or [None]):
            last = i == max(len(parts), 1) - 1
            candidate: dict[str, Any] = {"index": 0}
            if part is not None:
                candidate["content"] = {"parts": [part], "role": "model"}
            usage = {"promptTokenCount": p, "totalTokenCount": p}
            if last:
                candidate["finishReason"] = self.FINISH[reply.finish]
                usage = {"promptTokenCount": p, "candidatesTokenCount": c, "totalTokenCount": p + c}
            events.append(
                sse(
                    {
                        "candidates": [candidate],
                        "usageMetadata": usage,
                        "modelVersion": model,
                        "responseId": f"test{len(self.requests)}",
                    }
                ).replace(b"\n\n", b"\r\n\r\n")
            )
        return events

    def stream_error(self, request: RecordedRequest) -> bytes:
        return sse(
            {
                "error": {
                    "code": 503,
                    "message": "The model is overloaded. Please try again later.",
                    "status": "UNAVAILABLE",
                }
            }
        )

    def answer_get(self, request: RecordedRequest) -> tuple[int, bytes]:
        return 200, json.dumps(
            {"models": [{"name": "models/gemini-2.5-flash", "supportedGenerationMethods": ["generateContent"]}]}
        ).encode()


class OllamaServer(OpenAIServer):
    """Ollama's ``POST /api/chat`` (https://github.com/ollama/ollama/blob/main/docs/api.md#generate-a-chat-completion).

    Request rules: ``messages`` of ``system``/``user``/``assistant`` turns whose ``content`` is a
    string and whose ``images`` is a list of bare base64 strings (no data-URL prefix); ``stream``
    false for one JSON answer (else NDJSON lines); ``format`` is ``"json"`` or a JSON schema. Ollama documents no
    size limit for images. Response: ``message``, ``done``, ``done_reason`` (stop / length),
    ``prompt_eval_count`` and ``eval_count`` as the usage; errors ``{"error": "..."}``.
    """

    MEDIA_TYPES = ("image/png", "image/jpeg")

    def __init__(
        self, *replies: Reply, models: tuple[str, ...] = ("qwen2.5vl:7b",), default: Reply | None = None
    ) -> None:
        super().__init__(*replies, default=default)
        self.models = models

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def side_answer(self, request: RecordedRequest) -> tuple[int, bytes] | None:
        """``POST /api/show`` (litellm asks it for the model's details): the model's capabilities."""
        if request.path.rstrip("/") != "/api/show":
            return None
        name = (request.json or {}).get("model") or (request.json or {}).get("name")
        if name not in self.models:
            return 404, json.dumps({"error": f"model '{name}' not found"}).encode()
        return 200, json.dumps(
            {
                "modelfile": "",
                "parameters": "",
                "template": "{{ .Prompt }}",
                "details": {"family": "qwen25vl", "parameter_size": "8.3B"},
                "model_info": {"general.architecture": "qwen25vl", "qwen25vl.context_length": 128000},
                "capabilities": ["completion", "vision"],
            }
        ).encode()

    def images_sent(self, request: RecordedRequest) -> list[tuple[str | None, str]]:
        return [
            ("image/jpeg" if d.startswith("/9j/") else "image/png", d)
            for m in (request.json or {}).get("messages", [])
            for d in m.get("images") or []
        ]

    def problems(self, request: RecordedRequest) -> list[str]:
        if request.path.rstrip("/") != "/api/chat":
            return [f"no route {request.path}"]
        body = request.json
        if not isinstance(body, dict) or not isinstance(body.get("model"), str):
            return ["the body must be a JSON object with a model name"]
        if body["model"] not in self.models:
            return [f'model "{body["model"]}" not found, try pulling it first']
        out = []
        if "format" in body and not (body["format"] == "json" or isinstance(body["format"], dict)):
            out.append('format must be "json" or a JSON schema')
        for i, msg in enumerate(body.get("messages") or []):
            if msg.get("role") not in ("system", "user", "assistant", "tool"):
                out.append(f"messages[{i}].role {msg.get('role')!r} is not a chat role")
            if not isinstance(msg.get("content"), str):
                out.append(f"messages[{i}].content must be a string")
            for j, data in enumerate(msg.get("images") or []):
                media = "image/jpeg" if str(data).startswith("/9j/") else "image/png"
                out += image_problems(data, media, self.MEDIA_TYPES, f"messages[{i}].images[{j}]")[0]
        if not body.get("messages"):
            out.append("messages must not be empty")
        return out

    def rejection(self, request: RecordedRequest, problems: list[str]) -> tuple[int, bytes]:
        status = 404 if problems[0].startswith(("no route", "model")) else 400
        return status, json.dumps({"error": "; ".join(problems)}).encode()

    def answer(self, reply: Reply, request: RecordedRequest) -> tuple[int, bytes, dict[str, str]]:
        if reply.body is not None:
            return reply.status, reply.body, dict(reply.headers)
        if reply.status != 200:
            return reply.status, json.dumps({"error": reply.content or "scripted error"}).encode(), dict(reply.headers)
        p, c = reply.usage or (0, 0)
        out = {
            "model": (request.json or {}).get("model"),
            "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ"),
            "message": {
                "role": "assistant",
                "content": reply.content,
                **({"thinking": reply.reasoning} if reply.reasoning else {}),
            },
            "done": True,
            "done_reason": "length" if reply.finish == "length" else "stop",
            "total_duration": 1_000_000,
            "load_duration": 1000,
            "prompt_eval_count": p,
            "prompt_eval_duration": 1000,
            "eval_count": c,
            "eval_duration": 1000,
        }
        return 200, json.dumps(out).encode(), dict(reply.headers)

    stream_content_type = "application/x-ndjson"

    def wants_stream(self, request: RecordedRequest) -> bool:
        return isinstance(request.json, dict) and request.json.get("stream", True) is not False

    def stream_events(self, reply: Reply, request: RecordedRequest) -> list[bytes]:
        """NDJSON: one message object per line (``thinking`` or ``content`` pieces, ``done`` false), then
        the ``done`` line with the reason and the counts."""
        p, c = reply.usage or (0, 0)
        model, when = (request.json or {}).get("model"), time.strftime("%Y-%m-%dT%H:%M:%SZ")

        def line(message: dict, **extra: Any) -> bytes:
            return (
                json.dumps(
                    {"model": model, "created_at": when, "message": {"role": "assistant", **message}, **extra}
                ).encode()
                + b"\n"
            )

        events = [line({"content": "", "thinking": t}, done=False) for t in split(reply.reasoning, reply.pieces)]
        events += [line({"content": t}, done=False) for t in split(reply.content, reply.pieces)]
        return events + [
            line(
                {"content": ""},
                done=True,
                done_reason="length" if reply.finish == "length" else "stop",
                total_duration=1_000_000,
                load_duration=1000,
                prompt_eval_count=p,
                prompt_eval_duration=1000,
                eval_count=c,
                eval_duration=1000,
            )
        ]

    def stream_error(self, request: RecordedRequest) -> bytes:
        return (
            json.dumps({"error": "an error was encountered while running the model: unexpected EOF"}).encode() + b"\n"
        )

    def keepalive(self) -> bytes:
        return b""  # Ollama sends nothing while it waits

    def answer_get(self, request: RecordedRequest) -> tuple[int, bytes]:
        return 200, json.dumps({"models": [{"name": m, "model": m} for m in self.models]}).encode()
