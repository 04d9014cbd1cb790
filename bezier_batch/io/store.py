"""One Zarr v3 dataset store of nets, metrics and maps: ``OUT/faces.zarr``.

Layout (every array's first axis is the face, in input order; dimension names for xarray):

- ``ids`` (F, ID_BYTES) uint8: each face's id in UTF-8, zero-padded (every Zarr v3 reader has
  uint8; tensorstore has no string type); ``status`` (F,) uint8: 0 not written, 1 ok, 2 failed;
- ``nets`` (F, K, C, 3) float32, C = (p + 1)(q + 1), coefficient c = i (q + 1) + j;
  ``outline`` (F, B, 2) float64, the face region's polygon in (u, v) (the mask channel);
- ``centroid`` (F, 3), ``scale``, ``rmse``, ``max_error``, ``rmse_rel`` (F,) float64;
- one array per map channel (``config.CHANNELS``): (F, H, W) or (F, H, W, 3) at the chosen
  dtype, ``mask`` uint8; failed faces have NaN maps and a 0 mask.

A *shard* (``shard_faces`` consecutive faces) is the unit of work: each array holds it in one
file (the sharding codec, one inner chunk per face for maps and ``NETS_CHUNK`` faces for nets
and outlines; one chunk for the small per-face arrays). The writer encodes those files itself,
with numcodecs, exactly as the arrays' codec metadata says (zarr-python writes them at about
0.6 ms per inner chunk, slower than the fit), each written to a temporary name and renamed into
place; then the arrays grow to cover it and, after its faces' manifest rows, the shard is
recorded in ``shards.jsonl``. ``ShardFiles`` encodes and writes shard files alone (a Ray
actor's part); ``StoreWriter`` adds the arrays and the records (the run's driver). Arrays
start empty and grow as shards are written, ahead of them in steps (the store's length, at most
``GROW_SHARDS`` shards), so a stream of unknown length needs no count and the arrays' metadata
is rewritten a few times a run, not once a shard; shards may finish out of order, and faces of
a shard not yet written (or past the last written, until the run's end cuts the arrays to the
input's count) read as fill values (status 0).
"""

from __future__ import annotations

import asyncio
import errno
import json
import math
import os
import shutil
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .._version import __version__
from ..config import CHANNELS, HOST_CHANNELS, ConfigError, FitConfig, GridSpec
from . import atomic, manifest

STORE_NAME = "faces.zarr"
RECORDS = "shards.jsonl"  # beside the store (a file inside it would trouble zarr's listing)
FORMAT = "bezier-batch faces store"
FORMAT_VERSION = 2  # 2: ids as zero-padded UTF-8 bytes (1: a Zarr string array, still read)
ID_BYTES = 256  # bytes of UTF-8 a face id keeps in ``ids`` (a longer one is cut at a character)
#: --store-codec -> (Blosc compressor name, level); both through the Zarr v3 core ``blosc``
#: codec (byte shuffle for floats, bit shuffle for uint8), which every Zarr v3 reader has.
STORE_CODECS = {"lz4": ("lz4", 5), "zstd": ("zstd", 1), "none": None}
#: chosen from the measured table in docs/stores.md: mostly 2-4x zstd's encode speed for at most
#: 13% more bytes
DEFAULT_STORE_CODEC = "lz4"
STORE_DTYPES = {"half": "float16", "float": "float32"}
STATUS = {"not written": 0, "ok": 1, "failed": 2}
EXPORTS = ("exr", "png", "npz")
EXPORT_BATCH = 32  # faces decoded or read at a time by ``export``
SHARD_BYTES = 128 << 20  # target uncompressed bytes of a shard (the default lands in 90-181 MB)
MAX_SHARD_FACES = 32768  # nets only: about 100 MB of nets a shard
NETS_CHUNK = 256  # faces per inner chunk of nets and outlines
GROW_SHARDS = 64  # the arrays grow by at most this many shards at a time (``grow``)
WRITE_ATTEMPTS = 3
SHARD_WRITERS = 2  # threads writing whole shards (the encoding is done before, in parallel)
WRITES_WAITING = 4  # shards encoded and waiting to be written, at most
UNITS = "prepared landmark units: MediaPipe normalised image units, centred, divided by scale"
FRAME = "x right, y up, z toward the camera; centred on the landmarks' centroid"
PIXEL = "row i, column j: u = (j + 0.5) / W, v = 1 - (i + 0.5) / H; row 0 is the top"
CHANNEL_NOTES = {
    "depth": "z of the surface (bbox: depth map; canonical: UV displacement map)",
    "position": "x, y, z of the surface",
    "normal": "unit normal (x, y, z) from analytic derivatives",
    "mask": "1 inside the face outline, 0 outside and for failed faces",
}


class StoreError(ConfigError):
    """A path that is not a bezier-batch store, or a store that cannot be used as asked."""


@dataclass(frozen=True)
class ArraySpec:
    """One array of the store: per-face ``shape`` and ``dtype``, ``dims`` (face first),
    ``inner`` faces per inner chunk of a shard (None: one plain chunk a shard), ``fill``."""

    name: str
    shape: tuple[int, ...]
    dtype: str
    dims: tuple[str, ...]
    inner: int | None
    fill: object
    description: str

    @property
    def face_bytes(self) -> int:
        return 16 if self.dtype == "str" else math.prod(self.shape) * np.dtype(self.dtype).itemsize


@dataclass(frozen=True)
class StoreOptions:
    """What a store holds: ``grid``, ``channels`` (may be empty: nets and metrics only),
    ``dtype`` (half or float maps), ``codec`` (of STORE_CODECS), ``shard_faces`` (None:
    ``auto_shard_faces``) and ``outline_points`` (B, the outline polygon's vertices)."""

    grid: GridSpec
    channels: tuple[str, ...]
    dtype: str = "half"
    codec: str = DEFAULT_STORE_CODEC
    shard_faces: int | None = None
    outline_points: int = 36

    def __post_init__(self) -> None:
        if self.codec not in STORE_CODECS:
            raise ConfigError(
                f"store codec must be one of {', '.join(STORE_CODECS)}, got {self.codec!r}"
            )
        if self.dtype not in STORE_DTYPES:
            raise ConfigError(f"dtype must be one of {', '.join(STORE_DTYPES)}, got {self.dtype!r}")
        if self.shard_faces is not None and self.shard_faces < 1:
            raise ConfigError(f"--shard-faces must be >= 1, got {self.shard_faces}")


