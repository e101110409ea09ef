"""Cost of imagining an expert chunk (`cover.sim.expert.imagine_chunk`) against plain env steps, on one core.

At every state of noise-free expert episodes in the most cluttered evaluation scene it times, per call:
  imagine   imagine_chunk(env, task, T): snapshot, T - 1 blind steps of a fresh expert (T actions), restore;
  snapshot  snapshot (reusing its buffers) + restore alone;
  step      one env step with rendering (128 px) and one without.
Prints medians in µs and the ratio imagine / rendered step (the cost of one counterfactual label per frame
of generated data, relative to producing the frame).

    .venv/bin/python benchmarks/imagine_chunk.py [--episodes 5] [--chunk 4]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import cover.sim  # noqa: E402, F401  (chooses the OpenGL backend)
from cover.sim.env import TabletopEnv  # noqa: E402
from cover.sim.expert import ScriptedExpert, imagine_chunk  # noqa: E402


def _us(fn, *args) -> float:
    t0 = time.perf_counter()
    fn(*args)
    return 1e6 * (time.perf_counter() - t0)


def _snapshot_restore(env: TabletopEnv, reuse) -> None:
    env.restore(env.snapshot(reuse=reuse))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--chunk", type=int, default=4, help="T, steps per imagined chunk")
    args = p.parse_args()
    env = TabletopEnv("tennis_in_basket")
    blind = TabletopEnv("tennis_in_basket", render_observations=False)
    times: dict[str, list[float]] = {"imagine": [], "snapshot": [], "step": [], "blind step": []}
    for seed in range(args.episodes):
        env.reset(seed=seed)
        blind.reset(seed=seed)
        expert, blind_expert = ScriptedExpert(), ScriptedExpert()
        snap = env.snapshot()
        for _ in range(env.config.max_episode_steps):
            times["imagine"].append(_us(imagine_chunk, env, env.task, args.chunk))
            times["snapshot"].append(_us(_snapshot_restore, env, snap))
            action = expert.act(env)
            t = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            times["step"].append(1e6 * (time.perf_counter() - t))
            times["blind step"].append(_us(blind.step, blind_expert.act(blind)))
            if terminated or truncated:
                break
    env.close()
    blind.close()
    med = {k: statistics.median(v) for k, v in times.items()}
    for k, v in med.items():
        print(f"{k:>10}: {v:9.1f} µs median over {len(times[k])} calls")
    print(f"imagine (T={args.chunk}) / rendered step: {med['imagine'] / med['step']:.2f}x;"
          f" imagine / ((T - 1) blind steps): {med['imagine'] / ((args.chunk - 1) * med['blind step']):.2f}x")


if __name__ == "__main__":
    main()
