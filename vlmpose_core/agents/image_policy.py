"""Images at the size each provider actually uses, in an encoding that fits its limits.

Two kinds of published facts, one table each, every entry with its source:

- :data:`LIMITS` (by wire protocol, the litellm prefix): media types, bytes per image and per
  request, images per request, the largest side accepted. Broken, the provider refuses the call.
- :data:`FAMILIES` (by model family, matched on the model id): how the provider scales an image
  before the model sees it and how many input tokens that image costs.

``image_policy="auto"`` (the default) sends each image at ``min(rendered, what the provider
scales it to)`` in the configured format (PNG), switching to JPEG (the configured quality, then
:data:`SMALLEST_JPEG_QUALITY`) only where PNG would break a byte limit; ``"original"`` sends the
renders as they are. Either way :func:`prepare_images` checks the whole request before anything
is sent and raises one line when even the smallest allowed form does not fit.
"""

from __future__ import annotations

import base64
import io
import math
import re
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from vlmpose_core.agents.call_options import ImagePolicy
from vlmpose_core.agents.local_server import is_local_server
from vlmpose_core.errors import VlmposeError

PNG_COMPRESS_LEVEL = 4
"""zlib level for PNG images: a balance of upload size and encoding time (~25 ms per 1024^2 render)."""
SMALLEST_JPEG_QUALITY = 60
"""The lowest JPEG quality auto falls back to before it gives up (axis letters stay legible at 60)."""
TEXT_MARGIN_BYTES = 64 * 1024
"""Room kept in a request for the prompt text, JSON framing and the schema."""
MB = 1024 * 1024


@dataclass(frozen=True)
class Limits:
    """What a provider refuses. Sizes in bytes of base64 text (what travels); None: no published limit."""

    provider: str
    source: str
    media_types: tuple[str, ...] = ("png", "jpeg")
    max_image_bytes: int | None = None
    max_request_bytes: int | None = None
    max_images: int | None = None
    max_side: int | None = None
    max_side_many: tuple[int, int] | None = None  # (images above which, largest side then)

    def largest_side(self, n_images: int) -> int | None:
        if self.max_side_many and n_images > self.max_side_many[0]:
            return self.max_side_many[1]
        return self.max_side


@dataclass(frozen=True)
class Family:
    """How a model family scales images (``used_size``: (w, h) -> (w, h) pixels) and counts their
    tokens (``tokens``: (w, h) of the image as sent -> input tokens, or None when unpublished).

    vendor : the :data:`LIMITS` key of the only API serving this family (``"openai"`` for GPT
    models), or None for open-weight families any server may run.
    """

    name: str
    source: str
    used_size: Callable[[int, int], tuple[int, int]]
    tokens: Callable[[int, int], int | None]
    vendor: str | None = None


# -- limits by protocol ------------------------------------------------------------------
LIMITS: dict[str, Limits] = {
    # https://platform.openai.com/docs/guides/images-vision#image-input-requirements :
    # PNG, JPEG, WEBP, non-animated GIF; up to 50 MB of payload and 500 images per request
    "openai": Limits(
        "OpenAI",
        "https://platform.openai.com/docs/guides/images-vision#image-input-requirements",
        max_request_bytes=50 * MB,
        max_images=500,
    ),
    # https://docs.claude.com/en/docs/build-with-claude/vision#basics-and-limits : 5 MB per image,
    # 100 images and 32 MB per request, 8000x8000 px at most (2000x2000 with more than 20 images)
    "anthropic": Limits(
        "Anthropic",
        "https://docs.claude.com/en/docs/build-with-claude/vision#basics-and-limits",
        max_image_bytes=5 * MB,
        max_request_bytes=32 * MB,
        max_images=100,
        max_side=8000,
        max_side_many=(20, 2000),
    ),
    # https://ai.google.dev/gemini-api/docs/image-understanding#inline-image : a request with
    # inline images stays under 20 MB in total (larger files go through the File API)
    "gemini": Limits(
        "Gemini", "https://ai.google.dev/gemini-api/docs/image-understanding#inline-image", max_request_bytes=20 * MB
    ),
    # https://github.com/ollama/ollama/blob/main/docs/api.md#generate-a-chat-completion : images as
    # base64; no size limit is published (the model's own processor scales them)
    "ollama": Limits("Ollama", "https://github.com/ollama/ollama/blob/main/docs/api.md#generate-a-chat-completion"),
    # https://docs.vllm.ai/en/latest/serving/openai_compatible_server.html : limits are the server's
    # flags (--limit-mm-per-prompt); none is known from here
    "vllm": Limits(
        "the OpenAI-compatible server", "https://docs.vllm.ai/en/latest/serving/openai_compatible_server.html"
    ),
    "other": Limits("this provider", ""),  # no published limits known to vlmpose
}
_PREFIX_PROTOCOL = {
    "anthropic": "anthropic",
    "gemini": "gemini",
    "ollama": "ollama",
    "ollama_chat": "ollama",
    "hosted_vllm": "vllm",
    "openai": "openai",
}


