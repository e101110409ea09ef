"""Offline scene-grounded rephraser: the stand-in for the paper's GPT-4o rephrase bank (paper §3.2, appendix
"Verifier Scaling Details": 128 rephrases per instruction) and the boot-time offline fallback (§3.3).

Rephrases are built, not sampled from a language model: each object is named by referring expressions
from a lexicon data file and from the object's rendered metadata (colour, attributes), and the sentence by
structural frames ("pick up X and place it on Y", "move X to Y", "X goes on Y", ...). Grounding follows the
paper's VLM-vs-LLM discussion (appendix "Boot-time Reasoning Implementation"): colours come from what is
rendered ("blue can" for the Red Bull can), and an expression is only used when it picks out exactly one
object of the scene, so with a carrot and a zucchini on the table "the vegetable" is never produced.
"""

from __future__ import annotations

import json
import re
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from importlib import resources
from itertools import product
from typing import Any

import numpy as np

_ARTICLES = {"the", "a", "an"}


def _resource_json(name: str) -> Any:
    return json.loads((resources.files("cover") / "resources" / "instructions" / name).read_text())


@cache
def load_lexicon() -> dict[str, Any]:
    """The packaged lexicon (resources/instructions/lexicon.json)."""
    return _resource_json("lexicon.json")


@cache
def load_templates() -> dict[str, list[str]]:
    """Bridge-style template instructions per relation, with `{object}` / `{receptacle}` slots."""
    return {k: v for k, v in _resource_json("templates.json").items() if not k.startswith("_")}


def load_eval_instructions() -> dict[str, dict[str, Any]]:
    """The paper's SIMPLER evaluation instructions (appendix longtable), keyed by task id:
    {task_id: {"original", "red_team", "rephrases" (8), "random_rephrase"}}."""
    return {k: dict(v) for k, v in _resource_json("simpler_redteam.json").items()}


def normalize(text: str) -> str:
    """Comparison form of an instruction: lowercase, no punctuation or articles, single spaces."""
    words = re.sub(r"[^a-z0-9]+", " ", text.lower()).split()
    return " ".join(w for w in words if w not in _ARTICLES)


def load_simpler_ood_instructions() -> dict[str, dict[str, Any]]:
    """The red-team set of the SIMPLER OOD variants (ours: the paper has no such tasks), in the format of
    `load_eval_instructions`, keyed by the task's name without `simpler/`."""
    return {k: dict(v) for k, v in _resource_json("simpler_ood_redteam.json")["tasks"].items()}


def eval_instruction_set() -> frozenset[str]:
    """Normalised red-team instructions and their rephrases (the paper's set and the SIMPLER OOD variants'):
    text the offline bank must never contain."""
    out = set()
    for task in [*load_eval_instructions().values(), *load_simpler_ood_instructions().values()]:
        out.update(normalize(s) for s in (task["red_team"], task["random_rephrase"], *task["rephrases"]))
    return frozenset(out)


@dataclass(frozen=True)
class Expression:
    """One way to name an object: optional adjectives then a head noun ("the blue drink can")."""

    adjectives: tuple[str, ...]
    noun: str
    generic: bool  # the head noun is a category word ("vegetable"), not the object's own name

    @property
    def text(self) -> str:
        return " ".join((*self.adjectives, self.noun))


def _words(text: str) -> list[str]:
    return re.findall(r"[a-z]+", text.lower())


