"""`make mutation`: a seeded sample of mutmut's mutants per core module, run, scored, and written to a report.

mutmut 3 makes about 3,600 mutants of the core modules; each one runs the selected tests that call the mutated
function, so the whole set takes hours on a 2-core machine. A uniform random sample of N mutants per module
estimates each module's mutation score with a stated 95 % (Wilson) interval in a fraction of that time; the
sample is fixed by --seed, so two runs check the same mutants. `--all` runs every mutant instead.

    .venv/bin/python scripts/mutation.py                       # 60 mutants per module, 2 workers
    .venv/bin/python scripts/mutation.py --per-module 120 --modules cover.loss cover.ensemble
    .venv/bin/python scripts/mutation.py --all                 # every mutant (hours)

Killed = a selected test failed (or timed out) under the mutant. "no tests" (no selected test calls the
function) counts as surviving. The report lists every surviving mutant with its diff.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import subprocess
import sys
import time
from pathlib import Path

from cover.eval.stats import wilson_interval

MODULES = (
    "cover.loss",
    "cover.verifier",
    "cover.ensemble",
    "cover.inference.selection",
    "cover.inference.verified",
    "cover.inference.monitor",
    "cover.training.trainer",
    "cover.training.inputs",
)
KILLED = {"killed", "timeout", "segfault"}
# One mutant of a tiny, stable function: running it makes mutmut (re)generate every mutant and its test map.
BOOTSTRAP = "cover.inference.selection.x_gated__mutmut_1"
LINE = re.compile(r"^\s*(\S+): (.+)$")


def mutmut(root: Path, *args: str, capture: bool = True) -> str:
    exe = Path(sys.executable).with_name("mutmut")
    proc = subprocess.run([str(exe), *args], cwd=root, text=True, capture_output=capture)
    if proc.returncode != 0:
        tail = (proc.stdout or "")[-3000:] + (proc.stderr or "")[-3000:]
        raise SystemExit(f"mutmut {' '.join(args[:2])} … failed (exit {proc.returncode}):\n{tail}")
    return proc.stdout or ""


def statuses(root: Path) -> dict[str, str]:
    """{mutant name: status} of every generated mutant."""
    out = {}
    for line in mutmut(root, "results", "--all", "true").splitlines():
        match = LINE.match(line)
        if match:
            out[match.group(1)] = match.group(2).strip()
    return out


def module_of(name: str) -> str:
    """'cover.loss.x_info_nce__mutmut_3' or 'cover.verifier.xǁVerifierǁscore__mutmut_1' -> 'cover.loss'."""
    return name.split(".x", 1)[0] if ".x" in name else name.rsplit(".", 1)[0]


def sample(names: list[str], modules: tuple[str, ...], per_module: int, seed: int) -> dict[str, list[str]]:
    """A fixed, sorted random sample of up to `per_module` mutant names per module (all of them when fewer)."""
    out = {}
    for module in modules:
        pool = sorted(n for n in names if module_of(n) == module)
        if not pool:
            raise SystemExit(f"no mutants of {module}; is it listed in [tool.mutmut] only_mutate in pyproject.toml?")
        rng = random.Random(f"{seed}:{module}")
        out[module] = sorted(pool if per_module <= 0 or per_module >= len(pool) else rng.sample(pool, per_module))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--modules", nargs="+", default=list(MODULES))
    ap.add_argument("--per-module", type=int, default=60, help="mutants sampled per module")
    ap.add_argument("--all", action="store_true", help="run every mutant of the modules (hours)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-children", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--report", default="mutation-report.txt")
    args = ap.parse_args()
    root = Path(__file__).resolve().parents[1]
    start = time.perf_counter()
    mutmut(root, "run", "--max-children", "1", BOOTSTRAP)
    everything = statuses(root)
    chosen = sample(list(everything), tuple(args.modules), 0 if args.all else args.per_module, args.seed)
    names = [n for group in chosen.values() for n in group]
    print(f"running {len(names)} of {len(everything)} mutants ({args.max_children} workers)", flush=True)
    mutmut(root, "run", "--max-children", str(args.max_children), *names, capture=False)
    result = statuses(root)
    elapsed = time.perf_counter() - start

    scope = "every mutant" if args.all else f"a seeded sample (seed {args.seed}) of up to {args.per_module} per module"
    lines = [
        f"mutation score per module: {scope}; {elapsed / 60:.1f} min",
        "killed = a selected test failed or timed out; 'no tests' counts as surviving",
        "",
        f"{'module':28s} {'killed':>7s} {'run':>5s} {'of':>5s} {'score':>7s}  95 % interval",
    ]
    survivors = []
    for module, group in chosen.items():
        killed = sum(result.get(n) in KILLED for n in group)
        survivors += [(n, result.get(n, "missing")) for n in group if result.get(n) not in KILLED]
        total = sum(module_of(n) == module for n in everything)
        score = wilson_interval(killed, len(group)).scaled(100.0)
        lines.append(f"{module:28s} {killed:7d} {len(group):5d} {total:5d} {score.estimate:6.1f}%"
                     f"  [{score.low:.1f}, {score.high:.1f}]")
    lines += ["", f"surviving mutants: {len(survivors)}", ""]
    for name, status in survivors:
        lines += [f"== {name} ({status})", mutmut(root, "show", name).rstrip(), ""]
    report = Path(args.report)
    tmp = report.with_suffix(report.suffix + ".tmp")
    tmp.write_text("\n".join(lines) + "\n")
    tmp.replace(report)
    print("\n".join(lines[:len(chosen) + 5]))
    print(f"report: {report}")


if __name__ == "__main__":
    main()
