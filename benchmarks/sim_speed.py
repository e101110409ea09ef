"""Simulator speed and expert quality on one CPU core.

Measures, in one run:
  * rendered env steps/s at 128 px (random Bridge actions; goal >= 200) and, for comparison, steps/s with
    rendering off and the cost of one 128 px render;
  * scripted-expert episodes/s, rendered and blind;
  * scripted-expert success per evaluation task and on the training mix (goal >= 95 % each).
Prints medians over repeats and the ratios to the goals.

    .venv/bin/python benchmarks/sim_speed.py                # full: 50 episodes per task
    .venv/bin/python benchmarks/sim_speed.py --episodes 10  # quicker
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # single-threaded numpy (set before numpy is imported)

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

import cover.sim  # noqa: E402, F401  (chooses the OpenGL backend, registers the envs)
from cover.sim.env import EnvConfig, TabletopEnv  # noqa: E402
from cover.sim.expert import ScriptedExpert, evaluate_expert, run_expert_episode  # noqa: E402
from cover.sim.tasks import EVAL_TASKS  # noqa: E402

STEPS_GOAL = 200.0
SUCCESS_GOAL = 0.95


def steps_per_second(config: EnvConfig, steps: int, seed: int) -> tuple[float, float]:
    """(steps per wall-clock second, steps per CPU second of this process); they differ on a shared machine."""
    env = TabletopEnv("tennis_in_basket", config=config)  # the most cluttered eval scene
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    actions = rng.uniform(low, high, size=(steps, 7)).astype(np.float32)
    env.reset(seed=seed)
    env.step(actions[0])  # the renderer is created lazily: keep its start-up out of the timing
    t0, c0 = time.perf_counter(), time.process_time()
    for i, a in enumerate(actions):
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset(seed=seed + i)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    env.close()
    return steps / dt, steps / dc


def render_ms(frames: int) -> float:
    env = TabletopEnv("tennis_in_basket")
    env.reset(seed=0)
    env._render_image()
    t0 = time.perf_counter()
    for _ in range(frames):
        env._render_image()
    dt = time.perf_counter() - t0
    env.close()
    return 1000 * dt / frames


def expert_episodes_per_second(config: EnvConfig, episodes: int) -> tuple[float, float]:
    env = TabletopEnv("train", config=config)
    expert = ScriptedExpert(noise=0.005, seed=0)
    run_expert_episode(env, expert, 0)  # warm-up (renderer creation)
    t0 = time.perf_counter()
    steps = sum(run_expert_episode(env, expert, s).steps for s in range(1, episodes + 1))
    dt = time.perf_counter() - t0
    env.close()
    return episodes / dt, steps / episodes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=600, help="env steps per speed repeat")
    p.add_argument("--repeats", type=int, default=5, help="speed repeats (the median is reported)")
    p.add_argument("--episodes", type=int, default=50, help="expert episodes per task for the success table")
    p.add_argument("--one-core", action="store_true", help="pin this process to CPU 0 (Linux)")
    args = p.parse_args()
    if args.one_core and hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {0})

    print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}  cpus visible={len(os.sched_getaffinity(0))}")
    rendered = [steps_per_second(EnvConfig(image_size=128), args.steps, r) for r in range(args.repeats)]
    blind = [steps_per_second(EnvConfig(render_observations=False), args.steps, r) for r in range(args.repeats)]
    renders = [render_ms(200) for _ in range(args.repeats)]
    r_med, b_med = statistics.median(w for w, _ in rendered), statistics.median(w for w, _ in blind)
    r_cpu, b_cpu = statistics.median(c for _, c in rendered), statistics.median(c for _, c in blind)
    print(f"rendered 128px env steps/s: median {r_med:.0f} per wall second (min {min(w for w, _ in rendered):.0f}), "
          f"{r_cpu:.0f} per CPU second; goal {STEPS_GOAL:.0f} -> ratio {r_med / STEPS_GOAL:.2f}x (wall), "
          f"{r_cpu / STEPS_GOAL:.2f}x (CPU)")
    print(f"blind env steps/s (physics only): median {b_med:.0f} wall, {b_cpu:.0f} CPU; 128px render "
          f"{statistics.median(renders):.2f} ms/frame wall; rendered/blind = {r_med / b_med:.2f}")

    n = max(5, args.episodes // 2)
    eps_r = [expert_episodes_per_second(EnvConfig(), n) for _ in range(3)]
    eps_b = [expert_episodes_per_second(EnvConfig(render_observations=False), n) for _ in range(3)]
    print(f"expert episodes/s (training mix, noise 0.005): rendered median {statistics.median(e for e, _ in eps_r):.2f}, "
          f"blind median {statistics.median(e for e, _ in eps_b):.2f}; mean episode length {eps_b[0][1]:.1f} steps")

    print(f"\nexpert success over {args.episodes} episodes each (seeds 0..{args.episodes - 1}, no noise / noise 0.01):")
    worst = 1.0
    for task in [t.id for t in EVAL_TASKS] + ["train"]:
        clean = evaluate_expert(task, args.episodes, seed=0)
        noisy = evaluate_expert(task, args.episodes, seed=0, noise=0.01)
        worst = min(worst, clean.success_rate, noisy.success_rate)
        print(f"  {task:<24} {clean.success_rate:6.1%}  {noisy.success_rate:6.1%}   mean steps {clean.mean_steps:5.1f} / "
              f"{noisy.mean_steps:5.1f}   failed seeds {clean.failed_seeds or '-'} / {noisy.failed_seeds or '-'}")
    print(f"worst task success {worst:.1%}; goal {SUCCESS_GOAL:.0%} -> ratio {worst / SUCCESS_GOAL:.2f}x")


if __name__ == "__main__":
    main()
