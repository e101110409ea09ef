"""The grounding loss: the words' attention on the objects they name (`cover.training.grounding`)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch import nn

from cover.data.features import FeatureCacheConfig
from cover.data.synthetic import make_synthetic, preset
from cover.sim.objects import OBJECTS
from cover.training.config import TrainConfig
from cover.training.grounding import grounding_loss, grounding_targets, patch_grid, template_rows
from cover.training.trainer import train_verifier
from cover.verifier import Verifier, VerifierConfig, VerifierHead

pytestmark = pytest.mark.usefixtures("one_torch_thread")
NAMES = list(OBJECTS)
TEMPLATES = ["put carrot on plate", "put the eggplant on the towel"]
# (image x, image y) in [-1, 1] of each object; a 2 x 2 patch grid has centres at (±0.5, ±0.5)
LAYOUT = {"carrot": (-0.5, -0.5), "plate": (0.5, -0.5), "eggplant": (-0.5, 0.5), "towel": (0.5, 0.5)}


def _scenes(data):
    """A copy of `data` whose window i has template i % 2 and the four objects of LAYOUT at fixed positions,
    so template 0 names the top row of a 2 x 2 grid and template 1 the bottom row."""
    out = data.subset(np.arange(len(data)))
    out.tasks = list(TEMPLATES)
    out.task_index = np.arange(len(out)) % 2
    objects = np.zeros((len(out), len(NAMES) + 1, 6), np.float32)
    for name, (x, y) in LAYOUT.items():
        objects[:, NAMES.index(name), :3] = (1.0, x, y)
    out.objects = objects
    return out


def test_template_rows_name_the_catalogue_rows_of_target_and_receiver():
    data = make_synthetic(preset("tiny")).subset(np.arange(4))
    data.tasks = ["put carrot on plate", "move to the red block", "put eggplant into yellow basket"]
    data.task_index = np.array([0, 1, 2, 0])
    rows = template_rows(data)
    carrot, plate = NAMES.index("carrot"), NAMES.index("plate")
    assert rows.tolist() == [[carrot, plate], [-1, -1], [NAMES.index("eggplant"), NAMES.index("yellow_basket")],
                             [carrot, plate]]


def test_targets_put_equal_mass_around_each_named_object_in_the_frame():
    """Hand cases on a 2 x 2 grid (row-major patches: 0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right)
    with a narrow Gaussian: one object -> its patch; two -> half each; absent or unnamed -> ignored."""
    objects = torch.zeros(4, 3, 6)
    objects[:, 0, :3] = torch.tensor([1.0, 0.5, -0.5])  # present, top-right
    objects[:, 1, :3] = torch.tensor([1.0, -0.5, 0.5])  # present, bottom-left
    objects[:, 2, :3] = torch.tensor([0.0, 0.5, 0.5])  # absent
    named = torch.tensor([[0, -1], [0, 1], [2, 1], [2, -1]])
    target, valid = grounding_targets(objects, named, grid=2, sigma=0.05)
    torch.testing.assert_close(target[0], torch.tensor([0.0, 1.0, 0.0, 0.0]))
    torch.testing.assert_close(target[1], torch.tensor([0.0, 0.5, 0.5, 0.0]))
    torch.testing.assert_close(target[2], torch.tensor([0.0, 0.0, 1.0, 0.0]))  # the absent object adds nothing
    assert valid.tolist() == [True, True, True, False] and target[3].sum() == 0
    wide, _ = grounding_targets(objects, named, grid=2, sigma=1.0)
    assert wide[0, 1] < 0.9 and wide[0].sum().item() == pytest.approx(1.0)  # a wider bump spreads, still sums to 1


def test_loss_is_the_cross_entropy_of_attention_against_target_and_zero_where_invalid():
    g = torch.Generator().manual_seed(0)
    attention = torch.rand(3, 5, generator=g).softmax(-1)
    target = torch.rand(3, 5, generator=g).softmax(-1)
    valid = torch.tensor([True, False, True])
    loss = grounding_loss(attention, target, valid)
    for i in range(3):
        naive = -sum(float(target[i, p]) * math.log(float(attention[i, p])) for p in range(5)) if valid[i] else 0.0
        assert loss[i].item() == pytest.approx(naive, rel=1e-6)
    assert grounding_loss(target, target, valid)[0] < loss[0]  # the minimum is at attention = target


def test_patch_grid_refuses_a_tower_with_a_class_token():
    assert patch_grid(64) == 8
    with pytest.raises(ValueError, match="square patch grid"):
        patch_grid(197)


def test_text_attention_equals_multihead_attention_weights_averaged_over_real_text_tokens():
    """The reference: torch's nn.MultiheadAttention with the first fusion block's weights (the same parameter
    layout), its head-averaged weights, then a plain mean over each row's real text tokens."""
    torch.manual_seed(0)
    head = VerifierHead(VerifierConfig.preset("debug"), image_dim=12, text_dim=10).eval()
    image, text = torch.randn(3, 4, 12), torch.randn(3, 5, 10)
    image_mask = torch.tensor([[1, 1, 1, 1], [1, 1, 1, 0], [1, 0, 1, 1]], dtype=torch.bool)
    text_mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]], dtype=torch.bool)
    got = head.text_attention(image, image_mask, text, text_mask)
    block = head.fusion[0]
    mha = nn.MultiheadAttention(block.attn.width, block.attn.heads, batch_first=True)
    mha.load_state_dict(block.attn.state_dict())
    mha.eval()
    q, kv = block.norm_q(head.text_proj(text)), block.norm_kv(head.image_proj(image))
    _, weights = mha(q, kv, kv, key_padding_mask=~image_mask, need_weights=True, average_attn_weights=True)
    for b in range(3):
        ref = weights[b][text_mask[b]].mean(0)
        torch.testing.assert_close(got[b], ref, atol=1e-6, rtol=1e-5)
        assert got[b][~image_mask[b]].abs().sum() == 0 and got[b].sum().item() == pytest.approx(1.0)


