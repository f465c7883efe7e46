"""What a campaign is: its file, its variants, and the manifest a run records.

A campaign file (TOML)::

    name = "levels"
    base = "cd-nominal-3mN.toml"        # a sweep config, relative to this file, or a table
    predict = false                     # also store each sweep's DF prediction
    [grid]                              # cartesian product of dotted overrides ...
    "excitation.amplitude" = [1e-3, 3e-3, 9e-3]
    "instrument.alpha" = [0.0, 10.0]
    # ... or an explicit list:
    # [[variant]]
    # name = "low-gain"
    # "instrument.alpha" = 0.0

:func:`load_campaign` and :func:`campaign_from_table` validate it whole (every variant's
resolved sweep config, its simulated instrument opened once) and give a :class:`Campaign`
of :class:`Variant` objects; :func:`manifest` is the plain-data description of it that a
run keeps beside its journals, against which a resume is checked
(:mod:`sinelab.sweep.campaign.journal`). Running it: :mod:`sinelab.sweep.campaign.run`.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from sinelab.data import shipped_path
from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section, check_name, read_toml

from sinelab.sweep.config import SweepConfig, config_from_table

__all__ = ["Campaign", "Variant", "campaign_from_table", "load_campaign", "manifest",
           "variant_from_table"]


@dataclass(frozen=True, eq=False)
class Variant:
    """One sweep config of a campaign: its name, overrides and resolved table."""

    name: str
    overrides: Mapping[str, Any]
    table: Mapping[str, Any]
    config: SweepConfig

    @functools.cached_property
    def key(self) -> str:
        """Hash of the resolved config: equal keys mean the same measurement."""
        text = json.dumps(self.table, sort_keys=True, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @functools.cached_property
    def plans(self) -> tuple:
        """The config's plans (built once: every rebuild asks for them)."""
        return self.config.plans()

    def sweep_names(self) -> list[str]:
        return [p.name for p in self.plans]


@dataclass(frozen=True, eq=False)
class Campaign:
    """A validated campaign: its variants in file order, whether predictions are stored,
    the file's text and path."""

    name: str
    variants: tuple[Variant, ...]
    predict: bool
    source: str
    path: Path | None = None
    description: str = ""

    @property
    def simulated(self) -> bool:
        """True when every variant's instrument is a simulator (parallel executors only
        run those)."""
        return all(str(v.config.instrument.get("kind", "")).startswith("sim:")
                   for v in self.variants)


def _set_dotted(table: dict, key: str, value) -> None:
    parts = key.split(".")
    if not all(parts) or len(parts) < 2:
        raise ConfigError(f"override {key!r}: must be a dotted key such as "
                          "'excitation.amplitude' or 'instrument.alpha'")
    node = table
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"override {key!r}: {p!r} is not a table in the base config")
        node = nxt
    node[parts[-1]] = value


def _label(key: str, value) -> str:
    v = f"{value:g}" if isinstance(value, float) else str(value)
    text = f"{key.split('.')[-1]}-{v}"
    return "".join(c if c.isalnum() or c in "_.-" else "-" for c in text)


def load_campaign(path) -> Campaign:
    """Read and validate a campaign file (see the module docstring)."""
    table, text = read_toml(path)
    return campaign_from_table(table, source=text, path=Path(path))


