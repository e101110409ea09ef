"""One session per connection: robots do not see each other's history, RNG or resets; h_t holds only executed
steps; boot-time rephrasing (a VLM on 127.0.0.1) never holds the other robots' inference."""

from __future__ import annotations

import json
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import torch
from openpi_client.websocket_client_policy import WebsocketClientPolicy

from cover.inference.verified import VerifiedPolicy, VerifyConfig
from cover.rephrase.boot import FixedRephrases
from cover.rephrase.vlm import VLMConfig, VLMRephraser
from cover.serving.server import ServeConfig, start_server
from cover.serving.sessions import VerifiedSessions
from cover.types import ActionSpec

T, A, C = 3, 2, 4  # chunk, action dim, verifier history


class NoisePolicy:
    """chunk = noise + len(instruction): deterministic in the noise, different per rephrase."""

    action_dim, chunk_size, state_dim = A, T, 3

    def sample_chunks(self, images, states, instructions, noise=None, generator=None):
        return noise + torch.tensor([float(len(t)) for t in instructions])[:, None, None]

    def reset(self):
        pass


class HistoryVerifier:
    """Scores -|mean(chunk) - mean(executed history)|: the choice depends on h_t; records what it was given."""

    config = type("C", (), {"actions": ActionSpec(dim=A, history=C, chunk=T)})()

    def __init__(self):
        self.histories: list[tuple[torch.Tensor, torch.Tensor]] = []

    def cache_texts(self, texts):
        pass

    def encode_context(self, images, instructions):
        return torch.zeros(1, 2)

    def encode_actions(self, histories, chunks, history_mask, chunk_mask=None):
        self.histories.append((histories[0].clone(), history_mask[0].clone()))
        real = history_mask[..., None].float()
        past = (histories * real).sum((1, 2)) / (real.sum((1, 2)) * A).clamp_min(1)
        return torch.stack([chunks.mean((1, 2)) - past, torch.zeros(len(chunks))], -1)

    def score(self, context, actions):
        return -actions[..., 0].abs()


def obs(prompt: str, step: int, **extra) -> dict:
    return {
        "observation/image": np.full((8, 8, 3), step, np.uint8),
        "observation/state": np.array([step, 0.0, 0.0], np.float32),
        "prompt": prompt,
        **extra,
    }


def sessions(verifier=None, **verify) -> VerifiedSessions:
    cfg = VerifyConfig(**{"num_rephrases": 2, "num_samples": 3, **verify})
    return VerifiedSessions(
        NoisePolicy(), verifier or HistoryVerifier(), cfg, FixedRephrases(["move it over there please"])
    )


def run(client, prompt: str, steps: range) -> list[np.ndarray]:
    return [client.infer(obs(prompt, s))["actions"] for s in steps]


PA, PB = "put the cup on the plate", "stack the blocks"


def test_two_interleaved_clients_get_exactly_what_each_gets_alone():
    factory = sessions()
    with start_server(factory, ServeConfig(port=0)) as handle:
        connect = lambda: WebsocketClientPolicy(host="127.0.0.1", port=handle.port)  # noqa: E731
        alone_a = run(connect(), PA, range(6))
        alone_b = run(connect(), PB, range(10, 16))
        a, b = connect(), connect()
        mixed_a, mixed_b = [], []
        for i in range(6):
            mixed_a.append(a.infer(obs(PA, i))["actions"])
            mixed_b.append(b.infer(obs(PB, 10 + i))["actions"])
        assert all(np.array_equal(x, y) for x, y in zip(alone_a, mixed_a))  # bit for bit
        assert all(np.array_equal(x, y) for x, y in zip(alone_b, mixed_b))
        # Another robot connecting (reset on connect) and resetting mid-episode does not touch A's session.
        a, again = connect(), []
        for i in range(6):
            again.append(a.infer(obs(PA, i))["actions"])
            if i == 2:
                b = connect()
            if i >= 3:
                b.infer({**obs(PB, 10 + i), "reset": True})
        assert all(np.array_equal(x, y) for x, y in zip(alone_a, again))
    # The same interleaving through ONE shared agent (the old behaviour) does change what A gets.
    shared = VerifiedPolicy(NoisePolicy(), HistoryVerifier(), factory.config, FixedRephrases(["move it"]))
    with start_server(shared, ServeConfig(port=0)) as handle:
        a = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        b = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        shared_a = []
        for i in range(6):
            shared_a.append(a.infer(obs(PA, i))["actions"])
            b.infer(obs(PB, 10 + i))
    assert not all(np.array_equal(x, y) for x, y in zip(alone_a, shared_a))
    factory.close()


