"""Serve any Agent over the openpi websocket protocol (msgpack + numpy frames, metadata on connect).

Wire protocol, as spoken by the unmodified `openpi_client.websocket_client_policy.WebsocketClientPolicy`:
  1. on connect the server sends one binary frame: msgpack(metadata dict);
  2. each binary frame from the client is msgpack(obs dict) -> the server answers msgpack(result dict),
     result = agent.infer(obs) plus "server_timing" {"infer_ms", "total_ms", "prev_total_ms"};
  3. a request that fails (undecodable, unsafe arrays, over a limit, wrong keys or dtypes, agent error,
     non-finite or out-of-range actions) is answered with a TEXT frame holding the traceback, openpi's error
     convention (its client raises it as RuntimeError). Unlike openpi's server, which then closes the
     connection, this one keeps it open: one bad request from a robot should not drop its session.

Frames are decoded by `cover.serving.wire`, which checks every array's dtype and byte length before numpy
sees it. Limits (`ServeConfig`): frame bytes (websocket close 1009 above `max_size`), image height / width,
prompt length, state length (the policy's, advertised as metadata "state_dim"), open connections (HTTP 503
above `max_connections`) and idle time (close 1000 after `idle_timeout_s` without a request).

Sessions: the server is given either an agent factory (`Callable[[], Agent]`, e.g.
`cover.serving.sessions.VerifiedSessions`): every connection gets its own agent, so history, instruction,
rephrase set and RNG belong to one robot while the weights are shared; or a single Agent, shared by every
connection (only for agents without episode state). A connection's agent is reset when it opens
(`reset_on_connect`) and before any request carrying `"reset": True` (the key is removed before infer).

Threads: `infer` calls of all sessions are serialised on one worker thread (agents share weights and are not
assumed thread-safe), so the event loop stays free for handshakes, health checks and other connections. An
agent may define `prepare(obs)`, blocking work that must precede `infer` but uses no model (boot-time VLM
rephrasing); it runs on a separate pool, so a slow VLM never holds the inference worker.

Outputs: "actions" must be finite and inside [`action_low`, `action_high`] when those are set; otherwise the
robot gets an error frame, never a success, and for agents that accept "executed_steps" the next request
counts the refused chunk as not executed. HTTP GET /healthz answers 200 "OK" without a websocket upgrade.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import threading
import time
import traceback
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from cover.inference.verified import EXECUTED_KEY
from cover.policies.base import ACTIONS_KEY, IMAGE_KEY, PROMPT_KEY, STATE_KEY, Agent, as_batch
from cover.serving import wire

logger = logging.getLogger(__name__)

HEALTH_PATH = "/healthz"
RESET_KEY = "reset"  # request flag: start a new episode before this observation
AgentFactory = Callable[[], Agent]


class RefusedActions(ValueError):
    """The agent's actions failed the output guard (non-finite or out of range); the robot gets an error frame."""


