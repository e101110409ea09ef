"""First-decision rephrase choice, replayed against the per-rephrase closed-loop outcomes.

Run: MUJOCO_GL=egl .venv/bin/python benchmarks/boot_choice.py --closed-loop DIR [--verifier V ...] [--samples 20]

DIR is a `cover eval closed-loop` folder that ran the diagnostic rows rephrase_0 .. rephrase_{K-1} (the base
policy with rephrase k fixed for the whole rollout), e.g.
`cover eval closed-loop --rows rephrase_0 rephrase_1 ... rephrase_7 --out DIR`. For every layout of DIR this
resets the environment to the layout, draws the first decision's K x M candidates (the policy and rephrases
DIR used, the agent seeded like the closed loop's) and scores them with each verifier (default: DIR's own).
Each rule below picks one rephrase per layout from that first decision only, as `VerifyConfig.rephrase_boot`
does, and is worth the rephrase_<k> row's outcome at that layout (`cover.eval.diagnostics`):

- the instruction (k = 0), and a random rephrase (the mean over k);
- each verifier's Alg. 2 choice argmax_k S_k, from the first 5 and from all M samples per rephrase;
- *privileged*: the rephrase whose samples are nearest (mean RMSE, all dimensions or Δxyz only) to the
  scripted expert's chunk from the first state: how much the first chunk itself says about a rephrase;
- *hindsight*: the best fixed rephrase per task, and the best rephrase per layout (optimistic: the maximum
  of K single outcomes).

Paired bootstrap differences are against the instruction.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import fields
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from cover.eval.agents import CoverAgents  # noqa: E402
from cover.eval.artifacts import write_json_atomic  # noqa: E402
from cover.eval.closed_loop import SimEnvFactory, _observation, layout_seed, load_episodes, reference_chunk  # noqa: E402
from cover.eval.diagnostics import first_choice_markdown, rephrase_outcomes  # noqa: E402


def first_decisions(agents: CoverAgents, verifiers: list[str], layouts: list[tuple[str, str, int, int]]):
    """Per layout: {verifier: (K, M) grid}, the (K·M, T, A) candidates and the expert's (T, A) chunk."""
    factory, envs = SimEnvFactory(), {}
    out = []
    for task, instruction, seed, episode in tqdm(layouts, desc="first decisions", unit="layout"):
        env = envs.setdefault(task, factory.make(task))
        grids, chunks, reference = {}, None, None
        for v in verifiers:
            obs, _ = env.reset(seed=layout_seed(seed, episode))
            agent = CoverAgents(**{**_fields(agents), "verifier": v}).build(
                "base+cover", task, instruction, layout_seed(seed, episode)
            )
            drawn = _record_samples(agent.policy)
            try:
                agent.reset()
                grids[v] = np.asarray(agent.infer(_observation(agent, env, obs, instruction))["scores"])
            finally:
                del agent.policy.sample_chunks  # back to the class's method
                agent.close()
            if chunks is None:
                chunks = np.asarray(drawn[0], np.float32)
                reference = reference_chunk(env, agent.policy.chunk_size)
            elif not np.allclose(chunks, np.asarray(drawn[0]), atol=1e-5):
                raise RuntimeError("the candidates changed between verifiers; the agent's seeding is not fixed")
        out.append((grids, chunks, reference))
    return out


def _record_samples(policy) -> list:
    """From now on `policy.sample_chunks` also appends its result to the returned list (undone by deleting the
    instance attribute)."""
    drawn: list = []
    sample = policy.sample_chunks

    def recorded(*args, **kwargs):
        out = sample(*args, **kwargs)
        drawn.append(out)
        return out

    policy.sample_chunks = recorded
    return drawn


def _fields(agents: CoverAgents) -> dict:
    return {f.name: getattr(agents, f.name) for f in fields(agents)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--closed-loop", required=True, help="closed-loop folder with rows rephrase_0 .. rephrase_{K-1}")
    ap.add_argument("--verifier", nargs="*", default=[], help="verifier folders (default: the folder's own)")
    ap.add_argument("--samples", type=int, default=20, help="M per rephrase at the first decision")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="", help="JSON of every rule's picks and the table (default: none)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    folder = Path(args.closed_loop)
    config = json.loads((folder / "config.json").read_text())
    outcomes = rephrase_outcomes(load_episodes(folder / "episodes.jsonl"))
    k = len(next(iter(outcomes.values())))
    ck = dict(config["checkpoints"])
    if int(ck.get("num_rephrases", k)) != k:
        raise SystemExit(f"{folder} ran {k} rephrase rows but its base+cover used K = {ck['num_rephrases']}")
    ck.update(num_rephrases=k, num_samples=args.samples)
    agents = CoverAgents(**{f.name: ck[f.name] for f in fields(CoverAgents) if f.name in ck})
    verifiers = args.verifier or [agents.verifier]
    layouts = sorted(outcomes)
    decisions = first_decisions(agents, verifiers, layouts)

    rules: dict[str, dict] = {"the instruction (k = 0)": {lay: 0 for lay in layouts},
                              "a random rephrase (mean over k)": {lay: np.full(k, 1 / k) for lay in layouts}}
    for i, v in enumerate(verifiers):
        name = f"verifier {i}" if len(verifiers) > 1 else "verifier"
        for m in sorted({min(5, args.samples), args.samples}):
            rules[f"{name}: argmax S_k, M = {m}"] = {
                lay: int(np.argmax(d[0][v][:, :m].mean(axis=1))) for lay, d in zip(layouts, decisions)
            }
    for label, dims in (("all dimensions", slice(None)), ("Δxyz", slice(0, 3))):
        picks = {}
        for lay, (_, chunks, ref) in zip(layouts, decisions):
            c = chunks.reshape(k, args.samples, *chunks.shape[1:])[..., dims]
            rmse = np.sqrt(((c - ref[None, None, :, dims]) ** 2).mean(axis=(2, 3)))  # (K, M)
            picks[lay] = int(np.argmin(rmse.mean(axis=1)))
        rules[f"privileged: samples nearest the expert ({label})"] = picks
    tasks = sorted({lay[0] for lay in layouts})
    best = {t: int(np.argmax(np.mean([outcomes[lay] for lay in layouts if lay[0] == t], axis=0))) for t in tasks}
    rules["hindsight: best fixed k per task"] = {lay: best[lay[0]] for lay in layouts}
    rules["hindsight: best k per layout"] = {lay: int(np.argmax(outcomes[lay])) for lay in layouts}

    table = first_choice_markdown(outcomes, rules, reference="the instruction (k = 0)")
    print(f"{len(layouts)} layouts, K = {k}, M = {args.samples}; verifiers: {verifiers}")
    print(table)
    if args.out:
        picks = {name: {"|".join(map(str, lay)): np.asarray(p).tolist() for lay, p in r.items()}
                 for name, r in rules.items()}
        write_json_atomic(args.out, {"verifiers": verifiers, "samples": args.samples, "table": table, "picks": picks})


if __name__ == "__main__":
    main()
