"""Image-tower pretraining (cover.backbones.tower): the loss, learning where things are, loading by path."""

from __future__ import annotations

import dataclasses
import types

import numpy as np
import pytest
import torch

from cover.backbones.tower import PRESETS as TOWER_PRESETS
from cover.backbones.tower import (
    TowerConfig,
    localisation_loss,
    patch_centres,
    pretrain_tower,
)


def test_patch_centres_are_row_major_in_image_units():
    c = patch_centres(2)
    assert c.tolist() == [[-0.5, -0.5], [0.5, -0.5], [-0.5, 0.5], [0.5, 0.5]]


def test_localisation_loss_prefers_the_right_patch_and_ignores_absent_classes():
    centres = patch_centres(2)
    labels = torch.tensor([[[1.0, 0.5, -0.5], [0.0, 0.0, 0.0]]])  # class 0 in patch 1 (top right); class 1 absent
    right = torch.full((1, 4, 2), -5.0)
    right[0, 1, 0] = 5.0
    wrong = torch.full((1, 4, 2), -5.0)
    wrong[0, 2, 0] = 5.0
    l_right, parts_right = localisation_loss(right, labels, centres, 0.3, 1.0, 0.0)
    l_wrong, _ = localisation_loss(wrong, labels, centres, 0.3, 1.0, 0.0)
    assert l_right < l_wrong
    # expected position of class 0 under `right`: softmax weights by hand
    w = torch.softmax(right[0, :, 0], 0)
    expected = (w[:, None] * centres).sum(0)
    assert parts_right["position"].item() == pytest.approx(float(((expected - torch.tensor([0.5, -0.5])) ** 2).sum()), rel=1e-5)
    # an absent class's logits do not change the localisation terms
    moved = right.clone()
    moved[0, :, 1] = torch.randn(4)
    _, parts_moved = localisation_loss(moved, labels, centres, 0.3, 1.0, 0.0)
    assert parts_moved["ce"].item() == pytest.approx(parts_right["ce"].item())


def _squares(n: int, size: int = 32, seed: int = 0):
    """Frames with a red and (sometimes) a blue square at random places; labels [present, x, y] per colour."""
    rng = np.random.default_rng(seed)
    images = np.full((n, size, size, 3), 200, np.uint8)
    objects = np.zeros((n, 2, 6), np.float32)
    for i in range(n):
        for c, colour in enumerate(((220, 30, 30), (30, 30, 220))):
            if c == 1 and rng.random() < 0.3:
                continue
            x, y = rng.integers(2, size - 6, size=2)
            images[i, y : y + 4, x : x + 4] = colour
            objects[i, c, :3] = (1.0, (x + 2) / size * 2 - 1, (y + 2) / size * 2 - 1)
    return types.SimpleNamespace(images=images, objects=objects, episode=np.arange(n))


def test_pretraining_learns_where_the_objects_are(tmp_path):
    torch.manual_seed(0)
    data = _squares(400)
    cfg = TowerConfig(image_size=32, width=32, steps=150, batch_size=32, lr=3e-3, val_fraction=0.2)
    result = pretrain_tower(data, tmp_path / "tower", cfg)
    untrained = pretrain_tower(data, tmp_path / "tower0", dataclasses.replace(cfg, steps=1, lr=1e-9))
    # the image is 2 units wide; a patch of the 2 x 2 grid is 1 unit: the trained tower localises far below that
    assert result.val_error < 0.25, result
    assert untrained.val_error > 2 * result.val_error, (untrained, result)
    assert result.val_presence_accuracy > 0.9


