"""The VLM prompts for boot-time rephrase generation, verbatim from the paper's appendix
"VLM Prompts for Rephrase Generation" (paper §3.3 "Boot-time rephrase generation and caching").

The text is kept byte-for-byte as printed, including the trailing spaces at the paper's line breaks
(written as \\x20 so they survive editors and linters). Any edit here must bump PROMPT_VERSION, which is
part of the rephrase cache key, so cached rephrases from an older prompt are never reused.
"""

from __future__ import annotations

# Bump on ANY change to the prompt text below or to how it is filled in (invalidates the boot cache).
PROMPT_VERSION = "cover-vla-appendix-v1"

SYSTEM_PROMPT = """\
You are a text-transformation assistant for robot manipulation tasks.

You will be given:
- A user-provided instruction describing a manipulation goal,\x20
  which may involve single or multi-step actions.

Your task is to:
1. Understand the meaning of the original instruction.
2. Reword the instruction into multiple alternatives that preserve
   the original intent, and are grammatically correct and easy to follow.
3. Try to generate easy and diverse rephrases.

Guidelines:
- Reworded instructions can be diverse in terms of words, but the\x20
  meaning should be the same.
- Ensure all reworded instructions are semantically equivalent\x20
  to the original.
- Use correct grammar and clear structure.
- Keep outputs concise, consistent, and logically sound."""

# `{instruction}` and `{batch_number}` are filled in by `user_prompt`; no other braces appear in the text.
USER_PROMPT_TEMPLATE = """\
Given the original instruction: "{instruction}", and the appended image,\x20
generate {batch_number} reworded instructions that convey the same objective.

Guidelines for rephrasing:
1. Use simple, clear words and actions (focus on verbs and nouns)
2. Remove adverbs whenever possible
3. Keep descriptions concise but complete
4. Infer and include object colors when they can be reasonably deduced\x20
   (e.g., apples are typically red, strawberries are red)
5. Use diverse vocabulary across rephrases (vary nouns, verbs, and adjectives)
6. Ensure each rephrase maintains the same core meaning and task objective
7. Try to generate as diverse as possible rephrases.
8. Consider the image when generating the rephrased instructions.

Examples:
Original: "put apple on the desk"
Reworded: "pick up the red apple and place it on the desk",
          "take the apple and put it on the desk",
          "place the red fruit on the desk"

Original: "put cooking pot in the green basket"
Reworded: "move the silver cooking pot to the green basket",
          "take the cooking pot and put it in the green basket",
          "put the utensil into the green basket"

Original: "put strawberry on top of the fridge"
Reworded: "put the red fruit on the fridge",
          "place the red berry on the top of the fridge",
          "set the red berry on the top of the refrigerator"

Original: "lift the water bottle and place it on the desk"
Reworded: "pick up the transparent bottle and place it on the wooden desk",
          "take the hydration bottle and put it on the desk",
          "place the water on the desk"

Guidelines for generation:
1. You need to consider both image and instruction when generating\x20
   the rephrased instructions.
2. You need to first generate a description of the image in your own words,\x20
   and then think about what the language instruction means in the\x20
   context of the image.

Format your response as:
<Description of the image>
<Meaning of the instruction in the context of the image>
Original: <Nouns> as many as possible potential replacements: <Nouns>
Original: <Verbs> as many as possible potential replacements: <Verbs>
Original: <Adjectives> as many as possible potential replacements: <Adjectives>
Original: <Adverbs>

Original Instruction:
{instruction}

Reworded Instructions:
1. <Alternative phrasing 1>
2. <Alternative phrasing 2>
...
{batch_number}. <Alternative phrasing {batch_number}>

Important: Ensure all rephrased instructions avoid adverbs, use\x20
diverse vocabulary, and maintain the same objective as the original."""


def user_prompt(instruction: str, batch_number: int) -> str:
    """The paper's user prompt for `instruction`, asking for `batch_number` reworded instructions."""
    if not instruction.strip():
        raise ValueError("instruction must be a non-empty string")
    if batch_number < 1:
        raise ValueError(f"batch_number must be >= 1, got {batch_number}")
    # str.replace, not str.format: the instruction itself may contain braces.
    return USER_PROMPT_TEMPLATE.replace("{batch_number}", str(batch_number)).replace(
        "{instruction}", instruction
    )
