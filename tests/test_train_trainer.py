"""train_verifier end to end on synthetic windows: checkpoints, resume, modes, ensembles, held-out retrieval."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from cover.data.features import FeatureCacheConfig
from cover.data.synthetic import make_synthetic, preset, rephrase_bank
from cover.ensemble import VerifierEnsemble, load_verifier
from cover.training import checkpoint as ckpt
from cover.training.config import TrainConfig
from cover.training.trainer import PairSampler, lr_at, train_verifier
from cover.verifier import Verifier, VerifierConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _cfg(tmp_path, **overrides) -> TrainConfig:
    base = dict(
        steps=6, batch_size=16, micro_batch_size=0, interrupt_at=0, checkpoint_every=3, tensorboard=False,
        cache=FeatureCacheConfig(root=str(tmp_path / "cache")),
    )  # fmt: skip
    base.update(overrides)
    return TrainConfig.preset("debug", **base)


def _weights(folder) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "model.safetensors"))


def _same_weights(a, b) -> None:
    wa, wb = _weights(a), _weights(b)
    assert set(wa) == set(wb)
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], rtol=0, atol=0, msg=k)


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    cfg = TrainConfig(steps=100, warmup_steps=10, lr=1.0, min_lr_ratio=0.1)
    assert lr_at(0, cfg) == pytest.approx(0.1) and lr_at(9, cfg) == pytest.approx(1.0)
    assert lr_at(55, cfg) == pytest.approx(0.55) and lr_at(100, cfg) == pytest.approx(0.1)


def test_sampler_is_a_function_of_seed_and_step():
    a, b = PairSampler(50, 8, seed=3), PairSampler(50, 8, seed=3)
    assert np.array_equal(a.batch(7), b.batch(7)) and np.array_equal(a.batch(0), b.batch(0))
    epoch = np.concatenate([a.batch(s) for s in range(6)])
    assert len(np.unique(epoch)) == 48  # one epoch: no pair twice
    with pytest.raises(ValueError, match="exceeds the 10 training pairs"):
        PairSampler(10, 16, seed=0)


def test_debug_preset_interrupts_resumes_and_matches_an_uninterrupted_run(tmp_path, tiny_split):
    train, val = tiny_split
    debug = TrainConfig.preset("debug", cache=FeatureCacheConfig(root=str(tmp_path / "cache")))
    assert debug.interrupt_at == 2 and debug.micro_batch_size > 0  # resume and GradCache paths both run
    a = train_verifier(debug, train, val, rephrase_bank(), tmp_path / "a")
    b = train_verifier(
        dataclasses.replace(debug, interrupt_at=0), train, val, rephrase_bank(), tmp_path / "b"
    )
    _same_weights(tmp_path / "a" / "verifier", tmp_path / "b" / "verifier")
    assert a.members[0].final_loss == b.members[0].final_loss
    assert (tmp_path / "a" / "train_config.json").is_file() and (tmp_path / "a" / "result.json").is_file()
    assert json.loads((tmp_path / "a" / "result.json").read_text())["val_pool"] == a.val_pool


def test_killed_run_resumes_to_the_same_result(tmp_path, tiny_split):
    train, val = tiny_split
    cfg = _cfg(tmp_path)
    full = train_verifier(cfg, train, None, rephrase_bank(), tmp_path / "full")

    class Killed(Exception):
        pass

    def kill_after_4(info):
        if info.step == 4:
            raise Killed

    with pytest.raises(Killed):
        train_verifier(cfg, train, None, rephrase_bank(), tmp_path / "resumed", on_step=kill_after_4)
    root = tmp_path / "resumed" / "member-0" / "checkpoints"
    assert [p.name for p in ckpt.list_checkpoints(root)] == ["step-00000003"]  # step 4 was never saved
    resumed = train_verifier(cfg, train, None, rephrase_bank(), tmp_path / "resumed")
    _same_weights(tmp_path / "full" / "verifier", tmp_path / "resumed" / "verifier")
    assert resumed.members[0].final_loss == full.members[0].final_loss


def test_checkpoint_round_trip_restores_model_optimizer_and_rng(tmp_path, tiny_split):
    train, _ = tiny_split
    train_verifier(_cfg(tmp_path, steps=3), train, None, None, tmp_path / "run")
    folder = ckpt.latest_checkpoint(tmp_path / "run" / "member-0" / "checkpoints")
    assert folder is not None and folder.name == "step-00000003"
    state = ckpt.load_trainer_state(folder)
    assert state.step == 3 and "rng.torch" in state.tensors
    assert any(k.endswith(".exp_avg_sq") for k in state.tensors)
    assert not any(p.suffix in (".pt", ".pkl", ".bin") for p in folder.iterdir())  # nothing pickled
    verifier = Verifier.from_pretrained(folder)  # the checkpoint is a loadable verifier
    torch.testing.assert_close(verifier.head.action_mean, torch.from_numpy(train.action_stats().mean))


def test_resume_refuses_a_different_run(tmp_path, tiny_split):
    train, _ = tiny_split
    train_verifier(_cfg(tmp_path, steps=3), train, None, None, tmp_path / "run")
    with pytest.raises(ckpt.ResumeError, match="lr"):
        train_verifier(_cfg(tmp_path, steps=6, lr=0.1), train, None, None, tmp_path / "run")


def test_ensemble_members_share_the_cache_and_save_an_ensemble(tmp_path, tiny_split):
    train, val = tiny_split
    result = train_verifier(
        _cfg(tmp_path, steps=2, ensemble=2), train, val, rephrase_bank(), tmp_path / "ens"
    )
    assert [m.seed for m in result.members] == [0, 1]
    model = load_verifier(result.verifier_dir)
    assert isinstance(model, VerifierEnsemble) and len(model) == 2
    w0, w1 = model.heads[0].state_dict(), model.heads[1].state_dict()
    assert not torch.equal(w0["action_out.weight"], w1["action_out.weight"])  # seeds differ
    caches = sorted(p.name.split("-")[0] for p in (tmp_path / "cache").iterdir())
    assert caches == ["img", "img", "txt"]  # train + val frames, one text table, shared by both members


def test_end_to_end_mode_trains_the_image_tower(tmp_path, tiny_split):
    train, val = tiny_split
    cfg = _cfg(tmp_path, steps=2, mode="end_to_end", micro_batch_size=8)
    result = train_verifier(cfg, train, val, None, tmp_path / "e2e")
    weights = _weights(tmp_path / "e2e" / "verifier")
    tower = {k: v for k, v in weights.items() if k.startswith("backbone.image_tower.")}
    assert tower, "an end-to-end checkpoint must carry the trained image tower"
    from cover.backbones import build_backbone

    fresh = build_backbone(cfg.verifier.backbone).image_tower.state_dict()
    changed = [
        k for k, v in tower.items() if not torch.equal(v, fresh[k.removeprefix("backbone.image_tower.")])
    ]
    assert changed, "the image tower did not move"
    assert result.val_top1 is not None
    assert not (tmp_path / "cache").exists() or not any(
        p.name.startswith("img") for p in (tmp_path / "cache").iterdir()
    )


def test_sigmoid_loss_trains_and_checkpoints_its_bias(tmp_path, tiny_split):
    train, _ = tiny_split
    train_verifier(_cfg(tmp_path, steps=3, loss="sigmoid"), train, None, None, tmp_path / "sig")
    folder = ckpt.latest_checkpoint(tmp_path / "sig" / "member-0" / "checkpoints")
    bias = ckpt.load_trainer_state(folder).tensors["loss.logit_bias"]
    assert bias.item() != -10.0  # learned away from its init


def test_bad_configs_are_rejected_with_the_fix(tmp_path, tiny_split):
    train, _ = tiny_split
    with pytest.raises(ValueError, match="exceeds the"):
        train_verifier(_cfg(tmp_path, batch_size=100000), train, None, None, tmp_path / "x")
    with pytest.raises(ValueError, match="train_image_encoder"):
        TrainConfig(mode="end_to_end")
    with pytest.raises(ValueError, match="interrupt_at"):
        TrainConfig(steps=3, interrupt_at=3)


# Thresholds for the synthetic task (pool of 64, chance 1/64 = 1.6%): the action is only predictable from where
# the NAMED shape is in the frame, so beating chance needs both the image and the instruction.
def _synthetic_run(tmp_path, verifier_preset: str, steps: int, batch_size: int):
    data = make_synthetic(preset("small"))
    train, val = data.split_by_episode(0.2, seed=0)
    quick = TrainConfig.preset("quick")
    verifier = dataclasses.replace(VerifierConfig.preset(verifier_preset), logit_scale_init=30.0,
                                   backbone=quick.verifier.backbone)  # fmt: skip
    cfg = dataclasses.replace(
        quick, verifier=verifier, steps=steps, batch_size=batch_size, checkpoint_every=0, tensorboard=False,
        cache=FeatureCacheConfig(root=str(tmp_path / "cache")),
    )  # fmt: skip
    result = train_verifier(cfg, train, val, rephrase_bank(), tmp_path / "run")
    assert result.val_pool == 64 and result.val_windows == 1200
    print(
        f"held-out top-1 @64 ({verifier_preset}, {steps} steps): {result.val_top1:.3f} (chance {result.chance:.3f})"
    )
    return result


def test_training_beats_chance_fivefold_on_heldout_synthetic_episodes(tmp_path):
    assert _synthetic_run(tmp_path, "tiny", steps=250, batch_size=128).val_top1 >= 0.08  # 5x chance


@pytest.mark.slow
def test_training_reaches_high_heldout_retrieval_on_synthetic_episodes(tmp_path):
    assert _synthetic_run(tmp_path, "small", steps=600, batch_size=256).val_top1 >= 0.30  # 19x chance


def test_train_and_val_sharing_an_episode_is_an_error(tmp_path, tiny_split):
    train, _ = tiny_split
    with pytest.raises(ValueError, match="share .* episode"):
        train_verifier(_cfg(tmp_path), train, train.subset(np.arange(8)), None, tmp_path / "out")


def test_same_scene_negatives_reach_the_loss_with_their_mask(tmp_path, tiny_split, monkeypatch):
    from cover.training import trainer as trainer_module
    from cover.training.negatives import NegativesConfig

    train, val = tiny_split
    seen = []
    real = trainer_module.info_nce

    def spy(context, actions, scale, **kw):
        seen.append((context.shape[0], kw.get("extra_actions"), kw.get("extra_mask")))
        return real(context, actions, scale, **kw)

    monkeypatch.setattr(trainer_module, "info_nce", spy)
    policy = np.random.default_rng(0).normal(size=(len(train), 3, *train.chunks.shape[1:])).astype(np.float32)
    policy[:, 0] = train.chunks  # a sample equal to the expert chunk is a near-duplicate, never a negative
    cfg = _cfg(tmp_path, negatives=NegativesConfig(time_shift=2, policy=2))
    train_verifier(cfg, train, val, None, tmp_path / "out", policy_samples=policy)
    assert seen and all(extra is not None and extra.shape[:2] == (b, 4) for b, extra, _ in seen)
    assert all(mask is not None and mask.shape == (b, 4) for b, _, mask in seen)
    # GradCache micro-batches (debug preset: 4 per micro-batch) embed the same extras as one pass would
    cfg_gc = _cfg(tmp_path, negatives=NegativesConfig(time_shift=2, policy=2), micro_batch_size=4)
    seen.clear()
    train_verifier(cfg_gc, train, val, None, tmp_path / "out_gc", policy_samples=policy)
    assert all(extra.shape[:2] == (b, 4) for b, extra, _ in seen)


@pytest.mark.parametrize("dropout", [0.0, 0.5, 1.0])
def test_history_dropout_masks_that_share_of_pairs_in_both_gradcache_passes(tmp_path, tiny_split, monkeypatch, dropout):
    """Spy on the head's action inputs: the share of rows with a fully masked history (those the windows had
    unmasked) follows history_dropout; a masked row's history is zeroed; GradCache's two passes over one
    micro-batch mask the same rows, and its extra negatives share their row's history."""
    from cover.verifier import VerifierHead

    train, val = tiny_split
    calls = []
    real = VerifierHead.encode_actions

    def spy(self, histories, chunks, history_mask=None, chunk_mask=None):
        calls.append((torch.is_grad_enabled(), histories.detach().clone(), history_mask.clone()))
        return real(self, histories, chunks, history_mask, chunk_mask)

    monkeypatch.setattr(VerifierHead, "encode_actions", spy)
    assert train.history_mask.any(1).mean() > 0.5  # most windows have a history to drop
    cfg = _cfg(tmp_path, steps=20, history_dropout=dropout, micro_batch_size=4, checkpoint_every=0)
    train_verifier(cfg, train, None, None, tmp_path / "out")
    first = [c for c in calls if not c[0]]  # GradCache's no-grad pass, one call per micro-batch
    replay = [c for c in calls if c[0]]
    assert len(first) == len(replay) > 0
    for (_, h1, m1), (_, h2, m2) in zip(first, replay):
        assert torch.equal(m1, m2) and torch.equal(h1, h2)
    masks = torch.cat([m for _, _, m in first])
    hists = torch.cat([h for _, h, _ in first])
    assert not hists[~masks.any(1)].any()  # a masked row carries no actions
    natural = 1.0 - float(train.history_mask.any(1).mean())  # windows at an episode's first step
    dropped = float((~masks.any(1)).float().mean())
    expected = natural + (1 - natural) * dropout
    assert abs(dropped - expected) < 0.12, (dropped, expected)
    with pytest.raises(ValueError, match="history_dropout must be in"):
        TrainConfig(history_dropout=1.5)


