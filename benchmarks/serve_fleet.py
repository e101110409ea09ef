"""Serving a fleet safely, measured against a real `cover serve` subprocess on 127.0.0.1 (stock openpi client).

The server runs the real path: a FlowPolicy checkpoint ("tiny" preset) + a verifier checkpoint ("debug"
preset), both random-init (latency and memory do not depend on the weights), mode "cover" with K rephrases × M
samples, boot-time rephrasing through an OpenAI-compatible stub VLM on 127.0.0.1 (instant answers with
rephrases unique to each call, or a hang for instructions containing "hang").

  fuzz     N random / mutated msgpack frames plus hostile arrays (object / void / complex dtypes, mis-sized
           buffers); after every 100 a good request must be answered. Crash = the server process died or
           stopped answering.
  fleet    8 clients × 200 requests, concurrent, one prompt per robot: errors and client-side p50 / p95 latency.
  memory   1,000 distinct prompts on one connection (each one a new boot: rephrases + cached text features):
           server RSS every 250 prompts.
  hang     client B's request latency alone, then while client A's boot is stuck in the VLM; A's wait.

    .venv/bin/python benchmarks/serve_fleet.py [--fuzz 2000] [--clients 8] [--requests 200] [--prompts 1000]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import msgpack
import numpy as np
import websockets.sync.client
from openpi_client import msgpack_numpy
from openpi_client.websocket_client_policy import WebsocketClientPolicy


class StubVLM(ThreadingHTTPServer):
    """Chat-completions endpoint: numbered rephrases unique to each call; "hang" instructions wait for release."""

    daemon_threads = True

    def __init__(self) -> None:
        self.calls = 0
        self.release = threading.Event()
        super().__init__(("127.0.0.1", 0), _StubHandler)
        threading.Thread(target=self.serve_forever, daemon=True).start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/v1"


class _StubHandler(BaseHTTPRequestHandler):
    server: StubVLM

    def log_message(self, *args: object) -> None:
        pass

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers["Content-Length"]))
        self.server.calls += 1
        n = self.server.calls
        if b"hang" in body:
            self.server.release.wait(60)
        items = "\n".join(f"{i}. move object {n}-{i} to its goal" for i in range(1, 8))
        message = {"role": "assistant", "content": f"Reworded Instructions:\n{items}"}
        payload = json.dumps(
            {"id": "s", "object": "chat.completion", "created": 0, "model": "stub",
             "choices": [{"index": 0, "message": message, "finish_reason": "stop"}]}
        ).encode()  # fmt: skip
        self.send_response(200)
        self.send_header("Content-Type", "application/json")
        self.send_header("Content-Length", str(len(payload)))
        self.end_headers()
        with contextlib.suppress(BrokenPipeError):  # the hung request's client gave up long ago
            self.wfile.write(payload)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def write_checkpoints(root: Path) -> tuple[Path, Path]:
    from cover.data.windows import ActionStats
    from cover.policies.flow import POLICY_PRESETS, FlowPolicy
    from cover.verifier import Verifier, VerifierConfig

    cfg = POLICY_PRESETS["tiny"]
    stats = ActionStats(np.zeros(cfg.action_dim, np.float32), np.full(cfg.action_dim, 0.05, np.float32))
    states = ActionStats(np.zeros(cfg.state_dim, np.float32), np.ones(cfg.state_dim, np.float32))
    policy = FlowPolicy(cfg, stats, states).save_pretrained(root / "policy")
    return policy, Verifier(VerifierConfig.preset("debug")).save_pretrained(root / "verifier")


def start_server(args: argparse.Namespace, root: Path, vlm: StubVLM) -> tuple[subprocess.Popen, int]:
    policy, verifier = write_checkpoints(root)
    port = free_port()
    cmd = [sys.executable, "-m", "cover", "serve", "--policy", str(policy), "--verifier", str(verifier),
           "--num-rephrases", str(args.k), "--num-samples", str(args.m), "--port", str(port),
           "--vlm-base-url", vlm.url, "--vlm-model", "stub", "--vlm-timeout", str(args.vlm_timeout),
           "--vlm-retries", "0", "--rephrase-cache", str(root / "rephrases")]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COVER_VLM_API_KEY": "unused"}
    log = open(root / "server.log", "w")  # noqa: SIM115 - open for the server's lifetime
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"server exited with {proc.returncode}; see {root / 'server.log'}")
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=1):
                return proc, port
        except OSError:
            time.sleep(0.5)
    proc.kill()
    raise TimeoutError("server did not come up")


def observation(meta: dict, prompt: str, rng: np.random.Generator) -> dict:
    return {
        "observation/image": rng.integers(0, 255, (128, 128, 3), dtype=np.uint8),
        "observation/state": rng.normal(size=meta["state_dim"]).astype(np.float32),
        "prompt": prompt,
    }


def _array(dtype: str, shape: list, data: bytes) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


def fuzz_frames(n: int, good: bytes, rng: np.random.Generator) -> list[bytes]:
    """Hostile arrays at every request key, then bit flips, cuts, splices and random bytes of a good frame."""
    hostile = [("|O", [400], 3200), ("|V8", [3], 24), ("<c8", [3], 24), ("<f4", [3000], 12), ("<f4", [1], 12)]
    frames = []
    for key in ("observation/state", "observation/image", "prompt", "reset", "executed_steps", "noise"):
        for dtype, shape, size in hostile:
            obs = msgpack.unpackb(good)
            obs[key] = _array(dtype, shape, bytes(size))
            frames.append(msgpack.packb(obs))
    while len(frames) < n:
        data = bytearray(good)
        op = rng.integers(0, 4)
        if op == 0:
            for pos in rng.integers(0, len(data), int(rng.integers(1, 8))):
                data[pos] ^= 1 << int(rng.integers(0, 8))
        elif op == 1:
            data = data[: int(rng.integers(0, len(data)))]
        elif op == 2:
            at = int(rng.integers(0, len(data)))
            data[at:at] = rng.bytes(int(rng.integers(1, 64)))
        else:
            data = bytearray(rng.bytes(int(rng.integers(0, 512))))
        frames.append(bytes(data))
    return frames[:n]


def run_fuzz(port: int, proc: subprocess.Popen, meta: dict, n: int) -> dict:
    rng = np.random.default_rng(0)
    good_obs = observation(meta, "put the carrot on the plate", rng)
    good_obs["observation/image"] = good_obs["observation/image"][
        :16, :16
    ]  # small frame: mutations hit fields
    good = msgpack_numpy.packb(good_obs)
    frames = fuzz_frames(n, good, rng)
    errors = answered = good_ok = 0
    crashed = False
    with websockets.sync.client.connect(f"ws://127.0.0.1:{port}", compression=None, max_size=None) as ws:
        ws.recv()
        for start in range(0, n, 100):
            for frame in frames[start : start + 100]:
                ws.send(frame)
                reply = ws.recv(timeout=30)
                answered += 1
                errors += isinstance(reply, str)
            ws.send(good)
            reply = ws.recv(timeout=30)
            good_ok += isinstance(reply, bytes) and "actions" in msgpack_numpy.unpackb(reply)
            if proc.poll() is not None:
                crashed = True
                break
    return {"cases": answered, "error_frames": errors, "good_answered": good_ok, "batches": -(-n // 100),
            "crashes": int(crashed or proc.poll() is not None)}  # fmt: skip


def run_fleet(port: int, meta: dict, clients: int, requests: int) -> dict:
    def robot(i: int) -> tuple[list[float], int]:
        rng = np.random.default_rng(100 + i)
        client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        latencies, errors = [], 0
        for _ in range(requests):
            start = time.perf_counter()
            try:
                out = client.infer(observation(meta, f"put object {i} in the basket", rng))
                errors += not np.isfinite(out["actions"]).all()
            except Exception:
                errors += 1
            latencies.append(time.perf_counter() - start)
        return latencies, errors

    start = time.perf_counter()
    with ThreadPoolExecutor(clients) as pool:
        results = list(pool.map(robot, range(clients)))
    wall = time.perf_counter() - start
    lat = np.concatenate([r[0] for r in results]) * 1e3
    return {"requests": len(lat), "errors": sum(r[1] for r in results), "p50_ms": float(np.median(lat)),
            "p95_ms": float(np.percentile(lat, 95)), "throughput_hz": len(lat) / wall}  # fmt: skip


def run_memory(port: int, proc: subprocess.Popen, meta: dict, prompts: int) -> list[tuple[int, float]]:
    rng = np.random.default_rng(7)
    client = WebsocketClientPolicy(host="127.0.0.1", port=port)
    client.infer(observation(meta, "warm up the server", rng))
    samples = [(0, rss_mb(proc.pid))]
    for i in range(1, prompts + 1):
        client.infer(observation(meta, f"put the item number {i} on the plate", rng))
        if i % 250 == 0:
            samples.append((i, rss_mb(proc.pid)))
    return samples


def run_hang(port: int, meta: dict, vlm: StubVLM, requests: int = 20) -> dict:
    rng = np.random.default_rng(3)
    b = WebsocketClientPolicy(host="127.0.0.1", port=port)
    b.infer(observation(meta, "put the spoon on the towel", rng))  # B has booted

    def timed() -> float:
        start = time.perf_counter()
        b.infer(observation(meta, "put the spoon on the towel", rng))
        return 1e3 * (time.perf_counter() - start)

    alone = [timed() for _ in range(requests)]
    a = WebsocketClientPolicy(host="127.0.0.1", port=port)
    with ThreadPoolExecutor(1) as pool:
        started = time.perf_counter()
        reply = pool.submit(a.infer, observation(meta, "hang the towel on the rack", rng))
        time.sleep(0.2)  # A's boot request is in the VLM now
        during = []
        while not reply.done() and len(during) < 10 * requests:
            during.append(timed())
        reply.result(timeout=120)
        a_wait = time.perf_counter() - started
    vlm.release.set()
    after = [timed() for _ in range(requests)]  # the same robot once nothing hangs: the noise floor

    def stats(x: list[float]) -> dict:
        return {"p50_ms": statistics.median(x), "p95_ms": float(np.percentile(x, 95)), "max_ms": max(x)}

    return {
        "alone": stats(alone),
        "during": {**stats(during), "n": len(during)},
        "after": stats(after),
        "a_wait_s": a_wait,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--fuzz", type=int, default=2000)
    parser.add_argument("--clients", type=int, default=8)
    parser.add_argument("--requests", type=int, default=200)
    parser.add_argument("--prompts", type=int, default=1000)
    parser.add_argument("--k", type=int, default=4, help="rephrases K")
    parser.add_argument("--m", type=int, default=4, help="samples per rephrase M")
    parser.add_argument("--vlm-timeout", type=float, default=5.0)
    args = parser.parse_args()
    print(
        f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, python {platform.python_version()}"
    )
    print(
        f"server: tiny FlowPolicy + debug verifier, mode cover, K={args.k} M={args.m}, one inference worker"
    )
    vlm = StubVLM()
    with tempfile.TemporaryDirectory() as tmp:
        proc, port = start_server(args, Path(tmp), vlm)
        try:
            meta = WebsocketClientPolicy(host="127.0.0.1", port=port).get_server_metadata()
            fuzz = run_fuzz(port, proc, meta, args.fuzz)
            print(f"fuzz: {fuzz['cases']} cases, {fuzz['error_frames']} error frames, crashes {fuzz['crashes']}, "
                  f"good request answered after {fuzz['good_answered']}/{fuzz['batches']} batches")  # fmt: skip
            fleet = run_fleet(port, meta, args.clients, args.requests)
            print(f"fleet: {args.clients} clients x {args.requests} requests: {fleet['errors']} errors, "
                  f"p50 {fleet['p50_ms']:.1f} ms, p95 {fleet['p95_ms']:.1f} ms, {fleet['throughput_hz']:.1f} req/s")  # fmt: skip
            memory = run_memory(port, proc, meta, args.prompts)
            print(
                "memory: server RSS after N distinct prompts: "
                + ", ".join(f"{n}: {mb:.0f} MB" for n, mb in memory)
            )
            first, mid, last = memory[0][1], memory[len(memory) // 2][1], memory[-1][1]
            print(f"memory: growth first half {mid - first:+.1f} MB, second half {last - mid:+.1f} MB")
            hang = run_hang(port, meta, vlm)
            al, du = hang["alone"], hang["during"]
            print(f"hang: client B alone p50 {al['p50_ms']:.1f} / p95 {al['p95_ms']:.1f} / max {al['max_ms']:.1f} ms; "
                  f"while A's VLM hangs ({du['n']} requests) p50 {du['p50_ms']:.1f} / p95 {du['p95_ms']:.1f} / "
                  f"max {du['max_ms']:.1f} ms (ratio p50 {du['p50_ms'] / al['p50_ms']:.2f}); "
                  f"A waited {hang['a_wait_s']:.1f} s (--vlm-timeout {args.vlm_timeout}); after: p50 "
                  f"{hang['after']['p50_ms']:.1f} / p95 {hang['after']['p95_ms']:.1f} ms")  # fmt: skip
            print(f"server alive at the end: {proc.poll() is None}")
        finally:
            vlm.release.set()
            proc.terminate()
            proc.wait(30)
            vlm.shutdown()


if __name__ == "__main__":
    main()
