"""Boot-time VLM rephrasing against a loopback chat-completions server (no network beyond 127.0.0.1)."""

from __future__ import annotations

import base64
import hashlib
import io
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from cover.rephrase.boot import FixedRephrases, boot, compose_set, normalise
from cover.rephrase.prompts import PROMPT_VERSION, SYSTEM_PROMPT, USER_PROMPT_TEMPLATE, user_prompt
from cover.rephrase.vlm import VLMConfig, VLMRephraser, cache_key, parse_rephrases, png_bytes

PAPER = Path("/work/shared/paper/cover-vla-paper.tex")
# sha256 of the two verbatim blocks of the paper's appendix "VLM Prompts for Rephrase Generation".
SYSTEM_SHA = "a1bb1591350a84c8cd4a257260c5eee78ef6a5ebf83f39e9c56b5ee2846a9453"
USER_SHA = "644e75b5fc991c05752aa41ee978cf62581d8442cd90aa7693b2766878bba060"

GOOD_REPLY = """The image shows a wooden table with a green zucchini and a blue patterned towel.
The instruction means moving the zucchini onto the towel.
Original: zucchini, towel as many as possible potential replacements: squash, cloth, fabric
Original: put as many as possible potential replacements: place, set, lay

Original Instruction:
put the zucchini on the towel

**Reworded Instructions:**
1. Place the green squash on the blue cloth.
2. "Set the zucchini onto the patterned towel",
3. **Lay the green vegetable on the fabric.**
4. put the zucchini on the towel
5. Place the green squash on the blue cloth!

Important: the rephrases avoid adverbs.
"""


class FakeVLM:
    """A loopback chat-completions endpoint: records requests, replays canned replies."""

    def __init__(self, replies: list[object]):
        self.replies = list(
            replies
        )  # str -> 200 with that content; int -> that HTTP status; float -> sleep s
        self.requests: list[dict] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # keep test output quiet
                pass

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append({"path": self.path, "body": body})
                reply = outer.replies.pop(0) if outer.replies else "1. fallback reply"
                if isinstance(reply, float):
                    time.sleep(reply)
                    reply = GOOD_REPLY
                if isinstance(reply, int):
                    self.send_response(reply)
                    self.send_header("Content-Type", "application/json")
                    self.end_headers()
                    self.wfile.write(b'{"error": {"message": "boom"}}')
                    return
                data = json.dumps(
                    {
                        "id": "cmpl-1",
                        "object": "chat.completion",
                        "created": 0,
                        "model": body["model"],
                        "choices": [
                            {
                                "index": 0,
                                "message": {"role": "assistant", "content": reply},
                                "finish_reason": "stop",
                            }
                        ],
                    }
                ).encode()
                try:
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the client timed out first
                    pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.base_url = f"http://127.0.0.1:{self.server.server_address[1]}/v1"

    def close(self):
        self.server.shutdown()
        self.server.server_close()


class Offline:
    def __init__(self):
        self.calls = 0

    def candidates(self, instruction: str, n: int) -> list[str]:
        self.calls += 1
        return [f"offline rephrase {i} of {instruction}" for i in range(n)]


@pytest.fixture
def image():
    return (np.arange(16 * 20 * 3) % 251).astype(np.uint8).reshape(16, 20, 3)


def make(fake: FakeVLM, tmp_path: Path, **overrides) -> tuple[VLMRephraser, Offline]:
    cfg = dict(
        base_url=fake.base_url,
        model="test-vlm",
        api_key_env="COVER_TEST_KEY_UNSET",
        timeout_s=5.0,
        max_retries=0,
        cache_dir=str(tmp_path / "cache"),
    )
    cfg.update(overrides)
    offline = Offline()
    return VLMRephraser(VLMConfig(**cfg), fallback=offline), offline