def test_history_holds_only_the_executed_steps():
    verifier = HistoryVerifier()
    factory = sessions(verifier, num_rephrases=1, num_samples=2)
    with start_server(factory, ServeConfig(port=0)) as handle:
        client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        c1 = client.infer(obs("go", 1))["actions"]
        c2 = client.infer(obs("go", 2, executed_steps=2))["actions"]
        client.infer(obs("go", 3))
        c4 = client.infer(obs("go", 4, executed_steps=0))["actions"]
        with pytest.raises(RuntimeError, match=r"executed_steps.*\[0, 3\]"):
            client.infer(obs("go", 5, executed_steps=7))
        client.infer(obs("go", 6, executed_steps=1))
    factory.close()
    # encode_actions runs once per answered request: 1, 2, 3, 4 and 6
    (_, m1), (h2, m2), (h3, m3), (h4, m4), (h6, m6) = verifier.histories
    assert not m1.any()
    assert m2.tolist() == [False, False, True, True] and torch.equal(h2[2:], torch.tensor(c1[:2]))
    expected3 = np.concatenate([c1[:2], c2])[-C:]  # no field: all of c2 ran
    assert m3.all() and torch.equal(h3, torch.tensor(expected3))
    assert m4.all() and torch.equal(h4, h3)  # executed_steps=0: none of c3 ran
    # the refused request changed nothing; then one step of c4 (the last chunk returned) ran
    assert m6.all() and torch.equal(h6, torch.tensor(np.concatenate([expected3, c4[:1]])[-C:]))


def test_a_refused_chunk_counts_as_not_executed():
    verifier = HistoryVerifier()
    factory = sessions(verifier, num_rephrases=1, num_samples=2)
    with start_server(factory, ServeConfig(port=0, action_high=(50.0,))) as handle:
        client = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        with pytest.raises(RuntimeError, match="above the allowed range"):
            client.infer(obs("x" * 80, 1))  # chunk ≈ 80 > 50: refused by the output guard
        client.infer(obs("go", 2))
    factory.close()
    assert not verifier.histories[-1][1].any()  # the refused chunk never entered h_t


class StubVLM:
    """An OpenAI-compatible chat endpoint on 127.0.0.1: answers at once, or hangs for instructions with "hang"."""

    def __init__(self):
        self.calls: list[str] = []
        self.hanging = threading.Event()  # set once a hanging request arrived
        self.release = threading.Event()
        stub = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"])).decode()
                text = json.loads(body)["messages"][1]["content"][0]["text"]
                stub.calls.append(text)
                if "hang" in text:
                    stub.hanging.set()
                    stub.release.wait(20)  # bounded: the test releases it
                reply = "Reworded Instructions:\n1. place that thing over there\n2. move the item across"
                payload = json.dumps(
                    {
                        "id": "x",
                        "object": "chat.completion",
                        "created": 0,
                        "model": "stub",
                        "choices": [
                            {
                                "index": 0,
                                "message": {"role": "assistant", "content": reply},
                                "finish_reason": "stop",
                            }
                        ],
                    }
                ).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(payload)))
                self.end_headers()
                self.wfile.write(payload)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self):
        self.release.set()
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def stub_vlm():
    stub = StubVLM()
    try:
        yield stub
    finally:
        stub.close()


def vlm_sessions(stub: StubVLM, boot_timeout_s: float) -> VerifiedSessions:
    vlm = VLMRephraser(
        VLMConfig(
            base_url=stub.url, model="stub", cache_dir=None, timeout_s=10, max_retries=0, reply_attempts=1
        )
    )
    return VerifiedSessions(
        NoisePolicy(), HistoryVerifier(), VerifyConfig(num_rephrases=3, num_samples=2), vlm, boot_timeout_s
    )


def test_a_hanging_vlm_does_not_delay_another_robot(stub_vlm):
    factory = vlm_sessions(stub_vlm, boot_timeout_s=3.0)
    with start_server(factory, ServeConfig(port=0)) as handle:
        b = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        assert b.infer(obs("put the cup on the plate", 0))["rephrase"]  # B boots with a VLM answer
        alone = []
        for i in range(10):
            start = time.perf_counter()
            b.infer(obs("put the cup on the plate", i))
            alone.append(time.perf_counter() - start)
        a = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        with ThreadPoolExecutor(1) as pool:
            started = time.perf_counter()
            a_reply = pool.submit(a.infer, obs("hang the towel on the rack", 0))
            assert stub_vlm.hanging.wait(10)  # A's boot is now stuck in the VLM
            during = []
            for i in range(10):
                start = time.perf_counter()
                b.infer(obs("put the cup on the plate", i))
                during.append(time.perf_counter() - start)
            assert not a_reply.done()  # A really was still waiting while B was served
            a_out = a_reply.result(timeout=20)
            a_wait = time.perf_counter() - started
    factory.close()
    assert max(during) < max(alone) + 0.5  # B never waited for A's VLM (which hung for 3 s)
    assert 3.0 <= a_wait < 6.0  # A waited for its boot at most boot_timeout_s, then got the offline set
    assert np.isfinite(a_out["actions"]).all()


def test_rephrases_are_made_once_per_instruction_and_episode(stub_vlm):
    factory = vlm_sessions(stub_vlm, boot_timeout_s=5.0)
    with start_server(factory, ServeConfig(port=0)) as handle:
        a = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        b = WebsocketClientPolicy(host="127.0.0.1", port=handle.port)
        for i in range(10):  # two robots alternating, a new camera frame every request
            a.infer(obs("put the cup on the plate", i))
            b.infer(obs("stack the blocks", i))
        assert len(stub_vlm.calls) == 2
        a.infer(obs("stack the blocks", 20))
        a.infer(obs("put the cup on the plate", 21))  # back to an instruction this episode already has
        assert len(stub_vlm.calls) == 3
        a.infer({**obs("put the cup on the plate", 22), "reset": True})  # a new episode asks again
        assert len(stub_vlm.calls) == 4
    factory.close()
