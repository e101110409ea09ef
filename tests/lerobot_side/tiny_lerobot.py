"""Tiny random-weight LeRobot SmolVLA and π0 checkpoints, built from configs with no hub access.

Runs inside the side venv that holds LeRobot (`make lerobot-policy-venv`), never in cover's own venv:
    python tests/lerobot_side/tiny_lerobot.py {smolvla,pi0} OUT_DIR

What stands in for the hub:
  * a byte-level BPE tokenizer trained here (the `tokenizers` library) on a small generated corpus of
    tabletop instructions, wrapped as a `PreTrainedTokenizerFast` and saved with `save_pretrained`; byte-level
    means every string encodes without an unknown token, so rephrases the corpus never saw still round-trip;
  * for SmolVLA, a folder with a tiny SmolVLM config plus a `SmolVLMProcessor` (that tokenizer + image and
    video processors): SmolVLA's `vlm_model_name` points at it and, with `load_vlm_weights=False`, LeRobot
    builds the VLM from `AutoConfig` / `AutoProcessor` of that folder with random weights;
  * for π0, the same kind of tokenizer (PaliGemma's special tokens) in place of `google/paligemma-3b-pt-224`.
The policy is written with `save_pretrained` and its pre/post-processors (normalisation statistics included)
next to it, so `LeRobotChunkPolicy.from_pretrained` loads the folder the way it loads a downloaded checkpoint.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
from pathlib import Path

import torch

ACTION_DIM = 7  # Bridge: Δxyz, Δrpy, gripper (cover's simulator)
STATE_DIM = 7
IMAGE_SIZE = 64  # side of the square camera image the tiny models read
CAMERA = "image"  # batch key observation.images.image
CHUNK = 8  # model chunk_size (LeRobot's default is 50)
NUM_STEPS = 3  # flow-matching Euler steps (LeRobot's default is 10)

OBJECTS = [
    "carrot",
    "eggplant",
    "spoon",
    "green block",
    "yellow block",
    "coke can",
    "tennis ball",
    "zucchini",
]
RECEIVERS = ["plate", "basket", "towel", "yellow block", "table"]
VERBS = ["put", "place", "move", "set", "drop", "stack", "lay", "transfer"]
PREPOSITIONS = ["on", "onto", "in", "into", "on top of", "over"]

SMOLVLM_SPECIAL = {  # the names SmolVLM's processor and SmolVLA read from the tokenizer
    "fake_image_token": "<fake_token_around_image>",
    "global_image_token": "<global-img>",
    "image_token": "<image>",
    "end_of_utterance_token": "<end_of_utterance>",
}


def corpus() -> list[str]:
    """Generated tabletop instructions: the small vocabulary the tokenizers are trained on."""
    lines = []
    for verb, obj, prep, rec in itertools.product(VERBS, OBJECTS, PREPOSITIONS, RECEIVERS):
        if obj != rec:
            lines.append(f"{verb} the {obj} {prep} the {rec}\n")
    return lines


def write_tokenizer(out: Path, kind: str, vocab_size: int = 400):
    """Train a byte-level BPE on `corpus()` and save it as a `PreTrainedTokenizerFast` under `out`."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    if kind == "smolvla":
        special = {"bos_token": "<|im_start|>", "eos_token": "<end_of_utterance>", "pad_token": "<|im_end|>"}
        extra = dict(SMOLVLM_SPECIAL)
    else:  # PaliGemma's names
        special = {"bos_token": "<bos>", "eos_token": "<eos>", "pad_token": "<pad>"}
        extra = {}
    names = list(dict.fromkeys([*special.values(), *extra.values(), "<unk>"]))
    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, special_tokens=names, initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    bpe.train_from_iterator(corpus(), trainer=trainer)
    tok = PreTrainedTokenizerFast(
        tokenizer_object=bpe, unk_token="<unk>", extra_special_tokens=extra, **special
    )
    if kind == "pi0":
        tok.add_bos_token = True  # PaliGemma prepends <bos>
    tok.save_pretrained(out)
    return tok


def _features(policy_config) -> None:
    from lerobot.configs.types import FeatureType, PolicyFeature

    policy_config.input_features = {
        f"observation.images.{CAMERA}": PolicyFeature(
            type=FeatureType.VISUAL, shape=(3, IMAGE_SIZE, IMAGE_SIZE)
        ),
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,)),
    }
    policy_config.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}


def dataset_stats() -> dict[str, dict[str, torch.Tensor]]:
    """Normalisation statistics in cover's simulator units (actions are small per-step deltas)."""
    action_std = torch.tensor([0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.3])
    return {
        "observation.state": {"mean": torch.zeros(STATE_DIM), "std": torch.ones(STATE_DIM)},
        "action": {"mean": torch.zeros(ACTION_DIM), "std": action_std},
    }


