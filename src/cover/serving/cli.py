"""`cover serve --policy DIR [--verifier DIR] [--mode cover] [--host 127.0.0.1] [--port 8000] [limits, VLM bounds]`."""

from __future__ import annotations

import logging

import tyro

from cover.serving.launch import LaunchConfig, launch


def serve(argv: list[str]) -> None:
    """Serve a base or verified policy over the openpi websocket protocol."""
    cfg = tyro.cli(LaunchConfig, args=argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    launch(cfg)
