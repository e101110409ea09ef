"""Ensemble scoring: averaged embeddings (as deployed) vs averaged per-member scores, on held-out retrieval.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/ensemble_scoring.py --members DIR [DIR ...] [--sizes 1 2 4 8]
     [--artifacts artifacts/demo]

DIR are single-member verifier checkpoints trained on the demo's data with different seeds, e.g. the
ensemble-size sweep's `artifacts/eval/sweeps2/runs/ensemble_size-1-s*/verifier`. For the first m members it
prints held-out top-1 retrieval (pool 64, the demo's held-out windows under held-out phrasings, the same pools
and phrasings as `cover eval sweeps`) with two ways of combining them:

- embeddings: cos(normalise(mean_i c_i), normalise(mean_i a_i)), what `cover.ensemble.VerifierEnsemble` does
  (paper: "ensembles average embeddings"). The score expands into m matched products c_i·a_i plus m(m−1)
  products c_i·a_j between heads whose embedding spaces were trained independently;
- scores: mean_i cos(c_i, a_i), only the matched products.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from cover import metrics  # noqa: E402
from cover.ensemble import mean_embedding  # noqa: E402
from cover.eval import offline as off  # noqa: E402
from cover.eval.manifest import DEFAULT_OUT, load_manifest, state_from_manifest  # noqa: E402
from cover.eval.stages.offline import heldout_instructions  # noqa: E402
from cover.verifier import Verifier, cosine_scores  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--artifacts", default=str(DEFAULT_OUT), help="demo run folder (manifest.json)")
    ap.add_argument("--members", nargs="+", required=True, help="single-member verifier checkpoint folders")
    ap.add_argument("--sizes", nargs="+", type=int, default=[1, 2, 4, 8])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sizes = [m for m in args.sizes if m <= len(args.members)]
    if not sizes:
        raise SystemExit(f"--sizes {args.sizes} all exceed the {len(args.members)} members given")

    state = state_from_manifest(load_manifest(args.artifacts))
    data = state.heldout
    instructions = heldout_instructions(data, state.heldout_phrasings, args.seed + 3)
    pool = min(64, len(data))
    pools = torch.from_numpy(metrics.retrieval_pools(len(data), pool, args.seed, groups=data.episode))
    contexts, actions = [], []
    for path in args.members[: max(sizes)]:
        verifier = Verifier.from_pretrained(path)
        verifier.eval()
        c, a = off.encode_windows(verifier, data, instructions)
        contexts.append(F.normalize(c, dim=-1))
        actions.append(F.normalize(a, dim=-1))

    print(f"{len(data)} held-out windows, pool {pool} (chance {100 / pool:.1f} %)")
    print(f"{'members':>7}  {'embeddings':>10}  {'scores':>8}")
    for m in sizes:
        c, a = mean_embedding(contexts[:m]), mean_embedding(actions[:m])  # as VerifierEnsemble combines them
        by_embedding = metrics.top1_retrieval(cosine_scores(c, a[pools]))
        member_scores = [cosine_scores(ci, ai[pools]) for ci, ai in zip(contexts[:m], actions[:m])]
        by_score = metrics.top1_retrieval(torch.stack(member_scores).mean(0))
        print(f"{m:>7}  {100 * by_embedding:>9.1f}%  {100 * by_score:>7.1f}%")


if __name__ == "__main__":
    main()