@dataclass(frozen=True)
class ServeConfig:
    """Network settings and request limits of the policy server."""

    host: str = "127.0.0.1"  # loopback unless told otherwise: the server has no authentication
    port: int = 8000  # 0 picks a free port (see ServerHandle.port)
    max_size: int = 32 * 2**20  # largest accepted request frame in bytes (a 224² RGB frame is ~150 KB)
    ping_interval_s: float | None = 20.0  # websocket keep-alive pings; None disables
    reset_on_connect: bool = (
        True  # a new connection starts a new episode: agent.reset() before its first request
    )
    max_image_side: int = 1024  # largest accepted image height or width in pixels
    max_prompt_chars: int = 1000  # longest accepted prompt
    state_dim: int | None = None  # required state length; None = the agent's metadata "state_dim", if any
    max_connections: int = 32  # open websocket connections; more get HTTP 503 at the handshake
    idle_timeout_s: float | None = 300.0  # close a connection that sends nothing for this long; None = never
    action_low: tuple[float, ...] | None = None  # per-dim (or one) lower bound on returned actions
    action_high: tuple[float, ...] | None = None  # per-dim (or one) upper bound on returned actions
    prepare_workers: int = 8  # threads running agents' `prepare` (boot-time rephrasing) off the worker

    def __post_init__(self) -> None:
        for name in ("max_image_side", "max_prompt_chars", "max_connections", "prepare_workers", "max_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"ServeConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.idle_timeout_s is not None and not self.idle_timeout_s > 0:
            raise ValueError(f"ServeConfig.idle_timeout_s must be > 0 or None, got {self.idle_timeout_s}")
        low, high = self.action_low, self.action_high
        if low is not None and high is not None and np.any(np.asarray(low) > np.asarray(high)):
            raise ValueError(f"action_low {self.action_low} exceeds action_high {self.action_high}")


def validate_request(obs: Any, config: ServeConfig = ServeConfig(), state_dim: int | None = None) -> dict:
    """A decoded request must be a dict with string keys holding an observation within the server's limits."""
    if not isinstance(obs, dict):
        raise TypeError(f"request must be a msgpack map (dict), got {type(obs).__name__}")
    bad = [k for k in obs if not isinstance(k, str)]
    if bad:
        raise TypeError(f"request keys must be strings, got {bad[:3]!r}")
    image, prompt = obs.get(IMAGE_KEY), obs.get(PROMPT_KEY)
    if isinstance(image, np.ndarray) and image.ndim == 3 and max(image.shape[:2]) > config.max_image_side:
        raise ValueError(
            f"{IMAGE_KEY} is {image.shape[0]}x{image.shape[1]}; this server accepts at most "
            f"{config.max_image_side} px a side (resize on the robot, or raise --max-image-side)"
        )
    if isinstance(prompt, str) and len(prompt) > config.max_prompt_chars:
        raise ValueError(
            f"{PROMPT_KEY} has {len(prompt)} characters; this server accepts at most {config.max_prompt_chars} "
            "(raise --max-prompt-chars)"
        )
    _, states, _ = as_batch(obs)
    if state_dim is not None and states.shape[1] != state_dim:
        raise ValueError(f"{STATE_KEY} has {states.shape[1]} values; the served policy takes {state_dim}")
    return obs


def check_actions(actions: Any, low: np.ndarray | None = None, high: np.ndarray | None = None) -> np.ndarray:
    """The output guard: finite numeric actions inside [low, high] (per dim or one bound), else RefusedActions."""
    arr = np.asarray(actions)
    if arr.dtype.kind not in "biuf" or arr.ndim < 1:
        raise RefusedActions(f"agent returned {ACTIONS_KEY!r} of dtype {arr.dtype} and shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise RefusedActions(
            f"agent returned non-finite actions ({int(bad.sum())} of {arr.size} values, first at {where}); "
            "refused rather than sent to the robot (check the checkpoint's statistics and weights)"
        )
    for bound, word in ((low, "below"), (high, "above")):
        if bound is None:
            continue
        outside = arr < bound if word == "below" else arr > bound
        if outside.any():
            where = tuple(int(i) for i in np.argwhere(outside)[0])
            raise RefusedActions(
                f"agent returned actions {word} the allowed range at {where}: {float(arr[where]):.4g} "
                f"(bound {float(np.broadcast_to(bound, arr.shape)[where]):.4g}); refused"
            )
    return arr


def _packable(value: Any) -> Any:
    """Make agent outputs msgpack-safe: tensors -> numpy, tuples -> lists, recursively."""
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # torch.Tensor without importing torch here
        return value.detach().cpu().numpy()
    if isinstance(value, dict):
        return {str(k): _packable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_packable(v) for v in value]
    return value


def _import_websockets() -> Any:
    try:
        import websockets.asyncio.server as ws_server
    except ImportError as err:
        raise ImportError(
            "the policy server needs websockets and msgpack: pip install 'cover[serve]'"
        ) from err
    return ws_server


class PolicyServer:
    """The openpi-protocol websocket server around an agent factory (one session per connection) or one Agent."""

    def __init__(
        self,
        agent: Agent | AgentFactory,
        config: ServeConfig = ServeConfig(),
        metadata: dict[str, Any] | None = None,
    ):
        self._ws_server = _import_websockets()
        self.config = config
        self.per_connection = callable(agent) and not hasattr(agent, "infer")
        self._agent = agent
        base = getattr(agent, "metadata", None)
        if base is None and self.per_connection:  # probe one session for what it advertises
            probe = agent()
            base = getattr(probe, "metadata", {})
            _close(probe)
        base = {**dict(base or {}), **(metadata or {})}
        state_dim = config.state_dim if config.state_dim is not None else base.get("state_dim")
        self.state_dim = int(state_dim) if state_dim is not None else None
        self._accepts_executed = bool(base.get("accepts_executed_steps"))
        self._low = None if config.action_low is None else np.asarray(config.action_low, np.float64)
        self._high = None if config.action_high is None else np.asarray(config.action_high, np.float64)
        limits = {"max_image_side": config.max_image_side, "max_prompt_chars": config.max_prompt_chars}
        if self.state_dim is not None:
            limits["state_dim"] = self.state_dim
        # "accepts_reset" tells cover's own clients (OpenPIChunkPolicy) that a "reset" flag is understood.
        self.metadata = _packable({**base, "accepts_reset": True, **limits})
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="cover-infer")
        self._prepare = ThreadPoolExecutor(config.prepare_workers, thread_name_prefix="cover-prepare")
        self.requests = 0  # answered requests (errors included)
        self.errors = 0
        self.connections = 0  # open connections now
        self.refused = 0  # handshakes refused at the connection cap

    @property
    def agent(self) -> Agent | AgentFactory:
        return self._agent

    def _session(self) -> Agent:
        return self._agent() if self.per_connection else self._agent

    def _infer(self, agent: Agent, obs: dict[str, Any]) -> dict[str, Any]:
        start = time.perf_counter()
        result = agent.infer(obs)
        if not isinstance(result, dict) or ACTIONS_KEY not in result:
            raise TypeError(
                f"agent.infer must return a dict with {ACTIONS_KEY!r}, got {type(result).__name__}"
            )
        result = _packable(result)
        result[ACTIONS_KEY] = check_actions(result[ACTIONS_KEY], self._low, self._high)
        result["server_timing"] = {"infer_ms": 1e3 * (time.perf_counter() - start)}
        return result

    async def _answer(self, agent: Agent, message: Any, refused_last: bool) -> dict[str, Any]:
        """One request: decode, check, reset / prepare / infer, guard; raises for an error frame."""
        loop = asyncio.get_running_loop()
        if isinstance(message, str):
            raise TypeError("expected a binary msgpack frame, got a text frame")
        obs = validate_request(wire.unpackb(message), self.config, self.state_dim)
        if obs.pop(RESET_KEY, False):
            await loop.run_in_executor(self._executor, agent.reset)
        elif refused_last and self._accepts_executed and EXECUTED_KEY not in obs:
            obs[EXECUTED_KEY] = 0  # the robot never got the refused chunk, so none of it ran
        prepare = getattr(agent, "prepare", None)
        if prepare is not None:
            await loop.run_in_executor(self._prepare, prepare, obs)
        return await loop.run_in_executor(self._executor, self._infer, agent, obs)

    async def _next_message(self, websocket: Any) -> Any:
        """The next frame, or None when the peer closed or stayed idle too long (then the connection is closed)."""
        from websockets.exceptions import ConnectionClosed

        try:
            return await asyncio.wait_for(websocket.recv(), self.config.idle_timeout_s)
        except TimeoutError:
            logger.info("closing %s: idle for %.0f s", websocket.remote_address, self.config.idle_timeout_s)
            await websocket.close(1000, f"idle for {self.config.idle_timeout_s:.0f} s")
        except ConnectionClosed:
            pass
        return None

    async def _handler(self, websocket: Any) -> None:
        peer = websocket.remote_address
        self.connections += 1
        agent: Agent | None = None
        loop = asyncio.get_running_loop()
        try:
            if self.connections > self.config.max_connections:  # raced past the handshake check
                self.refused += 1
                await websocket.close(1013, "server at its connection cap; try again later")
                return
            logger.info("connection from %s opened (%d open)", peer, self.connections)
            await websocket.send(wire.packb(self.metadata))
            agent = self._session()
            if self.config.reset_on_connect:  # on the infer worker, ordered with other sessions' requests
                await loop.run_in_executor(self._executor, agent.reset)
            prev_total_ms: float | None = None
            refused_last = False
            while (message := await self._next_message(websocket)) is not None:
                start = time.perf_counter()
                self.requests += 1
                try:
                    result = await self._answer(agent, message, refused_last)
                    refused_last = False
                    total_ms = 1e3 * (time.perf_counter() - start)
                    result["server_timing"]["total_ms"] = total_ms
                    if prev_total_ms is not None:
                        result["server_timing"]["prev_total_ms"] = prev_total_ms
                    await websocket.send(wire.packb(result))
                    prev_total_ms = total_ms
                except Exception as err:  # openpi convention: the error travels as a text frame
                    self.errors += 1
                    refused_last = isinstance(err, RefusedActions)
                    logger.warning("bad request from %s: %s: %.300s", peer, type(err).__name__, err)
                    await websocket.send(traceback.format_exc())
        except Exception as err:  # connection-level failures (e.g. frame over max_size) end this session only
            logger.info("connection from %s ended: %s", peer, err)
        finally:
            self.connections -= 1
            if agent is not None and self.per_connection:
                with contextlib.suppress(RuntimeError):  # the worker is gone when the server is stopping
                    await loop.run_in_executor(self._executor, _close, agent)
            logger.info("connection from %s closed", peer)

    def _process_request(self, connection: Any, request: Any) -> Any:
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.connections >= self.config.max_connections:
            self.refused += 1
            return connection.respond(
                http.HTTPStatus.SERVICE_UNAVAILABLE,
                f"{self.connections} robots connected, the cap is {self.config.max_connections}; "
                "try again later (or raise --max-connections)\n",
            )
        return None

    async def run(
        self,
        ready: threading.Event | None = None,
        stop: asyncio.Event | None = None,
        bound: list[int] | None = None,
    ) -> None:
        """Serve until `stop` is set (or forever)."""
        async with self._ws_server.serve(
            self._handler,
            self.config.host,
            self.config.port,
            compression=None,
            max_size=self.config.max_size,
            process_request=self._process_request,
            ping_interval=self.config.ping_interval_s,
        ) as server:
            port = server.sockets[0].getsockname()[1]
            if bound is not None:
                bound.append(port)
            logger.info(
                "serving %s on ws://%s:%d (health: %s)",
                type(self._agent).__name__,
                self.config.host,
                port,
                HEALTH_PATH,
            )
            if ready is not None:
                ready.set()
            if stop is None:
                await server.serve_forever()
            else:
                await stop.wait()

    def close(self) -> None:
        # A VLM call may still hang on a prepare thread: do not wait for it (it ends at its own timeout).
        self._prepare.shutdown(wait=False, cancel_futures=True)
        self._executor.shutdown(wait=True)


