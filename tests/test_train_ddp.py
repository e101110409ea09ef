"""train_verifier under 2 gloo processes (torch.distributed, as under torchrun) equals the single-process run with the same global batch."""

from __future__ import annotations

import socket

import pytest
import torch
from safetensors.torch import load_file

from cover.data.features import FeatureCacheConfig
from cover.data.synthetic import make_synthetic, preset, rephrase_bank
from cover.training.config import TrainConfig
from cover.training.trainer import train_verifier
from cover.verifier import VerifierHead, read_checkpoint_meta


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cfg(root: str) -> TrainConfig:
    # micro-batches of 4 per rank: GradCache and the all-gathered loss together
    return TrainConfig.preset(
        "debug", steps=3, batch_size=16, micro_batch_size=4, interrupt_at=0, checkpoint_every=0,
        cache=FeatureCacheConfig(root=root + "/cache"), device="cpu",
    )  # fmt: skip


def _worker(rank: int, world: int, port: int, root: str) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        train, val = make_synthetic(preset("tiny")).split_by_episode(0.25, seed=0)
        train_verifier(_cfg(root), train, val, rephrase_bank(), root + "/ddp")
    finally:
        dist.destroy_process_group()


@pytest.mark.slow  # two spawned interpreters load torch + MiniLM: ~45 s on a 2-core machine
def test_two_process_training_matches_single_process(tmp_path):
    import torch.multiprocessing as mp

    root = str(tmp_path)
    mp.start_processes(_worker, args=(2, _free_port(), root), nprocs=2, join=True, start_method="spawn")
    train, val = make_synthetic(preset("tiny")).split_by_episode(0.25, seed=0)
    single = train_verifier(_cfg(root), train, val, rephrase_bank(), tmp_path / "single")
    a = load_file(str(tmp_path / "ddp" / "verifier" / "model.safetensors"))
    b = load_file(str(tmp_path / "single" / "verifier" / "model.safetensors"))
    assert set(a) == set(b)
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=k)
    config = read_checkpoint_meta(tmp_path / "single" / "verifier")["config"]
    torch.manual_seed(0)  # member 0's init
    init = VerifierHead(config, a["head.image_proj.1.weight"].shape[1], a["head.text_proj.1.weight"].shape[1])
    assert not torch.allclose(
        init.action_out.weight, a["head.action_out.weight"]
    )  # training moved the weights
    assert (tmp_path / "ddp" / "result.json").is_file() and single.val_top1 is not None