def write_smolvlm(out: Path) -> None:
    """A tiny SmolVLM (2 text layers, 2 vision layers) config and its processor, saved under `out`."""
    from transformers import SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor, SmolVLMVideoProcessor

    tok = write_tokenizer(out, "smolvla")
    text = {
        "model_type": "llama",
        "vocab_size": len(tok),
        "hidden_size": 64,
        "intermediate_size": 128,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "head_dim": 16,
        "max_position_embeddings": 512,
        "pad_token_id": tok.pad_token_id,
    }
    vision = {
        "hidden_size": 32,
        "intermediate_size": 64,
        "num_hidden_layers": 2,
        "num_attention_heads": 2,
        "image_size": IMAGE_SIZE,
        "patch_size": 16,
    }
    image_token_id = tok.convert_tokens_to_ids(SMOLVLM_SPECIAL["image_token"])
    SmolVLMConfig(
        text_config=text,
        vision_config=vision,
        scale_factor=2,
        image_token_id=image_token_id,
        pad_token_id=tok.pad_token_id,
    ).save_pretrained(out)
    image_processor = SmolVLMImageProcessor(
        do_resize=True,
        size={"longest_edge": IMAGE_SIZE},
        max_image_size={"longest_edge": IMAGE_SIZE},
        do_image_splitting=False,
    )
    SmolVLMProcessor(
        image_processor=image_processor,
        tokenizer=tok,
        video_processor=SmolVLMVideoProcessor(),
        image_seq_len=(IMAGE_SIZE // 16 // 2) ** 2,
    ).save_pretrained(out)


def build_smolvla(out: Path):
    """Random-weight SmolVLA over the tiny SmolVLM in out/vlm; policy + processors saved in out/policy."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    vlm = out / "vlm"
    write_smolvlm(vlm)
    cfg = SmolVLAConfig(
        vlm_model_name=str(vlm),
        load_vlm_weights=False,
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        num_steps=NUM_STEPS,
        num_vlm_layers=2,
        resize_imgs_with_padding=(IMAGE_SIZE, IMAGE_SIZE),
        tokenizer_max_length=32,
        device="cpu",
        push_to_hub=False,
    )
    _features(cfg)
    return _save(SmolVLAPolicy(cfg), out / "policy", make_pre_post_processors)


# π0's sizes are constants in LeRobot's code, not config fields: Gemma variants "gemma_300m" / "gemma_2b"
# (`get_gemma_config`), a 257,152-token vocabulary, a SigLIP so400m vision tower and a 2,048-wide image
# projection (`PaliGemmaWithExpertModel.__init__`). Built as written, the smallest π0 has over a billion
# parameters. `tiny_pi0_sizes` swaps those numbers for tiny ones at the two seams where they are read (the
# variant table, and the final HF configs handed to the two model classes); every line of LeRobot's π0
# modelling code then runs as shipped, only on small tensors. 8 heads and 1 KV head stay as in both real
# variants, because the joint attention hard-codes 8 heads.
TINY_VOCAB = 512  # > the trained tokenizer's size
# π0's own pairing: a gemma_2b VLM and a gemma_300m action expert, here (width, depth, mlp, heads, kv, head_dim)
TINY_GEMMA = {"gemma_2b": (64, 2, 128, 8, 1, 8), "gemma_300m": (32, 2, 64, 8, 1, 8)}


@contextlib.contextmanager
def tiny_pi0_sizes():
    """While active, LeRobot's π0 builds (and loads) at TINY_* sizes; restores LeRobot's constants on exit."""
    from lerobot.policies.pi0 import modeling_pi0 as m

    real = (m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM)
    real_variant, real_vlm, real_expert = real

    def variant(name: str):
        real_variant(name)  # still rejects unknown names
        return m.GemmaConfig(*TINY_GEMMA[name])

    def vlm(config):
        config.text_config.vocab_size = TINY_VOCAB
        config._vocab_size = TINY_VOCAB  # noqa: SLF001
        config.image_token_index = TINY_VOCAB - 1
        vis = config.vision_config
        vis.hidden_size, vis.num_hidden_layers, vis.num_attention_heads, vis.intermediate_size = 32, 2, 2, 64
        vis.patch_size = 16
        vis.projection_dim = config.text_config.hidden_size  # image tokens join the text stream
        return real_vlm(config=config)

    def expert(config):
        config.vocab_size = TINY_VOCAB
        return real_expert(config=config)

    m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM = (
        variant,
        vlm,
        expert,
    )
    try:
        yield
    finally:
        m.get_gemma_config, m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM = real


def build_pi0(out: Path):
    """Random-weight π0 at tiny sizes, with a local stand-in for PaliGemma's tokenizer."""
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    tokenizer = out / "tokenizer"
    write_tokenizer(tokenizer, "pi0")
    cfg = PI0Config(
        paligemma_variant="gemma_2b",
        action_expert_variant="gemma_300m",
        chunk_size=CHUNK,
        n_action_steps=CHUNK,
        num_inference_steps=NUM_STEPS,
        image_resolution=(IMAGE_SIZE, IMAGE_SIZE),
        tokenizer_max_length=32,
        text_tokenizer_name=str(tokenizer),
        device="cpu",
        push_to_hub=False,
    )
    _features(cfg)
    with tiny_pi0_sizes():
        policy = PI0Policy(cfg)
    return _save(policy, out / "policy", make_pre_post_processors)


def _save(policy, folder: Path, make_processors):
    pre, post = make_processors(policy.config, dataset_stats=dataset_stats())
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    return folder


BUILDERS = {"smolvla": build_smolvla, "pi0": build_pi0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("kind", choices=sorted(BUILDERS))
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    torch.manual_seed(0)
    folder = BUILDERS[args.kind](args.out)
    print(json.dumps({"policy": str(folder)}))


if __name__ == "__main__":
    main()
