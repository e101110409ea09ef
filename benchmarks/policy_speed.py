"""FlowPolicy speed: one batched K×M call vs K×M single calls, the shared-observation fast path, a training step.

Run: .venv/bin/python benchmarks/policy_speed.py [--preset default] [--repeats 7] [--threads 1]
Prints medians (ms) and ratios. Uses a random-init policy and a seeded stand-in text tower (text features are
cached per string, so the tower is off the measured path either way).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
import zlib

import numpy as np
import torch

from cover.data.windows import ActionStats
from cover.policies.flow import POLICY_PRESETS, FlowPolicy
from cover.policies.training import (
    TRAIN_PRESETS,
    flow_interpolate,
    flow_matching_loss,
    sample_flow_time,
    to_pixels,
)


class SeededText:
    def encode_texts(self, texts):
        out = torch.stack(
            [
                torch.randn(8, 384, generator=torch.Generator().manual_seed(zlib.crc32(t.encode())))
                for t in texts
            ]
        )
        return out, torch.ones(len(texts), 8, dtype=torch.bool)


def median_ms(fn, repeats: int, *args) -> float:
    fn(*args)  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(*args)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="default", choices=sorted(POLICY_PRESETS))
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    args = ap.parse_args()
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = POLICY_PRESETS[args.preset]
    stats = ActionStats(np.zeros(cfg.action_dim, np.float32), np.ones(cfg.action_dim, np.float32))
    sstats = ActionStats(np.zeros(cfg.state_dim, np.float32), np.ones(cfg.state_dim, np.float32))
    policy = FlowPolicy(cfg, stats, sstats, text_encoder=SeededText())
    print(
        f"preset {args.preset}: {policy.num_parameters() / 1e6:.2f} M trainable parameters, "
        f"{cfg.num_steps} Euler steps, torch threads {torch.get_num_threads()}"
    )

    image = torch.randint(0, 256, (1, 128, 128, 3), dtype=torch.uint8)
    state = torch.zeros(1, cfg.state_dim)

    def singles(imgs, sts, instr, noise):
        return [
            policy.sample_chunks(imgs[i : i + 1], sts[i : i + 1], [instr[i]], noise=noise[i : i + 1])
            for i in range(len(instr))
        ]

    for k, m in ((1, 1), (8, 5), (8, 16)):
        b = k * m
        instr = [f"put the carrot on the plate, variant {i}" for i in range(k) for _ in range(m)]
        noise = torch.randn(b, cfg.chunk_size, cfg.action_dim)
        imgs, sts = image.expand(b, -1, -1, -1), state.expand(b, -1)
        batched = median_ms(policy.sample_chunks, args.repeats, imgs, sts, instr, noise)
        # distinct images defeat the shared-observation path: one context per row
        distinct = imgs.clone()
        distinct[:, 0, 0, 0] = torch.arange(b, dtype=torch.uint8)
        no_share = median_ms(policy.sample_chunks, args.repeats, distinct, sts, instr, noise)
        line = (
            f"K={k} M={m} (B={b}): one batched call {batched:.1f} ms; without obs sharing {no_share:.1f} ms"
        )
        if b > 1:
            single = median_ms(singles, max(1, args.repeats // 3), imgs, sts, instr, noise)
            line += f"; {b} single calls {single:.1f} ms -> batching x{single / batched:.1f}"
        print(line)

    train_cfg = dataclasses.replace(TRAIN_PRESETS[args.preset], policy=cfg)
    bs, r = train_cfg.batch_size, train_cfg.noise_per_sample
    net = policy.net.train()
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    images = torch.randint(0, 256, (bs, 128, 128, 3), dtype=torch.uint8)
    tokens, mask = policy.text.batch([f"task {i % 7}" for i in range(bs)])
    chunks = torch.randn(bs, cfg.chunk_size, cfg.action_dim)

    def step() -> None:
        ctx = net.encode_context(
            to_pixels(images, cfg.image_size), torch.zeros(bs, cfg.state_dim), tokens, mask
        )
        index = torch.arange(bs).repeat_interleave(r)
        tau = sample_flow_time(len(index), torch.Generator().manual_seed(0))
        x, target = flow_interpolate(
            chunks[index], torch.randn(len(index), cfg.chunk_size, cfg.action_dim), tau
        )
        loss = flow_matching_loss(
            net.velocity(x, tau, ctx, index), target, torch.ones(len(index), cfg.chunk_size)
        )
        loss.backward()
        opt.step()
        opt.zero_grad()

    ms = median_ms(step, args.repeats)
    print(f"training step (batch {bs}, {r} noise draws each): {ms:.0f} ms -> {bs * 1e3 / ms:.0f} windows/s")


if __name__ == "__main__":
    main()
