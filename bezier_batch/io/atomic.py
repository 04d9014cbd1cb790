"""Atomic file writes: write a temporary file beside the target, then rename it into place."""

from __future__ import annotations

import hashlib
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

TEMP_SUFFIX = ".partial"
NAME_MAX = 255  # bytes of one file name on common file systems


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path to write; on success it replaces ``path`` in one rename.

    An interrupted write leaves only ``.<name>.<pid-thread>.partial`` (never a half-written
    ``path``; a name too long for that is cut and given a hash: ``temp_name``);
    ``remove_partials`` clears such leftovers.
    """
    path = Path(path)
    temp = path.with_name(temp_name(path.name))
    try:
        yield temp
        os.replace(temp, path)
    finally:
        temp.unlink(missing_ok=True)


def temp_name(name: str, limit: int = NAME_MAX) -> str:
    """The temporary name for writing ``name``: ``.<name>.<unique>.partial``, unique to this
    process and thread, within ``limit`` bytes (file systems allow 255): a longer ``name`` is
    cut and 8 hex digits of its hash keep it apart from others cut alike."""
    unique = f"{os.getpid():x}-{threading.get_native_id():x}{TEMP_SUFFIX}"
    room = limit - len(f"..{unique}")
    encoded = os.fsencode(name)
    if len(encoded) > room:
        digest = hashlib.blake2b(encoded, digest_size=4).hexdigest()
        cut = encoded[: room - len(digest) - 1].decode(errors="ignore")  # whole characters
        name = f"{cut}~{digest}"
    return f".{name}.{unique}"


def write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as temp:
        temp.write_bytes(data)


def remove_partials(directory: str | os.PathLike) -> int:
    """Delete leftover temporary files of interrupted writes in ``directory``; returns a count."""
    removed = 0
    for leftover in Path(directory).glob(f".*{TEMP_SUFFIX}"):
        leftover.unlink(missing_ok=True)
        removed += 1
    return removed
