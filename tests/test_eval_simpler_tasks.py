"""SIMPLER task ids in the closed-loop table: ID / OOD split, averages and paired differences, red-team plan."""

from __future__ import annotations

import pytest

from cover.eval.closed_loop import ClosedLoopConfig, EpisodeResult, aggregate
from cover.eval.report import task_split
from cover.sim.simpler.tasks import TASKS as SIMPLER_TASKS


def test_task_split_follows_each_suite_and_names_an_unknown_task():
    assert task_split("carrot_on_plate") == "id" and task_split("tennis_in_basket") == "ood"
    assert task_split("simpler/spoon_on_towel") == "id"
    assert task_split("simpler/eggplant_on_plate") == "ood"  # a carrot beside it: the OOD variant
    with pytest.raises(KeyError, match="simpler/nope"):
        task_split("simpler/nope")
    with pytest.raises(ValueError, match="simpler/nope"):
        ClosedLoopConfig(tasks=("carrot_on_plate", "simpler/nope"))
    assert task_split("my_own_task") is None  # a custom env factory's task: in neither average


def test_a_task_of_neither_split_is_reported_but_not_averaged():
    cfg = ClosedLoopConfig(rows=("base",), tasks=("carrot_on_plate", "my_own_task"), episodes=2, seeds=(0,),
                           comparisons=(), bootstrap_resamples=50)
    out = aggregate(_episodes("base", "carrot_on_plate", [True, False]) + _episodes("base", "my_own_task", [True, True]),
                    cfg)
    row = out["rows"]["base"]
    assert row["tasks"]["my_own_task"]["mean"] == 100.0
    assert row["id_avg"] == pytest.approx(50.0) and row["ood_avg"] is None


def _episodes(row: str, task: str, outcomes: list[bool]) -> list[EpisodeResult]:
    return [EpisodeResult(row, task, "x", 0, i, ok, 10, 1, 0.0) for i, ok in enumerate(outcomes)]


def test_aggregate_averages_simpler_tasks_by_their_split():
    tasks = ("simpler/carrot_on_plate", "simpler/spoon_on_towel", "simpler/yellow_block_on_plate")
    cfg = ClosedLoopConfig(rows=("base", "base+cover"), tasks=tasks, episodes=4, seeds=(0,),
                           comparisons=(("base+cover", "base"),), bootstrap_resamples=200)
    eps = (_episodes("base", tasks[0], [True, False, False, False])  # 25 %
           + _episodes("base", tasks[1], [True, True, False, False])  # 50 %
           + _episodes("base", tasks[2], [False] * 4)  # 0 %
           + _episodes("base+cover", tasks[0], [True] * 4)
           + _episodes("base+cover", tasks[1], [True, True, False, False])
           + _episodes("base+cover", tasks[2], [True, False, False, False]))
    out = aggregate(eps, cfg)
    base, cover = out["rows"]["base"], out["rows"]["base+cover"]
    assert base["id_avg"] == pytest.approx(37.5) and base["ood_avg"] == pytest.approx(0.0)
    assert cover["id_avg"] == pytest.approx(75.0) and cover["ood_avg"] == pytest.approx(25.0)
    diff = out["comparisons"]["base+cover - base"]
    assert diff["id"]["estimate"] == pytest.approx(37.5) and diff["ood"]["estimate"] == pytest.approx(25.0)


def test_redteam_plan_covers_every_simpler_task_with_its_own_instruction():
    from cover.eval.agents import redteam_plan

    instructions, rephrases, random = redteam_plan(list(SIMPLER_TASKS))
    # SIMPLER's own tasks take the paper's red-team instructions (written for them)
    assert instructions["simpler/carrot_on_plate"] == ["Balance the carrot on the ceramic platter."]
    for task, t in SIMPLER_TASKS.items():
        (red,) = instructions[task]
        assert red != t.instruction and len(rephrases[red]) == 8 and random[red] in rephrases[red]
    # every entry was written for the task it serves: its "original" is the task's own instruction
    from cover.eval.agents import redteam_entry

    assert {task: redteam_entry(task)["original"] for task in SIMPLER_TASKS} == {
        task: t.instruction for task, t in SIMPLER_TASKS.items()
    }
    with pytest.raises(KeyError, match="simpler/nope"):
        redteam_plan(["simpler/nope"])


def test_report_columns_put_simpler_id_tasks_before_ood_ones():
    from cover.eval.report import closed_loop_markdown

    tasks = ("simpler/yellow_block_on_plate", "simpler/spoon_on_towel", "simpler/carrot_on_plate")  # OOD first
    cfg = ClosedLoopConfig(rows=("base",), tasks=tasks, episodes=1, seeds=(0,), comparisons=(), bootstrap_resamples=20)
    out = aggregate([e for t in tasks for e in _episodes("base", t, [True])], cfg)
    header = closed_loop_markdown(out).splitlines()[0]
    cols = [c.strip() for c in header.strip("|").split("|")]
    assert cols[1:4] == ["simpler/spoon_on_towel", "simpler/carrot_on_plate", "simpler/yellow_block_on_plate"]
