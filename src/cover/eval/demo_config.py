"""`DemoConfig`: everything `cover demo` runs, with the named presets smoke / quick / full."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from cover.eval import closed_loop as cl
from cover.eval import offline as off
from cover.eval import scaling as sc
from cover.eval import sweeps as sw
from cover.eval.manifest import DEFAULT_OUT
from cover.eval.visited import VisitedConfig
from cover.sim.simpler import tasks as simpler_tasks
from cover.training.negatives import NegativesConfig

# Verifier recipes (the ablation in docs/results.md). RANKING / RANKED: same-scene negatives beside the in-batch
# ones (the quick preset's). PAPER_NEGATIVES (none) is the paper-faithful recipe, kept as an ablation row.
RANKING_NEGATIVES = NegativesConfig(counterfactual=2, time_shift=2, policy=4)
# + a listwise ranking term over each row's slots (target: closeness to the expert chunk), 8 policy samples as drawn
RANKED_NEGATIVES = NegativesConfig(counterfactual=2, time_shift=2, policy=8, rank_weight=1.0)
PAPER_NEGATIVES = NegativesConfig()
# The full demo's recipe (docs/results.md, "Mirrored pairs"): in-batch negatives at batch 1,024 on 3,000 episodes,
# a quarter of each batch's rows joined by their mirrored pair (the same image and history, a counterfactual chunk
# under the instruction naming its task), so the words alone must tell the two chunks apart.
MIRRORED_NEGATIVES = NegativesConfig(mirror=0.25)


@dataclass(frozen=True)
class DemoConfig:
    """Everything the demo runs; presets QUICK and FULL below."""

    preset: str = "quick"  # name recorded in the manifest
    out: str = str(DEFAULT_OUT)  # artifacts folder (fixed, so `cover eval` finds the last demo's checkpoints)
    # "sim" (the embedded MuJoCo suite's expert demos, LeRobot v3), "simpler" (SIMPLER's WidowX scenes through
    # ManiSkill 3, `cover.sim.simpler`) or "synthetic" (cover.data.synthetic)
    data_source: str = "sim"
    simpler_assets: str = ""  # data_source "simpler": ManiSkill asset root (`cover sim simpler-assets`); "" = $MS_ASSET_DIR
    # data_source "simpler": record the scene labels (every object's position, two counterfactual expert chunks per
    # frame, imagined in a shadow env) that the image tower and the counterfactual / mirrored negatives need
    simpler_scene_labels: bool = False
    expert_noise: float = 0.0  # std (m) of the scripted expert's Δxyz noise in the training demos (SIMPLER's diversity)
    episodes: int = 48  # expert demonstrations of the training mix (sim)
    perturbation: float = 0.02  # DART noise (m) on the training demos' executed Δxyz (cover.data.generate)
    # per approach step, the probability of an executed premature close in the training demos (the expert's
    # reopening is recorded; cover.data.generate `grip_perturbation`); 0 = none
    grip_perturbation: float = 0.0
    heldout_episodes: int = 14  # expert demonstrations of the 7 evaluation tasks, unseen layouts (sim)
    # more expert demonstrations of the training mix for the verifier only (sim; seed + 20,000, the training
    # demos' perturbation); their windows of a template the policy data lacks are dropped (the bank has no
    # rephrases for it). The policies train on `episodes` alone. 0 = the verifier trains on the policy data
    verifier_extra_episodes: int = 0
    # hard pairs for the words (sim): the share of the verifier's extra scenes given a distractor of the target's
    # category where one exists (`cover data generate --confusers`; the policy data is left as it is), and the rule
    # for counterfactual c = 0 in the training-mix datasets ("category": toward such a distractor when the scene
    # holds one; the held-out demos keep "random", so the offline metrics score the same chunks)
    verifier_extra_confusers: float = 0.0
    counterfactual_pick: str = "random"
    testtime_rephrases: int = 40  # offline rephrases per held-out template for the scaling analysis
    bank_size: int = 16  # training rephrases per template (the paper's 16x)
    heldout_phrasings: int = 8  # extra rephrases per template kept out of training, for held-out evaluation
    synthetic_preset: str = "small"  # cover.data.synthetic preset when data_source = "synthetic"
    heldout_fraction: float = 0.2  # share of episodes (unseen layouts) held out from all training
    policy_preset: str = "tiny"  # cover.policies.training.TRAIN_PRESETS key
    policy_steps: int = 0  # optimizer steps per policy (fixed, never a time budget); 0 = the preset's
    policy_workers: int = 2  # policies trained at once, one process each (1 = one after the other in this process)
    # DAgger for both policies (Ross et al., 2011; stage policies): per round, a base policy trained on the data so
    # far (the driver) executes a `policy_dagger_share` of the chunks of `policy_dagger_episodes` training-mix
    # episodes and the scripted expert labels every frame with its own chunk from that state (`cover data generate
    # --driver`; seed + 30,000 + round, the demos' perturbation). Base and inst. aug. then train on the expert
    # demos plus every round's windows. 0 = expert demos only (sim only)
    policy_dagger_rounds: int = 0
    policy_dagger_episodes: int = 0  # episodes per DAgger round; 0 = `episodes`
    policy_dagger_share: float = 0.5  # share of a DAgger episode's chunks the driver executes
    # the verifier also trains and validates on the DAgger windows (the policy's states, the expert's chunk from
    # each; of the expert demos' templates): needs policy_dagger_rounds > 0
    verifier_dagger: bool = False
    verifier_preset: str = "quick"  # cover.training.config.TrainConfig preset
    verifier_steps: int = 80  # optimizer steps per ensemble member
    verifier_batch_size: int = 64  # (window, rephrase) pairs per step = in-batch negatives + 1
    ensemble: int = 2  # verifier ensemble members (paper deploys 3)
    ensemble_combine: str = "scores"  # "embeddings" (the paper's averaged embeddings) or "scores" (mean cosine)
    verifier_image_size: int = 0  # frame size the verifier's image tower reads; 0 = the verifier preset's
    verifier_threads: int = 0  # torch threads while the verifier trains (the only job then); 0 = torch_threads
    tower_preset: str = "quick"  # cover.backbones.tower.PRESETS key; "" = the random conv net (paper-faithful row)
    tower_steps: int = 0  # tower pretraining steps; 0 = the preset's
    negatives: NegativesConfig = RANKED_NEGATIVES  # same-scene negatives (and the ranking term) per training row
    policy_negative_samples: int = 8  # base-policy samples drawn per training window for the policy negatives
    policy_negative_rephrased: int = 0  # of those, drawn under a bank rephrase of the window's template
    verifier_history_dropout: float = 0.0  # TrainConfig.history_dropout: share of pairs trained without h_t
    verifier_grounding: float = 0.0  # TrainConfig.grounding: weight of the loss that puts the words' attention on the objects they name
    verifier_proprio: bool = False  # the verifier's context also reads the proprio state (VerifierConfig.state_dim)
    verifier_split: str = "template"  # verifier validation: "template" (held-out templates) or "episode"
    # training windows at the base policy's own states on the training mix, added to the expert windows
    # (`cover.training.visited`, stage verifier); None = expert windows only
    verifier_visited: VisitedConfig | None = None
    offline: off.OfflineConfig = off.QUICK  # offline metric sizes
    # the verifier at the base policy's own closed-loop states (`cover.eval.visited`, stage offline); None = skip
    visited: VisitedConfig | None = VisitedConfig(episodes=1, max_chunks=6)
    scaling: sc.ScalingConfig = sc.QUICK  # scaling-analysis sizes
    closed_loop: cl.ClosedLoopConfig = cl.QUICK  # closed-loop table sizes
    sweeps: sw.SweepConfig | None = None  # verifier scaling sweeps (None: skipped)
    seed: int = 0  # data, training and evaluation seed
    resume: bool = False  # skip stages the manifest in `out` records as finished
    from_stage: str = ""  # with resume: rerun this stage and every later one ("" = only unfinished ones)
    until_stage: str = ""  # stop after this stage (its later ones, the report included, do not run); "" = run all
    # torch intra-op threads of this process and of each policy-training process. Fixed (not chosen by load),
    # because results are bit-identical only for the same thread count; one per process also keeps a shared
    # CPU from stalling (OpenMP workers spin). 0 = all cores if the machine is idle, else 1
    torch_threads: int = 1

    def __post_init__(self) -> None:
        if self.data_source not in ("sim", "simpler", "synthetic"):
            raise ValueError(f"data_source must be 'sim', 'simpler' or 'synthetic', got {self.data_source!r}")
        if self.data_source == "simpler":
            # without simpler_scene_labels SIMPLER frames carry no scene labels: no object targets for the tower, no
            # counterfactual chunks; the visited-state measurement needs the embedded expert's resume either way
            unlabelled = not self.simpler_scene_labels
            problems = [
                name for name, bad in (
                    ("tower_preset must be '' (the tower's object labels; or set simpler_scene_labels)",
                     bool(self.tower_preset) and unlabelled),
                    ("negatives.counterfactual must be 0 (or set simpler_scene_labels)",
                     self.negatives.counterfactual > 0 and unlabelled),
                    ("negatives.mirror must be 0 (or set simpler_scene_labels)", self.negatives.mirror > 0 and unlabelled),
                    ("visited must be None", self.visited is not None),
                    ("verifier_visited must be None", self.verifier_visited is not None),
                    ("perturbation must be 0 (use expert_noise)", self.perturbation > 0),
                    ("grip_perturbation must be 0", self.grip_perturbation > 0),
                    ("closed_loop.tasks must be simpler/... tasks",
                     any(not t.startswith("simpler/") for t in self.closed_loop.tasks)),
                ) if bad
            ]
            if problems:
                raise ValueError("data_source 'simpler' cannot run this config: " + "; ".join(problems))
        from cover.data.generate import check_counterfactual_pick

        check_counterfactual_pick(self.counterfactual_pick)
        if self.verifier_grounding < 0:
            raise ValueError(f"verifier_grounding must be >= 0, got {self.verifier_grounding}")
        if self.verifier_grounding and self.verifier_visited is not None:
            raise ValueError("verifier_grounding reads the scene labels, which the visited windows "
                             "(verifier_visited) do not record: set verifier_visited to None or verifier_grounding to 0")
        if self.verifier_grounding and not (self.data_source == "sim" or self.simpler_scene_labels):
            raise ValueError("verifier_grounding needs scene labels: data_source 'sim', or 'simpler' with "
                             f"simpler_scene_labels; got data_source {self.data_source!r}")
        if not 0.0 <= self.verifier_extra_confusers <= 1.0:
            raise ValueError(f"verifier_extra_confusers must be in [0, 1], got {self.verifier_extra_confusers}")
        if self.data_source != "sim" and (self.verifier_extra_confusers or self.counterfactual_pick != "random"):
            raise ValueError("verifier_extra_confusers / counterfactual_pick need data_source 'sim' (the embedded "
                             "suite's training mix); leave them at 0 / 'random'")
        if self.verifier_extra_episodes and self.data_source != "sim":
            raise ValueError(f"verifier_extra_episodes needs data_source 'sim' (the embedded suite's expert), got "
                             f"{self.data_source!r}; set it to 0")
        if self.policy_dagger_rounds and self.data_source != "sim":
            raise ValueError(f"policy_dagger_rounds needs data_source 'sim' (the embedded suite's expert labels a "
                             f"driven episode), got {self.data_source!r}; set it to 0")
        if self.policy_dagger_rounds < 0 or self.policy_dagger_episodes < 0:
            raise ValueError(f"policy_dagger_rounds and policy_dagger_episodes must be >= 0, got "
                             f"{self.policy_dagger_rounds} and {self.policy_dagger_episodes}")
        if self.verifier_dagger and not self.policy_dagger_rounds:
            raise ValueError("verifier_dagger trains the verifier on the DAgger rounds' windows: set "
                             "policy_dagger_rounds > 0 or verifier_dagger False")
        if not 0.0 < self.policy_dagger_share <= 1.0:
            raise ValueError(f"policy_dagger_share must be in (0, 1], got {self.policy_dagger_share}")
        if self.negatives.mirror and self.verifier_visited is not None:
            raise ValueError("negatives.mirror needs the task of every counterfactual chunk, which windows at the base "
                             "policy's own states do not record: set verifier_visited to None or mirror to 0")
        if not 0.0 < self.heldout_fraction < 1.0:
            raise ValueError(f"heldout_fraction must be in (0, 1), got {self.heldout_fraction}")
        if self.ensemble < 1:
            raise ValueError(f"ensemble must be >= 1, got {self.ensemble}")
        if self.ensemble_combine not in ("embeddings", "scores"):
            raise ValueError(f"ensemble_combine must be 'embeddings' or 'scores', got {self.ensemble_combine!r}")
        if self.verifier_split not in ("template", "episode"):
            raise ValueError(f"verifier_split must be 'template' or 'episode', got {self.verifier_split!r}")
        if self.verifier_visited is not None and (
            self.verifier_visited.num_rephrases * self.verifier_visited.num_samples < self.policy_negative_samples
        ):
            raise ValueError(
                f"verifier_visited records K·M = {self.verifier_visited.num_rephrases * self.verifier_visited.num_samples}"
                f" candidates per decision; the policy negatives take policy_negative_samples = "
                f"{self.policy_negative_samples} of them"
            )
        if self.negatives.policy > self.policy_negative_samples:
            raise ValueError(
                f"negatives.policy={self.negatives.policy} slots need policy_negative_samples >= that, got "
                f"{self.policy_negative_samples}"
            )


# `cover demo --visited-rollouts N` on a preset whose verifier uses mirrored pairs (which visited windows cannot
# carry): the recipe the visited-state training was measured with (docs/results.md, "Ranking the policy's own
# candidates at its own states"): same-scene negatives and the ranking term, two members at batch 128 on the
# policy's own episodes, the visited candidates ranked among themselves (rank_true False)
VISITED_RECIPE = dict(
    negatives=dataclasses.replace(RANKED_NEGATIVES, rank_true=False),
    verifier_batch_size=128,
    ensemble=2,
    verifier_extra_episodes=0,
    verifier_grounding=0.0,  # the visited windows carry no scene labels
)

# The words' attention on the objects they name (`TrainConfig.grounding`): without it the verifier followed the
# instruction at chance for the OOD tasks' pairs (the Red Bull vs the Coke can) even on training-mix scenes; with
# it base + CoVer − base was +26.7 / +32.2 (seed 0) and +30.0 / +13.3 (seed 1) ID / OOD on the full preset, both
# significant on both draws (docs/results.md, "Grounding the words")
GROUNDING = 1.0
QUICK = DemoConfig(verifier_grounding=GROUNDING)
FULL = DemoConfig(
    preset="full",
    verifier_grounding=GROUNDING,
    episodes=360,
    tower_preset="demo",
    verifier_image_size=128,  # the pretrained tower's 8 x 8 patches (64 px gives 4 x 4: 0.24 vs 0.11 localisation error)
    heldout_episodes=42,
    policy_preset="default",
    policy_steps=1800,  # what 300 s of training reached on a 2-core machine (1,829 and 1,833 steps)
    verifier_extra_episodes=2640,  # 3,000 training-mix episodes for the verifier (the scale recipe)
    verifier_preset="demo",  # small head: the tiny one memorises the simulator data (benchmarks/verifier_accuracy.py)
    verifier_steps=600,
    verifier_batch_size=1024,
    negatives=MIRRORED_NEGATIVES,
    ensemble=1,  # one member at batch 1,024 takes about 11 min here; a second would put the demo past 45 min
    verifier_threads=2,
    # one DAgger round (360 driven episodes): base 40.0 / 23.3 against 21.7 / 16.7 from expert demos alone, +18.3
    # [+10.8, +25.8] ID on the same layouts (docs/results.md, "The demo with DAgger"); a second round added nothing
    policy_dagger_rounds=1,
    verifier_dagger=True,  # the verifier ranks that policy's candidates: it trains on the states it reaches too
    offline=off.FULL,
    visited=VisitedConfig(episodes=10),
    scaling=sc.FULL,
    # the paper's six rows and CoVer with rephrase memory (k* by the scores summed over the episode so far), which
    # an earlier run found +15.6 [+6.7, +24.4] OOD over Alg. 2's per-chunk choice (docs/results.md, "Rephrase
    # memory"); its pairs against base + CoVer, base + inst. aug. and base are reported beside the paper's
    closed_loop=dataclasses.replace(
        cl.FULL,
        rows=cl.FULL.rows + ("base+cover_memory",),
        comparisons=cl.FULL.comparisons + (("base+cover_memory", "base+cover"), ("base+cover_memory", "base+inst_aug")),
    ),
)
# CI smoke test: every stage and every table row / task, with the smallest sizes that still mean something.
SMOKE = dataclasses.replace(
    QUICK,
    preset="smoke",
    episodes=10,
    verifier_extra_episodes=40,  # the mix has 186 templates: about 2 of these share one with the 10 above
    policy_dagger_rounds=2,  # two rounds: the second driver trains on the first round's windows too
    policy_dagger_episodes=3,
    verifier_dagger=True,
    verifier_grounding=0.0,  # its verifier trains on visited windows, which carry no scene labels
    tower_preset="debug",
    heldout_episodes=7,
    bank_size=4,
    heldout_phrasings=2,
    testtime_rephrases=8,
    policy_steps=8,
    verifier_steps=6,
    verifier_batch_size=16,
    offline=dataclasses.replace(off.QUICK, max_queries=96, max_policy_queries=8, pool_size=16),
    visited=VisitedConfig(episodes=1, num_rephrases=2, num_samples=2, max_chunks=2),
    verifier_visited=VisitedConfig(episodes=2, num_rephrases=4, num_samples=2, max_chunks=2),
    scaling=dataclasses.replace(sc.QUICK, num_tuples=8, ks=(1, 2, 4)),
    closed_loop=dataclasses.replace(cl.QUICK, episodes=1, seeds=(0, 1), max_chunks=2, videos_per_cell=1),
)
# The paper's benchmark itself: SIMPLER's four WidowX tasks and cover's three OOD variants (ManiSkill 3 on the
# CPU), the full preset's budgets. SIMPLER's data has no scene labels, so the verifier reads the random conv net
# and its same-scene negatives are time-shifted chunks and policy samples only.
SIMPLER_TASK_IDS = simpler_tasks.ID_TASK_IDS + simpler_tasks.OOD_TASK_IDS
SIMPLER = dataclasses.replace(
    FULL,
    preset="simpler",
    data_source="simpler",
    perturbation=0.0,
    expert_noise=0.005,
    tower_preset="",
    verifier_image_size=0,
    verifier_extra_episodes=0,  # (sim only) SIMPLER's verifier trains on the policy's demos
    policy_dagger_rounds=0,  # (sim only) the embedded expert labels driven episodes
    verifier_dagger=False,
    verifier_batch_size=128,
    ensemble=2,
    negatives=NegativesConfig(time_shift=2, policy=8, rank_weight=1.0),
    verifier_grounding=0.0,  # needs scene labels (`--simpler-scene-labels` records them; not measured there yet)
    visited=None,
    closed_loop=dataclasses.replace(cl.FULL, tasks=SIMPLER_TASK_IDS),
)
# CI: the SIMPLER path end to end at the smoke preset's sizes (two tasks, one rollout per cell)
SIMPLER_SMOKE = dataclasses.replace(
    SMOKE,
    preset="simpler_smoke",
    data_source="simpler",
    perturbation=0.0,
    episodes=24,  # 3 training scenes of 8 episodes: 3 templates, so whole templates can be held out
    verifier_extra_episodes=0,
    policy_dagger_rounds=0,  # (sim only) the embedded expert labels driven episodes
    verifier_dagger=False,
    heldout_episodes=2,
    expert_noise=0.005,
    # the scene-label path on SIMPLER end to end: the tower on SIMPLER's catalogue, counterfactual and mirrored pairs
    simpler_scene_labels=True,
    tower_preset="debug",
    negatives=NegativesConfig(counterfactual=2, time_shift=2, policy=4, rank_weight=1.0, mirror=0.25),
    verifier_grounding=0.0,  # as SIMPLER's
    visited=None,
    verifier_visited=None,
    closed_loop=dataclasses.replace(SMOKE.closed_loop, tasks=("simpler/carrot_on_plate", "simpler/eggplant_on_plate"),
                                    seeds=(0,)),
)
PRESETS = {"quick": QUICK, "full": FULL, "smoke": SMOKE, "simpler": SIMPLER, "simpler_smoke": SIMPLER_SMOKE}
