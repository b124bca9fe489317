"""request3d's web service: REST API, accounts, storage, teleop, sketch queue, jobs."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("request3d")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0"
