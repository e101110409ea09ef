"""InfoNCE / sigmoid losses against naive per-row references; all-gather parity across 2 gloo processes."""

from __future__ import annotations

import math
import socket

import pytest
import torch
import torch.nn.functional as F

from cover.loss import batch_top1, info_nce, sigmoid_loss


def _embeddings(b: int = 6, d: int = 5, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    ctx = F.normalize(torch.randn(b, d, generator=g, dtype=torch.float64), dim=-1)
    act = F.normalize(torch.randn(b, d, generator=g, dtype=torch.float64), dim=-1)
    return ctx, act


def _naive_info_nce(ctx, act, scale, same=None) -> float:
    """Alg. 1 written as loops; pairs with same[i][j] (i != j) are skipped in both denominators."""
    b = len(ctx)
    total = 0.0
    for i in range(b):
        s_ii = scale * float(ctx[i] @ act[i])
        den_fa = sum(
            math.exp(scale * float(ctx[i] @ act[j]))
            for j in range(b)
            if j == i or same is None or not same[i][j]
        )
        den_af = sum(
            math.exp(scale * float(ctx[j] @ act[i]))
            for j in range(b)
            if j == i or same is None or not same[j][i]
        )
        total += -(s_ii - math.log(den_fa)) - (s_ii - math.log(den_af))
    return total / (2 * b)


def _naive_sigmoid(ctx, act, scale, bias, same=None) -> float:
    b = len(ctx)
    total = 0.0
    for i in range(b):
        for j in range(b):
            positive = i == j or (same is not None and same[i][j])
            z = (1.0 if positive else -1.0) * (scale * float(ctx[i] @ act[j]) + bias)
            total += -math.log(1.0 / (1.0 + math.exp(-z)))
    return total / b


def test_info_nce_matches_loop_reference():
    ctx, act = _embeddings()
    got = info_nce(ctx, act, 7.0).item()
    assert got == pytest.approx(_naive_info_nce(ctx, act, 7.0), rel=1e-10)


def test_same_target_mask_removes_exactly_those_negatives():
    ctx, act = _embeddings(b=6)
    window_ids = torch.tensor([0, 0, 1, 2, 2, 2])
    same = window_ids[:, None] == window_ids[None, :]
    reference = _naive_info_nce(ctx, act, 5.0, same.tolist())
    assert info_nce(ctx, act, 5.0, same).item() == pytest.approx(reference, rel=1e-10)
    assert info_nce(ctx, act, 5.0, window_ids=window_ids).item() == pytest.approx(reference, rel=1e-10)
    # the mask matters: without it the loss differs
    assert abs(info_nce(ctx, act, 5.0).item() - reference) > 1e-3


def test_asymmetric_mask_uses_column_for_action_direction():
    ctx, act = _embeddings(b=4, seed=3)
    same = torch.zeros(4, 4, dtype=torch.bool)
    same[0, 2] = True  # context 0 / action 2 is not a negative, but context 2 / action 0 still is
    assert info_nce(ctx, act, 4.0, same).item() == pytest.approx(
        _naive_info_nce(ctx, act, 4.0, same.tolist())
    )


def test_sigmoid_loss_matches_loop_reference():
    ctx, act = _embeddings(seed=1)
    window_ids = torch.tensor([0, 1, 1, 2, 3, 3])
    same = (window_ids[:, None] == window_ids[None, :]).tolist()
    assert sigmoid_loss(ctx, act, 10.0, -3.0).item() == pytest.approx(_naive_sigmoid(ctx, act, 10.0, -3.0))
    got = sigmoid_loss(ctx, act, 10.0, -3.0, window_ids=window_ids).item()
    assert got == pytest.approx(_naive_sigmoid(ctx, act, 10.0, -3.0, same))


def test_bad_shapes_name_the_problem():
    ctx, act = _embeddings(b=4)
    with pytest.raises(ValueError, match="same_target must be"):
        info_nce(ctx, act, 1.0, torch.zeros(3, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match="both be"):
        info_nce(ctx, act[:3], 1.0)
    with pytest.raises(ValueError, match="either same_target or window_ids"):
        info_nce(ctx, act, 1.0, torch.zeros(4, 4, dtype=torch.bool), window_ids=torch.arange(4))


def test_batch_top1_counts_same_target_hits():
    ctx = torch.eye(3)
    act = torch.eye(3)[[1, 0, 2]]  # rows 0 and 1 swapped
    assert batch_top1(ctx, act) == pytest.approx((1 / 3, 1 / 3))
    same = torch.tensor([[1, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=torch.bool)
    assert batch_top1(ctx, act, same) == pytest.approx((1.0, 1.0))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _full_batch_reference(seed: int, b_global: int, loss_name: str):
    torch.manual_seed(seed)
    proj = torch.nn.Linear(8, 4, dtype=torch.float64)
    x = torch.randn(b_global, 8, dtype=torch.float64)
    y = torch.randn(b_global, 8, dtype=torch.float64)
    ids = torch.arange(b_global) // 2  # pairs of rephrases of one window
    return proj, x, y, ids


def _loss_of(proj, x, y, ids, loss_name):
    ctx = F.normalize(proj(x), dim=-1)
    act = F.normalize(proj(y), dim=-1)
    if loss_name == "info_nce":
        return info_nce(ctx, act, 3.0, window_ids=ids)
    return sigmoid_loss(ctx, act, 3.0, -1.0, window_ids=ids)


def _ddp_worker(rank: int, world: int, port: int, loss_name: str, queue) -> None:
    import torch.distributed as dist

    dist.init_process_group("gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world)
    try:
        proj, x, y, ids = _full_batch_reference(0, 8, loss_name)
        b = 8 // world
        sl = slice(rank * b, (rank + 1) * b)
        loss = _loss_of(proj, x[sl], y[sl], ids[sl], loss_name)
        loss.backward()
        grads = torch.cat([p.grad.flatten() for p in proj.parameters()])
        dist.all_reduce(grads)  # data parallel: average gradients over ranks
        grads /= world
        total = loss.detach().clone()
        dist.all_reduce(total)
        if rank == 0:
            queue.put(((total / world).item(), grads.tolist()))
    finally:
        dist.destroy_process_group()


@pytest.mark.parametrize("loss_name", ["info_nce", "sigmoid"])
def test_all_gather_loss_and_gradients_equal_full_batch(loss_name):
    import torch.multiprocessing as mp

    proj, x, y, ids = _full_batch_reference(0, 8, loss_name)
    loss = _loss_of(proj, x, y, ids, loss_name)
    loss.backward()
    ref_grads = torch.cat([p.grad.flatten() for p in proj.parameters()])

    ctx = mp.get_context("spawn")
    queue = ctx.SimpleQueue()
    mp.start_processes(
        _ddp_worker, args=(2, free_port(), loss_name, queue), nprocs=2, join=True, start_method="spawn"
    )
    dist_loss, dist_grads = queue.get()
    assert dist_loss == pytest.approx(loss.item(), rel=1e-10)
    torch.testing.assert_close(
        torch.tensor(dist_grads, dtype=torch.float64), ref_grads, rtol=1e-9, atol=1e-12
    )


def _naive_info_nce_extra(ctx, act, scale, extra, keep, same=None) -> float:
    """Loops: row i's f->a denominator holds the batch columns and the kept extra negatives of row i only."""
    b = len(ctx)
    total = 0.0
    for i in range(b):
        s_ii = scale * float(ctx[i] @ act[i])
        den_fa = sum(
            math.exp(scale * float(ctx[i] @ act[j])) for j in range(b) if j == i or same is None or not same[i][j]
        )
        den_fa += sum(math.exp(scale * float(ctx[i] @ extra[i][n])) for n in range(len(extra[i])) if keep[i][n])
        den_af = sum(
            math.exp(scale * float(ctx[j] @ act[i])) for j in range(b) if j == i or same is None or not same[j][i]
        )
        total += -(s_ii - math.log(den_fa)) - (s_ii - math.log(den_af))
    return total / (2 * b)


def test_info_nce_extra_negatives_match_enlarged_denominator_reference():
    ctx, act = _embeddings(b=5, d=4, seed=3)
    g = torch.Generator().manual_seed(9)
    extra = F.normalize(torch.randn(5, 3, 4, generator=g, dtype=torch.float64), dim=-1)
    keep = torch.tensor([[1, 1, 1], [0, 1, 1], [1, 0, 0], [0, 0, 0], [1, 1, 0]], dtype=torch.bool)
    window_ids = torch.tensor([0, 1, 1, 2, 3])
    same = (window_ids[:, None] == window_ids[None, :]).tolist()
    got = info_nce(ctx, act, 6.0, window_ids=window_ids, extra_actions=extra, extra_mask=keep).item()
    assert got == pytest.approx(_naive_info_nce_extra(ctx, act, 6.0, extra, keep.tolist(), same), rel=1e-10)
    # extra negatives only ever add to the denominator: the loss grows with them
    assert got > info_nce(ctx, act, 6.0, window_ids=window_ids).item()
    # all extras masked out is exactly the paper's loss
    none = info_nce(ctx, act, 6.0, window_ids=window_ids, extra_actions=extra, extra_mask=torch.zeros(5, 3, dtype=torch.bool))
    assert none.item() == pytest.approx(info_nce(ctx, act, 6.0, window_ids=window_ids).item(), rel=1e-12)


def test_info_nce_extra_negatives_shape_errors_name_the_problem():
    ctx, act = _embeddings(b=4, d=5)
    with pytest.raises(ValueError, match="extra_actions must be"):
        info_nce(ctx, act, 5.0, extra_actions=torch.zeros(3, 2, 5, dtype=torch.float64))
    with pytest.raises(ValueError, match="extra_mask must be"):
        info_nce(ctx, act, 5.0, extra_actions=torch.zeros(4, 2, 5, dtype=torch.float64), extra_mask=torch.ones(4, 3, dtype=torch.bool))


def _naive_info_nce_context_extra(ctx, act, scale, extra_ctx, keep, same) -> float:
    """Loops: row i's a->f denominator holds the batch's contexts and the kept extra contexts of row i only."""
    b = len(ctx)
    total = 0.0
    for i in range(b):
        s_ii = scale * float(ctx[i] @ act[i])
        den_fa = sum(math.exp(scale * float(ctx[i] @ act[j])) for j in range(b) if j == i or not same[i][j])
        den_af = sum(math.exp(scale * float(ctx[j] @ act[i])) for j in range(b) if j == i or not same[j][i])
        den_af += sum(math.exp(scale * float(extra_ctx[i][n] @ act[i])) for n in range(len(extra_ctx[i])) if keep[i][n])
        total += -(s_ii - math.log(den_fa)) - (s_ii - math.log(den_af))
    return total / (2 * b)


def test_info_nce_extra_contexts_match_the_enlarged_action_to_context_denominator():
    """Context negatives (the row's image under an instruction naming another object) join only the a->f
    denominator of their own row; masked slots leave it; the error names the argument."""
    ctx, act = _embeddings(b=5, d=4, seed=4)
    g = torch.Generator().manual_seed(11)
    extra = F.normalize(torch.randn(5, 2, 4, generator=g, dtype=torch.float64), dim=-1)
    keep = torch.tensor([[1, 1], [0, 1], [1, 0], [0, 0], [1, 1]], dtype=torch.bool)
    window_ids = torch.tensor([0, 1, 1, 2, 3])
    same = (window_ids[:, None] == window_ids[None, :]).tolist()
    got = info_nce(ctx, act, 6.0, window_ids=window_ids, extra_contexts=extra, extra_context_mask=keep).item()
    assert got == pytest.approx(_naive_info_nce_context_extra(ctx, act, 6.0, extra, keep.tolist(), same), rel=1e-10)
    none = info_nce(ctx, act, 6.0, window_ids=window_ids, extra_contexts=extra,
                    extra_context_mask=torch.zeros(5, 2, dtype=torch.bool))
    assert none.item() == pytest.approx(info_nce(ctx, act, 6.0, window_ids=window_ids).item(), rel=1e-12)
    with pytest.raises(ValueError, match="extra_contexts must be"):
        info_nce(ctx, act, 5.0, extra_contexts=torch.zeros(3, 2, 4, dtype=torch.float64))
    with pytest.raises(ValueError, match="extra_context_mask must be"):
        info_nce(ctx, act, 5.0, extra_contexts=extra, extra_context_mask=torch.ones(5, 3, dtype=torch.bool))


def test_near_duplicates_flags_exactly_the_close_chunks():
    from cover.loss import near_duplicates

    positive = torch.zeros(2, 3, 2)
    mask = torch.tensor([[True, True, False], [True, True, True]])
    extras = torch.zeros(2, 3, 3, 2)
    extras[0, 0] = 0.05  # RMS 0.05 over real steps: a duplicate at threshold 0.1
    extras[0, 1, :2] = 0.5  # far
    extras[0, 2, 2] = 9.0  # differs only on the padded step: still a duplicate
    extras[1, 0] = 0.2  # far
    extras[1, 1, 0, 0] = math.sqrt(6 * 0.09**2)  # one entry; RMS over 6 entries = 0.09: a duplicate
    extras[1, 2, 0, 0] = math.sqrt(6 * 0.11**2)  # RMS 0.11: not a duplicate
    got = near_duplicates(positive, extras, mask, threshold=0.1)
    assert got.tolist() == [[True, False, True], [False, True, False]]


def _naive_ranking(ctx, act, extra, scale, dist, keep, tau) -> float:
    """Loops: row i's list is [true chunk] + its kept extras; target softmax(-d / tau) with d = 0 for the true one."""
    total = 0.0
    for i in range(len(ctx)):
        logits = [scale * float(ctx[i] @ act[i])]
        d = [0.0]
        for n in range(len(extra[i])):
            if keep[i][n]:
                logits.append(scale * float(ctx[i] @ extra[i][n]))
                d.append(float(dist[i][n]))
        zl = math.log(sum(math.exp(v) for v in logits))
        zq = sum(math.exp(-v / tau) for v in d)
        total += -sum(math.exp(-dv / tau) / zq * (lv - zl) for lv, dv in zip(logits, d))
    return total / len(ctx)


def test_same_scene_ranking_matches_loop_reference_and_drops_masked_slots():
    from cover.loss import same_scene_ranking

    ctx, act = _embeddings(b=4, d=5, seed=5)
    g = torch.Generator().manual_seed(2)
    extra = F.normalize(torch.randn(4, 3, 5, generator=g, dtype=torch.float64), dim=-1)
    dist = torch.rand(4, 3, generator=g, dtype=torch.float64)
    keep = torch.tensor([[1, 1, 1], [1, 0, 1], [0, 0, 0], [1, 1, 0]], dtype=torch.bool)
    got = same_scene_ranking(ctx, act, extra, 7.0, dist, keep, 0.3).item()
    assert got == pytest.approx(_naive_ranking(ctx, act, extra, 7.0, dist.tolist(), keep.tolist(), 0.3), rel=1e-10)
    # a masked slot's chunk and distance do not matter
    extra2, dist2 = extra.clone(), dist.clone()
    extra2[1, 1], dist2[1, 1] = -extra[1, 1], 99.0
    assert same_scene_ranking(ctx, act, extra2, 7.0, dist2, keep, 0.3).item() == pytest.approx(got, rel=1e-12)
    with pytest.raises(ValueError, match="distance and rankable must be"):
        same_scene_ranking(ctx, act, extra, 7.0, dist[:, :2], keep, 0.3)
    with pytest.raises(ValueError, match="temperature must be > 0"):
        same_scene_ranking(ctx, act, extra, 7.0, dist, keep, 0.0)


def _naive_slot_ranking(ctx, extra, scale, dist, keep, tau) -> float:
    """Loops: row i's list is its kept extras only (no true chunk); rows with none leave the mean."""
    losses = []
    for i in range(len(ctx)):
        kept = [n for n in range(len(extra[i])) if keep[i][n]]
        if not kept:
            continue
        logits = [scale * float(ctx[i] @ extra[i][n]) for n in kept]
        d = [float(dist[i][n]) for n in kept]
        zl = math.log(sum(math.exp(v) for v in logits))
        zq = sum(math.exp(-v / tau) for v in d)
        losses.append(-sum(math.exp(-dv / tau) / zq * (lv - zl) for lv, dv in zip(logits, d)))
    return sum(losses) / len(losses)


def test_slot_ranking_without_the_true_chunk_matches_loop_reference():
    from cover.loss import same_scene_ranking

    ctx, act = _embeddings(b=4, d=5, seed=6)
    g = torch.Generator().manual_seed(3)
    extra = F.normalize(torch.randn(4, 3, 5, generator=g, dtype=torch.float64), dim=-1)
    dist = 1.0 + torch.rand(4, 3, generator=g, dtype=torch.float64)  # far from the truth, as at visited states
    keep = torch.tensor([[1, 1, 1], [1, 0, 1], [0, 0, 0], [1, 1, 0]], dtype=torch.bool)
    got = same_scene_ranking(ctx, act, extra, 7.0, dist, keep, 0.2, include_true=False).item()
    assert got == pytest.approx(_naive_slot_ranking(ctx, extra, 7.0, dist.tolist(), keep.tolist(), 0.2), rel=1e-10)
    # the true chunk no longer matters; with it in the list, slots ~1 unit away carry almost no target weight
    other = same_scene_ranking(ctx, -act, extra, 7.0, dist, keep, 0.2, include_true=False).item()
    assert other == pytest.approx(got, rel=1e-12)
    with_true = same_scene_ranking(ctx, act, extra, 7.0, dist, keep, 0.2)
    assert with_true.item() == pytest.approx(
        _naive_ranking(ctx, act, extra, 7.0, dist.tolist(), keep.tolist(), 0.2), rel=1e-10)
    # no row with a slot: zero, with a gradient path
    ctx.requires_grad_(True)
    none = same_scene_ranking(ctx, act, extra, 7.0, dist, torch.zeros_like(keep), 0.2, include_true=False)
    assert none.item() == 0.0 and none.requires_grad


def test_same_scene_ranking_orders_two_wrong_chunks_where_info_nce_does_not():
    """Hand-made: two wrong chunks, one near the expert's (d = 0.1) and one far (d = 2). InfoNCE pushes both down
    alike; the ranking term's gradient raises the near one's score and lowers the far one's."""
    from cover.loss import same_scene_ranking

    ctx = torch.tensor([[1.0, 0.0, 0.0]])
    act = torch.tensor([[1.0, 0.0, 0.0]])
    logits = torch.zeros(1, 2, requires_grad=True)  # the two wrong chunks' cosines, as free parameters

    def wrong(lg):
        # unit vectors with cosine lg to ctx
        return torch.stack([torch.stack([lg[0, n], torch.sqrt(1 - lg[0, n] ** 2), torch.zeros(())]) for n in range(2)])[None]

    loss = same_scene_ranking(ctx, act, wrong(logits), 5.0, torch.tensor([[0.1, 2.0]]), torch.ones(1, 2, dtype=torch.bool), 0.2)
    loss.backward()
    assert logits.grad[0, 0] < 0 < logits.grad[0, 1]  # descent raises the near chunk's score, lowers the far one's
    tied = torch.zeros(1, 2, requires_grad=True)
    info_nce(ctx, act, 5.0, extra_actions=wrong(tied)).backward()
    assert tied.grad[0, 0] > 0 and tied.grad[0, 0].item() == pytest.approx(tied.grad[0, 1].item())  # no order
