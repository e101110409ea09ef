"""Closed-loop evaluation: success of each agent row on the ID and OOD tasks (paper §4.4, appendix table).

Every (row, task, instruction, seed) cell runs `episodes` rollouts; episode e of seed s always uses the same
layout seed for every row, so rows are compared on identical scenes (a paired design), and its agent is
built with that seed too, so an episode's rollout depends on nothing but its own seeds. Success per seed is
the fraction of its rollouts that succeed; a task reports mean ± std over seeds, and a row its ID and OOD
averages. With `lockstep` the episodes of a cell step together: one environment each, and at every chunk
boundary ONE batched agent call (`cover.inference.verified.infer_batch`) for all that are still running.
Work is spread over `workers` processes (one torch thread each); agents and environments come from
picklable factories so fakes can stand in for the simulator and the checkpoints in tests.

An agent with a positive `privileged_reference_steps` (the *diagnostic* oracle row) gets, before each
`infer`, the scripted expert's chunk of that many steps from the simulator state (`reference_chunk`: the embedded
suite's `cover.sim.expert.expert_chunk` or SIMPLER's `cover.sim.simpler.expert.imagine_simpler_chunk`) under
`cover.inference.verified.EXPERT_CHUNK_KEY`; no other agent sees privileged state.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import multiprocessing as mp
import os
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from cover.atomic import write_text_atomic
from cover.eval.artifacts import write_json_atomic
from cover.eval.report import ID_TASKS, OOD_TASKS, ROWS, task_split
from cover.policies.base import ACTIONS_KEY, IMAGE_KEY, PROMPT_KEY, STATE_KEY, Agent

log = logging.getLogger(__name__)

# Keys an agent's infer() output may carry the selected candidate's verifier score under.
SCORE_KEYS = ("score", "selected_score", "verifier_score")


@dataclass(frozen=True)
class ClosedLoopConfig:
    """What the closed-loop table runs."""

    rows: tuple[str, ...] = ROWS  # agent rows (paper table order)
    tasks: tuple[str, ...] = ID_TASKS + OOD_TASKS  # task ids
    episodes: int = 10  # rollouts per (row, task, instruction, seed)
    seeds: tuple[int, ...] = (0, 1, 2)  # evaluation seeds; mean ± std is over these
    workers: int = 2  # processes (one torch thread each); 0 runs in this process
    videos_per_cell: int = 1  # videos saved per (row, task), from the first seed's first episodes
    max_chunks: int = 0  # cap on chunk decisions per episode; 0 = the environment's own time limit
    video_fps: int = 5  # Bridge control rate
    lockstep: bool = True  # step a cell's episodes together, one batched agent call each chunk; False = one by one
    # paired differences (row A - row B) reported with a bootstrap 95 % interval on the ID and OOD averages
    comparisons: tuple[tuple[str, str], ...] = (("base+cover", "base"), ("base+cover", "base+inst_aug"))
    compare_to_base: bool = True  # also every other row that ran minus "base", when base ran
    bootstrap_resamples: int = 10_000  # resamples of every bootstrap interval
    bootstrap_seed: int = 0  # seed of those resamples (so the intervals are reproducible)

    def __post_init__(self) -> None:
        if self.episodes < 1 or not self.seeds or not self.rows or not self.tasks:
            raise ValueError("closed loop needs episodes >= 1 and at least one seed, row and task")
        if self.workers < 0 or self.videos_per_cell < 0 or self.max_chunks < 0:
            raise ValueError("workers, videos_per_cell and max_chunks must be >= 0")
        for task in self.tasks:
            if task.startswith("simpler/"):
                try:
                    task_split(task)
                except KeyError as e:
                    raise ValueError(f"closed loop: {e.args[0]}") from None


QUICK = ClosedLoopConfig(episodes=2, seeds=(0, 1, 2), max_chunks=12)
FULL = ClosedLoopConfig(episodes=10, seeds=(0, 1, 2))  # 30 rollouts per (row, task): paired across rows


class AgentFactory(Protocol):
    """Builds the agent for one row; called inside the worker process (must be picklable).

    `seed` is the episode's own (`layout_seed`); a factory may also have `warm(instructions)`, called once per
    worker before any episode, to fill its caches in a fixed order (so results do not depend on which worker
    ran which cell first)."""

    def build(self, row: str, task: str, instruction: str, seed: int) -> Agent: ...


class EnvFactory(Protocol):
    """Builds a gymnasium-style env for a task (reset(seed) -> (obs, info); step(a) -> 5-tuple)."""

    def make(self, task: str) -> Any: ...


class SimEnvFactory:
    """The `cover.sim` MuJoCo suite (gymnasium id `cover/<TaskId>-v0`), or a `simpler/...` task."""

    def make(self, task: str) -> Any:
        if task.startswith("simpler/"):  # SIMPLER's Bridge tasks (ManiSkill 3; assets from $MS_ASSET_DIR)
            from cover.sim.simpler.env import SimplerEnv

            return SimplerEnv(task)
        os.environ.setdefault("MUJOCO_GL", "egl")
        import gymnasium as gym

        from cover.sim import tasks as sim_tasks  # registers the gymnasium ids

        return gym.make(sim_tasks.gym_id(task))


@dataclass(frozen=True)
class _Unit:
    """One worker job: the episodes of one (row, task, instruction, seed) cell."""

    row: str
    task: str
    instruction: str
    instruction_index: int
    seed: int
    episodes: int
    videos: int  # how many of these episodes to record


@dataclass
class EpisodeResult:
    row: str
    task: str
    instruction: str
    seed: int
    episode: int
    success: bool
    steps: int  # environment steps taken
    decisions: int  # chunk decisions (agent.infer calls)
    decision_time_s: float  # wall time inside agent.infer
    scores: list[float] = field(default_factory=list)  # verifier score of each executed chunk (if any)
    video: str | None = None
    rephrases: list[int] = field(default_factory=list)  # index k of the rephrase behind each executed chunk (if any)
    ending: str | None = None  # how the episode ended (ENDINGS), where the env reports target, grasp and closes


def layout_seed(seed: int, episode: int) -> int:
    """Environment seed of episode `episode` under evaluation seed `seed`, shared by every row."""
    return 100_000 * (seed + 1) + episode


def _score_of(out: dict[str, Any]) -> float | None:
    for key in SCORE_KEYS:
        if key in out and out[key] is not None:
            return float(np.asarray(out[key]).reshape(-1)[0])
    return None


@dataclass
class Rollout:
    """One episode's outcome as the rollout loop sees it."""

    success: bool = False
    steps: int = 0  # environment steps taken
    decisions: int = 0  # chunk decisions (agent.infer calls)
    decision_time_s: float = 0.0  # wall time inside the agent (a lockstep call's time split over its episodes)
    scores: list[float] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    rephrases: list[int] = field(default_factory=list)  # the output's "k" per decision, when it has one
    target: str | None = None  # the env's info "target", when it reports one
    closes: list[str] = field(default_factory=list)  # info "closed_near" of every step that closed the gripper
    grasps: list[str] = field(default_factory=list)  # each object the gripper took hold of, in order
    held: str | None = None  # what the gripper holds after the last step

    def observe(self, info: dict[str, Any]) -> None:
        """Take what `episode_ending` needs from one step's info (envs that do not report it leave it empty)."""
        self.target = info.get("target", self.target)
        if info.get("closed_near") is not None:
            self.closes.append(str(info["closed_near"]))
        held = info.get("grasped")
        if held is not None and held != self.held:
            self.grasps.append(str(held))
        self.held = held

    @property
    def ending(self) -> str | None:
        return episode_ending(self.success, self.target, self.closes, self.grasps)


