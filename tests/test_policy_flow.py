"""FlowPolicy: batched explicit-noise sampling, the text cache, checkpoints and their errors."""

from __future__ import annotations

import json
import math
import zlib

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from cover.data.windows import ActionStats, WindowDataset
from cover.policies.base import ChunkPolicy
from cover.policies.flow import (
    POLICY_PRESETS,
    Context,
    FlowPolicy,
    PolicyConfig,
    contiguous_group,
    flow_interpolate,
    timestep_embedding,
)

TASKS = ["put the red block on the left", "put the blue block on the right"]


pytestmark = pytest.mark.usefixtures("one_torch_thread_per_module")


class FakeText:
    """Deterministic stand-in for the frozen MiniLM tower: a few seeded tokens per string; counts calls."""

    dim = 384

    def __init__(self) -> None:
        self.seen: list[str] = []

    def encode_texts(self, texts: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        self.seen.extend(texts)
        lengths = [2 + len(t.split()) % 3 for t in texts]
        out = torch.zeros(len(texts), max(lengths), self.dim)
        mask = torch.zeros(len(texts), max(lengths), dtype=torch.bool)
        for i, (t, n) in enumerate(zip(texts, lengths)):
            g = torch.Generator().manual_seed(zlib.crc32(t.encode()))
            out[i, :n] = torch.randn(n, self.dim, generator=g)
            mask[i, :n] = True
        return out, mask


def make_dataset(
    n_episodes: int = 12, length: int = 8, size: int = 32, seed: int = 0, keypoints: bool = False
) -> WindowDataset:
    """Two coloured squares; the chunk moves toward the square the instruction names (task = episode % 2).

    `keypoints`: label each frame with the named square's and the other square's centres (x, y in [-1, 1]),
    as generated simulator data labels the target and the receiver, and with "world" positions of the same
    points (x, y scaled by 0.2, z = 0)."""
    rng = np.random.default_rng(seed)
    rows: dict[str, list] = {
        k: []
        for k in ("images", "states", "chunks", "task_index", "episode", "timestep", "keypoints", "positions")
    }
    for ep in range(n_episodes):
        pos = rng.integers(4, size - 4, size=(2, 2))
        img = np.zeros((size, size, 3), np.uint8)
        for k, channel in ((0, 0), (1, 2)):
            img[pos[k, 0] - 2 : pos[k, 0] + 2, pos[k, 1] - 2 : pos[k, 1] + 2, channel] = 255
        task = ep % 2
        chunk = np.zeros((4, 7), np.float32)
        chunk[:, :2] = (pos[task] - size / 2) / size
        chunk[:, 6] = task
        centres = -1 + 2 * pos[[task, 1 - task]][:, ::-1] / size  # (row, col) -> (x, y)
        for t in range(length):
            rows["keypoints"].append(centres.reshape(-1).astype(np.float32))
            rows["positions"].append(np.pad(0.2 * centres, ((0, 0), (0, 1))).reshape(-1).astype(np.float32))
            rows["images"].append(img)
            rows["states"].append(rng.normal(size=3).astype(np.float32))
            rows["chunks"].append(chunk)
            rows["task_index"].append(task)
            rows["episode"].append(ep)
            rows["timestep"].append(t)
    n = len(rows["images"])
    return WindowDataset(
        images=np.stack(rows["images"]),
        states=np.stack(rows["states"]),
        histories=np.zeros((n, 6, 7), np.float32),
        history_mask=np.zeros((n, 6), bool),
        chunks=np.stack(rows["chunks"]),
        chunk_mask=np.ones((n, 4), bool),
        task_index=np.asarray(rows["task_index"]),
        episode=np.asarray(rows["episode"]),
        timestep=np.asarray(rows["timestep"]),
        tasks=list(TASKS),
        keypoints=np.stack(rows["keypoints"]) if keypoints else None,
        positions=np.stack(rows["positions"]) if keypoints else None,
    )


def make_policy(seed: int = 0, text: FakeText | None = None) -> FlowPolicy:
    torch.manual_seed(seed)
    cfg = POLICY_PRESETS["tiny"].replace(state_dim=3)
    stats = ActionStats(np.linspace(-0.1, 0.1, 7).astype(np.float32), np.full(7, 0.5, np.float32))
    state_stats = ActionStats(np.zeros(3, np.float32), np.ones(3, np.float32))
    return FlowPolicy(cfg, stats, state_stats, text_encoder=text or FakeText())


def _obs(b: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (b, 32, 32, 3), generator=g, dtype=torch.uint8), torch.randn(
        b, 3, generator=g
    )


def _noise(b: int, seed: int) -> torch.Tensor:
    return torch.randn(b, 4, 7, generator=torch.Generator().manual_seed(seed))


def _train_a_little(policy: FlowPolicy) -> None:
    """Move the zero-initialised output layers off zero so the velocity depends on its inputs."""
    for p in policy.net.parameters():
        p.data.add_(0.05 * torch.randn_like(p))


def test_is_a_chunk_policy_and_config_validates() -> None:
    assert isinstance(make_policy(), ChunkPolicy)
    with pytest.raises(ValueError, match="divisible by heads"):
        PolicyConfig(width=30, heads=4)
    with pytest.raises(ValueError, match="image_size"):
        PolicyConfig(image_size=60, cnn_channels=(8, 8, 8))


def test_same_noise_same_chunk_different_noise_different_chunks() -> None:
    policy = make_policy()
    _train_a_little(policy)
    images, states = _obs(3)
    a = policy.sample_chunks(images, states, [TASKS[0]] * 3, noise=_noise(3, 1))
    b = policy.sample_chunks(images, states, [TASKS[0]] * 3, noise=_noise(3, 1))
    c = policy.sample_chunks(images, states, [TASKS[0]] * 3, noise=_noise(3, 2))
    assert a.shape == (3, 4, 7) and a.dtype == torch.float32
    assert torch.equal(a, b)
    assert (a - c).abs().mean() > 1e-3
    # the generator path is reproducible too
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(
        policy.sample_chunks(images, states, [TASKS[0]] * 3, generator=g1),
        policy.sample_chunks(images, states, [TASKS[0]] * 3, generator=g2),
    )


def test_one_batched_call_gives_k_times_m_candidates_matching_single_calls() -> None:
    text = FakeText()
    policy = make_policy(text=text)
    _train_a_little(policy)
    k, m = 3, 4
    rephrases = ["put the red block on the left", "place the red cube at left", "move red to the left side"]
    image, state = _obs(1)
    instructions = [r for r in rephrases for _ in range(m)]  # rephrase k repeated M times
    noise = _noise(k * m, 7)
    out = policy.sample_chunks(
        image.expand(k * m, -1, -1, -1), state.expand(k * m, -1), instructions, noise=noise
    )
    assert out.shape == (k * m, 4, 7)
    # the shared-observation fast path (K contexts, not K·M) equals computing each candidate alone
    for i in (0, 5, 11):
        single = policy.sample_chunks(image, state, [instructions[i]], noise=noise[i : i + 1])
        torch.testing.assert_close(out[i], single[0], atol=1e-5, rtol=1e-5)
    # different rephrases of one observation give different chunks for the same noise
    same_noise = noise[:1].expand(k, -1, -1)
    per_rephrase = policy.sample_chunks(
        image.expand(k, -1, -1, -1), state.expand(k, -1), rephrases, noise=same_noise
    )
    assert (per_rephrase[0] - per_rephrase[1]).abs().mean() > 1e-4
    # each distinct string went through the frozen tower once, however many calls used it
    assert sorted(text.seen) == sorted(set(rephrases))


@pytest.mark.parametrize("layout", ["lockstep", "shuffled"])
def test_several_observations_in_one_call_match_single_calls(layout: str) -> None:
    """N episodes × K rephrases × M noises in one call (the lockstep layout, whose rows share contexts in
    contiguous runs), and the same rows shuffled (shared contexts, no runs): each row equals its own call."""
    policy = make_policy()
    _train_a_little(policy)
    n, k, m = 3, 2, 3
    images, states = _obs(n, seed=4)
    rows = [(e, r) for e in range(n) for r in range(k) for _ in range(m)]
    if layout == "shuffled":
        rows = [rows[i] for i in torch.randperm(len(rows), generator=torch.Generator().manual_seed(0))]
    noise = _noise(len(rows), 9)
    out = policy.sample_chunks(
        images[[e for e, _ in rows]], states[[e for e, _ in rows]], [TASKS[r] for _, r in rows], noise=noise
    )
    for i, (e, r) in enumerate(rows):
        single = policy.sample_chunks(images[e : e + 1], states[e : e + 1], [TASKS[r]], noise=noise[i : i + 1])
        torch.testing.assert_close(out[i], single[0], atol=1e-5, rtol=1e-5)


def _trained_net_and_contexts(texts: list[str], seed: int) -> tuple[torch.nn.Module, Context]:
    """An eval-mode net with non-zero outputs and its contexts of len(texts) random observations."""
    policy = make_policy()
    _train_a_little(policy)
    net = policy.net.eval()
    images, states = _obs(len(texts), seed=seed)
    tokens, mask = policy.text.batch(texts, "cpu")
    with torch.no_grad():
        return net, net.encode_context(images.permute(0, 3, 1, 2).float() / 127.5 - 1, states, tokens, mask)


def test_shared_context_velocity_equals_the_expanded_context() -> None:
    """velocity(x, τ, context, index) against a naive reference that first copies the context to every row:
    grouped rows with one τ (sampling), with a τ per row (training), and an ungrouped index."""
    net, ctx = _trained_net_and_contexts([TASKS[0], TASKS[1], TASKS[0], TASKS[1]], seed=2)
    with torch.no_grad():
        x = torch.randn(12, 4, 7, generator=torch.Generator().manual_seed(1))
        grouped = torch.arange(4).repeat_interleave(3)
        for index, tau in (
            (grouped, torch.full((12,), 0.3)),
            (grouped, torch.rand(12, generator=torch.Generator().manual_seed(2))),
            (torch.tensor([3, 0, 0, 1, 2, 2, 1, 3, 0, 1, 2, 3]), torch.full((12,), 0.7)),
        ):
            expanded = Context(cond=ctx.cond[index], kv=[(kk[index], vv[index]) for kk, vv in ctx.kv])
            reference = net.velocity(x, tau, expanded)
            torch.testing.assert_close(net.velocity(x, tau, ctx, index), reference, atol=1e-5, rtol=1e-5)
            assert reference.abs().mean() > 1e-2  # the velocity depends on the context at all


def test_broadcast_modulation_is_bit_identical_to_gathering_it_per_row() -> None:
    """Sampling broadcasts each context's adaLN modulation over its run of candidate rows. Against a reference
    that gathers it to every row first (the blocks' per-row path, reached with an index that is not the
    kv index object, and the final layer's gather written out here), the velocity is equal bit for bit."""
    net, ctx = _trained_net_and_contexts([TASKS[0], TASKS[1], TASKS[1], TASKS[0]], seed=3)
    with torch.no_grad():
        x = torch.randn(20, 4, 7, generator=torch.Generator().manual_seed(4))
        index = torch.arange(4).repeat_interleave(5)
        tau = torch.full((20,), 0.4)
        got = net.velocity(x, tau, ctx, index)

        cond = ctx.cond + net.time_mlp(timestep_embedding(tau[:1], net.config.width))
        h = net.action_in(x) + net.chunk_pos
        for block, (k, v) in zip(net.blocks, ctx.kv):
            h = block(h, cond, k, v, cond_index=index, kv_index=index.clone(), group=5)  # per-row modulation
        scale, shift = net.final_mod(F.silu(cond))[index][:, None, :].chunk(2, dim=-1)
        reference = net.action_out(net.final_norm(h) * (1 + scale) + shift)
    assert torch.equal(got, reference)
    assert reference.abs().mean() > 1e-2


def test_contiguous_group_recognises_only_equal_contiguous_runs() -> None:
    assert contiguous_group(torch.tensor([0, 0, 1, 1, 2, 2]), 3) == 2
    assert contiguous_group(torch.tensor([0, 1, 2]), 3) == 1
    assert contiguous_group(torch.tensor([0, 1, 0, 1]), 2) == 0  # shared, but not in runs
    assert contiguous_group(torch.tensor([0, 0, 0, 1]), 2) == 0  # unequal runs
    assert contiguous_group(torch.tensor([1, 1, 0, 0]), 2) == 0  # runs out of order
    assert contiguous_group(torch.tensor([0, 0, 1]), 2) == 0


def test_bad_inputs_name_the_problem() -> None:
    policy = make_policy()
    images, states = _obs(2)
    with pytest.raises(ValueError, match="uint8"):
        policy.sample_chunks(images.float(), states, TASKS)
    with pytest.raises(ValueError, match="states must be"):
        policy.sample_chunks(images, states[:, :2], TASKS)
    with pytest.raises(ValueError, match="list of B=2"):
        policy.sample_chunks(images, states, TASKS[:1])
    with pytest.raises(ValueError, match=r"noise must be \(B, T, A\)"):
        policy.sample_chunks(images, states, TASKS, noise=torch.zeros(2, 3, 7))
    with pytest.raises(ValueError, match="non-empty"):
        policy.sample_chunks(images, states, ["ok", "  "])


def test_flow_interpolation_endpoints() -> None:
    a, eps = torch.ones(2, 4, 7), torch.zeros(2, 4, 7)
    x0, v = flow_interpolate(a, eps, torch.zeros(2))
    x1, _ = flow_interpolate(a, eps, torch.ones(2))
    assert torch.equal(x0, eps) and torch.equal(x1, a) and torch.equal(v, a - eps)


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path) -> None:
    policy = make_policy()
    _train_a_little(policy)
    policy.save_pretrained(tmp_path / "ckpt", extra={"training": {"steps": 3}})
    loaded = FlowPolicy.from_pretrained(tmp_path / "ckpt", text_encoder=FakeText())
    assert loaded.config == policy.config
    np.testing.assert_array_equal(loaded.action_stats.std, policy.action_stats.std)
    images, states = _obs(4)
    noise = _noise(4, 3)
    torch.testing.assert_close(
        loaded.sample_chunks(images, states, [TASKS[1]] * 4, noise=noise),
        policy.sample_chunks(images, states, [TASKS[1]] * 4, noise=noise),
        atol=0.0,
        rtol=0.0,
    )
    assert FlowPolicy.read_metadata(tmp_path / "ckpt")["training"] == {"steps": 3}
    assert not list((tmp_path / "ckpt").glob("*.tmp*")), "atomic writes leave no temp files"