def test_negative_bank_masks_duplicates_and_orders_policy_samples():
    from cover.training.negatives import NegativesConfig, build_negative_bank

    data = make_synthetic(preset("tiny"))
    stats = data.action_stats()
    n, t, a = data.chunks.shape
    far = data.chunks + 5 * stats.std  # far from the expert chunk
    near = data.chunks + 0.3 * stats.std  # RMS 0.3 normalised: a hard negative
    dup = data.chunks + 0.01 * stats.std  # a near-duplicate
    samples = np.stack([far, dup, near], axis=1).astype(np.float32)
    bank = build_negative_bank(data, NegativesConfig(policy=2, duplicate_threshold=0.1), stats, samples)
    # the closest non-duplicate first, then the duplicate is skipped in favour of the far one
    np.testing.assert_allclose(bank.chunks[:, 0][data.chunk_mask], near[data.chunk_mask], rtol=1e-6)
    np.testing.assert_allclose(bank.chunks[:, 1][data.chunk_mask], far[data.chunk_mask], rtol=1e-6)
    assert bank.valid.all()
    only_dups = build_negative_bank(data, NegativesConfig(policy=1, duplicate_threshold=0.1), stats, np.stack([dup], 1))
    assert not only_dups.valid.any()
    with pytest.raises(ValueError, match="counterfactual chunks"):
        build_negative_bank(data, NegativesConfig(counterfactual=1), stats)


