"""Landmark files in and out: one small reader and one writer per format, chosen by suffix.

======== ==================================================================================
suffix   layout (coordinates as written: MediaPipe's normalised image coordinates)
======== ==================================================================================
.npy     an (L, 3) or (F, L, 3) array, memory-mapped (a batch larger than memory streams)
.npz     ``landmarks`` (F, L, 3); optional ``ids`` (F,), ``image_sizes`` (F, 2) width and
         height in pixels, ``sources`` (F,) image paths, ``skipped_sources`` and
         ``skipped_reasons`` (images where no face was found, and why)
.csv     wide: one row per face, ``id, x0, y0, z0, x1, ...`` (optionally ``image_width,
         image_height, source`` after a header naming them); or long: ``id, index, x, y, z``,
         one row per landmark. The header row is optional (then the columns count: 5 is long)
.json    MediaPipe style: a list of faces, each a list of ``{"x", "y", "z"}`` (or of [x, y, z]),
         or one such face; or ``{"faces": [...], "ids", "image_sizes", "sources", "skipped"}``
.parquet ``id`` and ``landmarks`` (a list of [x, y, z] per row, one row per face; optional
         ``image_width``, ``image_height``, ``source``), or long ``id, index, x, y, z`` columns;
         needs pyarrow
======== ==================================================================================

Face ids: the file's stem for one face, ``stem#k`` for face k of a batch, unless the file holds
ids; an empty id (in any format) takes that default too. Every reader validates once and raises
LandmarkFileError naming the file and the line (CSV, JSON) or row (Parquet, counted from 0) of
the problem, and ``read`` turns any other error of a reader into one.

Memory: ``read(path, max_bytes)`` refuses, before loading, an .npz or .parquet whose
uncompressed arrays exceed ``max_bytes`` (from the zip directory, the Parquet footer), and a
.csv or .json larger than ``min(max_bytes, TEXT_MAX_BYTES)``: text is parsed whole into Python
objects, about 7x its size in memory. An .npy is memory-mapped, so any size streams.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import json.decoder
import json.scanner
import math
import re
import zipfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..params import isotropic
from .atomic import write_bytes

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
DEFAULT_MAX_BYTES = 4 << 30  # the most one input file may take once loaded
TEXT_MAX_BYTES = 128 << 20  # the largest .csv / .json read (parsing takes ~7x the file)
PYARROW_HINT = 'pip install pyarrow (or pip install "bezier-batch[test]")'


class LandmarkFileError(ValueError):
    """A landmark file cannot be read; the message names the file and the problem."""

    def __init__(self, path: str | Path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = str(path)
        self.problem = problem


@dataclass(frozen=True)
class LandmarkFile:
    """The faces of one file: ``landmarks`` (F, L, 3) and their ``ids`` (F).

    ``landmarks`` is float64, except from an .npy: the file memory-mapped in its own real dtype
    (take ``np.asarray(face, np.float64)`` per face). Where the file records them:
    ``image_sizes`` (F, 2) int64 width and height in pixels, ``sources`` (F) image paths
    (relative ones to the file's folder), and ``skipped``: image path -> why it has no face.
    """

    path: Path
    ids: list[str]
    landmarks: np.ndarray
    image_sizes: np.ndarray | None = None
    sources: list[str] | None = None
    skipped: dict[str, str] = field(default_factory=dict)

    def frame(self, select: slice = slice(None)) -> np.ndarray:
        """(F', L, 3) float64 landmarks of the faces ``select`` as the fit takes them: in one
        isotropic frame where the file records image sizes (``params.isotropic``: MediaPipe's
        x / width, y / height become units of the larger side), else as stored."""
        block = np.ascontiguousarray(self.landmarks[select], np.float64)
        if isinstance(block, np.memmap):  # float64 in the file: a plain view, not a copy
            block = np.array(block)
        if self.image_sizes is not None:
            block = isotropic(block, self.image_sizes[select])
        return block

    def image_size(self, k: int) -> tuple[int, int] | None:
        """Face k's image (width, height) in pixels, if the file records it."""
        return None if self.image_sizes is None else tuple(map(int, self.image_sizes[k]))


def read(path: str | Path, max_bytes: int = DEFAULT_MAX_BYTES) -> LandmarkFile:
    """Read one landmark file of any format in READERS; raises LandmarkFileError, for any
    problem of the file (``max_bytes``: see the module's docstring)."""
    path = Path(path)
    if not path.exists():
        raise LandmarkFileError(path, "no such file")
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise LandmarkFileError(
            path, f"unsupported format {path.suffix!r}: use one of {', '.join(READERS)}"
        )
    if path.is_dir():
        raise LandmarkFileError(path, "is a directory (pass it to expand() for its files)")
    try:
        if path.stat().st_size == 0:
            raise LandmarkFileError(path, "the file is empty")
        _check_size(path, max_bytes)
        return reader(path)
    except LandmarkFileError:
        raise
    except UnicodeDecodeError as exc:
        raise LandmarkFileError(path, f"not UTF-8 text (byte {exc.start})") from None
    except RecursionError:
        raise LandmarkFileError(path, "nested too deeply to be landmarks") from None
    except MemoryError:
        raise LandmarkFileError(
            path, "out of memory while reading it: split it, or convert it to .npy"
        ) from None
    except Exception as exc:  # noqa: BLE001 (any failure of a reader is this file's problem)
        raise LandmarkFileError(
            path, f"not a readable {path.suffix} file ({type(exc).__name__}: {exc})"
        ) from None


def _check_size(path: Path, max_bytes: int) -> None:
    """Raise LandmarkFileError if ``path`` would take more than ``max_bytes`` once loaded."""
    suffix = path.suffix.lower()
    size = None
    if suffix in (".csv", ".json"):
        limit = min(max_bytes, TEXT_MAX_BYTES)
        if path.stat().st_size > limit:
            raise LandmarkFileError(
                path,
                f"{_mib(path.stat().st_size)} of {suffix} text is over the {_mib(limit)} that "
                "text files may have (they are parsed whole, at ~7x their size in memory): "
                "split it, or convert it to .npy, .npz or .parquet",
            )
        return
    if suffix == ".npz" and zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as archive:
            size = sum(_member_bytes(archive, info) for info in archive.infolist())
    elif suffix == ".parquet":
        try:
            _, _, pq = _pyarrow()
        except ImportError:
            return  # the reader says how to install pyarrow
        metadata = pq.ParquetFile(path).metadata
        size = sum(metadata.row_group(k).total_byte_size for k in range(metadata.num_row_groups))
    if size is not None and size > max_bytes:
        raise LandmarkFileError(
            path,
            f"its arrays take {_mib(size)} uncompressed, over the limit of {_mib(max_bytes)} "
            "(--max-input-bytes): split it, or raise the limit if the memory is there",
        )


def _member_bytes(archive: zipfile.ZipFile, info: zipfile.ZipInfo) -> int:
    """An .npz member's size once loaded: its uncompressed size, or what its .npy header
    claims when that is more (np.load allocates what the header says)."""
    if not info.filename.endswith(".npy"):
        return info.file_size
    with archive.open(info) as member:
        version = np.lib.format.read_magic(member)
        readers = {(1, 0): np.lib.format.read_array_header_1_0}
        readers[(2, 0)] = np.lib.format.read_array_header_2_0
        if version not in readers:
            return info.file_size
        shape, _, dtype = readers[version](member)
    return max(info.file_size, math.prod(shape) * dtype.itemsize)


def _mib(size: int) -> str:
    return f"{size / 2**20:,.1f} MiB" if size >= 2**20 else f"{size:,} bytes"


def write(
    path: str | Path,
    landmarks: np.ndarray,
    ids: Sequence[str] | None = None,
    *,
    image_sizes: np.ndarray | None = None,
    sources: Sequence[str] | None = None,
    skipped: dict[str, str] | None = None,
) -> LandmarkFile:
    """Write (F, L, 3) landmarks, atomically, in the format of ``path``'s suffix; returns what
    was written. .npz, .json and .parquet keep everything; .csv all but ``skipped``; .npy the
    array alone."""
    path = Path(path)
    writer = WRITERS.get(path.suffix.lower())
    if writer is None:
        raise LandmarkFileError(
            path, f"cannot write {path.suffix!r}: use one of {', '.join(WRITERS)}"
        )
    faces = _validated(
        path,
        np.asarray(landmarks),
        None if ids is None else list(ids),
        image_sizes,
        None if sources is None else list(sources),
        dict(skipped or {}),
    )
    write_bytes(path, writer(faces))
    return faces


def expand(inputs: Sequence[str | Path]) -> list[Path]:
    """Input paths with directories replaced by their landmark files (sorted; any READERS
    suffix); other paths are kept as given, so read() reports what is wrong with them."""
    paths: list[Path] = []
    for item in map(Path, inputs):
        if item.is_dir():
            paths.extend(
                sorted(p for p in item.iterdir() if p.suffix.lower() in READERS and p.is_file())
            )
        else:
            paths.append(item)
    return paths


def image_paths(faces: LandmarkFile, images: str | Path | None = None) -> list[Path | None]:
    """Each face's photograph (for previews over it), None where none is found.

    With ``images`` (a folder): the file there named like the face's recorded source, else the
    one whose stem is the face id before its last ``#`` (``photo#1`` -> ``photo.jpg``). Without:
    the recorded source, a relative one taken from the landmark file's folder. The folder is
    listed once per process (cached), so call this per landmark file freely.
    """
    if images is None:
        if faces.sources is None:
            return [None] * len(faces.ids)
        found = [faces.path.parent / source for source in faces.sources]
        return [p if p.is_file() else None for p in found]
    by_name, by_stem = _image_index(Path(images))
    result = []
    for k, face_id in enumerate(faces.ids):
        source = faces.sources[k] if faces.sources is not None else None
        named = by_name.get(Path(source).name.lower()) if source else None
        result.append(named or by_stem.get(Path(face_id.rsplit("#", 1)[0]).name.lower()))
    return result


@functools.lru_cache(maxsize=4)
def _image_index(folder: Path) -> tuple[dict[str, Path], dict[str, Path]]:
    """The image files of a folder by lower-case name and by lower-case stem (listed once)."""
    if not folder.is_dir():
        raise NotADirectoryError(f"{folder}: not a folder of images")
    listing = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    by_stem = {p.stem.lower(): p for p in reversed(listing)}  # the first in sorted order wins
    return {p.name.lower(): p for p in listing}, by_stem


# --- validation shared by every format -----------------------------------------------------


def _default_ids(path: Path, count: int) -> list[str]:
    return [path.stem] if count == 1 else [f"{path.stem}#{k}" for k in range(count)]


def _filled_ids(path: Path, ids: list[str]) -> list[str]:
    """``ids`` with each empty (or blank) one replaced by its default id."""
    defaults = _default_ids(path, len(ids))
    return [i if i.strip() else d for i, d in zip(ids, defaults, strict=True)]


def _validated(
    path: Path,
    array: np.ndarray,
    ids: list[str] | None,
    image_sizes: np.ndarray | Sequence | None = None,
    sources: list[str] | None = None,
    skipped: dict[str, str] | None = None,
) -> LandmarkFile:
    """One LandmarkFile from what a reader found, checked once: shapes, dtypes, distinct ids."""
    if not np.issubdtype(array.dtype, np.number) or np.issubdtype(array.dtype, np.complexfloating):
        raise LandmarkFileError(path, f"landmarks must be real numbers, got dtype {array.dtype}")
    if array.size == 0:
        raise LandmarkFileError(path, f"no landmarks (empty array of shape {array.shape})")
    if array.ndim == 2:
        array = array[None]
    if array.ndim != 3 or array.shape[-1] != 3:
        raise LandmarkFileError(
            path, f"landmarks must have shape (L, 3) or (F, L, 3), got {array.shape[-array.ndim :]}"
        )
    count = len(array)
    if ids is None:
        ids = _default_ids(path, count)
    ids = [str(i) for i in ids]
    if len(ids) != count:
        raise LandmarkFileError(path, f"'ids' must hold {count} ids (one per face), got {len(ids)}")
    ids = _filled_ids(path, ids)
    if len(set(ids)) != count:
        first: dict[str, int] = {}
        for k, face_id in enumerate(ids):
            if face_id in first:
                raise LandmarkFileError(
                    path,
                    f"id {face_id!r} is given to face {first[face_id]} and face {k} (counting "
                    "from 0): give distinct ids",
                )
            first[face_id] = k
    if image_sizes is not None:
        image_sizes = np.asarray(image_sizes)
        if (
            image_sizes.shape != (count, 2)
            or not np.issubdtype(image_sizes.dtype, np.integer)
            or (image_sizes < 1).any()
        ):
            raise LandmarkFileError(
                path,
                f"'image_sizes' must be ({count}, 2) positive integers (width, height), "
                f"got {image_sizes.dtype} {image_sizes.shape}",
            )
        image_sizes = image_sizes.astype(np.int64)
    if sources is not None and len(sources) != count:
        raise LandmarkFileError(path, f"'sources' must hold {count} paths, got {len(sources)}")
    if not isinstance(array, np.memmap):
        array = array.astype(np.float64, copy=False)
    return LandmarkFile(
        path,
        ids,
        array,
        image_sizes,
        None if sources is None else [str(s) for s in sources],
        dict(skipped or {}),
    )


def _ranges(indices: np.ndarray) -> str:
    """'3, 7-9' for [3, 7, 8, 9] (the first few runs)."""
    runs = np.split(indices, np.flatnonzero(np.diff(indices) != 1) + 1)
    text = [f"{r[0]}" if len(r) == 1 else f"{r[0]}-{r[-1]}" for r in runs[:5]]
    return ", ".join(text) + (", ..." if len(runs) > 5 else "")


def _from_long(
    path: Path,
    ids: np.ndarray,
    index: np.ndarray,
    xyz: np.ndarray,
    where: Callable[[int], str],
) -> LandmarkFile:
    """A LandmarkFile from long rows (N,) ids, (N,) index, (N, 3) xyz: every face needs the
    same landmarks 0..L-1 exactly once. ``where(row)`` names a row ('line 7', 'row 6')."""
    if len(ids) == 0:
        raise LandmarkFileError(path, "no landmarks (no data rows)")
    negative = np.flatnonzero(index < 0)
    if len(negative):
        raise LandmarkFileError(
            path, f"{where(negative[0])}: landmark index {index[negative[0]]} is negative"
        )
    names, first, face = np.unique(ids, return_index=True, return_inverse=True)
    order = np.argsort(first)  # faces in order of first appearance
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    face = rank[face.ravel()]
    count = int(index.max()) + 1
    key = face * count + index
    by_key = np.argsort(key, kind="stable")
    repeats = np.flatnonzero(key[by_key][1:] == key[by_key][:-1])
    if len(repeats):
        row, before = by_key[repeats[0] + 1], by_key[repeats[0]]
        raise LandmarkFileError(
            path,
            f"{where(row)}: landmark {index[row]} of face {str(ids[row])!r} repeats "
            f"{where(before)}",
        )
    have = np.bincount(face, minlength=len(order))
    for f in np.flatnonzero(have != count):
        got = np.sort(index[face == f])
        missing = np.setdiff1d(np.arange(count), got)
        row = first[order[f]]
        raise LandmarkFileError(
            path,
            f"{where(row)}: face {str(ids[row])!r} lacks landmark(s) {_ranges(missing)} (every "
            f"face needs the same {count} landmarks, indices 0..{count - 1})",
        )
    array = np.empty((len(order), count, 3))
    array[face, index] = xyz
    return _validated(path, array, [str(n) for n in names[order]])


# --- .npy and .npz -------------------------------------------------------------------------

NPZ_META = ("ids", "image_sizes", "sources", "skipped_sources", "skipped_reasons")


def _read_npy(path: Path) -> LandmarkFile:
    return _validated(path, np.load(path, mmap_mode="r", allow_pickle=False), None)


def _read_npz(path: Path) -> LandmarkFile:
    if not zipfile.is_zipfile(path):
        raise LandmarkFileError(
            path, "not an .npz archive (not a zip file): write it with np.savez"
        )
    with np.load(path, allow_pickle=False) as archive:
        keys = [k for k in archive.files if k not in NPZ_META]
        if "landmarks" in archive.files:
            keys = ["landmarks"]
        if len(keys) != 1:
            raise LandmarkFileError(
                path,
                "expected one array named 'landmarks' (and optional "
                f"{', '.join(map(repr, NPZ_META))}), got {archive.files}",
            )
        meta = {k: archive[k] for k in NPZ_META if k in archive.files}
        array = archive[keys[0]]
    skipped = dict(
        zip(
            map(str, meta.get("skipped_sources", [])),
            map(str, meta.get("skipped_reasons", [])),
            strict=True,
        )
    )
    return _validated(
        path,
        array,
        None if "ids" not in meta else list(meta["ids"].ravel()),
        meta.get("image_sizes"),
        None if "sources" not in meta else list(meta["sources"].ravel()),
        skipped,
    )


def _write_npy(faces: LandmarkFile) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, faces.landmarks)
    return buffer.getvalue()


def _write_npz(faces: LandmarkFile) -> bytes:
    arrays = {"landmarks": faces.landmarks, "ids": np.array(faces.ids, dtype=str)}
    if faces.image_sizes is not None:
        arrays["image_sizes"] = faces.image_sizes
    if faces.sources is not None:
        arrays["sources"] = np.array(faces.sources, dtype=str)
    if faces.skipped:
        arrays["skipped_sources"] = np.array(list(faces.skipped), dtype=str)
        arrays["skipped_reasons"] = np.array(list(faces.skipped.values()), dtype=str)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


# --- .csv ----------------------------------------------------------------------------------

LONG_COLUMNS = ("id", "index", "x", "y", "z")
IMAGE_COLUMNS = ("image_width", "image_height", "source")
_COORDINATE = re.compile(r"([xyz])(\d+)")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _csv_layout(path: Path, first: list[str]) -> tuple[bool, str, dict[str, int]]:
    """(has_header, 'wide' or 'long', column name -> position) from the first row."""
    header = len(first) > 1 and not any(_is_number(f) for f in first[1:])
    if not header:
        if len(first) == 5:
            return False, "long", {name: k for k, name in enumerate(LONG_COLUMNS)}
        if len(first) >= 4 and (len(first) - 1) % 3 == 0:
            columns = {"id": 0}
            for k in range(1, len(first)):
                columns[f"{'xyz'[(k - 1) % 3]}{(k - 1) // 3}"] = k
            return False, "wide", columns
        raise LandmarkFileError(
            path,
            f"line 1: {len(first)} fields: expected id then 3 numbers per landmark (id, x0, y0, "
            "z0, x1, ...) or 5 (id, index, x, y, z), or a header row naming the columns",
        )
    names = [name.strip().lower() for name in first]
    columns = {name: k for k, name in enumerate(names)}
    if len(columns) != len(names):
        raise LandmarkFileError(path, "line 1: the header names a column twice")
    if sorted(names) == sorted(LONG_COLUMNS):
        return True, "long", columns
    for k, name in enumerate(names):
        if name != "id" and name not in IMAGE_COLUMNS and not _COORDINATE.fullmatch(name):
            raise LandmarkFileError(
                path,
                f"line 1, column {k + 1}: unknown column {first[k]!r}: a header is id, x0, y0, "
                f"z0, x1, ... (optionally {', '.join(IMAGE_COLUMNS)}) or {', '.join(LONG_COLUMNS)}",
            )
    count = sum(1 for name in names if name.startswith("x") and _COORDINATE.fullmatch(name))
    wanted = [f"{axis}{k}" for k in range(count) for axis in "xyz"]
    absent = [name for name in ["id", *wanted] if name not in columns]
    if absent or len(wanted) + 1 + len(set(IMAGE_COLUMNS) & set(columns)) != len(names):
        raise LandmarkFileError(
            path,
            f"line 1: the header lacks {', '.join(absent[:5]) or 'matching x/y/z columns'}: it "
            f"needs id and x, y, z for landmarks 0..{count - 1}",
        )
    if ("image_width" in columns) != ("image_height" in columns):
        raise LandmarkFileError(path, "line 1: give both image_width and image_height, or neither")
    return True, "wide", columns


def _read_csv(path: Path) -> LandmarkFile:
    with path.open(newline="", encoding="utf-8-sig") as handle:  # -sig: a BOM is no column
        reader = csv.reader(handle)
        rows = [(reader.line_num, row) for row in reader if any(f.strip() for f in row)]
    if not rows:
        raise LandmarkFileError(path, "no rows")
    header, layout, columns = _csv_layout(path, rows[0][1])
    rows = rows[1:] if header else rows
    if not rows:
        raise LandmarkFileError(path, "a header but no data rows")
    width = len(columns)
    names = sorted(columns, key=columns.get)
    lines = [line for line, _ in rows]

    def number(line: int, row: list[str], name: str, kind: type = float):
        text = row[columns[name]].strip()
        try:
            return kind(text)
        except ValueError:
            what = "a number" if kind is float else "a whole number"
            raise LandmarkFileError(
                path,
                f"line {line}, column {columns[name] + 1} ({name}): {text!r} is not {what}",
            ) from None

    ids = []
    for line, row in rows:
        if len(row) != width:
            raise LandmarkFileError(
                path, f"line {line}: {len(row)} fields, expected {width} ({names[0]}, ...)"
            )
        ids.append(row[columns["id"]].strip())
    if layout == "long":
        index = np.array([number(line, row, "index", int) for line, row in rows])
        xyz = np.array([[number(line, row, a) for a in "xyz"] for line, row in rows])
        return _from_long(path, np.array(ids), index, xyz, lambda r: f"line {lines[r]}")
    ids = _filled_ids(path, ids)
    seen: dict[str, int] = {}
    for face_id, line in zip(ids, lines, strict=True):
        if face_id in seen:
            raise LandmarkFileError(
                path, f"line {line}: id {face_id!r} repeats line {seen[face_id]}"
            )
        seen[face_id] = line
    coordinates = [n for n in names if _COORDINATE.fullmatch(n)]
    order = sorted(coordinates, key=lambda n: (int(n[1:]), n[0]))
    array = np.array([[number(line, row, n) for n in order] for line, row in rows])
    sizes = sources = None
    if "image_width" in columns:
        sizes = [
            [number(line, row, "image_width", int), number(line, row, "image_height", int)]
            for line, row in rows
        ]
    if "source" in columns:
        sources = [row[columns["source"]] for _, row in rows]
    return _validated(path, array.reshape(len(rows), -1, 3), ids, sizes, sources)


def _write_csv(faces: LandmarkFile) -> bytes:
    count = faces.landmarks.shape[1]
    header = ["id", *(f"{axis}{k}" for k in range(count) for axis in "xyz")]
    header += ["image_width", "image_height"] * (faces.image_sizes is not None)
    header += ["source"] * (faces.sources is not None)
    text = io.StringIO()
    out = csv.writer(text, lineterminator="\n")
    out.writerow(header)
    for k, face_id in enumerate(faces.ids):
        row = [face_id, *map(repr, np.asarray(faces.landmarks[k], np.float64).ravel().tolist())]
        row += [] if faces.image_sizes is None else faces.image_sizes[k].tolist()
        row += [] if faces.sources is None else [faces.sources[k]]
        out.writerow(row)
    return text.getvalue().encode()


# --- .json ---------------------------------------------------------------------------------


class _JsonProblem(Exception):
    """A structural problem at a JSON path (keys and indices from the document's root)."""

    def __init__(self, where: tuple, problem: str):
        super().__init__(problem)
        self.where = where
        self.problem = problem


def _json_point(point, where: tuple) -> list[float]:
    values = [point.get(a) for a in "xyz"] if isinstance(point, dict) else point
    if not isinstance(values, list) or len(values) != 3:
        raise _JsonProblem(where, 'a landmark must be {"x": ..., "y": ..., "z": ...} or [x, y, z]')
    for value, axis in zip(values, "xyz", strict=True):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _JsonProblem(where, f"{axis} must be a number, got {json.dumps(value)}")
    return values


def _json_face(face, where: tuple, count: int | None = None) -> list[list[float]]:
    """(L, 3) of one face: a list of landmarks (``count`` of them when given)."""
    if not isinstance(face, list) or not face or len(face) != (count or len(face)):
        got = f"{len(face)} landmarks" if isinstance(face, list) else type(face).__name__
        raise _JsonProblem(
            where, f"a face must be a list of {count or 'one or more'} landmarks, got {got}"
        )
    return [_json_point(point, (*where, k)) for k, point in enumerate(face)]


def _json_faces(faces, where: tuple) -> np.ndarray:
    """(F, L, 3) from a list of faces, each a list of landmarks, or from one face."""
    if not isinstance(faces, list) or not faces:
        raise _JsonProblem(where, "expected a non-empty list of faces")
    head = faces[0]
    if isinstance(head, dict) or (
        isinstance(head, list) and head and not isinstance(head[0], dict | list)
    ):
        return np.array([_json_face(faces, where)])  # one face
    first = _json_face(head, (*where, 0))
    rest = [_json_face(face, (*where, f), len(first)) for f, face in enumerate(faces[1:], 1)]
    return np.array([first, *rest], dtype=np.float64)


def _json_list(document: dict, key: str, count: int, item: Callable, what: str) -> list | None:
    """``document[key]``: None, or a list of ``count`` items (one per face) passing ``item``."""
    value = document.get(key)
    if value is not None and not (
        isinstance(value, list) and len(value) == count and all(map(item, value))
    ):
        raise _JsonProblem((key,), f'"{key}" must be a list of {count} {what}, one per face')
    return value


def _is_text(value) -> bool:
    return isinstance(value, str)


def _is_size(value) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(type(v) is int for v in value)


def _json_document(path: Path, document) -> LandmarkFile:
    if not isinstance(document, dict):
        return _validated(path, _json_faces(document, ()), None)
    if "faces" not in document:
        raise _JsonProblem((), 'expected a list of faces or an object with "faces"')
    array = _json_faces(document["faces"], ("faces",))
    skipped = document.get("skipped", {})
    if not isinstance(skipped, dict):
        raise _JsonProblem(("skipped",), '"skipped" must map image paths to reasons')
    return _validated(
        path,
        array,
        _json_list(document, "ids", len(array), _is_text, "strings"),
        _json_list(document, "image_sizes", len(array), _is_size, "[width, height] pairs"),
        _json_list(document, "sources", len(array), _is_text, "paths"),
        skipped,
    )


def _json_line(text: str, where: tuple) -> str:
    """'line N' of the innermost list or object at ``where`` (parsed again, tracking offsets)."""
    offsets: dict[int, int] = {}

    def tracked(parse):
        def parse_tracked(s_and_end, *args):
            value, end = parse(s_and_end, *args)
            offsets[id(value)] = s_and_end[1] - 1
            return value, end

        return parse_tracked

    decoder = json.JSONDecoder()
    decoder.parse_object = tracked(json.decoder.JSONObject)
    decoder.parse_array = tracked(json.decoder.JSONArray)
    decoder.scan_once = json.scanner.py_make_scanner(decoder)
    node = document = decoder.decode(text)
    offset = offsets.get(id(document), 0)
    for key in where:
        if key is None:
            continue
        try:
            node = node[key]
        except (KeyError, IndexError, TypeError):
            break
        offset = offsets.get(id(node), offset)
    return f"line {text.count(chr(10), 0, offset) + 1}"


def _json_path(where: tuple) -> str:
    return "".join(f"[{k!r}]" if isinstance(k, str) else f"[{k}]" for k in where if k is not None)


def _read_json(path: Path) -> LandmarkFile:
    text = path.read_text(encoding="utf-8")
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LandmarkFileError(
            path, f"line {exc.lineno}, column {exc.colno}: not valid JSON ({exc.msg})"
        ) from None
    try:
        return _json_document(path, document)
    except _JsonProblem as problem:
        at = _json_path(problem.where)
        line = _json_line(text, problem.where) + (f" ({at})" if at else "")
        raise LandmarkFileError(path, f"{line}: {problem.problem}") from None


def _write_json(faces: LandmarkFile) -> bytes:
    document = {
        "ids": faces.ids,
        "faces": [
            [dict(zip("xyz", point, strict=True)) for point in np.asarray(face).tolist()]
            for face in faces.landmarks
        ],
    }
    if faces.image_sizes is not None:
        document["image_sizes"] = faces.image_sizes.tolist()
    if faces.sources is not None:
        document["sources"] = faces.sources
    if faces.skipped:
        document["skipped"] = faces.skipped
    return json.dumps(document).encode()


# --- .parquet ------------------------------------------------------------------------------


def _pyarrow():
    """(pyarrow, pyarrow.compute, pyarrow.parquet), or an ImportError telling how to install it."""
    try:
        import pyarrow
        import pyarrow.compute
        import pyarrow.parquet
    except ImportError as exc:
        raise ImportError(f"Parquet landmark files need pyarrow ({exc}): {PYARROW_HINT}") from None
    return pyarrow, pyarrow.compute, pyarrow.parquet


def _read_parquet(path: Path) -> LandmarkFile:
    try:
        pa, pc, pq = _pyarrow()
    except ImportError as exc:
        raise LandmarkFileError(path, str(exc)) from None
    table = pq.read_table(path)
    names = table.column_names
    where = "row {} (counting from 0)".format
    if "id" not in names or ("landmarks" not in names and not set(LONG_COLUMNS) <= set(names)):
        raise LandmarkFileError(
            path,
            "expected columns id and landmarks (a list of [x, y, z] per face), or "
            f"{', '.join(LONG_COLUMNS)}; got {names}",
        )
    if len(table) == 0:
        raise LandmarkFileError(path, "no landmarks (no rows)")
    for name in names:
        nulls = pc.is_null(table.column(name))
        if pc.any(nulls).as_py():
            raise LandmarkFileError(path, f"{where(pc.index(nulls, True).as_py())}: {name} is null")
    ids = np.array([str(i) for i in table.column("id").to_pylist()])
    if "landmarks" not in names:
        xyz = np.stack([table.column(a).to_numpy() for a in "xyz"], axis=1)
        return _from_long(path, ids, table.column("index").to_numpy(), xyz, where)
    faces = table.column("landmarks").combine_chunks()
    lengths = _list_lengths(pa, pc, path, faces, "'landmarks' must be a list of [x, y, z] per row")
    uneven = np.flatnonzero(lengths != lengths[0])
    if len(uneven):
        raise LandmarkFileError(
            path, f"{where(uneven[0])}: {lengths[uneven[0]]} landmark(s), row 0 has {lengths[0]}"
        )
    count = int(lengths[0])
    points = faces.flatten()
    problem = None
    if points.null_count:
        problem = int(pc.index(pc.is_null(points), True).as_py()), "is null"
    else:
        sizes = _list_lengths(pa, pc, path, points, "each landmark must be a list [x, y, z]")
        if (sizes != 3).any():
            bad = int(np.flatnonzero(sizes != 3)[0])
            problem = bad, f"has {sizes[bad]} coordinates, expected 3"
        elif points.flatten().null_count:
            problem = int(pc.index(pc.is_null(points.flatten()), True).as_py()) // 3, "has a null"
    if problem:
        row, landmark = divmod(problem[0], count)
        raise LandmarkFileError(path, f"{where(row)}: landmark {landmark} {problem[1]}")
    values = points.flatten().to_numpy(zero_copy_only=False)
    sizes = sources = None
    if "image_width" in names and "image_height" in names:
        sizes = np.stack(
            [table.column(c).to_numpy() for c in ("image_width", "image_height")], axis=1
        )
    if "source" in names:
        sources = [str(s) for s in table.column("source").to_pylist()]
    skipped = json.loads((table.schema.metadata or {}).get(b"skipped", b"{}"))
    return _validated(
        path, values.reshape(len(table), count, 3), list(ids), sizes, sources, skipped
    )


def _list_lengths(pa, pc, path: Path, array, problem: str) -> np.ndarray:
    """(N,) lengths of a list-typed Arrow array; raises LandmarkFileError if it holds no lists."""
    kinds = (pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list)
    if not any(kind(array.type) for kind in kinds):
        raise LandmarkFileError(path, f"{problem}, got {array.type}")
    return pc.list_value_length(array).to_numpy(zero_copy_only=False)


def _write_parquet(faces: LandmarkFile) -> bytes:
    pa, _, pq = _pyarrow()
    count = faces.landmarks.shape[1]
    points = pa.FixedSizeListArray.from_arrays(
        pa.array(np.asarray(faces.landmarks, np.float64).ravel()), 3
    )
    columns = {
        "id": pa.array(faces.ids, pa.string()),
        "landmarks": pa.ListArray.from_arrays(
            pa.array(np.arange(len(faces.ids) + 1) * count, pa.int32()), points
        ),
    }
    if faces.image_sizes is not None:
        columns["image_width"] = pa.array(faces.image_sizes[:, 0])
        columns["image_height"] = pa.array(faces.image_sizes[:, 1])
    if faces.sources is not None:
        columns["source"] = pa.array(faces.sources, pa.string())
    table = pa.table(columns, metadata={"skipped": json.dumps(faces.skipped)})
    buffer = pa.BufferOutputStream()
    pq.write_table(table, buffer)
    return buffer.getvalue().to_pybytes()


READERS: dict[str, Callable[[Path], LandmarkFile]] = {
    ".npy": _read_npy,
    ".npz": _read_npz,
    ".csv": _read_csv,
    ".json": _read_json,
    ".parquet": _read_parquet,
}
WRITERS: dict[str, Callable[[LandmarkFile], bytes]] = {
    ".npy": _write_npy,
    ".npz": _write_npz,
    ".csv": _write_csv,
    ".json": _write_json,
    ".parquet": _write_parquet,
}
SUFFIXES = tuple(READERS)