# -- scaling and tokens by model family ------------------------------------------------------
def _fit(w: int, h: int, scale: float) -> tuple[int, int]:
    """(w, h) scaled down by ``scale`` (<= 1), at least 1 px each."""
    if scale >= 1:
        return w, h
    return max(1, int(w * scale)), max(1, int(h * scale))


def _openai_tile_size(w: int, h: int) -> tuple[int, int]:
    """OpenAI tile models (high detail): fit in 2048x2048, then the short side to 768 px
    (https://platform.openai.com/docs/guides/images-vision#calculating-costs)."""
    w, h = _fit(w, h, 2048 / max(w, h))
    return _fit(w, h, 768 / min(w, h))


def _openai_tiles(base: int, per_tile: int) -> Callable[[int, int], int]:
    """Tokens = base + per_tile * the 512 px tiles of the scaled image (same page)."""

    def tokens(w: int, h: int) -> int:
        w, h = _openai_tile_size(w, h)
        return base + per_tile * math.ceil(w / 512) * math.ceil(h / 512)

    return tokens


def _openai_patch_size(w: int, h: int, cap: int = 1536) -> tuple[int, int]:
    """OpenAI patch models: 32 px patches, scaled down to at most ``cap`` patches with a whole
    number of patches across (https://platform.openai.com/docs/guides/images-vision#calculating-costs)."""
    if math.ceil(w / 32) * math.ceil(h / 32) <= cap:
        return w, h
    shrink = math.sqrt(32 * 32 * cap / (w * h))
    ws = w * shrink
    shrink *= math.floor(ws / 32) / (ws / 32)
    return _fit(w, h, shrink)


def _openai_patches(multiplier: float) -> Callable[[int, int], int]:
    def tokens(w: int, h: int) -> int:
        w, h = _openai_patch_size(w, h)
        return int(math.ceil(w / 32) * math.ceil(h / 32) * multiplier)

    return tokens


def _claude_size(w: int, h: int) -> tuple[int, int]:
    """Claude scales an image whose long edge passes 1568 px or that costs more than ~1600 tokens
    (https://docs.claude.com/en/docs/build-with-claude/vision#evaluate-image-size)."""
    w, h = _fit(w, h, 1568 / max(w, h))
    return _fit(w, h, math.sqrt(1600 * 750 / (w * h)))


def _claude_tokens(w: int, h: int) -> int:
    """tokens = (width px * height px) / 750 of the image Claude sees (same page)."""
    return _pixels_over_750(*_claude_size(w, h))


def _pixels_over_750(w: int, h: int) -> int:
    """(w x h) / 750, rounded up: Anthropic's published image-token rule, on an image as sent."""
    return math.ceil(w * h / 750)


def reserved_tokens(images: Sequence[PreparedImage]) -> int:
    """Prompt tokens of ``images`` as sent: each one's family formula (``PreparedImage.tokens``); for a
    family that publishes none, the w x h / 750 rule as a generic estimate (a rate limiter's reservation)."""
    return sum(int(i.tokens) if i.tokens is not None else _pixels_over_750(*i.size) for i in images)


def _gemini_tokens(w: int, h: int) -> int:
    """Gemini 2.x: 258 tokens when both sides are <= 384 px, else 258 per 768x768 tile; the tiles
    cover the whole image, so nothing sent is thrown away
    (https://ai.google.dev/gemini-api/docs/tokens#multimodal-tokens)."""
    if w <= 384 and h <= 384:
        return 258
    return 258 * math.ceil(w / 768) * math.ceil(h / 768)


