"""train_verifier under 2 gloo processes (torch.distributed, as under torchrun) equals the single-process run with the
same global batch: GradCache micro-batches, the all-gathered loss, gradient averaging, the feature cache built by
rank 0 first, checkpoints and the final save, end to end.

The default-suite test swaps in `TinyBackbone` (conv net + hashed words) so each spawned process starts in
seconds; the slow one runs the same check on the real MiniLM backbone.
"""

from __future__ import annotations

import contextlib
import json
import socket

import pytest
import torch
from safetensors.torch import load_file

from cover.data.features import FeatureCacheConfig
from cover.data.synthetic import make_synthetic, preset, rephrase_bank
from cover.training.config import TrainConfig
from cover.training.trainer import train_verifier
from cover.verifier import VerifierHead, read_checkpoint_meta
from tiny_backbone import tiny_backbones


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cfg(cache: str) -> TrainConfig:
    # micro-batches of 4 per rank: GradCache and the all-gathered loss together
    return TrainConfig.preset(
        "debug", steps=3, batch_size=16, micro_batch_size=4, interrupt_at=0, checkpoint_every=0,
        cache=FeatureCacheConfig(root=cache), device="cpu",
    )  # fmt: skip


def _train(out: str, tiny: bool) -> float | None:
    train, val = make_synthetic(preset("tiny")).split_by_episode(0.25, seed=0)
    with tiny_backbones() if tiny else contextlib.nullcontext():
        return train_verifier(_cfg(out + "-cache"), train, val, rephrase_bank(), out).val_top1


def _worker(rank: int, world: int, port: int, root: str, tiny: bool) -> None:
    import torch.distributed as dist

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        _train(root + "/ddp", tiny)
    finally:
        dist.destroy_process_group()


def _two_processes_match_one(tmp_path, tiny: bool) -> None:
    import torch.multiprocessing as mp

    root = str(tmp_path)
    workers = mp.start_processes(
        _worker, args=(2, _free_port(), root, tiny), nprocs=2, join=False, start_method="spawn"
    )
    single_top1 = _train(str(tmp_path / "single"), tiny)  # meanwhile, in this process
    while not workers.join():
        pass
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
    assert (tmp_path / "ddp" / "result.json").is_file() and single_top1 is not None
    ddp_top1 = json.loads((tmp_path / "ddp" / "result.json").read_text())["val_top1"]
    assert ddp_top1 == pytest.approx(single_top1)  # same weights, same held-out number


@pytest.mark.usefixtures("one_torch_thread")
def test_two_process_training_matches_single_process(tmp_path):
    _two_processes_match_one(tmp_path, tiny=True)  # ~10 s: two interpreters importing torch


@pytest.mark.slow  # two spawned interpreters load torch + MiniLM: ~45 s on a 2-core machine
def test_two_process_training_matches_single_process_with_minilm(tmp_path):
    _two_processes_match_one(tmp_path, tiny=False)
