"""One test body runs on every backend: request the ``backend`` fixture.

Backends default to numpy, warp-cpu and opencl; BEZIER_BATCH_BACKENDS (comma-separated names,
e.g. ``warp-cuda,opencl:NVIDIA``) picks others. A backend that cannot run here is skipped with
the reason, unless BEZIER_BATCH_REQUIRE_BACKENDS=1 (CI) turns that into a failure.
"""

from __future__ import annotations

import os
import zlib

import numpy as np
import pytest

import bezier_batch as bb

DEFAULT_BACKENDS = ("numpy", "warp-cpu", "opencl")


def backend_names() -> list[str]:
    chosen = os.environ.get("BEZIER_BATCH_BACKENDS")
    return [n.strip() for n in chosen.split(",") if n.strip()] if chosen else list(DEFAULT_BACKENDS)


def pytest_generate_tests(metafunc):
    if "backend_name" in metafunc.fixturenames:
        metafunc.parametrize("backend_name", backend_names())


@pytest.fixture(scope="session")
def _backends():
    return {}


@pytest.fixture
def backend(backend_name, _backends):
    if backend_name not in _backends:
        try:
            _backends[backend_name] = bb.get_backend(backend_name)
        except bb.BackendUnavailable as exc:
            _backends[backend_name] = exc
    found = _backends[backend_name]
    if isinstance(found, Exception):
        if os.environ.get("BEZIER_BATCH_REQUIRE_BACKENDS") == "1":
            pytest.fail(f"backend {backend_name} is required here but unavailable: {found}")
        pytest.skip(f"backend {backend_name} unavailable: {found}")
    return found


@pytest.fixture
def rng(request):
    """A generator seeded from the test's id: fresh inputs per test, reproducible per test."""
    return np.random.default_rng(zlib.crc32(request.node.nodeid.encode()))


@pytest.fixture(scope="session")
def real_face():
    return bb.sample_faces()["astronaut"]