def test_backbone_loads_a_pretrained_tower_by_path_and_checks_sizes(tmp_path):
    from cover.backbones import BackboneConfig, build_backbone
    from cover.backbones.convnet import PatchConvNet
    from cover.backbones.tower import save_tower

    torch.manual_seed(3)
    net = PatchConvNet(64, 32)
    save_tower(tmp_path / "t", net, TowerConfig(image_size=64, width=32), {"frames": 0, "classes": 1})
    random_bb = build_backbone(BackboneConfig(image_size=64, image_width=32))
    bb = build_backbone(BackboneConfig(image_size=64, image_width=32, image_weights=str(tmp_path / "t")))
    images = torch.randint(0, 255, (2, 64, 64, 3), dtype=torch.uint8)
    tokens, _ = bb.encode_images(images)
    with torch.no_grad():
        ref = net.eval()(images.permute(0, 3, 1, 2).float() / 127.5 - 1.0)
    torch.testing.assert_close(tokens, ref)
    assert bb.cache_key != random_bb.cache_key  # cached features of the random tower are never reused
    with pytest.raises(ValueError, match="image_size=64, width=32"):
        build_backbone(BackboneConfig(image_size=128, image_width=32, image_weights=str(tmp_path / "t")))
    with pytest.raises(FileNotFoundError, match="cover train tower"):
        build_backbone(BackboneConfig(image_size=64, image_width=32, image_weights=str(tmp_path / "none")))


def test_a_zero_step_budget_is_refused():
    with pytest.raises(ValueError, match="steps"):
        TowerConfig(steps=0)


def _probe_error(tokens: torch.Tensor, labels: torch.Tensor, fit: np.ndarray, test: np.ndarray) -> float:
    """A fresh localisation probe (linear patch logits -> softmax -> expected position) fit on frozen tokens of
    the `fit` frames; mean image-plane error of present objects on the `test` frames. The same probe family
    for every tower, so the numbers compare the features, not the probes."""
    from cover.backbones.tower import LocalisationHead, localisation_loss

    grid = int(round(tokens.shape[1] ** 0.5))
    centres = patch_centres(grid)
    torch.manual_seed(0)
    head = LocalisationHead(tokens.shape[-1], labels.shape[1])
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    rows = np.flatnonzero(fit)
    rng = np.random.default_rng(0)
    for _ in range(200):
        idx = rows[rng.integers(0, len(rows), 64)]
        loss, _ = localisation_loss(head(tokens[idx]), labels[idx], centres, 0.6 * 2 / grid, 4.0, 0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        expected = torch.einsum("bpo,pc->boc", head(tokens[test]).softmax(1), centres)
        present = labels[test][..., 0] > 0.5
        return float((expected - labels[test][..., 1:3]).norm(dim=-1)[present].mean())


@pytest.mark.usefixtures("one_torch_thread")
def test_pretrained_tower_features_locate_objects_better_than_the_random_conv_net(tmp_path):
    """Frozen features of unseen layouts: where every object and the gripper are, read by a fresh probe."""
    from cover.backbones import BackboneConfig, build_backbone
    from cover.backbones.tower import object_labels
    from cover.data.generate import generate_dataset
    from cover.data.lerobot import load_windows

    generate_dataset(tmp_path / "train", 24, seed=1, image_size=128)
    generate_dataset(tmp_path / "probe", 16, seed=2, image_size=128)
    train, probe = load_windows(tmp_path / "train"), load_windows(tmp_path / "probe")
    cfg = dataclasses.replace(TOWER_PRESETS["quick"], image_size=128, width=128, val_fraction=0.0)
    pretrain_tower(train, tmp_path / "tower", cfg)
    labels = torch.from_numpy(object_labels(probe.objects))
    eps = np.unique(probe.episode)
    fit = np.isin(probe.episode, eps[: len(eps) // 2])  # probe fit and scored on different layouts
    errors = {}
    for name, weights in (("random", ""), ("pretrained", str(tmp_path / "tower"))):
        bb = build_backbone(BackboneConfig(image_size=128, image_width=128, image_weights=weights))
        with torch.no_grad():
            tokens, _ = bb.encode_images(torch.from_numpy(probe.images))
        errors[name] = _probe_error(tokens, labels, fit, ~fit)
    print(f"probe localisation error (half-image units): random {errors['random']:.3f}, pretrained {errors['pretrained']:.3f}")
    assert errors["pretrained"] < 0.75 * errors["random"], errors