def _close(obj: Any) -> None:
    close = getattr(obj, "close", None)
    if callable(close):
        close()


def serve(
    agent: Agent | AgentFactory,
    host: str = "127.0.0.1",
    port: int = 8000,
    config: ServeConfig | None = None,
    metadata: dict[str, Any] | None = None,
) -> None:
    """Serve `agent` (a factory: one session per connection) until interrupted (blocking)."""
    cfg = config or ServeConfig(host=host, port=port)
    server = PolicyServer(agent, cfg, metadata)
    try:
        asyncio.run(server.run())
    except KeyboardInterrupt:
        logger.info("server stopped")
    finally:
        server.close()


class ServerHandle:
    """A server running on a background thread of this process (tests, notebooks, benchmarks)."""

    def __init__(self, server: PolicyServer) -> None:
        self.server = server
        self._loop = asyncio.new_event_loop()
        self._stop = asyncio.Event()
        self._ready = threading.Event()
        self._bound: list[int] = []
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name="cover-serve", daemon=True)

    def _main(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self.server.run(self._ready, self._stop, self._bound))
        except BaseException as err:  # surfaced by start()
            self._error = err
            self._ready.set()
        finally:
            self._loop.close()

    def start(self, timeout_s: float = 10.0) -> ServerHandle:
        self._thread.start()
        if not self._ready.wait(timeout_s):
            raise TimeoutError(f"server did not start within {timeout_s} s")
        if self._error is not None:
            raise RuntimeError(f"server failed to start: {self._error}") from self._error
        return self

    @property
    def port(self) -> int:
        return self._bound[0]

    @property
    def url(self) -> str:
        return f"ws://{self.server.config.host}:{self.port}"

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._thread.is_alive():
            with contextlib.suppress(RuntimeError):  # loop already closed
                self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(timeout_s)
        self.server.close()

    def __enter__(self) -> ServerHandle:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def start_server(
    agent: Agent | AgentFactory,
    config: ServeConfig = ServeConfig(port=0),
    metadata: dict[str, Any] | None = None,
) -> ServerHandle:
    """Start serving `agent` on a background thread; returns once the socket is bound (use `.stop()`)."""
    return ServerHandle(PolicyServer(agent, config, metadata)).start()