# How an episode ended (`episode_ending`): a success; a wrong object grasped, or the first close nearest another
# object with nothing grasped (the policy went for the wrong thing: what the instruction decides); the target
# closed at but missed, or grasped and not placed (the policy went for the right thing and fumbled it); or the
# gripper never closed.
ENDINGS = ("success", "wrong_object_grasped", "closed_near_other", "target_missed", "target_not_placed",
           "never_closed")
ENDING_LABELS = {
    "success": "success",
    "wrong_object_grasped": "grasped another object",
    "closed_near_other": "closed nearest another object",
    "target_missed": "closed at the target, missed",
    "target_not_placed": "grasped the target, not placed",
    "never_closed": "never closed",
}
WRONG_TARGET = ("wrong_object_grasped", "closed_near_other")  # what the instruction decides
FUMBLED = ("target_missed", "target_not_placed")  # the right object, a motor failure


def episode_ending(success: bool, target: str | None, closes: Sequence[str], grasps: Sequence[str]) -> str | None:
    """One of ENDINGS, judged by the first grasp (or, with none, the first close); None, success or not, when
    the env did not say which object is the target (a user's env)."""
    if target is None:
        return None
    if success:
        return "success"
    if grasps:
        return "target_not_placed" if grasps[0] == target else "wrong_object_grasped"
    if closes:
        return "target_missed" if closes[0] == target else "closed_near_other"
    return "never_closed"


