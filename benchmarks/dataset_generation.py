"""Dataset generation throughput, end to end: expert rollouts, rendering, PNG encoding and parquet writing.

Run: .venv/bin/python benchmarks/dataset_generation.py [--episodes 10] [--repeats 3] [--image-size 128]
     MS_ASSET_DIR=ROOT .venv/bin/python benchmarks/dataset_generation.py --suite simpler --episodes 8
Prints the median frames/s and episodes/s for 1 worker without and with the scene labels (every object's
position and two imagined counterfactual chunks per frame) and for 2 workers with them, and the ratios.
The settings are interleaved within each repeat; repeat r uses seed r for every setting.
`--suite simpler` rolls SIMPLER training scenes (ManiSkill 3; the asset root from `cover sim simpler-assets`),
whose counterfactual chunks are looked ahead in a shadow env.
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
    ap.add_argument("--suite", choices=("tabletop", "simpler"), default="tabletop")
    args = ap.parse_args()
    settings = ((1, False), (1, True), (2, True))
    fps: dict[tuple[int, bool], list[float]] = {k: [] for k in settings}
    eps: dict[tuple[int, bool], list[float]] = {k: [] for k in settings}
    for r in range(args.repeats):  # the settings interleaved within each repeat: a slow minute hits them all
        for workers, labels in settings:
            with tempfile.TemporaryDirectory() as tmp:
                s = generate_dataset(
                    f"{tmp}/ds", args.episodes, seed=r, image_size=args.image_size, workers=workers, scene_labels=labels,
                    suite=args.suite, expert_noise=0.005 if args.suite == "simpler" else 0.0,
                )
            fps[workers, labels].append(s.frames_per_s)
            eps[workers, labels].append(s.episodes_per_s)
    medians = {}
    for workers, labels in settings:
        medians[workers, labels] = statistics.median(eps[workers, labels])
        print(
            f"{args.suite} workers={workers} scene_labels={labels!s:5}: {statistics.median(fps[workers, labels]):7.1f} "
            f"frames/s  {medians[workers, labels]:6.2f} episodes/s (median of {args.repeats}, {args.episodes} episodes "
            f"at {args.image_size}px)"
        )
    print(f"scene labels on / off (1 worker, episodes/s): {medians[1, True] / medians[1, False]:.2f}x")
    print(f"2 workers / 1 worker (scene labels on): {medians[2, True] / medians[1, True]:.2f}x")


if __name__ == "__main__":
    main()
