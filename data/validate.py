"""Reading configuration tables with clear one-line errors.

A :class:`Section` wraps one TOML table (or any mapping) and hands out typed, range-checked
values. Every error names the dotted key, the value and what is allowed, for example::

    frequencies.start_hz = -5: must be a number > 0 (Hz)

Call :meth:`Section.finish` last: it rejects keys nobody asked for (typos must not pass
silently). Used by the sweep config and by every instrument backend.

:func:`check_number`, :func:`check_numbers` check single values; :func:`check_name` is the
one rule for names (of sweeps, simulations, campaigns, channels, flags); :func:`read_toml`
and :func:`parse_toml` read TOML with one-line errors.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping, Sequence

from sinelab.data.errors import ConfigError

_REQUIRED = object()


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class Section:
    """Typed access to one configuration table.

    Parameters
    ----------
    table : mapping
        The table as parsed from TOML.
    path : str
        Dotted name of the table for messages (``"frequencies"``, ``"instrument"``).
    """

    def __init__(self, table: Any, path: str):
        if not isinstance(table, Mapping):
            raise ConfigError(f"[{path}] must be a table, got {table!r}")
        self.table = dict(table)
        self.path = path
        self._seen: set[str] = set()

    def key(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.table

    def raw(self, key: str, default: Any = _REQUIRED) -> Any:
        self._seen.add(key)
        if key in self.table:
            return self.table[key]
        if default is _REQUIRED:
            raise ConfigError(f"{self.key(key)} is missing: it is required")
        return default

    def fail(self, key: str, value: Any, allowed: str) -> ConfigError:
        return ConfigError(f"{self.key(key)} = {value!r}: {allowed}")

    def number(
        self,
        key: str,
        default: Any = _REQUIRED,
        *,
        unit: str = "",
        gt: float | None = None,
        ge: float | None = None,
        le: float | None = None,
        lt: float | None = None,
        integer: bool = False,
    ) -> Any:
        """A finite number (int or float) within the given bounds; ``default`` if absent."""
        value = self.raw(key, default)
        if value is default and key not in self.table:
            return value
        return check_number(self.key(key), value, unit=unit, gt=gt, ge=ge, le=le, lt=lt,
                            integer=integer)

    def string(self, key: str, default: Any = _REQUIRED, *, choices: Sequence[str] | None = None):
        value = self.raw(key, default)
        if value is default and key not in self.table:
            return value
        if not isinstance(value, str):
            raise self.fail(key, value, "must be a string")
        if choices is not None and value not in choices:
            raise self.fail(key, value, "must be one of " + ", ".join(repr(c) for c in choices))
        return value

    def boolean(self, key: str, default: Any = _REQUIRED) -> Any:
        value = self.raw(key, default)
        if value is default and key not in self.table:
            return value
        if not isinstance(value, bool):
            raise self.fail(key, value, "must be true or false")
        return value

    def numbers(self, key: str, default: Any = _REQUIRED, *, unit: str = "", min_len: int = 1,
                **bounds: float) -> Any:
        """A list of finite numbers, each within the bounds."""
        value = self.raw(key, default)
        if value is default and key not in self.table:
            return value
        return check_numbers(self.key(key), value, unit=unit, min_len=min_len, **bounds)

    def table_of(self, key: str, default: Any = _REQUIRED) -> "Section | Any":
        value = self.raw(key, default)
        if value is default and key not in self.table:
            return value
        return Section(value, self.key(key))

    def finish(self, also_allowed: Iterable[str] = ()) -> None:
        """Reject keys that were never read (and are not in ``also_allowed``)."""
        unknown = sorted(set(self.table) - self._seen - set(also_allowed))
        if unknown:
            known = sorted(self._seen | set(also_allowed))
            where = f"in [{self.path}]" if self.path else "at the top level"
            raise ConfigError(
                f"{self.key(unknown[0])}: unknown key; allowed {where}: " + ", ".join(known)
            )


def _bounds_text(unit: str, gt, ge, le, lt, integer: bool) -> str:
    parts = []
    if gt is not None:
        parts.append(f"> {gt:g}")
    if ge is not None:
        parts.append(f">= {ge:g}")
    if lt is not None:
        parts.append(f"< {lt:g}")
    if le is not None:
        parts.append(f"<= {le:g}")
    kind = "an integer" if integer else "a number"
    text = f"must be {kind}" + (" " + " and ".join(parts) if parts else "")
    return text + (f" ({unit})" if unit else "")


def check_number(name: str, value: Any, *, unit: str = "", gt=None, ge=None, le=None, lt=None,
                 integer: bool = False):
    """Validate one number; return it (``int`` when ``integer``)."""
    allowed = _bounds_text(unit, gt, ge, le, lt, integer)
    if not _is_number(value) or not math.isfinite(value):
        raise ConfigError(f"{name} = {value!r}: {allowed}")
    if integer and int(value) != value:
        raise ConfigError(f"{name} = {value!r}: {allowed}")
    if ((gt is not None and not value > gt) or (ge is not None and not value >= ge)
            or (lt is not None and not value < lt) or (le is not None and not value <= le)):
        raise ConfigError(f"{name} = {value!r}: {allowed}")
    return int(value) if integer else value


def check_numbers(name: str, value: Any, *, unit: str = "", min_len: int = 1, **bounds):
    """Validate a list of numbers; return it as a list of floats."""
    if not isinstance(value, (list, tuple)) or len(value) < min_len:
        raise ConfigError(
            f"{name} = {value!r}: must be a list of at least {min_len} number(s)"
            + (f" ({unit})" if unit else "")
        )
    out = []
    for i, v in enumerate(value):
        out.append(float(check_number(f"{name}[{i}]", v, unit=unit, **bounds)))
    return out


_NAME_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.-")


def check_name(name: Any, key: str = "name") -> str:
    """The one name rule of sinelab: a name usable as one HDF5 path component and as part of
    a file name (sweeps, simulations, dropout studies, campaigns, variants, and the channels
    and flags stored under them).

    Parameters
    ----------
    name : str
        Letters, digits, ``_``, ``.`` and ``-`` only (so no ``/``, no NUL, no space), not
        empty and not only dots (``.``, ``..``).
    key : str
        What the error names (``"name"``, ``"channel"``, ``"variant[2].name"``).

    Returns
    -------
    str
        ``name``.

    Raises
    ------
    ConfigError
        ``<key> = <name>: use letters, digits, ...``.
    """
    if (not isinstance(name, str) or not name or not set(name) <= _NAME_CHARS
            or set(name) == {"."}):
        raise ConfigError(f"{key} = {name!r}: use letters, digits, '_', '.' and '-' only "
                          "(and not '.' or '..')")
    return name


def read_toml(path) -> tuple[dict, str]:
    """Parse a TOML file; return the table and its text. One-line errors for a missing or
    unreadable file, text that is not UTF-8, and TOML syntax."""
    from pathlib import Path

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such config file") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not a UTF-8 text (TOML) file (byte {exc.start})") from None
    return parse_toml(text, p), text


def parse_toml(text: str, path=None) -> dict:
    import tomllib

    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path or 'config'}: not valid TOML ({exc})") from None