def _infer_all(agents: Sequence[Agent], observations: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every agent's chunk for its observation: one batched call when they are VerifiedPolicy siblings."""
    from cover.inference.verified import VerifiedPolicy, infer_batch

    if len(agents) > 1 and all(isinstance(a, VerifiedPolicy) for a in agents):
        return infer_batch(agents, observations)  # type: ignore[arg-type]
    return [a.infer(o) for a, o in zip(agents, observations)]


def _observation(agent: Agent, env: Any, obs: dict[str, Any], instruction: str) -> dict[str, Any]:
    """The agent's observation, plus the privileged expert chunk when the agent asks for one (diagnostic rows)."""
    out = {IMAGE_KEY: obs["image"], STATE_KEY: obs["state"], PROMPT_KEY: instruction}
    steps = int(getattr(agent, "privileged_reference_steps", 0))
    if steps > 0:
        from cover.inference.verified import EXPERT_CHUNK_KEY

        out[EXPERT_CHUNK_KEY] = reference_chunk(env, steps)
    return out


def reference_chunk(env: Any, steps: int) -> np.ndarray:
    """(steps, 7): the scripted expert's chunk from the env's current state, for the embedded suite or SIMPLER."""
    from cover.sim.simpler.env import SimplerEnv

    if isinstance(env.unwrapped, SimplerEnv):
        from cover.sim.simpler.expert import imagine_simpler_chunk

        return imagine_simpler_chunk(env.unwrapped, steps)
    from cover.sim.expert import expert_chunk

    return expert_chunk(env.unwrapped, steps)


def image_switch(env: Any) -> Any | None:
    """The env (or the env a gymnasium wrapper holds) with an `observe_images` flag, or None where it has none.

    The closed loop reads an observation's image only at a chunk boundary, so inside a chunk it turns the camera
    off: the physics, states and successes are the same, and a 4-step chunk renders one frame instead of four."""
    for e in (env, getattr(env, "unwrapped", None)):
        if e is not None and hasattr(e, "observe_images"):
            return e
    return None


@contextlib.contextmanager
def chunk_camera(env: Any, steps: int, every_step: bool = False) -> Iterator[Callable[[int], None]]:
    """For the `steps` actions of one chunk: yields `before(j)`, to call before step j, which turns the env's
    camera (`image_switch`) on for the chunk's last step only; on exit, also on an early stop or an error, the
    camera is back on. `every_step` (a recorded episode) or an env without the flag: every step renders."""
    switch = None if every_step else image_switch(env)

    def before(j: int) -> None:
        if switch is not None:  # only the chunk's last observation is read (by the next decision)
            switch.observe_images = j == steps - 1

    try:
        yield before
    finally:
        if switch is not None:
            switch.observe_images = True


class EveryFrame:
    """An env behind an object without `observe_images`: `image_switch` finds no flag, so the harness renders
    every step, as the loop did before the switch (the reference `benchmarks/closed_loop_lockstep.py --camera
    every` and the tests compare against)."""

    def __init__(self, env: Any) -> None:
        self.inner = env

    def reset(self, **kwargs: Any) -> Any:
        return self.inner.reset(**kwargs)

    def step(self, action: Any) -> Any:
        return self.inner.step(action)


def run_episodes(
    agents: Sequence[Agent],
    envs: Sequence[Any],
    instruction: str,
    seeds: Sequence[int],
    max_chunks: int = 0,
    keep_frames: Sequence[bool] = (),
) -> list[Rollout]:
    """Episodes i = 0..N-1 (agent i in env i, reset with seeds[i]) in lockstep: at each chunk boundary one call
    serves every episode still running, then each executes its chunk until success, termination or truncation."""
    n = len(agents)
    if not n == len(envs) == len(seeds):
        raise ValueError(f"need one env and one seed per agent, got {n} agents, {len(envs)} envs, {len(seeds)} seeds")
    record = list(keep_frames) + [False] * (n - len(keep_frames))
    out = [Rollout() for _ in range(n)]
    obs: list[Any] = [None] * n
    running = []
    for i in range(n):
        obs[i], info = envs[i].reset(seed=int(seeds[i]))
        agents[i].reset()
        out[i].frames = [obs[i]["image"]] if record[i] else []
        out[i].success = bool(info.get("success", False))
        if not out[i].success:
            running.append(i)
    while running:
        t0 = time.perf_counter()
        chunks = _infer_all(
            [agents[i] for i in running],
            [_observation(agents[i], envs[i], obs[i], instruction) for i in running],
        )
        share = (time.perf_counter() - t0) / len(running)
        still = []
        for i, chunk in zip(running, chunks):
            r = out[i]
            r.decisions += 1
            r.decision_time_s += share
            s = _score_of(chunk)
            if s is not None:
                r.scores.append(s)
            if chunk.get("k") is not None:
                r.rephrases.append(int(chunk["k"]))
            done = False
            actions = np.asarray(chunk[ACTIONS_KEY])
            with chunk_camera(envs[i], len(actions), every_step=record[i]) as camera:
                for j, action in enumerate(actions):
                    camera(j)
                    obs[i], _, terminated, truncated, info = envs[i].step(action)
                    r.steps += 1
                    r.observe(info)
                    if record[i]:
                        r.frames.append(obs[i]["image"])
                    r.success = r.success or bool(info.get("success", False))
                    if terminated or truncated or r.success:
                        done = True
                        break
            if not (done or (max_chunks and r.decisions >= max_chunks)):
                still.append(i)
        running = still
    return out


def run_episode(
    agent: Agent, env: Any, instruction: str, seed: int, max_chunks: int = 0, keep_frames: bool = False
) -> tuple[bool, int, int, float, list[float], list[np.ndarray]]:
    """One rollout; returns (success, steps, decisions, decision seconds, scores, frames)."""
    r = run_episodes([agent], [env], instruction, [seed], max_chunks, [keep_frames])[0]
    return r.success, r.steps, r.decisions, r.decision_time_s, r.scores, r.frames


# Per-worker state: factories set once by the initializer, agents and envs cached across units.
_WORKER: dict[str, Any] = {}


def _init_worker(
    agent_factory: AgentFactory, env_factory: EnvFactory, video_dir: str | None, fps: int,
    instructions: dict[str, list[str]] | None = None,
) -> None:
    import torch

    torch.set_num_threads(1)
    os.environ.setdefault("MUJOCO_GL", "egl")
    _WORKER.update(agents=agent_factory, envs=env_factory, video_dir=video_dir, fps=fps, env_cache={})
    warm = getattr(agent_factory, "warm", None)
    if warm is not None and instructions:
        warm(sorted({ins for group in instructions.values() for ins in group}))


def _envs_for(task: str, n: int) -> list[Any]:
    """n environments of `task`, reused across jobs; those of the previous task are closed (memory stays flat)."""
    cache = _WORKER["env_cache"]
    for other in [t for t in cache if t != task]:
        for env in cache.pop(other):
            if hasattr(env, "close"):
                env.close()
    envs = cache.setdefault(task, [])
    while len(envs) < n:
        envs.append(_WORKER["envs"].make(task))
    return envs[:n]


def _run_unit(unit: _Unit, max_chunks: int, lockstep: bool = True) -> list[EpisodeResult]:
    seeds = [layout_seed(unit.seed, e) for e in range(unit.episodes)]
    record = [e < unit.videos and _WORKER["video_dir"] is not None for e in range(unit.episodes)]
    # one agent per episode, seeded like its layout: an episode's candidates depend only on its own seeds
    groups = [list(range(unit.episodes))] if lockstep else [[e] for e in range(unit.episodes)]
    rollouts: dict[int, Rollout] = {}
    for group in groups:
        agents = [_WORKER["agents"].build(unit.row, unit.task, unit.instruction, seeds[e]) for e in group]
        envs = _envs_for(unit.task, len(group))
        try:
            done = run_episodes(agents, envs, unit.instruction, [seeds[e] for e in group], max_chunks,
                                [record[e] for e in group])
        finally:
            for agent in agents:
                if hasattr(agent, "close"):
                    agent.close()
        rollouts.update(zip(group, done))
    results = []
    for e in range(unit.episodes):
        r = rollouts[e]
        video = None
        if record[e] and r.frames:
            from cover.sim.video import record_video

            name = f"{unit.row}__{unit.task}__i{unit.instruction_index}_s{unit.seed}_e{e}.mp4".replace("+", "-").replace("/", "-")
            video = str(Path(_WORKER["video_dir"]) / name)
            record_video(r.frames, video, fps=_WORKER["fps"])
        results.append(EpisodeResult(unit.row, unit.task, unit.instruction, unit.seed, e, r.success, r.steps,
                                     r.decisions, r.decision_time_s, r.scores, video, r.rephrases, r.ending))
    return results


def _units(cfg: ClosedLoopConfig, instructions: dict[str, list[str]]) -> list[_Unit]:
    units = []
    for task in cfg.tasks:
        if not instructions.get(task):
            raise ValueError(f"no instructions for task {task!r}; the instruction set covers {sorted(instructions)}")
    for task in cfg.tasks:  # task-major: a worker's consecutive jobs reuse its environments
        for row in cfg.rows:
            videos_left = cfg.videos_per_cell
            for i, ins in enumerate(instructions[task]):
                for seed in cfg.seeds:
                    n_vid = min(videos_left, cfg.episodes) if seed == cfg.seeds[0] else 0
                    videos_left -= n_vid
                    units.append(_Unit(row, task, ins, i, seed, cfg.episodes, n_vid))
    return units


def _outcomes(episodes: Sequence[EpisodeResult], row: str, task: str) -> dict[tuple[str, int, int], bool]:
    """{(instruction, seed, episode): success} of one cell; the keys pair it with the same cell of another row."""
    return {(e.instruction, e.seed, e.episode): e.success for e in episodes if e.row == row and e.task == task}


def aggregate(episodes: Sequence[EpisodeResult], cfg: ClosedLoopConfig) -> dict[str, Any]:
    """The results JSON, in percent:

    {"rows": {ROW: {"id_avg", "ood_avg", "id_ci95", "ood_ci95",
                    "tasks": {TASK: {"mean", "std" (over seeds), "successes", "n", "ci95" (Wilson)}}}},
     "comparisons": {"A - B": {"id": Interval, "ood": Interval}}}

    Row averages carry a bootstrap 95 % interval over episodes; each of `cfg.comparisons` a paired bootstrap
    interval of the difference of averages (`cover.eval.stats`), "significant" where it excludes 0.
    """
    from cover.eval.stats import bootstrap_interval, wilson_interval

    rows: dict[str, Any] = {}
    for row in cfg.rows:
        tasks: dict[str, dict[str, Any]] = {}
        for task in cfg.tasks:
            per_seed = []
            for seed in cfg.seeds:
                hits = [e.success for e in episodes if e.row == row and e.task == task and e.seed == seed]
                if hits:
                    per_seed.append(100.0 * float(np.mean(hits)))
            outcomes = list(_outcomes(episodes, row, task).values())
            if per_seed:
                ci = wilson_interval(int(sum(outcomes)), len(outcomes)).scaled(100.0)
                tasks[task] = {"mean": float(np.mean(per_seed)), "std": float(np.std(per_seed)),
                               "successes": int(sum(outcomes)), "n": len(outcomes), "ci95": [ci.low, ci.high]}
        entry: dict[str, Any] = {"tasks": tasks}
        for split in ("id", "ood"):
            present = [t for t in cfg.tasks if t in tasks and task_split(t) == split]
            entry[f"{split}_avg"] = float(np.mean([tasks[t]["mean"] for t in present])) if present else None
            entry[f"{split}_ci95"] = None
            if present:
                iv = bootstrap_interval([list(_outcomes(episodes, row, t).values()) for t in present],
                                        num_resamples=cfg.bootstrap_resamples, seed=cfg.bootstrap_seed)
                entry[f"{split}_ci95"] = [100.0 * iv.low, 100.0 * iv.high]
        endings = ending_shares(episodes, row, cfg.tasks)
        if endings:
            entry["endings"] = endings
        rows[row] = entry
    return {"rows": rows, "comparisons": compare_rows(episodes, cfg)}


def ending_shares(episodes: Sequence[EpisodeResult], row: str, tasks: Sequence[str]) -> dict[str, dict[str, float]]:
    """{"id" | "ood": {ending: percent}} of one row: each task's share of episodes per ending, averaged over the
    split's tasks (as the success averages are, so "success" equals the row's average). Tasks whose episodes
    carry no ending (an env that names no target) are left out; a split without any is absent."""
    out: dict[str, dict[str, float]] = {}
    for split in ("id", "ood"):
        per_task = []
        for task in (t for t in tasks if task_split(t) == split):
            ends = [e.ending for e in episodes if e.row == row and e.task == task]
            if ends and all(x is not None for x in ends):
                per_task.append({k: 100.0 * ends.count(k) / len(ends) for k in ENDINGS})
        if per_task:
            out[split] = {k: float(np.mean([p[k] for p in per_task])) for k in ENDINGS}
    return out


def comparison_pairs(cfg: ClosedLoopConfig) -> list[tuple[str, str]]:
    """(A, B) pairs whose paired difference A - B is reported: `cfg.comparisons`, then (with compare_to_base)
    every other row of `cfg.rows` against "base", each pair once, in that order."""
    pairs = list(dict.fromkeys(tuple(p) for p in cfg.comparisons))
    if cfg.compare_to_base and "base" in cfg.rows:
        pairs += [(r, "base") for r in cfg.rows if r != "base" and (r, "base") not in pairs]
    return pairs


def compare_rows(episodes: Sequence[EpisodeResult], cfg: ClosedLoopConfig) -> dict[str, Any]:
    """Paired bootstrap intervals (percent) of row A's ID / OOD average minus row B's, for `comparison_pairs`;
    where both rows' episodes carry endings, also of their wrong-object and fumbled shares (under "endings")."""
    out: dict[str, Any] = {}
    for a, b in comparison_pairs(cfg):
        if a not in cfg.rows or b not in cfg.rows:
            continue
        entry: dict[str, Any] = _paired(episodes, cfg, a, b, _outcomes)
        groups = {}
        for group, members in ENDING_GROUPS.items():
            per_split = _paired(episodes, cfg, a, b, lambda eps, row, task, m=members: _in_group(eps, row, task, m))
            if per_split:
                groups[group] = per_split
        if groups:
            entry["endings"] = groups
        if entry:
            out[f"{a} - {b}"] = entry
    return out


ENDING_GROUPS = {"wrong_object": WRONG_TARGET, "fumbled": FUMBLED}  # the paired differences of ending shares


def _paired(
    episodes: Sequence[EpisodeResult], cfg: ClosedLoopConfig, a: str, b: str,
    outcomes: Callable[[Sequence[EpisodeResult], str, str], dict[Any, bool]],
) -> dict[str, Any]:
    """{"id" | "ood": paired bootstrap interval (percent) of A's mean outcome minus B's} over the layouts both
    rows ran, `outcomes(episodes, row, task)` giving {layout key: bool}; a split with no shared layout is absent."""
    from cover.eval.stats import bootstrap_interval

    out: dict[str, Any] = {}
    for split in ("id", "ood"):
        pairs = []
        for task in (t for t in cfg.tasks if task_split(t) == split):
            xa, xb = outcomes(episodes, a, task), outcomes(episodes, b, task)
            keys = sorted(xa.keys() & xb.keys())  # the layouts both rows ran
            if keys:
                pairs.append(([xa[k] for k in keys], [xb[k] for k in keys]))
        if pairs:
            iv = bootstrap_interval([p[0] for p in pairs], [p[1] for p in pairs],
                                    num_resamples=cfg.bootstrap_resamples, seed=cfg.bootstrap_seed)
            out[split] = iv.scaled(100.0).to_dict()
    return out


def _in_group(episodes: Sequence[EpisodeResult], row: str, task: str, members: Sequence[str]) -> dict[Any, bool]:
    """{(instruction, seed, episode): ending in `members`} of one cell; {} unless every episode has an ending."""
    cell = [e for e in episodes if e.row == row and e.task == task]
    if not cell or any(e.ending is None for e in cell):
        return {}
    return {(e.instruction, e.seed, e.episode): e.ending in members for e in cell}


def pair_runs(
    a: Sequence[EpisodeResult], a_row: str, b: Sequence[EpisodeResult], b_row: str,
    a_name: str = "A", b_name: str = "B", resamples: int = 10_000, seed: int = 0,
) -> dict[str, Any]:
    """Row `a_row` of one closed-loop run minus row `b_row` of another (e.g. two verifiers or two base policies
    evaluated apart), paired over the layouts both ran: the same (task, instruction, seed, episode) is the same
    layout and instruction in every run (`layout_seed`). {"comparisons": {"A - B": ...} as in `compare_rows`
    (success, and the wrong-object / fumbled shares where both carry endings), "shared": {task: paired
    episodes}, "unpaired": {a_name: n, b_name: n}}; an error when the runs share no layout."""
    ea = [dataclasses.replace(e, row=a_name) for e in a if e.row == a_row]
    eb = [dataclasses.replace(e, row=b_name) for e in b if e.row == b_row]
    for name, row, mine, run in ((a_name, a_row, ea, a), (b_name, b_row, eb, b)):
        if not mine:
            raise ValueError(f"run {name} has no episode of row {row!r}; its rows: {sorted({e.row for e in run})}")
    keys_a = {(e.task, e.instruction, e.seed, e.episode) for e in ea}
    keys_b = {(e.task, e.instruction, e.seed, e.episode) for e in eb}
    shared = keys_a & keys_b
    if not shared:
        raise ValueError("the two runs share no layout (task, instruction, seed, episode): pair runs made with the "
                         "same instructions, seeds and episode counts")
    ran = {k[0] for k in shared}  # the paper's task order first, as the table's own intervals draw them
    tasks = tuple(t for t in ID_TASKS + OOD_TASKS if t in ran) + tuple(
        t for t in dict.fromkeys(e.task for e in ea) if t in ran and t not in ID_TASKS + OOD_TASKS
    )
    cfg = ClosedLoopConfig(
        rows=(a_name, b_name), tasks=tasks, seeds=tuple(sorted({k[2] for k in shared})),
        comparisons=((a_name, b_name),), compare_to_base=False, bootstrap_resamples=resamples, bootstrap_seed=seed,
    )
    return {
        "comparisons": compare_rows(ea + eb, cfg),
        "shared": {t: sum(1 for k in shared if k[0] == t) for t in tasks},
        "unpaired": {a_name: len(keys_a - shared), b_name: len(keys_b - shared)},
    }


def decision_rates(episodes: Sequence[EpisodeResult]) -> dict[str, float]:
    """Chunk decisions per second of agent time, per row (single-threaded worker)."""
    out = {}
    for row in dict.fromkeys(e.row for e in episodes):
        n = sum(e.decisions for e in episodes if e.row == row)
        t = sum(e.decision_time_s for e in episodes if e.row == row)
        out[row] = n / t if t > 0 else float("nan")
    return out


PARTIAL_EPISODES = "episodes.partial.jsonl"  # the finished episodes of a run that failed part-way


def run_closed_loop(
    cfg: ClosedLoopConfig,
    agent_factory: AgentFactory,
    instructions: dict[str, list[str]],
    out_dir: str | Path,
    env_factory: EnvFactory | None = None,
    progress: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Run every cell, write results.json / episodes.jsonl / videos under out_dir, return the results dict.

    `instructions` maps task id -> the instructions to evaluate (each one is its own set of cells);
    `progress(n)` is called with the episodes finished after each unit.
    """
    out = Path(out_dir)
    video_dir = out / "videos" if cfg.videos_per_cell else None
    if video_dir is not None:
        video_dir.mkdir(parents=True, exist_ok=True)
    env_factory = env_factory or SimEnvFactory()
    units = _units(cfg, instructions)
    episodes: list[EpisodeResult] = []
    t0 = time.perf_counter()
    init_args = (agent_factory, env_factory, None if video_dir is None else str(video_dir), cfg.video_fps, instructions)
    try:
        if cfg.workers == 0:
            _init_worker(*init_args)
            for u in units:
                episodes += _run_unit(u, cfg.max_chunks, cfg.lockstep)
                if progress:
                    progress(u.episodes)
        else:
            ctx = mp.get_context("spawn")  # fresh interpreters: no forked torch / OpenGL state
            with ProcessPoolExecutor(cfg.workers, mp_context=ctx, initializer=_init_worker, initargs=init_args) as pool:
                futures = [pool.submit(_run_unit, u, cfg.max_chunks, cfg.lockstep) for u in units]
                try:
                    for fut in as_completed(futures):
                        res = fut.result()
                        episodes += res
                        if progress:
                            progress(len(res))
                except BaseException:
                    for f in futures:
                        f.cancel()
                    raise
    except BaseException:
        if episodes:  # keep the finished cells: a late failure must not throw away a long run's rollouts
            partial = out / PARTIAL_EPISODES
            write_text_atomic(partial, "".join(json.dumps(asdict(e)) + "\n" for e in episodes))
            log.error("closed loop failed after %d of %d episodes; the finished ones are in %s (not a result: "
                      "no results.json was written)", len(episodes), sum(u.episodes for u in units), partial)
        raise
    wall = time.perf_counter() - t0
    episodes.sort(key=lambda e: (cfg.rows.index(e.row), cfg.tasks.index(e.task), e.instruction, e.seed, e.episode))
    results = aggregate(episodes, cfg)
    rates = decision_rates(episodes)
    results["decisions_per_second"] = rates
    results["wall_time_s"] = wall
    results["episodes"] = len(episodes)
    write_json_atomic(out / "results.json", results)
    write_text_atomic(out / "episodes.jsonl", "".join(json.dumps(asdict(e)) + "\n" for e in episodes))
    write_json_atomic(out / "config.json", {"closed_loop": cfg, "instructions": instructions})
    (out / PARTIAL_EPISODES).unlink(missing_ok=True)  # an earlier failed run's leftovers are superseded
    log.info("closed loop: %d episodes in %.1f s", len(episodes), wall)
    return results


def load_episodes(path: str | Path) -> list[EpisodeResult]:
    """Read episodes.jsonl back (for score-over-time plots)."""
    lines = Path(path).read_text().splitlines()
    return [EpisodeResult(**json.loads(line)) for line in lines if line.strip()]


def plot_scores_over_time(episodes: Sequence[EpisodeResult], path: str | Path, row: str | None = None) -> bool:
    """Verifier score of the executed chunk vs chunk index, successful vs failed rollouts (appendix figure).

    Returns False (and writes nothing) when no episode carries scores.
    """
    eps = [e for e in episodes if e.scores and (row is None or e.row == row)]
    if not eps:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cover.eval.report import save_figure

    fig, ax = plt.subplots(figsize=(6, 4))
    for ok, color, label in ((True, "tab:green", "success"), (False, "tab:red", "failure")):
        group = [e.scores for e in eps if e.success == ok]
        for s in group:
            ax.plot(np.arange(len(s)), s, color=color, alpha=0.15, lw=0.8)
        if group:
            n = max(len(s) for s in group)
            mean = [np.mean([s[t] for s in group if len(s) > t]) for t in range(n)]
            ax.plot(np.arange(n), mean, color=color, lw=2.0, label=f"{label} (n={len(group)})")
    ax.set_xlabel("chunk decision")
    ax.set_ylabel("verifier score of executed chunk")
    ax.legend()
    ax.set_title(f"Verifier scores over rollouts{'' if row is None else f' ({row})'}")
    save_figure(fig, path)
    return True
