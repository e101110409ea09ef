"""Test-time ensembles (paper §4.1): one backbone pass, embeddings averaged then re-normalised."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from cover.backbones import Backbone, build_backbone
from cover.ensemble import VerifierEnsemble, load_verifier, mean_embedding
from cover.types import ActionSpec
from cover.verifier import Verifier, VerifierConfig, VerifierHead

SPEC = ActionSpec(dim=7, history=6, chunk=4)
CFG = VerifierConfig.preset("debug", actions=SPEC)
TASKS = ["pick up the red can", "open the top drawer", "wipe the table"]


@pytest.fixture(scope="module")
def backbone() -> Backbone:
    return build_backbone(CFG.backbone)


def heads(backbone: Backbone, n: int) -> list[VerifierHead]:
    out = []
    for seed in range(n):
        torch.manual_seed(seed)  # members differ only in their seed (paper §4.1)
        out.append(VerifierHead(CFG, backbone.image_dim, backbone.text_dim).eval())
    return out


def batch(b: int = 3, n: int = 5) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (b, 40, 40, 3), dtype=torch.uint8, generator=g)
    return images, torch.randn(b * n, 6, 7, generator=g), torch.randn(b * n, 4, 7, generator=g)


def test_ensemble_of_one_equals_the_single_verifier(backbone: Backbone) -> None:
    (head,) = heads(backbone, 1)
    single, ens = Verifier(CFG, backbone, head).eval(), VerifierEnsemble(backbone, [head], CFG).eval()
    images, h, c = batch()
    with torch.no_grad():
        fs, fe = single.encode_context(images, TASKS), ens.encode_context(images, TASKS)
        as_, ae = single.encode_actions(h, c), ens.encode_actions(h, c)
        torch.testing.assert_close(fe, fs)
        torch.testing.assert_close(ae, as_)
        torch.testing.assert_close(
            ens.score(fe, ae.reshape(3, 5, -1)), single.score(fs, as_.reshape(3, 5, -1))
        )


def test_averaging_matches_a_manual_computation(backbone: Backbone) -> None:
    members = heads(backbone, 3)
    ens = VerifierEnsemble(backbone, members, CFG).eval()
    images, h, c = batch()
    with torch.no_grad():
        it, im = backbone.encode_images(images)
        tt, tm = backbone.encode_texts(TASKS)
        f_manual = sum(m.fuse(it, im, tt, tm) for m in members) / 3
        f_manual = f_manual / f_manual.norm(dim=-1, keepdim=True)
        a_manual = sum(m.encode_actions(h, c) for m in members) / 3
        a_manual = a_manual / a_manual.norm(dim=-1, keepdim=True)
        s_manual = torch.einsum("bd,bnd->bn", f_manual, a_manual.reshape(3, 5, -1))
        f, a = ens.encode_context(images, TASKS), ens.encode_actions(h, c)
        s = ens.score(f, a.reshape(3, 5, -1))
        # members disagree, so the ensemble is not any one of them
        assert (members[0].fuse(it, im, tt, tm) - f).abs().max() > 1e-3
    torch.testing.assert_close(f, f_manual, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(a, a_manual, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(s, s_manual, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(mean_embedding([F.normalize(torch.ones(4), dim=0)] * 2), torch.full((4,), 0.5))


def test_one_backbone_pass_for_all_members(backbone: Backbone, monkeypatch: pytest.MonkeyPatch) -> None:
    ens = VerifierEnsemble(backbone, heads(backbone, 4), CFG).eval()
    calls = {"images": 0, "texts": 0}
    real_images, real_texts = backbone.encode_images, backbone.encode_texts

    def count_images(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        calls["images"] += 1
        return real_images(x)

    def count_texts(x: list[str]) -> tuple[torch.Tensor, torch.Tensor]:
        calls["texts"] += 1
        return real_texts(x)

    monkeypatch.setattr(backbone, "encode_images", count_images)
    monkeypatch.setattr(backbone, "encode_texts", count_texts)
    images, _, _ = batch()
    ens.cache_texts(TASKS)
    with torch.no_grad():
        ens.encode_context(images, TASKS)
        ens.encode_context(images, TASKS)
    assert calls == {"images": 2, "texts": 1}  # texts came from the boot-time cache


def test_checkpoint_round_trip_and_detection(tmp_path: Path, backbone: Backbone) -> None:
    ens = VerifierEnsemble(backbone, heads(backbone, 3), CFG).eval()
    ens.save_pretrained(tmp_path / "ens")
    Verifier(CFG, backbone, heads(backbone, 1)[0]).save_pretrained(tmp_path / "one")
    loaded = load_verifier(tmp_path / "ens", backbone=backbone)
    assert isinstance(loaded, VerifierEnsemble) and len(loaded) == 3
    assert isinstance(load_verifier(tmp_path / "one", backbone=backbone), Verifier)
    images, h, c = batch()
    with torch.no_grad():
        s0 = ens.score(ens.encode_context(images, TASKS), ens.encode_actions(h, c).reshape(3, 5, -1))
        s1 = loaded.score(loaded.encode_context(images, TASKS), loaded.encode_actions(h, c).reshape(3, 5, -1))
    torch.testing.assert_close(s1, s0, rtol=0, atol=0)


def test_from_verifiers_and_bad_members(backbone: Backbone) -> None:
    vs = [Verifier(CFG, backbone, h) for h in heads(backbone, 2)]
    ens = VerifierEnsemble.from_verifiers(vs)
    assert ens.backbone is backbone and len(ens) == 2
    with pytest.raises(ValueError, match="at least one"):
        VerifierEnsemble(backbone, [], CFG)
    other = VerifierConfig.preset("debug", actions=ActionSpec(dim=7, history=2, chunk=4))
    with pytest.raises(ValueError, match="member 1 has a different architecture"):
        VerifierEnsemble(
            backbone, [vs[0].head, VerifierHead(other, backbone.image_dim, backbone.text_dim)], CFG
        )


def test_score_combination_equals_the_mean_of_member_cosines(backbone: Backbone, tmp_path: Path) -> None:
    members = heads(backbone, 3)
    ens = VerifierEnsemble(backbone, members, CFG, combine="scores").eval()
    images, h, c = batch()
    with torch.no_grad():
        scores = ens.score(ens.encode_context(images, TASKS), ens.encode_actions(h, c).reshape(3, 5, -1))
        # naive reference: each member alone, its own cosines, then the plain mean
        singles = [Verifier(CFG, backbone, m).eval() for m in members]
        ref = torch.stack(
            [v.score(v.encode_context(images, TASKS), v.encode_actions(h, c).reshape(3, 5, -1)) for v in singles]
        ).mean(0)
        paper = VerifierEnsemble(backbone, members, CFG).eval()
        by_embeddings = paper.score(paper.encode_context(images, TASKS), paper.encode_actions(h, c).reshape(3, 5, -1))
    torch.testing.assert_close(scores, ref, rtol=1e-5, atol=1e-6)
    assert not torch.allclose(by_embeddings, ref, atol=1e-3)  # the paper's rule is a different number
    ens.save_pretrained(tmp_path / "ens")
    assert load_verifier(tmp_path / "ens").combine == "scores"
    assert load_verifier(tmp_path / "ens", combine="embeddings").combine == "embeddings"
    with pytest.raises(ValueError, match="combine rule"):
        VerifierEnsemble(backbone, members, CFG, combine="max")


@pytest.mark.parametrize("combine", ["embeddings", "scores"])
def test_one_image_under_k_instructions_equals_k_separate_encodings(backbone: Backbone, combine: str) -> None:
    ens = VerifierEnsemble(backbone, heads(backbone, 2), CFG, combine=combine).eval()
    images, _, _ = batch(b=1)
    with torch.no_grad():
        separate = torch.cat([ens.encode_context(images, [t]) for t in TASKS])
        together = ens.encode_context_texts(images, TASKS)
    assert together.shape == separate.shape == (3, ens.encode_context(images, TASKS[:1]).shape[1])
    torch.testing.assert_close(together, separate, atol=1e-5, rtol=0)


def test_pooled_runs_score_as_the_mean_of_every_heads_own_cosine(tmp_path: Path) -> None:
    import dataclasses
    import shutil

    from cover.backbones.convnet import PatchConvNet
    from cover.backbones.tower import TowerConfig, save_tower
    from cover.training.cli import pool_verifiers

    # one pretrained tower, copied to a second path as a second training run would have it
    size, width = CFG.backbone.image_size, CFG.backbone.image_width
    torch.manual_seed(3)
    save_tower(tmp_path / "t1", PatchConvNet(size, width), TowerConfig(image_size=size, width=width), {"frames": 0})
    shutil.copytree(tmp_path / "t1", tmp_path / "t2")
    cfgs = [dataclasses.replace(CFG, backbone=dataclasses.replace(CFG.backbone, image_weights=str(tmp_path / t)))
            for t in ("t1", "t2")]
    bb1, bb2 = build_backbone(cfgs[0].backbone), build_backbone(cfgs[1].backbone)
    assert bb1.cache_key == bb2.cache_key  # the key follows the weights, not the path
    made = []
    for seed, cfg in ((0, cfgs[0]), (1, cfgs[0]), (2, cfgs[1])):
        torch.manual_seed(seed)
        made.append(VerifierHead(cfg, bb1.image_dim, bb1.text_dim).eval())
    VerifierEnsemble(bb1, made[:2], cfgs[0], combine="scores").save_pretrained(tmp_path / "run1")
    Verifier(cfgs[1], bb2, made[2]).save_pretrained(tmp_path / "run2")
    pool_verifiers(["--verifiers", str(tmp_path / "run1"), str(tmp_path / "run2"), "--out", str(tmp_path / "pool")])
    pooled = load_verifier(tmp_path / "pool").eval()
    assert isinstance(pooled, VerifierEnsemble) and len(pooled) == 3 and pooled.combine == "scores"
    images, h, cks = batch()
    with torch.no_grad():
        got = pooled.score(pooled.encode_context(images, TASKS), pooled.encode_actions(h, cks).reshape(3, 5, -1))
        # naive reference: each head's own cosine, averaged
        it, im = bb1.encode_images(images)
        tt, tm = bb1.encode_texts(TASKS)
        cos = []
        for head in made:
            f = F.normalize(head.fuse(it, im, tt, tm), dim=-1)
            g = F.normalize(head.encode_actions(h, cks), dim=-1).reshape(3, 5, -1)
            cos.append(torch.einsum("bd,bnd->bn", f, g))
    torch.testing.assert_close(got, torch.stack(cos).mean(0), rtol=1e-5, atol=1e-5)


def test_pool_refuses_other_towers_and_other_architectures(backbone: Backbone, tmp_path: Path) -> None:
    import dataclasses

    from cover.training.cli import pool_verifiers

    (a,) = heads(backbone, 1)
    Verifier(CFG, backbone, a).save_pretrained(tmp_path / "one")
    wider = dataclasses.replace(CFG, embed_dim=CFG.embed_dim * 2)
    torch.manual_seed(5)
    other = Verifier(wider, backbone, VerifierHead(wider, backbone.image_dim, backbone.text_dim))
    other.save_pretrained(tmp_path / "wide")
    with pytest.raises(SystemExit, match="another head architecture than model 0: embed_dim"):
        pool_verifiers(["--verifiers", str(tmp_path / "one"), str(tmp_path / "wide"), "--out", str(tmp_path / "p")])
    with pytest.raises(SystemExit, match="pool-verifiers"):
        pool_verifiers(["--verifiers", str(tmp_path / "missing"), "--out", str(tmp_path / "p")])
    assert not (tmp_path / "p").exists()  # nothing half-written


def test_pool_refuses_heads_over_other_towers(backbone: Backbone) -> None:
    import dataclasses

    (a,) = heads(backbone, 1)
    seeded = dataclasses.replace(CFG, backbone=dataclasses.replace(CFG.backbone, seed=CFG.backbone.seed + 1))
    other_backbone = build_backbone(seeded.backbone)
    torch.manual_seed(3)
    b = VerifierHead(seeded, other_backbone.image_dim, other_backbone.text_dim)
    with pytest.raises(ValueError, match="reads other frozen towers than model 0"):
        VerifierEnsemble.pool([Verifier(CFG, backbone, a), Verifier(seeded, other_backbone, b)])
