"""The one exception root of sinelab and its general subclasses.

Every subclass also subclasses the builtin it refines, so callers that do not know sinelab
can still catch ``ValueError`` or ``OSError``. Messages name the parameter, the value and
what is allowed. The CLI turns any :class:`SinelabError` into a one-line message and exit
status 2.

This module lives in ``sinelab.data`` because ``data`` and ``instruments`` are the ground
floor of the dependency graph; it imports nothing.
"""


class SinelabError(Exception):
    """Root of every error sinelab raises on purpose."""


class ConfigError(SinelabError, ValueError):
    """A configuration value (from TOML, a keyword argument or the CLI) is not allowed."""


class StoreError(SinelabError, OSError):
    """An HDF5 file cannot be read or written as a sinelab file."""



class MissingDependencyError(SinelabError, ImportError):
    """An optional package that this function needs is not installed; the message names
    the extra that installs it (``pip install "sinelab[uff]"``)."""


def require(module: str, extra: str, what: str):
    """Import an optional ``module`` or raise :class:`MissingDependencyError` naming the
    ``extra`` that installs it; ``what`` says what needs it ("UFF export")."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise MissingDependencyError(
            f"{what} needs {module}, which is not installed: pip install -e \".[{extra}]\" "
            f"(or pip install {module})") from None
