"""Negatives that teach the verifier to rank one scene's candidates (beside the paper's in-batch ones, §3.2).

In-batch negatives come from other windows, almost always other scenes: the context alone tells them apart,
so the paper's loss never has to separate the right chunk from a plausible wrong one *in the same scene* —
which is exactly what test-time selection among K×M candidates asks (§3.3). Each training window therefore
gets a fixed bank of same-scene wrong chunks, each scored against the window's own context and history:

- counterfactual: the scripted expert's chunk from the same state toward another object or receiver of the
  scene (`WindowDataset.counterfactuals`, recorded by `cover data generate`);
- time-shifted: the chunk of the same episode `>= min_shift` steps earlier or later;
- policy: the base policy's own samples at the window's state, ordered by distance to the expert chunk so the
  closest ones that are not near-duplicates come first (preference data is built this way in RoboMonkey).

A slot within `duplicate_threshold` (RMS, normalised action units) of the true chunk is a correct action, not a
negative, and is masked out (`cover.loss.near_duplicates`), like a rephrase of the same window.

InfoNCE only asks that the true chunk beat every slot. At test time the true chunk is never a candidate: the
verifier must order the policy's own samples (§3.3), and nothing in the contrastive loss orders two wrong chunks.
With `rank_weight > 0` each row also gets a listwise ranking term over its slots and the true chunk
(`cover.loss.same_scene_ranking`), whose target prefers a slot the closer it is to the expert's chunk
(`rank_true=False`: among the slots alone, without the true chunk, which at the policy's own states would take
nearly all the target weight); the
policy slots are then the samples in the order they were drawn (a spread of distances, near-duplicates included
for ranking), and `sample_policy_chunks(rephrases=...)` can draw some of them under rephrases of the window's
instruction, the kind of candidates a rephrase the policy misreads produces.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cover.data.augment import instruction_sets
from cover.data.windows import ActionStats, WindowDataset
from cover.loss import chunk_distance

KINDS = ("counterfactual", "time_shift", "policy")


@dataclass(frozen=True)
class NegativesConfig:
    """How many same-scene negatives each training row adds to its InfoNCE denominator (0 = the paper's recipe)."""

    counterfactual: int = 0  # counterfactual expert chunks per row (at most the dataset's NC)
    time_shift: int = 0  # time-shifted chunks of the same episode per row
    min_shift: int = 2  # |Δt| of a time-shifted chunk, at least
    policy: int = 0  # base-policy samples per row (needs a policy-sample table)
    duplicate_threshold: float = 0.15  # RMS distance (normalised units) under which a slot is masked out
    seed: int = 0  # which shifts are drawn
    rank_weight: float = 0.0  # weight of the listwise same-scene ranking term (0 = InfoNCE only)
    rank_temperature: float = 0.2  # target weight of a slot ∝ exp(-distance / rank_temperature)
    rank_true: bool = True  # the true chunk is in the ranked list (False: the slots are ranked among themselves)
    # 1: a context negative per row — its own image under the template naming another graspable object of its
    # scene (`swapped_instructions`), in the a->f denominator, so the instruction and not the image decides
    instruction: int = 0
    # share of each batch's rows whose mirrored pair joins the batch (`MirrorPairs`): the row's image and
    # history, a counterfactual chunk as the positive, under an instruction naming that chunk's task
    mirror: float = 0.0

    def __post_init__(self) -> None:
        for name in ("counterfactual", "time_shift", "policy"):
            if getattr(self, name) < 0:
                raise ValueError(f"NegativesConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.mirror <= 1.0:
            raise ValueError(f"NegativesConfig.mirror is a share of each batch in [0, 1], got {self.mirror}")
        if self.instruction not in (0, 1):
            raise ValueError(f"NegativesConfig.instruction is 0 or 1 (one swapped-instruction context), got {self.instruction}")
        if self.min_shift < 1 or self.duplicate_threshold < 0:
            raise ValueError("NegativesConfig needs min_shift >= 1 and duplicate_threshold >= 0")
        if self.rank_weight < 0 or self.rank_temperature <= 0:
            raise ValueError(
                f"NegativesConfig needs rank_weight >= 0 and rank_temperature > 0, got {self.rank_weight} and "
                f"{self.rank_temperature}"
            )
        if self.rank_weight > 0 and self.total == 0:
            raise ValueError("NegativesConfig.rank_weight > 0 ranks same-scene slots; ask for some (e.g. policy=4)")

    @property
    def total(self) -> int:
        return self.counterfactual + self.time_shift + self.policy


@dataclass
class NegativeBank:
    """Per-window negative chunks: chunks (N, Q, T, A), chunk_mask (N, Q, T), valid (N, Q), kind (Q,) index into
    KINDS; distance (N, Q): RMS distance to the true chunk (normalised units); rankable (N, Q): a real chunk
    (near-duplicates included), for the ranking term."""

    chunks: np.ndarray
    chunk_mask: np.ndarray
    valid: np.ndarray
    kind: np.ndarray
    distance: np.ndarray
    rankable: np.ndarray

    def share(self) -> dict[str, float]:
        """Share of valid slots per kind (what actually enters the denominators)."""
        return {KINDS[k]: float(self.valid[:, self.kind == k].mean()) for k in np.unique(self.kind)}


def time_shift_rows(data: WindowDataset, count: int, min_shift: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows (N, count) into `data`, valid (N, count)): for each window, other windows of its episode >= min_shift apart."""
    rng = np.random.default_rng([seed, 7])
    n = len(data)
    rows = np.zeros((n, count), np.int64)
    valid = np.zeros((n, count), bool)
    by_episode: dict[int, np.ndarray] = {}
    for ep in np.unique(data.episode):
        by_episode[int(ep)] = np.flatnonzero(data.episode == ep)
    for i in range(n):
        same = by_episode[int(data.episode[i])]
        far = same[np.abs(data.timestep[same] - data.timestep[i]) >= min_shift]
        if len(far) == 0 or count == 0:
            continue
        pick = rng.choice(far, size=count, replace=len(far) < count)
        rows[i], valid[i] = pick, True
    return rows, valid


def build_negative_bank(
    data: WindowDataset,
    cfg: NegativesConfig,
    stats: ActionStats,
    policy_samples: np.ndarray | None = None,
) -> NegativeBank | None:
    """The negatives `cfg` asks for, for every window of `data`; None when it asks for none.

    policy_samples: (N, S, T, A) base-policy chunks at each window's observation (`sample_policy_chunks`).
    """
    if cfg.total == 0:
        return None
    n, t, a = data.chunks.shape
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray, int]] = []  # chunks, chunk_mask, valid, kind
    if cfg.counterfactual:
        if getattr(data, "counterfactuals", None) is None:
            raise ValueError(
                "counterfactual negatives need the dataset's counterfactual chunks (LeRobot feature "
                "action.counterfactual); regenerate the data with `cover data generate`, or set counterfactual=0"
            )
        nc = data.counterfactuals.shape[1]
        if cfg.counterfactual > nc:
            raise ValueError(f"counterfactual={cfg.counterfactual} but the dataset holds {nc} per frame")
        cf = data.counterfactuals[:, : cfg.counterfactual]
        parts.append((cf, np.ones(cf.shape[:3], bool), data.counterfactual_mask[:, : cfg.counterfactual].copy(), 0))
    if cfg.time_shift:
        rows, valid = time_shift_rows(data, cfg.time_shift, cfg.min_shift, cfg.seed)
        parts.append((data.chunks[rows], data.chunk_mask[rows], valid, 1))
    if cfg.policy:
        if policy_samples is None:
            raise ValueError("policy negatives need a policy-sample table (sample_policy_chunks), or set policy=0")
        if policy_samples.shape[0] != n or policy_samples.shape[2:] != (t, a) or policy_samples.shape[1] < cfg.policy:
            raise ValueError(
                f"policy_samples must be (N={n}, S>={cfg.policy}, T={t}, A={a}), got {policy_samples.shape}"
            )
        if cfg.rank_weight > 0:
            chosen = policy_samples[:, : cfg.policy]  # as drawn: a spread of distances to rank
        else:
            dist = _distance(policy_samples, data, stats)
            order = np.argsort(dist, axis=1)
            ranked = np.take_along_axis(policy_samples, order[:, :, None, None], axis=1)
            # the closest samples first: after the near-duplicates are masked, they are the hardest negatives
            dup = np.take_along_axis(dist, order, axis=1) < cfg.duplicate_threshold
            first = np.argsort(dup, axis=1, kind="stable")[:, : cfg.policy]  # non-duplicates first, by distance
            chosen = np.take_along_axis(ranked, first[:, :, None, None], axis=1)
        parts.append((chosen, np.ones(chosen.shape[:3], bool), np.ones(chosen.shape[:2], bool), 2))
    chunks = np.concatenate([p[0] for p in parts], axis=1).astype(np.float32)
    chunk_mask = np.concatenate([p[1] for p in parts], axis=1)
    valid = np.concatenate([p[2] for p in parts], axis=1)
    kind = np.concatenate([np.full(p[0].shape[1], p[3]) for p in parts])
    chunks = np.where(chunk_mask[..., None], chunks, 0.0).astype(np.float32)
    rankable = valid.copy()
    distance = _distance(chunks, data, stats)
    valid &= ~(distance < cfg.duplicate_threshold)  # near-duplicates (`cover.loss.near_duplicates`)
    return NegativeBank(chunks, chunk_mask, valid, kind, distance, rankable)


def _normalise(x: np.ndarray, stats: ActionStats) -> torch.Tensor:
    return torch.from_numpy((x - stats.mean) / stats.std).float()


def _distance(extras: np.ndarray, data: WindowDataset, stats: ActionStats) -> np.ndarray:
    """(N, S) float32 RMS distance of each extra chunk from its window's true chunk over the true chunk's real
    steps, in normalised units (`cover.loss.chunk_distance`)."""
    return chunk_distance(
        _normalise(data.chunks, stats), _normalise(extras, stats), torch.from_numpy(data.chunk_mask)
    ).numpy()


@torch.no_grad()
def sample_policy_chunks(
    policy: object,
    data: WindowDataset,
    samples: int,
    seed: int = 0,
    batch_windows: int = 64,
    progress: Callable[[int], None] | None = None,
    rephrases: Mapping[str, Sequence[str]] | None = None,
    rephrased: int = 0,
) -> np.ndarray:
    """(N, samples, T, A) chunks of a `ChunkPolicy` at every window's frame and state, with seeded noise; the
    chunks are cut or zero-padded to the windows' T.

    Samples are drawn under the window's template, except `rephrased` of them (positions 1, 3, 5, ... first,
    then 0, 2, ...), drawn under a random rephrase of the template from `rephrases` ({template: [rephrase, ...]},
    the training bank): the order of the samples interleaves both kinds."""
    n, t, a = data.chunks.shape
    if not 0 <= rephrased <= samples:
        raise ValueError(f"rephrased must be in [0, samples={samples}], got {rephrased}")
    if rephrased and not rephrases:
        raise ValueError("rephrased > 0 draws samples under rephrases: pass the training bank as rephrases=")
    out = np.zeros((n, samples, t, a), np.float32)
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng([seed, 11])
    horizon = int(getattr(policy, "chunk_size", t))
    under_rephrase = np.zeros(samples, bool)
    under_rephrase[[*range(1, samples, 2), *range(0, samples, 2)][:rephrased]] = True  # odd positions first

    def text(i: int, s: int) -> str:
        template = data.instruction(i)
        pool = list(rephrases.get(template, ())) if (rephrases and under_rephrase[s]) else []
        return pool[int(rng.integers(len(pool)))] if pool else template

    for start in range(0, n, batch_windows):
        rows = np.arange(start, min(n, start + batch_windows))
        rep = np.repeat(rows, samples)
        images = torch.from_numpy(np.ascontiguousarray(data.images[rep]))
        states = torch.from_numpy(np.ascontiguousarray(data.states[rep])).float()
        noise = torch.randn(len(rep), horizon, a, generator=gen)
        texts = [text(int(i), s) for i in rows for s in range(samples)]
        chunks = policy.sample_chunks(images, states, texts, noise=noise)  # type: ignore[attr-defined]
        chunks = torch.as_tensor(chunks).float().cpu().numpy()[:, :t]
        out[rows, :, : chunks.shape[1]] = chunks.reshape(len(rows), samples, -1, a)
        if progress is not None:
            progress(len(rows))
    return out


def swapped_instructions(data: WindowDataset, seed: int = 0) -> list[str | None]:
    """Per window, the training template naming another graspable object of its scene with the same receiver
    ("put carrot on plate" in a scene that also holds the zucchini -> "put zucchini on plate"): a seeded choice
    among the scene's graspable objects other than the template's target (from the privileged scene label,
    `WindowDataset.objects`). None where the template names no known pair or the scene holds no other graspable
    object. `NegativesConfig.instruction`'s context negatives: the same image, another object named."""
    if data.objects is None:
        raise ValueError("swapped instructions read which objects each scene holds from the scene labels; this "
                         "dataset has none: generate it with `cover data generate --scene-labels`")
    from cover.rephrase.bank import SceneRephraser
    from cover.sim.objects import OBJECTS

    names, instruction_for = _catalogue(data)
    if names[0] not in OBJECTS:
        raise ValueError("swapped instructions parse the embedded suite's templates; this dataset's scene labels use "
                         "SIMPLER's catalogue: use counterfactual or mirrored negatives there")
    graspable = np.array([OBJECTS[n].kind == "object" for n in names])
    rephraser = SceneRephraser()
    pairs: dict[int, tuple[str, str] | None] = {}
    for t, text in enumerate(data.tasks):
        try:
            pairs[t] = rephraser.parse(text)
        except ValueError:
            pairs[t] = None
    rng = np.random.default_rng(seed)
    out: list[str | None] = []
    present = (data.objects[:, : len(names), 0] > 0.5) & graspable
    for i, t in enumerate(data.task_index):
        pair = pairs[int(t)]
        others = [] if pair is None else [names[j] for j in np.flatnonzero(present[i]) if names[j] not in pair]
        out.append(None if not others else instruction_for(others[int(rng.integers(len(others)))], pair[1]))
    return out



def _catalogue(data: WindowDataset) -> tuple[list[str], Callable[[str, str], str]]:
    """(the object catalogue's names, the rows of `data`'s scene labels; its template instruction of a (target,
    receiver) pair). The embedded suite's catalogue (`cover.sim.objects.OBJECTS`) or SIMPLER's
    (`cover.sim.simpler.tasks.MODELS`), told apart by the number of rows (catalogue + the gripper); an error when
    neither matches."""
    from cover.sim.objects import OBJECTS
    from cover.sim.simpler import tasks as simpler_tasks
    from cover.sim.tasks import instruction_for

    rows = None if data.objects is None else data.objects.shape[1]
    if rows == len(simpler_tasks.MODELS) + 1:
        return list(simpler_tasks.MODELS), simpler_tasks.instruction_for
    if rows is not None and rows != len(OBJECTS) + 1:
        raise ValueError(f"scene labels have {rows} rows, the embedded catalogue {len(OBJECTS)} objects + the gripper "
                         f"and SIMPLER's {len(simpler_tasks.MODELS)} + the gripper: the dataset was made with another "
                         "object catalogue")
    return list(OBJECTS), instruction_for


def counterfactual_instructions(data: WindowDataset) -> list[list[str | None]]:
    """Per window and counterfactual c, the template instruction of the task c's chunk is for ("put zucchini on
    plate" for the expert's chunk toward the zucchini), from `WindowDataset.counterfactual_objects`; None where c
    does not exist or does not cover the window's chunk (`counterfactual_mask`)."""
    if data.counterfactuals is None or data.counterfactual_mask is None:
        raise ValueError("counterfactual instructions need counterfactual chunks (scene labels); generate the data "
                         "with `cover data generate --scene-labels`")
    if data.counterfactual_objects is None:
        raise ValueError("this dataset's counterfactual chunks do not say which task they are for (LeRobot feature "
                         "action.counterfactual_objects, recorded since that feature was added): regenerate it "
                         "with `cover data generate` (the same --seed gives the same episodes)")
    names, instruction_for = _catalogue(data)
    memo: dict[tuple[int, int], str] = {}
    out: list[list[str | None]] = []
    for w in range(len(data)):
        row: list[str | None] = []
        for c, (t, r) in enumerate(data.counterfactual_objects[w].tolist()):
            if t < 0 or r < 0 or not data.counterfactual_mask[w, c]:
                row.append(None)
                continue
            if (t, r) not in memo:
                memo[(t, r)] = instruction_for(names[t], names[r])
            row.append(memo[(t, r)])
        out.append(row)
    return out


@dataclass
class MirrorPairs:
    """Mirrored training pairs (`NegativesConfig.mirror`): window w's image and executed history, its
    counterfactual chunk c as the positive, under an instruction of I(l_c), the template naming c's task (and its
    rephrases from the training bank).

    CoVer picks among candidates by their score under the user's instruction (paper §3.3, Alg. 2), so it can only
    steer toward the named object if that score depends on the object named. A window and its mirror share the
    image and the history and differ in instruction and chunk; in one batch each is the other's hardest
    negative, in both InfoNCE directions, and only the words can tell them apart. Ids: a mirror is
    `(w · NC + c) · width + r`, r indexing I(l_c); the trainer offsets them past the rephrase pairs."""

    template: np.ndarray  # (N, NC) int64 into `sets`, -1 where window w has no mirror c
    sets: list[list[str]]  # per mirrored template: the template, then its bank rephrases
    width: int  # the longest set: ids leave room for it

    @classmethod
    def of(
        cls,
        data: WindowDataset,
        bank: Mapping[str, Sequence[str]] | None,
        max_rephrases: int | None = None,
        stats: ActionStats | None = None,
        duplicate_threshold: float = 0.0,
    ) -> MirrorPairs:
        """The mirrors of `data`; with `stats`, a counterfactual within `duplicate_threshold` (RMS, normalised
        units) of the window's own chunk has none (both tasks do the same thing there, e.g. the approach to a
        target shared by two receivers: neither chunk is wrong, so neither may be the other's negative)."""
        named = counterfactual_instructions(data)
        if stats is not None and duplicate_threshold > 0:
            assert data.counterfactuals is not None
            near = _distance(data.counterfactuals, data, stats) < duplicate_threshold  # (N, NC)
            named = [[None if near[w, c] else t for c, t in enumerate(row)] for w, row in enumerate(named)]
        templates = sorted({t for row in named for t in row if t is not None})
        if not templates:
            raise ValueError("no window has a counterfactual chunk with a recorded task: nothing to mirror")
        index = {t: i for i, t in enumerate(templates)}
        known = {k: list(v) for k, v in (bank or {}).items() if k in index}
        sets = instruction_sets(templates, known or None, max_rephrases)
        template = np.array([[-1 if t is None else index[t] for t in row] for row in named], np.int64)
        return cls(template.reshape(len(data), -1), sets, max(len(s) for s in sets))

    @property
    def slots(self) -> int:
        return int(self.template.shape[1])

    def texts(self) -> list[str]:
        return list(dict.fromkeys(t for s in self.sets for t in s))

    def valid(self) -> np.ndarray:
        return self.template >= 0

    def draw(self, windows: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
        """`count` mirror ids of the given windows (each batch row's window), chosen among the rows that have a
        mirror (with repetition only when fewer rows have one), c and the phrasing drawn uniformly; from any window
        of the data when no row has one. (count,) int64."""
        if count <= 0:
            return np.zeros(0, np.int64)
        has = self.valid()[windows].any(1)
        pool = windows[has] if has.any() else np.flatnonzero(self.valid().any(1))
        chosen = rng.choice(pool, size=count, replace=len(pool) < count)
        ids = np.empty(count, np.int64)
        for i, w in enumerate(chosen):
            slots = np.flatnonzero(self.template[w] >= 0)
            c = int(slots[int(rng.integers(len(slots)))])
            r = int(rng.integers(len(self.sets[int(self.template[w, c])])))
            ids[i] = (int(w) * self.slots + c) * self.width + r
        return ids

    def decode(self, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
        """Mirror ids -> (windows, counterfactual slots, instruction texts)."""
        ids = np.asarray(ids, np.int64)
        r, wc = ids % self.width, ids // self.width
        w, c = wc // self.slots, wc % self.slots
        tmpl = self.template[w, c]
        if (tmpl < 0).any():
            raise ValueError("a mirror id names a counterfactual that does not exist")
        return w, c, [self.sets[int(t)][int(k)] for t, k in zip(tmpl, r)]
