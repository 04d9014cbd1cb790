"""The installed distribution's version ("0+unknown" in a source tree without an install)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("bezier-batch")
except PackageNotFoundError:
    __version__ = "0+unknown"
