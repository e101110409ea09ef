"""Safe decoding: object / void / complex arrays and mis-sized buffers never reach numpy, in the server and in
the client adapter; fuzzed frames never stop the server from answering a good request."""

from __future__ import annotations

import asyncio
import threading

import msgpack
import numpy as np
import pytest
import websockets.asyncio.server
import websockets.sync.client
from openpi_client import msgpack_numpy

from cover.policies.openpi import OpenPIChunkPolicy, SafeWebsocketClient
from cover.serving import wire
from cover.serving.server import ServeConfig, start_server


class EchoAgent:
    """actions = state sum + prompt length, so a good answer is checkable by hand."""

    metadata = {"action_dim": 2, "chunk_size": 4}

    def infer(self, obs):
        value = float(np.asarray(obs["observation/state"], np.float32).sum()) + len(obs["prompt"])
        return {"actions": np.full((4, 2), value, np.float32)}

    def reset(self):
        pass


def good_obs(value: float = 1.0) -> dict:
    return {
        "observation/image": np.zeros((8, 8, 3), np.uint8),
        "observation/state": np.array([value, 0.0, 0.0], np.float32),
        "prompt": "put the cup on the plate",
    }


def raw_array(dtype: str, shape: list, data: bytes) -> dict:
    """An array entry in openpi's layout with whatever fields a hostile sender chooses."""
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def frame(**fields) -> bytes:
    obs = {"observation/image": raw_array("|u1", [8, 8, 3], bytes(192)), "prompt": "pick up the cup"}
    obs["observation/state"] = raw_array("<f4", [3], bytes(12))
    obs.update(fields)
    return msgpack.packb(obs)


# The reported crash: an object array in the state (3.3 kB frame); the prompt and "reset" reach the same path.
HOSTILE = {
    "object state": frame(**{"observation/state": raw_array("|O", [400], bytes(3200))}),
    "object prompt": frame(prompt=raw_array("|O", [1], bytes(8))),
    "object reset": frame(reset=raw_array("|O", [2], bytes(16))),
    "object scalar": frame(reset={b"__npgeneric__": True, b"data": 5, b"dtype": "|O"}),
    "void": frame(**{"observation/state": raw_array("|V8", [3], bytes(24))}),
    "complex": frame(**{"observation/state": raw_array("<c8", [3], bytes(24))}),
    "unicode": frame(**{"observation/state": raw_array("<U2", [3], bytes(24))}),
    "short buffer": frame(**{"observation/state": raw_array("<f4", [3000], bytes(12))}),
    "long buffer": frame(**{"observation/state": raw_array("<f4", [1], bytes(12))}),
    "negative shape": frame(**{"observation/state": raw_array("<f4", [-3], bytes(12))}),
    "huge empty shape": frame(**{"observation/state": raw_array("<f4", [0, 2**62], b"")}),
    "shape not a list": frame(**{"observation/state": raw_array("<f4", "3", bytes(12))}),
    "data not bytes": frame(**{"observation/state": raw_array("<f4", [3], "abc")}),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_hostile_arrays_are_refused_before_numpy(name):
    with pytest.raises(wire.WireError):
        wire.unpackb(HOSTILE[name])


def test_the_codec_speaks_openpis_layout_both_ways():
    obs = {**good_obs(2.5), "n": np.int64(7), "flag": np.bool_(True), "big": np.arange(6, dtype=">f8")}
    ours = wire.unpackb(msgpack_numpy.packb(obs))  # what a stock openpi client sends
    theirs = msgpack_numpy.unpackb(wire.packb(obs))  # what a stock openpi client reads
    for decoded in (ours, theirs):
        assert set(decoded) == set(obs) and decoded["prompt"] == obs["prompt"]
        for key in ("observation/image", "observation/state", "big"):
            assert decoded[key].dtype == obs[key].dtype and np.array_equal(decoded[key], obs[key])
        assert decoded["n"] == 7 and decoded["flag"]
    with pytest.raises(TypeError, match="dtype object"):
        wire.packb({"x": np.array([object()], dtype=object)})


@pytest.fixture
def server():
    handle = start_server(EchoAgent(), ServeConfig(port=0, max_size=256 * 1024))
    try:
        yield handle
    finally:
        handle.stop()


def _ask(ws, payload: bytes):
    ws.send(payload)
    return ws.recv(timeout=10)


def test_hostile_frames_get_error_frames_and_the_server_keeps_serving(server):
    with websockets.sync.client.connect(server.url, compression=None, max_size=None) as ws:
        ws.recv()
        for name, payload in HOSTILE.items():
            reply = _ask(ws, payload)
            assert isinstance(reply, str) and "WireError" in reply, name
        answer = msgpack_numpy.unpackb(_ask(ws, msgpack_numpy.packb(good_obs(1.0))))
    assert np.allclose(answer["actions"], 1.0 + 24)
    assert server.server.errors == len(HOSTILE)


def _random_value(rng: np.random.Generator, depth: int = 0):
    kind = rng.integers(0, 9 if depth < 3 else 6)
    if kind == 0:
        return int(rng.integers(-(2**40), 2**40))
    if kind == 1:
        return float(rng.normal()) * 10 ** int(rng.integers(-3, 300))
    if kind == 2:
        return rng.bytes(int(rng.integers(0, 64)))
    if kind == 3:
        return "".join(chr(int(c)) for c in rng.integers(32, 0x2FFF, int(rng.integers(0, 40))))
    if kind == 4:
        return bool(rng.integers(0, 2))
    if kind == 5:
        dtype = rng.choice(
            ["|O", "|O8", "<c8", "<c16", "|V8", "<U4", "|S3", "<M8[s]", "<f4", "<i8", "|b1", ">f8", "x"]
        )
        shape = [int(d) for d in rng.integers(-2, 40, int(rng.integers(0, 4)))]
        return raw_array(str(dtype), shape, rng.bytes(int(rng.integers(0, 400))))
    if kind == 6:
        return [_random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 4)))]
    if kind == 7:
        return {
            b"__npgeneric__": True,
            b"data": _random_value(rng, depth + 1),
            b"dtype": str(rng.choice(["|O", "<f4", "<i2", "<c8"])),
        }
    return {str(i): _random_value(rng, depth + 1) for i in range(int(rng.integers(0, 4)))}