def test_prompts_are_the_papers_verbatim_blocks():
    assert hashlib.sha256(SYSTEM_PROMPT.encode()).hexdigest() == SYSTEM_SHA
    assert hashlib.sha256(USER_PROMPT_TEMPLATE.encode()).hexdigest() == USER_SHA
    if PAPER.exists():  # cross-check against the source text when the paper is at hand
        blocks = PAPER.read_text().split("\\begin{verbatim}\n")[1:3]
        assert [b.split("\n\\end{verbatim}")[0] for b in blocks] == [SYSTEM_PROMPT, USER_PROMPT_TEMPLATE]
    filled = user_prompt("put {x} on plate", 7)
    assert filled.startswith('Given the original instruction: "put {x} on plate", and the appended image, \n')
    assert "generate 7 reworded instructions" in filled and "7. <Alternative phrasing 7>" in filled
    assert "{batch_number}" not in filled and "{instruction}" not in filled


def test_png_encoder_round_trips(image):
    from PIL import Image

    decoded = np.asarray(Image.open(io.BytesIO(png_bytes(image))))
    assert np.array_equal(decoded, image)


def test_parse_takes_the_list_under_the_last_heading():
    items = parse_rephrases(GOOD_REPLY)
    assert items[:3] == [
        "Place the green squash on the blue cloth.",
        "Set the zucchini onto the patterned towel",
        "Lay the green vegetable on the fabric.",
    ]
    assert len(items) == 5
    # Without a heading, the last numbered block wins (the guideline echo above it is ignored).
    assert parse_rephrases("Guidelines:\n1. be short\n2. be clear\n\nAnswer:\n1) Put A\n2) Set A") == [
        "Put A",
        "Set A",
    ]
    assert parse_rephrases("I cannot help with that.") == []
    assert parse_rephrases("Reworded Instructions:\n1. <Alternative phrasing 1>\n...") == []


def test_dedupe_is_case_and_punctuation_insensitive():
    assert normalise("  Put the CUP, on the plate! ") == "put the cup on the plate"
    out = compose_set(
        "put cup on plate", ["Put cup on plate.", "place the cup", "Place the cup!", "", "set cup"], 3
    )
    assert out == ["put cup on plate", "place the cup", "set cup"]


def test_vlm_call_sends_the_prompts_verbatim_with_the_image(tmp_path, image):
    fake = FakeVLM([GOOD_REPLY])
    try:
        rephraser, offline = make(fake, tmp_path)
        out = rephraser.rephrase_set("put the zucchini on the towel", 4, image)
    finally:
        fake.close()
    assert out == [
        "put the zucchini on the towel",
        "Place the green squash on the blue cloth.",
        "Set the zucchini onto the patterned towel",
        "Lay the green vegetable on the fabric.",
    ]
    assert offline.calls == 0 and len(fake.requests) == 1
    req = fake.requests[0]
    assert req["path"] == "/v1/chat/completions" and req["body"]["model"] == "test-vlm"
    system, user = req["body"]["messages"]
    assert system == {"role": "system", "content": SYSTEM_PROMPT}
    assert user["role"] == "user"
    text, img = user["content"]
    assert text == {
        "type": "text",
        "text": USER_PROMPT_TEMPLATE.replace("{instruction}", "put the zucchini on the towel").replace(
            "{batch_number}", "3"
        ),
    }
    url = img["image_url"]["url"]
    assert url.startswith("data:image/png;base64,")
    assert base64.b64decode(url.split(",", 1)[1]) == png_bytes(image)


def test_second_boot_hits_the_cache_and_makes_no_call(tmp_path, image):
    fake = FakeVLM([GOOD_REPLY])
    try:
        first, _ = make(fake, tmp_path)
        a = first.rephrase_set("put the zucchini on the towel", 4, image)
        second, offline = make(fake, tmp_path)
        b = second.rephrase_set("put the zucchini on the towel", 4, image)
        assert a == b and second.calls == 0 and offline.calls == 0 and len(fake.requests) == 1
        # A different image, K or model is a different key and calls again.
        assert cache_key("x", image, "m", 4) != cache_key("x", image[::-1].copy(), "m", 4)
        assert cache_key("x", image, "m", 4) != cache_key("x", image, "m", 5)
        assert cache_key("x", image, "m", 4) != cache_key("x", image, "m2", 4)
        entry = json.loads(next((tmp_path / "cache").glob("*.json")).read_text())
        assert entry["prompt_version"] == PROMPT_VERSION and entry["rephrases"] == a
    finally:
        fake.close()


