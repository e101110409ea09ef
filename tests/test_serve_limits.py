"""Request limits, the connection cap and idle timeout, the output guard, and the bounded text cache."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from cover.inference.verified import VerifyConfig
from cover.serving.server import ServeConfig, check_actions, start_server
from cover.serving.sessions import VerifiedSessions
from cover.verifier import TextFeatureCache


class EchoAgent:
    """actions = state sum + prompt length; `fill` overrides every action (e.g. NaN)."""

    def __init__(self, fill: float | None = None, state_dim: int | None = 3):
        self.fill = fill
        self.metadata = {"action_dim": 2, "chunk_size": 4, **({"state_dim": state_dim} if state_dim else {})}

    def infer(self, obs):
        value = float(np.asarray(obs["observation/state"]).sum()) + len(obs["prompt"])
        return {"actions": np.full((4, 2), value if self.fill is None else self.fill, np.float32)}

    def reset(self):
        pass


def good_obs(value: float = 1.0, side: int = 8, prompt: str = "put the cup on the plate", state_dim: int = 3):
    state = np.zeros(state_dim, np.float32)
    state[0] = value
    return {
        "observation/image": np.zeros((side, side, 3), np.uint8),
        "observation/state": state,
        "prompt": prompt,
    }


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (good_obs(side=65), "at most 64 px"),
        (good_obs(prompt="x" * 101), "at most 100"),
        (good_obs(state_dim=5), "takes 3"),
        ({**good_obs(), "observation/image": np.zeros((8, 8), np.uint8)}, "(H, W, 3) uint8"),
    ],
)
def test_requests_over_a_limit_get_a_clear_error_and_the_session_survives(bad, message):
    config = ServeConfig(port=0, max_image_side=64, max_prompt_chars=100)
    with start_server(EchoAgent(), config) as handle:
        client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        assert client.get_server_metadata()["state_dim"] == 3  # the limits are advertised
        with pytest.raises(RuntimeError, match=message.replace("(", r"\(").replace(")", r"\)")):
            client.infer(bad)
        assert np.allclose(client.infer(good_obs(2.0, side=64, prompt="x" * 100))["actions"], 102.0)


def test_connection_cap_refuses_extra_robots_until_one_leaves():
    with start_server(EchoAgent(), ServeConfig(port=0, max_connections=2)) as handle:
        first = websockets.sync.client.connect(handle.url, compression=None)
        second = websockets.sync.client.connect(handle.url, compression=None)
        first.recv(), second.recv()
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            websockets.sync.client.connect(handle.url, compression=None, open_timeout=5)
        assert refused.value.response.status_code == 503 and b"cap is 2" in refused.value.response.body
        first.close()
        deadline = time.monotonic() + 5
        while handle.server.connections >= 2 and time.monotonic() < deadline:
            time.sleep(0.01)
        third = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        assert np.allclose(third.infer(good_obs(1.0))["actions"], 25.0)
        second.close()


def test_idle_connections_are_closed():
    with start_server(EchoAgent(), ServeConfig(port=0, idle_timeout_s=0.3)) as handle:
        ws = websockets.sync.client.connect(handle.url, compression=None)
        ws.recv()
        ws.send(msgpack_numpy.packb(good_obs()))
        ws.recv()  # a request resets the idle clock
        start = time.monotonic()
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            ws.recv(timeout=5)
        assert 0.25 < time.monotonic() - start < 3.0
        assert closed.value.rcvd.code == 1000 and "idle" in closed.value.rcvd.reason


def test_non_finite_actions_are_an_error_frame_never_a_success():
    with start_server(EchoAgent(fill=float("nan")), ServeConfig(port=0)) as handle:
        client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        for _ in range(2):  # and the server keeps answering
            with pytest.raises(RuntimeError, match="RefusedActions: agent returned non-finite actions"):
                client.infer(good_obs())
        assert handle.server.errors == 2


class NaNPolicy:
    """A base policy whose checkpoint statistics are broken: every chunk is NaN."""

    action_dim, chunk_size, state_dim = 2, 3, 3

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        return torch.full((len(instructions), 3, 2), float("nan"))

    def reset(self):
        pass


def test_a_nan_producing_policy_served_in_base_mode_gets_an_error_frame():
    factory = VerifiedSessions(NaNPolicy(), None, VerifyConfig(mode="base"))
    with start_server(factory, ServeConfig(port=0)) as handle:
        client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        with pytest.raises(RuntimeError, match="non-finite actions"):
            client.infer(good_obs())
    factory.close()


def test_the_output_guard_checks_per_dimension_bounds():
    low, high = np.array([-1.0, 0.0]), np.array([1.0, 1.0])
    assert np.array_equal(check_actions([[0.5, 0.0], [-1.0, 1.0]], low, high), [[0.5, 0.0], [-1.0, 1.0]])
    with pytest.raises(ValueError, match=r"below the allowed range at \(1, 1\): -0.01"):
        check_actions([[0.5, 0.0], [0.0, -0.01]], low, high)
    with pytest.raises(ValueError, match=r"above the allowed range at \(0, 0\): 1.5"):
        check_actions([[1.5, 0.0]], low, high)
    with pytest.raises(ValueError, match=r"non-finite actions \(1 of 2 values, first at \(1,\)\)"):
        check_actions([0.0, float("inf")])
    with pytest.raises(ValueError, match="exceeds action_high"):
        ServeConfig(action_low=(1.0,), action_high=(0.0,))


class CountingBackbone:
    """Text features = the text's length in every dim; counts how many texts it encoded."""

    device = torch.device("cpu")

    def __init__(self):
        self.encoded = 0

    def encode_texts(self, texts):
        self.encoded += len(texts)
        tokens = torch.stack([torch.full((3, 4), float(len(t))) for t in texts])
        return tokens, torch.ones(len(texts), 3, dtype=torch.bool)


def test_text_feature_cache_is_lru_bounded():
    backbone, cache = CountingBackbone(), TextFeatureCache(max_entries=3)
    cache.add(backbone, ["a", "bb", "ccc"])
    cache.lookup(backbone, ["a"])  # "a" is now the most recently used
    cache.add(backbone, ["dddd"])  # evicts "bb", the least recently used
    assert len(cache) == 3 and "bb" not in cache and all(t in cache for t in ("a", "ccc", "dddd"))
    encoded = backbone.encoded
    tokens, _ = cache.lookup(backbone, ["bb", "a"])  # an evicted text is recomputed, not stored
    assert backbone.encoded == encoded + 1 and "bb" not in cache
    assert torch.equal(tokens[:, 0, 0], torch.tensor([2.0, 1.0]))
    for i in range(50):
        cache.add(backbone, [f"prompt {i}"])
    assert len(cache) == 3
