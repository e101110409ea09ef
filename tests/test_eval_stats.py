"""Wilson and paired-bootstrap intervals against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cover.eval.stats import bootstrap_interval, wilson_interval

Z = 1.959963984540054  # the 97.5 % normal quantile


def test_wilson_at_zero_and_all_successes():
    # p = 0: centre = half = z²/(2(n+z²)), so the interval is [0, z²/(n+z²)]; p = 1 mirrors it
    for n in (1, 10, 30):
        top = Z * Z / (n + Z * Z)
        zero, full = wilson_interval(0, n), wilson_interval(n, n)
        assert (zero.estimate, zero.low) == (0.0, 0.0) and zero.high == pytest.approx(top, abs=1e-12)
        assert (full.estimate, full.high) == (1.0, 1.0) and full.low == pytest.approx(1 - top, abs=1e-12)
    assert wilson_interval(0, 10).high == pytest.approx(0.2775, abs=1e-4)


def test_wilson_interior_cases():
    # 5 / 10: symmetric about 0.5, (z/(1+z²/n))·sqrt(0.025 + z²/400) either side
    half = Z / (1 + Z * Z / 10) * math.sqrt(0.25 / 10 + Z * Z / 400)
    mid = wilson_interval(5, 10)
    assert mid.low == pytest.approx(0.5 - half) and mid.high == pytest.approx(0.5 + half)
    assert (round(mid.low, 4), round(mid.high, 4)) == (0.2366, 0.7634)
    one = wilson_interval(1, 10)
    assert (round(one.low, 4), round(one.high, 4)) == (0.0179, 0.4042)
    wide, narrow = wilson_interval(15, 30, 0.99), wilson_interval(15, 30, 0.90)
    assert wide.low < narrow.low < 0.5 < narrow.high < wide.high


def test_wilson_rejects_bad_counts():
    with pytest.raises(ValueError, match="n >= 1"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match=r"\[0, 3\]"):
        wilson_interval(4, 3)
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 3, confidence=1.5)


def test_paired_bootstrap_degenerate_cases():
    rng = np.random.default_rng(0)
    same = [rng.integers(0, 2, 30) for _ in range(4)]
    d = bootstrap_interval(same, same)
    assert (d.estimate, d.low, d.high) == (0.0, 0.0, 0.0) and not d.excludes_zero
    # the same outcomes unpaired (one row's average alone) do vary from resample to resample
    assert bootstrap_interval(same).half_width > 0.02
    ones, zeros = [np.ones(30)] * 3, [np.zeros(30)] * 3
    d = bootstrap_interval(ones, zeros)
    assert (d.estimate, d.low, d.high) == (1.0, 1.0, 1.0) and d.excludes_zero
    # tasks are resampled separately: a task that always succeeds and one that never does average 0.5 exactly
    strat = bootstrap_interval([np.ones(8), np.zeros(8)])
    assert (strat.estimate, strat.low, strat.high) == (0.5, 0.5, 0.5)


def test_paired_bootstrap_two_episodes_by_enumeration():
    # differences [1, 0]: a resample's mean is 0, 0.5 or 1 with probability 1/4, 1/2, 1/4, so the 2.5 % and
    # 97.5 % percentiles are 0 and 1
    d = bootstrap_interval([[1, 0]], [[0, 0]], num_resamples=4000)
    assert (d.estimate, d.low, d.high) == (0.5, 0.0, 1.0)
    assert not d.excludes_zero


def test_paired_bootstrap_matches_the_normal_approximation():
    # 400 paired episodes whose differences are +1 (30 %), -1 (10 %), 0 (60 %): mean 0.2, sd sqrt(0.4 - 0.04)
    rng = np.random.default_rng(1)
    diff = rng.choice([1, -1, 0], size=400, p=[0.3, 0.1, 0.6])
    a = (diff == 1).astype(int)
    b = (diff == -1).astype(int)
    d = bootstrap_interval([a], [b], num_resamples=20_000, seed=3)
    se = diff.std() / math.sqrt(len(diff))
    assert d.estimate == pytest.approx(diff.mean())
    assert d.low == pytest.approx(diff.mean() - Z * se, abs=0.15 * Z * se)
    assert d.high == pytest.approx(diff.mean() + Z * se, abs=0.15 * Z * se)
    assert d.excludes_zero and d.to_dict()["significant"]


def test_bootstrap_rejects_unpaired_shapes():
    with pytest.raises(ValueError, match="same episodes per task"):
        bootstrap_interval([[1, 0, 1]], [[1, 0]])
    with pytest.raises(ValueError, match="at least one"):
        bootstrap_interval([[]])


def test_results_json_and_report_say_significant_only_where_the_interval_excludes_zero():
    from cover.eval.closed_loop import ClosedLoopConfig, EpisodeResult, aggregate
    from cover.eval.report import comparisons_markdown

    tasks = ("carrot_on_plate", "redbull_on_plate")  # one ID and one OOD task
    rows = ("base", "base+inst_aug", "base+cover")
    cfg = ClosedLoopConfig(rows=rows, tasks=tasks, episodes=10, seeds=(0, 1, 2), bootstrap_resamples=2000)
    # base and base+inst_aug succeed on the same layouts (every third); base+cover on every layout
    success = {"base": lambda j: j % 3 == 0, "base+inst_aug": lambda j: j % 3 == 0, "base+cover": lambda j: True}
    episodes = [
        EpisodeResult(row, task, "ins", seed, e, success[row](10 * seed + e), 5, 2, 0.1)
        for row in rows for task in tasks for seed in cfg.seeds for e in range(cfg.episodes)
    ]
    res = aggregate(episodes, cfg)
    cell = res["rows"]["base"]["tasks"]["carrot_on_plate"]
    assert (cell["successes"], cell["n"]) == (10, 30)  # j = 0, 3, ..., 27
    full = res["rows"]["base+cover"]["tasks"]["carrot_on_plate"]
    assert full["ci95"][1] == 100.0 and full["ci95"][0] == pytest.approx(100 * 30 / (30 + Z * Z))
    gain = res["comparisons"]["base+cover - base"]["ood"]
    assert gain["estimate"] == pytest.approx(100 * 20 / 30) and gain["significant"]
    same = res["comparisons"]["base+cover - base+inst_aug"]["id"]
    assert same["significant"] and same["low"] > 0
    # identical rows: the paired difference is exactly 0 with a zero-width interval, never significant
    cfg2 = ClosedLoopConfig(rows=("base", "base+inst_aug"), tasks=tasks, episodes=10, seeds=(0, 1, 2),
                            comparisons=(("base+inst_aug", "base"),), bootstrap_resamples=2000)
    tie = aggregate([e for e in episodes if e.row != "base+cover"], cfg2)
    d = tie["comparisons"]["base+inst_aug - base"]["id"]
    assert (d["estimate"], d["low"], d["high"], d["significant"]) == (0.0, 0.0, 0.0, False)
    text = comparisons_markdown(tie)
    assert "not significant" in text and "| significant" not in text
    assert "| significant |" in comparisons_markdown(res)


def test_an_interval_that_ends_exactly_at_zero_is_not_significant():
    """Three tasks of five paired episodes whose resampled mean differences reach exactly 0 at the 2.5th
    percentile. Summed in floats, one of them came out as +3.6e-17, and the interval [+0.0, +0.6] was called
    significant. The reference recomputes the same resamples (same generator, same draws) in exact fractions."""
    from fractions import Fraction

    a = [[1, 1, 1, 1, 1], [1, 0, 1, 0, 0], [1, 1, 1, 0, 1]]
    b = [[0, 1, 0, 1, 0], [1, 0, 0, 0, 0], [0, 0, 1, 1, 1]]
    iv = bootstrap_interval(a, b, num_resamples=200, seed=0)

    rng = np.random.default_rng(0)
    diffs = [[x - y for x, y in zip(ta, tb)] for ta, tb in zip(a, b)]
    exact = [Fraction(0)] * 200
    for d in diffs:
        idx = rng.integers(0, len(d), size=(200, len(d)))
        exact = [m + Fraction(sum(d[j] for j in row), len(d)) for m, row in zip(exact, idx.tolist())]
    exact = sorted(m / 3 for m in exact)
    pos = Fraction(25, 1000) * 199  # numpy's linear percentile: between order statistics floor(pos), floor(pos) + 1
    lo = exact[int(pos)] + (pos - int(pos)) * (exact[int(pos) + 1] - exact[int(pos)])
    assert lo == 0
    assert iv.low == 0.0 and not iv.excludes_zero
    assert iv.to_dict()["significant"] is False
    assert abs(iv.high - 0.6) < 1e-12 and abs(iv.estimate - float(Fraction(1, 3))) < 1e-12
