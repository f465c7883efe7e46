"""sinelab.data: the FRF dataset, its HDF5 store, and the data sinelab ships.

The shipped files (example sweep configs in ``examples/``, parameter sets in ``drives/``)
are package data; reach them with :func:`shipped_path`.
"""

from importlib import resources as _resources

from sinelab.data.errors import ConfigError, SinelabError, StoreError

__all__ = ["ConfigError", "SinelabError", "StoreError", "shipped_path"]


def shipped_path(relative: str):
    """Path of a file shipped in ``sinelab.data`` (for example ``"examples/demo.toml"``)."""
    path = _resources.files(__name__).joinpath(relative)
    if not path.is_file():
        raise ConfigError(f"shipped file {relative!r} does not exist in sinelab.data")
    return path