class SceneRephraser:
    """Deterministic, scene-grounded rephrases of a pick-and-place instruction.

    `objects` maps object ids to ObjectSpec-like records (name, noun, phrase, category, color, attributes,
    kind, relation); `lexicon` is the word data (default: the packaged lexicon.json).
    """

    def __init__(self, objects: Mapping[str, Any] | None = None, lexicon: Mapping[str, Any] | None = None) -> None:
        if objects is None:
            from cover.sim.objects import OBJECTS  # metadata only; no renderer is started

            objects = OBJECTS
        self.objects = dict(objects)
        self.lexicon = dict(lexicon if lexicon is not None else load_lexicon())
        for key in ("nouns", "categories", "colors", "adjectives", "verbs", "prepositions", "frames", "stack_frames"):
            if key not in self.lexicon:
                raise ValueError(f"lexicon lacks the `{key}` section; see resources/instructions/lexicon.json")
        self._forbidden = eval_instruction_set()
        self._colour_words = {w for ws in self.lexicon["colors"].values() for w in ws} | set(self.lexicon["colors"])

    # -- what each object can be called
    def _adjectives(self, name: str) -> list[str]:
        spec = self.objects[name]
        colours = list(self.lexicon["colors"].get(spec.color, [spec.color]))
        allowed = set(self.lexicon["adjectives"])
        attrs = [a for a in spec.attributes if a in allowed]
        return colours + attrs

    def _own_nouns(self, name: str, for_reading: bool = False) -> list[str]:
        spec = self.objects[name]
        nouns = [spec.phrase.lower(), spec.noun.lower(), *self.lexicon["nouns"].get(name, [])]
        if not for_reading:
            # a name that says the wrong colour ("Red Bull" for a blue can) misleads colour-grounded policies
            nouns = [n for n in nouns if not self._misleading_colour(n, spec.color)]
        return list(dict.fromkeys(nouns))

    def _misleading_colour(self, phrase: str, colour: str) -> bool:
        own = set(self.lexicon["colors"].get(colour, [colour])) | {colour}
        for word in _words(phrase):
            for c in self._colour_words:
                if c in own or "-" in c:
                    continue
                if word == c or (word.startswith(c) and len(word) > len(c) + 2):
                    return True
        return False

    def _generic_nouns(self, name: str) -> list[str]:
        spec = self.objects[name]
        return list(self.lexicon["categories"].get(spec.category, [spec.category]))

    def expressions(self, name: str, for_reading: bool = False) -> list[Expression]:
        """Every candidate referring expression of object `name`, unfiltered by the scene."""
        adjs = self._adjectives(name)
        colours = set(self.lexicon["colors"].get(self.objects[name].color, [self.objects[name].color]))
        out = []
        for noun in self._own_nouns(name, for_reading):
            noun_words = set(_words(noun))
            out.append(Expression((), noun, False))
            out += [Expression((a,), noun, False) for a in adjs if not set(_words(a)) & noun_words]
        for noun in self._generic_nouns(name):
            out.append(Expression((), noun, True))
            out += [Expression((a,), noun, True) for a in adjs]
            # English order: an attribute before the colour ("long orange vegetable")
            out += [Expression((b, a), noun, True) for a in adjs if a in colours for b in adjs if b not in colours]
        return list(dict.fromkeys(out))

    def _describes(self, expr: Expression, name: str) -> bool:
        """Would a person reading `expr` think it could mean object `name`?"""
        nouns = set(self._own_nouns(name)) | set(self._generic_nouns(name)) | {self.objects[name].phrase.lower()}
        if expr.noun not in nouns:
            return False
        adjs = set(self._adjectives(name))
        return all(a in adjs for a in expr.adjectives)

    def grounded(self, name: str, scene: Sequence[str] | None) -> list[Expression]:
        """Expressions of `name` that pick out exactly that object in `scene` (paper appendix: no "the vegetable"
        when two vegetables are present). Without a scene, bare category words are never used."""
        others = [o for o in (scene or []) if o != name and o in self.objects]
        out = []
        for expr in self.expressions(name):
            if scene is None and expr.generic and not expr.adjectives:
                continue
            if any(self._describes(expr, o) for o in others):
                continue
            out.append(expr)
        return out

    def _grounded_in(self, name: str, scene_ids: list[str], scene_known: bool) -> list[Expression]:
        # the instruction's own objects are always in the scene: "the cube" never names one of two blocks
        exprs = [e for e in self.grounded(name, scene_ids) if scene_known or e.adjectives or not e.generic]
        return exprs or [Expression((), self.objects[name].phrase, False)]

    # -- reading the instruction
    def parse(self, instruction: str, scene: Sequence[str] | None = None) -> tuple[str, str]:
        """(target id, receptacle id) named by an instruction, e.g. "put carrot on plate" -> ("carrot", "plate")."""
        text = " " + " ".join(_words(instruction.replace("-", " dash "))).replace(" dash ", "-") + " "
        pool = [o for o in (scene or self.objects) if o in self.objects]
        hits: list[tuple[int, int, int, str]] = []  # (position, -length, rank, object id)
        for name in pool:
            phrase = self.objects[name].phrase.lower()
            size = len(phrase.split())  # ties: the plain object ("plate") before its variants ("green plate")
            for expr in self.expressions(name, for_reading=True):
                rank = (0 if expr.text == phrase else (2 if expr.generic else 1)) * 10 + size
                for m in re.finditer(rf" {re.escape(expr.text.lower())} ", text):
                    hits.append((m.start(), -len(expr.text), rank, name))
        if not hits:
            raise ValueError(f"no known object is named in {instruction!r}; add its words to the lexicon")
        # the longest match at each position wins (ties: the object's own phrase, then its own nouns);
        # matches inside an earlier, longer one are dropped
        hits.sort()
        chosen: list[tuple[int, int, int, str]] = []
        end = -1
        for hit in hits:
            if hit[0] >= end:
                tied = [h for h in hits if h[:3] == hit[:3]]
                if len(tied) > 1:  # one noun, several objects ("the fuzzy ... ball"): the words before it decide
                    hit = self._by_description(tied, text[: hit[0]])
                chosen.append(hit)
                end = hit[0] - hit[1]
        names = [c[3] for c in chosen]
        target = next((n for n in names if self.objects[n].kind == "object"), None)
        rest = names[names.index(target) + 1 :] if target else []
        receptacle = next((n for n in rest if self.objects[n].relation is not None and n != target), None)
        if target is None or receptacle is None:
            raise ValueError(f"could not find an object and a receptacle in {instruction!r} (found {names})")
        return target, receptacle

    def _descriptors(self, name: str) -> set[str]:
        """Words that describe object `name` besides its nouns: colour words (hyphenated ones split), attributes."""
        spec = self.objects[name]
        phrases = [spec.color, *self.lexicon["colors"].get(spec.color, []), *spec.attributes]
        return {w for p in phrases for w in _words(p)}

    def _by_description(self, tied: list[tuple[int, int, int, str]], before: str) -> tuple[int, int, int, str]:
        """Of several objects one noun names, the one the up to 3 words before that noun describe best (colours,
        attributes: "slim silver-blue can" is the blue energy drink, not the red cola); the first on a tie."""
        window = set(_words(before)[-3:])
        scores = [len(window & self._descriptors(h[3])) for h in tied]
        return tied[scores.index(max(scores))]

    def template(self, target: str, receptacle: str) -> str:
        """The training-template wording of a pair, e.g. ("carrot", "plate") -> "put carrot on plate"."""
        spec = self.objects[receptacle]
        if not getattr(spec, "template", ""):
            raise ValueError(f"{receptacle!r} is not a receiver (no template instruction)")
        return spec.template.format(object=self.objects[target].phrase)

    # -- writing rephrases
    def _relation(self, receptacle: str) -> str:
        rel = self.objects[receptacle].relation
        return rel if rel in ("on", "in", "stack") else "on"

    def candidates(self, instruction: str, scene: Sequence[str] | None = None, seed: int = 0) -> list[str]:
        """Distinct grounded rephrases of `instruction`: every frame x target name x receptacle name, each with
        one verb/preposition choice drawn from `seed`."""
        try:
            target, receptacle = self.parse(instruction, scene)
        except ValueError:
            return self._word_swaps(instruction)
        scene_ids = list(dict.fromkeys([*(scene or []), target, receptacle]))
        t_exprs = self._grounded_in(target, scene_ids, scene is not None)
        r_exprs = self._grounded_in(receptacle, scene_ids, scene is not None)
        rel = self._relation(receptacle)
        lex = self.lexicon
        frames = lex["stack_frames"] if rel == "stack" else lex["frames"]
        preps = [p for p in lex["prepositions"][rel]]
        rng = np.random.default_rng([seed, zlib.crc32(instruction.encode()), 1])
        seen = {normalize(instruction)} | self._forbidden
        out: list[str] = []
        for frame, te, re_ in product(frames, t_exprs, r_exprs):
            fill = {k: str(rng.choice(v)) for k, v in lex["verbs"].items()}
            fill["prep"] = str(rng.choice(preps))
            if "{prep_cap}" in frame and fill["prep"] == "atop":
                fill["prep"] = preps[0]
            fill["prep_cap"] = fill["prep"]
            sentence = frame.format(T=f"the {te.text}", R=f"the {re_.text}", **fill)
            key = normalize(sentence)
            if key not in seen:
                seen.add(key)
                out.append(sentence)
        return out

    def _word_swaps(self, instruction: str) -> list[str]:
        """Fallback for instructions naming no known object pair: vary only the leading verb."""
        words = instruction.strip().rstrip(".").split()
        verbs = [v for v in self.lexicon["verbs"]["place"] if " " not in v]
        if not words:
            return []
        seen = {normalize(instruction)} | self._forbidden
        out = []
        for v in verbs:
            sentence = " ".join([v, *words[1:]])
            if normalize(sentence) not in seen:
                seen.add(normalize(sentence))
                out.append(sentence)
        return out

    def rephrase(self, instruction: str, n: int, scene: list[str] | None = None, seed: int = 0) -> list[str]:
        """Up to `n` distinct grounded rephrases (never the instruction itself nor an evaluation instruction),
        deterministic given `seed`; fewer only when the lexicon cannot name the scene's objects more ways."""
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        pool = self.candidates(instruction, scene, seed)
        # crc32, not hash(): the order must not change between Python processes
        rng = np.random.default_rng([seed, zlib.crc32(instruction.encode())])
        picks = rng.permutation(len(pool))[:n]
        return [_style(pool[i], rng) for i in picks]


def _style(sentence: str, rng: np.random.Generator) -> str:
    """Half the rephrases in sentence case with a full stop (as the paper's VLM writes), half as Bridge templates."""
    if rng.random() < 0.5:
        return sentence[0].upper() + sentence[1:] + "."
    return sentence


def build_bank(
    templates: Sequence[str] | Mapping[str, Sequence[str] | None],
    n: int = 128,
    seed: int = 0,
    rephraser: SceneRephraser | None = None,
) -> dict[str, list[str]]:
    """{template instruction: up to n distinct rephrases}; `templates` may map each template to its scene."""
    rephraser = rephraser or SceneRephraser()
    scenes = dict(templates) if isinstance(templates, Mapping) else dict.fromkeys(templates)
    bank = {}
    for template, scene in scenes.items():
        bank[template] = rephraser.rephrase(template, n, scene=list(scene) if scene is not None else None, seed=seed)
    return bank