def test_ranking_bank_keeps_drawn_order_and_ranks_near_duplicates():
    from cover.training.negatives import NegativesConfig, build_negative_bank

    data = make_synthetic(preset("tiny"))
    stats = data.action_stats()
    far = data.chunks + 2 * stats.std  # RMS distance 2 over real steps
    dup = data.chunks + 0.01 * stats.std
    near = data.chunks + 0.3 * stats.std
    samples = np.stack([far, dup, near], axis=1).astype(np.float32)
    cfg = NegativesConfig(policy=3, duplicate_threshold=0.1, rank_weight=1.0)
    bank = build_negative_bank(data, cfg, stats, samples)
    np.testing.assert_allclose(bank.chunks[:, 0][data.chunk_mask], far[data.chunk_mask], rtol=1e-6)  # as drawn
    np.testing.assert_allclose(bank.distance, np.tile([2.0, 0.01, 0.3], (len(data), 1)), rtol=1e-4)
    assert bank.valid[:, [0, 2]].all() and not bank.valid[:, 1].any()  # the duplicate is no InfoNCE negative
    assert bank.rankable.all()  # ... but it is ranked (close to the top)
    with pytest.raises(ValueError, match="rank_weight > 0 ranks same-scene slots"):
        NegativesConfig(rank_weight=1.0)


