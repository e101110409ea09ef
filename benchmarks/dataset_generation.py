"""Dataset generation throughput, end to end: expert rollouts, rendering, PNG encoding and parquet writing.

Run: .venv/bin/python benchmarks/dataset_generation.py [--episodes 10] [--repeats 3] [--image-size 128]
Prints the median frames/s and episodes/s for 1 and 2 worker processes and their ratio.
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
    for workers in (1, 2):
        fps, eps = [], []
        for r in range(args.repeats):
            with tempfile.TemporaryDirectory() as tmp:
                s = generate_dataset(f"{tmp}/ds", args.episodes, seed=r, image_size=args.image_size, workers=workers)
            fps.append(s.frames_per_s)
            eps.append(s.episodes_per_s)
        medians[workers] = statistics.median(fps)
        print(
            f"workers={workers}: {statistics.median(fps):7.1f} frames/s  {statistics.median(eps):6.2f} episodes/s "
            f"(median of {args.repeats}, {args.episodes} episodes at {args.image_size}px)"
        )
    print(f"2 workers / 1 worker: {medians[2] / medians[1]:.2f}x")


if __name__ == "__main__":
    main()