def test_missing_corrupt_and_mismatched_checkpoints_fail_clearly(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        FlowPolicy.from_pretrained(tmp_path / "nope")
    policy = make_policy()
    ckpt = policy.save_pretrained(tmp_path / "ckpt")

    weights = ckpt / "model.safetensors"
    good = weights.read_bytes()
    weights.write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="corrupt"):
        FlowPolicy.from_pretrained(ckpt, text_encoder=FakeText())
    weights.unlink()
    with pytest.raises(FileNotFoundError, match="model.safetensors is missing"):
        FlowPolicy.from_pretrained(ckpt, text_encoder=FakeText())
    weights.write_bytes(good)

    config = ckpt / "config.json"
    meta = json.loads(config.read_text())
    config.write_text(config.read_text()[:40])
    with pytest.raises(ValueError, match="not valid JSON"):
        FlowPolicy.from_pretrained(ckpt, text_encoder=FakeText())
    config.write_text(json.dumps({**meta, "policy_config": {**meta["policy_config"], "width": 64}}))
    with pytest.raises(ValueError, match="does not match its config.json"):
        FlowPolicy.from_pretrained(ckpt, text_encoder=FakeText())
    config.write_text(json.dumps({**meta, "format": "cover.verifier"}))
    with pytest.raises(ValueError, match="not a 'cover.flow_policy'"):
        FlowPolicy.from_pretrained(ckpt, text_encoder=FakeText())
    config.unlink()
    with pytest.raises(FileNotFoundError, match="config.json is missing"):
        FlowPolicy.from_pretrained(ckpt, text_encoder=FakeText())


