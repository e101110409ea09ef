"""LeRobot's π0 / π0.5 / SmolVLA as a ChunkPolicy (optional extra: `pip install cover[lerobot]`).

The paper's Bridge experiments use LeRobot's π0 (appendix "Latency and Throughput Analysis"); this adapter lets
the verifier drive such a checkpoint with K×M candidates in one call (paper §3.3).

What this relies on (LeRobot 0.7.1, `src/lerobot/policies/{pi0,pi05,smolvla}/modeling_*.py` and
`src/lerobot/policies/factory.py`):
  * `PI0Policy`, `PI05Policy` and `SmolVLAPolicy` all take `predict_action_chunk(batch, *, noise=None, **kwargs)`
    (keyword-only `noise`; LeRobot 0.4 forwarded it through `**kwargs` for π0), so `noise=` is passed by keyword.
  * The noise those models integrate has shape (B, config.chunk_size, config.max_action_dim) — padded to
    `max_action_dim` (32 by default), not the dataset's action size — and the returned chunk is
    (B, config.chunk_size, action_dim), unpadded but still normalised.
  * `make_pre_post_processors(policy.config, pretrained_path=...)` returns (preprocessor, postprocessor).
    The preprocessor takes a batch with `observation.images.<camera>` (B, 3, H, W) float in [0, 1],
    `observation.state` (B, S) and `task` (a list of B strings), appends a newline to each task, tokenises
    them, normalises the state and moves tensors to the device; the postprocessor un-normalises the action
    tensor and moves it to the CPU.
  * `config.n_action_steps` only governs `select_action`'s queue; this adapter calls `predict_action_chunk`
    and keeps the first T steps itself.
Where it was verified: against LeRobot 0.7.1's real SmolVLA and π0 code, built from tiny random-weight configs
with a locally trained tokenizer and loaded through `from_pretrained` (tests/test_policy_lerobot_real.py, in
the Python 3.12 side venv that `make lerobot-policy-venv` builds): the K·M task strings and each candidate's
noise reach the model's `sample_actions`, and `VerifiedPolicy` drives SmolVLA through a closed-loop episode.
Not run: π0.5, pretrained weights, a GPU. tests/test_policy_lerobot.py keeps a fast fake with the same API.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Literal

import torch

LeRobotKind = Literal["pi0", "pi05", "smolvla"]

# typed registry: kind -> (module, class) inside the lerobot package
LEROBOT_POLICIES: dict[str, tuple[str, str]] = {
    "pi0": ("lerobot.policies.pi0.modeling_pi0", "PI0Policy"),
    "pi05": ("lerobot.policies.pi05.modeling_pi05", "PI05Policy"),
    "smolvla": ("lerobot.policies.smolvla.modeling_smolvla", "SmolVLAPolicy"),
}
STATE_KEY = "observation.state"
TASK_KEY = "task"
IMAGE_PREFIX = "observation.images."


@dataclass(frozen=True)
class LeRobotPolicyConfig:
    """Which LeRobot checkpoint to wrap and how to feed it."""

    kind: LeRobotKind = "pi0"  # policy class, looked up in LEROBOT_POLICIES
    path: str = ""  # HF repo id or local folder of the pretrained policy (and its processors)
    camera: str = "image"  # batch key observation.images.<camera> the observation image goes to
    chunk_size: int = 4  # T steps returned per candidate (the verifier's window)
    device: str = "cpu"  # where the policy and its preprocessor run
    pad_noise_seed: int = 0  # fixed seed of the noise entries beyond (T, A) when the caller gives (B, T, A)

    def __post_init__(self) -> None:
        if self.kind not in LEROBOT_POLICIES:
            raise ValueError(
                f"unknown LeRobot policy kind {self.kind!r}; expected one of {sorted(LEROBOT_POLICIES)}"
            )
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")


def _import_lerobot(module: str) -> Any:
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(
            f"the LeRobot adapter needs the `lerobot` package ({module} could not be imported: {e}); "
            "install the extra with `pip install cover[lerobot]`"
        ) from e


class LeRobotChunkPolicy:
    """ChunkPolicy over a LeRobot flow VLA: one `predict_action_chunk` call for all B = K·M candidates."""

    def __init__(
        self,
        policy: Any,
        preprocessor: Any | None = None,
        postprocessor: Any | None = None,
        camera: str = "image",
        chunk_size: int = 4,
        pad_noise_seed: int = 0,
    ) -> None:
        cfg = policy.config
        self.policy = policy
        self.preprocessor = preprocessor  # None: the batch goes to the policy as built (older LeRobot)
        self.postprocessor = postprocessor
        self.camera = camera
        self.model_chunk = int(cfg.chunk_size)
        if chunk_size > self.model_chunk:
            raise ValueError(
                f"chunk_size {chunk_size} exceeds the LeRobot policy's chunk_size {self.model_chunk}"
            )
        self.chunk_size = chunk_size
        self.action_dim = int(cfg.output_features["action"].shape[0])
        self.noise_dim = int(getattr(cfg, "max_action_dim", self.action_dim))
        self.pad_noise_seed = pad_noise_seed

    @classmethod
    def from_pretrained(cls, cfg: LeRobotPolicyConfig) -> LeRobotChunkPolicy:
        """Load the policy class named by `cfg.kind` and its saved pre/post-processors from `cfg.path`."""
        if not cfg.path:
            raise ValueError(
                "LeRobotPolicyConfig.path is empty: give an HF repo id or a local checkpoint folder"
            )
        module, name = LEROBOT_POLICIES[cfg.kind]
        policy_cls = getattr(_import_lerobot(module), name)
        factory = _import_lerobot("lerobot.policies.factory")
        policy = policy_cls.from_pretrained(cfg.path)
        policy.to(cfg.device)
        policy.eval()
        pre, post = factory.make_pre_post_processors(
            policy.config,
            pretrained_path=cfg.path,
            preprocessor_overrides={"device_processor": {"device": cfg.device}},
        )
        return cls(
            policy, pre, post, camera=cfg.camera, chunk_size=cfg.chunk_size, pad_noise_seed=cfg.pad_noise_seed
        )

    def build_batch(
        self, images: torch.Tensor, states: torch.Tensor, instructions: list[str]
    ) -> dict[str, Any]:
        """(B, H, W, 3) uint8, (B, S), B strings -> LeRobot's raw batch (what its preprocessor expects)."""
        if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != torch.uint8:
            raise ValueError(f"images must be (B, H, W, 3) uint8, got {tuple(images.shape)} {images.dtype}")
        b = images.shape[0]
        if states.ndim != 2 or states.shape[0] != b:
            raise ValueError(f"states must be (B={b}, S), got {tuple(states.shape)}")
        if isinstance(instructions, str) or len(instructions) != b:
            raise ValueError(f"instructions must be a list of B={b} strings")
        return {
            f"{IMAGE_PREFIX}{self.camera}": images.permute(0, 3, 1, 2).float()
            / 255.0,  # (B, 3, H, W) in [0, 1]
            STATE_KEY: states.float(),
            TASK_KEY: list(instructions),  # one string per candidate: rephrase k repeated M times
        }

    def model_noise(
        self, b: int, noise: torch.Tensor | None, generator: torch.Generator | None
    ) -> torch.Tensor:
        """The (B, model chunk, max_action_dim) noise LeRobot integrates; the caller's (B, T, A) fills [:, :T, :A]."""
        full_shape = (b, self.model_chunk, self.noise_dim)
        if noise is None:
            device = generator.device if generator is not None else "cpu"
            return torch.randn(full_shape, generator=generator, device=device)
        if tuple(noise.shape) == full_shape:
            return noise.float()
        if tuple(noise.shape) != (b, self.chunk_size, self.action_dim):
            raise ValueError(
                f"noise must be (B, T, A) = {(b, self.chunk_size, self.action_dim)} or the model's full {full_shape}, "
                f"got {tuple(noise.shape)}"
            )
        # entries past (T, A) come from a fixed seed, so equal noise still gives equal chunks
        pad = torch.randn(full_shape[1:], generator=torch.Generator().manual_seed(self.pad_noise_seed))
        full = pad.expand(full_shape).clone()
        full[:, : self.chunk_size, : self.action_dim] = noise.float()
        return full

    @torch.inference_mode()
    def sample_chunks(
        self,
        images: torch.Tensor,
        states: torch.Tensor,
        instructions: list[str],
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """B = K·M candidates in one call -> (B, T, A) float32 actions in environment units."""
        images, states = torch.as_tensor(images), torch.as_tensor(states)
        batch = self.build_batch(images, states, instructions)
        if self.preprocessor is not None:
            batch = self.preprocessor(batch)
        full_noise = self.model_noise(images.shape[0], noise, generator)
        device = batch[STATE_KEY].device if isinstance(batch.get(STATE_KEY), torch.Tensor) else "cpu"
        actions = self.policy.predict_action_chunk(batch, noise=full_noise.to(device))
        if self.postprocessor is not None:
            actions = self.postprocessor(actions)
        if actions.ndim != 3 or actions.shape[0] != images.shape[0] or actions.shape[1] < self.chunk_size:
            raise ValueError(
                f"LeRobot returned actions of shape {tuple(actions.shape)}; expected (B={images.shape[0]}, "
                f">= {self.chunk_size}, A)"
            )
        return actions[:, : self.chunk_size, : self.action_dim].float().cpu()

    def reset(self) -> None:
        self.policy.reset()
