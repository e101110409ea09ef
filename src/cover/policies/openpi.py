"""A remote openpi policy as a ChunkPolicy, so CoVer can verify π0 / π0.5 served by `openpi` (or by `cover serve`).

Requests go through `SafeWebsocketClient`, which speaks the protocol of
`openpi_client.websocket_client_policy.WebsocketClientPolicy` (same connect, metadata frame, msgpack frames and
text error frames) but decodes replies with `cover.serving.wire`: a reply holding an object, void or complex
array, or an array whose byte length does not match its shape, raises `WireError` instead of reaching numpy
(openpi's decoder would build an object array from the server's bytes). Replies are also capped in size, and
returned actions must be finite.

Batching: openpi's stock server answers ONE observation per request, so by default B candidates cost B
sequential round trips (the latency the paper avoids by batching in-process, §4.5). A server that accepts
batched observations (leading batch dim on every array, "prompt" a list of B strings, "actions" (B, T, A)
back) can be used with `batched=True`: then the K×M candidates are one request.

Noise: the K×M candidates only differ when the server draws different flow noise per candidate. When
`noise_key` is set (default: auto, i.e. "noise" if the server's metadata advertises `accepts_noise`, as
`cover serve --mode base` does), each request carries its (T, A) noise, making candidates reproducible;
otherwise the server's own sampler supplies the randomness and `noise` is ignored.

Episodes: `reset()` is forwarded as a "reset" flag on the next request only to servers whose metadata says
`accepts_reset` (cover's server); a stock openpi server never sees unknown keys.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import torch

from cover.policies.base import ACTIONS_KEY, IMAGE_KEY, PROMPT_KEY, STATE_KEY

logger = logging.getLogger(__name__)

AUTO = "auto"
MAX_REPLY_BYTES = 64 * 2**20  # largest reply frame accepted from a server


class SafeWebsocketClient:
    """openpi's websocket client protocol with safe decoding (`infer`, `reset`, `get_server_metadata`)."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        api_key: str | None = None,
        max_reply_bytes: int = MAX_REPLY_BYTES,
        open_timeout_s: float = 10.0,
    ) -> None:
        try:
            import websockets.sync.client

            from cover.serving import wire
        except ImportError as err:
            raise ImportError(
                "OpenPIChunkPolicy needs websockets and msgpack: pip install 'cover[openpi]'"
            ) from err
        self._wire = wire
        uri = host if host.startswith("ws") else f"ws://{host}"
        self.uri = uri if port is None else f"{uri}:{port}"
        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._ws = websockets.sync.client.connect(
            self.uri,
            compression=None,
            max_size=max_reply_bytes,
            additional_headers=headers,
            open_timeout=open_timeout_s,
        )
        metadata = self._decode(self._ws.recv())
        if not isinstance(metadata, dict):
            raise ValueError(f"{self.uri} sent metadata of type {type(metadata).__name__}, expected a map")
        self._metadata = metadata

    def _decode(self, frame: Any) -> Any:
        if isinstance(frame, str):  # openpi's convention: a text frame is the server's error traceback
            raise RuntimeError(f"Error in inference server:\n{frame}")
        return self._wire.unpackb(frame)

    def get_server_metadata(self) -> dict[str, Any]:
        return self._metadata

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        self._ws.send(self._wire.packb(obs))
        reply = self._decode(self._ws.recv())
        if not isinstance(reply, dict):
            raise ValueError(f"{self.uri} replied with a {type(reply).__name__}, expected a map")
        return reply

    def reset(self) -> None:
        """Nothing client-side (openpi's client resets nothing either)."""

    def close(self) -> None:
        self._ws.close()


