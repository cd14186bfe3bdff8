"""An on-disk cache of the phantom's costly, deterministic artefacts (procedural meshes, SDF grids).

Every process of the mock rig (the phantom, the B-mode and CBCT simulators, the KUKA emulator's contact,
the demo, the tests) builds the same phantom from the same inputs; building the procedural meshes and
the vertebrae's signed-distance grids takes tens of seconds per process on two cores. They are a pure
function of their inputs and of the code that makes them, so each is stored once under a key hashing
both: a change to the generating module's source, or to any input, is a new key, never a stale hit.

Location: `$SPINEMOTION_CACHE`, else `$XDG_CACHE_HOME/spinemotion`, else `~/.cache/spinemotion`;
`SPINEMOTION_CACHE=off` turns it off. Writes are atomic (temporary file + rename), so processes that
build the same entry at once are safe; an unreadable entry is rebuilt and logged.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)


def cache_dir() -> Path | None:
    """The cache folder, or None when turned off."""
    setting = os.environ.get("SPINEMOTION_CACHE", "")
    if setting.lower() in ("off", "0", "none"):
        return None
    if setting:
        return Path(setting)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "spinemotion"


def source_digest(*modules: object) -> str:
    """Hash of the source files of the modules that compute a cached artefact."""
    digest = hashlib.sha256()
    for module in modules:
        digest.update(Path(module.__file__).read_bytes())  # type: ignore[attr-defined]
    return digest.hexdigest()


def array_digest(*arrays: np.ndarray) -> str:
    digest = hashlib.sha256()
    for array in arrays:
        a = np.ascontiguousarray(array)
        digest.update(str((a.dtype.str, a.shape)).encode())
        digest.update(a.tobytes())
    return digest.hexdigest()


def cached_arrays(kind: str, key: dict, build: Callable[[], dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """`build()` once per distinct `key` (JSON-able, including the code's digest), then from disk."""
    folder = cache_dir()
    if folder is None:
        return build()
    name = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]
    path = folder / kind / f"{name}.npz"
    if path.exists():
        try:
            with np.load(path) as stored:
                return {k: stored[k] for k in stored.files}
        except (OSError, ValueError, EOFError) as err:  # truncated or foreign file: rebuild it
            log.warning("phantom cache: %s unreadable (%s); rebuilding", path, err)
    arrays = build()
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{name}.", suffix=".npz")
        with os.fdopen(fd, "wb") as out:
            np.savez(out, **arrays)
        os.replace(tmp, path)
    except OSError as err:  # a read-only or full disk only costs the rebuild next time
        log.warning("phantom cache: cannot write %s (%s)", path, err)
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
    return arrays