@pytest.mark.parametrize("preset", sorted(POLICY_PRESETS))
def test_every_preset_builds_and_samples_from_128px_frames(preset: str) -> None:
    cfg = POLICY_PRESETS[preset].replace(state_dim=3)
    zeros = ActionStats(np.zeros(7, np.float32), np.ones(7, np.float32))
    policy = FlowPolicy(cfg, zeros, ActionStats(np.zeros(3, np.float32), np.ones(3, np.float32)), FakeText())
    images = torch.randint(0, 256, (2, 128, 128, 3), dtype=torch.uint8)
    out = policy.sample_chunks(images, torch.zeros(2, 3), TASKS, noise=_noise(2, 0))
    assert out.shape == (2, 4, 7) and torch.isfinite(out).all()


def test_spatial_softmax_locates_a_bright_spot_and_keypoint_config_validates() -> None:
    from cover.policies.flow import SpatialSoftmax, coord_channels

    head = SpatialSoftmax(1, 1)
    with torch.no_grad():
        head.conv.weight.fill_(1.0)
        head.conv.bias.zero_()
        head.log_temperature.fill_(math.log(0.05))  # sharp: the expectation sits on the peak
    x = torch.zeros(2, 1, 8, 8)
    x[0, 0, 1, 6] = 5.0  # row 1 (top), column 6 (right)
    x[1, 0, 6, 1] = 5.0
    kp, logits = head(x)  # (B, K, 2) = x, y; (B, K, H·W)
    coords = coord_channels(x)
    assert kp.shape == (2, 1, 2) and logits.shape == (2, 1, 64)
    assert torch.allclose(kp[0, 0], coords[0, :, 1, 6], atol=1e-3)
    assert torch.allclose(kp[1, 0], coords[0, :, 6, 1], atol=1e-3)
    assert kp[0, 0, 0] > 0.5 and kp[0, 0, 1] < -0.5  # right and top
    with pytest.raises(ValueError, match="keypoint_stage"):
        PolicyConfig(cnn_channels=(8, 8), keypoints=4, keypoint_stage=2)
    with pytest.raises(ValueError, match="keypoints must be"):
        PolicyConfig(keypoints=-1)


def test_keypoint_context_depends_on_where_the_object_is() -> None:
    """With CoordConv + keypoints, moving a blob moves the global context (mean pooling alone is blind to it)."""
    cfg = POLICY_PRESETS["tiny"].replace(coord_conv=True, keypoints=4, state_dim=3)
    unit = lambda n: ActionStats(np.zeros(n, np.float32), np.ones(n, np.float32))  # noqa: E731
    policy = FlowPolicy(cfg, unit(cfg.action_dim), unit(3), text_encoder=FakeText())
    a = np.zeros((1, 32, 32, 3), np.uint8)
    b = a.copy()
    a[0, 2:6, 2:6] = 255
    b[0, 26:30, 26:30] = 255
    states = torch.zeros(2, 3)
    ctx, _ = policy.context(torch.from_numpy(np.concatenate([a, b])), states, [TASKS[0]] * 2)
    assert not torch.allclose(ctx.cond[0], ctx.cond[1], atol=1e-4)
