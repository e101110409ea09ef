"""Writing evaluation artifacts atomically (temp file + os.replace), each with its resolved config beside it."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from cover.atomic import write_text_atomic


def _jsonable(obj: Any) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "ndim", 1) == 0:
        return obj.item()  # numpy / torch scalars
    if hasattr(obj, "tolist"):
        return obj.tolist()
    return obj


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    """JSON-serialise dataclasses, numpy values and paths, then write atomically."""
    return write_text_atomic(path, json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")


def write_config(folder: str | Path, config: Any, name: str = "config.json") -> Path:
    """The resolved config written next to the artifacts it produced (STYLE habit 3)."""
    return write_json_atomic(Path(folder) / name, config)
