"""The verifier at the states a policy visits: gap closure in closed loop, not on the expert's own trajectories.

The offline metrics (`cover.eval.offline`) score candidates at held-out *expert* windows, where the action
history h_t is the expert's own past. At test time (paper §3.3, Alg. 2) h_t is what the policy executed. A head
that learned "the true chunk continues the history" ranks well on expert windows and rewards the policy's own
mistakes in closed loop; only an evaluation at visited states shows it (docs/results.md, "The action history").

`collect_visited` rolls the base policy alone (no verifier: the state distribution is the same for every
verifier evaluated on it) and, at every chunk boundary, records what CoVer would see: the frame, the executed
history, the K rephrases × M samples of one batched policy call, and each candidate's RMSE to the scripted
expert's chunk from that state (privileged, as the `oracle` row). `evaluate_visited` then replays any verifier
on exactly those candidates: the gap closure G = (RMSE_1 − RMSE_selected) / (RMSE_1 − RMSE_oracle) of
Alg. 2's pick and of the flat argmax, G of the rephrase choice alone, and the rank correlation between scores
and closeness to the expert, each with a 95 % bootstrap interval over episodes.
"""

from __future__ import annotations

import dataclasses
import io
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cover.atomic import write_bytes_atomic
from cover.inference.selection import reference_rmse, select_flat, select_hierarchical
from cover.inference.verified import ACTION_HISTORIES, fit_chunks
from cover.verifier import encode_context_at, reads_state

VISITED_FORMAT = "cover.visited_states"


@dataclass(frozen=True)
class VisitedConfig:
    """Which rollouts the visited states come from."""

    episodes: int = 10  # base-policy rollouts per task
    seed: int = 0  # layouts: `cover.eval.closed_loop.layout_seed(seed, e)`; candidate noise
    num_rephrases: int = 8  # K (the instruction first)
    num_samples: int = 5  # M
    max_chunks: int = 13  # decisions per rollout at most
    history: int = 16  # executed actions kept per decision (a verifier reads its own last C of them)

    def __post_init__(self) -> None:
        for name in ("episodes", "num_rephrases", "num_samples", "max_chunks", "history"):
            if getattr(self, name) < 1:
                raise ValueError(f"VisitedConfig.{name} must be >= 1, got {getattr(self, name)}")


@dataclass
class VisitedStates:
    """D decisions of base-policy rollouts, each with K·M candidates (rephrase-major: row k·M + j)."""

    tasks: list[str]  # (D,) task of each decision
    instructions: list[str]  # (D,) the user's instruction the candidates are scored against
    episode: np.ndarray  # (D,) int, a rollout id (unique across tasks)
    images: np.ndarray  # (D, H, W, 3) uint8
    histories: np.ndarray  # (D, C, A) float32, right-aligned executed actions
    history_mask: np.ndarray  # (D, C) bool
    candidates: np.ndarray  # (D, K·M, T, A) float32
    references: np.ndarray  # (D, T, A) float32 the scripted expert's chunk from the decision's state
    rmse: np.ndarray  # (D, K·M) float64 distance of each candidate to it (`reference_rmse`, as the oracle row)
    num_rephrases: int
    num_samples: int
    # (D, S) float32 proprio state at each decision (read by verifiers with `state_dim` > 0); None in files
    # recorded before states were kept
    states: np.ndarray | None = None
    # (D,) int64 executed steps before the decision, and (D,) int64 the executed candidate's row; None in files
    # recorded before they were kept
    timestep: np.ndarray | None = None
    executed: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.tasks)

    def normalised(self, action_std: np.ndarray) -> VisitedStates:
        """The same decisions with `rmse` in normalised action units: each dimension of the candidates and the
        reference divided by `action_std` (A,), the base policy's action std. In env units about 94 % of the
        distance is the gripper command; normalised, every dimension weighs alike (row `oracle_normalised`)."""
        std = np.asarray(action_std, dtype=np.float64).reshape(-1)
        if std.shape != (self.candidates.shape[-1],) or not (np.isfinite(std).all() and (std > 0).all()):
            raise ValueError(f"action_std must be {self.candidates.shape[-1]} positive finite values, got {std}")
        scale = torch.as_tensor(std)  # the distance `collect_visited` records, on scaled chunks
        rmse = [reference_rmse(torch.as_tensor(c) / scale, torch.as_tensor(r) / scale).numpy()
                for c, r in zip(self.candidates, self.references)]
        return dataclasses.replace(self, rmse=np.stack(rmse) if rmse else np.zeros_like(self.rmse))

    def save(self, path: str | Path) -> Path:
        """One .npz, written to a temp file and renamed (`write_bytes_atomic`)."""
        meta = {"format": VISITED_FORMAT, "tasks": self.tasks, "instructions": self.instructions,
                "num_rephrases": self.num_rephrases, "num_samples": self.num_samples}
        buf = io.BytesIO()
        np.savez(buf, meta=np.asarray(json.dumps(meta)), episode=self.episode, images=self.images,
                 histories=self.histories, history_mask=self.history_mask, candidates=self.candidates,
                 references=self.references, rmse=self.rmse,
                 **{name: value for name, value in (("states", self.states), ("timestep", self.timestep),
                                                     ("executed", self.executed)) if value is not None})
        return write_bytes_atomic(path, buf.getvalue())

    @classmethod
    def load(cls, path: str | Path) -> VisitedStates:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"no visited-state file at {path}; collect one with collect_visited(...).save()")
        with np.load(path) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("format") != VISITED_FORMAT:
                raise ValueError(f"{path} is not a visited-state file (format {meta.get('format')!r})")
            return cls(meta["tasks"], meta["instructions"], z["episode"], z["images"], z["histories"],
                       z["history_mask"], z["candidates"], z["references"], z["rmse"], int(meta["num_rephrases"]),
                       int(meta["num_samples"]),
                       *(z[name] if name in z.files else None for name in ("states", "timestep", "executed")))


