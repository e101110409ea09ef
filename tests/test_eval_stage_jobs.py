"""`cover.eval.stages.policies.run_jobs`: jobs in spawned processes report progress and summaries; a failure
names the job and its error."""

from __future__ import annotations

import pytest

from cover.eval.progress import Hooks
from cover.eval.stages.policies import Job, run_jobs


def _count(n: int, progress) -> dict:
    for step in range(1, n + 1):
        progress(step)
    return {"steps": n}


def _sleep(seconds: float, progress) -> None:
    import time

    time.sleep(seconds)


def _fail(progress) -> None:
    progress(10)
    raise ValueError("the job's own error")


class _Recorder(Hooks):
    def __init__(self) -> None:
        self.advanced: dict[str, int] = {}

    def stage(self, name, total=None):
        self.advanced[name] = 0

        def advance(n=1):
            self.advanced[name] += n

        return advance


def test_jobs_report_every_step_and_their_summaries():
    hooks, done = _Recorder(), []
    run_jobs([Job("first job", 25, _count, (25,)), Job("second job", 10, _count, (10,))], hooks,
             lambda name, summary: done.append((name, summary)))
    assert sorted(done) == [("first job", {"steps": 25}), ("second job", {"steps": 10})]
    # reported every 10 steps and at the last one: each bar ends at its total
    assert hooks.advanced == {"first job": 25, "second job": 10}


def test_a_failing_job_raises_with_its_name_and_traceback_and_stops_the_others():
    import time

    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match=r"(?s)broken job failed:.*ValueError: the job's own error"):
        run_jobs([Job("broken job", 10, _fail, ()), Job("slow job", 1, _sleep, (120.0,))], _Recorder(),
                 lambda name, summary: None)
    assert time.perf_counter() - t0 < 60  # the sleeping job was stopped, not waited for