def test_policy_samples_under_rephrases_use_the_bank_at_the_stated_positions():
    from cover.training.negatives import sample_policy_chunks

    data = make_synthetic(preset("tiny"))
    bank = rephrase_bank()
    seen: list[str] = []

    class Recorder:
        chunk_size = data.chunks.shape[1]

        def sample_chunks(self, images, states, texts, noise=None):
            seen.extend(texts)
            return torch.zeros(len(texts), self.chunk_size, data.chunks.shape[2])

    sample_policy_chunks(Recorder(), data, 4, rephrases=bank, rephrased=2, batch_windows=5)
    grid = np.array(seen, dtype=object).reshape(len(data), 4)
    templates = np.array([data.instruction(i) for i in range(len(data))], dtype=object)
    assert (grid[:, [0, 2]] == templates[:, None]).all()  # positions 0, 2 under the template
    for i in range(len(data)):
        for s in (1, 3):
            assert grid[i, s] in bank[templates[i]]  # positions 1, 3 under one of its rephrases
    with pytest.raises(ValueError, match="pass the training bank"):
        sample_policy_chunks(Recorder(), data, 4, rephrased=2)


def test_ranking_term_reaches_the_loss_with_the_rows_distances(tmp_path, tiny_split, monkeypatch):
    from cover.training import trainer as trainer_module
    from cover.training.negatives import NegativesConfig

    train, val = tiny_split
    stats = train.action_stats()
    seen = []
    real = trainer_module.same_scene_ranking

    def spy(context, actions, extra, scale, distance, rankable, temperature, include_true=True):
        seen.append((distance.clone(), rankable.clone(), temperature, include_true))
        return real(context, actions, extra, scale, distance, rankable, temperature, include_true)

    monkeypatch.setattr(trainer_module, "same_scene_ranking", spy)
    offsets = np.array([0.5, 1.5])  # sample s sits at RMS distance offsets[s] in normalised units
    policy = np.stack([train.chunks + o * stats.std for o in offsets], 1).astype(np.float32)
    cfg = _cfg(tmp_path, negatives=NegativesConfig(policy=2, rank_weight=0.5, rank_temperature=0.3))
    train_verifier(cfg, train, val, None, tmp_path / "out", policy_samples=policy)
    assert len(seen) == cfg.steps
    for distance, rankable, temperature, include_true in seen:
        np.testing.assert_allclose(distance.numpy(), np.tile(offsets, (len(distance), 1)), rtol=1e-4)
        assert rankable.all() and temperature == 0.3 and include_true
    seen.clear()
    slots = NegativesConfig(policy=2, rank_weight=0.5, rank_true=False)
    train_verifier(_cfg(tmp_path, negatives=slots), train, val, None, tmp_path / "slots", policy_samples=policy)
    assert seen and not any(include_true for *_, include_true in seen)  # the slots ranked among themselves
    seen.clear()
    train_verifier(_cfg(tmp_path, negatives=NegativesConfig(policy=2)), train, val, None, tmp_path / "out0", policy_samples=policy)
    assert not seen  # rank_weight 0: InfoNCE only


