"""The ``bezier-batch`` command line."""

from __future__ import annotations

import argparse
import functools
import os
import platform
import sys
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from . import backends
from ._version import __version__
from .config import BLENDS, NORMALISES, ConfigError, FitConfig, GridSpec
from .dispatch import (
    DiskFullError,
    OutputError,
    RunInterrupted,
    Summary,
    count_faces,
    faces_from_array,
    faces_from_files,
    run,
    safe_name,
)
from .engines import ENGINES
from .extract import ExtractionUnavailable, FaceMesh, expand_images, extract
from .io import exr, mesh
from .io import landmarks as landmark_io
from .io import store as store_io
from .io.outputs import CONTACT_SHEET_LIMIT, DEFAULT_OUTPUTS, OUTPUTS, STORE, OutputOptions
from .io.report import write_report
from .params import sample_faces
from .synth import write_synthetic
from .writers import POOLS

DESCRIPTION = """\
Fit piecewise Bezier surfaces to MediaPipe Face Mesh landmarks (468 per face) and write depth or
UV displacement maps (OpenEXR), meshes with their net lines (GLB/PLY/OBJ), previews (PNG), a
manifest of per-face metrics (manifest.jsonl) and a report of the batch (report.html).

Start here:
  bezier-batch demo                     fit the bundled faces into ./bezier-batch-demo
  bezier-batch fit faces.npy -o out     fit your own landmarks (.npy/.npz/.csv/.json/.parquet)
  bezier-batch landmarks photos/ -o faces.npz
                                        find the landmarks in photographs (mediapipe extra)
  bezier-batch report out               remake out/report.html from its manifest
  bezier-batch info                     versions, backends and devices on this machine
"""

FIT_EPILOG = """\
examples:
  bezier-batch fit faces.npy -o out                      depth maps (EXR) and the manifest
  bezier-batch fit face.npy -o out --outputs exr,mesh,preview
                                                         and meshes and previews (PNG)
  bezier-batch fit faces/ -o out --param canonical       UV displacement maps (same pixel =
                                                         same facial location on every face)
  bezier-batch fit face.npy -o out --base canonical      image-aligned depth from the canonical
                                                         base's surface (more accurate, slower)
  bezier-batch fit batch.npz -o out --outputs none       metrics only (manifest.jsonl)
  bezier-batch fit faces.npy -o out --outputs zarr       one Zarr store out/faces.zarr of nets,
                                                         metrics and maps (docs/stores.md)
  bezier-batch fit face.npy -o out --blend gaussian --smoothness 0 --ridge 1e-9
                                                         the paper's construction (has seams)

Each face gets one manifest row (id, status ok/failed, reason, rmse, max_error, files). Bad faces
are recorded as failed and the others still finish; the exit code is 1 only with --strict or
when every face failed. Re-running the same command skips faces already done (--overwrite redoes
them). config.json beside the outputs records the effective configuration; report.html shows
the counts, the error distribution, the worst faces, the failures by reason and the throughput.

exit codes: 0 done; 1 every face failed (or any, with --strict); 2 a bad option, or an output
folder that is in use by another run, not writable or holds another tool's files; 3 the disk
filled or a write failed (free space, run again: it resumes); 130 interrupted by Ctrl-C (run
again: it resumes).
"""

EXPORT_EPILOG = """\
examples:
  bezier-batch export out/faces.zarr -o exr                   every ok face's stored maps as EXR
  bezier-batch export out/faces.zarr -o big --grid 1024 --ids a b
                                                              decoded from the nets at 1024^2
  bezier-batch export out/faces.zarr -o png --to png          colour-mapped depth previews
  bezier-batch export out/faces.zarr -o npz --to npz          maps, nets and metrics per face
"""

LANDMARKS_DESCRIPTION = """\
Find MediaPipe Face Mesh landmarks in photographs: 468 per face (478 with --refine), several
faces per image (ids IMAGE#k, k counting faces from the left). The file keeps the landmarks in
MediaPipe's normalised image coordinates with each face's id, image size and source path (relative
to the file's folder); images without a face are recorded with the reason.

Needs pip install "bezier-batch[mediapipe]": mediapipe 0.10.21, the newest release that bundles the
Face Mesh model (so it runs offline), pins numpy<2, so install it in a virtual environment of its
own if this one needs numpy 2, and fit the file anywhere.

example:
  bezier-batch landmarks photos/ -o faces.npz && bezier-batch fit faces.npz -o out
"""