def test_short_reply_is_topped_up_offline(tmp_path, image):
    fake = FakeVLM(
        ["Reworded Instructions:\n1. Place the squash on the cloth.\n2. place the squash on the cloth"]
    )
    try:
        rephraser, offline = make(fake, tmp_path)
        out = rephraser.rephrase_set("put the zucchini on the towel", 5, image)
    finally:
        fake.close()
    assert out[:2] == ["put the zucchini on the towel", "Place the squash on the cloth."]
    assert out[2:] == [f"offline rephrase {i} of put the zucchini on the towel" for i in range(3)]
    assert offline.calls == 1


def test_malformed_reply_is_re_asked_then_topped_up(tmp_path):
    fake = FakeVLM(["no list here", "still nothing"])
    try:
        rephraser, offline = make(fake, tmp_path, reply_attempts=2)
        out = rephraser.rephrase_set("stack the blocks", 3)
    finally:
        fake.close()
    assert len(fake.requests) == 2 and rephraser.calls == 2
    assert out == [
        "stack the blocks",
        "offline rephrase 0 of stack the blocks",
        "offline rephrase 1 of stack the blocks",
    ]
    assert len(fake.requests[0]["body"]["messages"][1]["content"]) == 1  # no image part without an image


def test_server_error_is_retried_by_the_client(tmp_path):
    fake = FakeVLM([503, GOOD_REPLY])
    try:
        rephraser, offline = make(fake, tmp_path, max_retries=1)
        out = rephraser.rephrase_set("put the zucchini on the towel", 2)
    finally:
        fake.close()
    assert len(fake.requests) == 2 and offline.calls == 0
    assert out == ["put the zucchini on the towel", "Place the green squash on the blue cloth."]


def test_timeout_falls_back_offline_and_is_not_cached(tmp_path):
    fake = FakeVLM([1.5, 1.5])
    try:
        rephraser, offline = make(fake, tmp_path, timeout_s=0.2, max_retries=0)
        start = time.perf_counter()
        out = rephraser.rephrase_set("put carrot on plate", 3)
        assert time.perf_counter() - start < 1.4
    finally:
        fake.close()
    assert out == [
        "put carrot on plate",
        "offline rephrase 0 of put carrot on plate",
        "offline rephrase 1 of put carrot on plate",
    ]
    assert offline.calls == 1
    assert not list((tmp_path / "cache").glob("*.json"))


def test_no_endpoint_uses_the_offline_rephraser_without_network(tmp_path, monkeypatch):
    monkeypatch.delenv("COVER_TEST_KEY_UNSET", raising=False)
    offline = Offline()
    rephraser = VLMRephraser(
        VLMConfig(api_key_env="COVER_TEST_KEY_UNSET", cache_dir=str(tmp_path)), fallback=offline
    )
    out = rephraser.rephrase_set("put carrot on plate", 3)
    assert rephraser.calls == 0 and offline.calls == 1 and out[0] == "put carrot on plate" and len(out) == 3
    assert VLMRephraser(VLMConfig.offline(), fallback=offline).rephrase_set("a b", 1) == ["a b"]


class RecordingVerifier:
    def __init__(self):
        self.cached: list[str] = []

    def cache_texts(self, texts):
        self.cached.extend(texts)


def test_boot_caches_verifier_texts_and_keeps_the_instruction_first():
    verifier = RecordingVerifier()
    result = boot(
        "put carrot on plate",
        FixedRephrases(["place the carrot on the dish", "Put carrot on plate."]),
        8,
        verifier=verifier,
    )
    assert result.rephrases == ["put carrot on plate", "place the carrot on the dish"]
    assert verifier.cached == result.rephrases and result.texts_cached and result.latency_s >= 0
    with pytest.raises(KeyError, match="no fixed rephrases"):
        FixedRephrases({"a": ["b"]}).rephrase_set("c", 2)
