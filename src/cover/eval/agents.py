"""The paper's table rows as agents (appendix "Baselines"), built from the demo's checkpoints.

  base                  the base policy alone, prompted with the (red-team) instruction
  base+inst_aug         the policy trained with rephrase augmentation ("π0 (rephrase)"), alone
  base+random_rephrase  the base policy prompted with ONE generated rephrase, fixed per rollout, no verifier
  gaussian+verifier     RoboMonkey-style: Gaussian fitted to a few samples, draws verified
  base+cover            hierarchical verification over K rephrases × M samples (Alg. 2)
  base_rephrase+cover   the same on top of the instruction-augmented policy
  base+cover_memory     base+cover with k* by the rephrase scores summed over the episode (`select_accumulated`)
  base+cover_margin     base+cover that leaves the instruction only for a rephrase z = 1.645 standard errors
                        better (`select_margin`)
  base+cover_samples    K = 1: the verifier chooses among the instruction's own M samples
  base+cover_phrasing   Alg. 2's k* by S_k, then k*'s first sample as drawn: the verifier chooses the phrasing
                        only (`VerifyConfig.chunk_choice = "policy"`)
  base+template         the base policy prompted with the instruction's reading in its own training-template
                        wording (`TemplateRephrases`: "put tennis ball into yellow basket"), no verifier
  base+cover_template   Alg. 2 over [the instruction, the template wording of each distinct reading of it and of
                        base+cover's rephrases]: the verifier chooses among readings the policy reads well

Diagnostic rows (issue 9, "Diagnostics that bound the problem"; privileged, never deployable modes):
  oracle                among exactly the K×M candidates base+cover sees, the one nearest (RMSE) to the scripted
                        expert's chunk from the simulator state (`VerifyConfig(mode="oracle")`)
  rephrase_<k>          the base policy prompted with rephrase k of base+cover's set, fixed for the rollout
                        (k = 0 is the instruction itself); together they bound what choosing a rephrase can give

Rephrase sets: on the default red-team set, [the red-team instruction, then the paper's VLM rephrases] cut
at K, and the paper's random rephrase for the random-rephrase row; for any other instruction the offline
scene-grounded rephraser (the boot-time fallback).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

ROW_SPECS: dict[str, tuple[str, str]] = {  # row -> (policy name in the manifest, VerifyConfig mode)
    "base": ("base", "base"),
    "base+inst_aug": ("inst_aug", "base"),
    "base+random_rephrase": ("base", "random_rephrase"),
    "gaussian+verifier": ("base", "gaussian"),
    "base+cover": ("base", "cover"),
    "base_rephrase+cover": ("inst_aug", "cover"),
    "oracle": ("base", "oracle"),  # diagnostic
    "oracle_normalised": ("base", "oracle"),  # diagnostic: the same, distance in normalised action units
    "base+cover_memory": ("base", "cover"),  # k* by the rephrase scores summed over the episode so far
    "base+cover_margin": ("base", "cover"),  # leave the instruction only for a clearly better rephrase
    "base+cover_samples": ("base", "cover"),  # K = 1: the verifier chooses among the instruction's M samples
    "base+cover_consensus": ("base", "cover"),  # candidates scored against the mean context of the K phrasings
    "base+cover_nohist": ("base", "cover"),  # Alg. 2 with the verifier's action history masked
    "base+cover_commit": ("base", "cover"),  # k* chosen at the first decision and kept for the episode
    "base+cover_commit_nohist": ("base", "cover"),  # the same with the action history masked (a history-free head)
    "base+cover_samples_nohist": ("base", "cover"),  # K = 1 with the action history masked (a history-free head)
    "base+cover_commit_margin": ("base", "cover"),  # k* kept from the first decision, where it leaves the
    # user's instruction only for a clearly better rephrase
    "base+cover_boot": ("base", "cover"),  # verified at the first decision only; then the policy alone under k*
    "base+cover_boot_margin": ("base", "cover"),  # the same, k* by the margin rule
    "base+cover_boot_wide": ("base", "cover"),  # base+cover_boot with BOOT_SAMPLES per rephrase at that decision
    "base+cover_phrasing": ("base", "cover"),  # k* by S_k (Alg. 2), then k*'s first sample, unranked
    "base+template": ("base", "random_rephrase"),  # the instruction's reading in the policy's template wording
    "base+cover_template": ("base", "cover"),  # Alg. 2 over the template wordings of the readings
    "base+consistency": ("base", "consistency"),  # no verifier: the medoid of the phrasing whose samples agree most
}
MARGIN_Z = 1.645  # one-sided 95 % normal quantile; fixed in advance, not tuned on any evaluation set
BOOT_SAMPLES = 20  # M of base+cover_boot_wide's one verified decision (4 × the paper's M = 5); fixed in advance
ROW_OPTIONS: dict[str, dict[str, Any]] = {  # VerifyConfig fields
    "base+cover_memory": {"rephrase_memory": True},
    "base+cover_margin": {"rephrase_margin": MARGIN_Z},
    "base+cover_samples": {"num_rephrases": 1},
    "base+cover_consensus": {"score_text": "rephrases"},
    "base+cover_nohist": {"action_history": "none"},
    "base+cover_commit": {"rephrase_commit": True},
    "base+cover_commit_nohist": {"rephrase_commit": True, "action_history": "none"},
    "base+cover_samples_nohist": {"num_rephrases": 1, "action_history": "none"},
    "base+cover_commit_margin": {"rephrase_commit": True, "rephrase_margin": MARGIN_Z},
    "base+cover_boot": {"rephrase_boot": True},
    "base+cover_boot_margin": {"rephrase_boot": True, "rephrase_margin": MARGIN_Z},
    "base+cover_boot_wide": {"rephrase_boot": True, "boot_samples": BOOT_SAMPLES},
    "base+cover_phrasing": {"chunk_choice": "policy"},
    "base+template": {"num_rephrases": 2, "rephrase_index": 1},  # slot 1 of TemplateRephrases' set
    "oracle_normalised": {"oracle_distance": "normalised"},
}
REPHRASE_ROW = re.compile(r"rephrase_(\d+)")  # diagnostic rows rephrase_0 .. rephrase_{K-1}


def row_spec(row: str) -> tuple[str, str, int]:
    """(policy name, VerifyConfig mode, fixed rephrase index or -1) of a table or diagnostic row."""
    if row in ROW_SPECS:
        return (*ROW_SPECS[row], -1)
    match = REPHRASE_ROW.fullmatch(row)
    if match:
        return "base", "random_rephrase", int(match.group(1))
    raise ValueError(f"unknown row {row!r}; rows: {list(ROW_SPECS)} and rephrase_<k> (k < K)")


def load_redteam_instructions() -> dict[str, dict[str, Any]]:
    """{task: {"original", "red_team", "rephrases", "random_rephrase"}} from the packaged red-team set."""
    try:
        text = resources.files("cover").joinpath("resources/instructions/simpler_redteam.json").read_text()
    except FileNotFoundError as e:
        raise FileNotFoundError(
            "the packaged red-team instruction set cover/resources/instructions/simpler_redteam.json is missing; "
            "reinstall the package or pass --instructions FILE"
        ) from e
    table = json.loads(text)
    return table.get("tasks", table) if isinstance(table, dict) else table


def load_instruction_file(path: str | Path) -> dict[str, list[str]]:
    """A JSON object {task id: [instruction, ...]} (each instruction is evaluated)."""
    path = Path(path)
    try:
        table = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"instruction file {path} does not exist") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"instruction file {path} is not valid JSON ({e})") from e
    if not isinstance(table, dict) or not all(
        isinstance(v, list) and v and all(isinstance(s, str) and s.strip() for s in v) for v in table.values()
    ):
        raise ValueError(f"{path} must be a JSON object {{task id: [instruction, ...]}} of non-empty strings")
    return {str(k): list(v) for k, v in table.items()}


@dataclass(frozen=True)
class CoverAgents:
    """Picklable agent factory: loads the checkpoints inside each worker, once per (row, instruction, seed)."""

    policies: dict[str, str]  # policy name ("base", "inst_aug") -> checkpoint folder
    verifier: str  # verifier / ensemble checkpoint folder
    num_rephrases: int = 8  # K
    num_samples: int = 5  # M
    fixed_rephrases: dict[str, list[str]] = field(default_factory=dict)  # instruction -> VLM rephrases (paper)
    random_rephrase: dict[str, str] = field(default_factory=dict)  # instruction -> the paper's random rephrase
    flow_steps: int = 0  # Euler steps every policy samples with (fewer = faster, coarser); 0 = the checkpoint's
    bf16: bool = False  # every policy samples under bf16 autocast (`FlowPolicy.sampling_bf16`)

    def __post_init__(self) -> None:
        if self.flow_steps < 0:
            raise ValueError(f"flow_steps must be >= 0 (0 = the checkpoint's own), got {self.flow_steps}")

    def build(self, row: str, task: str, instruction: str, seed: int = 0) -> Any:
        from cover.inference.verified import VerifiedPolicy, VerifyConfig

        policy_name, mode, index = row_spec(row)
        if index >= self.num_rephrases:
            raise ValueError(f"row {row!r} needs rephrase {index}, but base+cover uses K = {self.num_rephrases}")
        policy = _load_policy(self.policies[policy_name], self.flow_steps, self.bf16)
        verifier = _load_verifier(self.verifier) if mode in ("cover", "gaussian") else None
        source, k = self._source(row, instruction)
        options = {"num_rephrases": k, "rephrase_index": index, **ROW_OPTIONS.get(row, {})}
        cfg = VerifyConfig(mode=mode, num_samples=self.num_samples, seed=seed, context_threads=1, **options)
        return VerifiedPolicy(policy, verifier, cfg, rephrase_source=source)

    def _source(self, row: str, instruction: str, offline: Any | None = None) -> tuple[Any | None, int]:
        """(rephrase source, K) of `row` for `instruction`; None: VerifiedPolicy boots the offline rephraser.
        `offline`: the offline source the template readings wrap (default: a new `OfflineRephrases`)."""
        from cover.rephrase.boot import FixedRephrases

        _, mode, index = row_spec(row)
        source = None
        k = self.num_rephrases
        # the diagnostic rows and the verifier-free choice use cover's rephrases
        same_set_as_cover = mode in ("cover", "oracle", "consistency") or index >= 0
        if mode == "random_rephrase" and index < 0 and instruction in self.random_rephrase:
            source, k = FixedRephrases({instruction: [self.random_rephrase[instruction]]}), 2
        elif same_set_as_cover and instruction in self.fixed_rephrases:
            source = FixedRephrases({instruction: self.fixed_rephrases[instruction]})
        if row in ("base+template", "base+cover_template"):
            from cover.rephrase.boot import OfflineRephrases, TemplateRephrases

            inner = None  # base+template: the instruction's own reading only
            if row == "base+cover_template":  # the readings of base+cover's own set too
                inner = source if source is not None else offline or OfflineRephrases()
            source = TemplateRephrases(inner=inner)
        return source, k

    def _generated_texts(self, instructions: list[str]) -> set[str]:
        """Every rephrase set the rows boot from these instructions (`VerifiedPolicy._boot` asks its source for K
        of them; none depends on the image or the episode), the instructions included."""
        from cover.rephrase.boot import OfflineRephrases

        offline = _OnceEach(OfflineRephrases())  # the rows share one offline set per (instruction, K)
        texts: set[str] = set()
        for ins in instructions:
            for row in ROW_SPECS:
                source, k = self._source(row, ins, offline)
                k = ROW_OPTIONS.get(row, {}).get("num_rephrases", k)
                if row_spec(row)[1] in ("base", "gaussian") or k <= 1:
                    continue  # boots no rephrases
                texts.update((source or offline).rephrase_set(ins, k))
        return texts

    def warm(self, instructions: list[str]) -> None:
        """Load the checkpoints and fill their text-feature caches with every instruction and rephrase the rows
        may use, in one fixed order: features then never depend on which cells a worker happened to run first
        (the frozen towers' output moves in the last bits with the batch it is computed in). First the
        instructions with their paper and random rephrases, then, in a second batch, what the offline rephraser
        and the template readings generate from them (so the first batch, and every row it serves, is the same
        whatever generated rephrases the run adds)."""
        texts = set(instructions)
        for ins in instructions:
            texts.update(self.fixed_rephrases.get(ins, []))
            if ins in self.random_rephrase:
                texts.add(self.random_rephrase[ins])
        batches = [sorted(texts), sorted(self._generated_texts(instructions) - texts)]
        for ordered in (b for b in batches if b):
            for path in self.policies.values():
                _load_policy(path).text.features(ordered)
            _load_verifier(self.verifier).cache_texts(ordered)


class _OnceEach:
    """A rephrase source whose set for each (instruction, k) is computed once (its sets ignore the image)."""

    def __init__(self, inner: Any) -> None:
        self.inner, self.sets = inner, {}

    def rephrase_set(self, instruction: str, k: int, image: Any = None) -> list[str]:
        if (instruction, k) not in self.sets:
            self.sets[instruction, k] = self.inner.rephrase_set(instruction, k, image)
        return self.sets[instruction, k]


# Per-process caches: a worker builds many agents over the same two policies and one verifier.
_POLICIES: dict[tuple[str, int], Any] = {}
_VERIFIERS: dict[str, Any] = {}


def _load_policy(path: str, flow_steps: int = 0, bf16: bool = False) -> Any:
    """The policy at `path`, loaded once per process; `flow_steps` > 0 replaces its sampling steps, `bf16`
    samples under bf16 autocast."""
    key = (path, flow_steps, bf16)
    if key not in _POLICIES:
        from cover.policies.flow import FlowPolicy

        policy = FlowPolicy.from_pretrained(path)
        if flow_steps:
            policy.config = policy.config.replace(num_steps=flow_steps)
        policy.sampling_bf16 = bf16
        _POLICIES[key] = policy
    return _POLICIES[key]


def _load_verifier(path: str) -> Any:
    if path not in _VERIFIERS:
        from cover.ensemble import load_verifier

        v = load_verifier(path)
        v.eval()
        _VERIFIERS[path] = v
    return _VERIFIERS[path]


def redteam_entry(task: str) -> dict[str, Any]:
    """A task's red-team entry. The packaged set is the paper's, written for SIMPLER's own tasks, so
    `simpler/carrot_on_plate` and the embedded `carrot_on_plate` share it; the SIMPLER OOD variants have theirs."""
    table = load_redteam_instructions()
    name = task.removeprefix("simpler/")
    if name in table:
        return table[name]
    if task.startswith("simpler/"):
        from cover.rephrase.bank import load_simpler_ood_instructions

        ood = load_simpler_ood_instructions()
        if name in ood:
            return ood[name]
        raise KeyError(f"no red-team entry for {task!r}; SIMPLER tasks covered: "
                       f"{sorted(f'simpler/{k}' for k in [*table, *ood])}")
    raise KeyError(f"the red-team set has no entry for task {task!r}; it covers {sorted(table)}")


def redteam_plan(tasks: list[str]) -> tuple[dict[str, list[str]], dict[str, list[str]], dict[str, str]]:
    """(task -> [red-team instruction], instruction -> paper rephrases, instruction -> paper random rephrase)."""
    entries = {t: redteam_entry(t) for t in tasks}
    instructions = {t: [e["red_team"]] for t, e in entries.items()}
    rephrases = {e["red_team"]: list(e["rephrases"]) for e in entries.values()}
    random = {e["red_team"]: e["random_rephrase"] for e in entries.values()}
    return instructions, rephrases, random