def _record_rollout(
    env: Any, obs: dict[str, Any], info: dict[str, Any], policy: Any, texts: list[str], executed_row: int,
    cfg: VisitedConfig, generator: torch.Generator, rows: dict[str, list[Any]], task: str, instruction: str,
    rollout: int,
) -> bool:
    """One rollout from a reset env: at every chunk boundary, one batched policy call over `texts` (K·M
    candidates) recorded in `rows` with the expert's chunk from that state; candidate `executed_row` is executed.
    Returns the rollout's success."""
    from cover.eval.closed_loop import chunk_camera
    from cover.sim.expert import expert_chunk

    n = len(texts)
    executed: list[np.ndarray] = []
    success, done, decisions = bool(info.get("success", False)), False, 0
    while not (success or done) and decisions < cfg.max_chunks:
        reference = expert_chunk(env.unwrapped, policy.chunk_size)
        image = torch.as_tensor(obs["image"])[None]
        state = torch.as_tensor(obs["state"])[None]
        chunks = torch.as_tensor(policy.sample_chunks(
            image.expand(n, -1, -1, -1), state.expand(n, -1), texts, generator=generator
        )).float()
        past = np.zeros((cfg.history, chunks.shape[-1]), np.float32)
        mask = np.zeros(cfg.history, bool)
        recent = executed[-cfg.history:]
        if recent:
            past[cfg.history - len(recent):] = np.stack(recent)
            mask[cfg.history - len(recent):] = True
        for key, value in (("tasks", task), ("instructions", instruction), ("episode", rollout),
                           ("timestep", len(executed)), ("executed", executed_row),
                           ("images", np.asarray(obs["image"], np.uint8)),
                           ("states", np.asarray(obs["state"], np.float32)), ("histories", past), ("mask", mask),
                           ("cand", chunks.numpy()), ("ref", np.asarray(reference, np.float32)),
                           ("rmse", reference_rmse(chunks, reference).numpy())):
            rows[key].append(value)
        decisions += 1
        actions = chunks[executed_row].numpy()
        with chunk_camera(env, len(actions)) as camera:  # the camera is off inside a chunk, as in the closed loop
            for j, action in enumerate(actions):
                camera(j)
                obs, _, terminated, truncated, info = env.step(action)
                executed.append(np.asarray(action, np.float32))
                success = success or bool(info.get("success", False))
                if terminated or truncated or success:
                    done = True
                    break
    return success


_ROW_KEYS = ("tasks", "instructions", "episode", "timestep", "executed", "images", "states", "histories", "mask",
             "cand", "ref", "rmse")