def store_arrays(config: FitConfig, options: StoreOptions, faces: int = 0) -> list[ArraySpec]:
    """The arrays of a store; ``faces``: the shard size (sets the inner chunks of nets)."""
    inner = math.gcd(faces, NETS_CHUNK) if faces else NETS_CHUNK
    h, w = options.grid.shape
    arrays = [
        ArraySpec(
            "ids",
            (ID_BYTES,),
            "uint8",
            ("face", "id_byte"),
            None,
            0,
            f"face id: UTF-8, zero-padded to {ID_BYTES} bytes (a longer id cut at a character); "
            "bytes(row).rstrip(b'\\0').decode()",
        ),
        ArraySpec("status", (), "uint8", ("face",), None, 0, "0 not written, 1 ok, 2 failed"),
        ArraySpec(
            "nets",
            (config.layout.count, config.coefficients, 3),
            "float32",
            ("face", "patch", "coefficient", "xyz"),
            inner,
            float("nan"),
            "control points: patch k = r * cols + c, coefficient c = i * (q + 1) + j",
        ),
        ArraySpec(
            "outline",
            (options.outline_points, 2),
            "float64",
            ("face", "outline_point", "uv"),
            inner,
            float("nan"),
            "the face region's polygon in (u, v), for the mask",
        ),
        ArraySpec(
            "smoothness", (), "float64", ("face",), None, float("nan"), "smoothness fitted with"
        ),
        ArraySpec("centroid", (3,), "float64", ("face", "xyz"), None, float("nan"), FRAME),
        ArraySpec("scale", (), "float64", ("face",), None, float("nan"), "normalisation scale"),
        ArraySpec("rmse", (), "float64", ("face",), None, float("nan"), "RMSE at the landmarks"),
        ArraySpec("max_error", (), "float64", ("face",), None, float("nan"), "largest error"),
        ArraySpec(
            "rmse_rel", (), "float64", ("face",), None, float("nan"), "RMSE / the face's extent"
        ),
    ]
    if config.base == "canonical":
        arrays.append(
            ArraySpec(
                "alignment",
                (4, 4),
                "float64",
                ("face", "row", "column"),
                inner,
                float("nan"),
                "similarity from the canonical face (cm) to the prepared frame: the surface is "
                "R (s B + D) + t, with B the canonical base and D the nets' displacement",
            )
        )
    if config.rendered:
        arrays.append(
            ArraySpec(
                "box",
                (4,),
                "float64",
                ("face", "bound"),
                inner,
                float("nan"),
                "the maps' x-y box lo_x, lo_y, hi_x, hi_y (prepared frame): the canonical-base "
                "surface is rendered over it",
            )
        )
    for name in options.channels:
        vector = CHANNELS[name] > 1
        arrays.append(
            ArraySpec(
                name,
                (h, w, CHANNELS[name]) if vector else (h, w),
                "uint8" if name == "mask" else STORE_DTYPES[options.dtype],
                ("face", "y", "x", "xyz") if vector else ("face", "y", "x"),
                1,
                0 if name == "mask" else float("nan"),
                CHANNEL_NOTES.get(name, name),
            )
        )
    return arrays


def auto_shard_faces(config: FitConfig, options: StoreOptions) -> int:
    """Faces a shard: the power of two nearest SHARD_BYTES uncompressed, 1..MAX_SHARD_FACES."""
    per_face = sum(a.face_bytes for a in store_arrays(config, options))
    faces = 2 ** round(math.log2(max(SHARD_BYTES / per_face, 1)))
    return int(min(max(faces, 1), MAX_SHARD_FACES))


def store_attributes(config: FitConfig, options: StoreOptions, shard_faces: int) -> dict:
    """The group's ``bezier_batch`` attribute: what the store holds and how to read it."""
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "software": f"bezier-batch {__version__}",
        "config": config.to_dict(),
        "store": {
            "grid": list(options.grid.shape),
            "channels": list(options.channels),
            "dtype": options.dtype,
            "codec": options.codec,
            "shard_faces": shard_faces,
        },
        "map": "depth" if config.param == "bbox" else "uv displacement",
        "units": UNITS,
        "normalisation": config.normalise,
        "frame": FRAME,
        "pixel": PIXEL,
        "channels": {name: CHANNEL_NOTES.get(name, name) for name in options.channels},
        "status": STATUS,
    }


# -- encoding: shards exactly as the arrays' codec metadata says ---------------------------------


def encode_ids(ids: Sequence[str]) -> np.ndarray:
    """(n, ID_BYTES) uint8: each id's UTF-8, zero-padded; an id longer than ID_BYTES is cut at
    the last whole character that fits."""
    data = []
    for face_id in ids:
        raw = face_id.encode("utf-8")
        if len(raw) > ID_BYTES:
            raw = raw[:ID_BYTES].decode("utf-8", "ignore").encode("utf-8")
        data.append(raw)
    return np.array(data, dtype=f"S{ID_BYTES}").view(np.uint8).reshape(len(data), ID_BYTES)


def decode_ids(values: np.ndarray) -> list[str]:
    """The ids of an ``ids`` array: (n, W) zero-padded UTF-8 bytes, or (n,) strings (format 1)."""
    values = np.asarray(values)
    if values.ndim == 1:
        return [str(i) for i in values]
    rows = np.ascontiguousarray(values, np.uint8).view(f"S{values.shape[1]}").reshape(-1)
    return [row.decode("utf-8") for row in rows.tolist()]


def _shuffle(spec: ArraySpec) -> str:
    """Blosc's shuffle of an array: none for the ids' text, bit shuffle for the uint8 mask, byte
    shuffle for numbers of several bytes."""
    if spec.name == "ids" or spec.dtype == "str":
        return "noshuffle"
    return "bitshuffle" if spec.dtype == "uint8" else "shuffle"


