"""cover: contrastive verification and hierarchical test-time scaling for VLA policies (CoVer-VLA)."""

__version__ = "0.1.0"