def _with_scenes(data, scenes: list[tuple[str, ...]], templates: list[str]):
    """A copy of `data` whose templates are `templates` and whose window i holds the objects scenes[i % len]."""
    from cover.sim.objects import OBJECTS

    names = list(OBJECTS)
    out = data.subset(np.arange(len(data)))
    out.tasks = list(templates)
    out.task_index = np.arange(len(out)) % len(templates)
    objects = np.zeros((len(out), len(names) + 1, 6), np.float32)
    for i in range(len(out)):
        for name in scenes[i % len(scenes)]:
            objects[i, names.index(name), 0] = 1.0
    out.objects = objects
    return out


def test_swapped_instructions_name_another_graspable_object_of_the_scene():
    """Hand cases: the other graspable object with the same receiver; none when the scene holds no other
    graspable object (the plate and towel are receivers) or the template names no pair."""
    from cover.data.synthetic import make_synthetic, preset
    from cover.training.negatives import swapped_instructions

    base = make_synthetic(preset("tiny")).subset(np.arange(3))
    data = _with_scenes(base, [("carrot", "zucchini", "plate"), ("carrot", "plate", "towel"), ("carrot", "plate")],
                        ["put carrot on plate", "put carrot on plate", "move to the red block"])
    assert swapped_instructions(data) == ["put zucchini on plate", None, None]
    three = _with_scenes(base, [("eggplant", "carrot", "coke_can", "yellow_basket")], ["put eggplant into yellow basket"])
    picks = {s for seed in range(20) for s in swapped_instructions(three, seed)}
    assert picks == {"put carrot into yellow basket", "put coke can into yellow basket"}
    base.objects = None
    with pytest.raises(ValueError, match="scene-labels"):
        swapped_instructions(base)