def _stack_rows(rows: dict[str, list[Any]], k: int, m: int) -> VisitedStates:
    if not rows["tasks"]:
        raise ValueError("no decisions were recorded: every rollout started in a success state")
    return VisitedStates(rows["tasks"], rows["instructions"], np.asarray(rows["episode"]), np.stack(rows["images"]),
                         np.stack(rows["histories"]), np.stack(rows["mask"]), np.stack(rows["cand"]),
                         np.stack(rows["ref"]), np.stack(rows["rmse"]), k, m, np.stack(rows["states"]),
                         np.asarray(rows["timestep"], np.int64), np.asarray(rows["executed"], np.int64))


def collect_visited(
    policy: Any,
    instructions: Mapping[str, str],
    rephrases: Mapping[str, Sequence[str]],
    cfg: VisitedConfig = VisitedConfig(),
    env_factory: Any = None,
    on_episode: Callable[[str, int, bool], None] | None = None,
) -> VisitedStates:
    """Roll the base policy on each task under `instructions[task]`; record every decision (see module doc).

    The executed chunk is the instruction's own first sample (one sample under the instruction, as the `base` row
    executes); rephrases[instruction] gives the K − 1 rephrases that join it in the batched call."""
    from cover.eval.closed_loop import SimEnvFactory, layout_seed

    factory = env_factory or SimEnvFactory()
    k, m = cfg.num_rephrases, cfg.num_samples
    rows: dict[str, list[Any]] = {key: [] for key in _ROW_KEYS}
    generator = torch.Generator().manual_seed(cfg.seed)
    rollout = 0
    for task, instruction in instructions.items():
        phrasings = [instruction, *list(rephrases.get(instruction, []))][:k]
        if len(phrasings) < k:
            raise ValueError(f"{task}: {len(phrasings)} phrasings of {instruction!r}, need K = {k} (instruction + K - 1)")
        texts = [p for p in phrasings for _ in range(m)]
        env = factory.make(task)
        try:
            for e in range(cfg.episodes):
                obs, info = env.reset(seed=layout_seed(cfg.seed, e))
                success = _record_rollout(env, obs, info, policy, texts, 0, cfg, generator, rows, task, instruction,
                                          rollout)
                if on_episode is not None:
                    on_episode(task, e, success)
                rollout += 1
        finally:
            env.close()
    return _stack_rows(rows, k, m)


def concat_visited(parts: Sequence[VisitedStates]) -> VisitedStates:
    """One VisitedStates from several with the same K, M and recorded fields (e.g. collection jobs); the
    episode ids are kept as they are (`collect_training_visited` numbers rollouts globally)."""
    if not parts:
        raise ValueError("concat_visited needs at least one VisitedStates")
    k, m = parts[0].num_rephrases, parts[0].num_samples
    if any((p.num_rephrases, p.num_samples) != (k, m) for p in parts):
        raise ValueError("every part must have the same K rephrases and M samples")
    arrays: dict[str, Any] = {}
    for f in dataclasses.fields(VisitedStates):
        values = [getattr(p, f.name) for p in parts]
        if f.name in ("tasks", "instructions"):
            arrays[f.name] = [x for v in values for x in v]
        elif f.name in ("num_rephrases", "num_samples"):
            arrays[f.name] = values[0]
        elif all(v is None for v in values):
            arrays[f.name] = None
        elif any(v is None for v in values):
            raise ValueError(f"some parts record {f.name} and some do not")
        else:
            arrays[f.name] = np.concatenate(values)
    return VisitedStates(**arrays)


TRAINING_DRAWS = 10_000  # training tasks one rollout may draw before one has a template the bank holds


def training_layout_seed(seed: int, rollout: int) -> int:
    """Environment seed of training-mix rollout `rollout` (< 100,000) under seed `seed`: apart from every
    evaluation layout of an evaluation seed below 499 (`cover.eval.closed_loop.layout_seed`) and from the
    episodes `cover data generate` draws for a data seed below 50."""
    if not 0 <= rollout < 100_000:
        raise ValueError(f"rollout must be in [0, 100000), got {rollout}")
    return 50_000_000 + 100_000 * seed + rollout


