"""Synthetic verifier windows whose correct action follows from image + instruction (for tests and the demo).

Each episode draws a few coloured shapes at random positions and a gripper marker that starts at the table
centre; the instruction names one shape by colour and kind ("move to the red ball"), and the expert moves the
gripper toward it at constant speed, then descends and closes the gripper. Only the image says where the target is and only the instruction says which shape it is, so a
verifier must use both to pick the right chunk (the retrieval task of the paper's appendix "Verifier Scaling
Details"). Actions follow the Bridge layout (Δxyz, Δrpy, gripper; `cover.types`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cover.data.windows import WindowDataset, build_windows
from cover.types import BRIDGE_ACTION_DIM, DEFAULT_CHUNK, DEFAULT_HISTORY

COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (220, 40, 40),
    "green": (40, 180, 60),
    "blue": (40, 80, 230),
    "yellow": (235, 210, 40),
    "purple": (150, 60, 200),
    "orange": (245, 140, 30),
}
SHAPES = ("block", "ball")  # drawn as a square and a disc
TEMPLATE = "move to the {colour} {shape}"
# Phrasings of TEMPLATE for the synthetic rephrase bank (paper §3.2 "Rephrase Augmentation").
REPHRASES = (
    "go to the {colour} {shape}",
    "reach for the {colour} {shape}",
    "head towards the {colour} {shape}",
    "approach the {shape} that is {colour}",
    "put the gripper over the {colour} {shape}",
    "navigate to the {colour} {shape}",
    "bring the arm to the {colour} {shape}",
)
STATE_DIM = 4  # gripper x, y, z and opening
HOME = (0.5, 0.5)  # every episode starts with the gripper above the table centre (a robot's home pose)


@dataclass(frozen=True)
class SyntheticConfig:
    """Size and difficulty of a synthetic window dataset."""

    episodes: int = 48  # number of episodes (each has its own scene and target)
    episode_length: int = 16  # timesteps per episode
    image_size: int = 64  # square frame side in pixels
    objects: int = 3  # shapes per scene, all with distinct colours; one is the target
    history: int = DEFAULT_HISTORY  # C past actions per window
    chunk: int = DEFAULT_CHUNK  # T future actions per window
    approach_fraction: float = 0.75  # share of the episode spent moving to the target (then descend + close)
    # std of Gaussian noise on the translation (xyz) only: the rotation dims stay exactly zero, since per-dim
    # normalisation would blow noise-only dims up to unit variance, a per-window fingerprint a verifier memorises
    action_noise: float = 0.01
    seed: int = 0  # scene, target and noise seed

    def __post_init__(self) -> None:
        if not 1 <= self.objects <= len(COLOURS):
            raise ValueError(f"objects must be in [1, {len(COLOURS)}] (one colour each), got {self.objects}")
        if not 0.0 < self.approach_fraction <= 1.0:
            raise ValueError(f"approach_fraction must be in (0, 1], got {self.approach_fraction}")
        if self.episodes < 1 or self.episode_length < 1 or self.image_size < 16:
            raise ValueError(
                f"need episodes >= 1, episode_length >= 1, image_size >= 16; got {self.episodes}, "
                f"{self.episode_length}, {self.image_size}"
            )


# Scene diversity matters more than episode length: with a few hundred scenes a verifier memorises them.
PRESETS: dict[str, SyntheticConfig] = {
    "tiny": SyntheticConfig(episodes=12, episode_length=8),  # unit tests of the data path
    "small": SyntheticConfig(episodes=1000, episode_length=6),  # training tests, quick CLI runs
    "demo": SyntheticConfig(episodes=3000, episode_length=8),  # `make demo` pre-benchmark
}


def preset(name: str) -> SyntheticConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown synthetic preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]


def task_templates() -> list[str]:
    """Every template instruction, one per (colour, shape)."""
    return [TEMPLATE.format(colour=c, shape=s) for c in COLOURS for s in SHAPES]


def rephrase_bank() -> dict[str, list[str]]:
    """The synthetic bank {template: [rephrases]} (the template itself is not repeated in its list)."""
    return {
        TEMPLATE.format(colour=c, shape=s): [r.format(colour=c, shape=s) for r in REPHRASES]
        for c in COLOURS
        for s in SHAPES
    }


def _render(size: int, objects: list[tuple[str, str, np.ndarray]], gripper: np.ndarray, rng) -> np.ndarray:
    """One (size, size, 3) uint8 frame: textured table, shapes, then the gripper marker on top."""
    img = np.full((size, size, 3), 120, dtype=np.int16) + rng.integers(-8, 9, size=(size, size, 1))
    yy, xx = np.mgrid[0:size, 0:size] / size  # pixel centres in image widths
    radius = 0.085
    for colour, shape, pos in objects:
        if shape == "ball":
            inside = (xx - pos[0]) ** 2 + (yy - pos[1]) ** 2 <= radius**2
        else:
            inside = (np.abs(xx - pos[0]) <= radius * 0.9) & (np.abs(yy - pos[1]) <= radius * 0.9)
        img[inside] = COLOURS[colour]
    # gripper: a dark ring with a white centre, so it is distinguishable from every shape
    d2 = (xx - gripper[0]) ** 2 + (yy - gripper[1]) ** 2
    img[(d2 <= 0.05**2) & (d2 >= 0.03**2)] = (20, 20, 20)
    img[d2 < 0.03**2] = (250, 250, 250)
    return np.clip(img, 0, 255).astype(np.uint8)


def _place(n: int, rng, min_gap: float = 0.24) -> np.ndarray:
    """n (x, y) positions inside the frame margins, apart from each other and from the gripper's home."""
    for _ in range(1000):
        pts = np.concatenate([rng.uniform(0.12, 0.88, size=(n, 2)), [HOME]])
        gaps = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(n + 1) * 9
        if gaps.min() >= min_gap:
            return pts[:n]
    raise RuntimeError(f"could not place {n} separated objects; use fewer objects")


