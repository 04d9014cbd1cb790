"""What native libraries (Warp's, Ray's C++ side) write straight to file descriptor 2."""

from __future__ import annotations

import os
import sys
import tempfile
from contextlib import contextmanager


@contextmanager
def dropping_native_stderr(*drop: str):
    """Capture file descriptor 2 within the block (native libraries write there), then write
    back what it got, less the lines that contain any of ``drop``."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no file descriptor 2: nothing to filter
        yield
        return
    with tempfile.TemporaryFile() as capture:
        os.dup2(capture.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            capture.seek(0)
            lines = capture.read().splitlines(keepends=True)
            marks = [text.encode() for text in drop]
            os.write(2, b"".join(line for line in lines if not any(m in line for m in marks)))
