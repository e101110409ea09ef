"""Boot-time rephrasing with a VLM (paper §3.3 and appendix "Boot-time Reasoning Implementation").

The VLM sees the first image o_0 and the user's instruction l' through an OpenAI-compatible chat-completions
endpoint (GPT-4o, a vLLM or Ollama server: only base_url / api key / model change), with the appendix's
system and user prompts sent verbatim. Its numbered list under "Reworded Instructions:" is parsed, deduped
and topped up from the offline rephraser when short. Results are cached on disk, keyed by instruction, image
hash, model, K and PROMPT_VERSION, so a robot that reboots into the same scene makes no VLM call; with no
endpoint configured, or when the call fails, the offline scene-grounded rephraser answers instead.
"""

from __future__ import annotations

import base64
import hashlib
import json
import logging
import os
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cover.atomic import write_text_atomic
from cover.rephrase.boot import OfflineRephrases, compose_set
from cover.rephrase.prompts import PROMPT_VERSION, SYSTEM_PROMPT, user_prompt

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class VLMConfig:
    """How to reach the rephrasing VLM. Secrets never live here: only the name of the env var holding the key."""

    base_url: str | None = (
        None  # OpenAI-compatible endpoint, e.g. http://127.0.0.1:8001/v1; None = api.openai.com
    )
    model: str = "gpt-4o"  # model name sent to the endpoint (part of the cache key)
    api_key_env: str = "OPENAI_API_KEY"  # environment variable holding the API key
    timeout_s: float = 60.0  # per-request timeout (the paper reports ~11 s for 8 rephrases with GPT-4o)
    max_retries: int = 2  # transport retries by the openai client (timeouts, 429, 5xx)
    reply_attempts: int = 2  # re-asks when a reply parses to zero rephrases
    temperature: float = 1.0  # sampling temperature: diversity across rephrases is the point
    max_tokens: int = 1500  # room for the description + lexical analysis the prompt asks for before the list
    cache_dir: str | None = "~/.cache/cover/rephrases"  # JSON cache directory; None disables caching
    enabled: bool = True  # False forces the offline rephraser (no network at all)

    @classmethod
    def offline(cls) -> VLMConfig:
        """Never call a VLM; always use the offline rephraser."""
        return cls(enabled=False)

    @classmethod
    def local(cls, base_url: str = "http://127.0.0.1:11434/v1", model: str = "qwen2.5vl:7b") -> VLMConfig:
        """A local OpenAI-compatible server (Ollama's default port); such servers ignore the key."""
        return cls(base_url=base_url, model=model, api_key_env="COVER_VLM_API_KEY", timeout_s=120.0)


# --------------------------------------------------------------------------------------------- image encoding


