"""Dataset generation throughput, end to end: expert rollouts, rendering, PNG encoding and parquet writing.

Run: .venv/bin/python benchmarks/dataset_generation.py [--episodes 10] [--repeats 3] [--image-size 128]
Prints the median frames/s and episodes/s for 1 worker without and with the scene labels (every object's
position and two imagined counterfactual chunks per frame) and for 2 workers with them, and the ratios.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")

from cover.data.generate import generate_dataset  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--image-size", type=int, default=128)
    args = ap.parse_args()
    medians = {}
    for workers, labels in ((1, False), (1, True), (2, True)):
        fps, eps = [], []
        for r in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                s = generate_dataset(
                    f"{tmp}/ds", args.episodes, seed=r, image_size=args.image_size, workers=workers, scene_labels=labels
                )
            fps.append(s.frames_per_s)
            eps.append(s.episodes_per_s)
        medians[workers, labels] = statistics.median(eps)
        print(
            f"workers={workers} scene_labels={labels!s:5}: {statistics.median(fps):7.1f} frames/s  "
            f"{statistics.median(eps):6.2f} episodes/s (median of {args.repeats}, {args.episodes} episodes at {args.image_size}px)"
        )
    print(f"scene labels on / off (1 worker, episodes/s): {medians[1, True] / medians[1, False]:.2f}x")
    print(f"2 workers / 1 worker (scene labels on): {medians[2, True] / medians[1, True]:.2f}x")


if __name__ == "__main__":
    main()
