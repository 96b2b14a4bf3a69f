"""User-facing errors: raised for bad input, caught by the CLI and printed without a traceback."""

from __future__ import annotations


class InputError(ValueError):
    """Bad input (file, topic, field or value); the message names what is wrong and where."""


class MissingDependencyError(ImportError):
    """An optional dependency is not installed; the message gives the exact install command."""


def require(module: str, extra: str):
    """Import an optional module or fail with the install hint for its extra."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(
            f"{module!r} is needed for this feature: pip install 'dbff[{extra}]'"
        ) from exc


class WorkerDied(RuntimeError):
    """A worker process ended before its task did (killed, out of memory); the message names the
    command and how the worker ended. Nothing half-written is kept: rerunning the command resumes."""