def collect_training_visited(
    policy: Any,
    bank: Mapping[str, Sequence[str]],
    cfg: VisitedConfig = VisitedConfig(),
    env_factory: Callable[[], Any] | None = None,
    on_episode: Callable[[str, int, bool], None] | None = None,
    first: int = 0,
) -> VisitedStates:
    """The base policy's own states on the *training* mix (never an evaluation task or layout), for training a
    verifier where it is used (`cover.training.visited`): rollouts `first` .. `first + cfg.episodes - 1` of
    sampled training scenes.

    A rollout draws training tasks (`sample_training_task`) until one has a template the bank holds and fits
    the table (a task of another training combination has no training rephrases, and the verifier trains on
    none of its windows). It takes K phrasings of that template — the template and K − 1 rephrases from the
    training `bank` ({template: [rephrase, ...]}) — and executes the first sample of one of them, drawn per
    rollout, so the states include those a misread phrasing leads to. Every decision records the K·M
    candidates (rephrase-major) and their distance to the scripted expert's chunk from that state;
    `instructions` holds the template (what the candidates are scored against), `executed` the executed
    candidate's row and `episode` the rollout's index. Each rollout has its own seeds, so rollouts split over
    several calls (`first`) give the same records as one call."""
    from cover.sim import GENERIC_ID
    from cover.sim.layout import LayoutError
    from cover.sim.tasks import sample_training_task

    k, m = cfg.num_rephrases, cfg.num_samples
    if env_factory is None:
        import gymnasium as gym

        def env_factory() -> Any:
            return gym.make(GENERIC_ID)

    rows: dict[str, list[Any]] = {key: [] for key in _ROW_KEYS}
    env = env_factory()
    try:
        for e in range(first, first + cfg.episodes):
            rng = np.random.default_rng([cfg.seed, 13, e])
            for _ in range(TRAINING_DRAWS):
                task = sample_training_task(rng)
                pool = list(bank.get(task.instruction, ()))
                if not pool:
                    continue
                try:
                    obs, info = env.reset(seed=training_layout_seed(cfg.seed, e), options={"task": task})
                except LayoutError:  # this scene does not fit the table: draw another task
                    continue
                break
            else:
                raise ValueError(
                    f"{TRAINING_DRAWS} training tasks drawn, none with a template the bank holds: pass the "
                    "training bank of the data the policy was trained on"
                )
            if len(pool) < k - 1:
                raise ValueError(
                    f"the bank holds {len(pool)} rephrases of the training template {task.instruction!r}; K = {k} "
                    "needs K - 1: rephrase more (`cover data rephrase-bank`) or lower num_rephrases"
                )
            phrasings = [task.instruction, *(pool[i] for i in rng.choice(len(pool), k - 1, replace=False))]
            texts = [p for p in phrasings for _ in range(m)]
            executed_row = int(rng.integers(k)) * m
            generator = torch.Generator().manual_seed(int(rng.integers(2**62)))
            success = _record_rollout(env, obs, info, policy, texts, executed_row, cfg, generator, rows, task.id,
                                      task.instruction, e)
            if on_episode is not None:
                on_episode(task.id, e, success)
    finally:
        env.close()
    return _stack_rows(rows, k, m)


def _spec(verifier: Any, fallback_chunk: int) -> tuple[int, int]:
    spec = getattr(getattr(verifier, "config", None), "actions", None)
    if spec is None:
        raise ValueError("evaluate_visited needs a verifier with config.actions (its history C and chunk T)")
    return int(spec.history), int(spec.chunk or fallback_chunk)


