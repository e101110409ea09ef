"""The openpi-protocol server: stock openpi client round trips, concurrency, bad requests, health, adapter."""

from __future__ import annotations

import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
import torch
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from cover.inference.verified import VerifiedPolicy, VerifyConfig
from cover.policies.openpi import OpenPIChunkPolicy
from cover.serving.server import ServeConfig, start_server
from cover.types import ActionSpec


class EchoAgent:
    """Actions encode the request (state sum, prompt length), so each client can check its own answer."""

    def __init__(self, delay_s: float = 0.0):
        self.delay_s = delay_s
        self.calls = 0
        self.resets = 0
        self.keys: list[set] = []
        self.lock = threading.Lock()

    def infer(self, obs):
        with self.lock:
            self.calls += 1
            self.keys.append(set(obs))
        if self.delay_s:
            time.sleep(self.delay_s)
        state = np.asarray(obs["observation/state"], np.float32)
        value = float(state.sum()) + len(obs["prompt"])
        return {
            "actions": np.full((4, 2), value, np.float32),
            "prompt_seen": obs["prompt"],
            "t": torch.ones(2),
        }

    def reset(self):
        self.resets += 1

    @property
    def metadata(self):
        return {"agent": "echo", "action_dim": 2, "chunk_size": 4}


def good_obs(value: float = 1.0, prompt: str = "put the cup on the plate") -> dict:
    return {
        "observation/image": np.zeros((8, 8, 3), np.uint8),
        "observation/state": np.array([value, 0.0, 0.0], np.float32),
        "prompt": prompt,
    }


@pytest.fixture
def server():
    agent = EchoAgent()
    handle = start_server(agent, ServeConfig(port=0, max_size=256 * 1024))
    try:
        yield handle, agent
    finally:
        handle.stop()


def test_stock_openpi_client_round_trip(server):
    handle, _ = server
    client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
    assert client.get_server_metadata() == {
        "agent": "echo",
        "action_dim": 2,
        "chunk_size": 4,
        "accepts_reset": True,
        "max_image_side": 1024,
        "max_prompt_chars": 1000,
    }
    out = client.infer(good_obs(2.0))
    assert out["actions"].shape == (4, 2) and out["actions"].dtype == np.float32
    assert np.allclose(out["actions"], 2.0 + len("put the cup on the plate"))
    assert out["prompt_seen"] == "put the cup on the plate"
    assert np.allclose(out["t"], 1.0)  # tensors in results are sent as numpy arrays
    assert out["server_timing"]["infer_ms"] >= 0 and "prev_total_ms" not in out["server_timing"]
    assert client.infer(good_obs())["server_timing"]["prev_total_ms"] >= 0
    assert handle.url.startswith("ws://127.0.0.1:")


def test_eight_concurrent_clients_get_their_own_answers():
    agent = EchoAgent(delay_s=0.005)
    with start_server(agent, ServeConfig(port=0)) as handle:

        def session(i: int) -> list[bool]:
            client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
            ok = []
            for r in range(5):
                out = client.infer(good_obs(float(i * 10 + r), prompt="x" * (i + 1)))
                ok.append(
                    bool(np.allclose(out["actions"], i * 10 + r + i + 1))
                    and out["prompt_seen"] == "x" * (i + 1)
                )
            return ok

        with ThreadPoolExecutor(8) as pool:
            results = list(pool.map(session, range(8)))
    assert all(all(r) and len(r) == 5 for r in results)
    assert agent.calls == 40


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda o: o.pop("observation/state"), "missing 'observation/state'"),
        (lambda o: o.__setitem__("observation/image", np.zeros((8, 8, 3), np.float32)), "uint8"),
        (lambda o: o.__setitem__("prompt", ""), "non-empty string"),
        (lambda o: o.__setitem__("observation/state", np.array([np.nan], np.float32)), "finite"),
    ],
)
def test_invalid_observations_get_an_error_frame_and_the_connection_survives(server, mutate, message):
    handle, agent = server
    client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
    bad = good_obs()
    mutate(bad)
    with pytest.raises(RuntimeError, match="Error in inference server") as err:
        client.infer(bad)
    assert message in str(err.value) and "Traceback" in str(err.value)
    assert np.allclose(client.infer(good_obs(3.0))["actions"], 3.0 + 24)  # same connection still served
    assert agent.calls == 1


def test_garbage_bytes_text_frames_and_non_dicts_are_rejected(server):
    handle, _ = server
    with websockets.sync.client.connect(handle.url, compression=None, max_size=None) as ws:
        assert msgpack_numpy.unpackb(ws.recv())["agent"] == "echo"
        for payload in (
            b"\xc1\xff\x00garbage",
            "hello",
            msgpack_numpy.packb([1, 2, 3]),
            msgpack_numpy.packb({1: 2}),
        ):
            ws.send(payload)
            reply = ws.recv()
            assert isinstance(reply, str) and "Traceback" in reply
        ws.send(msgpack_numpy.packb(good_obs(1.0)))
        assert np.allclose(msgpack_numpy.unpackb(ws.recv())["actions"], 25.0)
    assert handle.server.errors == 4


