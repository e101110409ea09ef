"""Serve any Agent over the openpi websocket protocol (msgpack + numpy frames, metadata on connect).

Wire protocol, as spoken by the unmodified `openpi_client.websocket_client_policy.WebsocketClientPolicy`:
  1. on connect the server sends one binary frame: msgpack(metadata dict);
  2. each binary frame from the client is msgpack(obs dict) -> the server answers msgpack(result dict),
     result = agent.infer(obs) plus "server_timing" {"infer_ms", "total_ms", "prev_total_ms"};
  3. a request that fails (undecodable, wrong keys or dtypes, agent error) is answered with a TEXT frame
     holding the traceback, openpi's error convention (its client raises it as RuntimeError). Unlike
     openpi's server, which then closes the connection, this one keeps the connection open: one bad
     request from a robot should not drop its session.
  Episodes: openpi's client resets nothing server-side, so the agent is reset when a connection opens
  (`reset_on_connect`) and before any request carrying `"reset": True` (the key is removed before infer).
  HTTP GET /healthz answers 200 "OK" without a websocket upgrade; frames above `max_size` bytes are refused
  by the websocket layer (close code 1009, "message too big") before they are buffered.

Agents are not assumed thread-safe: `infer` calls are serialised on one worker thread, so the event loop
stays free for handshakes, health checks and other connections while a request computes.
"""

from __future__ import annotations

import asyncio
import contextlib
import http
import logging
import threading
import time
import traceback
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

from cover.policies.base import ACTIONS_KEY, Agent, as_batch

logger = logging.getLogger(__name__)

HEALTH_PATH = "/healthz"
RESET_KEY = "reset"  # request flag: start a new episode before this observation


@dataclass(frozen=True)
class ServeConfig:
    """Network settings of the policy server."""

    host: str = "127.0.0.1"  # loopback unless told otherwise: the server has no authentication
    port: int = 8000  # 0 picks a free port (see ServerHandle.port)
    max_size: int = 32 * 2**20  # largest accepted request frame in bytes (a 224² RGB frame is ~150 KB)
    ping_interval_s: float | None = 20.0  # websocket keep-alive pings; None disables
    reset_on_connect: bool = (
        True  # a new connection starts a new episode: agent.reset() before its first request
    )


def _import_protocol() -> tuple[Any, Any]:
    try:
        import websockets.asyncio.server as ws_server
        from openpi_client import msgpack_numpy
    except ImportError as err:
        raise ImportError(
            "the policy server needs websockets and openpi-client: pip install 'cover[serve]'"
        ) from err
    return ws_server, msgpack_numpy


def validate_request(obs: Any) -> dict[str, Any]:
    """A decoded request must be a dict with string keys holding a valid observation (see `as_batch`)."""
    if not isinstance(obs, dict):
        raise TypeError(f"request must be a msgpack map (dict), got {type(obs).__name__}")
    bad = [k for k in obs if not isinstance(k, str)]
    if bad:
        raise TypeError(f"request keys must be strings, got {bad[:3]!r}")
    as_batch(obs)
    return obs


def _packable(value: Any) -> Any:
    """Make agent outputs msgpack-safe: tensors -> numpy, tuples -> lists, recursively."""
    if hasattr(value, "detach") and hasattr(value, "cpu"):  # torch.Tensor without importing torch here
        return value.detach().cpu().numpy()
    if isinstance(value, dict):
        return {str(k): _packable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_packable(v) for v in value]
    return value


class PolicyServer:
    """The openpi-protocol websocket server around one Agent."""

    def __init__(
        self, agent: Agent, config: ServeConfig = ServeConfig(), metadata: dict[str, Any] | None = None
    ):
        self._ws_server, self._msgpack = _import_protocol()
        self.agent = agent
        self.config = config
        base = dict(getattr(agent, "metadata", {}) or {})
        # "accepts_reset" tells cover's own clients (OpenPIChunkPolicy) that a "reset" flag is understood.
        self.metadata = _packable({**base, "accepts_reset": True, **(metadata or {})})
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="cover-infer")
        self.requests = 0  # answered requests (errors included)
        self.errors = 0

    def _reset(self) -> None:
        self.agent.reset()

    def _infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        start = time.perf_counter()
        if obs.pop(RESET_KEY, False):
            self.agent.reset()
        result = self.agent.infer(obs)
        if not isinstance(result, dict) or ACTIONS_KEY not in result:
            raise TypeError(
                f"agent.infer must return a dict with {ACTIONS_KEY!r}, got {type(result).__name__}"
            )
        result = _packable(result)
        result[ACTIONS_KEY] = np.asarray(result[ACTIONS_KEY])
        result["server_timing"] = {"infer_ms": 1e3 * (time.perf_counter() - start)}
        return result

    async def _handler(self, websocket: Any) -> None:
        peer = websocket.remote_address
        logger.info("connection from %s opened", peer)
        packer = self._msgpack.Packer()
        await websocket.send(packer.pack(self.metadata))
        loop = asyncio.get_running_loop()
        prev_total_ms: float | None = None
        try:
            if (
                self.config.reset_on_connect
            ):  # on the infer worker, so it is ordered with other sessions' requests
                await loop.run_in_executor(self._executor, self._reset)
            async for message in websocket:
                start = time.perf_counter()
                self.requests += 1
                try:
                    if isinstance(message, str):
                        raise TypeError("expected a binary msgpack frame, got a text frame")
                    obs = validate_request(self._msgpack.unpackb(message))
                    result = await loop.run_in_executor(self._executor, self._infer, obs)
                    total_ms = 1e3 * (time.perf_counter() - start)
                    result["server_timing"]["total_ms"] = total_ms
                    if prev_total_ms is not None:
                        result["server_timing"]["prev_total_ms"] = prev_total_ms
                    await websocket.send(packer.pack(result))
                    prev_total_ms = total_ms
                    logger.debug(
                        "request from %s: infer %.1f ms, total %.1f ms",
                        peer,
                        result["server_timing"]["infer_ms"],
                        total_ms,
                    )
                except Exception as err:  # openpi convention: the error travels as a text frame
                    self.errors += 1
                    logger.warning("bad request from %s: %s: %s", peer, type(err).__name__, err)
                    await websocket.send(traceback.format_exc())
        except Exception as err:  # connection-level failures (e.g. frame over max_size) end this session only
            logger.info("connection from %s ended: %s", peer, err)
        finally:
            logger.info("connection from %s closed", peer)

    @staticmethod
    def _health(connection: Any, request: Any) -> Any:
        if request.path == HEALTH_PATH:
            return connection.respond(http.HTTPStatus.OK, "OK\n")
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
            process_request=self._health,
            ping_interval=self.config.ping_interval_s,
        ) as server:
            port = server.sockets[0].getsockname()[1]
            if bound is not None:
                bound.append(port)
            logger.info(
                "serving %s on ws://%s:%d (health: %s)",
                type(self.agent).__name__,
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
        self._executor.shutdown(wait=True)


def serve(
    agent: Agent,
    host: str = "127.0.0.1",
    port: int = 8000,
    config: ServeConfig | None = None,
    metadata: dict[str, Any] | None = None,
) -> None:
    """Serve `agent` until interrupted (blocking)."""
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
    agent: Agent, config: ServeConfig = ServeConfig(port=0), metadata: dict[str, Any] | None = None
) -> ServerHandle:
    """Start serving `agent` on a background thread; returns once the socket is bound (use `.stop()`)."""
    return ServerHandle(PolicyServer(agent, config, metadata)).start()
