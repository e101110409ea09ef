import pytest

from cover.eval.sweeps import SweepConfig, plot_sweeps, run_sweeps


def test_sweeps_loop_and_ensemble_reuse(tmp_path):
    trained = []

    def train(axis, value, seed):
        trained.append((axis, value, seed))
        return {"axis": axis, "value": value, "members": 1}

    def combine(members):
        return {"members": len(members)}

    def evaluate(v):
        return 0.1 * v["members"] if "axis" not in v else 0.5

    cfg = SweepConfig(multiplicities=(8, 16), model_sizes=("tiny",), batch_sizes=(4,), epochs=(1,), ensemble_sizes=(1, 2, 4))
    out = run_sweeps(cfg, train, evaluate, combine)
    assert out["ensemble_size"] == [(1, pytest.approx(0.1)), (2, pytest.approx(0.2)), (4, pytest.approx(0.4))]
    assert [v for v, _ in out["multiplicity"]] == [8, 16]
    # 4 ensemble members trained once, reused for sizes 1, 2, 4
    assert sum(1 for a, _, _ in trained if a == "ensemble_size") == 4
    plot_sweeps(out, tmp_path / "s.png", chance=1 / 64)
    assert (tmp_path / "s.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="unknown sweep axes"):
        SweepConfig(axes=("width",))
