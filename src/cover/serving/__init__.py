"""openpi-protocol websocket serving of any Agent (`cover.serving.server`; CLI `cover serve`)."""
