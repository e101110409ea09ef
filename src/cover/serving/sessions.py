"""One agent per robot connection over shared weights, with boot-time rephrasing off the inference worker.

`VerifiedSessions(policy, verifier, VerifyConfig, source)` is the agent factory `cover serve` hands the server:
each call builds a `RobotSession`, a fresh `VerifiedPolicy` (its own history h_t, instruction, rephrase set and
seeded RNG) over the SAME policy and verifier modules, so a second robot costs no weights and never sees the
first one's state.

Boot (paper §3.3, Alg. 2 line 2) is split in two. The rephrase set is made by `RobotSession.prepare` on the
server's prepare pool: a VLM call on the factory's own thread pool, waited for at most `boot_timeout_s`;
when it has not answered by then (or fails) the robot gets the offline scene-grounded set instead and the
late VLM answer only fills the disk cache. Meanwhile the inference worker serves the other robots. The set is
kept once per (instruction, episode): switching back to an instruction, or a fresh camera frame, asks
nothing again; `reset` starts a new episode. The verifier's text features for the set are then cached by
`VerifiedPolicy` on the inference worker (a few ms of text tower, kept there so no two threads run a model).
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Any

import numpy as np

from cover.inference.verified import VerifiedPolicy, VerifyConfig
from cover.policies.base import IMAGE_KEY, PROMPT_KEY, ChunkPolicy
from cover.rephrase.boot import OfflineRephrases, RephraseSource

logger = logging.getLogger(__name__)


class EpisodeRephrases:
    """One session's rephrase sets, made once per (instruction, episode) within a deadline (a `RephraseSource`)."""

    def __init__(
        self,
        source: RephraseSource,
        fallback: RephraseSource,
        pool: ThreadPoolExecutor,
        timeout_s: float,
    ) -> None:
        self._source, self._fallback, self._pool, self.timeout_s = source, fallback, pool, timeout_s
        self._sets: dict[str, list[str]] = {}
        self.fallbacks = 0  # sets that came from the fallback because the source was late or failed

    def new_episode(self) -> None:
        self._sets.clear()

    def prepare(self, instruction: str, k: int, image: np.ndarray | None) -> None:
        """Make the set of `instruction` unless this episode has it (blocking, at most ~timeout_s)."""
        if instruction in self._sets:
            return
        start = time.perf_counter()
        future = self._pool.submit(self._source.rephrase_set, instruction, k, image)
        try:
            rephrases = future.result(timeout=self.timeout_s)
        except FutureTimeout:
            logger.warning(
                "rephrasing %r took over %.1f s; this episode uses the offline set",
                instruction,
                self.timeout_s,
            )
            rephrases = None
        except Exception as err:  # the robot must still boot
            logger.warning(
                "rephrasing %r failed (%s: %s); using the offline set", instruction, type(err).__name__, err
            )
            rephrases = None
        if rephrases is None:
            self.fallbacks += 1
            rephrases = self._fallback.rephrase_set(instruction, k, image)
        self._sets[instruction] = list(rephrases)
        logger.info(
            "session boot: %d rephrases of %r in %.2f s",
            len(rephrases),
            instruction,
            time.perf_counter() - start,
        )

    def rephrase_set(self, instruction: str, k: int, image: np.ndarray | None = None) -> list[str]:
        self.prepare(instruction, k, image)  # a no-op after the server's prepare step
        return self._sets[instruction][:k]


class RobotSession:
    """One connection's Agent: a `VerifiedPolicy` plus its episode's rephrase sets."""

    def __init__(self, agent: VerifiedPolicy, rephrases: EpisodeRephrases, state_dim: int | None) -> None:
        self.agent, self.rephrases, self._state_dim = agent, rephrases, state_dim

    @property
    def metadata(self) -> dict[str, Any]:
        meta = dict(self.agent.metadata)
        if self._state_dim is not None:
            meta["state_dim"] = self._state_dim
        return meta

    def _needs_rephrases(self) -> bool:
        cfg = self.agent.config
        return cfg.mode not in ("base", "gaussian") and cfg.num_rephrases > 1

    def prepare(self, obs: dict[str, Any]) -> None:
        """Boot-time rephrasing for this observation's instruction, if this episode has not done it yet."""
        if self._needs_rephrases():
            image = np.asarray(obs[IMAGE_KEY]) if IMAGE_KEY in obs else None
            self.rephrases.prepare(obs[PROMPT_KEY], self.agent.config.num_rephrases, image)

    def reset(self) -> None:
        self.rephrases.new_episode()
        self.agent.reset()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        return self.agent.infer(obs)

    def close(self) -> None:
        self.agent.close()


def _state_dim(policy: Any) -> int | None:
    dim = getattr(policy, "state_dim", None)
    if dim is None:
        dim = getattr(getattr(policy, "config", None), "state_dim", None)
    return int(dim) if dim is not None else None


class VerifiedSessions:
    """Agent factory: `sessions()` -> a new `RobotSession` sharing this factory's policy, verifier and VLM."""

    def __init__(
        self,
        policy: ChunkPolicy,
        verifier: Any | None,
        config: VerifyConfig | None = None,
        source: RephraseSource | None = None,
        boot_timeout_s: float = 30.0,
        fallback: RephraseSource | None = None,
        vlm_workers: int = 4,
    ) -> None:
        if not boot_timeout_s > 0:
            raise ValueError(f"boot_timeout_s must be > 0, got {boot_timeout_s}")
        self.policy, self.verifier, self.config = policy, verifier, config or VerifyConfig()
        self._fallback = fallback if fallback is not None else OfflineRephrases()
        self._source = source if source is not None else self._fallback
        self.boot_timeout_s = boot_timeout_s
        self._pool = ThreadPoolExecutor(vlm_workers, thread_name_prefix="cover-vlm")
        self.state_dim = _state_dim(policy)
        probe = self()  # checks policy / verifier compatibility now, at launch, not at the first robot
        self.metadata = probe.metadata
        probe.close()

    def __call__(self) -> RobotSession:
        rephrases = EpisodeRephrases(self._source, self._fallback, self._pool, self.boot_timeout_s)
        agent = VerifiedPolicy(self.policy, self.verifier, self.config, rephrase_source=rephrases)
        return RobotSession(agent, rephrases, self.state_dim)

    def close(self) -> None:
        """Stop the VLM threads (a call still hanging ends at its own client timeout)."""
        self._pool.shutdown(wait=False, cancel_futures=True)
