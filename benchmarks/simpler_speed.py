"""SIMPLER (ManiSkill 3, CPU) speed and scripted-expert success, in one run.

Measures, per task:
  * env steps/s with the observation rendered at the policy's resolution (128 px from a 160 × 120 camera frame,
    the real background overlay), driven by the scripted expert: the camera on every step, the camera on only at
    the end of each 4-step chunk (the closed loop's `observe_images` switch), and never (blind steps, as the
    expert statistics run); medians over repeats, the three interleaved within each repeat;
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


CAMERA_EVERY = {"every step": 1, "chunk ends": 4, "blind": 0}  # the camera is on at every n-th step (0: never)


def steps_per_s(task: str, config, steps: int, repeats: int) -> dict[str, float]:
    """Median env steps/s per `CAMERA_EVERY` mode over `repeats` runs of `steps` expert-driven steps each (resets
    not timed), the modes interleaved inside each repeat on the same episodes."""
    from cover.sim.simpler.env import SimplerEnv
    from cover.sim.simpler.expert import SimplerExpert

    env = SimplerEnv(task, config)
    try:
        rates: dict[str, list[float]] = {mode: [] for mode in CAMERA_EVERY}
        for r in range(repeats):
            for mode, every in CAMERA_EVERY.items():
                expert, episode = SimplerExpert(), r * 1000
                env.reset(seed=episode, options={"episode_id": episode})
                elapsed, done = 0.0, 0
                while done < steps:
                    action = expert.act(env)
                    env.observe_images = every > 0 and done % every == every - 1
                    t0 = time.perf_counter()
                    _, _, terminated, truncated, _ = env.step(action)
                    elapsed += time.perf_counter() - t0
                    done += 1
                    if terminated or truncated:
                        episode += 1
                        env.observe_images = True
                        env.reset(seed=episode, options={"episode_id": episode})
                        expert.reset()
                env.observe_images = True
                rates[mode].append(steps / elapsed)
        return {mode: statistics.median(v) for mode, v in rates.items()}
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
    print(f"\n| task | steps/s, camera every step at {args.image_size} px | at chunk ends (×) | blind (×) "
          "| expert success (all configs) | vs goal 90 % | failed configs | expert wall s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        every, ends, blind = (r["rendered"][m] for m in CAMERA_EVERY)
        print(f"| {r['task']} | {every:.1f} | {ends:.1f} ({ends / every:.2f}×) | {blind:.1f} ({blind / every:.2f}×) "
              f"| {r['success']} ({100 * r['rate']:.1f} %) | {r['rate'] / 0.9:.2f}× | {r['failed']} "
              f"| {r['expert_s']:.0f} |")


if __name__ == "__main__":
    main()
