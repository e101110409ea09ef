"""`VerifiedPolicy`: CoVer-VLA's hierarchical test-time verification as an Agent (paper §3.3, Alg. 2).

A verified policy is a policy that wraps a policy. At boot it builds the rephrase set {l'_1 = l', ..., l'_K}
from o_0 and caches the verifier's text features; at every chunk boundary it makes ONE batched
`sample_chunks` call for all K×M candidates, scores each against the user's ORIGINAL instruction l' with the
history h_t of executed actions, and executes the selected chunk. The context embedding of (o_t, l') runs on
a worker thread (a side CUDA stream on GPU) while the policy samples, so the critical path adds only the
action encoder and K·M dot products (paper §4.5).

Baselines share the same path: "flat" best-of-N, "gated" (the reference evaluation's confidence gate),
"softmax" over rephrases, "random_rephrase" (π0 + Rand. Reph.: one fixed rephrase, no verifier),
"gaussian" (RoboMonkey-style perturbation, appendix "Baselines") and "base" (the policy alone).

"consistency" is self-consistency, a verifier-free baseline: of the same K×M candidates it executes the medoid
of the phrasing whose M samples agree most (`selection.agreement_scores`, in the policy's normalised units, or
for a policy without action statistics each dimension divided by its std over the candidates); it asks whether
the verifier chooses better than the policy's own agreement.

"oracle" is a *diagnostic*, never a deployable mode: among exactly the K×M candidates "cover" would see
(same rephrases, same seeded noise) it executes the one nearest (RMSE) to a privileged reference chunk the
harness puts into the observation under `EXPERT_CHUNK_KEY` (the scripted expert's chunk from the simulator
state), bounding what any verifier could gain from these candidates.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Literal, get_args

import numpy as np
import torch

from cover.inference.monitor import ScoreMonitor
from cover.inference.selection import (
    agreement_scores,
    gated,
    reference_rmse,
    select_accumulated,
    select_committed,
    select_flat,
    select_hierarchical,
    select_margin,
    select_softmax,
)
from cover.policies.base import IMAGE_KEY, ChunkPolicy, as_batch
from cover.rephrase.boot import OfflineRephrases, RephraseSource, boot
from cover.verifier import encode_context_at, reads_state

logger = logging.getLogger(__name__)

Mode = Literal["cover", "flat", "gated", "softmax", "random_rephrase", "gaussian", "base", "oracle", "consistency"]
MODES: tuple[str, ...] = get_args(Mode)
ScoreText = Literal["instruction", "rephrases"]
ActionHistory = Literal["executed", "none"]
OracleDistance = Literal["env", "normalised"]
ChunkChoice = Literal["verified", "policy"]
ACTION_HISTORIES: tuple[str, ...] = get_args(ActionHistory)
VERIFIED_MODES = frozenset({"cover", "flat", "gated", "softmax", "gaussian"})  # modes that need a verifier
NOISE_KEY = "noise"  # optional (T, A) flow noise in an observation, honoured by mode "base"
# Optional int in an observation: how many leading steps of the previously returned chunk the robot executed
# before this observation (openpi-style clients often run a prefix). Absent = all of them.
EXECUTED_KEY = "executed_steps"
# (T, A) privileged reference chunk in an observation, required by the diagnostic mode "oracle"; an agent
# asks for it with a positive `privileged_reference_steps` (see `cover.eval.closed_loop`)
EXPERT_CHUNK_KEY = "privileged/expert_chunk"


@dataclass(frozen=True)
class VerifyConfig:
    """Test-time verification settings (paper §3.3; defaults are the paper's K = 8 rephrases × M = 5 samples)."""

    mode: Mode = "cover"  # selection rule / baseline, see the module docstring
    num_rephrases: int = 8  # K, including the user's own instruction l'_1 = l'
    num_samples: int = 5  # M action chunks sampled per rephrase
    gate_threshold: float = 0.1  # τ of mode "gated": keep candidate (1, 1) when it scores >= τ
    temperature: float = 0.05  # mode "softmax": temperature over the rephrase means S_k (cosine units)
    gaussian_fit_samples: int = 5  # mode "gaussian": policy samples the per-step/dim Gaussian is fit to
    gaussian_candidates: int = 40  # mode "gaussian": chunks drawn from the fitted Gaussian and verified
    gaussian_min_std: float = 1e-4  # floor on the fitted std so a collapsed policy still yields N candidates
    seed: int = 0  # seeds the candidate noise and the random-rephrase choice
    rephrase_index: int = -1  # mode "random_rephrase": -1 = a random generated rephrase; k >= 0 = rephrase k, fixed
    concurrent_context: bool = True  # encode (o_t, l') on a worker thread while the policy samples
    context_threads: int = 1  # torch intra-op threads of that worker on CPU (0 = torch's default)
    # mode "cover": k* by S_k summed over the episode's decisions so far (`select_accumulated`); False = Alg. 2
    rephrase_memory: bool = False
    # mode "cover": k* chosen by Alg. 2 at the episode's first decision (empty h_t) and kept; later decisions
    # choose only among that rephrase's M samples (`select_committed`)
    rephrase_commit: bool = False
    # mode "cover": the verifier runs at the episode's first decision only, where Alg. 2 (or the margin rule)
    # picks k* and its best chunk; every later chunk is ONE policy sample under l'_{k*}, unverified. The
    # phrasing is chosen once, at the start, and the policy's own samples are kept from then on (at the
    # policy's later states no verifier here ranks its samples better than chance: docs/results.md, "Choosing
    # the phrasing at the start"). After the first decision a chunk costs what the base policy's does.
    rephrase_boot: bool = False
    # with rephrase_boot: M at that first decision only (0 = num_samples). The choice is made once, so more
    # samples per rephrase buy a less noisy S_k for a one-time cost of K × boot_samples candidates
    boot_samples: int = 0
    # mode "cover": leave the user's instruction (row 0) only for a rephrase whose mean score is z standard
    # errors above it (`select_margin`); 0 = Alg. 2. With rephrase_commit / _boot, the rule of the first decision
    rephrase_margin: float = 0.0
    # what the candidates are scored against: "instruction" = the user's l' (paper §3.3); "rephrases" = the mean
    # context of all K phrasings (l' and its rephrases), a prompt ensemble over the same image
    score_text: ScoreText = "instruction"
    # the verifier's action window h_t: "executed" = the last C executed actions (paper §3.2, eq. 2); "none" =
    # masked, as at an episode's first step. Trained on expert windows, the head learns that the true chunk
    # continues the history; in closed loop the history is the policy's own, and continuing it is what the
    # policy's mistakes do (docs/results.md, "The action history")
    action_history: ActionHistory = "executed"
    # mode "oracle": the distance to the expert's chunk, in env units ("env": about 94 % of it is the gripper
    # command, docs/results.md) or per dimension divided by the policy's action std ("normalised": every
    # dimension weighs alike, as in the verifier's ranking term)
    oracle_distance: OracleDistance = "env"
    # mode "cover": which of k*'s M samples runs. "verified" = the best-scoring one (Alg. 2 step 4); "policy" =
    # its first sample as drawn, unranked, so the verifier chooses only the phrasing. Measured: it keeps Alg. 2's
    # fewer wrong-object episodes and most of its added missed grasps, which come from executing under rephrases,
    # not from the choice among one phrasing's samples (docs/results.md, "How the episodes end")
    chunk_choice: ChunkChoice = "verified"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"unknown mode {self.mode!r}; choose one of {', '.join(MODES)}")
        if self.num_rephrases < 1 or self.num_samples < 1:
            raise ValueError(
                f"need num_rephrases >= 1 and num_samples >= 1, got {self.num_rephrases}, {self.num_samples}"
            )
        if self.gaussian_fit_samples < 2 or self.gaussian_candidates < 1:
            raise ValueError("gaussian mode needs gaussian_fit_samples >= 2 and gaussian_candidates >= 1")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be > 0, got {self.temperature}")
        if self.context_threads < 0:
            raise ValueError(f"context_threads must be >= 0, got {self.context_threads}")
        if self.score_text not in get_args(ScoreText):
            raise ValueError(f"score_text must be one of {get_args(ScoreText)}, got {self.score_text!r}")
        if self.action_history not in ACTION_HISTORIES:
            raise ValueError(f"action_history must be one of {ACTION_HISTORIES}, got {self.action_history!r}")
        if self.oracle_distance not in get_args(OracleDistance):
            raise ValueError(f"oracle_distance must be one of {get_args(OracleDistance)}, got {self.oracle_distance!r}")
        if self.chunk_choice not in get_args(ChunkChoice):
            raise ValueError(f"chunk_choice must be one of {get_args(ChunkChoice)}, got {self.chunk_choice!r}")
        if self.chunk_choice == "policy" and self.mode != "cover":
            raise ValueError(f"chunk_choice 'policy' is a rule of mode 'cover' (k* by S_k), got mode {self.mode!r}")
        if not self.rephrase_margin >= 0:
            raise ValueError(f"rephrase_margin must be >= 0 (a z-score; 0 = Alg. 2), got {self.rephrase_margin!r}")
        if self.rephrase_memory and (self.rephrase_margin > 0 or self.rephrase_commit or self.rephrase_boot):
            raise ValueError(
                "rephrase_memory is its own rephrase rule: it does not combine with rephrase_margin, "
                "rephrase_commit or rephrase_boot (the margin rule combines with either of the last two: it "
                "picks the rephrase that is then kept)"
            )
        if self.rephrase_boot and self.mode != "cover":
            raise ValueError(f"rephrase_boot is a rule of mode 'cover', got mode {self.mode!r}")
        if self.boot_samples < 0 or (self.boot_samples and not self.rephrase_boot):
            raise ValueError(
                f"boot_samples must be >= 0 and needs rephrase_boot (it sizes the one verified decision), "
                f"got boot_samples={self.boot_samples}, rephrase_boot={self.rephrase_boot}"
            )
        if not -1 <= self.rephrase_index < self.num_rephrases:
            raise ValueError(f"rephrase_index must be -1 (random) or in [0, {self.num_rephrases}), got {self.rephrase_index}")

    @property
    def num_candidates(self) -> int:
        """Chunks sampled from the policy per chunk boundary."""
        if self.mode in ("base", "random_rephrase"):
            return 1
        if self.mode == "gaussian":
            return self.gaussian_fit_samples
        return self.num_rephrases * self.num_samples