@torch.no_grad()
def visited_scores(verifier: Any, visited: VisitedStates, action_history: str = "executed") -> np.ndarray:
    """(D, K·M) verifier scores of every recorded candidate against its decision's instruction; h_t = the
    verifier's last C executed actions ("executed", as deployed) or masked ("none")."""
    if action_history not in ACTION_HISTORIES:
        raise ValueError(f"action_history must be one of {ACTION_HISTORIES}, got {action_history!r}")
    c, t = _spec(verifier, visited.candidates.shape[2])
    if c > visited.histories.shape[1]:
        raise ValueError(f"the verifier reads {c} past actions but only {visited.histories.shape[1]} were recorded")
    if reads_state(verifier) and visited.states is None:
        raise ValueError(
            "this verifier reads the proprio state, but the visited-state file has none (recorded before states "
            "were kept); collect it again with collect_visited"
        )
    out = np.zeros(visited.rmse.shape, np.float64)
    n = visited.candidates.shape[1]
    for d in range(len(visited)):
        state = None if visited.states is None else visited.states[d][None]
        ctx = encode_context_at(verifier, torch.as_tensor(visited.images[d])[None], [visited.instructions[d]], state)
        hist = torch.as_tensor(visited.histories[d, visited.histories.shape[1] - c:])
        hmask = torch.as_tensor(visited.history_mask[d, visited.history_mask.shape[1] - c:])
        if action_history == "none":
            hist, hmask = torch.zeros_like(hist), torch.zeros_like(hmask)
        chunks, cmask = fit_chunks(torch.as_tensor(visited.candidates[d]), t)
        actions = verifier.encode_actions(hist.expand(n, -1, -1), chunks, hmask.expand(n, -1), cmask)
        out[d] = torch.as_tensor(verifier.score(ctx.to(actions.device), actions[None])).reshape(-1).double().cpu()
    return out


def _closure(r1: np.ndarray, sel: np.ndarray, best: np.ndarray) -> float:
    gap = float(r1.sum() - best.sum())
    return float(r1.sum() - sel.sum()) / gap if gap > 0 else float("nan")


def _ranks(x: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(x, axis=-1), axis=-1).astype(np.float64)


