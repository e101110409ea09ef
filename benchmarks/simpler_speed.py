"""SIMPLER (ManiSkill 3, CPU) speed and scripted-expert success, in one run.

Measures, per task:
  * env steps/s with the observation rendered at the policy's resolution (128 px from a 160 × 120 camera frame,
    the real background overlay), driven by the scripted expert; medians over repeats (`render_observations=False`
    only skips the resize: ManiSkill renders the camera either way, so no "blind" rate is reported);
  * scripted-expert success over all of SIMPLER's episode configurations (goal >= 90 % each), in order, in one
    process.

The assets must be laid out first (`cover sim simpler-assets --from DIR --out ROOT`); pass ROOT as --assets.

    .venv/bin/python benchmarks/simpler_speed.py --assets /tmp/ms_assets
    .venv/bin/python benchmarks/simpler_speed.py --assets /tmp/ms_assets --tasks simpler/carrot_on_plate --repeats 1
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

TASKS = ("simpler/carrot_on_plate", "simpler/spoon_on_towel", "simpler/stack_green_on_yellow",
         "simpler/eggplant_in_basket")


def steps_per_s(task: str, config, steps: int, repeats: int) -> float:
    """Median env steps/s over `repeats` runs of `steps` expert-driven steps (resets not timed)."""
    from cover.sim.simpler.env import SimplerEnv
    from cover.sim.simpler.expert import SimplerExpert

    env = SimplerEnv(task, config)
    try:
        rates = []
        for r in range(repeats):
            expert, episode = SimplerExpert(), r * 1000
            env.reset(seed=episode, options={"episode_id": episode})
            elapsed, done = 0.0, 0
            while done < steps:
                action = expert.act(env)
                t0 = time.perf_counter()
                _, _, terminated, truncated, _ = env.step(action)
                elapsed += time.perf_counter() - t0
                done += 1
                if terminated or truncated:
                    episode += 1
                    env.reset(seed=episode, options={"episode_id": episode})
                    expert.reset()
            rates.append(steps / elapsed)
        return statistics.median(rates)
    finally:
        env.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--assets", default="", help="ManiSkill asset root ('' = $MS_ASSET_DIR, else ~/.maniskill)")
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--steps", type=int, default=120, help="env steps per speed repeat")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=128)
    args = ap.parse_args()

    from cover.sim.simpler.env import SimplerConfig
    from cover.sim.simpler.expert import evaluate_simpler_expert

    rendered = SimplerConfig(assets=args.assets, image_size=args.image_size)
    no_resize = dataclasses.replace(rendered, render_observations=False)  # as the expert statistics run
    rows = []
    for task in args.tasks:
        t0 = time.perf_counter()
        stats = evaluate_simpler_expert(task, config=no_resize)
        expert_s = time.perf_counter() - t0
        row = {
            "task": task,
            "rendered": steps_per_s(task, rendered, args.steps, args.repeats),
            "success": f"{stats.successes}/{stats.episodes}",
            "rate": stats.success_rate,
            "failed": stats.failed,
            "expert_s": expert_s,
        }
        rows.append(row)
        print(row, flush=True)
    print(f"\n| task | steps/s rendered at {args.image_size} px | expert success (all configs) "
          "| vs goal 90 % | failed configs | expert wall s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['task']} | {r['rendered']:.1f} | {r['success']} ({100 * r['rate']:.1f} %) "
              f"| {r['rate'] / 0.9:.2f}× | {r['failed']} | {r['expert_s']:.0f} |")


if __name__ == "__main__":
    main()
