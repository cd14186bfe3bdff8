"""Shared output of `spinemotion bench ...` and `spinemotion eval ...`: one JSON object.

The result is printed to stdout (so a pipe gets it) and written to `--json PATH` when given,
together with what it was measured on, so a figure never travels without its context.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any


def machine_info() -> dict[str, Any]:
    return {
        "host": platform.node(),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def emit(result: dict[str, Any], json_path: Path | None) -> dict[str, Any]:
    """Adds `machine` to the result, prints it as JSON and writes it to `json_path` if given."""
    result = {**result, "machine": machine_info()}
    text = json.dumps(result, indent=2, sort_keys=False, default=_jsonable)
    sys.stdout.write(text + "\n")
    sys.stdout.flush()
    if json_path is not None:
        json_path = Path(json_path)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(text + "\n")
    return result


def _jsonable(value: Any) -> Any:
    import numpy as np

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write {type(value).__name__} as JSON")
