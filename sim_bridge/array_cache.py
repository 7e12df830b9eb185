"""A disk cache for arrays that are expensive to derive and cheap to read: the scene's ground textures (1–2 s of
random fields at every simulator start, the same in every process).

An entry is one .npz under CACHE_DIR named by a key that covers everything its arrays depend on: the caller's inputs,
the source of the functions that build them, and the numpy and OpenCV versions (their resampling is part of the
result). Each array is stored with its SHA-256; an entry that is missing, unreadable, truncated or fails its check is
built again and replaces the file (written to a temporary name and renamed, so concurrent processes never read half
an entry). The arrays loaded are bit-identical to the arrays built.
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from kurl_msgs.paths import CACHE_DIR

FORMAT = 1  # of the entries' layout


def entry_key(inputs: str, builders: Sequence[Callable]) -> str:
    """The SHA-256 (hex) of an entry's inputs, its builders' source and the library versions."""
    digest = hashlib.sha256(f"array-cache {FORMAT} numpy {np.__version__} opencv {cv2.__version__}\n".encode())
    digest.update(inputs.encode())
    for fn in builders:
        digest.update(inspect.getsource(fn).encode())
    return digest.hexdigest()


def cached_arrays(
    name: str, key: str, build: Callable[[], dict[str, np.ndarray]], folder: Path | None = None
) -> dict[str, np.ndarray]:
    """The arrays of entry `name`/`key`: read from the cache when it holds them intact, else built and stored."""
    path = (folder or CACHE_DIR) / f"{name}-{key[:24]}.npz"
    arrays = _read(path, key)
    if arrays is None:
        arrays = build()
        _write(path, key, arrays)
    return arrays


def _digest(array: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(array).tobytes()).hexdigest()


def _read(path: Path, key: str) -> dict[str, np.ndarray] | None:
    try:
        with np.load(path, allow_pickle=False) as data:
            if str(data["_key"]) != key:
                return None
            arrays = {k: data[k] for k in data.files if not k.startswith("_")}
            if any(str(data[f"_sha256_{k}"]) != _digest(v) for k, v in arrays.items()):
                return None
            return arrays
    except Exception:  # absent, truncated, not a zip, a member missing or damaged: the entry is built again
        return None


def _write(path: Path, key: str, arrays: dict[str, np.ndarray]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp", dir=path.parent)
    except OSError:  # a read-only checkout still runs, building the arrays each time
        return
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(
                f, _key=np.array(key), **arrays, **{f"_sha256_{k}": np.array(_digest(v)) for k, v in arrays.items()}
            )
        os.chmod(tmp, 0o644)  # mkstemp makes it private; an entry is for every process of this checkout
        os.replace(tmp, path)
    except OSError:  # a full disk: the next process builds them again
        with contextlib.suppress(OSError):
            os.unlink(tmp)
