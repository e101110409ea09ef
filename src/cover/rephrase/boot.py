"""Boot time (paper §3.3, Alg. 2 line 2): build the rephrase set {l'_1 = l', l'_2, ..., l'_K} once per episode
and cache the verifier's text features, so nothing language-side runs on the control loop's critical path.

A `RephraseSource` produces the set; three ship with the library: `FixedRephrases` (a given table, e.g. the
paper's 8 rephrases per task), `OfflineRephrases` (the scene-grounded offline rephraser) and
`cover.rephrase.vlm.VLMRephraser` (an OpenAI-compatible VLM with a disk cache and offline fallback).
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

logger = logging.getLogger(__name__)


@runtime_checkable
class RephraseSource(Protocol):
    """Anything that turns the user's instruction (and optionally the first image o_0) into a rephrase set."""

    def rephrase_set(self, instruction: str, k: int, image: np.ndarray | None = None) -> list[str]:
        """Up to k distinct strings, element 0 being `instruction` itself (paper §3.3: l'_1 = l')."""
        ...


_PUNCT = re.compile(r"[^\w\s]+")
_SPACE = re.compile(r"\s+")


def normalise(text: str) -> str:
    """Comparison key for rephrases: case-, punctuation- and whitespace-insensitive."""
    return _SPACE.sub(" ", _PUNCT.sub(" ", text.lower())).strip()


def compose_set(instruction: str, candidates: Sequence[str], k: int) -> list[str]:
    """[instruction] + distinct candidates (copies of the instruction and of each other dropped), cut at k."""
    if k < 1:
        raise ValueError(f"the rephrase set needs k >= 1, got {k}")
    if not instruction.strip():
        raise ValueError("the user's instruction must be a non-empty string")
    out, seen = [instruction], {normalise(instruction)}
    for cand in candidates:
        cand = cand.strip()
        key = normalise(cand)
        if key and key not in seen:
            seen.add(key)
            out.append(cand)
        if len(out) == k:
            break
    return out


class FixedRephrases:
    """A fixed table {instruction: [rephrase, ...]} or one list used for every instruction."""

    def __init__(self, table: Mapping[str, Sequence[str]] | Sequence[str]) -> None:
        self._table = table

    def rephrase_set(self, instruction: str, k: int, image: np.ndarray | None = None) -> list[str]:
        if isinstance(self._table, Mapping):
            if instruction not in self._table:
                known = ", ".join(repr(key) for key in list(self._table)[:5])
                raise KeyError(f"no fixed rephrases for {instruction!r}; the table holds {known} ...")
            candidates = self._table[instruction]
        else:
            candidates = self._table
        return compose_set(instruction, list(candidates), k)


class OfflineRephrases:
    """The offline scene-grounded rephraser (`cover.rephrase.bank.SceneRephraser` by default) as a source."""

    def __init__(
        self, rephraser: Any | None = None, scene: Sequence[str] | None = None, seed: int = 0
    ) -> None:
        if rephraser is None:
            from cover.rephrase.bank import SceneRephraser  # offline, no extra needed; imported on first use

            rephraser = SceneRephraser()
        self._rephraser = rephraser
        self._scene = list(scene) if scene is not None else None
        self._seed = seed

    def candidates(self, instruction: str, n: int) -> list[str]:
        """n offline rephrases of `instruction` (the instruction itself not included)."""
        return list(self._rephraser.rephrase(instruction, n, scene=self._scene, seed=self._seed))

    def rephrase_set(self, instruction: str, k: int, image: np.ndarray | None = None) -> list[str]:
        # Ask for a few extra: the offline rephraser may return near-duplicates that compose_set drops.
        return compose_set(instruction, self.candidates(instruction, 2 * k), k)


class TemplateRephrases:
    """The policy's own wording of what an instruction asks for: each reading of the instruction and of
    `inner`'s rephrases (`SceneRephraser.parse`: which object, which receiver) written as that pair's training
    template ("put tennis ball into yellow basket"), distinct readings in order of first appearance.

    The set is [instruction, template of the instruction's reading, templates of the other readings, ...] cut at
    k. Where the instruction itself cannot be read, its template slot holds the instruction again, so slot 1 is
    always "the instruction in the policy's words" (row `base+template` runs it alone)."""

    def __init__(self, inner: RephraseSource | None = None, rephraser: Any | None = None) -> None:
        if rephraser is None:
            from cover.rephrase.bank import SceneRephraser  # offline, no extra needed; imported on first use

            rephraser = SceneRephraser()
        self._inner = inner
        self._rephraser = rephraser

    def _reading(self, text: str) -> str | None:
        try:
            return str(self._rephraser.template(*self._rephraser.parse(text)))
        except ValueError:
            return None

    def rephrase_set(self, instruction: str, k: int, image: np.ndarray | None = None) -> list[str]:
        if k < 2:
            raise ValueError(f"a template set needs k >= 2 (the instruction and its template), got {k}")
        others = self._inner.rephrase_set(instruction, k, image)[1:] if self._inner is not None else []
        first = self._reading(instruction) or instruction
        readings = [r for r in (self._reading(o) for o in others) if r is not None]
        return [instruction, *compose_set(first, readings, k - 1)]


@dataclass(frozen=True)
class BootResult:
    """What boot time produced for one episode."""

    rephrases: list[str]  # l'_1 (the user's instruction) .. l'_K
    latency_s: float  # wall time of rephrase generation + text caching
    texts_cached: bool  # whether the verifier's text features were precomputed


def boot(
    instruction: str,
    source: RephraseSource,
    k: int,
    image: np.ndarray | None = None,
    verifier: Any | None = None,
) -> BootResult:
    """Generate the rephrase set from (o_0, l') and cache the verifier's text features (paper §3.3, Alg. 2 l.2)."""
    start = time.perf_counter()
    rephrases = source.rephrase_set(instruction, k, image)
    if not rephrases or rephrases[0] != instruction:
        raise ValueError(
            f"{type(source).__name__}.rephrase_set must return the user's instruction first, got {rephrases[:1]!r}"
        )
    if len(rephrases) < k:
        logger.warning(
            "boot: asked for %d rephrases of %r, got %d distinct ones", k, instruction, len(rephrases)
        )
    cached = False
    if verifier is not None and hasattr(verifier, "cache_texts"):
        verifier.cache_texts(list(rephrases))
        cached = True
    latency = time.perf_counter() - start
    logger.info(
        "boot: %d rephrases of %r in %.2f s (text cache: %s)", len(rephrases), instruction, latency, cached
    )
    return BootResult(rephrases=list(rephrases), latency_s=latency, texts_cached=cached)