class OpenPIChunkPolicy:
    """ChunkPolicy over a websocket openpi server: (B, H, W, 3) images + B prompts -> (B, T, A) chunks."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = 8000,
        api_key: str | None = None,
        action_dim: int | None = None,
        chunk_size: int | None = None,
        batched: bool = False,
        noise_key: str | None = AUTO,
        image_key: str = IMAGE_KEY,
        state_key: str = STATE_KEY,
        prompt_key: str = PROMPT_KEY,
        client: Any | None = None,
    ) -> None:
        if client is None:
            client = SafeWebsocketClient(host=host, port=port, api_key=api_key)
        self._client = client
        meta = dict(client.get_server_metadata() or {}) if hasattr(client, "get_server_metadata") else {}
        self.metadata = meta
        dim = action_dim if action_dim is not None else meta.get("action_dim")
        size = chunk_size if chunk_size is not None else meta.get("chunk_size", meta.get("action_horizon"))
        if dim is None or size is None:
            raise ValueError(
                "the server's metadata does not state action_dim / chunk_size; pass action_dim= and chunk_size="
            )
        self.action_dim, self.chunk_size = int(dim), int(size)
        if noise_key == AUTO:
            noise_key = "noise" if meta.get("accepts_noise") else None
        self.noise_key = noise_key
        self.batched = batched
        self.keys = (image_key, state_key, prompt_key)
        self.requests = 0  # round trips made
        self._pending_reset = False

    def reset(self) -> None:
        """New episode: forwarded as a "reset" flag on the next request when the server understands it."""
        self._client.reset()
        self._pending_reset = bool(self.metadata.get("accepts_reset"))

    def _send(self, obs: dict[str, Any]) -> dict[str, Any]:
        if self._pending_reset:
            obs["reset"] = True
            self._pending_reset = False
        self.requests += 1
        return self._client.infer(obs)

    def _chunk(self, actions: Any, batch: int | None) -> np.ndarray:
        arr = np.asarray(actions)
        if arr.dtype.kind not in "biuf":
            raise ValueError(f"server returned actions of dtype {arr.dtype}; expected a numeric array")
        arr = arr.astype(np.float32)
        if not np.isfinite(arr).all():
            raise ValueError("server returned non-finite actions; refusing to use them as candidates")
        expected_ndim = 2 if batch is None else 3
        if arr.ndim != expected_ndim or arr.shape[-1] != self.action_dim or arr.shape[-2] < self.chunk_size:
            want = "(T, A)" if batch is None else f"(B={batch}, T, A)"
            raise ValueError(
                f"server returned actions of shape {arr.shape}; expected {want} with A={self.action_dim} "
                f"and T >= {self.chunk_size}"
            )
        return arr[..., : self.chunk_size, :]  # openpi returns its full action horizon; keep our chunk

    def sample_chunks(
        self,
        images: torch.Tensor,
        states: torch.Tensor,
        instructions: list[str],
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """(B, H, W, 3) uint8, (B, S), B prompts, noise (B, T, A) | None -> (B, T, A) float32."""
        imgs = np.asarray(torch.as_tensor(images).cpu().numpy(), dtype=np.uint8)
        sts = np.asarray(torch.as_tensor(states).cpu().numpy(), dtype=np.float32)
        b = imgs.shape[0]
        if sts.shape[0] != b or len(instructions) != b:
            raise ValueError(
                f"batch mismatch: {b} images, {sts.shape[0]} states, {len(instructions)} instructions"
            )
        if self.noise_key is not None and noise is None:
            noise = torch.randn(b, self.chunk_size, self.action_dim, generator=generator)
        nz = (
            None
            if noise is None or self.noise_key is None
            else torch.as_tensor(noise).cpu().numpy().astype(np.float32)
        )
        image_key, state_key, prompt_key = self.keys
        if self.batched:
            obs: dict[str, Any] = {image_key: imgs, state_key: sts, prompt_key: list(instructions)}
            if nz is not None:
                obs[self.noise_key] = nz
            return torch.from_numpy(self._chunk(self._send(obs)[ACTIONS_KEY], b).copy())
        out = []
        for i in range(b):  # openpi's server takes one observation per request
            obs = {image_key: imgs[i], state_key: sts[i], prompt_key: instructions[i]}
            if nz is not None:
                obs[self.noise_key] = nz[i]
            out.append(self._chunk(self._send(obs)[ACTIONS_KEY], None))
        return torch.from_numpy(np.stack(out))