def test_swapped_instruction_contexts_reach_the_action_to_context_denominator(tmp_path, tiny_split, monkeypatch):
    """NegativesConfig(instruction=1): every InfoNCE call gets one extra context per row, masked exactly where the
    row's scene holds no other graspable object, as one pass and through GradCache micro-batches."""
    from cover.training import trainer as trainer_module
    from cover.training.negatives import NegativesConfig

    train, val = tiny_split
    templates = ["put carrot on plate", "put eggplant on plate", "put spoon on towel"]
    scenes = [("carrot", "zucchini", "plate"), ("eggplant", "plate"), ("spoon", "carrot", "towel")]
    train, val = _with_scenes(train, scenes, templates), _with_scenes(val, scenes, templates)
    seen = []
    real = trainer_module.info_nce

    def spy(context, actions, scale, **kw):
        seen.append((context, kw.get("window_ids"), kw.get("extra_contexts"), kw.get("extra_context_mask")))
        return real(context, actions, scale, **kw)

    monkeypatch.setattr(trainer_module, "info_nce", spy)
    has_other = np.array([True, False, True])[np.arange(len(train)) % 3]
    for name, micro in (("one_pass", 0), ("gradcache", 4)):
        seen.clear()
        cfg = _cfg(tmp_path, negatives=NegativesConfig(instruction=1), micro_batch_size=micro)
        train_verifier(cfg, train, val, None, tmp_path / name)
        assert seen, name
        for context, ids, extra, mask in seen:
            assert extra.shape == (context.shape[0], 1, context.shape[1])
            assert mask[:, 0].tolist() == has_other[ids.numpy()].tolist()
            # another object named: another context than the row's own
            assert (extra[:, 0] - context).abs().amax(1)[mask[:, 0]].min() > 1e-4


