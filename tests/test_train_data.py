"""Synthetic windows, rephrase pairing, and the frozen-feature cache (hit, miss, corruption)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cover.data.augment import instruction_sets, load_rephrase_bank, rephrase_pairs
from cover.data.features import CacheError, FeatureCacheConfig, feature_cache, image_features, text_features
from cover.data.synthetic import COLOURS, SyntheticConfig, make_synthetic, preset, rephrase_bank


class CountingBackbone:
    """A deterministic stand-in for a Backbone that counts how often each tower runs."""

    def __init__(self, key: str = "fake-v1") -> None:
        self.key = key
        self.image_calls = 0
        self.text_calls = 0

    @property
    def cache_key(self) -> str:
        return self.key

    def encode_images(self, images: torch.Tensor):
        self.image_calls += 1
        x = images.float().mean(dim=(1, 2))  # (B, 3)
        tokens = torch.stack([x, x * 2, x * 3, -x], dim=1)  # (B, 4, 3)
        return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool)

    def encode_texts(self, texts: list[str]):
        self.text_calls += 1
        length = max(len(t.split()) for t in texts)
        tokens = torch.zeros(len(texts), length, 2)
        mask = torch.zeros(len(texts), length, dtype=torch.bool)
        for i, t in enumerate(texts):
            for j, w in enumerate(t.split()):
                tokens[i, j] = torch.tensor([len(w), j])
                mask[i, j] = True
        return tokens, mask


def test_synthetic_windows_are_episodes_whose_action_points_at_the_named_target():
    ds = make_synthetic(preset("tiny"))
    assert len(ds) == 12 * 8 and ds.images.dtype == np.uint8
    assert len(np.unique(ds.episode)) == 12
    for ep in np.unique(ds.episode):
        steps = ds.timestep[ds.episode == ep]
        assert (steps == np.arange(len(steps))).all()  # consecutive timesteps
    first = (ds.timestep == 0) & (ds.episode == 0)
    assert not ds.history_mask[first].any()  # no history before the episode start
    # once the approach ends the gripper sits on the shape the instruction names: the pixels just outside its
    # marker have that shape's colour, and the gripper is closed
    cfg = SyntheticConfig(episodes=12, episode_length=8, image_size=128, action_noise=0.0)
    clean = make_synthetic(cfg)
    arrive = round(cfg.approach_fraction * cfg.episode_length)
    for i in np.flatnonzero(clean.timestep == arrive):
        x, y = clean.states[i, :2]
        colour = next(c for c in COLOURS if f" {c} " in clean.instruction(i))
        px = clean.images[i, int(y * cfg.image_size), int((x + 0.065) * cfg.image_size)]
        assert np.abs(px.astype(int) - COLOURS[colour]).max() < 10, (clean.instruction(i), px)
        assert clean.chunks[i, 0, 6] == 0.0
    # same scene seed -> same data; the bank covers every template
    again = make_synthetic(preset("tiny"))
    assert np.array_equal(again.images, ds.images) and np.array_equal(again.chunks, ds.chunks)
    bank = rephrase_bank()
    assert set(ds.tasks) <= set(bank) and all(len(v) >= 4 for v in bank.values())


def test_synthetic_config_rejects_impossible_scenes():
    with pytest.raises(ValueError, match="objects"):
        SyntheticConfig(objects=99)


def test_rephrase_pairs_cover_every_window_times_every_rephrase():
    ds = make_synthetic(preset("tiny"))
    bank = {t: ["alt one " + t, "alt two " + t, t] for t in ds.tasks}  # the template repeated is deduplicated
    pairs = rephrase_pairs(ds, bank)
    assert len(pairs) == 3 * len(ds)
    assert np.array_equal(np.bincount(pairs.window, minlength=len(ds)), np.full(len(ds), 3))
    for w, t in zip(pairs.window[:9], pairs.text[:9]):
        assert pairs.texts[t].endswith(ds.instruction(w))
    capped = rephrase_pairs(ds, bank, max_rephrases=2)
    assert len(capped) == 2 * len(ds)
    assert len(rephrase_pairs(ds, None)) == len(ds)
    assert instruction_sets(["a"], {"a": ["b", "a", "c"]}) == [["a", "b", "c"]]


def test_bank_for_another_dataset_is_rejected(tmp_path):
    ds = make_synthetic(preset("tiny"))
    with pytest.raises(ValueError, match="none of the dataset"):
        rephrase_pairs(ds, {"open the drawer": ["pull the drawer open"]})
    bad = tmp_path / "bank.json"
    bad.write_text(json.dumps({"x": "not a list"}))
    with pytest.raises(ValueError, match="list of non-empty strings"):
        load_rephrase_bank(bad)
    with pytest.raises(FileNotFoundError, match="rephrase-bank"):
        load_rephrase_bank(tmp_path / "missing.json")


def test_feature_cache_hits_on_second_run_and_misses_for_another_backbone(tmp_path):
    ds = make_synthetic(preset("tiny"))
    cfg = FeatureCacheConfig(root=str(tmp_path), batch_size=32, dtype="float32")
    texts = ["go left", "pick up the small red ball", "go left"]
    bb = CountingBackbone()
    cache = feature_cache(bb, ds.images, texts, cfg)
    assert bb.image_calls == 3 and bb.text_calls == 1  # 96 frames in batches of 32; 2 unique strings
    ref_tokens, _ = bb.encode_images(torch.from_numpy(ds.images[:5]))
    tokens, mask = cache.images.gather(np.arange(5))
    torch.testing.assert_close(tokens, ref_tokens)
    assert isinstance(cache.images.tokens, np.memmap)
    txt, txt_mask = cache.texts.gather(cache.text_rows(["pick up the small red ball", "go left"]))
    assert txt.shape == (2, 6, 2) and txt_mask.sum(1).tolist() == [6, 2]

    bb.image_calls = bb.text_calls = 0
    again = feature_cache(bb, ds.images, texts, cfg)
    assert bb.image_calls == 0 and bb.text_calls == 0  # hit: no backbone call
    assert again.images.path == cache.images.path

    other = CountingBackbone(key="fake-v2")
    feature_cache(other, ds.images, texts, cfg)
    assert other.image_calls == 3 and other.text_calls == 1  # changed backbone key: miss

    changed = ds.images.copy()
    changed[0, 0, 0, 0] ^= 1
    _, hit = image_features(bb, changed, cfg)
    assert not hit  # one changed pixel: miss


def test_corrupt_cache_is_detected_and_rebuilt_or_reported(tmp_path):
    ds = make_synthetic(preset("tiny"))
    cfg = FeatureCacheConfig(root=str(tmp_path), batch_size=64)
    bb = CountingBackbone()
    table, _ = image_features(bb, ds.images, cfg)
    good = np.asarray(table.tokens).copy()
    path = table.path / "tokens.npy"
    raw = bytearray(path.read_bytes())
    raw[-10] ^= 0xFF  # flip bits inside the data
    path.write_bytes(bytes(raw))
    with pytest.raises(CacheError, match="checksum"):
        image_features(bb, ds.images, FeatureCacheConfig(root=str(tmp_path), on_corrupt="error"))
    bb.image_calls = 0
    table, hit = image_features(bb, ds.images, cfg)
    assert not hit and bb.image_calls == 2
    assert np.array_equal(np.asarray(table.tokens), good)
    (table.path / "mask.npy").write_bytes(b"short")
    with pytest.raises(CacheError, match="truncated"):
        image_features(
            bb, ds.images, FeatureCacheConfig(root=str(tmp_path), verify="size", on_corrupt="error")
        )


def test_text_cache_keys_on_the_instruction_list(tmp_path):
    cfg = FeatureCacheConfig(root=str(tmp_path))
    bb = CountingBackbone()
    _, index, hit = text_features(bb, ["a b", "c"], cfg)
    assert not hit and index == {"a b": 0, "c": 1}
    _, _, hit = text_features(bb, ["a b", "c", "a b"], cfg)
    assert hit  # duplicates do not change the unique list
    _, _, hit = text_features(bb, ["a b", "c", "d e f"], cfg)
    assert not hit


def test_split_by_template_shares_no_template_or_episode():
    from cover.data.synthetic import SyntheticConfig, make_synthetic

    data = make_synthetic(SyntheticConfig(episodes=60, seed=3))
    train, val = data.split_by_template(0.25, seed=1)
    train_templates = {train.instruction(i) for i in range(len(train))}
    val_templates = {val.instruction(i) for i in range(len(val))}
    assert val_templates and train_templates and not train_templates & val_templates
    assert not set(train.episode.tolist()) & set(val.episode.tolist())
    assert len(train) + len(val) == len(data)


def test_concat_windows_merges_tasks_by_instruction_and_keeps_episodes_apart():
    from cover.data.windows import concat_windows

    data = make_synthetic(SyntheticConfig(episodes=12, seed=3))
    a, b = data.subset(np.flatnonzero(data.episode < 6)), data.subset(np.flatnonzero(data.episode >= 6))
    # b as an independent dataset: its own task order and episode ids from 0, as a second generated dataset has
    order = list(reversed(b.tasks)) + ["an instruction no window uses"]
    b = type(b)(**{**b._arrays(), "task_index": np.asarray([order.index(b.tasks[t]) for t in b.task_index]),
                   "episode": b.episode - 6}, tasks=order)
    merged = concat_windows([a, b])
    assert len(merged) == len(a) + len(b) == len(data)
    # every window keeps its own instruction, whatever the parts' task orders were
    assert [merged.instruction(i) for i in range(len(merged))] == [data.instruction(i) for i in range(len(data))]
    assert merged.tasks[: len(a.tasks)] == a.tasks and "an instruction no window uses" in merged.tasks
    # b's episodes 0..5 were a's ids too: after the offset no id is shared, and each episode stays one id
    ea, eb = merged.episode[: len(a)], merged.episode[len(a):]
    assert not set(ea.tolist()) & set(eb.tolist())
    assert len(np.unique(eb)) == len(np.unique(b.episode)) and eb.min() == a.episode.max() + 1
    np.testing.assert_array_equal(merged.chunks, data.chunks)
    labelled = type(a)(**a._arrays(), keypoints=np.zeros((len(a), 4), np.float32), tasks=a.tasks)
    with pytest.raises(ValueError, match="same labels"):
        concat_windows([labelled, b])  # keypoints in one part only
    with pytest.raises(ValueError, match="at least one"):
        concat_windows([])


def test_fit_steps_cuts_and_pads_against_a_hand_made_case():
    from cover.data.windows import fit_steps

    chunks = np.arange(2 * 3 * 2, dtype=np.float64).reshape(2, 3, 2)  # (N=2, Ts=3, A=2)
    cut, cut_mask = fit_steps(chunks, 2)
    assert cut.dtype == np.float32 and cut.tolist() == [[[0, 1], [2, 3]], [[6, 7], [8, 9]]]
    assert cut_mask.tolist() == [[True, True], [True, True]]
    padded, pad_mask = fit_steps(chunks[:1], 5)
    assert padded.tolist() == [[[0, 1], [2, 3], [4, 5], [0, 0], [0, 0]]]
    assert pad_mask.tolist() == [[True, True, True, False, False]]
    # leading axes are kept: (L, NC, Ts, A)
    out, mask = fit_steps(np.ones((4, 2, 3, 7)), 6)
    assert out.shape == (4, 2, 6, 7) and mask.shape == (4, 2, 6) and mask[..., 3:].sum() == 0