def png_bytes(image: np.ndarray) -> bytes:
    """Encode an (H, W, 3) uint8 image as PNG (filter type 0, zlib level 6) without an imaging dependency."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8, got shape {image.shape} dtype {image.dtype}")
    height, width = image.shape[:2]
    rows = np.concatenate(
        [np.zeros((height, 1), np.uint8), np.ascontiguousarray(image).reshape(height, -1)], 1
    )

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (
            struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
        )

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
        + chunk(b"IEND", b"")
    )


def png_data_url(image: np.ndarray) -> str:
    """The image as a base64 PNG data URL, the form chat-completions accepts in an image_url part."""
    return "data:image/png;base64," + base64.b64encode(png_bytes(image)).decode("ascii")


def image_hash(image: np.ndarray | None) -> str:
    """Content hash of an image (shape + pixels); 'none' without one."""
    if image is None:
        return "none"
    arr = np.ascontiguousarray(image)
    return hashlib.sha256(repr((arr.shape, arr.dtype.str)).encode() + arr.tobytes()).hexdigest()[:16]


# --------------------------------------------------------------------------------------------- reply parsing

_HEADING = re.compile(r"reworded\s+instructions\s*:?", re.IGNORECASE)
_ITEM = re.compile(r"^\s*(?:[-*]\s*)?\**\s*(\d{1,3})\s*[.):]\**\s+(.+?)\s*$")
_WRAP = " \t\"'`*,;“”‘’"  # typographic quotes are what VLMs emit


def parse_rephrases(reply: str) -> list[str]:
    """The numbered items after the LAST 'Reworded Instructions:' heading (or the last numbered block).

    The prompt asks for a description and lexical analysis first, which can hold numbered lines of their
    own; the list that matters is the one under the final heading. Markdown bold, quotes and trailing
    commas around items are stripped; placeholder lines ("<Alternative phrasing 1>", "...") are dropped.
    """
    headings = list(_HEADING.finditer(reply))
    body = reply[headings[-1].end() :] if headings else reply
    blocks: list[list[str]] = [[]]
    for line in body.splitlines():
        match = _ITEM.match(line)
        if match:
            text = match.group(2).strip(_WRAP)
            if text and not (text.startswith("<") and text.endswith(">")) and text != "...":
                blocks[-1].append(text)
        elif line.strip() and blocks[-1]:
            blocks.append([])  # a non-item line closes the current numbered block
    blocks = [b for b in blocks if b]
    if not blocks:
        return []
    # Under the heading the list is the first block; without a heading, the reply's last numbered block.
    return blocks[0] if headings else blocks[-1]


# --------------------------------------------------------------------------------------------- disk cache


def cache_key(instruction: str, image: np.ndarray | None, model: str, k: int) -> str:
    """Key of one boot: instruction, image content, model, K and the prompt version."""
    payload = json.dumps([instruction, image_hash(image), model, int(k), PROMPT_VERSION])
    return hashlib.sha256(payload.encode()).hexdigest()[:32]


def _write_json_atomic(path: Path, obj: Any) -> None:
    write_text_atomic(path, json.dumps(obj, indent=1, ensure_ascii=False))


# --------------------------------------------------------------------------------------------- the client


class VLMRephraser:
    """A `RephraseSource` asking a VLM for K-1 rephrases of l' grounded in o_0, with cache and fallback.

    `fallback` is any object with `candidates(instruction, n) -> list[str]` (default: `OfflineRephrases()`);
    `client` is an `openai.OpenAI`-like object (default: built from `config`), injectable for tests.
    """

    def __init__(
        self, config: VLMConfig = VLMConfig(), fallback: Any | None = None, client: Any | None = None
    ):
        self.config = config
        self._fallback = fallback
        self._client = client
        self.calls = 0  # chat-completion requests made (cache hits make none)

    # -- public -------------------------------------------------------------------------------------------

    def rephrase_set(self, instruction: str, k: int, image: np.ndarray | None = None) -> list[str]:
        """[l'] + up to k-1 distinct rephrases; from the cache when this (instruction, image, model, k) was seen."""
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        if k == 1:
            return [instruction]
        path = self._cache_path(instruction, image, k)
        if path is not None and path.exists():
            try:
                entry = json.loads(path.read_text(encoding="utf-8"))
                rephrases = [str(r) for r in entry["rephrases"]]
                if rephrases and rephrases[0] == instruction:
                    logger.info("rephrase cache hit %s (%d rephrases)", path.name, len(rephrases))
                    return rephrases[:k]
            except (OSError, ValueError, KeyError, TypeError) as err:
                logger.warning("ignoring unreadable rephrase cache entry %s: %s", path, err)

        source = "offline"
        vlm_items: list[str] = []
        if self._endpoint_configured():
            try:
                vlm_items = self._ask(instruction, k - 1, image)
                source = "vlm"
            except Exception as err:  # any transport/API failure: the robot must still boot
                logger.warning(
                    "VLM rephrasing failed (%s: %s); using the offline rephraser", type(err).__name__, err
                )
        else:
            logger.info("no VLM endpoint configured; using the offline rephraser")
        rephrases = compose_set(instruction, vlm_items, k)
        if len(rephrases) < k:
            if source == "vlm":
                logger.info(
                    "VLM gave %d usable rephrases, topping up to %d offline", len(rephrases) - 1, k - 1
                )
            rephrases = compose_set(instruction, rephrases[1:] + self._offline(instruction, 2 * k), k)
        # Only VLM answers are cached: an offline fallback should not hide a VLM that is reachable next boot.
        if path is not None and source == "vlm":
            _write_json_atomic(
                path,
                {
                    "instruction": instruction,
                    "model": self.config.model,
                    "k": k,
                    "prompt_version": PROMPT_VERSION,
                    "image_hash": image_hash(image),
                    "vlm_rephrases": len(compose_set(instruction, vlm_items, k)) - 1,
                    "rephrases": rephrases,
                },
            )
        return rephrases

    # -- internals ----------------------------------------------------------------------------------------

    def _cache_path(self, instruction: str, image: np.ndarray | None, k: int) -> Path | None:
        if self.config.cache_dir is None:
            return None
        return (
            Path(self.config.cache_dir).expanduser()
            / f"{cache_key(instruction, image, self.config.model, k)}.json"
        )

    def _endpoint_configured(self) -> bool:
        if not self.config.enabled:
            return False
        return (
            self._client is not None
            or self.config.base_url is not None
            or bool(os.environ.get(self.config.api_key_env))
        )

    def _offline(self, instruction: str, n: int) -> list[str]:
        if self._fallback is None:
            self._fallback = OfflineRephrases()
        return list(self._fallback.candidates(instruction, n))

    def _get_client(self) -> Any:
        if self._client is None:
            try:
                import openai
            except ImportError as err:
                raise ImportError(
                    "VLM rephrasing needs the openai package: pip install 'cover[vlm]'"
                ) from err
            self._client = openai.OpenAI(
                base_url=self.config.base_url,
                # Local servers ignore the key but the client insists on one.
                api_key=os.environ.get(self.config.api_key_env) or "not-needed",
                timeout=self.config.timeout_s,
                max_retries=self.config.max_retries,
            )
        return self._client

    def messages(self, instruction: str, n: int, image: np.ndarray | None) -> list[dict[str, Any]]:
        """The chat messages: the appendix's system prompt, then its user prompt with o_0 attached."""
        content: list[dict[str, Any]] = [{"type": "text", "text": user_prompt(instruction, n)}]
        if image is not None:
            content.append({"type": "image_url", "image_url": {"url": png_data_url(np.asarray(image))}})
        return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": content}]

    def _ask(self, instruction: str, n: int, image: np.ndarray | None) -> list[str]:
        client = self._get_client()
        messages = self.messages(instruction, n, image)
        items: list[str] = []
        for attempt in range(max(1, self.config.reply_attempts)):
            self.calls += 1
            response = client.chat.completions.create(
                model=self.config.model,
                messages=messages,
                temperature=self.config.temperature,
                max_tokens=self.config.max_tokens,
            )
            reply = (response.choices[0].message.content or "") if response.choices else ""
            items = parse_rephrases(reply)
            if items:
                break
            logger.warning("VLM reply %d had no numbered rephrases (%d chars)", attempt + 1, len(reply))
        return items