def _with_counterfactuals(data, seed: int = 0):
    """A copy of `data` in scenes of carrot / zucchini / plate / towel, each window with two counterfactual chunks
    (random, distinct from its own) for recorded tasks: c = 0 the zucchini onto plate where it exists, c = 1 the
    carrot onto the towel on every other window only."""
    from cover.sim.objects import OBJECTS

    names = list(OBJECTS)
    out = _with_scenes(data, [("carrot", "zucchini", "plate", "towel")], ["put carrot on plate"])
    rng = np.random.default_rng(seed)
    n, t, a = out.chunks.shape
    out.counterfactuals = (rng.normal(size=(n, 2, t, a)) * out.chunk_mask[:, None, :, None]).astype(np.float32)
    out.counterfactual_mask = np.ones((n, 2), bool)
    out.counterfactual_mask[1::2, 1] = False
    objs = np.full((n, 2, 2), -1, np.int64)
    objs[:, 0] = [names.index("zucchini"), names.index("plate")]
    objs[0::2, 1] = [names.index("carrot"), names.index("towel")]
    out.counterfactual_objects = objs
    out.validate()
    return out


def test_mirror_pairs_name_the_counterfactual_task_and_decode_their_ids():
    from cover.data.synthetic import make_synthetic, preset
    from cover.training.negatives import MirrorPairs, counterfactual_instructions

    data = _with_counterfactuals(make_synthetic(preset("tiny")).subset(np.arange(6)))
    named = counterfactual_instructions(data)
    assert named[0] == ["put zucchini on plate", "put the carrot on the towel"]
    assert named[1] == ["put zucchini on plate", None]
    bank = {"put zucchini on plate": ["place the zucchini onto the plate"], "put carrot on plate": ["unrelated"]}
    mirror = MirrorPairs.of(data, bank)
    assert sorted(mirror.texts()) == ["place the zucchini onto the plate", "put the carrot on the towel", "put zucchini on plate"]
    rng = np.random.default_rng(0)
    ids = mirror.draw(np.array([1, 3]), 40, rng)  # rows whose window has only c = 0
    w, c, texts = mirror.decode(ids)
    assert set(w.tolist()) == {1, 3} and set(c.tolist()) == {0}
    assert set(texts) == {"put zucchini on plate", "place the zucchini onto the plate"}
    w, c, texts = mirror.decode(mirror.draw(np.array([0]), 40, rng))
    assert set(c.tolist()) == {0, 1} and all((ci == 1) == (tx == "put the carrot on the towel") for ci, tx in zip(c, texts))
    # a counterfactual equal to the window's own chunk (a shared approach) is no mirror: neither chunk is wrong
    data.counterfactuals[2, 1] = data.chunks[2]
    dedup = MirrorPairs.of(data, bank, stats=data.action_stats(), duplicate_threshold=0.15)
    assert dedup.valid()[2].tolist() == [True, False] and dedup.valid()[0].tolist() == [True, True]
    assert set(dedup.decode(dedup.draw(np.array([2]), 20, rng))[1].tolist()) == {0}
    data.counterfactual_mask[:] = False  # nothing covers the chunks any more
    with pytest.raises(ValueError, match="nothing to mirror"):
        MirrorPairs.of(data, bank)
    other = data.subset(np.arange(len(data)))
    other.objects, other.counterfactual_objects = other.objects[:, 1:], np.zeros_like(other.counterfactual_objects)
    with pytest.raises(ValueError, match="another object catalogue"):
        counterfactual_instructions(other)  # scene labels of a catalogue one object shorter
    data.counterfactual_objects = None
    with pytest.raises(ValueError, match="regenerate"):
        counterfactual_instructions(data)