def _compressor(codec: str, spec: ArraySpec):
    """The numcodecs compressor of ``codec`` for the array ``spec`` (None: no compression)."""
    import numcodecs

    if STORE_CODECS[codec] is None:
        return None
    cname, level = STORE_CODECS[codec]
    shuffle = getattr(numcodecs.Blosc, _shuffle(spec).upper())
    return numcodecs.Blosc(cname=cname, clevel=level, shuffle=shuffle)


def _zarr_codecs(spec: ArraySpec, codec: str):
    """(serializer, compressors) for zarr-python's create_array, matching ``_Encoder``."""
    from zarr.codecs import BloscCodec, BytesCodec, VLenUTF8Codec

    serializer = VLenUTF8Codec() if spec.dtype == "str" else BytesCodec(endian="little")
    if STORE_CODECS[codec] is None:
        return serializer, None
    cname, level = STORE_CODECS[codec]
    typesize = 1 if spec.dtype == "str" else np.dtype(spec.dtype).itemsize
    blosc = BloscCodec(cname=cname, clevel=level, shuffle=_shuffle(spec), typesize=typesize)
    return serializer, (blosc,)


class _Encoder:
    """Encodes one array's shard file: inner chunks [bytes | vlen-utf8, blosc] and, for sharded
    arrays, the index (offset, nbytes) uint64 pairs + its CRC32C at the end."""

    def __init__(self, spec: ArraySpec, codec: str):
        self.spec = spec
        self.compress = _compressor(codec, spec)

    def chunk(self, values: np.ndarray) -> bytes:
        if self.spec.dtype == "str":
            import numcodecs

            raw = numcodecs.VLenUTF8().encode(np.asarray(values, dtype=object))
        else:
            raw = np.ascontiguousarray(values, dtype=np.dtype(self.spec.dtype).newbyteorder("<"))
        if self.compress is not None:
            return bytes(self.compress.encode(raw))
        return raw.tobytes() if isinstance(raw, np.ndarray) else bytes(raw)

    def shard(self, values: np.ndarray, count: int) -> bytes:
        """values (N, ...) of one shard, the first ``count`` of which are faces."""
        if self.spec.inner is None:
            return self.chunk(values)
        inner = self.spec.inner
        parts = [self.chunk(values[n : n + inner]) for n in range(0, count, inner)]
        return self.assemble(parts, len(values) // inner)

    @staticmethod
    def assemble(parts: list[bytes | None], slots: int) -> bytes:
        """A shard of ``slots`` inner chunks from the encoded ones (None: missing, read as the
        fill value): the chunks, then the index and its CRC32C."""
        import google_crc32c

        index = np.full((slots, 2), np.iinfo(np.uint64).max, np.dtype("<u8"))
        offset = 0
        for n, part in enumerate(parts):
            if part is not None:
                index[n] = offset, len(part)
                offset += len(part)
        table = index.tobytes()
        crc = np.uint32(google_crc32c.value(table)).astype("<u4").tobytes()
        return b"".join([*(p for p in parts if p is not None), table, crc])


# -- the store on disk --------------------------------------------------------------------------


def _atomic_store(root: Path):
    """zarr-python's LocalStore whose writes go to a temporary file renamed into place."""
    from zarr.storage import LocalStore

    class AtomicStore(LocalStore):
        async def set(self, key, value) -> None:
            path = self.root / key
            path.parent.mkdir(parents=True, exist_ok=True)
            await asyncio.to_thread(atomic.write_bytes, path, value.to_bytes())

    return AtomicStore(root)


def _identity(attributes: dict) -> list:
    """What must match for a run to add to a store: format, fit configuration, store layout."""
    values = json.loads(json.dumps(attributes))
    return [values.get("format_version"), values.get("config"), values.get("store")]


def _check_path(path: Path) -> None:
    if path.is_file() or (path.exists() and not path.is_dir()):
        raise StoreError(f"{path} is a file, not a Zarr store: remove it or choose another -o")


def records_path(path: Path) -> Path:
    """The shard records of the store at ``path``: ``shards.jsonl`` beside it."""
    return Path(path).parent / RECORDS


def read_records(path: Path) -> dict[int, dict]:
    """shard -> its last record for the store at ``path`` (a line cut off by a kill is
    skipped)."""
    records: dict[int, dict] = {}
    file = records_path(path)
    if file.exists():
        for line in file.read_text(encoding="utf-8").splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            records[record["shard"]] = record
    return records


class ShardFiles:
    """The shard files of the store at ``path``: encodes and writes them, touching nothing else
    (a Ray actor's side of the store; ``StoreWriter`` adds the arrays and the records)."""

    def __init__(self, path: Path, config: FitConfig, options: StoreOptions):
        self.path, self.config, self.options = Path(path), config, options
        self.faces = options.shard_faces or auto_shard_faces(config, options)
        self.specs = store_arrays(config, options, self.faces)
        self.encoders = [_Encoder(spec, options.codec) for spec in self.specs]

    def shard_file(self, spec: ArraySpec, shard: int) -> Path:
        return self.path / spec.name / "c" / str(shard) / Path(*(["0"] * len(spec.shape)))

    def buffers(self) -> dict[str, np.ndarray]:
        """Empty shard buffers of the arrays other than maps: name -> (shard_faces, ...)
        filled with each array's fill."""
        return {
            s.name: np.full(
                (self.faces, *s.shape), s.fill, dtype=object if s.dtype == "str" else s.dtype
            )
            for s in self.specs
            if s.name not in CHANNELS
        }

    def shard(self) -> _Shard:
        """An empty shard to gather faces in."""
        names = [s.name for s in self.specs if s.name in CHANNELS]
        return _Shard(self.buffers(), {name: [None] * self.faces for name in names})

    def encode_maps(self, values: dict[str, np.ndarray], at: np.ndarray, chunks: dict) -> None:
        """Encode faces ``at`` of ``values`` (name -> (n, H, W[, 3]) float maps) into their
        inner chunks: ``chunks[name][slot]`` for each (position, slot) pair of ``at``."""
        for spec, encoder in zip(self.specs, self.encoders, strict=True):
            if spec.name in CHANNELS:
                for position, slot in at:
                    chunks[spec.name][slot] = encoder.chunk(values[spec.name][position])

    def write_files(self, shard: int, count: int, buffers: dict, chunks: dict) -> int:
        """Write every array's file of ``shard`` (its first ``count`` faces: ``buffers`` of
        the small arrays, encoded ``chunks`` of the maps), each atomically; returns the bytes
        written. Raises OSError (ENOSPC: the disk is full)."""
        written = 0
        for spec, encoder in zip(self.specs, self.encoders, strict=True):
            if spec.name in CHANNELS:
                data = encoder.assemble(chunks[spec.name], self.faces)
            else:
                data = encoder.shard(buffers[spec.name], count)
            target = self.shard_file(spec, shard)
            target.parent.mkdir(parents=True, exist_ok=True)
            atomic.write_bytes(target, data)
            written += len(data)
        return written

    def write_shard(self, shard: int, ids: list[str], prints: list, state: _Shard) -> dict | str:
        """Write a gathered shard's files (``ids``, ``prints``: its faces' ids and landmark
        fingerprints), retrying transient errors; returns its record, or the message when the
        disk is full."""
        state.buffers["ids"][: len(ids)] = encode_ids(ids)
        record = {"shard": shard, "first": shard * self.faces, "count": len(ids), "ids": ids}
        record["fingerprints"] = prints
        for attempt in range(1, WRITE_ATTEMPTS + 1):
            try:
                size = self.write_files(shard, len(ids), state.buffers, state.chunks)
                break
            except OSError as exc:
                if exc.errno == errno.ENOSPC:
                    return f"disk full while writing shard {shard} into {self.path}"
                if attempt == WRITE_ATTEMPTS:
                    raise
                time.sleep(0.05 * 4**attempt)
        record.update(bytes=size, failed=state.failed)
        return record


class StoreWriter(ShardFiles):
    """The store of a run: opens or creates ``path``, writes shards, records them.

    A store of another configuration is refused (ConfigError) when it holds recorded shards,
    unless ``overwrite`` (then it is made anew). Records whose files are missing are dropped.
    """

    def __init__(
        self, path: Path, config: FitConfig, options: StoreOptions, overwrite: bool = False
    ):
        import zarr

        _check_path(path)
        super().__init__(path, config, options)
        self.attributes = store_attributes(config, options, self.faces)
        records = {} if overwrite else read_records(path)
        old = self._old_attributes()
        if old is None and path.exists() and any(path.iterdir()) and not overwrite:
            raise StoreError(
                f"{path} exists and is not a bezier-batch store: remove it or choose another -o"
            )
        same = old is not None and _identity(old) == _identity(self.attributes)
        same = same and all((path / spec.name / "zarr.json").exists() for spec in self.specs)
        if records and not same and not overwrite:
            raise ConfigError(
                f"{path} holds {len(records)} shards made with another configuration (see its "
                "zarr.json): pass --overwrite to redo them, or choose another -o"
            )
        if not same or overwrite:
            shutil.rmtree(path, ignore_errors=True)
            old, records = None, {}
        self.store = _atomic_store(path)
        if old is None:
            group = zarr.create_group(self.store, attributes={"bezier_batch": self.attributes})
            for spec in self.specs:
                self._create(group, spec)
        self.group = zarr.open_group(self.store, mode="r+")
        self._remove_partials()
        self.records = {s: r for s, r in records.items() if self._on_disk(s)}
        self.length = self.group["status"].shape[0]
        self.covered = self.length  # faces the arrays held before, or written in this run
        self.stale = False  # faces of earlier records left the store: manifest rows to drop
        self.lock = threading.Lock()
        lines = "".join(json.dumps(r) + "\n" for r in self.records.values())
        atomic.write_bytes(records_path(path), lines.encode())

    def _old_attributes(self) -> dict | None:
        try:
            return json.loads((self.path / "zarr.json").read_text())["attributes"]["bezier_batch"]
        except (OSError, KeyError, ValueError, TypeError):
            return None

    def _create(self, group, spec: ArraySpec) -> None:
        serializer, compressors = _zarr_codecs(spec, self.options.codec)
        shape = (self.faces, *spec.shape)
        inner = (spec.inner, *spec.shape) if spec.inner is not None else shape
        group.create_array(
            spec.name,
            shape=(0, *spec.shape),
            dtype=str if spec.dtype == "str" else spec.dtype,
            chunks=inner,
            shards=shape if spec.inner is not None else None,
            serializer=serializer,
            compressors=compressors,
            fill_value=spec.fill,
            dimension_names=spec.dims,
            attributes={"description": spec.description},
        )

    def keep(self, finished: dict[str, dict]) -> dict[str, dict]:
        """The finished manifest rows (id -> row) whose faces are in recorded shards."""
        stored = {i for record in self.records.values() for i in record["ids"]}
        return {face_id: row for face_id, row in finished.items() if face_id in stored}

    def _on_disk(self, shard: int) -> bool:
        return all(self.shard_file(spec, shard).exists() for spec in self.specs)

    def _remove_partials(self) -> None:
        for folder, _, files in os.walk(self.path):
            for name in files:
                if name.startswith(".") and name.endswith(atomic.TEMP_SUFFIX):
                    Path(folder, name).unlink(missing_ok=True)

    def grow(self, shard: int, count: int) -> None:
        """Grow the arrays to cover ``shard`` of ``count`` faces (once its files are written):
        by at least the store's length and at most GROW_SHARDS shards at a time, so a run of
        S shards rewrites the arrays' metadata about log2(S) times (then once every
        GROW_SHARDS shards), not once a shard. The faces past the input's written shards read
        as not written (status 0) until ``finish`` cuts the arrays to the input's count."""
        with self.lock:
            end = shard * self.faces + count
            self.covered = max(self.covered, end)
            if end > self.length:
                step = min(max(self.length, self.faces), GROW_SHARDS * self.faces)
                self.resize(max(end, self.length + step))

    def commit(self, record: dict) -> None:
        """Record a written shard (after its faces' manifest rows)."""
        with open(records_path(self.path), "a", encoding="utf-8") as file:
            file.write(json.dumps(record) + "\n")
        self.records[record["shard"]] = record

    def resize(self, faces: int) -> None:
        """Set every array's face count (metadata only, each written atomically; ``status``,
        whose length the reader takes, last)."""
        for spec in sorted(self.specs, key=lambda s: s.name == "status"):
            self.group[spec.name].resize((faces, *spec.shape))
        self.length = faces

    def finish(self, total: int) -> None:
        """The input held ``total`` faces: drop shards past it, so the store ends with them
        (faces of the store's arrays past what was written before, or in this run, only the
        growth's room: cut, no rows to drop)."""
        if total >= self.length:
            return
        self.stale = self.stale or total < self.covered
        self.resize(total)
        last = -(-total // self.faces)
        self.records = {s: r for s, r in self.records.items() if s < last}
        lines = "".join(json.dumps(r) + "\n" for r in self.records.values())
        atomic.write_bytes(records_path(self.path), lines.encode())


# -- the dispatcher's side: faces in input order -> shards --------------------------------------


@dataclass
class Admitted:
    """A face let through by ``ShardSink.admit``: ``index`` its place in the store; ``stored``
    its shard is recorded and matches the input (``reason``: its failure there, if any)."""

    item: object
    index: int
    stored: bool = False
    reason: str | None = None


@dataclass
class _Shard:
    """A shard being gathered: buffers of the small arrays, the maps' encoded inner chunks
    (name -> one per slot, None until written), faces resolved so far, manifest lines (ok
    faces)."""

    buffers: dict[str, np.ndarray]
    chunks: dict[str, list[bytes | None]]
    resolved: int = 0
    lines: list[str] = field(default_factory=list)
    shares: list[float] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)

    def fill(self, files: ShardFiles, at: np.ndarray, slots: np.ndarray, values: dict) -> None:
        """Copy faces ``at`` of ``values`` (name -> (n, ...) of the store's arrays) into
        ``slots``, status ok, and encode their maps."""
        for name, buffer in self.buffers.items():
            if name in values:
                buffer[slots] = values[name][at]
        self.buffers["status"][slots] = STATUS["ok"]
        files.encode_maps(values, list(zip(at, slots, strict=True)), self.chunks)

    def fail(self, slot: int, reason: str) -> None:
        """A face that failed: status failed (its maps stay NaN), ``reason`` recorded."""
        self.buffers["status"][slot] = STATUS["failed"]
        self.failed[str(slot)] = reason


#: done(lines, shares, disk_full message or None, commit or None), called in a writer thread
Done = Callable[[list[str], list[float], str | None, Callable[[], None] | None], None]


class ShardSink:
    """Gathers a run's faces into shards and writes each whole on a thread pool.

    The reader calls ``admit`` for every face in input order (face i goes to shard
    i // shard_faces) and ``end`` when the input is over; workers call ``put`` with fitted
    faces (their maps are encoded on ``threads`` threads straight from the host buffers,
    then ``release`` gives the buffers back), failures come through ``failed``. A recorded
    shard is verified face by face against the input (its faces held until it is complete):
    when its ids match, its faces come back ``stored``; otherwise the shard is redone.
    ``rows``: make the manifest rows of ok faces (when no other output writes them). ``done``
    reports each written shard; the caller runs its commit after the rows are in the
    manifest. At most WRITES_WAITING shards wait to be written (then encoding waits, and so
    do the workers).
    """

    def __init__(self, writer: StoreWriter, threads: int, rows: bool, done: Done, stopped):
        self.writer, self.rows, self.done, self.stopped = writer, rows, done, stopped
        self.faces = writer.faces
        self.lock = threading.Lock()
        self.shards: dict[int, _Shard] = {}
        self.keys: dict[int, list[tuple[str, str | None]]] = {}  # (id, fingerprint) a face
        self.total: int | None = None
        self.count = 0
        self.held: list[Admitted] = []
        self.verified: set[int] = set()
        self.invalid: set[int] = set()
        self.pool = ThreadPoolExecutor(max_workers=max(1, threads), thread_name_prefix="encode")
        self.writes = ThreadPoolExecutor(max_workers=SHARD_WRITERS, thread_name_prefix="shard")
        self.slots = threading.Semaphore(WRITES_WAITING)
        self.failure: BaseException | None = None

    def admit(self, item, face_id: str, fingerprint: str | None = None) -> list[Admitted]:
        """Give the next face of the input (its id and landmarks' fingerprint) its index;
        returns the faces let through now."""
        index, self.count = self.count, self.count + 1
        shard, slot = divmod(index, self.faces)
        record = self.writer.records.get(shard) if shard not in self.invalid else None
        out: list[Admitted] = []
        key = (face_id, fingerprint)
        if record is not None:
            if slot < len(record["ids"]) and _key(record, slot) in (key, (face_id, None)):
                self.held.append((Admitted(item, index), key))
                if len(self.held) == self.faces:
                    out += self._release(shard, stored=True)
                return out
            self.invalid.add(shard)
            self.writer.stale = True
            out += self._release(shard, stored=False)
        self._expect(index, key)
        return [*out, Admitted(item, index)]

    def end(self) -> list[Admitted]:
        """The input is over: returns the faces still held; completes the last shard."""
        out: list[Admitted] = []
        if self.held:
            shard = self.held[0][0].index // self.faces
            complete = len(self.held) == len(self.writer.records[shard]["ids"])
            out = self._release(shard, stored=complete)
        with self.lock:
            self.total = self.count
            for shard in list(self.shards):
                self._maybe_write(shard)
        return out

    def _release(self, shard: int, stored: bool) -> list[Admitted]:
        held, self.held = self.held, []
        if stored:
            self.verified.add(shard)
            failed = self.writer.records[shard].get("failed", {})
            for face, _ in held:
                face.stored = True
                face.reason = failed.get(str(face.index - shard * self.faces))
        else:
            for face, key in held:
                self._expect(face.index, key)
        return [face for face, _ in held]

    def _expect(self, index: int, key: tuple[str, str | None]) -> None:
        self.keys.setdefault(index // self.faces, []).append(key)

    def put(
        self,
        indices: np.ndarray,
        ids: list[str],
        values: dict[str, np.ndarray],
        metrics: dict[str, list],
        release: Callable[[], None],
    ) -> None:
        """Fitted faces at store ``indices`` (n,) with ``ids``: name -> (n, ...) values of the
        store's arrays (maps as float, converted when encoded), ``metrics`` columns (their
        manifest rows, with ``rows``); ``release`` is called once the values are no longer
        read (at once, or after encoding on the pool)."""
        shards = indices // self.faces
        parts = [int(s) for s in np.unique(shards) if s not in self.verified]
        left = [len(parts)]
        if not parts:
            release()
        for shard in parts:
            at = np.flatnonzero(shards == shard)
            with self.lock:
                state = self._state(shard)
            task = (shard, state, at, indices[at] - shard * self.faces, ids, values, metrics)
            self.pool.submit(self._encode, *task, left, release)

    def _encode(self, shard, state, at, slots, ids, values, metrics, left, release) -> None:
        """Copy and encode faces ``at`` into ``state`` (a pool thread), then resolve them."""
        try:
            if self.stopped():
                return
            state.fill(self.writer, at, slots, values)
            lines = ok_lines(ids, at, metrics) if self.rows else []
            with self.lock:
                state.lines += lines
                state.shares += values["rmse_rel"][at].tolist() if self.rows else []
                state.resolved += len(at)
                self._maybe_write(shard)
        except BaseException as exc:  # noqa: BLE001 (reported by the pipeline)
            self.failure = self.failure or exc
        finally:
            with self.lock:
                left[0] -= 1
                last = left[0] == 0
            if last:
                release()

    def failed(self, index: int, reason: str) -> None:
        """A face that failed before it was written: status failed, NaN maps."""
        shard, slot = divmod(index, self.faces)
        if shard in self.verified:
            return
        with self.lock:
            state = self._state(shard)
            state.fail(slot, reason)
            state.resolved += 1
            self._maybe_write(shard)

    def _state(self, shard: int) -> _Shard:
        if shard not in self.shards:
            self.shards[shard] = self.writer.shard()
        return self.shards[shard]

    def _expected(self, shard: int) -> int:
        """Faces of ``shard``: all but the last, known once the input is over."""
        if self.total is None:
            return self.faces
        return min(self.faces, self.total - shard * self.faces)

    def _maybe_write(self, shard: int) -> None:
        """Submit ``shard`` once all its faces are resolved (called with the lock held)."""
        state = self.shards[shard]
        if state.resolved != self._expected(shard):
            return
        del self.shards[shard]
        ids, prints = (list(column) for column in zip(*self.keys.pop(shard), strict=True))
        while not self.slots.acquire(timeout=0.1):
            if self.stopped():
                return
        self.writes.submit(self._write, shard, ids, prints, state)

    def _write(self, shard: int, ids: list[str], prints: list, state: _Shard) -> None:
        try:
            if self.stopped():
                return
            record = self.writer.write_shard(shard, ids, prints, state)
            if isinstance(record, str):  # the disk is full
                self.done([], [], record, None)
                return
            self.writer.grow(shard, len(ids))
            self.done(state.lines, state.shares, None, lambda: self.writer.commit(record))
        except BaseException as exc:  # noqa: BLE001 (reported by the pipeline)
            self.failure = self.failure or exc
        finally:
            self.slots.release()

    def close(self) -> None:
        """Wait for the faces being encoded and the shards being written."""
        self.pool.shutdown(wait=True)
        self.writes.shutdown(wait=True)


def _key(record: dict, slot: int) -> tuple[str, str | None]:
    """(id, landmarks fingerprint) of a recorded face."""
    prints = record.get("fingerprints")
    return record["ids"][slot], prints[slot] if prints else None


def ok_line(face_id: str, metrics: dict) -> str:
    """The manifest line of a face whose only output is the store."""
    return manifest.line({"id": face_id, "status": "ok", "reason": None, **metrics, "files": []})


def ok_lines(ids: list[str], at: np.ndarray, metrics: dict[str, Sequence]) -> list[str]:
    """The manifest lines of faces ``at`` (``ids``, ``metrics`` columns: lists or arrays) whose
    only output is the store: ``ok_line`` of each, made in one pass (``manifest.lines``)."""
    at = np.asarray(at, np.int64)
    columns = {
        name: column[at] if isinstance(column, np.ndarray) else [column[i] for i in at.tolist()]
        for name, column in metrics.items()
    }
    fields = {"id": [ids[i] for i in at.tolist()], "status": "ok", "reason": None, **columns}
    fields["files"] = []
    return manifest.lines(fields, len(at), frozenset({"status", "reason", "files"}))


# -- reading ------------------------------------------------------------------------------------


Selection = int | slice | Sequence[int] | Sequence[str] | str | np.ndarray


def open_store(path: str | Path) -> FaceStore:
    """A lazy view of a store (``OUT/faces.zarr``, or the run's folder ``OUT``)."""
    return FaceStore(path)


class FaceStore:
    """A store of faces, read lazily through zarr-python.

    ``sel`` (every method): an int, a slice, a sequence of indices, a face id or a sequence
    of ids; results always keep the face axis: (n, ...).
    """

    def __init__(self, path: str | Path):
        import zarr

        path = Path(path)
        _check_path(path)
        if not (path / "zarr.json").exists() and (path / STORE_NAME / "zarr.json").exists():
            path = path / STORE_NAME
        if not (path / "zarr.json").exists():
            raise StoreError(f"{path} is not a Zarr store (no zarr.json): give OUT/{STORE_NAME}")
        self.path = path
        self.group = zarr.open_group(path, mode="r")
        attributes = self.group.attrs.get("bezier_batch")
        if not isinstance(attributes, dict) or attributes.get("format") != FORMAT:
            raise StoreError(f"{path} is a Zarr store but not a bezier-batch store")
        self.attributes = attributes
        self.config = FitConfig.from_dict(attributes["config"])
        stored = attributes["store"]
        self.grid = GridSpec(*stored["grid"])
        self.channels = tuple(stored["channels"])
        self.dtype = stored["dtype"]
        self._ids: list[str] | None = None
        self._index: dict[str, int] | None = None

    def __len__(self) -> int:
        return self.group["status"].shape[0]

    def __repr__(self) -> str:
        return f"FaceStore({str(self.path)!r}: {len(self)} faces, channels {self.channels})"

    @property
    def ids(self) -> list[str]:
        if self._ids is None:
            self._ids = decode_ids(self.group["ids"][:])
        return self._ids

    @property
    def status(self) -> np.ndarray:
        """(F,) uint8: 0 not written, 1 ok, 2 failed."""
        return np.asarray(self.group["status"][:])

    def index(self, face_id: str) -> int:
        if self._index is None:
            self._index = {face_id: n for n, face_id in enumerate(self.ids)}
        if face_id not in self._index:
            raise KeyError(f"no face {face_id!r} in {self.path}")
        return self._index[face_id]

    def indices(self, sel: Selection) -> np.ndarray:
        """(n,) int64 indices of a selection."""
        if isinstance(sel, str):
            return np.array([self.index(sel)])
        if isinstance(sel, slice):
            return np.arange(len(self))[sel]
        if isinstance(sel, (int, np.integer)):
            index = int(sel) + (len(self) if sel < 0 else 0)
            if not 0 <= index < len(self):
                raise IndexError(f"face {sel} out of range for {len(self)} faces")
            return np.array([index])
        items = list(sel)
        if items and all(isinstance(i, str) for i in items):
            return np.array([self.index(i) for i in items], np.int64)
        indices = np.asarray(items, np.int64).reshape(-1)
        if indices.size and (indices.min() < -len(self) or indices.max() >= len(self)):
            raise IndexError(f"face indices out of range for {len(self)} faces")
        return indices % max(len(self), 1)

    def read(self, name: str, sel: Selection) -> np.ndarray:
        """(n, ...) values of array ``name`` for the selected faces."""
        array = self.group[name]
        indices = self.indices(sel)
        if indices.size == 0:
            return np.zeros((0, *array.shape[1:]), array.dtype)
        lo, hi = int(indices.min()), int(indices.max()) + 1
        if np.array_equal(indices, np.arange(lo, hi)):
            return np.asarray(array[lo:hi])
        order = np.unique(indices)
        values = np.asarray(array.oindex[order])
        return values[np.searchsorted(order, indices)]

    def nets(self, sel: Selection):
        """The selected faces' ControlNets (nets (n, K, p+1, q+1, 3) float32 as stored, their
        outlines, smoothness and, with the canonical base, alignments (n, 4, 4), and boxes (n,
        4) when rendered over the x-y box; ``counts`` zeros and ``cond`` ones: not stored),
        ready for ``surface.evaluate``."""
        from ..reference import ControlNets

        p, q = self.config.degree
        nets = self.read("nets", sel)
        nets = nets.reshape(len(nets), self.config.layout.count, p + 1, q + 1, 3)
        shape = nets.shape[:2]
        alignment = self.read("alignment", sel) if self.config.base == "canonical" else None
        return ControlNets(
            self.config,
            nets,
            np.zeros(shape, np.int64),
            np.ones(shape),
            self.read("outline", sel),
            alignment=alignment,
            smoothness=self.read("smoothness", sel),
            box=self.read("box", sel) if self.config.rendered else None,
        )

    def maps(self, sel: Selection, channels: str | Sequence[str] | None = None) -> dict:
        """Stored maps: channel -> (n, H, W) or (n, H, W, 3) at the stored dtype."""
        wanted = self._channels(channels, self.channels)
        missing = [c for c in wanted if c not in self.channels]
        if missing:
            raise StoreError(
                f"{self.path} holds maps {list(self.channels) or 'none'}, not {missing}: "
                "use evaluate() to make them from the nets"
            )
        return {name: self.read(name, sel) for name in wanted}

    def metrics(self, sel: Selection) -> dict[str, np.ndarray]:
        """status, rmse, max_error, rmse_rel, scale (n,) and centroid (n, 3)."""
        names = ("status", "rmse", "max_error", "rmse_rel", "scale", "centroid")
        return {name: self.read(name, sel) for name in names}

    def evaluate(
        self,
        sel: Selection,
        grid: GridSpec | int | None = None,
        channels: str | Sequence[str] = ("depth", "mask"),
        backend="numpy",
    ) -> dict[str, np.ndarray]:
        """Maps decoded from the stored nets on any backend at any grid (default the stored
        one): channel -> (n, H, W) or (n, H, W, 3) float32; failed faces give NaN. The
        uncertainty channel needs the fit's residuals: it is only stored, never decoded
        (``all`` means every channel that decodes)."""
        from .. import surface
        from ..api import split_channels
        from ..backends import get_backend

        grid = self.grid if grid is None else grid
        grid = grid if isinstance(grid, GridSpec) else GridSpec(grid)
        decodable = tuple(c for c in CHANNELS if c not in HOST_CHANNELS)
        channels = self._channels(channels, decodable, decodable)
        if "uncertainty" in channels:
            raise StoreError(
                "the uncertainty channel cannot be decoded from nets (it needs the fit's "
                "residuals): fit with --channels ...,uncertainty and read it with maps()"
            )
        nets = self.nets(sel)
        if nets.faces == 0:
            width = {c: (CHANNELS[c],) if CHANNELS[c] > 1 else () for c in channels}
            return {c: np.zeros((0, *grid.shape, *width[c]), np.float32) for c in channels}
        ok = np.isfinite(nets.nets).all(axis=(1, 2, 3, 4))
        nets = replace(
            nets,
            nets=np.where(ok[:, None, None, None, None], nets.nets, 0.0),
            outline=np.where(ok[:, None, None], nets.outline, 0.0),
            alignment=None
            if nets.alignment is None
            else np.where(ok[:, None, None], nets.alignment, np.eye(4)),
            box=None if nets.box is None else np.where(ok[:, None], nets.box, [-1.0, -1, 1, 1]),
        )
        engine = get_backend(backend)
        stacked = np.asarray(surface.evaluate(engine, nets, grid, channels), np.float32)
        stacked[~ok] = np.nan
        return split_channels(stacked, channels)

    def failures(self) -> dict[str, str]:
        """Face id -> reason of every failed face (from the shard records)."""
        out = {}
        for record in read_records(self.path).values():
            for slot, reason in record.get("failed", {}).items():
                out[record["ids"][int(slot)]] = reason
        return out

    def describe(self) -> list[str]:
        """Lines for ``bezier-batch info STORE``: counts, failures, configuration."""
        status = self.status
        counts = {name: int((status == code).sum()) for name, code in STATUS.items()}
        size = sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())
        stored = self.attributes["store"]
        lines = [
            f"{self.path}: {len(self)} faces: {counts['ok']} ok, {counts['failed']} failed, "
            f"{counts['not written']} not written ({size / 2**20:.1f} MiB on disk)",
            f"  maps: {', '.join(self.channels) or 'none'} at {self.grid.height}x"
            f"{self.grid.width} {stored['dtype']}, codec {stored['codec']}, "
            f"{stored['shard_faces']} faces a shard, {len(read_records(self.path))} shards",
            f"  {self.attributes['software']}, {self.attributes['map']}, "
            f"normalise {self.attributes['normalisation']}",
            f"  config: {json.dumps(self.attributes['config'])}",
        ]
        failures = self.failures()
        for face_id, reason in list(failures.items())[:20]:
            lines.append(f"  {face_id}: FAILED: {reason}")
        if len(failures) > 20:
            lines.append(f"  ... and {len(failures) - 20} more failed")
        return lines

    @staticmethod
    def _channels(
        channels, default: tuple[str, ...], every: tuple[str, ...] | None = None
    ) -> tuple[str, ...]:
        """Parsed ``channels``; ``default`` for None; ``every`` (when given) for ``all``."""
        from ..config import parse_channels

        if channels is None:
            return default
        if every is not None and parse_channels(channels) == parse_channels("all"):
            return every
        return parse_channels(channels)


def export(
    store: FaceStore,
    directory: str | Path,
    to: str = "exr",
    ids: Sequence[str] | None = None,
    grid: GridSpec | None = None,
    channels: str | Sequence[str] | None = None,
    dtype: str | None = None,
    backend="numpy",
    stem: Callable[[str], str] = str,
) -> tuple[list[str], dict[str, str]]:
    """Write files for faces of ``store`` (``ids``, default every ok face) into ``directory``:
    ``exr`` (the run's EXR writer), ``png`` (colour-mapped depth) or ``npz`` (maps, nets and
    metrics). Maps are the stored ones when they are what is asked, else decoded from the nets
    at ``grid`` on ``backend``. Returns (file names written, id -> why a face was skipped)."""
    from .outputs import FaceOutput, OutputOptions, write_face

    if to not in EXPORTS:
        raise ConfigError(f"--to must be one of {', '.join(EXPORTS)}, got {to!r}")
    wanted = store._channels(channels, store.channels or ("depth", "mask"))
    decode = (grid is not None and grid != store.grid) or not set(wanted) <= set(store.channels)
    if decode and channels is None:  # the stored maps that decode from the nets
        wanted = tuple(c for c in wanted if c not in HOST_CHANNELS)
    grid = grid or store.grid
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    status = store.status
    chosen = store.indices(list(ids)) if ids else np.arange(len(store))
    skipped = {store.ids[i]: "not ok in the store" for i in chosen if status[i] != STATUS["ok"]}
    chosen = [int(i) for i in chosen if status[i] == STATUS["ok"]]
    options = OutputOptions(
        outputs=("exr",), grid=grid, channels=wanted, dtype=dtype or store.dtype
    )
    shared = {
        "config": store.attributes["config"],
        "software": store.attributes["software"],
        "map": store.attributes["map"],
        "units": store.attributes["units"],
    }
    written: list[str] = []
    for start in range(0, len(chosen), EXPORT_BATCH):
        part = chosen[start : start + EXPORT_BATCH]
        maps = store.evaluate(part, grid, wanted, backend) if decode else store.maps(part, wanted)
        metrics = store.metrics(part)
        nets = store.read("nets", part) if to == "npz" else None
        for n, index in enumerate(part):
            face_id = store.ids[index]
            face_maps = {c: np.asarray(m[n], np.float32) for c, m in maps.items()}
            values = {k: v[n].tolist() for k, v in metrics.items() if k != "status"}
            name = stem(face_id)
            if to == "exr":
                face = FaceOutput(
                    face_id,
                    name,
                    {"exr": face_maps},
                    None,
                    None,
                    {"face_id": face_id, "metrics": values, **shared},
                )
                written += write_face(directory, face, options)
            elif to == "png":
                written.append(_write_png(directory / f"{name}.png", face_maps))
            else:
                target = directory / f"{name}.npz"
                with atomic.atomic_path(target) as temp, open(temp, "wb") as file:
                    np.savez_compressed(file, id=face_id, nets=nets[n], **face_maps, **values)
                written.append(target.name)
    return written, skipped


def _write_png(path: Path, maps: dict[str, np.ndarray]) -> str:
    """A colour-mapped image of the depth map (else the first map), transparent outside the
    mask; written atomically."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import cm

    name = "depth" if "depth" in maps else next(iter(maps))
    values = maps[name] if maps[name].ndim == 2 else np.linalg.norm(maps[name], axis=-1)
    inside = np.isfinite(values) & (maps["mask"] > 0.5 if "mask" in maps else True)
    lo, hi = (values[inside].min(), values[inside].max()) if inside.any() else (0.0, 1.0)
    rgba = cm.viridis((values - lo) / max(hi - lo, 1e-12))
    rgba[..., 3] = inside
    import matplotlib.pyplot as plt

    with atomic.atomic_path(path) as temp:
        plt.imsave(temp, rgba, format="png")
    return path.name
