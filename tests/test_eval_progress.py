"""`cover demo` on a pipe or a log: periodic progress lines instead of bars."""

from __future__ import annotations

import io

from cover.eval.demo import _LineHooks


def test_line_hooks_print_start_periodic_and_final_lines():
    out = io.StringIO()
    hooks = _LineHooks(out, every_s=0.0)  # a line at every advance
    advance = hooks.stage("policy base", 4)
    for _ in range(4):
        advance(1)
    hooks.done("policy base", "4 steps")
    lines = out.getvalue().splitlines()
    assert "policy base: started (4 to do)" in lines[0]
    assert [line.split("] ")[1].split(" in ")[0] for line in lines[1:5]] == [f"policy base: {i}/4" for i in range(1, 5)]
    assert "s left" in lines[1] and "s left" not in lines[4]
    assert lines[-1].endswith("policy base done: 4 steps")


def test_line_hooks_stay_quiet_between_periods_but_report_the_end():
    out = io.StringIO()
    hooks = _LineHooks(out, every_s=3600.0)
    advance = hooks.stage("closed loop", 100)
    for _ in range(99):
        advance(1)
    assert len(out.getvalue().splitlines()) == 1  # only "started": no period has passed
    advance(1)
    assert out.getvalue().splitlines()[-1].split("] ")[1].startswith("closed loop: 100/100 in ")
