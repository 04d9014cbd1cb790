"""The manifest: ``manifest.jsonl``, one JSON object per face, appended and flushed per face.

Each row holds at least ``id``, ``status`` (``ok`` or ``failed``), ``reason`` (null when ok),
``rmse``, ``max_error``, ``files`` (paths relative to the manifest's directory) and ``t``: when
the face finished (unix time, seconds).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterator, Sequence
from json.encoder import encode_basestring_ascii
from pathlib import Path

import numpy as np

NAME = "manifest.jsonl"


def _finite(value):
    return None if isinstance(value, float) and not math.isfinite(value) else value


def line(row: dict) -> str:
    """A row as the manifest's JSON line (missing fields null, non-finite numbers null, ``t``
    now unless given)."""
    row = {"reason": None, "rmse": None, "max_error": None, "files": [], **row}
    row.setdefault("t", round(time.time(), 3))
    return json.dumps({k: _finite(v) for k, v in row.items()}) + "\n"


def lines(fields: dict[str, object], count: int, shared: frozenset[str] = frozenset()) -> list[str]:
    """``count`` rows as ``line`` makes them (the same text), from ``fields``: name -> a
    column of ``count`` values (a sequence or a NumPy array), or for the names in ``shared``
    one value of every row; in one pass (each value serialised by the JSON encoder's rules,
    the rows formatted from one template), several times faster than ``line`` a row. ``t``
    (now unless given) is shared by all rows."""
    defaults = {"reason": None, "rmse": None, "max_error": None, "files": []}
    every = {**defaults, **fields}
    shared = shared | {name for name in defaults if name not in fields}
    if "t" not in every:
        every["t"], shared = round(time.time(), 3), shared | {"t"}
    template, texts = [], []
    for name, values in every.items():
        key = encode_basestring_ascii(name).replace("%", "%%")
        if name not in shared:
            template.append(f"{key}: %s")
            texts.append(_texts(values, count))
        else:  # one value for every row
            template.append(f"{key}: " + json.dumps(_finite(values)).replace("%", "%%"))
    form = "{" + ", ".join(template) + "}\n"
    return [form % row for row in zip(*texts, strict=True)] if texts else [form] * count


def _texts(values: Sequence | np.ndarray, count: int) -> list[str]:
    """The JSON text of each of ``count`` values, as ``line`` writes them (non-finite floats
    null at the top level)."""
    if len(values) != count:
        raise ValueError(f"a column of {len(values)} values for {count} rows")
    if isinstance(values, np.ndarray) and values.ndim == 1 and values.dtype.kind == "f":
        texts = list(map(float.__repr__, values.astype(np.float64).tolist()))
        for bad in np.flatnonzero(~np.isfinite(values)).tolist():
            texts[bad] = "null"
        return texts
    if isinstance(values, np.ndarray) and values.ndim == 1 and values.dtype.kind in "iu":
        return list(map(int.__repr__, values.tolist()))  # json.dumps of an int
    if isinstance(values, np.ndarray):
        values = values.tolist()
    return [_text(value) for value in values]


def _text(value) -> str:
    if isinstance(value, float):
        return float.__repr__(value) if math.isfinite(value) else "null"
    if isinstance(value, str):
        return encode_basestring_ascii(value)
    return json.dumps(value)


class Manifest:
    """Appends rows to ``directory/manifest.jsonl``; rows are in the file (unbuffered) when
    ``add`` (or ``add_lines``) returns, so they survive the process being killed. Of several
    rows of one id, the last one counts."""

    def __init__(self, directory: str | Path):
        self.path = Path(directory) / NAME
        self._file = open(self.path, "ab", buffering=0)  # noqa: SIM115 (closed in close())

    def add(self, row: dict) -> None:
        self.add_lines([line(row)])

    def add_lines(self, lines: list[str]) -> None:
        """Append rows already made into lines by ``line``. A write that fails (a full disk,
        Ctrl-C) is cut off again before the error goes on: the file holds whole rows only."""
        data = memoryview("".join(lines).encode())
        end = self._file.seek(0, os.SEEK_END)
        try:
            while data:
                data = data[self._file.write(data) :]
        except BaseException:
            self._file.truncate(end)
            raise

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Manifest:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read(directory: str | Path) -> list[dict]:
    """Rows of a manifest in order; a line cut off by an interrupted run is skipped."""
    path = Path(directory) / NAME
    if not path.exists():
        return []
    rows = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


def latest(directory: str | Path) -> dict[str, dict]:
    """id -> the last row written for it."""
    return {row["id"]: row for row in read(directory) if "id" in row}


def stream(directory: str | Path) -> Iterator[dict]:
    """Rows of a manifest in order, one line at a time (memory stays flat however long it is);
    lines that are not a JSON object (cut off by an interrupted run) are skipped."""
    path = Path(directory) / NAME
    if not path.exists():
        return
    with open(path, encoding="utf-8", errors="replace") as lines:
        for text in lines:
            try:
                row = _loads(text)
            except (ValueError, RecursionError):
                continue
            if isinstance(row, dict):
                yield row


_scan = json.JSONDecoder().scan_once  # (value, end) of the JSON text at an index


def _loads(text: str):
    """``json.loads(text)``; a line as the manifest writes them (``{...}`` and a newline)
    decoded by the JSON scanner alone, without ``loads``' checks around it (a fifth of its
    time)."""
    if text.startswith("{"):
        try:
            row, end = _scan(text, 0)
            if text[end:] in ("\n", ""):
                return row
        except (StopIteration, ValueError, RecursionError):
            pass  # loads raises as it would
    return json.loads(text)
