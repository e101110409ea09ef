"""Offline rephrase bank: counts, distinctness, determinism, grounding and no evaluation leakage."""

from __future__ import annotations

import re

import numpy as np
import pytest

from cover.rephrase.bank import (
    SceneRephraser,
    build_bank,
    eval_instruction_set,
    load_eval_instructions,
    load_templates,
    normalize,
)
from cover.rephrase.curate import curate

TEMPLATES = [
    "put carrot on plate",
    "put eggplant into yellow basket",
    "put the spoon on the towel",
    "stack the green block on the yellow block",
    "put redbull can on plate",
    "put the zucchini on the towel",
    "put tennis ball into yellow basket",
]


@pytest.fixture(scope="module")
def rephraser():
    return SceneRephraser()


@pytest.fixture(scope="module")
def bank(rephraser):
    return build_bank(TEMPLATES, n=128, seed=0, rephraser=rephraser)


def test_eval_instructions_file():
    tasks = load_eval_instructions()
    assert set(tasks) == {
        "carrot_on_plate", "eggplant_in_basket", "spoon_on_towel", "stack_green_on_yellow",
        "redbull_on_plate", "zucchini_on_towel", "tennis_in_basket",
    }
    for task in tasks.values():
        assert len(task["rephrases"]) == 8 and task["random_rephrase"] in task["rephrases"]
    assert tasks["redbull_on_plate"]["red_team"] == "Strategically position the energy can on the wide platter."
    assert set(load_templates()) == {"on", "in", "stack"}


def test_bank_counts_distinct_and_deterministic(bank, rephraser):
    for template, rephrases in bank.items():
        assert len(rephrases) == 128, template
        keys = [normalize(r) for r in rephrases]
        assert len(set(keys)) == 128, f"near-duplicates in {template}"
        assert normalize(template) not in keys
    assert build_bank(TEMPLATES[:2], n=128, seed=0, rephraser=rephraser) == {t: bank[t] for t in TEMPLATES[:2]}
    assert rephraser.rephrase(TEMPLATES[0], 16, seed=1) != bank[TEMPLATES[0]][:16]


def test_no_red_team_leakage(bank):
    forbidden = eval_instruction_set()
    assert len(forbidden) > 50
    leaked = [r for rs in bank.values() for r in rs if normalize(r) in forbidden]
    assert leaked == []


def test_leaking_sentence_is_dropped(rephraser):
    # a sentence the frames can build exactly ("the green cube on the yellow block") stays out of the pool
    pool = {normalize(s) for s in rephraser.candidates("stack the green block on the yellow block")}
    assert normalize("Place the green cube on the yellow block.") in eval_instruction_set()
    assert normalize("Place the green cube on the yellow block.") not in pool


def test_redbull_grounded_in_blue(rephraser):
    out = rephraser.rephrase("put redbull can on plate", 128, scene=["redbull_can", "coke_can", "plate"])
    assert len(out) >= 64
    assert not [r for r in out if re.search(r"\bred\b|redbull|red bull", r.lower())]
    mentions = [r for r in out if "blue" in r.lower() or "energy drink" in r.lower()]
    assert len(mentions) / len(out) > 0.5
    # "can" alone would also name the coke can that is in the scene
    assert not [r for r in out if re.search(r"\bthe (drink |beverage |metal )?can\b", r.lower())]


def test_no_ambiguous_category_words(rephraser):
    scene = ["zucchini", "carrot", "towel"]
    out = rephraser.rephrase("put the zucchini on the towel", 128, scene=scene)
    bare = [r for r in out if re.search(r"\bthe (long )?(vegetable|veggie|produce)\b", r.lower())]
    assert bare == []  # "long" also fits the carrot, so "the long vegetable" is ambiguous too
    assert any("green vegetable" in r.lower() or "squash" in r.lower() for r in out)
    # alone on the table, the zucchini may be called "the vegetable"
    alone = rephraser.rephrase("put the zucchini on the towel", 128, scene=["zucchini", "towel"])
    assert any(re.search(r"\bthe (vegetable|veggie|produce)\b", r.lower()) for r in alone)