def test_mirrored_pairs_join_the_batch_with_the_counterfactual_chunk_and_their_own_ids(tmp_path, tiny_split, monkeypatch):
    """NegativesConfig(mirror=0.5): each InfoNCE call gets half a batch more rows; each extra row scores its
    window's counterfactual chunk under the window's history with an id of its own (not masked against its
    window: they are each other's negative), its context differs from its window's (another instruction), and
    its extra negatives are masked out; the same as one pass and through GradCache micro-batches."""
    from cover.training import trainer as trainer_module
    from cover.training.negatives import NegativesConfig
    from cover.verifier import VerifierHead

    train, val = tiny_split
    train, val = _with_counterfactuals(train), _with_counterfactuals(val, seed=1)
    seen, chunks_seen = [], []
    real_nce, real_encode = trainer_module.info_nce, VerifierHead.encode_actions

    def spy_nce(context, actions, scale, **kw):
        seen.append((context.detach(), kw["window_ids"].clone(), kw.get("extra_mask")))
        return real_nce(context, actions, scale, **kw)

    def spy_encode(self, histories, chunks, history_mask=None, chunk_mask=None):
        chunks_seen.append((histories.detach().clone(), chunks.detach().clone()))
        return real_encode(self, histories, chunks, history_mask, chunk_mask)

    monkeypatch.setattr(trainer_module, "info_nce", spy_nce)
    monkeypatch.setattr(VerifierHead, "encode_actions", spy_encode)
    n = len(train)
    for name, micro in (("one_pass", 0), ("gradcache", 4)):
        seen.clear()
        chunks_seen.clear()
        cfg = _cfg(tmp_path, negatives=NegativesConfig(mirror=0.5, time_shift=1), micro_batch_size=micro)
        train_verifier(cfg, train, val, None, tmp_path / name)
        assert seen, name
        for context, ids, extra_mask in seen:
            assert context.shape[0] == 16 + 8
            own, mirrored = ids[:16], ids[16:]
            assert (own < n).all() and (mirrored >= n).all()
            w, c = (mirrored - n) // 2, (mirrored - n) % 2
            assert torch.isin(w, own).all()  # drawn from the batch's own windows
            assert train.counterfactual_mask[w.numpy(), c.numpy()].all()
            assert not extra_mask[16:].any()
            at = [int(np.flatnonzero(own.numpy() == wi)[0]) for wi in w.tolist()]
            assert (context[16:] - context[at]).abs().amax(1).min() > 1e-4  # another instruction
        # every chunk batch the head encoded holds, for the mirrored rows, exactly the counterfactual chunks
        # under their window's own history
        cf = torch.from_numpy(train.counterfactuals).reshape(-1, *train.chunks.shape[1:])
        hist = torch.from_numpy(train.histories)
        rows = [(h, ch) for h, ch in chunks_seen if ch.shape[0] in (24, 4)]
        matched = 0
        for h, ch in rows:
            for k in range(ch.shape[0]):
                hit = (cf - ch[k]).abs().amax((1, 2)) < 1e-6
                if hit.any():
                    window = int(torch.nonzero(hit)[0, 0]) // 2
                    assert torch.equal(h[k], hist[window])
                    matched += 1
        assert matched >= 8 * len(seen) // 2, matched


def test_metrics_log_holds_one_run_a_rerun_replaces_it_and_a_resume_continues_it(tmp_path, tiny_split):
    """Training twice into one folder from step 0 (a rerun, e.g. the demo's verifier stage again) leaves only the
    second run's lines; the debug preset's interrupt-and-resume appends to its own log, each step once."""
    train, val = tiny_split

    def steps_logged(folder):
        lines = [json.loads(line) for line in (folder / "member-0" / "metrics.jsonl").read_text().splitlines()]
        return [r["step"] for r in lines if "loss" in r], [r["loss"] for r in lines if "loss" in r]

    debug = TrainConfig.preset("debug", cache=FeatureCacheConfig(root=str(tmp_path / "cache")))
    train_verifier(debug, train, val, None, tmp_path / "run")  # interrupted at step 2, resumed from disk
    first_steps, _ = steps_logged(tmp_path / "run")
    assert first_steps == [1, 2, 3, 4]
    again = dataclasses.replace(debug, interrupt_at=0, resume=False, lr=debug.lr * 3)
    train_verifier(again, train, val, None, tmp_path / "run")
    second_steps, second_losses = steps_logged(tmp_path / "run")
    assert second_steps == [1, 2, 3, 4]
    alone = train_verifier(again, train, val, None, tmp_path / "alone")
    assert second_losses == steps_logged(tmp_path / "alone")[1] and alone.members
