"""The real pretrained MiniLM text tower: shapes, masks, truncation, semantic sanity."""

from __future__ import annotations

import pytest
import torch

from cover.backbones.minilm import MINILM_DIM, MiniLMText


@pytest.fixture(scope="module")
def minilm() -> MiniLMText:
    return MiniLMText(max_tokens=16).eval()


def test_shapes_mask_and_truncation(minilm: MiniLMText) -> None:
    with torch.no_grad():
        tokens, mask = minilm.encode_texts(["put the carrot in the pot", "hi", "word " * 40])
    assert tokens.dtype == torch.float32 and mask.dtype == torch.bool
    assert tokens.shape[0] == 3 and tokens.shape[2] == MINILM_DIM == minilm.dim
    assert tokens.shape[1] == 16  # the long text is truncated to max_tokens
    assert mask[2].all() and mask[1].sum() == 3  # [CLS] hi [SEP]


def test_pretrained_weights_are_semantic(minilm: MiniLMText) -> None:
    def embed(texts: list[str]) -> torch.Tensor:
        with torch.no_grad():
            tok, mask = minilm.encode_texts(texts)
        pooled = (tok * mask[..., None]).sum(1) / mask.sum(1, keepdim=True)
        return torch.nn.functional.normalize(pooled, dim=-1)

    e = embed(["put the carrot in the pot", "place the carrot into the pot", "the stock market fell today"])
    # a random-init encoder would not separate a paraphrase from an unrelated sentence by this margin
    assert (e[0] @ e[1]) - (e[0] @ e[2]) > 0.3


def test_bad_path_and_inputs(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="config.json missing"):
        MiniLMText(str(tmp_path))


def test_rejects_non_list(minilm: MiniLMText) -> None:
    with pytest.raises(TypeError, match="list of strings"):
        minilm.encode_texts("a string")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="empty list"):
        minilm.encode_texts([])


def test_instances_hold_private_weights(minilm: MiniLMText) -> None:
    other = MiniLMText(max_tokens=16)
    with torch.no_grad():
        other.model.embeddings.word_embeddings.weight.add_(1.0)  # e.g. fine-tuning one copy
        a, _ = minilm.encode_texts(["pick it up"])
        b, _ = MiniLMText(max_tokens=16).eval().encode_texts(["pick it up"])
    torch.testing.assert_close(a, b)
