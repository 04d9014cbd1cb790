"""Find the device sources in ``kernels/``: shipped as ``bezier_batch/_kernels`` in the wheel,
read from the repository's top-level ``kernels/`` in an editable install."""

from __future__ import annotations

import importlib
import importlib.util
import sys
from functools import lru_cache
from pathlib import Path
from types import ModuleType


@lru_cache(maxsize=1)
def kernel_dir() -> Path:
    """The directory holding ``warp_*.py`` and ``opencl/``."""
    installed = Path(__file__).resolve().parent / "_kernels"
    if installed.is_dir():
        return installed
    repository = Path(__file__).resolve().parent.parent / "kernels"
    if repository.is_dir():
        return repository
    raise FileNotFoundError(
        "bezier-batch's kernels/ are missing: reinstall the package (pip install bezier-batch)"
    )


def load_module(name: str) -> ModuleType:
    """Import ``kernels/<name>.py`` as ``bezier_batch._kernels.<name>`` (Warp reads its file)."""
    qualified = f"bezier_batch._kernels.{name}"
    if qualified in sys.modules:
        return sys.modules[qualified]
    try:
        return importlib.import_module(qualified)
    except ModuleNotFoundError:
        pass
    spec = importlib.util.spec_from_file_location(qualified, kernel_dir() / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[qualified] = module
    spec.loader.exec_module(module)
    return module