def campaign_from_table(table: Mapping[str, Any], *, source: str = "",
                        path: Path | None = None) -> Campaign:
    """Validate a campaign and every variant's sweep config (instrument keys included)."""
    top = Section(table, "")
    name = check_name(top.string("name"))
    description = top.string("description", "")
    predict = top.boolean("predict", False)
    base = top.raw("base")
    if isinstance(base, str):
        base_path = Path(base) if path is None else (path.parent / base)
        if not base_path.is_file():
            where = (f"relative to the campaign file, in {path.parent.resolve()}"
                     if path is not None else "relative to the working directory")
            try:
                hint = (f"; a shipped config of that name is "
                        f"{shipped_path(f'examples/{Path(base).name}')}")
            except ConfigError:
                hint = ""
            raise ConfigError(f"base = {base!r}: no such config file {base_path} (looked "
                              f"{where}){hint}")
        base_table, _ = read_toml(base_path)
    elif isinstance(base, Mapping):
        base_table = dict(base)
    else:
        raise ConfigError(f"base = {base!r}: must be a sweep config path or an inline table")
    grid = top.raw("grid", None)
    variants_raw = top.raw("variant", None)
    top.finish()
    if (grid is None) == (variants_raw is None):
        raise ConfigError("campaign: give either [grid] or [[variant]] tables (one of them)")
    specs: list[tuple[str, dict]] = []
    if grid is not None:
        if not isinstance(grid, Mapping) or not grid:
            raise ConfigError(f"[grid] = {grid!r}: must hold at least one dotted key = [values]")
        keys = list(grid)
        for k in keys:
            vals = grid[k]
            if not isinstance(vals, list) or not vals:
                raise ConfigError(f"grid.{k!r} = {vals!r}: must be a non-empty list of values")
        for combo in itertools.product(*(grid[k] for k in keys)):
            ov = dict(zip(keys, combo))
            specs.append(("_".join(_label(k, v) for k, v in ov.items()), ov))
    else:
        if not isinstance(variants_raw, list) or not variants_raw:
            raise ConfigError("[[variant]]: must be a non-empty list of tables")
        for i, v in enumerate(variants_raw):
            if not isinstance(v, Mapping) or "name" not in v:
                raise ConfigError(f"variant[{i}]: must be a table with a name")
            ov = {k: val for k, val in v.items() if k != "name"}
            specs.append((check_name(str(v["name"]), f"variant[{i}].name"), ov))
    names = [n for n, _ in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"campaign: variant name {dup[0]!r} occurs twice")
    variants = []
    for vname, ov in specs:
        t = copy.deepcopy(base_table)
        for k, val in ov.items():
            _set_dotted(t, k, val)
        t["name"] = vname
        try:
            cfg = config_from_table(t, source=json.dumps(t, default=str))
        except ConfigError as exc:
            raise ConfigError(f"variant {vname!r}: {exc}") from None
        variants.append(Variant(vname, ov, t, cfg))
    _check_instruments(variants)
    sweeps = [s for v in variants for s in v.sweep_names()]
    if len(set(sweeps)) != len(sweeps):
        raise ConfigError("campaign: two variants produce the same sweep name")
    return Campaign(name=name, variants=tuple(variants), predict=predict, source=source,
                    path=path, description=description)


def _check_instruments(variants: Sequence[Variant]) -> None:
    """Open every variant's instrument once (cheap for simulators) so a bad override
    fails before anything is measured."""
    from sinelab.instruments import open_instrument

    from sinelab.sweep.scheduler import check_plans

    for v in variants:
        kind = str(v.config.instrument.get("kind", ""))
        if not kind.startswith("sim:"):
            continue  # hardware is opened when its sweep runs
        try:
            with open_instrument(v.config.instrument) as inst:
                check_plans(inst, v.config.plans(), v.config.responses)
        except ConfigError as exc:
            raise ConfigError(f"variant {v.name!r}: {exc}") from None


def variant_from_table(table: Mapping[str, Any],
                       overrides: Mapping[str, Any] | None = None) -> Variant:
    """The variant of a resolved sweep-config table (its ``name`` the variant's) and its
    ``overrides``, as a worker process rebuilds it from what it was sent; its
    :attr:`Variant.key` is the campaign's for the same table."""
    cfg = config_from_table(table, source=json.dumps(table, default=str))
    return Variant(cfg.name, dict(overrides or {}), table, cfg)


def manifest(campaign: Campaign) -> dict[str, Any]:
    """The campaign as plain data: name, predict, and per variant its key, overrides and
    sweep names (what a run writes beside its journals; a resume compares against it)."""
    return {"name": campaign.name, "predict": campaign.predict,
            "variants": {v.name: {"key": v.key, "overrides": dict(v.overrides),
                                  "sweeps": v.sweep_names()} for v in campaign.variants}}