VERIFY_PRESETS: dict[str, VerifyConfig] = {
    "paper": VerifyConfig(),  # K = 8, M = 5 (appendix "Baselines": π0 + CoVer)
    "quick": VerifyConfig(num_rephrases=4, num_samples=4),  # 16 candidates, the paper's ~2.2 Hz setting
    "debug": VerifyConfig(num_rephrases=2, num_samples=2),
    "base": VerifyConfig(mode="base"),
    "random_rephrase": VerifyConfig(mode="random_rephrase"),
    "gaussian": VerifyConfig(mode="gaussian"),
}


class _History:
    """The last C executed actions h_t, right-aligned like the training windows (mask False before the start)."""

    def __init__(self, length: int, dim: int, record: bool = True) -> None:
        self.length, self.dim, self.record = length, dim, record  # record=False: always masked
        self._steps: deque[np.ndarray] = deque(maxlen=max(length, 1))

    def clear(self) -> None:
        self._steps.clear()

    def push(self, chunk: np.ndarray) -> None:
        if not self.record:
            return
        for step in np.asarray(chunk, dtype=np.float32).reshape(-1, self.dim):
            self._steps.append(step)

    def batch(self, n: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(n, C, A) histories and (n, C) mask, identical across the n candidates."""
        hist = torch.zeros(self.length, self.dim)
        mask = torch.zeros(self.length, dtype=torch.bool)
        real = list(self._steps)[-self.length :] if self.length else []
        if real:
            hist[self.length - len(real) :] = torch.from_numpy(np.stack(real))
            mask[self.length - len(real) :] = True
        return hist.expand(n, -1, -1).contiguous(), mask.expand(n, -1).contiguous()


def fit_chunks(chunks: torch.Tensor, t: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Policy chunks (N, Tp, A) -> the verifier's (N, T, A) future window + (N, T) mask (cut or zero-pad)."""
    n, tp, a = chunks.shape
    out = torch.zeros(n, t, a)
    out[:, : min(t, tp)] = chunks[:, :t]
    mask = torch.zeros(n, t, dtype=torch.bool)
    mask[:, : min(t, tp)] = True
    return out, mask


def _device_of(module: Any) -> torch.device:
    dev = getattr(module, "device", None)
    if dev is not None:
        return torch.device(dev)
    params = getattr(module, "parameters", None)
    if callable(params):
        first = next(iter(params()), None)
        if first is not None:
            return first.device
    return torch.device("cpu")


class VerifiedPolicy:
    """Agent that wraps a ChunkPolicy with boot-time rephrasing and verifier-driven selection (Alg. 2)."""

    def __init__(
        self,
        policy: ChunkPolicy,
        verifier: Any | None,
        config: VerifyConfig = VerifyConfig(),
        rephrase_source: RephraseSource | None = None,
        monitor: ScoreMonitor | None = None,
    ) -> None:
        if config.mode in VERIFIED_MODES and verifier is None:
            raise ValueError(
                f"mode {config.mode!r} needs a verifier; pass one or use mode 'base' / 'random_rephrase'"
            )
        self.policy = policy
        self.verifier = verifier
        self.config = config
        self.monitor = monitor
        self._source = rephrase_source
        self._generator = torch.Generator().manual_seed(config.seed)
        spec = getattr(getattr(verifier, "config", None), "actions", None)
        if verifier is not None and spec is not None and spec.dim != policy.action_dim:
            raise ValueError(
                f"verifier scores {spec.dim}-D actions but the policy emits {policy.action_dim}-D ones"
            )
        self._v_history = spec.history if spec is not None else 0
        self._v_chunk = spec.chunk if spec is not None else policy.chunk_size
        self._history = _History(self._v_history, policy.action_dim, record=config.action_history == "executed")
        self._pending: np.ndarray | None = None  # last returned chunk; enters h_t once we know what ran
        self._instruction: str | None = None
        self.rephrases: list[str] = []
        self._random_k = 0
        self._rephrase_totals: torch.Tensor | None = None  # Σ S_k over this episode's decisions (rephrase_memory)
        self._committed: int | None = None  # the episode's k* (rephrase_commit, rephrase_boot); None before decision 1
        self.boot_latency_s = 0.0
        needs_worker = verifier is not None and config.mode in VERIFIED_MODES and config.concurrent_context
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="cover-context") if needs_worker else None
        self._worker_ready = threading.local()
        dev = _device_of(verifier) if verifier is not None else torch.device("cpu")
        self._stream = torch.cuda.Stream(dev) if (dev.type == "cuda" and needs_worker) else None

    # ----------------------------------------------------------------------------------------------- Agent

    @property
    def metadata(self) -> dict[str, Any]:
        return {
            "policy": "cover.VerifiedPolicy",
            "mode": self.config.mode,
            "num_rephrases": self.config.num_rephrases,
            "num_samples": self.config.num_samples,
            "action_dim": self.policy.action_dim,
            "chunk_size": self.policy.chunk_size,
            "accepts_noise": self.config.mode == "base",
            "accepts_executed_steps": True,
        }

    @property
    def privileged_reference_steps(self) -> int:
        """T of the privileged reference chunk (`EXPERT_CHUNK_KEY`) each observation must carry; 0 = none."""
        return self.policy.chunk_size if self.config.mode == "oracle" else 0

    def reset(self, instruction: str | None = None, first_obs: dict[str, Any] | None = None) -> None:
        """Start an episode: clear h_t; boot now when the instruction is known, else at the first `infer`."""
        self._history.clear()
        self._pending = None
        self._instruction = None
        self.rephrases = []
        self.policy.reset()
        if self.monitor is not None:
            self.monitor.new_episode()
        if instruction is not None:
            image = (
                np.asarray(first_obs[IMAGE_KEY]) if first_obs is not None and IMAGE_KEY in first_obs else None
            )
            self._boot(instruction, image)

    def close(self) -> None:
        """Stop the context worker thread."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    @torch.inference_mode()
    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        """One chunk boundary: obs {"observation/image", "observation/state", "prompt"} -> chosen chunk + trace."""
        images, states, prompt = self._begin(obs)
        mode = self.config.mode
        if mode == "base":
            out = self._unverified(images, states, prompt, 0, obs.get(NOISE_KEY))
        elif mode == "random_rephrase":
            out = self._unverified(images, states, self.rephrases[self._random_k], self._random_k, None)
        elif mode == "gaussian":
            out = self._gaussian(images, states, prompt)
        elif mode in ("oracle", "consistency"):  # K×M candidates, chosen without the verifier
            instructions = [r for r in self.rephrases for _ in range(self.config.num_samples)]
            start = time.perf_counter()
            n = len(instructions)
            chunks = torch.as_tensor(self.policy.sample_chunks(
                images.expand(n, -1, -1, -1), states.expand(n, -1), instructions, noise=self._noise(n)
            )).float()
            if mode == "oracle":
                out = self._oracle(chunks, obs, start, time.perf_counter())
            else:
                out = self._agreement(chunks, start, time.perf_counter())
        elif self._booted():
            out = self._unverified(images, states, self.rephrases[self._committed], self._committed, None)
        else:
            out = self._search(images, states, prompt)
        return self._end(out)

    def _booted(self) -> bool:
        """True once rephrase_boot has chosen this episode's k*: the policy then runs alone under it."""
        return self.config.rephrase_boot and self._committed is not None

    def _samples_now(self) -> int:
        """M of this decision's grid: `boot_samples` at rephrase_boot's one verified decision, else M."""
        return self.config.boot_samples or self.config.num_samples

    def _begin(self, obs: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor, str]:
        """Commit the executed steps to h_t and boot on a new instruction; the observation as a batch of one."""
        images, states, prompt = as_batch(obs)
        self._commit_executed(obs.get(EXECUTED_KEY))
        if prompt != self._instruction:
            if self._instruction is not None:
                logger.info("instruction changed to %r: re-running boot (history kept)", prompt)
            self._boot(prompt, np.asarray(obs[IMAGE_KEY]))
        return images, states, prompt

    def _end(self, out: dict[str, Any]) -> dict[str, Any]:
        if not np.isfinite(out["actions"]).all():  # never hand a robot NaN / inf, nor keep it in h_t
            raise ValueError(f"the {self.config.mode!r} policy produced non-finite actions; refusing to return them")
        self._pending = out["actions"]
        if self.monitor is not None and out["score"] is not None:
            self.monitor.record(out["scores"], out["k"], out["j"], out["rephrase"], out["score"])
        return out

    def _commit_executed(self, executed: Any | None) -> None:
        """h_t gets the executed prefix of the last returned chunk (all of it when the robot does not say)."""
        pending = self._pending
        n = len(pending) if pending is not None else 0
        if executed is not None:
            if isinstance(executed, (bool, np.bool_)) or not isinstance(executed, (int, np.integer)):
                raise TypeError(f"{EXECUTED_KEY!r} must be an int, got {type(executed).__name__}")
            if not 0 <= int(executed) <= n:
                raise ValueError(
                    f"{EXECUTED_KEY!r} must be in [0, {n}] (the last chunk's length), got {executed}"
                )
            n = int(executed)
        self._pending = None
        if pending is not None:
            self._history.push(pending[:n])

    # ----------------------------------------------------------------------------------------------- boot

    def _boot(self, instruction: str, image: np.ndarray | None) -> None:
        needs_rephrases = self.config.mode not in ("base", "gaussian") and self.config.num_rephrases > 1
        if needs_rephrases:
            if self._source is None:
                self._source = OfflineRephrases()
            result = boot(instruction, self._source, self.config.num_rephrases, image, self.verifier)
            self.rephrases, self.boot_latency_s = result.rephrases, result.latency_s
        else:
            self.rephrases, self.boot_latency_s = [instruction], 0.0
            if self.verifier is not None and hasattr(self.verifier, "cache_texts"):
                self.verifier.cache_texts([instruction])
        self._instruction = instruction
        self._rephrase_totals = None
        self._committed = None
        # π0 + Rand. Reph.: one generated rephrase (never l'_1 itself when others exist), fixed for the episode.
        k = len(self.rephrases)
        self._random_k = int(torch.randint(1, k, (1,), generator=self._generator)) if k > 1 else 0
        if self.config.rephrase_index >= 0:  # the oracle-rephrase diagnostic rows: rephrase k for the whole episode
            if self.config.rephrase_index >= k:
                raise ValueError(
                    f"rephrase_index {self.config.rephrase_index} but boot produced only {k} distinct rephrases of "
                    f"{instruction!r} (the instruction included); run the rows rephrase_0 .. rephrase_{k - 1} only, "
                    f"or lower --num-rephrases to {k}"
                )
            self._random_k = self.config.rephrase_index

    # ----------------------------------------------------------------------------------------------- steps

    def _noise(self, n: int) -> torch.Tensor:
        return torch.randn(n, self.policy.chunk_size, self.policy.action_dim, generator=self._generator)

    def _given_noise(self, noise: Any | None) -> torch.Tensor:
        """(1, T, A): the observation's own "noise" (mode "base", validated), else a draw from the generator."""
        if noise is None:
            return self._noise(1)
        shape = (self.policy.chunk_size, self.policy.action_dim)
        noise = torch.tensor(np.asarray(noise, dtype=np.float32))
        if tuple(noise.shape) != shape or not torch.isfinite(noise).all():
            raise ValueError(f"{NOISE_KEY!r} must be a finite (T, A) = {shape} array, got {tuple(noise.shape)}")
        return noise[None]

    def _context_job(
        self, images: torch.Tensor, instruction: str, states: torch.Tensor, on_worker: bool = True
    ) -> tuple[torch.Tensor, float, float]:
        """encode_context(o_t, l'); on the worker with its own thread budget and CUDA stream."""
        if on_worker and self.config.context_threads and not getattr(self._worker_ready, "done", False):
            # An OpenMP setting of the calling thread only; never applied to the caller's (policy's) thread.
            torch.set_num_threads(self.config.context_threads)
            self._worker_ready.done = True
        start = time.perf_counter()
        with torch.inference_mode():  # grad mode is thread-local
            if self._stream is not None:
                with torch.cuda.stream(self._stream):
                    ctx = self._encode_context(images, instruction, states)
                self._stream.synchronize()
            else:
                ctx = self._encode_context(images, instruction, states)
        return ctx, start, time.perf_counter()

    def _encode_context(self, images: torch.Tensor, instruction: str, states: torch.Tensor) -> torch.Tensor:
        """(1, D) context the candidates are scored against (see `VerifyConfig.score_text`); `states` (1, S) is
        read only by a verifier with a proprio input (`VerifierConfig.state_dim`)."""
        if self.config.score_text == "rephrases" and len(self.rephrases) > 1:
            # the mean of K unit contexts: its cosine with a is proportional to the mean of the K cosines
            extra = (states,) if reads_state(self.verifier) else ()
            return self.verifier.encode_context_texts(images, list(self.rephrases), *extra).mean(0, keepdim=True)
        return encode_context_at(self.verifier, images, [instruction], states)

    def _sample_and_context(
        self, images: torch.Tensor, states: torch.Tensor, instructions: list[str], prompt: str
    ) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
        """ONE batched policy call for all candidates, with encode_context(o_t, l') overlapped on the worker."""
        n = len(instructions)
        noise = self._noise(n)
        future: Future | None = None
        start = time.perf_counter()
        if self._pool is not None:
            future = self._pool.submit(self._context_job, images, prompt, states)
        chunks = self.policy.sample_chunks(
            images.expand(n, -1, -1, -1), states.expand(n, -1), instructions, noise=noise
        )
        policy_end = time.perf_counter()
        if future is not None:
            ctx, c_start, c_end = future.result()
            if self._stream is not None:
                ctx.record_stream(torch.cuda.current_stream(ctx.device))
        else:
            ctx, c_start, c_end = self._context_job(images, prompt, states, on_worker=False)
        overlap = max(0.0, min(policy_end, c_end) - max(start, c_start))
        context_s = c_end - c_start
        timing = {
            "policy_ms": 1e3 * (policy_end - start),
            "context_ms": 1e3 * context_s,
            "overlap_ms": 1e3 * overlap,
            "overlap": overlap / context_s if context_s > 0 else 0.0,
            "wait_ms": 1e3 * max(0.0, c_end - policy_end),  # context still running after the policy finished
            "_start": start,
        }
        return torch.as_tensor(chunks).float(), ctx, timing

    def _action_inputs(self, chunks: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """encode_actions' inputs for chunks (N, Tp, A): h_t (N, C, A), chunks (N, T, A), their masks."""
        hist, hmask = self._history.batch(len(chunks))
        vchunks, cmask = fit_chunks(chunks, self._v_chunk)
        return hist, vchunks, hmask, cmask

    def _score(self, ctx: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
        """s_j = V(o_t, h_t, l', a_j) for chunks (N, Tp, A) -> (N,) float32 cosine scores."""
        actions = self.verifier.encode_actions(*self._action_inputs(chunks))  # (N, D)
        context = ctx.reshape(1, -1).to(actions.device)
        return torch.as_tensor(self.verifier.score(context, actions[None])).reshape(-1).float().cpu()

    def _finish(
        self,
        chunk: torch.Tensor,
        rephrase: str,
        k: int,
        j: int,
        scores: torch.Tensor,
        timing: dict[str, float],
    ) -> dict[str, Any]:
        end = time.perf_counter()
        start = timing.pop("_start", end)
        timing["total_ms"] = 1e3 * (end - start)
        timing["verify_ms"] = timing["total_ms"] - timing.get(
            "policy_ms", 0.0
        )  # critical-path cost on top of π
        grid = scores.numpy().astype(np.float32) if scores.numel() else np.zeros((0, 0), np.float32)
        selected = float(grid[k, j]) if grid.size else None
        return {
            "actions": chunk.numpy().astype(np.float32),
            "rephrase": rephrase,
            "k": int(k),
            "j": int(j),
            "scores": grid,
            "score": selected,
            "timing": timing,
        }

    def _unverified(
        self, images: torch.Tensor, states: torch.Tensor, instruction: str, k: int, noise: Any | None
    ) -> dict[str, Any]:
        """Modes "base" and "random_rephrase": one sample, no verifier."""
        noise = self._given_noise(noise)
        start = time.perf_counter()
        chunks = self.policy.sample_chunks(images, states, [instruction], noise=noise)
        policy_ms = 1e3 * (time.perf_counter() - start)
        timing = {
            "policy_ms": policy_ms,
            "context_ms": 0.0,
            "actions_ms": 0.0,
            "overlap_ms": 0.0,
            "overlap": 0.0,
            "wait_ms": 0.0,
            "_start": start,
        }
        return self._finish(torch.as_tensor(chunks).float()[0], instruction, k, 0, torch.zeros(0), timing)

    def _search(self, images: torch.Tensor, states: torch.Tensor, prompt: str) -> dict[str, Any]:
        """Modes "cover", "flat", "gated", "softmax" over the K×M grid (paper Alg. 2 steps 1-4)."""
        cfg, kk, m = self.config, len(self.rephrases), self._samples_now()
        instructions = [r for r in self.rephrases for _ in range(m)]  # rephrase k repeated M times
        chunks, ctx, timing = self._sample_and_context(images, states, instructions, prompt)
        t0 = time.perf_counter()
        if cfg.mode == "gated":
            first = self._score(ctx, chunks[:1])  # the reference gate: score (1, 1) alone first
            if gated(float(first[0]), cfg.gate_threshold):
                grid = torch.full((kk, m), float("nan"))
                grid[0, 0] = first[0]
                k, j = 0, 0
            else:
                grid = self._score(ctx, chunks).reshape(kk, m)
                k, j = select_hierarchical(grid)
        else:
            grid = self._score(ctx, chunks).reshape(kk, m)  # every candidate vs the ORIGINAL l'
            k, j = self._pick(grid)
        timing["actions_ms"] = 1e3 * (time.perf_counter() - t0)
        return self._finish(chunks[k * m + j], self.rephrases[k], k, j, grid, timing)

    def _pick(self, grid: torch.Tensor) -> tuple[int, int]:
        """(k*, j*) on a scored (K, M) grid under modes "cover" (Alg. 2 step 4), "flat" and "softmax"; with
        chunk_choice "policy", j* = 0 (k*'s first sample, unranked)."""
        k, j = self._rule(grid)
        return (k, 0) if self.config.chunk_choice == "policy" else (k, j)

    def _rule(self, grid: torch.Tensor) -> tuple[int, int]:
        if self.config.mode == "flat":
            return select_flat(grid)
        if self.config.mode == "softmax":
            return select_softmax(grid, self.config.temperature, self._generator)
        if self.config.rephrase_memory:
            k, j, self._rephrase_totals = select_accumulated(grid, self._rephrase_totals)
            return k, j
        if self.config.rephrase_commit or self.config.rephrase_boot:
            k, j = select_committed(grid, self._committed, self.config.rephrase_margin)
            self._committed = k
            return k, j
        if self.config.rephrase_margin > 0:
            return select_margin(grid, self.config.rephrase_margin)
        return select_hierarchical(grid)

    def _oracle(
        self, chunks: torch.Tensor, obs: dict[str, Any], start: float, policy_end: float,
        extra: dict[str, float] | None = None,
    ) -> dict[str, Any]:
        """Diagnostic mode "oracle": the candidate (K·M, T, A) nearest to the observation's privileged reference.
        Timing: the policy call up to `policy_end`; the RMSE choice counts as verification (`actions_ms`)."""
        if EXPERT_CHUNK_KEY not in obs:
            raise KeyError(
                f"mode 'oracle' needs the privileged reference chunk {EXPERT_CHUNK_KEY!r} in every observation; "
                "the closed-loop harness adds it for agents with privileged_reference_steps > 0"
            )
        t0 = time.perf_counter()
        reference = torch.as_tensor(np.ascontiguousarray(obs[EXPERT_CHUNK_KEY], dtype=np.float32))
        if self.config.oracle_distance == "normalised":
            what = "oracle_distance 'normalised' (else use 'env')"
            chunks_for_distance = self._normalised(chunks, what)
            reference = self._normalised(reference, what)
        else:
            chunks_for_distance = chunks
        rmse = reference_rmse(chunks_for_distance, reference).reshape(len(self.rephrases), -1)  # (K, M)
        k, j = select_flat(-rmse)  # nearest; ties to the lowest index
        timing = _chosen_without_verifier(start, policy_end, t0, extra)
        out = self._finish(chunks[k * rmse.shape[1] + j], self.rephrases[k], k, j, torch.zeros(0), timing)
        out["rmse"] = rmse.numpy().astype(np.float32)
        return out

    def _normalised(self, chunks: torch.Tensor, what: str) -> torch.Tensor:
        """Chunks in the policy's normalised action units (each dimension divided by its training std)."""
        normalize = getattr(self.policy, "normalize_actions", None)
        if normalize is None:
            raise TypeError(f"{what} needs a policy with normalize_actions (its action statistics); "
                            f"{type(self.policy).__name__} has none")
        dev = getattr(self.policy, "device", torch.device("cpu"))  # the action statistics live there
        return normalize(chunks.to(dev)).cpu()

    def _agreement(
        self, chunks: torch.Tensor, start: float, policy_end: float, extra: dict[str, float] | None = None
    ) -> dict[str, Any]:
        """Mode "consistency": of the (K·M, T, A) candidates, the medoid of the phrasing whose samples agree
        most. Timing as for the oracle: the agreement counts as verification (`actions_ms`)."""
        t0 = time.perf_counter()
        m = self.config.num_samples
        if getattr(self.policy, "normalize_actions", None) is not None:
            units = self._normalised(chunks, "mode 'consistency'")
        else:  # a policy without action statistics: each dimension by its spread over this decision's candidates
            units = chunks / chunks.std(dim=(0, 1), keepdim=True).clamp_min(1e-6)
        grid = agreement_scores(units, m).float()  # (K, M)
        k, j = select_hierarchical(grid)
        timing = _chosen_without_verifier(start, policy_end, t0, extra)
        return self._finish(chunks[k * m + j], self.rephrases[k], k, j, grid, timing)

    def _gaussian_draws(self, samples: torch.Tensor) -> torch.Tensor:
        """(F, T, A) policy samples -> (N, T, A) draws of the per-step/dim Gaussian fitted to them."""
        cfg = self.config
        mean = samples.mean(dim=0)
        std = samples.std(dim=0, unbiased=False).clamp_min(cfg.gaussian_min_std)
        eps = torch.randn((cfg.gaussian_candidates, *mean.shape), generator=self._generator)
        return mean + std * eps

    def _gaussian(self, images: torch.Tensor, states: torch.Tensor, prompt: str) -> dict[str, Any]:
        """RoboMonkey-style: fit N(μ, σ²) per step/dim to a few samples under l', verify N draws from it."""
        cfg = self.config
        samples, ctx, timing = self._sample_and_context(
            images, states, [prompt] * cfg.gaussian_fit_samples, prompt
        )
        t0 = time.perf_counter()
        candidates = self._gaussian_draws(samples)  # (N, T, A)
        grid = self._score(ctx, candidates).reshape(1, -1)
        k, j = select_flat(grid)
        timing["actions_ms"] = 1e3 * (time.perf_counter() - t0)
        return self._finish(candidates[j], prompt, k, j, grid, timing)


def _chosen_without_verifier(
    start: float, policy_end: float, choice_start: float, extra: dict[str, float] | None
) -> dict[str, float]:
    """Timing of a decision chosen among the candidates without the verifier (modes "oracle", "consistency"):
    the policy call up to `policy_end`, the choice since `choice_start` as verification (`actions_ms`)."""
    return {"policy_ms": 1e3 * (policy_end - start), "context_ms": 0.0,
            "actions_ms": 1e3 * (time.perf_counter() - choice_start), "overlap_ms": 0.0, "overlap": 0.0,
            "wait_ms": 0.0, **(extra or {}), "_start": start}


# ----------------------------------------------------------------------------------------------- lockstep


@torch.inference_mode()
def infer_batch(agents: Sequence[VerifiedPolicy], observations: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One chunk boundary of N independent episodes: `agents[i].infer(observations[i])` for every i, with ONE
    policy call for all their candidates, one `encode_context` and one `encode_actions` call.

    Each agent keeps its own episode state (h_t, rephrases, seeded generator, monitor) and draws from its own
    generator in the order `infer` does, so every episode gets the candidates, scores and choices it would get
    alone, up to float rounding of the larger batch (BLAS picks other kernels for other batch sizes). The agents
    must share one policy, one verifier and one VerifyConfig mode and sizes; mode "gated" scores the whole grid
    and gates on its (1, 1) cell. Timings in the outputs are those of the whole batched call.
    """
    if len(agents) != len(observations):
        raise ValueError(f"{len(agents)} agents but {len(observations)} observations")
    if not agents:
        return []
    lead = agents[0]
    shared = lambda a: (a.policy, a.verifier, a.config.mode, a.config.num_rephrases, a.config.num_samples,  # noqa: E731
                        a.config.boot_samples, a.config.score_text)
    if any(not isinstance(a, VerifiedPolicy) or shared(a) != shared(lead) for a in agents):
        raise ValueError(
            "infer_batch needs VerifiedPolicy agents sharing one policy, verifier, mode, K, M, boot_samples and "
            "score_text"
        )
    mode = lead.config.mode
    start = time.perf_counter()
    batch = [a._begin(obs) for a, obs in zip(agents, observations)]  # (images (1,H,W,3), states (1,S), prompt)
    rows: list[list[str]] = []  # per agent, the instruction of each candidate row
    noise: list[torch.Tensor] = []
    # agents whose chunk is one unverified sample now: the unverified modes, and rephrase_boot after decision 1
    plain = [mode in ("base", "random_rephrase") or a._booted() for a in agents]
    fixed_k = [a._random_k if mode == "random_rephrase" else a._committed if a._booted() else 0 for a in agents]
    for a, obs, (_, _, prompt), one, k in zip(agents, observations, batch, plain, fixed_k):
        if mode == "base":
            rows.append([prompt])
            noise.append(a._given_noise(obs.get(NOISE_KEY)))
            continue
        if one:
            rows.append([a.rephrases[k]])
        elif mode == "gaussian":
            rows.append([prompt] * a.config.gaussian_fit_samples)
        else:
            rows.append([r for r in a.rephrases for _ in range(a._samples_now())])  # k repeated M times
        noise.append(a._noise(len(rows[-1])))
    sizes = [len(r) for r in rows]
    chunks = lead.policy.sample_chunks(
        torch.cat([im.expand(n, -1, -1, -1) for (im, _, _), n in zip(batch, sizes)]),
        torch.cat([st.expand(n, -1) for (_, st, _), n in zip(batch, sizes)]),
        [ins for r in rows for ins in r],
        noise=torch.cat(noise),
    )
    per_agent = list(torch.as_tensor(chunks).float().split(sizes))
    policy_end = time.perf_counter()
    timing = {"policy_ms": 1e3 * (policy_end - start), "context_ms": 0.0, "actions_ms": 0.0, "overlap_ms": 0.0,
              "overlap": 0.0, "wait_ms": 0.0, "batch": float(len(agents))}
    if mode == "oracle":
        return [a._end(a._oracle(c, obs, start, policy_end, {"batch": float(len(agents))}))
                for a, c, obs in zip(agents, per_agent, observations)]
    if mode == "consistency":
        return [a._end(a._agreement(c, start, policy_end, {"batch": float(len(agents))}))
                for a, c in zip(agents, per_agent)]
    outs: list[dict[str, Any] | None] = [
        a._finish(c[0], r[0], k, 0, torch.zeros(0), {**timing, "_start": start}) if one else None
        for a, c, r, one, k in zip(agents, per_agent, rows, plain, fixed_k)
    ]
    scored = [i for i, one in enumerate(plain) if not one]  # the agents whose candidates are verified now
    if scored:
        for i, out in zip(scored, _verified_batch(
            [agents[i] for i in scored], [per_agent[i] for i in scored], [batch[i] for i in scored],
            timing, start, policy_end,
        )):
            outs[i] = out
    return [a._end(out) for a, out in zip(agents, outs)]


def _verified_batch(
    agents: Sequence[VerifiedPolicy],
    per_agent: list[torch.Tensor],
    batch: list[tuple[torch.Tensor, torch.Tensor, str]],
    timing: dict[str, float],
    start: float,
    policy_end: float,
) -> list[dict[str, Any]]:
    """`infer_batch`'s verifying half: one encode_context and one encode_actions call for these agents'
    candidates (each (N_a, T, A), the same N_a for all), then each agent's own selection rule."""
    lead, mode = agents[0], agents[0].config.mode
    verifier = lead.verifier
    if lead.config.score_text == "rephrases":  # each agent's own phrasings: one image pass per agent
        ctx = torch.cat([a._encode_context(im, p, st) for a, (im, st, p) in zip(agents, batch)])  # (N, D)
    else:
        ctx = encode_context_at(  # (N, D)
            verifier, torch.cat([im for im, _, _ in batch]), [p for _, _, p in batch],
            torch.cat([st for _, st, _ in batch]),
        )
    context_end = time.perf_counter()
    if mode == "gaussian":
        per_agent = [a._gaussian_draws(c) for a, c in zip(agents, per_agent)]  # (G, T, A) each
    inputs = [a._action_inputs(c) for a, c in zip(agents, per_agent)]
    actions = verifier.encode_actions(*(torch.cat(parts) for parts in zip(*inputs)))  # (ΣN_i, D)
    n = len(per_agent[0])
    scores = torch.as_tensor(verifier.score(ctx.to(actions.device), actions.view(len(agents), n, -1)))
    scores = scores.float().cpu()  # (N, candidates)
    timing = {**timing, "context_ms": 1e3 * (context_end - policy_end),
              "actions_ms": 1e3 * (time.perf_counter() - context_end)}
    outs = []
    for a, c, s, (_, _, prompt) in zip(agents, per_agent, scores, batch):
        if mode == "gaussian":
            grid = s.reshape(1, -1)
            k, j = select_flat(grid)
            outs.append(a._finish(c[j], prompt, k, j, grid, {**timing, "_start": start}))
            continue
        m = a._samples_now()
        grid = s.reshape(len(a.rephrases), m)
        if mode == "gated" and gated(float(grid[0, 0]), a.config.gate_threshold):
            first, grid = grid[0, 0], torch.full_like(grid, float("nan"))
            grid[0, 0] = first
            k, j = 0, 0
        else:
            k, j = a._pick(grid)
        outs.append(a._finish(c[k * m + j], a.rephrases[k], k, j, grid, {**timing, "_start": start}))
    return outs