def make_synthetic(cfg: SyntheticConfig = SyntheticConfig()) -> WindowDataset:
    """Generate episodes of consecutive windows; task k is `task_templates()[k]`."""
    rng = np.random.default_rng(cfg.seed)
    tasks = task_templates()
    colour_names = list(COLOURS)
    cols: dict[str, list[np.ndarray]] = {
        k: [] for k in ("images", "states", "hist", "hmask", "chunk", "cmask")
    }
    task_index, episode, timestep = [], [], []
    for ep in range(cfg.episodes):
        colours = rng.choice(colour_names, size=cfg.objects, replace=False)
        shapes = rng.choice(SHAPES, size=cfg.objects)
        objects = [(str(c), str(s), p) for c, s, p in zip(colours, shapes, _place(cfg.objects, rng))]
        target = int(rng.integers(cfg.objects))
        gripper = np.array([*HOME, 0.3, 1.0])  # x, y, z (height), opening (1 = open)
        actions = np.zeros((cfg.episode_length, BRIDGE_ACTION_DIM), dtype=np.float32)
        arrive = max(1, round(cfg.approach_fraction * cfg.episode_length))
        for t in range(cfg.episode_length):
            cols["images"].append(_render(cfg.image_size, objects, gripper, rng))
            cols["states"].append(gripper.astype(np.float32))
            delta = objects[target][2] - gripper[:2]
            # straight line, reaching the target at step `arrive`: the direction AND speed depend on the scene
            move = delta / max(1, arrive - t)
            near = t >= arrive
            a = np.zeros(BRIDGE_ACTION_DIM)
            a[:2] = move
            a[2] = -0.05 if near else 0.0  # descend once above the target
            a[6] = 0.0 if near else 1.0  # Bridge gripper: 1 open, 0 closed
            a[:3] += rng.normal(0.0, cfg.action_noise, size=3)
            actions[t] = a
            gripper = gripper + np.array([a[0], a[1], a[2], 0.0])
            gripper[3] = a[6]
            gripper[:2] = np.clip(gripper[:2], 0.0, 1.0)
        hist, hmask, chunk, cmask = build_windows(actions, cfg.history, cfg.chunk)
        for name, value in (("hist", hist), ("hmask", hmask), ("chunk", chunk), ("cmask", cmask)):
            cols[name].append(value)
        task_index += [
            tasks.index(TEMPLATE.format(colour=objects[target][0], shape=objects[target][1]))
        ] * len(actions)
        episode += [ep] * len(actions)
        timestep += list(range(len(actions)))
    return WindowDataset(
        images=np.stack(cols["images"]),
        states=np.stack(cols["states"]),
        histories=np.concatenate(cols["hist"]).astype(np.float32),
        history_mask=np.concatenate(cols["hmask"]),
        chunks=np.concatenate(cols["chunk"]).astype(np.float32),
        chunk_mask=np.concatenate(cols["cmask"]),
        task_index=np.asarray(task_index, dtype=np.int64),
        episode=np.asarray(episode, dtype=np.int64),
        timestep=np.asarray(timestep, dtype=np.int64),
        tasks=tasks,
    )