def fuzz_payloads(n: int, seed: int = 0) -> list[bytes]:
    """Random bytes, mutated good frames (flips, cuts, insertions) and random structures at the request keys."""
    rng = np.random.default_rng(seed)
    good = msgpack_numpy.packb(good_obs())
    keys = ["observation/image", "observation/state", "prompt", "reset", "noise", "executed_steps"]
    out = []
    for i in range(n):
        kind = i % 4
        if kind == 0:
            out.append(rng.bytes(int(rng.integers(0, 300))))
        elif kind == 1:
            data = bytearray(good)
            for pos in rng.integers(0, len(data), int(rng.integers(1, 6))):
                data[pos] ^= 1 << int(rng.integers(0, 8))
            out.append(bytes(data))
        elif kind == 2:
            cut = bytearray(good[: int(rng.integers(0, len(good)))])
            cut[len(cut) // 2 : len(cut) // 2] = rng.bytes(int(rng.integers(0, 20)))
            out.append(bytes(cut))
        else:
            obs = dict(msgpack_numpy.unpackb(good))
            for key in rng.choice(keys, int(rng.integers(1, 4)), replace=False):
                obs[str(key)] = _random_value(rng)
            out.append(msgpack.packb(obs, default=msgpack_numpy.pack_array))
    return out


def test_fuzzed_frames_never_stop_the_server(server):
    payloads = fuzz_payloads(1200)
    answered = 0
    with websockets.sync.client.connect(server.url, compression=None, max_size=None) as ws:
        ws.recv()
        for start in range(0, len(payloads), 100):
            for payload in payloads[start : start + 100]:
                reply = _ask(ws, payload)
                assert isinstance(reply, (str, bytes))
                answered += 1
            check = msgpack_numpy.unpackb(_ask(ws, msgpack_numpy.packb(good_obs(float(start)))))
            assert np.allclose(check["actions"], start + 24.0)  # a good request is answered after each batch
    assert answered == 1200 and server.server.errors > 1000  # nearly all fuzz frames are bad requests


class HostileServer:
    """A websocket server on 127.0.0.1 that sends a valid metadata frame, then `reply` for every request."""

    def __init__(self, reply: bytes, metadata: bytes | None = None):
        self.reply = reply
        self.metadata = metadata or msgpack_numpy.packb({"action_dim": 2, "chunk_size": 3})
        self.port = 0
        self._ready = threading.Event()
        self._loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(
            target=lambda: self._loop.run_until_complete(self._main()), daemon=True
        )

    async def _handler(self, ws):
        await ws.send(self.metadata)
        async for _ in ws:
            await ws.send(self.reply)

    async def _main(self):
        self._stop = asyncio.Event()
        async with websockets.asyncio.server.serve(self._handler, "127.0.0.1", 0) as srv:
            self.port = srv.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def __enter__(self):
        self._thread.start()
        assert self._ready.wait(10)
        return self

    def __exit__(self, *exc):
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)


@pytest.mark.parametrize("name", ["object state", "complex", "short buffer"])
def test_the_client_adapter_refuses_hostile_replies(name):
    reply = msgpack.packb({"actions": _hostile_field(name)})
    with HostileServer(reply) as hostile:
        policy = OpenPIChunkPolicy(host="127.0.0.1", port=hostile.port)
        with pytest.raises(wire.WireError):
            policy.sample_chunks(np.zeros((1, 8, 8, 3), np.uint8), np.zeros((1, 3), np.float32), ["a"])


def _hostile_field(name: str) -> dict:
    return {
        "object state": raw_array("|O", [400], bytes(3200)),
        "complex": raw_array("<c8", [3, 2], bytes(48)),
        "short buffer": raw_array("<f4", [3000, 2], bytes(24)),
    }[name]


def test_the_client_adapter_refuses_non_finite_actions_and_hostile_metadata():
    nan_reply = wire.packb({"actions": np.full((3, 2), np.nan, np.float32)})
    with HostileServer(nan_reply) as hostile:
        policy = OpenPIChunkPolicy(host="127.0.0.1", port=hostile.port)
        with pytest.raises(ValueError, match="non-finite"):
            policy.sample_chunks(np.zeros((1, 8, 8, 3), np.uint8), np.zeros((1, 3), np.float32), ["a"])
    hostile_metadata = msgpack.packb({"action_dim": raw_array("|O", [1], bytes(8))})
    with HostileServer(b"", metadata=hostile_metadata) as hostile, pytest.raises(wire.WireError):
        SafeWebsocketClient(host="127.0.0.1", port=hostile.port)
