"""sinelab.data: the FRF dataset, its HDF5 store, and the data sinelab ships.

The ground floor of sinelab (it imports nothing of sinelab above it):

* :mod:`~sinelab.data.errors`: the exception root and its general subclasses;
* :mod:`~sinelab.data.validate`: typed, range-checked config values and the one name
  rule (:func:`~sinelab.data.validate.check_name`);
* :mod:`~sinelab.data.atomic`: files written in one piece;
* :mod:`~sinelab.data.attributes`: HDF5 attributes as plain values (metadata, JSON);
* :mod:`~sinelab.data.frf`: the FRF dataset; :mod:`~sinelab.data.store`: its HDF5 store;
  :mod:`~sinelab.data.timeseries` (simulations) and :mod:`~sinelab.data.dropout_store`
  (dropout studies) in the same file format; :mod:`~sinelab.data.journal`: the
  append-only journal of a campaign's points.

The shipped files (example sweep configs in ``examples/``, parameter sets in ``drives/``)
are package data; reach them with :func:`shipped_path`.

Logging: every module logs to ``logging.getLogger(__name__)``, under the ``"sinelab"``
logger, which has a ``NullHandler`` (the library convention: nothing is printed unless the
application configures logging, e.g. ``logging.basicConfig(level=logging.INFO)``, or
``sweep -v``).
"""

import logging as _logging
from importlib import resources as _resources

# every sinelab module imports sinelab.data (its errors) first: the one place for it
_logging.getLogger("sinelab").addHandler(_logging.NullHandler())

from sinelab.data.errors import ConfigError, SinelabError, StoreError

__all__ = ["ConfigError", "SinelabError", "StoreError", "shipped_path"]


def shipped_path(relative: str):
    """Path of a file shipped in ``sinelab.data`` (for example ``"examples/demo.toml"``)."""
    path = _resources.files(__name__).joinpath(relative)
    if not path.is_file():
        raise ConfigError(f"shipped file {relative!r} does not exist in sinelab.data")
    return path
