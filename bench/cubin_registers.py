"""Registers and stack frame of each kernel in sm_90 cubins, without a GPU or CUDA tools.

Reads EIATTR_REGCOUNT (0x2f) and EIATTR_FRAME_SIZE (0x11) from the cubin's global ``.nv.info``
section and names them through the symbol table. Build the cubins with
``wp.compile_aot_module(kernel.module, arch=90, module_dir=DIR, use_ptx=False)``, then:

    python bench/cubin_registers.py DIR/*.cubin

or let it build the fit kernels' modules (NVRTC, no driver needed) and read them:

    python bench/cubin_registers.py --fit
"""

from __future__ import annotations

import struct
import sys
from pathlib import Path


def _sections(data: bytes) -> list[tuple[str, tuple]]:
    shoff = struct.unpack_from("<Q", data, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", data, 0x3A)
    heads = [struct.unpack_from("<IIQQQQIIQQ", data, shoff + i * shentsize) for i in range(shnum)]
    names = heads[shstrndx][4]
    return [(_string(data, names + h[0]), h) for h in heads]


def _string(data: bytes, at: int) -> str:
    return data[at : data.index(b"\0", at)].decode()


def kernel_resources(path: Path) -> dict[str, dict[str, int]]:
    """{kernel symbol: {"regs": n, "frame": bytes}} of one cubin."""
    data = path.read_bytes()
    sections = _sections(data)
    symtab = next(h for name, h in sections if name == ".symtab")
    strtab = sections[symtab[6]][1][4]
    symbols = [
        _string(data, strtab + struct.unpack_from("<I", data, symtab[4] + 24 * i)[0])
        for i in range(symtab[5] // 24)
    ]
    out: dict[str, dict[str, int]] = {}
    for name, h in sections:
        if name != ".nv.info":
            continue
        pos, end = h[4], h[4] + h[5]
        while pos < end:
            fmt, attr = data[pos], data[pos + 1]
            if fmt == 4:  # EIFMT_SVAL: a 16-bit size, then the value
                size = struct.unpack_from("<H", data, pos + 2)[0]
                if attr in (0x2F, 0x11) and size == 8:
                    symbol, value = struct.unpack_from("<II", data, pos + 4)
                    key = "regs" if attr == 0x2F else "frame"
                    out.setdefault(symbols[symbol], {})[key] = value
                pos += 4 + size
            else:
                pos += 4
    return {k: v for k, v in out.items() if "kernel" in k}


def fit_modules() -> dict:
    """label -> Warp module of the bicubic fit kernels (v3, v12, v11 at one and two faces a
    thread, the transposes)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from bezier_batch.kernel_sources import load_module

    fit = load_module("warp_fit")
    return {
        "v3 fit_patches, fit_shared": fit.fit_kernels(3, 3).fit_patches.module,
        "v12 fit_patches (transposed)": fit.fit_kernels(3, 3, True).fit_patches.module,
        "v11 fit_shared32": fit.shared32_kernels(3, 3, 1).fit_shared32.module,
        "v11x2 fit_shared32": fit.shared32_kernels(3, 3, 2).fit_shared32.module,
        "transpose_points": fit.transpose_points.module,
    }


def build_and_read(modules: dict) -> int:
    """Compile each module for sm_90 into a temporary folder and print its kernels'."""
    import tempfile

    import warp as wp

    wp.config.quiet = True
    with tempfile.TemporaryDirectory() as tmp:
        for label, module in modules.items():
            folder = Path(tmp) / str(abs(hash(label)))
            folder.mkdir()
            wp.compile_aot_module(module, arch=90, module_dir=str(folder), use_ptx=False)
            print(label)
            main([str(c) for c in sorted(folder.glob("*.cubin"))])
    return 0


def main(argv: list[str]) -> int:
    if argv == ["--fit"]:
        return build_and_read(fit_modules())
    for name in argv:
        for kernel, found in kernel_resources(Path(name)).items():
            print(f"{kernel.split('_cuda_kernel')[0]:<40} {found}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