def _spearman(scores: np.ndarray, closeness: np.ndarray) -> np.ndarray:
    """Per-row Spearman correlation (no ties expected in float scores); NaN where a row is constant."""
    a, b = _ranks(scores), _ranks(closeness)
    a -= a.mean(-1, keepdims=True)
    b -= b.mean(-1, keepdims=True)
    den = np.sqrt((a * a).sum(-1) * (b * b).sum(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, (a * b).sum(-1) / den, np.nan)


def alg2_picks(scores: np.ndarray, k: int, m: int) -> np.ndarray:
    """(D, K·M) scores -> (D,) flat index k·M + j of Alg. 2's pick at each decision (`select_hierarchical`)."""
    picks = [select_hierarchical(torch.as_tensor(row).reshape(k, m)) for row in scores]
    return np.asarray([kk * m + jj for kk, jj in picks], np.int64)


def visited_metrics(
    scores: np.ndarray, visited: VisitedStates, boot: int = 1000, seed: int = 0
) -> dict[str, Any]:
    """G of Alg. 2's pick, of the flat argmax and of the rephrase choice alone (mean RMSE of the chosen
    rephrase's M samples against the mean over rephrases and the best rephrase), and the mean Spearman
    correlation of scores with −RMSE; overall (with 95 % bootstrap intervals over episodes) and per task."""
    k, m = visited.num_rephrases, visited.num_samples
    if scores.shape != visited.rmse.shape:
        raise ValueError(f"scores must be {visited.rmse.shape} (decisions, K·M), got {scores.shape}")
    d = len(visited)
    rmse = visited.rmse
    picks = alg2_picks(scores, k, m)
    sel = rmse[np.arange(d), picks]
    k_sel = rmse.reshape(d, k, m)[np.arange(d), picks // m].mean(1)
    flat = np.zeros(d)
    for i in range(d):
        fk, fj = select_flat(torch.as_tensor(scores[i]).reshape(k, m))
        flat[i] = rmse[i, fk * m + fj]
    per_k = rmse.reshape(d, k, m).mean(2)
    parts = {"r1": rmse.mean(1), "best": rmse.min(1), "sel": sel, "flat": flat,
             "k_r1": per_k.mean(1), "k_best": per_k.min(1), "k_sel": k_sel, "rho": _spearman(scores, -rmse)}

    def summary(idx: np.ndarray) -> dict[str, float]:
        p = {key: v[idx] for key, v in parts.items()}
        return {
            "gap_closure": _closure(p["r1"], p["sel"], p["best"]),
            "gap_closure_flat": _closure(p["r1"], p["flat"], p["best"]),
            "rephrase_gap_closure": _closure(p["k_r1"], p["k_sel"], p["k_best"]),
            "spearman": float(np.nanmean(p["rho"])),
            "rmse_selected": float(p["sel"].mean()),
            "rmse_one": float(p["r1"].mean()),
            "rmse_oracle": float(p["best"].mean()),
            "decisions": int(len(idx)),
        }

    everything = summary(np.arange(d))
    episodes = np.unique(visited.episode)
    by_episode = [np.flatnonzero(visited.episode == e) for e in episodes]
    rng = np.random.default_rng(seed)
    draws: dict[str, list[float]] = {key: [] for key in ("gap_closure", "gap_closure_flat", "rephrase_gap_closure",
                                                         "spearman")}
    for _ in range(boot):
        idx = np.concatenate([by_episode[j] for j in rng.integers(0, len(by_episode), len(by_episode))])
        s = summary(idx)
        for key in draws:
            draws[key].append(s[key])
    for key, values in draws.items():
        everything[f"{key}_ci95"] = [float(np.nanpercentile(values, 2.5)), float(np.nanpercentile(values, 97.5))]
    tasks = np.asarray(visited.tasks)
    everything["tasks"] = {t: summary(np.flatnonzero(tasks == t)) for t in dict.fromkeys(visited.tasks)}
    return everything


GRIPPER_PHASES = ("keep_open", "close", "keep_closed", "open")


def gripper_phases(
    scores: np.ndarray, visited: VisitedStates, gripper_dim: int = -1, closed_below: float = 0.5
) -> dict[str, dict[str, dict[str, float]]]:
    """Where a pick goes wrong, by what the scripted expert's gripper does over the decision's chunk.

    Each decision falls in one phase of the reference's open / closed command (`closed_below`: the
    environment's threshold, 1 = open): keep_open, close (open then closed), keep_closed (carrying), open
    (releasing). Per phase, the share of chunk steps whose open / closed state differs from the reference, for
    a random candidate (the mean over candidates), the verifier's pick, and the oracle's (nearest to the
    reference): over all K·M candidates with Alg. 2's pick ("all"), and over the instruction's own M samples
    with the argmax among them ("instruction", the K = 1 row). Most of the oracle's distance is the gripper
    command (docs/results.md), and a wrong release while carrying is a failed episode."""
    k, m = visited.num_rephrases, visited.num_samples
    if scores.shape != visited.rmse.shape:
        raise ValueError(f"scores must be {visited.rmse.shape} (decisions, K·M), got {scores.shape}")
    ref = visited.references[..., gripper_dim] >= closed_below  # (D, T) open
    t = min(ref.shape[1], visited.candidates.shape[2])
    ref = ref[:, :t]
    cand = visited.candidates[:, :, :t, gripper_dim] >= closed_below  # (D, N, T)
    wrong = (cand != ref[:, None, :]).mean(-1)  # (D, N)
    phase = np.where(ref.all(1), 0, np.where((~ref).all(1), 2, np.where(ref[:, 0], 1, 3)))
    d = np.arange(len(visited))
    picks = alg2_picks(scores, k, m)
    scopes = {
        "all": (wrong, picks, visited.rmse.argmin(1)),
        "instruction": (wrong[:, :m], scores[:, :m].argmax(1), visited.rmse[:, :m].argmin(1)),
    }
    out: dict[str, dict[str, dict[str, float]]] = {}
    for scope, (w, pick, best) in scopes.items():
        out[scope] = {}
        for p, name in enumerate(GRIPPER_PHASES):
            i = phase == p
            if i.any():
                out[scope][name] = {"decisions": int(i.sum()), "random": float(w[i].mean()),
                                    "selected": float(w[d, pick][i].mean()), "oracle": float(w[d, best][i].mean())}
    return out


def evaluate_visited(
    verifier: Any, visited: VisitedStates, action_history: str = "executed", boot: int = 1000, seed: int = 0,
    action_std: np.ndarray | None = None,
) -> dict[str, Any]:
    """`visited_metrics` of `verifier`'s scores on the recorded candidates (env-unit distance), with their
    `gripper_phases`; given the policy's `action_std`, also "normalised": the metrics in normalised units."""
    scores = visited_scores(verifier, visited, action_history)
    out = {**visited_metrics(scores, visited, boot, seed), "gripper": gripper_phases(scores, visited)}
    if action_std is not None:
        metrics = visited_metrics(scores, visited.normalised(action_std), boot, seed)
        out["normalised"] = {k: v for k, v in metrics.items() if k != "tasks"}
    return out