def test_oversized_request_is_refused_and_the_server_keeps_serving(server):
    handle, _ = server
    with websockets.sync.client.connect(handle.url, compression=None, max_size=None) as ws:
        ws.recv()
        huge = good_obs()
        huge["observation/image"] = np.zeros((300, 300, 3), np.uint8)  # 270 KB > max_size 256 KB
        ws.send(msgpack_numpy.packb(huge))
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            ws.recv()
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009  # message too big
    client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
    assert np.allclose(client.infer(good_obs(0.0))["actions"], 24.0)


def test_healthz_returns_200(server):
    handle, _ = server
    with urllib.request.urlopen(f"http://127.0.0.1:{handle.port}/healthz", timeout=5) as resp:
        assert resp.status == 200 and resp.read() == b"OK\n"


class NoisePolicy:
    """Deterministic in the noise: chunk = noise + len(prompt)."""

    action_dim = 2
    chunk_size = 3

    def __init__(self):
        self.calls = 0
        self.resets = 0

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        self.calls += 1
        return noise + torch.tensor([float(len(t)) for t in instructions])[:, None, None]

    def reset(self):
        self.resets += 1


class MeanVerifier:
    """Scores -|mean(chunk)| so the candidate closest to zero wins."""

    config = type("C", (), {"actions": ActionSpec(dim=2, history=2, chunk=3)})()

    def cache_texts(self, texts):
        pass

    def encode_context(self, images, instructions):
        return torch.zeros(1, 2)

    def encode_actions(self, histories, chunks, history_mask, chunk_mask=None):
        return torch.stack([chunks.mean((1, 2)), torch.zeros(len(chunks))], -1)

    def score(self, context, actions):
        return -(actions[..., 0] - context[..., None, 0]).abs()


def test_openpi_adapter_over_a_served_base_policy_is_a_chunk_policy():
    remote = NoisePolicy()
    agent = VerifiedPolicy(remote, None, VerifyConfig(mode="base"))
    with start_server(agent, ServeConfig(port=0)) as handle:
        policy = OpenPIChunkPolicy(port=handle.port, host="127.0.0.1")
        assert (policy.action_dim, policy.chunk_size, policy.noise_key) == (2, 3, "noise")
        noise = torch.randn(4, 3, 2, generator=torch.Generator().manual_seed(0))
        images = torch.zeros(4, 8, 8, 3, dtype=torch.uint8)
        states = torch.zeros(4, 5)
        chunks = policy.sample_chunks(images, states, ["ab", "ab", "abc", "abc"], noise=noise)
        assert chunks.shape == (4, 3, 2) and policy.requests == 4 and remote.calls == 4
        assert torch.allclose(chunks, noise + torch.tensor([2.0, 2.0, 3.0, 3.0])[:, None, None])
        # A local verifier over the remote policy: CoVer on top of a served base model.
        verified = VerifiedPolicy(policy, MeanVerifier(), VerifyConfig(num_rephrases=1, num_samples=6))
        assert remote.resets == 1  # the connection opened an episode
        verified.reset()
        out = verified.infer(
            {
                "observation/image": np.zeros((8, 8, 3), np.uint8),
                "observation/state": np.zeros(5, np.float32),
                "prompt": "a",
            }
        )
        assert policy.requests == 10 and out["scores"].shape == (1, 6)
        assert remote.resets == 2  # verified.reset() reached the server as a "reset" flag
        assert out["j"] == int(np.argmax(out["scores"][0]))
        verified.close()


class BatchedClient:
    def __init__(self):
        self.sent = []

    def get_server_metadata(self):
        return {"action_dim": 2, "action_horizon": 5}

    def infer(self, obs):
        self.sent.append(obs)
        return {"actions": np.ones((len(obs["prompt"]), 5, 2), np.float32)}

    def reset(self):
        pass


def test_openpi_adapter_batched_requests_and_shape_errors():
    client = BatchedClient()
    policy = OpenPIChunkPolicy(client=client, batched=True, chunk_size=3)
    out = policy.sample_chunks(torch.zeros(6, 4, 4, 3, dtype=torch.uint8), torch.zeros(6, 2), ["a"] * 6)
    assert (
        out.shape == (6, 3, 2)
        and len(client.sent) == 1
        and client.sent[0]["observation/image"].shape == (6, 4, 4, 3)
    )
    assert "noise" not in client.sent[0]  # the server does not advertise accepts_noise
    with pytest.raises(ValueError, match="expected"):
        OpenPIChunkPolicy(client=client, batched=False, chunk_size=3).sample_chunks(
            torch.zeros(1, 4, 4, 3, dtype=torch.uint8), torch.zeros(1, 2), ["a"]
        )
    with pytest.raises(ValueError, match="action_dim"):
        OpenPIChunkPolicy(client=type("C", (BatchedClient,), {"get_server_metadata": lambda self: {}})())


def test_connections_and_reset_requests_start_new_episodes(server):
    handle, agent = server
    client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
    client.infer(good_obs())
    assert agent.resets == 1  # reset when the connection opened
    client.infer({**good_obs(), "reset": True})
    assert agent.resets == 2 and "reset" not in agent.keys[-1]
    client.infer(good_obs())
    assert agent.resets == 2
    WebsocketClientPolicy(host="127.0.0.1", port=handle.port).infer(good_obs())
    assert agent.resets == 3