def test_fuse_attending_is_fuse_and_text_attention_in_one_pass():
    """The written-out first block (what training runs with grounding) computes what the SDPA path computes."""
    torch.manual_seed(1)
    head = VerifierHead(VerifierConfig.preset("debug"), image_dim=12, text_dim=10).eval()
    image, text = torch.randn(4, 4, 12), torch.randn(4, 5, 10)
    image_mask = torch.ones(4, 4, dtype=torch.bool)
    image_mask[1, 3] = False
    text_mask = torch.tensor([[1, 1, 1, 0, 0]] * 2 + [[1, 1, 1, 1, 1]] * 2, dtype=torch.bool)
    context, attention = head.fuse_attending(image, image_mask, text, text_mask)
    torch.testing.assert_close(context, head.fuse(image, image_mask, text, text_mask), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(attention, head.text_attention(image, image_mask, text, text_mask), atol=1e-7, rtol=1e-6)


def _cfg(tmp_path, **overrides) -> TrainConfig:
    base = dict(steps=40, batch_size=16, micro_batch_size=0, interrupt_at=0, checkpoint_every=0, tensorboard=False,
                lr=5e-3, warmup_steps=2, cache=FeatureCacheConfig(root=str(tmp_path / "cache")))
    base.update(overrides)
    return TrainConfig.preset("debug", **base)


def _grounding_error(folder, data) -> tuple[float, float]:
    """(mean cross-entropy of the saved verifier's attention against the grounding targets on `data`, the
    targets' mean entropy: the least that cross-entropy can be)."""
    verifier = Verifier.from_pretrained(folder).eval()
    images = torch.from_numpy(data.images)
    with torch.no_grad():
        tokens, mask = verifier.backbone.encode_images(images)
        texts, text_mask = verifier.backbone.encode_texts([data.instruction(i) for i in range(len(data))])
        attention = verifier.head.text_attention(tokens, mask, texts, text_mask)
        target, valid = grounding_targets(torch.from_numpy(data.objects), torch.from_numpy(template_rows(data)),
                                          patch_grid(attention.shape[1]), 0.6)
    assert valid.all()
    entropy = -(target * target.clamp_min(1e-12).log()).sum(-1)
    return float(grounding_loss(attention, target, valid).mean()), float(entropy.mean())


def test_training_with_grounding_puts_the_attention_on_the_named_objects(tmp_path, tiny_split):
    """Same seed and data, grounding 0 vs 1: with it the attention's cross-entropy against the named objects
    (held-out windows) comes within 0.05 nats of its floor, the targets' entropy, and the run without stays
    0.2 above it; GradCache micro-batches give the one-pass weights."""
    train, val = (_scenes(d) for d in tiny_split)
    without = train_verifier(_cfg(tmp_path), train, val, None, tmp_path / "without")
    with_ = train_verifier(_cfg(tmp_path, grounding=1.0), train, val, None, tmp_path / "with")
    (e0, floor), (e1, _) = _grounding_error(without.verifier_dir, val), _grounding_error(with_.verifier_dir, val)
    assert e1 - floor < 0.05 and e0 - floor > 0.2, (e0, e1, floor)
    cached = train_verifier(_cfg(tmp_path, grounding=1.0, steps=4, micro_batch_size=4), train, val, None, tmp_path / "gc")
    one = train_verifier(_cfg(tmp_path, grounding=1.0, steps=4), train, val, None, tmp_path / "one")
    a, b = (load_file(f"{r.verifier_dir}/model.safetensors") for r in (cached, one))
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=2e-5, rtol=1e-4, msg=k)


def test_grounding_without_scene_labels_or_catalogue_templates_names_the_fix(tmp_path, tiny_split):
    train, val = tiny_split
    with pytest.raises(ValueError, match="scene-labels"):
        train_verifier(_cfg(tmp_path, grounding=1.0, steps=2), train, val, None, tmp_path / "a")
    labelled = _scenes(train)
    labelled.tasks = ["move to the red block", "move to the blue ball"]
    with pytest.raises(ValueError, match="no training window's instruction is a template"):
        train_verifier(_cfg(tmp_path, grounding=1.0, steps=2), labelled, None, None, tmp_path / "b")
    with pytest.raises(ValueError, match="grounding >= 0"):
        TrainConfig(grounding=-1.0)


def test_the_demo_config_takes_grounding_only_with_scene_labels():
    from cover.eval.demo_config import DemoConfig
    from cover.eval.stages.verifier import verifier_train_config

    assert verifier_train_config(DemoConfig(verifier_grounding=0.5)).grounding == 0.5
    with pytest.raises(ValueError, match="needs scene labels"):
        DemoConfig(data_source="synthetic", verifier_grounding=1.0)
    with pytest.raises(ValueError, match="verifier_grounding must be >= 0"):
        DemoConfig(verifier_grounding=-0.1)