def _qwen25vl_size(w: int, h: int, max_pixels: int = 12845056) -> tuple[int, int]:
    """Qwen2.5-VL's ``smart_resize``: each side to a multiple of 28 px, at most ``max_pixels``
    (https://github.com/QwenLM/Qwen2.5-VL#image-resolution-for-performance-boost)."""
    hh, ww = max(28, round(h / 28) * 28), max(28, round(w / 28) * 28)
    if hh * ww > max_pixels:
        beta = math.sqrt(h * w / max_pixels)
        hh, ww = math.floor(h / beta / 28) * 28, math.floor(w / beta / 28) * 28
    return ww, hh


def _qwen25vl_tokens(w: int, h: int) -> int:
    """One token per 28x28 px (a 14 px patch merged 2x2) of the resized image (same source)."""
    ww, hh = _qwen25vl_size(w, h)
    return (ww // 28) * (hh // 28)


def _internvl_grid(w: int, h: int, max_tiles: int = 12, tile: int = 448) -> tuple[int, int]:
    """InternVL's dynamic tiling: the (columns, rows) grid of 448 px tiles (at most ``max_tiles``)
    whose aspect ratio is closest to the image's, the larger grid on a tie when the image is big
    enough (``dynamic_preprocess`` in https://huggingface.co/OpenGVLab/InternVL3-8B#inference-with-transformers)."""
    grids = sorted(
        {(i, j) for i in range(1, max_tiles + 1) for j in range(1, max_tiles + 1) if i * j <= max_tiles},
        key=lambda g: g[0] * g[1],
    )
    best, best_diff = (1, 1), float("inf")
    for i, j in grids:
        diff = abs(w / h - i / j)
        if diff < best_diff:
            best, best_diff = (i, j), diff
        elif diff == best_diff and w * h > 0.5 * tile * tile * i * j:
            best = (i, j)
    return best


def _internvl_size(w: int, h: int) -> tuple[int, int]:
    """The image resized to its tile grid (448 px per tile)."""
    i, j = _internvl_grid(w, h)
    return i * 448, j * 448


def _internvl_tokens(w: int, h: int) -> int:
    """256 tokens per 448 px tile, plus a thumbnail tile when there is more than one (same source)."""
    i, j = _internvl_grid(w, h)
    return 256 * (i * j + (1 if i * j > 1 else 0))


_OPENAI_COSTS = "https://platform.openai.com/docs/guides/images-vision#calculating-costs"
FAMILIES: tuple[tuple[str, Family], ...] = (  # (regex on the model id, family), first match wins
    (
        r"^(gpt-4\.1-mini|gpt-5(\.\d+)?-mini)",
        Family("OpenAI patches x1.62", _OPENAI_COSTS, _openai_patch_size, _openai_patches(1.62), "openai"),
    ),
    (
        r"^(gpt-4\.1-nano|gpt-5(\.\d+)?-nano)",
        Family("OpenAI patches x2.46", _OPENAI_COSTS, _openai_patch_size, _openai_patches(2.46), "openai"),
    ),
    (r"^o4-mini", Family("OpenAI patches x1.72", _OPENAI_COSTS, _openai_patch_size, _openai_patches(1.72), "openai")),
    (
        r"^gpt-4o-mini",
        Family("OpenAI tiles 2833+5667", _OPENAI_COSTS, _openai_tile_size, _openai_tiles(2833, 5667), "openai"),
    ),
    (
        r"^(gpt-4o|gpt-4\.1|gpt-4\.5|chatgpt-4o)",
        Family("OpenAI tiles 85+170", _OPENAI_COSTS, _openai_tile_size, _openai_tiles(85, 170), "openai"),
    ),
    (r"^gpt-5", Family("OpenAI tiles 70+140", _OPENAI_COSTS, _openai_tile_size, _openai_tiles(70, 140), "openai")),
    (r"^(o1|o3)", Family("OpenAI tiles 75+150", _OPENAI_COSTS, _openai_tile_size, _openai_tiles(75, 150), "openai")),
    (
        r"^claude-",
        Family(
            "Claude w*h/750",
            "https://docs.claude.com/en/docs/build-with-claude/vision#evaluate-image-size",
            _claude_size,
            _claude_tokens,
            "anthropic",
        ),
    ),
    (
        r"^gemini-",
        Family(
            "Gemini 258 per 768 px tile",
            "https://ai.google.dev/gemini-api/docs/tokens#multimodal-tokens",
            lambda w, h: (w, h),
            _gemini_tokens,
            "gemini",
        ),
    ),
    (
        r"qwen2[._]?5-?vl",
        Family(
            "Qwen2.5-VL 28 px patches",
            "https://github.com/QwenLM/Qwen2.5-VL#image-resolution-for-performance-boost",
            _qwen25vl_size,
            _qwen25vl_tokens,
        ),
    ),
    (
        r"internvl",
        Family(
            "InternVL 448 px tiles",
            "https://huggingface.co/OpenGVLab/InternVL3-8B#inference-with-transformers",
            _internvl_size,
            _internvl_tokens,
        ),
    ),
)
UNKNOWN_FAMILY = Family("unknown (sent as rendered)", "", lambda w, h: (w, h), lambda w, h: None)


@dataclass(frozen=True)
class ImageRule:
    """The limits and the family that apply to one model name."""

    limits: Limits
    family: Family


def rule_for(model: str, api_base: str | None = None) -> ImageRule:
    """The :class:`ImageRule` for a litellm model name (``anthropic/claude-sonnet-4-5``, ``gpt-5.2``,
    ``hosted_vllm/Qwen/Qwen2.5-VL-7B-Instruct``...). A bare ``gpt-``/``o``-series name is OpenAI's;
    ``openai/<served name>`` on an ``api_base`` that is no OpenAI model is a compatible server (vLLM...)."""
    prefix, _, rest = model.partition("/")
    protocol = _PREFIX_PROTOCOL.get(prefix) if rest else None
    model_id = (rest or model).rsplit("/", 1)[-1].lower()
    if protocol is None:
        protocol = (
            "openai"
            if re.match(r"^(gpt-|o\d|chatgpt-)", model_id)
            else "anthropic"
            if model_id.startswith("claude-")
            else "other"
        )
    family = next((f for pattern, f in FAMILIES if re.search(pattern, model_id)), UNKNOWN_FAMILY)
    if protocol == "openai" and is_local_server(model, api_base) and family.vendor != "openai":
        protocol = "vllm"  # an OpenAI-compatible server running open weights, not OpenAI behind a proxy
    return ImageRule(LIMITS[protocol], family)


# -- preparing one request's images ------------------------------------------------------------
@dataclass(frozen=True)
class PreparedImage:
    """One image as it will be sent: ``url`` (a data URL), its pixel ``size`` (w, h), and the
    family's token estimate (None when unpublished)."""

    url: str
    size: tuple[int, int]
    tokens: int | None

    @property
    def data_bytes(self) -> int:
        """Bytes of base64 text that travel for this image."""
        return len(self.url) - self.url.index(",") - 1


def encode(pixels: np.ndarray, size: tuple[int, int], fmt: str, jpeg_quality: int) -> str:
    """``data:image/<fmt>;base64,...`` of (H, W, 3) uint8 ``pixels`` resized to ``size`` (w, h) if needed."""
    from PIL import Image

    pil = Image.fromarray(np.ascontiguousarray(pixels[..., :3]))
    if pil.size != tuple(size):  # area averaging: no ringing, so flat-shaded renders stay small as PNG
        pil = pil.resize(size, Image.Resampling.BOX)
    buf = io.BytesIO()
    if fmt == "jpeg":
        pil.save(buf, "JPEG", quality=jpeg_quality)
    else:
        pil.save(buf, "PNG", compress_level=PNG_COMPRESS_LEVEL)
    return f"data:image/{fmt};base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def target_size(w: int, h: int, rule: ImageRule, policy: ImagePolicy, max_side: int | None) -> tuple[int, int]:
    """(w, h) to send an image rendered at (w, h): capped by ``max_side``, and under ``auto`` no
    larger than what the provider scales it to (never enlarged)."""
    if max_side and max(w, h) > max_side:
        w, h = _fit(w, h, max_side / max(w, h))
    if policy == "auto":
        uw, uh = rule.family.used_size(w, h)
        if uw <= w and uh <= h:  # a downscale (a rounding that enlarges a side, like Qwen's 28 px, is not)
            w, h = uw, uh
    return w, h


def prepare_images(
    images: Sequence[np.ndarray],
    rule: ImageRule,
    *,
    policy: ImagePolicy = "auto",
    image_format: str = "png",
    jpeg_quality: int = 90,
    max_side: int | None = None,
    text_bytes: int = 0,
    model: str = "the model",
) -> list[PreparedImage]:
    """Every image of one request as it will be sent, checked against the provider's limits.

    images : (H, W, 3) uint8 arrays in order. text_bytes : bytes of the request's text. Under
    ``auto`` an image breaking a byte limit is sent as JPEG (``jpeg_quality``, then
    :data:`SMALLEST_JPEG_QUALITY`); raises :class:`VlmposeError` (one line) when the request
    would still be refused, so nothing the provider must reject is sent.
    """
    limits, n = rule.limits, len(images)
    if limits.max_images is not None and n > limits.max_images:
        raise VlmposeError(
            f"{model}: {n} images in one request, over {limits.provider}'s {limits.max_images} "
            f"({limits.source}); lower `views` or set `max_images`"
        )
    sizes = [target_size(im.shape[1], im.shape[0], rule, policy, max_side) for im in images]
    largest = limits.largest_side(n)
    if largest is not None and any(max(s) > largest for s in sizes):
        if policy != "auto":
            _refuse(model, limits, f"an image of {max(max(s) for s in sizes)} px side is over the {largest} px", policy)
        sizes = [_fit(w, h, largest / max(w, h)) for w, h in sizes]
    fmt = image_format if image_format in limits.media_types else "png"
    urls = [encode(im, s, fmt, jpeg_quality) for im, s in zip(images, sizes)]
    if policy == "auto" and "jpeg" in limits.media_types:
        quality: list[int | None] = [jpeg_quality if fmt == "jpeg" else None] * n  # None: not JPEG
        for q in (jpeg_quality, SMALLEST_JPEG_QUALITY):
            _shrink_to_jpeg(images, sizes, urls, quality, q, limits, text_bytes)
    problem = _over(urls, limits, text_bytes)
    if problem:
        _refuse(model, limits, problem, policy)
    return [PreparedImage(u, s, rule.family.tokens(*s)) for u, s in zip(urls, sizes)]


def check_request_fits(
    prepared: Sequence[PreparedImage],
    rule: ImageRule,
    text_bytes: int,
    *,
    model: str = "the model",
    what: str = "request",
) -> None:
    """Raise :class:`VlmposeError` (one line) when images already prepared, with ``text_bytes`` of
    text, break the provider's byte limits: a conversation that grew (a re-ask adds the bad answer
    and the error) is checked again before it is sent."""
    problem = _over([p.url for p in prepared], rule.limits, text_bytes)
    if problem:
        limits = rule.limits
        raise VlmposeError(
            f"{model}: {what} not sent: {problem} {limits.provider} accepts ({limits.source}); "
            f"lower `views` or `size`, or set `max_images`"
        )


def _shrink_to_jpeg(
    images, sizes, urls: list[str], quality: list[int | None], q: int, limits: Limits, text_bytes: int
) -> None:
    """Re-encode as JPEG ``q``, in place: every image over the per-image limit, then the largest ones
    first until the request fits (an image already JPEG at ``q`` or lower is left alone)."""

    def shrink(i: int) -> None:
        now = quality[i]
        if now is None or now > q:
            urls[i], quality[i] = encode(images[i], sizes[i], "jpeg", q), q

    for i, url in enumerate(urls):
        if limits.max_image_bytes is not None and _data_len(url) > limits.max_image_bytes:
            shrink(i)
    for i in sorted(range(len(urls)), key=lambda k: -_data_len(urls[k])):
        if not _over(urls, limits, text_bytes):
            break
        shrink(i)


def _data_len(url: str) -> int:
    return len(url) - url.index(",") - 1


def _over(urls: list[str], limits: Limits, text_bytes: int) -> str:
    """What byte limit ``urls`` break ('' when none)."""
    if limits.max_image_bytes is not None:
        big = max((_data_len(u) for u in urls), default=0)
        if big > limits.max_image_bytes:
            return f"an image of {big / MB:.1f} MB is over the {limits.max_image_bytes / MB:g} MB per image"
    if limits.max_request_bytes is not None:
        total = sum(len(u) for u in urls) + text_bytes + TEXT_MARGIN_BYTES
        if total > limits.max_request_bytes:
            return f"{len(urls)} images need {total / MB:.1f} MB, over the {limits.max_request_bytes / MB:g} MB per request"
    return ""


def _refuse(model: str, limits: Limits, problem: str, policy: ImagePolicy) -> None:
    hint = (
        "lower `views` or `size`, or set `max_images`"
        if policy == "auto"
        else "use `image_policy` auto (scales and re-encodes to fit), or lower `views` or `size`"
    )
    smallest = f" even as JPEG quality {SMALLEST_JPEG_QUALITY}" if policy == "auto" else ""
    raise VlmposeError(f"{model}: not sent: {problem} {limits.provider} accepts{smallest} ({limits.source}); {hint}")
