"""Verifier training step: the head's own attention (`cover.verifier.Attention` / `Encoder`, batch first over
`scaled_dot_product_attention`) against torch's `nn.MultiheadAttention` / `nn.TransformerEncoder` holding the
same weights.

Builds the demo's head (preset `small`: width 128, one fusion block, two action layers, 4 heads; the full demo's
shapes: 64 patch tokens of 128 channels, 32 MiniLM text tokens of 384, 6 history + 4 chunk steps of 7-D actions),
copies it into a twin whose attention modules are torch's (the state dict loads unchanged: same names and layout),
and times one optimizer step of each (context and action embeddings, bidirectional InfoNCE, backward, AdamW) on
cached-feature-shaped random inputs, alternating the two so machine load hits both alike. Prints the median step
time of each, their ratio, and the largest difference of the two heads' embeddings (the twins compute the same
function).

With `--grounding` it times instead the same head with and without the grounding loss
(`cover.training.grounding`: the first fusion layer's attention against the named objects' patches, random
scene labels here), alternating the two, and prints the ratio: what the loss adds to a training step.

    .venv/bin/python benchmarks/verifier_step.py [--batch 1024] [--steps 20] [--threads 2] [--grounding]
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch
from torch import nn


class TorchAttention(nn.MultiheadAttention):
    """nn.MultiheadAttention called the way `cover.verifier.Attention` is."""

    def forward(self, queries, keys, key_pad=None):  # type: ignore[override]
        return super().forward(queries, keys, keys, key_padding_mask=key_pad, need_weights=False)[0]


class TorchEncoder(nn.TransformerEncoder):
    """nn.TransformerEncoder called the way `cover.verifier.Encoder` is (`keep`: every position is computed; only
    the CLS output is read)."""

    def forward(self, src, src_key_padding_mask=None, keep=None):  # type: ignore[override]
        del keep
        return super().forward(src, src_key_padding_mask=src_key_padding_mask)


def torch_twin(head):
    """A copy of `head` whose attention is torch's modules, loaded with the same weights."""
    twin = copy.deepcopy(head)
    cfg = head.config
    for block in twin.fusion:
        block.attn = TorchAttention(cfg.width, cfg.fusion_heads, dropout=cfg.dropout, batch_first=True)
    layer = nn.TransformerEncoderLayer(
        cfg.width, cfg.action_heads, 4 * cfg.width, cfg.dropout, activation="gelu", batch_first=True,
        norm_first=True,
    )  # fmt: skip
    twin.action_encoder = TorchEncoder(
        layer, cfg.action_layers, norm=nn.LayerNorm(cfg.width), enable_nested_tensor=False
    )
    twin.load_state_dict(head.state_dict())  # strict: the same names and shapes
    return twin


