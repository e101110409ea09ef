"""Drive cover's `LeRobotChunkPolicy` over tiny real LeRobot policies; runs in the LeRobot side venv.

    python tests/lerobot_side/drive_adapter.py OUT_DIR

One process (LeRobot's imports dominate the time) that, for SmolVLA and π0, builds a tiny random-weight
checkpoint (`tiny_lerobot.py`) under OUT_DIR/<kind>/, loads it with `LeRobotChunkPolicy.from_pretrained` and
makes K·M-candidate calls, recording what reached LeRobot's model: the language tokens (decoded with the
checkpoint's own tokenizer), the noise handed to `sample_actions`, and the chunks that came back
(OUT_DIR/<kind>.npz). Then one closed-loop episode of cover's simulator with `VerifiedPolicy` over the
SmolVLA adapter (K rephrases × M noises per chunk boundary, one batched LeRobot call each) and a randomly
initialised `debug` verifier (OUT_DIR/episode.json). The assertions live in tests/test_policy_lerobot_real.py,
in cover's own venv.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tiny_lerobot import BUILDERS, dataset_stats, tiny_pi0_sizes  # noqa: E402

from cover.policies.lerobot import LeRobotChunkPolicy, LeRobotPolicyConfig  # noqa: E402

REPHRASES = ["put the carrot on the plate", "place the carrot onto the dish", "move carrot to plate"]
M = 2  # noises per rephrase
T = 4  # the verifier's chunk (cover's default window)


def load(kind: str, folder: str) -> LeRobotChunkPolicy:
    sizes = tiny_pi0_sizes() if kind == "pi0" else contextlib.nullcontext()
    with sizes:
        return LeRobotChunkPolicy.from_pretrained(LeRobotPolicyConfig(kind=kind, path=folder, chunk_size=T))


def record_model_inputs(policy: LeRobotChunkPolicy) -> list[dict[str, torch.Tensor]]:
    """Wrap LeRobot's `model.sample_actions` (SmolVLA's VLAFlowMatching, π0's PI0Pytorch) to keep its inputs."""
    model = policy.policy.model
    real = model.sample_actions
    seen: list[dict[str, torch.Tensor]] = []

    def sample_actions(images, img_masks, lang_tokens, lang_masks, state, noise=None, **kwargs):
        seen.append({"tokens": lang_tokens.clone(), "mask": lang_masks.clone(), "noise": noise.clone()})
        out = real(images, img_masks, lang_tokens, lang_masks, state, noise=noise, **kwargs)
        seen[-1]["raw"] = out.clone()
        return out

    model.sample_actions = sample_actions
    return seen


def decoded_tasks(policy: LeRobotChunkPolicy, call: dict[str, torch.Tensor]) -> list[str]:
    """The task strings one recorded model call received, decoded with the checkpoint's own tokenizer."""
    tok = next(s for s in policy.preprocessor.steps if hasattr(s, "input_tokenizer")).input_tokenizer
    return [
        tok.decode(ids[m.bool()], skip_special_tokens=True) for ids, m in zip(call["tokens"], call["mask"])
    ]


def sample(kind: str, folder: str, out: Path) -> None:
    policy = load(kind, folder)
    seen = record_model_inputs(policy)
    tasks = [r for r in REPHRASES for _ in range(M)]  # rephrase k repeated M times (paper §3.3)
    b = len(tasks)
    rng = np.random.default_rng(0)
    images = torch.from_numpy(rng.integers(0, 256, (b, 96, 96, 3), dtype=np.uint8))
    states = torch.from_numpy(rng.normal(size=(b, 7)).astype(np.float32))
    noise = torch.from_numpy(rng.normal(size=(b, T, 7)).astype(np.float32))
    other = torch.from_numpy(rng.normal(size=(b, T, 7)).astype(np.float32))
    chunks = [policy.sample_chunks(images, states, tasks, noise=n) for n in (noise, noise, other)]
    decoded = decoded_tasks(policy, seen[0])
    tmp = out.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        np.savez(
            f,
            tasks=np.array(tasks),
            decoded=np.array(decoded),
            caller_noise=noise.numpy(),
            model_noise=np.stack(
                [s["noise"].numpy() for s in seen]
            ),  # (calls, B, model chunk, max_action_dim)
            chunks=np.stack([c.numpy() for c in chunks]),  # (calls, B, T, A)
            raw=np.stack([s["raw"].numpy() for s in seen]),  # what the model returned, before cover's cut
            action_mean=dataset_stats()["action"][
                "mean"
            ].numpy(),  # what the postprocessor un-normalises with
            action_std=dataset_stats()["action"]["std"].numpy(),
            model_chunk=policy.model_chunk,
            noise_dim=policy.noise_dim,
            action_dim=policy.action_dim,
        )
    tmp.replace(out)


def episode(kind: str, folder: str, out: Path) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium as gym

    from cover.eval.closed_loop import run_episode
    from cover.inference.verified import VerifiedPolicy, VerifyConfig
    from cover.rephrase.boot import FixedRephrases
    from cover.sim import tasks as sim_tasks
    from cover.verifier import Verifier, VerifierConfig

    torch.manual_seed(0)
    policy = load(kind, folder)
    seen = record_model_inputs(policy)
    verifier = Verifier(VerifierConfig.preset("debug")).eval()
    agent = VerifiedPolicy(
        policy,
        verifier,
        VerifyConfig(mode="cover", num_rephrases=len(REPHRASES), num_samples=M),
        rephrase_source=FixedRephrases(REPHRASES),
    )
    env = gym.make(sim_tasks.gym_id("carrot_on_plate"))
    outputs: list[dict] = []
    real_infer = agent.infer

    def infer(obs):
        result = real_infer(obs)
        outputs.append(result)
        return result

    agent.infer = infer
    success, steps, decisions, spent, scores, _ = run_episode(agent, env, REPHRASES[0], seed=0)
    env.close()
    record = {
        "success": success,
        "steps": steps,
        "decisions": decisions,
        "decision_time_s": spent,
        "scores": scores,
        "model_calls": len(seen),
        "model_batch": [int(s["noise"].shape[0]) for s in seen],
        "first_call_tasks": decoded_tasks(policy, seen[0]),
        "score_grids": [np.asarray(o["scores"]).tolist() for o in outputs],
        "chosen": [[int(o["k"]), int(o["j"])] for o in outputs],
        "actions_finite": all(bool(np.isfinite(np.asarray(o["actions"])).all()) for o in outputs),
        "action_shapes": [list(np.asarray(o["actions"]).shape) for o in outputs],
        "lerobot_version": __import__("lerobot").__version__,
        "torch_version": torch.__version__,
    }
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    folders = {kind: str(BUILDERS[kind](args.out / kind)) for kind in ("smolvla", "pi0")}
    for kind, folder in folders.items():
        sample(kind, folder, args.out / f"{kind}.npz")
    episode("smolvla", folders["smolvla"], args.out / "episode.json")


if __name__ == "__main__":
    main()