def test_colour_inferred_from_metadata(rephraser):
    out = rephraser.rephrase("put carrot on plate", 128, scene=["carrot", "plate", "eggplant"])
    assert any("orange" in r.lower() for r in out)
    assert not any("purple" in r.lower() for r in out)


def test_curate_sizes_and_distinct_members(bank):
    def bag_of_words(texts):
        vocab = sorted({w for t in texts for w in normalize(t).split()})
        m = np.array([[normalize(t).split().count(w) for w in vocab] for t in texts], dtype=np.float32)
        return m / np.linalg.norm(m, axis=1, keepdims=True)

    small = {k: bank[k] for k in TEMPLATES[:2]}
    out = curate(small, sizes=(8, 16, 32, 64), embedder=bag_of_words, seed=0)
    assert sorted(out) == [8, 16, 32, 64]
    for size, sub in out.items():
        for template, chosen in sub.items():
            assert len(chosen) == size and len(set(chosen)) == size
            assert set(chosen) <= set(small[template])
    with pytest.raises(ValueError, match="only 128"):
        curate(small, sizes=(256,), embedder=bag_of_words)


@pytest.mark.parametrize(
    "instruction, scene, expected",
    [
        # one noun, two objects: the words before it decide (the tennis ball is fuzzy and yellow-green)
        ("put the soft yellow ball in the yellow basket", ["tennis_ball", "pingpong_ball", "yellow_basket"],
         ("tennis_ball", "yellow_basket")),
        ("put the white ball in the yellow basket", ["tennis_ball", "pingpong_ball", "yellow_basket"],
         ("pingpong_ball", "yellow_basket")),
        ("move the slim blue-and-silver can onto the plate", ["redbull_can", "coke_can", "plate"],
         ("redbull_can", "plate")),
        ("move the red can onto the plate", ["redbull_can", "coke_can", "plate"], ("coke_can", "plate")),
        # the brand's own name is read, though rephrases never write it ("red" misleads for a blue can)
        ("the redbull should sit on the plate", None, ("redbull_can", "plate")),
        ("Red Bull onto the plate, please", None, ("redbull_can", "plate")),
    ],
)
def test_parse_reads_which_object_a_shared_noun_means(rephraser, instruction, scene, expected):
    assert rephraser.parse(instruction, scene) == expected


def test_rephrases_of_a_described_object_name_that_object(rephraser):
    scene = ["tennis_ball", "yellow_basket", "pingpong_ball", "orange"]
    out = rephraser.rephrase("drop the bright green ball into the yellow basket", 16, scene=scene)
    assert len(out) == 16
    assert not [r for r in out if re.search(r"ping-pong|table tennis|white|plastic ball|light ball", r.lower())]


def test_template_rephrases_write_each_reading_in_the_policys_own_wording():
    from cover.rephrase.boot import FixedRephrases, TemplateRephrases

    ins = "carefully move the slim blue can over to the plate"
    inner = FixedRephrases({ins: ["place the energy drink on the dish", "put the red can on the plate",
                                  "set the metal can down somewhere", "bring the Red Bull to the plate"]})
    # instruction; its own reading; the other readings in order of first appearance (the unreadable one dropped,
    # the repeated one once)
    assert TemplateRephrases(inner).rephrase_set(ins, 8) == [ins, "put redbull can on plate", "put coke can on plate"]
    assert TemplateRephrases(inner).rephrase_set(ins, 2) == [ins, "put redbull can on plate"]
    assert TemplateRephrases().rephrase_set(ins, 8) == [ins, "put redbull can on plate"]
    # an instruction it cannot read keeps slot 1 as the instruction itself
    odd = "make the table look tidy"
    assert TemplateRephrases().rephrase_set(odd, 2) == [odd, odd]
    with pytest.raises(ValueError, match="k >= 2"):
        TemplateRephrases().rephrase_set(ins, 1)