def _pair(text: str, what: str) -> tuple[int, int]:
    """'4' -> (4, 4); '4x6' -> (4, 6)."""
    try:
        parts = [int(p) for p in text.lower().split("x")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what} must look like N or NxM, got {text!r}") from None
    if len(parts) == 1:
        parts *= 2
    if len(parts) != 2:
        raise argparse.ArgumentTypeError(f"{what} must look like N or NxM, got {text!r}")
    return parts[0], parts[1]


def _at_least_one(text: str, whole: bool = True) -> float:
    """An argparse type: a whole (or, ``whole=False``, a finite) number >= 1."""
    kind = "a whole number" if whole else "a finite number"
    try:
        value = int(text) if whole else float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {kind} >= 1, got {text!r}") from None
    if not 1 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be {kind} >= 1, got {text!r}")
    return value


def _gib(text: str) -> float:
    """An argparse type: a finite size in GiB of at least one byte."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 2**-30 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite size in GiB > 0, got {text!r}")
    return value


VERBOSE_HELP = "show the device libraries' messages (Warp's banner and module loads)"


def _smoothness(text: str) -> float | str:
    """'auto', 'cv' or a number."""
    if text in ("auto", "cv"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--smoothness must be a number, auto or cv, got {text!r}"
        ) from None


def _add_fit_options(parser: argparse.ArgumentParser) -> None:
    defaults = FitConfig()
    method = parser.add_argument_group("method")
    method.add_argument(
        "--patches",
        type=lambda t: _pair(t, "--patches"),
        default=None,
        metavar="RxC",
        help="patch rows x columns (default 10x10 for the coupled fit of a canonical base: "
        "--param canonical, or --base canonical; else 4x4)",
    )
    method.add_argument(
        "--degree",
        type=lambda t: _pair(t, "--degree"),
        default=defaults.degree,
        metavar="P[xQ]",
        help="Bezier degree in u and v, 1..8 (default 3: bicubic)",
    )
    method.add_argument(
        "--overlap",
        type=float,
        default=defaults.overlap,
        metavar="F",
        help="window widening per side, as a fraction of a cell (default 0.25)",
    )
    method.add_argument(
        "--blend",
        choices=BLENDS,
        default=defaults.blend,
        help="smooth: C1 surface (default); gaussian: the paper's weight (seams)",
    )
    method.add_argument(
        "--sigma",
        type=float,
        default=defaults.sigma,
        help="gaussian blend width in patch-local units (default 0.25)",
    )
    method.add_argument(
        "--param",
        choices=("bbox", "canonical"),
        default=defaults.param,
        help="bbox: image-aligned depth map (the paper); canonical: UV "
        "displacement map from MediaPipe's canonical UVs",
    )
    method.add_argument(
        "--base",
        choices=("canonical", "none"),
        default=None,
        help="canonical: fit the displacement from MediaPipe's canonical face, similarity-aligned "
        "to each face, over the canonical UV (default with --param canonical; the map is then "
        "that displacement, the alignment goes into the manifest). With --param bbox the same "
        "surface is rendered over the face's x-y box: an image-aligned depth map 4x more "
        "accurate on held-out landmarks than the paper's fit, but slow on CPUs (13 faces/s at "
        "512^2 on warp-cpu, 2 cores); none: fit the landmarks themselves (default with "
        "--param bbox)",
    )
    method.add_argument(
        "--fit",
        choices=("patch", "coupled"),
        default=None,
        help="patch: each patch fitted alone (the paper; default with --param bbox); coupled: "
        "all patches of a face in one least-squares system whose penalty makes overlapping "
        "patches agree (default with --param canonical or --base canonical; with bbox it is "
        "solved on the host)",
    )
    method.add_argument(
        "--normalise",
        choices=NORMALISES,
        default=defaults.normalise,
        help="scale normalisation after centring (default none)",
    )
    method.add_argument(
        "--ridge",
        type=float,
        default=defaults.ridge,
        metavar="X",
        help=f"ridge regulariser, > 0 (default {defaults.ridge:g})",
    )
    method.add_argument(
        "--smoothness",
        type=_smoothness,
        default=None,
        metavar="X|auto|cv",
        help=f"second-difference penalty on the control net (default {defaults.smoothness:g}; "
        "cv with --param canonical or --base canonical); cv: chosen per face by 5-fold "
        "cross-validation over the landmarks from 1e-6..1e-2 (1e-9..1e-5 with --penalty "
        "bending), on the host; auto: the same by generalised cross-validation, which "
        "oversmooths real faces (MediaPipe's landmark errors are not independent); the choice "
        "goes into the manifest as 'smoothness'",
    )
    method.add_argument(
        "--penalty",
        choices=("differences", "bending"),
        default=None,
        help="what --smoothness weighs: differences (second differences of each control net) "
        "or bending (with --fit coupled: each patch's thin-plate bending energy in closed form; "
        "auto and cv then search 1e-9..1e-5). Default: bending where --patches defaults to 10x10, "
        "else differences",
    )
    out = parser.add_argument_group("outputs")
    out.add_argument(
        "--outputs",
        default=",".join(DEFAULT_OUTPUTS),
        metavar="LIST",
        help=f"comma list of {', '.join(OUTPUTS)}, {STORE} (one Zarr v3 store OUT/faces.zarr of "
        "nets, metrics and maps: docs/stores.md), or none (default: exr, the maps; previews "
        f"add about 50 ms a face; the contact sheet shows the first {CONTACT_SHEET_LIMIT})",
    )
    out.add_argument(
        "--grid",
        type=lambda t: _pair(t, "--grid"),
        default=(256, 256),
        metavar="H[xW]",
        help="map size in pixels (default 256)",
    )
    out.add_argument(
        "--channels",
        default="depth,mask",
        metavar="LIST",
        help="maps: depth, mask, normal, position, uncertainty (the depth's standard deviation, "
        "computed on the host) or all (default depth,mask); none: the store holds nets and "
        "metrics only (--outputs zarr)",
    )
    out.add_argument(
        "--dtype",
        choices=tuple(exr.DTYPES),
        default="half",
        help="EXR pixel type: half suits displacement, float absolute depth",
    )
    out.add_argument(
        "--layout",
        choices=exr.LAYOUTS,
        default="texture",
        help="texture: Y + A, normal/position in RGB files (Blender textures); compositing: Z, "
        "A, P.*, N.* in one file (Nuke); multilayer: one part per map (Blender multilayer)",
    )
    out.add_argument(
        "--compression",
        choices=tuple(exr.COMPRESSIONS),
        default=exr.DEFAULT_COMPRESSION,
        help=f"EXR compression (default {exr.DEFAULT_COMPRESSION}; zstd needs OpenEXR >= 3.5 "
        "and htj2k >= 3.4 to read: not Blender 5.0; docs/exr-codecs.md)",
    )
    out.add_argument(
        "--data-window",
        choices=exr.DATA_WINDOWS,
        default="full",
        help="EXR pixels stored: full grid, or the mask's bounding box (default full)",
    )
    out.add_argument(
        "--mesh-format",
        default="glb",
        metavar="LIST",
        help=f"comma list of {', '.join(mesh.FORMATS)}: glb, a scene of the surface, control "
        "net, net lines and landmarks; ply, obj: the surface (default glb)",
    )
    out.add_argument(
        "--mesh-grid",
        type=lambda t: _pair(t, "--mesh-grid"),
        default=(128, 128),
        metavar="H[xW]",
        help="mesh resolution in samples (default 128)",
    )
    out.add_argument(
        "--store-codec",
        choices=tuple(store_io.STORE_CODECS),
        default=store_io.DEFAULT_STORE_CODEC,
        help=f"store compression, Blosc inside Zarr (default {store_io.DEFAULT_STORE_CODEC}: "
        "mostly 2-4x faster to write than zstd, at most 13%% more bytes; docs/stores.md)",
    )
    out.add_argument(
        "--shard-faces",
        type=int,
        metavar="N",
        help="faces a store shard (the unit written, resumed and lost to a kill); default: "
        "about 128 MB of maps a shard, 32768 faces for --channels none",
    )
    run_group = parser.add_argument_group("run")
    run_group.add_argument(
        "--backend",
        default="auto",
        help="auto (default: warp-cuda where a CUDA GPU is visible, else warp-cpu, else "
        "opencl, else numpy), numpy (the float64 reference), warp-cpu, warp-cuda[:N] or "
        "opencl[:PLATFORM:N]; `bezier-batch info` lists what runs here",
    )
    run_group.add_argument(
        "--devices",
        metavar="LIST",
        help="one worker per item, faces shared among them: cuda:0,cuda:1 (Warp GPUs), all "
        "(every CUDA GPU), cpu, or backend names; repeat an item for more workers",
    )
    run_group.add_argument(
        "--chunk", type=_at_least_one, default=256, help="most faces per batch (default 256)"
    )
    run_group.add_argument(
        "--memory-budget",
        type=_gib,
        default=1.0,
        metavar="GIB",
        help="memory for maps in flight, in GiB; sets the faces per batch (default 1)",
    )
    run_group.add_argument(
        "--writers",
        type=_at_least_one,
        help="processes (or threads) writing files, >= 1 (default: the CPU count)",
    )
    run_group.add_argument(
        "--max-input-bytes",
        type=lambda t: int(_at_least_one(t, whole=False)),
        default=landmark_io.DEFAULT_MAX_BYTES,
        metavar="N",
        help="the most one input file may take once loaded: a larger .npz or .parquet "
        "(uncompressed) becomes that file's failed row (default 4 GiB); .csv and .json are "
        "read up to 128 MiB (convert larger ones to .npz); .npy files stream at any size",
    )
    run_group.add_argument(
        "--pool",
        choices=POOLS,
        default="auto",
        help="writers as processes, maps shared with them through shared memory (the Python "
        "around each file then runs beside the fitting, not under one lock: best on many "
        "cores), or as threads of this process (no start-up cost, best on a few cores); "
        "default auto: processes on machines of more than 4 cores",
    )
    run_group.add_argument(
        "--engine",
        choices=ENGINES,
        default="local",
        help="local: this process and its writers (default); ray: a Ray cluster (Ray Data), one "
        "actor per GPU, or per CPU for CPU backends, each fitting and writing blocks of --chunk "
        'faces (pip install "bezier-batch[ray]"; docs/cluster.md)',
    )
    run_group.add_argument(
        "--ray-address",
        metavar="ADDR",
        help="with --engine ray: auto (the cluster this node belongs to: RAY_ADDRESS, else "
        "`ray start`'s) or ray://HOST:10001 (Ray Client, from outside the cluster); default: "
        "start a local Ray instance sized to this machine",
    )
    run_group.add_argument(
        "--actors",
        type=_at_least_one,
        help="with --engine ray: how many actors (default one per GPU of the cluster for "
        "warp-cuda, else one per CPU); --writers and --memory-budget are then per actor",
    )
    run_group.add_argument("--overwrite", action="store_true", help="redo faces already done")
    run_group.add_argument(
        "--quiet",
        "-q",
        action="store_true",
        help="no progress bar, warnings or Ray logs: failures and the summary line only",
    )
    run_group.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bezier-batch",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"bezier-batch {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    demo = commands.add_parser(
        "demo",
        help="fit the bundled faces and write every output",
        description="Fit the bundled faces (MediaPipe's canonical face and "
        "the astronaut photograph) and write EXR maps, GLB "
        "meshes, previews and the manifest.",
    )
    demo.add_argument(
        "-o",
        "--output",
        type=Path,
        default=Path("bezier-batch-demo"),
        help="output directory (default ./bezier-batch-demo)",
    )
    demo.add_argument(
        "--backend", default="auto", help="backend to fit with (default auto, as for fit)"
    )
    demo.add_argument("--verbose", action="store_true", help=VERBOSE_HELP)

    fit = commands.add_parser(
        "fit",
        help="fit landmark files and write maps (meshes, previews when asked)",
        description="Fit landmark files in MediaPipe's normalised image coordinates: "
        ".npy/.npz arrays of shape (L, 3) or (F, L, 3) (an .npz may hold 'ids'), CSV (a row "
        "per face: id, x0, y0, z0, x1, ...; or id, index, x, y, z), JSON (a list of faces, "
        "each a list of {x, y, z}), Parquet (needs pyarrow), or directories of them. "
        "`bezier-batch landmarks` makes them from photographs. A file that gives image sizes "
        "(npz/json 'image_sizes', csv/parquet image_width, image_height) is fitted in one "
        "isotropic frame (x W / M, y H / M, z W / M, M the larger side), so faces of non-square "
        "photographs keep their shape.",
        epilog=FIT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    fit.add_argument("inputs", nargs="+", metavar="INPUT", help="landmark files or directories")
    fit.add_argument("-o", "--output", type=Path, required=True, help="output directory")
    fit.add_argument("--strict", action="store_true", help="exit 1 if any face failed")
    fit.add_argument(
        "--images",
        type=Path,
        metavar="DIR",
        help="photographs, for previews that draw the landmarks over them (the paper's Fig. 1); "
        "default: the paths kept in the landmark files",
    )
    _add_fit_options(fit)

    synth = commands.add_parser(
        "synth",
        help="write a synthetic dataset of faces (.npy) for tests and benchmarks",
        description="Write N synthetic faces: MediaPipe's canonical face with random smooth "
        "deformations, poses and noise, as one (N, 468, 3) .npy in MediaPipe's normalised "
        "image coordinates (written in slices, so N may exceed memory).",
    )
    synth.add_argument("count", type=int, metavar="N", help="number of faces")
    synth.add_argument("-o", "--output", type=Path, required=True, help="output .npy file")
    synth.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    synth.add_argument(
        "--noise", type=float, default=1e-3, help="landmark noise, image units (default 1e-3)"
    )

    marks = commands.add_parser(
        "landmarks",
        help="find Face Mesh landmarks in photographs (needs the mediapipe extra)",
        description=LANDMARKS_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    marks.add_argument("images", nargs="+", metavar="IMAGE", help="image files or folders")
    marks.add_argument(
        "-o",
        "--output",
        type=Path,
        required=True,
        help="landmark file: .npz, .json, .parquet or .csv (they keep ids, sizes and sources)",
    )
    marks.add_argument(
        "--refine", action="store_true", help="478 landmarks: the 468 and 10 around the irises"
    )
    marks.add_argument(
        "--max-faces", type=int, default=4, metavar="N", help="most faces per image (default 4)"
    )
    marks.add_argument(
        "--min-confidence",
        type=float,
        default=0.5,
        metavar="X",
        help="face detection threshold in (0, 1] (default 0.5)",
    )

    report = commands.add_parser(
        "report",
        help="remake a folder's report.html from its manifest",
        description="Write OUT/report.html again from OUT/manifest.jsonl and OUT/config.json "
        "(fit writes it at the end of every run): one self-contained page with the counts (ok, "
        "failed, skipped), the RMSE distribution, the worst faces with thumbnails, the failures "
        "grouped by reason, the throughput over time and the configuration.",
    )
    report.add_argument("output", type=Path, metavar="OUT", help="a folder that fit wrote into")

    info = commands.add_parser(
        "info",
        help="versions, backends and devices available here; or a store's contents",
        description="Without STORE: versions, backends and devices. With STORE (OUT/faces.zarr "
        "or OUT): its faces (ok, failed, not written), failures and configuration.",
    )
    info.add_argument("store", nargs="?", type=Path, metavar="STORE", help="a faces.zarr store")

    export = commands.add_parser(
        "export",
        help="write files (EXR, PNG, NPZ) for chosen faces of a store",
        description="Materialise files for faces of a store: its stored maps, or maps decoded "
        "from its nets at any --grid and --channels (on --backend).",
        epilog=EXPORT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    export.add_argument("store", type=Path, metavar="STORE", help="OUT/faces.zarr (or OUT)")
    export.add_argument("-o", "--output", type=Path, required=True, help="output directory")
    export.add_argument(
        "--to", choices=store_io.EXPORTS, default="exr", help="file format (default exr)"
    )
    export.add_argument("--ids", nargs="+", metavar="ID", help="faces to write (default all ok)")
    export.add_argument(
        "--grid",
        type=lambda t: _pair(t, "--grid"),
        metavar="H[xW]",
        help="decode the nets at this size (default: the stored maps, or the store's grid)",
    )
    export.add_argument(
        "--channels",
        metavar="LIST",
        help="maps to write (default the stored ones, else depth,mask); others are decoded",
    )
    export.add_argument(
        "--dtype", choices=tuple(exr.DTYPES), help="EXR pixel type (default the store's)"
    )
    export.add_argument(
        "--backend", default="auto", help="backend that decodes nets (default auto, as for fit)"
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    backends.set_verbose(getattr(args, "verbose", False))
    try:
        if args.command == "demo":
            return _demo(args)
        if args.command == "fit":
            with _warnings_silenced(args.quiet):
                return _fit(args)
        if args.command == "landmarks":
            return _landmarks(args)
        if args.command == "synth":
            return _synth(args)
        if args.command == "report":
            print(f"wrote {write_report(args.output)}")
            return 0
        if args.command == "export":
            return _export(args)
        return _info(args.store)
    except (ConfigError, backends.BackendUnavailable, ExtractionUnavailable) as exc:
        print(f"bezier-batch: error: {exc}", file=sys.stderr)
        return 2
    except OutputError as exc:  # DiskFullError included
        fix = "Free space" if isinstance(exc, DiskFullError) else "Fix that"
        print(
            f"bezier-batch: error: {exc.strerror}. {fix} and run the same command again: "
            "finished faces are kept and skipped.",
            file=sys.stderr,
        )
        return 3
    except KeyboardInterrupt as exc:
        message = exc if isinstance(exc, RunInterrupted) else "interrupted; rerun to resume"
        print(f"bezier-batch: {message}", file=sys.stderr)
        return 130


def _fit(args: argparse.Namespace) -> int:
    config = FitConfig(
        patches=args.patches,
        overlap=args.overlap,
        degree=args.degree,
        blend=args.blend,
        sigma=args.sigma,
        ridge=args.ridge,
        smoothness=args.smoothness,
        param=args.param,
        normalise=args.normalise,
        base=args.base or "auto",
        fit=args.fit,
        penalty=args.penalty,
    )
    outputs = (
        ()
        if args.outputs.strip() == "none"
        else tuple(o.strip() for o in args.outputs.split(",") if o.strip())
    )
    options = OutputOptions(
        outputs=outputs,
        grid=GridSpec(*args.grid),
        channels=args.channels,
        dtype=args.dtype,
        layout=args.layout,
        compression=args.compression,
        data_window=args.data_window,
        mesh_format=args.mesh_format,
        mesh_grid=GridSpec(*args.mesh_grid),
        store_codec=args.store_codec,
        shard_faces=args.shard_faces,
    )
    if args.engine == "local" and (args.ray_address or args.actors):
        raise ConfigError("--ray-address and --actors need --engine ray")
    inputs = dict(output=args.output, max_input_bytes=args.max_input_bytes)
    if args.engine == "ray":
        from .engines import ray_engine

        engine = functools.partial(ray_engine.run, address=args.ray_address, actors=args.actors)
        faces = ray_engine.FileInputs(args.inputs, args.images, **inputs)  # read in the actors
    else:
        engine = run
        faces = faces_from_files(args.inputs, args.images, **inputs)
    summary = engine(
        faces,
        args.output,
        config,
        options,
        backend=args.backend,
        devices=args.devices,
        chunk=args.chunk,
        memory_budget=int(args.memory_budget * 2**30),
        writers=args.writers,
        pool=args.pool,
        overwrite=args.overwrite,
        progress=False if args.quiet else None,
        total=count_faces(args.inputs, args.output),
    )
    _report(summary, quiet=args.quiet)
    if summary.total == 0:
        print("bezier-batch: error: no faces found in the inputs", file=sys.stderr)
        return 1
    every_new_failed = summary.failed > 0 and summary.ok == 0 and summary.skipped == 0
    return 1 if every_new_failed or (args.strict and summary.failed) else 0


@contextmanager
def _warnings_silenced(silenced: bool) -> Iterator[None]:
    """With ``silenced`` (--quiet), no Python warnings (NumPy's overflow on extreme landmarks,
    trimesh's, ...) while the block runs, here or in writer processes it starts (the manifest
    records what failed); as before afterwards."""
    if not silenced:
        yield
        return
    before = os.environ.get("PYTHONWARNINGS")
    os.environ["PYTHONWARNINGS"] = "ignore"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        if before is None:
            del os.environ["PYTHONWARNINGS"]
        else:
            os.environ["PYTHONWARNINGS"] = before


def _landmarks(args: argparse.Namespace) -> int:
    if args.output.suffix.lower() not in (".npz", ".json", ".parquet", ".csv"):
        raise ConfigError(
            f"-o {args.output}: use .npz, .json, .parquet or .csv (an .npy would lose the ids, "
            "image sizes and sources)"
        )
    try:
        mesh = FaceMesh(
            refine=args.refine, max_faces=args.max_faces, min_confidence=args.min_confidence
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    images = expand_images(args.images)
    with mesh:
        found = extract(images, mesh, relative_to=args.output.parent)
    for source, reason in found.skipped.items():
        print(f"  {source}: {reason}", file=sys.stderr)
    if not found.ids:
        print(
            f"bezier-batch: error: no face found in {len(images)} image(s); nothing written",
            file=sys.stderr,
        )
        return 1
    landmark_io.write(
        args.output,
        found.landmarks,
        found.ids,
        image_sizes=found.image_sizes,
        sources=found.sources,
        skipped=found.skipped,
    )
    print(
        f"wrote {len(found.ids)} face(s) of {len(images) - len(found.skipped)} image(s) to "
        f"{args.output} ({len(found.skipped)} image(s) without a face); next: "
        f"bezier-batch fit {args.output} -o OUT"
    )
    return 0


def _demo(args: argparse.Namespace) -> int:
    faces = sample_faces()
    options = OutputOptions(
        outputs=("exr", "mesh", "preview"), channels="all", mesh_format=mesh.FORMATS
    )
    summary = run(
        faces_from_array(list(faces.values()), list(faces)),
        args.output,
        FitConfig(),
        options,
        backend=args.backend,
        overwrite=True,
        progress=False,
    )
    _report(summary, quiet=False)
    return 0 if summary.failed == 0 else 1


def _synth(args: argparse.Namespace) -> int:
    if args.count < 1:
        raise ConfigError(f"N must be >= 1, got {args.count}")
    write_synthetic(args.output, args.count, seed=args.seed, noise=args.noise)
    print(f"wrote {args.count} synthetic faces to {args.output}")
    return 0


LIST_FACES_UP_TO = 20  # per-face lines up to this many faces, a summary beyond


def _report(summary: Summary, quiet: bool) -> None:
    if not quiet and summary.ok <= LIST_FACES_UP_TO:
        for row in (row for row in summary.rows if row["status"] == "ok"):
            print(
                f"  {row['id']}: RMSE {row['rmse']:.5g} ({100 * row['rmse_rel']:.2f}% of the "
                f"face's extent), max error {row['max_error']:.5g}"
            )
    elif not quiet and summary.ok:
        print(
            f"  RMSE as a share of the face's extent: mean {100 * summary.share_mean:.2f}%, "
            f"worst {100 * summary.share_worst:.2f}%"
        )
    for row in summary.failures[:LIST_FACES_UP_TO]:
        print(f"  {row['id']}: FAILED: {row['reason']}", file=sys.stderr)
    if summary.failed > LIST_FACES_UP_TO:
        print(f"  ... and {summary.failed - LIST_FACES_UP_TO} more failed", file=sys.stderr)
    skipped = f", {summary.skipped} already done" if summary.skipped else ""
    rate = summary.total / summary.seconds if summary.seconds > 0 else 0.0
    print(
        f"wrote {summary.ok} face(s) to {summary.directory}/ ({summary.failed} failed{skipped}; "
        f"{summary.seconds:.1f} s, {rate:.1f} faces/s on {', '.join(summary.backends)}, "
        f"{summary.writers} writers); "
        f"see {summary.directory / 'manifest.jsonl'} and {summary.directory / 'report.html'}"
    )


def _export(args: argparse.Namespace) -> int:
    store = store_io.open_store(args.store)
    written, skipped = store_io.export(
        store,
        args.output,
        args.to,
        ids=args.ids,
        grid=GridSpec(*args.grid) if args.grid else None,
        channels=args.channels,
        dtype=args.dtype,
        backend=args.backend,
        stem=safe_name,
    )
    for face_id, why in list(skipped.items())[:LIST_FACES_UP_TO]:
        print(f"  {face_id}: skipped: {why}", file=sys.stderr)
    print(f"wrote {len(written)} file(s) to {args.output}/ ({len(skipped)} face(s) skipped)")
    return 0 if written or not skipped else 1


def _info(store: Path | None = None) -> int:
    if store is not None:
        print("\n".join(store_io.open_store(store).describe()))
        return 0
    print(
        f"bezier-batch {__version__} on Python {platform.python_version()} ({platform.machine()})"
    )
    for package in ("numpy", "warp-lang", "pyopencl", "OpenEXR", "trimesh", "matplotlib"):
        try:
            print(f"  {package:12s} {version(package)}")
        except PackageNotFoundError:
            print(f"  {package:12s} not installed")
    print("backends:")
    for name, status in backends.available().items():
        print(f"  {name:10s} {'available' if status == 'ok' else 'unavailable: ' + status}")
    for name, devices in backends.devices().items():
        print(f"  {name} devices: {', '.join(devices) if devices else 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