def inputs(batch: int, spec, patches: int, image_dim: int, tokens: int, text_dim: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    text_mask = torch.zeros(batch, tokens, dtype=torch.bool)
    lengths = torch.randint(8, tokens + 1, (batch,), generator=g)
    for i, n in enumerate(lengths.tolist()):
        text_mask[i, :n] = True
    return dict(
        image_tokens=torch.randn(batch, patches, image_dim, generator=g),
        image_mask=torch.ones(batch, patches, dtype=torch.bool),
        text_tokens=torch.randn(batch, tokens, text_dim, generator=g),
        text_mask=text_mask,
        histories=torch.randn(batch, spec.history, spec.dim, generator=g),
        chunks=torch.randn(batch, spec.chunk, spec.dim, generator=g),
        history_mask=torch.rand(batch, spec.history, generator=g) > 0.2,  # episode starts pad their history
    )


def embed(head, x):
    context = head.fuse(x["image_tokens"], x["image_mask"], x["text_tokens"], x["text_mask"])
    actions = head.encode_actions(x["histories"], x["chunks"], x["history_mask"])
    return context, actions


def step(head, optimizer, x, ground=None) -> float:
    """One optimizer step; `ground` = (scene labels (B, O, 6), named rows (B, 2)) adds the grounding loss."""
    from cover.loss import info_nce
    from cover.training.grounding import grounding_loss, grounding_targets, patch_grid

    start = time.perf_counter()
    if ground is None:
        context, actions = embed(head, x)
    else:
        context, attention = head.fuse_attending(x["image_tokens"], x["image_mask"], x["text_tokens"], x["text_mask"])
        actions = head.encode_actions(x["histories"], x["chunks"], x["history_mask"])
    loss = info_nce(context, actions, head.logit_scale())
    if ground is not None:
        target, valid = grounding_targets(ground[0], ground[1], patch_grid(attention.shape[1]), 0.6)
        loss = loss + grounding_loss(attention, target, valid).mean()
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return time.perf_counter() - start


def median_steps(heads: dict, x, steps: int, grounds: dict) -> dict[str, float]:
    """Median seconds of an optimizer step per head over `steps` timed steps (after 2 warm-up ones), the heads
    alternated so load changes hit all alike; `grounds[name]` adds the grounding loss to that head's steps."""
    optimizers = {name: torch.optim.AdamW(h.parameters(), lr=1e-4) for name, h in heads.items()}
    times: dict[str, list[float]] = {name: [] for name in heads}
    for i in range(steps + 2):
        for name, head in heads.items():
            seconds = step(head, optimizers[name], x, grounds.get(name))
            if i >= 2:
                times[name].append(seconds)
    return {name: statistics.median(t) for name, t in times.items()}


def main() -> None:
    from cover.types import ActionSpec
    from cover.verifier import VerifierConfig, VerifierHead

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=20, help="timed steps per head (after 2 warm-up steps)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--grounding", action="store_true", help="time the step with and without the grounding loss")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    spec = ActionSpec(dim=7, history=6, chunk=4)
    config = VerifierConfig.preset("small", actions=spec)
    patches, image_dim, tokens, text_dim = 64, 128, 32, 384
    torch.manual_seed(0)
    ours = VerifierHead(config, image_dim=image_dim, text_dim=text_dim).train()
    theirs = torch_twin(ours).train()
    x = inputs(args.batch, spec, patches, image_dim, tokens, text_dim)
    if args.grounding:
        grounding(ours, x, args)
        return
    with torch.no_grad():
        diff = max((a - b).abs().max().item() for a, b in zip(embed(ours, x), embed(theirs, x)))
    heads = {"cover Attention / Encoder": ours, "torch MultiheadAttention / TransformerEncoder": theirs}
    medians = median_steps(heads, x, args.steps, {})
    print(f"head 'small', batch {args.batch}, {patches} patches, {tokens} text tokens, {spec.history}+{spec.chunk} "
          f"action steps, {args.threads} thread(s), {args.steps} timed steps each")  # fmt: skip
    print(f"largest embedding difference between the twins before training: {diff:.2e}")
    for name, m in medians.items():
        print(f"{name:48s} median step {m * 1e3:8.1f} ms  ({args.batch / m:,.0f} pairs/s)")
    ours_s, theirs_s = medians.values()
    print(f"speed-up of cover's attention over torch's: {theirs_s / ours_s:.2f}x")


def grounding(head, x, args) -> None:
    """Median step time of `head` with and without the grounding loss, alternated."""
    g = torch.Generator().manual_seed(1)
    objects = torch.zeros(args.batch, 23, 6)
    objects[..., 0] = 1.0
    objects[..., 1:3] = torch.rand(args.batch, 23, 2, generator=g) * 2 - 1
    named = torch.randint(0, 22, (args.batch, 2), generator=g)
    heads = {"InfoNCE": head, "InfoNCE + grounding": copy.deepcopy(head)}
    medians = median_steps(heads, x, args.steps, {"InfoNCE + grounding": (objects, named)})
    print(f"head 'small', batch {args.batch}, {args.threads} thread(s), {args.steps} timed steps each")
    for name, m in medians.items():
        print(f"{name:24s} median step {m * 1e3:8.1f} ms")
    plain, grounded = medians.values()
    print(f"the grounding loss costs {grounded / plain:.2f}x a plain step")


if __name__ == "__main__":
    main()
