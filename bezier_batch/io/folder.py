"""A run's output folder: checked, locked for the run, and told apart from other tools' files.

A run holds an advisory lock on ``OUT/.bezier-batch.lock`` (``fcntl.flock``; ``msvcrt`` on
Windows) from before it writes anything until it ends, so a second run into the same folder is
refused at once instead of rewriting the manifest under the first. The lock file stays (removing
it would let two runs lock two different files of one name).

``config.json`` carries ``"format": CONFIG_FORMAT``; a manifest (plain JSONL, a row per face) is
recognised by its first rows: JSON objects with the fields every row has. Files of one of these
names that the tool did not write are refused unless the run overwrites.
"""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path

from ..config import ConfigError

LOCK_NAME = ".bezier-batch.lock"
CONFIG_NAME = "config.json"
CONFIG_FORMAT = "bezier-batch/run-1"
MANIFEST_NAME = "manifest.jsonl"
ROW_FIELDS = frozenset({"id", "status", "reason", "rmse", "max_error", "files"})
#: Every file a run writes into its folder besides the faces' own: no face's file takes one of
#: these names or stems, and no input is read from among them.
RUN_FILES = (
    MANIFEST_NAME,
    CONFIG_NAME,
    "contact_sheet.png",
    "report.html",
    "faces.zarr",
    LOCK_NAME,
)


class FolderError(ConfigError):
    """The output folder cannot be used: it is not a folder, not writable, in use, or holds
    another tool's files."""


class FolderLock:
    """The run's lock on ``directory`` (made if missing); ``release()`` or use as a context.

    Raises FolderError when ``directory`` cannot be a writable folder, or when another run
    holds the lock.
    """

    def __init__(self, directory: str | Path):
        directory = Path(directory)
        _make_folder(directory)
        path = directory / LOCK_NAME
        try:
            self._fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise FolderError(
                f"-o {directory}: cannot write there ({exc.strerror}): choose a writable folder"
            ) from None
        if not _try_lock(self._fd):
            os.close(self._fd)
            raise FolderError(
                f"-o {directory}: another bezier-batch run is writing into this folder (it holds "
                f"{path}); wait for it to finish, or choose another -o"
            )

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the lock
            self._fd = None

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _make_folder(directory: Path) -> None:
    """``directory`` and its parents, or FolderError saying what stands in the way."""
    if directory.exists() and not directory.is_dir():
        raise FolderError(f"-o {directory} is a file, not a folder: choose a folder path")
    blocker = next((p for p in directory.parents if p.exists() and not p.is_dir()), None)
    if blocker is not None:
        raise FolderError(
            f"-o {directory}: {blocker} is a file, so no folder can be made under it: "
            "choose another path"
        )
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FolderError(
            f"-o {directory}: cannot make the folder ({exc.strerror}): choose a writable path"
        ) from None


try:
    import fcntl

    def _try_lock(fd: int) -> bool:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
        return True

except ImportError:  # Windows
    import msvcrt

    def _try_lock(fd: int) -> bool:
        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
        except OSError:
            return False
        return True


def foreign_files(directory: Path) -> list[str]:
    """The names of ``config.json`` and ``manifest.jsonl`` in ``directory`` that this tool did
    not write (empty when both are its own or absent)."""
    foreign = []
    config = directory / CONFIG_NAME
    if config.exists() and not _is_own_config(config):
        foreign.append(CONFIG_NAME)
    manifest = directory / MANIFEST_NAME
    if manifest.exists() and not _is_own_manifest(manifest):
        foreign.append(MANIFEST_NAME)
    return foreign


def _is_own_config(path: Path) -> bool:
    """config.json with the format marker, or one of the releases before the marker (they
    name the software and hold the fit and outputs)."""
    try:
        document = json.loads(path.read_bytes())
    except (OSError, ValueError, RecursionError):
        return False
    if not isinstance(document, dict):
        return False
    if document.get("format") == CONFIG_FORMAT:
        return True
    software = document.get("software")
    return (
        isinstance(software, str)
        and software.startswith("bezier-batch ")
        and ({"fit", "outputs"} <= document.keys())
    )


def _is_own_manifest(path: Path, lines_checked: int = 1000) -> bool:
    """Each of the first ``lines_checked`` lines a row (a JSON object holding ROW_FIELDS, status
    ok or failed); the last line may be cut off (a killed run): ``{"`` and anything."""
    try:
        with path.open("rb") as handle:
            lines = list(itertools.islice(handle, lines_checked))
    except OSError:
        return False
    for line in lines:
        if not line.endswith(b"\n"):
            return line.startswith(b'{"')
        try:
            row = json.loads(line)
        except (ValueError, RecursionError):
            return False
        if not (
            isinstance(row, dict) and ROW_FIELDS <= row.keys() and row["status"] in ("ok", "failed")
        ):
            return False
    return True


def is_run_file(path: Path, directory: Path) -> bool:
    """Whether ``path`` is one of RUN_FILES of the output folder ``directory``."""
    names = {name.lower() for name in RUN_FILES}
    return path.name.lower() in names and _same(path.parent, directory)


def _same(a: Path, b: Path) -> bool:
    try:
        return a.resolve() == b.resolve()
    except OSError:
        return False
