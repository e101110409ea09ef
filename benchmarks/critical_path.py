"""Critical-path cost of one chunk decision (paper §4.5, Table "latency"): with the context embedding already
computed (it runs while the policy samples), only `encode_actions` + `score` for N candidates remain.
Compared against a full verifier forward for the same N candidates, each one a window pushed through the
image and text towers, the fusion and the action encoder.

Backbones: (a) the default minilm_convnet; (b) a SigLIP2-B-sized random-weight SigLIP tower
(google/siglip2-base-patch16-224 dimensions: 768 wide, 12 layers, 12 heads, MLP 3072, 224 px / patch 16 for the
image tower and the same for the text tower) built from a config and loaded through `build_backbone` from a
local folder. No download; the tokenizer is MiniLM's (vocab 30522 instead of Gemma's 256k, which only changes
the size of the embedding table, not the compute per token).

    .venv/bin/python benchmarks/critical_path.py [--device cuda] [--candidates 40] [--rounds 5] [--threads 1]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import torch

from cover.backbones import Backbone, BackboneConfig, build_backbone
from cover.backbones.minilm import default_minilm_path
from cover.types import ActionSpec
from cover.verifier import Verifier, VerifierConfig, cosine_scores

INSTRUCTION = "put the eggplant into the yellow basket on the left"


def siglip2_b16_folder(root: Path) -> Path:
    """Write a random-weight SigLIP2-B/16-224-sized dual encoder + processor to `root` (user-loadable folder)."""
    from transformers import AutoTokenizer, SiglipConfig, SiglipImageProcessor, SiglipModel, SiglipProcessor

    tokenizer = AutoTokenizer.from_pretrained(default_minilm_path())
    tower = dict(hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12)
    cfg = SiglipConfig(
        text_config={**tower, "vocab_size": tokenizer.vocab_size, "max_position_embeddings": 64},
        vision_config={**tower, "image_size": 224, "patch_size": 16},
    )
    torch.manual_seed(0)
    SiglipModel(cfg).save_pretrained(root)
    SiglipProcessor(
        image_processor=SiglipImageProcessor(size={"height": 224, "width": 224}), tokenizer=tokenizer
    ).save_pretrained(root)
    return root


def timed_ms(fn: Callable[[], object], device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t0) * 1e3


def bench(
    name: str, config: VerifierConfig, backbone: Backbone, args: argparse.Namespace
) -> dict[str, float]:
    device = torch.device(args.device)
    v = Verifier(config, backbone=backbone).to(device).eval()
    spec, n = config.actions, args.candidates
    g = torch.Generator().manual_seed(0)
    image = torch.randint(0, 256, (1, 256, 256, 3), dtype=torch.uint8, generator=g)
    images = image.expand(n, -1, -1, -1).contiguous()
    hist = torch.randn(n, spec.history, spec.dim, generator=g).to(device)
    chunks = torch.randn(n, spec.chunk, spec.dim, generator=g).to(device)
    hmask = torch.ones(n, spec.history, dtype=torch.bool, device=device)
    texts = [INSTRUCTION] * n

    with torch.inference_mode():
        v.cache_texts([INSTRUCTION])  # boot time
        context = v.encode_context(image, [INSTRUCTION])  # (1, D), computed while the policy samples

        def critical() -> torch.Tensor:  # what the robot waits for after the policy returns N chunks
            a = v.encode_actions(hist, chunks, hmask)
            return v.score(context, a[None])  # (1, N)

        def full() -> torch.Tensor:  # no decoupling: N windows through towers + fusion + action encoder
            it, im = v.backbone.encode_images(images)
            tt, tm = v.backbone.encode_texts(texts)
            f = v.head.fuse(it, im, tt, tm)
            a = v.head.encode_actions(hist, chunks, hmask)
            return cosine_scores(f, a[:, None, :])  # (N, 1): each window scored on its own

        def context_once() -> torch.Tensor:  # one image + the cached instruction: the off-critical-path part
            return v.encode_context(image, [INSTRUCTION])

        for fn in (critical, full, context_once):  # warm-up
            fn()
        # interleaved rounds, so a change in machine load hits all three measurements alike
        crit_t, full_t, ctx_t = [], [], []
        for _ in range(args.rounds):
            crit_t.append(statistics.median(timed_ms(critical, device) for _ in range(args.inner)))
            full_t.append(timed_ms(full, device))
            ctx_t.append(timed_ms(context_once, device))
        crit, full_ms, ctx = (statistics.median(t) for t in (crit_t, full_t, ctx_t))
    params = sum(p.numel() for p in v.head.parameters()) / 1e6
    tower = sum(p.numel() for p in v.backbone.parameters()) / 1e6
    print(
        f"[{name}] head {params:.2f}M params, towers {tower:.1f}M | N={n} candidates on {device}\n"
        f"  critical path (encode_actions + score, context cached): median {crit:8.2f} ms\n"
        f"  full forward ({n} windows: towers + fusion + actions):     median {full_ms:8.2f} ms\n"
        f"  context for one frame (image tower + fusion, text cached): median {ctx:8.2f} ms\n"
        f"  ratio critical / full = {100 * crit / full_ms:.2f} %   (goal <= 10 %)"
    )
    return {"critical_ms": crit, "full_ms": full_ms, "context_ms": ctx}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--candidates", type=int, default=40)
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds; medians are over rounds")
    parser.add_argument("--inner", type=int, default=5, help="critical-path calls per round (median taken)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch default)")
    parser.add_argument("--skip-siglip", action="store_true", help="only the default minilm_convnet backbone")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} CPU threads, device {args.device}")
    torch.manual_seed(0)
    spec = ActionSpec()

    default = VerifierConfig(actions=spec)
    bench("minilm_convnet (default VerifierConfig)", default, build_backbone(default.backbone), args)

    if not args.skip_siglip:
        with tempfile.TemporaryDirectory() as tmp:
            folder = siglip2_b16_folder(Path(tmp) / "siglip2-b16-random")
            base = VerifierConfig.preset("siglip2-b16", actions=spec)
            cfg = replace(base, backbone=BackboneConfig(kind="hf", model=str(folder), max_text_tokens=64))
            bench(
                "SigLIP2-B/16-sized random towers (preset siglip2-b16 head)",
                cfg,
                build_backbone(cfg.backbone),
                args,
            )


if __name__ == "__main__":
    main()
