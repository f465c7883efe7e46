"""Reproduce Heertjes et al. (2006) on the simulated CD drive: measure, then compare.

:func:`run_heertjes2006` is the pipeline behind ``sweep reproduce heertjes2006 -o DIR``.
It writes three files into ``DIR``, each through the project's own writers, and reads the
paper's reported quantities back from them:

``heertjes2006.h5``
    The shipped campaign ``campaigns/heertjes2006.toml`` (linear limits, levels 1/3/9 mN,
    dead-zone lengths) with each sweep's describing-function prediction ``NAME-pred``
    (:func:`sinelab.sweep.campaign.run.run_campaign` with
    :class:`~sinelab.identify.df.predict.PlanPredictor`): the paper's Figs. 10-12 and 15.
``dropout.h5``
    The dropout study ``examples/cd-dropout.toml``, predicted and searched in the time
    domain for the nominal drive and both linear limits: Figs. 13-14.
``timeseries.h5``
    Time-domain simulations (see :data:`SIMULATIONS`): the nominal drive under a 40 Hz
    force at 1, 3 and 9 mN (Figs. 7 and 9), and a black dot on the drive at rest with a
    1 mN force while it lasts (``examples/cd-black-dot-step.toml``: every setting
    recovers from the same state) for the low-gain limit, the high-gain limit and the
    nominal drive (Fig. 16, analysed by :mod:`sinelab.sweep.workflows.blackdot`).

A file whose content is complete and made with the same settings is reused (no
re-measurement); an interrupted campaign is resumed; ``force=True`` redoes everything. A
file made with other settings (another ``points``) is refused with a ConfigError rather
than silently replaced.

Bit-identical results need one BLAS thread in every process that computes (the thread
count changes the last bit of a demodulated result): ``sweep reproduce`` runs this
function inside :func:`sinelab.sweep.threads.one_blas_thread`, and so should a caller
from Python that wants the command's numbers (``with one_blas_thread():
run_heertjes2006(...)``). Without it the campaign's sweeps may differ from a ``jobs = 1``
run in the last bits (see :mod:`sinelab.sweep.campaign.executors`).
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np

from sinelab.data.errors import ConfigError, SinelabError

from sinelab.sweep.workflows.targets import (HIGH, TableIRow, Target, black_dot_targets,
                                             campaign_targets, df_error_phasor,
                                             dropout_targets, model_targets)

__all__ = ["BLACK_DOT", "FILES", "Reproduction", "SIMULATIONS", "TableIRow", "Target",
           "df_error_phasor", "reproduction_campaign", "reproduction_dropout",
           "reproduction_simulations", "run_heertjes2006"]

#: output file of every stage, in ``out_dir``
FILES = {"campaign": "heertjes2006.h5", "dropout": "dropout.h5",
         "timeseries": "timeseries.h5"}
#: record name -> (shipped scenario config, overrides); forces in N
SIMULATIONS: dict[str, tuple[str, dict[str, Any]]] = {
    "40hz-1mN": ("examples/cd-40hz.toml", {"scenario.amplitude": 0.001}),
    "40hz-3mN": ("examples/cd-40hz.toml", {"scenario.amplitude": 0.003}),
    "40hz-9mN": ("examples/cd-40hz.toml", {"scenario.amplitude": 0.009}),
    "black-dot-alpha-0": ("examples/cd-black-dot-step.toml", {"instrument.alpha": 0.0}),
    "black-dot-alpha-10": ("examples/cd-black-dot-step.toml", {"instrument.alpha": 10.0}),
    "black-dot-alpha-10-delta-0": ("examples/cd-black-dot-step.toml",
                                   {"instrument.alpha": 10.0, "instrument.delta": 0.0}),
}
#: Fig. 16's roles (:func:`sinelab.sweep.workflows.blackdot.black_dot_study`) -> record
BLACK_DOT = {"low": "black-dot-alpha-0", "high": "black-dot-alpha-10-delta-0",
             "nonlinear": "black-dot-alpha-10"}
CAMPAIGN = "campaigns/heertjes2006.toml"
DROPOUT = "examples/cd-dropout.toml"

ProgressFn = Callable[[str, Mapping[str, Any]], None]


@dataclass(frozen=True, eq=False)
class Reproduction:
    """What :func:`run_heertjes2006` wrote and found.

    Attributes
    ----------
    files : dict of str to Path
        ``"campaign"``, ``"dropout"``, ``"timeseries"`` (see :data:`FILES`).
    numbers : tuple of Target
        The paper's reported quantities, reproduced.
    table_i : tuple of TableIRow
        The paper's Table I, alpha = 0, 1, 2, 5, 10, 20.
    df_40hz : dict of str to (ndarray, ndarray)
        Per 40 Hz record: ``(time_s, e_df_m)``, the record's time axis (s) and the
        describing-function prediction of the radial error there (m), shapes (n,).
    df_40hz_phasor_m : dict of str to complex
        The DF phasor of e at 40 Hz (m): ``e_df = Im(Z exp(j 2 pi 40 t))``.
    records : tuple of str
        Every simulation in ``timeseries.h5``.
    wall_s : dict of str to float
        Wall time of each stage (``campaign``, ``dropout``, ``simulate``, ``analyse``)
        and ``total``, s.
    reused : dict of str to bool
        Per file: reused as found (nothing measured).
    points, dropout_points : int or None
        The frequency-point overrides of the campaign and the dropout study (None: as
        shipped).
    black_dot : BlackDotStudy or None
        Fig. 16: the black-dot recoveries of both linear limits and the nominal drive, their
        dominant poles, fitted modes and the nonlinear drive's transition
        (:class:`sinelab.identify.recovery.BlackDotStudy`).
    """

    files: dict[str, Path]
    numbers: tuple[Target, ...]
    table_i: tuple[TableIRow, ...]
    df_40hz: dict[str, tuple[np.ndarray, np.ndarray]]
    df_40hz_phasor_m: dict[str, complex]
    records: tuple[str, ...]
    wall_s: dict[str, float]
    reused: dict[str, bool] = field(default_factory=dict)
    points: int | None = None
    dropout_points: int | None = None
    black_dot: Any = None

    def number(self, key: str) -> Target:
        """The row ``key`` of :attr:`numbers`."""
        for t in self.numbers:
            if t.key == key:
                return t
        raise ConfigError(f"key = {key!r}: no such row; rows: "
                          + ", ".join(t.key for t in self.numbers))


# -- configs ---------------------------------------------------------------------------

def _points(value, what: str = "points") -> int | None:
    from sinelab.data.validate import check_number

    if value is None:
        return None
    return check_number(what, value, integer=True, ge=2, le=10_000)


def _set(table: dict, dotted: str, value) -> None:
    *parents, last = dotted.split(".")
    for p in parents:
        table = table.setdefault(p, {})
    table[last] = value


def _note(text: str, overrides: Mapping[str, Any]) -> str:
    """The shipped TOML text with a trailing comment naming the overrides (provenance)."""
    pairs = ", ".join(f"{k} = {v!r}" for k, v in overrides.items())
    return f"{text.rstrip()}\n# sinelab.sweep.workflows.reproduce overrides: {pairs}\n"


def reproduction_campaign(points: int | None = None):
    """The shipped heertjes2006 campaign, its sweeps at ``points`` frequencies if given.

    Returns
    -------
    sinelab.sweep.campaign.spec.Campaign
    """
    from sinelab.data import shipped_path
    from sinelab.data.validate import read_toml
    from sinelab.sweep.campaign.spec import campaign_from_table, load_campaign

    points = _points(points)
    path = Path(shipped_path(CAMPAIGN))
    if points is None:
        return load_campaign(path)
    table, text = read_toml(path)
    base, _ = read_toml(path.parent / table["base"])
    _set(base, "frequencies.points", points)
    return campaign_from_table(dict(table, base=base), path=path, source=_note(
        text, {f"frequencies.points (in {table['base']})": points}))


def reproduction_dropout(points: int | None = None):
    """The shipped dropout study, at ``points`` frequencies if given (DropoutConfig)."""
    from sinelab.data import shipped_path
    from sinelab.data.validate import read_toml
    from sinelab.identify.df.dropout import dropout_config_from_table, load_dropout_config

    points = _points(points)
    path = Path(shipped_path(DROPOUT))
    if points is None:
        return load_dropout_config(path)
    table, text = read_toml(path)
    _set(table, "dropout.points", points)
    return dropout_config_from_table(table, path=path,
                                     source=_note(text, {"dropout.points": points}))


def reproduction_simulations() -> dict[str, Any]:
    """Record name -> SimulationConfig of every record of :data:`SIMULATIONS`."""
    from sinelab.data import shipped_path
    from sinelab.data.validate import read_toml
    from sinelab.sweep.simulate import simulation_config_from_table

    out = {}
    for name, (rel, overrides) in SIMULATIONS.items():
        path = Path(shipped_path(rel))
        table, text = read_toml(path)
        table = copy.deepcopy(table)
        for k, v in overrides.items():
            _set(table, k, v)
        inst, sc = table["instrument"], table["scenario"]
        table["name"] = name
        if sc["kind"] == "sine":
            what = f"40 Hz force of {sc['amplitude'] * 1e3:g} mN"
        elif "drift_force" in sc:
            what = (f"{sc['length_s'] * 1e3:g} ms black dot at rest, "
                    f"{sc['drift_force'] * 1e3:g} mN force while it lasts")
        else:
            what = (f"{sc['length_s'] * 1e3:g} ms black dot under a 40 Hz "
                    f"{sc['amplitude'] * 1e3:g} mN force")
        table["description"] = (f"CD drive (alpha = {inst['alpha']:g}, delta = "
                                f"{inst['delta'] * 1e9:g} nm), {what}")
        out[name] = simulation_config_from_table(
            table, path=path, source=_note(text, {"name": name, **overrides}))
    return out


# -- the stages ------------------------------------------------------------------------

def _json(value) -> Any:
    return json.loads(json.dumps(value, default=str))


def _stale(path: Path, what: str) -> ConfigError:
    return ConfigError(f"{path}: holds {what} made with other settings (another points?); "
                       "redo it with force=True, or use another folder")


def _campaign_state(camp, out: Path) -> str:
    """``"missing"``, ``"complete"`` (every sweep and prediction of this campaign, of the
    same variant keys), ``"stale"`` (a sweep of another key) or ``"partial"``."""
    from sinelab.data.store import Store
    from sinelab.data.attributes import attr_value

    if not out.exists():
        return "missing"
    try:
        with Store(out, "r") as s:
            sweeps = s.file.get("sweeps", {})
            state = "complete"
            for v in camp.variants:
                for name in v.sweep_names():
                    if name not in sweeps:
                        state = "partial"
                        continue
                    attrs = sweeps[name].attrs
                    if attr_value(attrs.get("variant_key", "")) != v.key:
                        return "stale"
                    if (attr_value(attrs.get("status", "")) != "complete"
                            or (camp.predict and f"{name}-pred" not in sweeps)):
                        state = "partial"
            return state
    except SinelabError:
        return "partial"


def _dropout_state(cfg, out: Path) -> str:
    from sinelab.data.dropout_store import read_dropout

    if not out.exists():
        return "missing"
    try:
        ds = read_dropout(out, cfg.name)
    except SinelabError:
        return "partial"
    if (not np.array_equal(ds.frequency_hz, cfg.frequency_hz)
            or _json(ds.metadata.get("config")) != _json(cfg.raw)):
        return "stale"
    want = ("nominal", "low_gain", "high_gain") if cfg.compare_linear else ("nominal",)
    full = all(v in ds.levels and ds.levels[v].measured for v in want)
    return "complete" if full else "partial"


def _simulations_state(cfgs: Mapping[str, Any], out: Path) -> str:
    from sinelab.data.store import Store
    from sinelab.data.attributes import attr_value
    from sinelab.data.timeseries import simulation_names

    if not out.exists():
        return "missing"
    try:
        with Store(out, "r") as s:
            g = s.file.get("simulations", {})
            stored = {n: json.loads(attr_value(g[n].attrs.get("config_json", "null")))
                      for n in simulation_names(s.file)}
    except SinelabError:
        return "partial"
    if any(n in stored and stored[n] != _json(c.raw) for n, c in cfgs.items()):
        return "stale"
    return "complete" if set(cfgs) <= set(stored) else "partial"


def _campaign_run(camp, out: Path, jobs: int, force: bool, emit) -> None:
    from sinelab.identify.df.predict import PlanPredictor
    from sinelab.sweep.campaign.journal import journal_dir
    from sinelab.sweep.campaign.run import run_campaign

    resume = not force and journal_dir(out).is_dir()   # else nothing to resume: afresh
    emit("campaign", {"event": "resume" if resume else "start", "file": out})
    try:
        run_campaign(camp, out, jobs=jobs, predictor=PlanPredictor(), resume=resume,
                     overwrite=not resume,
                     progress=lambda ev, info: emit("campaign", {"event": ev, "info": info}))
    except ConfigError as exc:
        # a refused resume (its message starts with the parameter): the journal is of
        # other settings
        if resume and str(exc).lstrip("-").startswith("resume"):
            raise _stale(out, f"a journal of campaign {camp.name!r}") from None
        raise


def _dropout_run(cfg, out: Path, emit) -> None:
    from sinelab.data.dropout_store import write_dropout
    from sinelab.identify.df.dropout import run_dropout

    emit("dropout", {"event": "start", "file": out})

    def tell(ev):
        if ev.finished:
            emit("dropout", {"event": "frequency", "info": ev})

    write_dropout(out, run_dropout(cfg, progress=tell), overwrite=True)


def _simulations_run(cfgs: Mapping[str, Any], out: Path, emit) -> None:
    from sinelab.data.timeseries import write_simulation
    from sinelab.sweep.simulate import simulate

    emit("simulate", {"event": "start", "file": out})
    runs = []
    for name, cfg in cfgs.items():
        runs.append(simulate(cfg))
        emit("simulate", {"event": "record", "name": name})
    for k, ts in enumerate(runs):   # a crash in between leaves a partial file: redone
        write_simulation(out, ts, append=k > 0, overwrite=k == 0)


def _stage(stage: str, out: Path, what: str, force: bool, state, run, emit) -> bool:
    """Run one stage unless its file is complete (then True: reused)."""
    found = "missing" if force else state()
    if found == "complete":
        emit(stage, {"event": "reused", "file": out})
        return True
    if found == "stale":
        raise _stale(out, what)
    run()
    return False


def _black_dot(cfgs, out: Path):
    from sinelab.data.timeseries import read_simulation
    from sinelab.sweep.workflows.blackdot import black_dot_study

    return black_dot_study({r: cfgs[n] for r, n in BLACK_DOT.items()},
                           {r: read_simulation(out, n) for r, n in BLACK_DOT.items()})


def _df_40hz(cfgs, out: Path):
    from sinelab.data.timeseries import read_simulation

    curves, phasors = {}, {}
    for name, cfg in cfgs.items():
        sc = cfg.scenario
        if sc.kind != "sine":
            continue
        ts = read_simulation(out, name)
        z = df_error_phasor(cfg.instrument, sc.amplitude, sc.frequency_hz)
        t = np.array(ts.time_s)
        e_df = np.imag(z * np.exp(2j * np.pi * sc.frequency_hz * t))
        t.setflags(write=False)
        e_df.setflags(write=False)
        curves[name], phasors[name] = (t, e_df), z
    return curves, phasors


# -- the pipeline ----------------------------------------------------------------------

def run_heertjes2006(out_dir, *, jobs: int = 2, progress: ProgressFn | None = None,
                     force: bool = False, points: int | None = None,
                     dropout_points: int | None = None) -> Reproduction:
    """Measure the paper's data on the simulated drive into ``out_dir`` and compare.

    Parameters
    ----------
    out_dir : str or Path
        Folder for the three files of :data:`FILES` (created if missing).
    jobs : int
        Campaign sweeps measured in parallel processes (>= 1).
    progress : callable, optional
        ``progress(stage, info)`` with ``stage`` one of ``"campaign"``, ``"dropout"``,
        ``"simulate"``, ``"analyse"``, ``"done"`` and ``info`` a dict whose ``"event"`` is
        ``"start"``, ``"resume"``, ``"reused"`` (with ``"file"``), ``"finished"`` (with
        ``"wall_s"``), or passed through: the campaign's own events (``"sweep-start"``,
        ``"point"``, ``"sweep-done"``, ``"saved"``, with their ``"info"``), a dropout
        frequency done (``"frequency"``, ``"info"``: a TrialEvent), a record simulated
        (``"record"``, ``"name"``).
    force : bool
        Redo every file; otherwise complete files of the same settings are reused and an
        interrupted campaign is resumed.
    points : int, optional
        Frequency points of every campaign sweep (``frequencies.points``) and, unless
        ``dropout_points`` is given, of the dropout study (``dropout.points``); None: as
        shipped (80 and 17). Small values make a quick, coarse run.
    dropout_points : int, optional
        Frequency points of the dropout study alone.

    Returns
    -------
    Reproduction

    Raises
    ------
    ConfigError
        A bad ``points``, ``dropout_points`` or ``jobs``; a file in ``out_dir`` made with
        other settings (and not ``force``).
    """
    from sinelab.data.validate import check_number

    points = _points(points)
    dropout_points = _points(dropout_points, "dropout_points") or points
    jobs = check_number("jobs", jobs, integer=True, ge=1)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"out_dir = {str(out)!r}: is a file, not a folder")
    t_start = time.perf_counter()
    camp = reproduction_campaign(points)
    dcfg = reproduction_dropout(dropout_points)
    sims = reproduction_simulations()
    out.mkdir(parents=True, exist_ok=True)
    files = {k: out / v for k, v in FILES.items()}

    def emit(stage: str, info: Mapping[str, Any]) -> None:
        if progress is not None:
            progress(stage, info)

    stages = (
        ("campaign", "campaign", f"campaign {camp.name!r}",
         lambda: _campaign_state(camp, files["campaign"]),
         lambda: _campaign_run(camp, files["campaign"], jobs, force, emit)),
        ("dropout", "dropout", f"dropout study {dcfg.name!r}",
         lambda: _dropout_state(dcfg, files["dropout"]),
         lambda: _dropout_run(dcfg, files["dropout"], emit)),
        ("simulate", "timeseries", "simulations",
         lambda: _simulations_state(sims, files["timeseries"]),
         lambda: _simulations_run(sims, files["timeseries"], emit)))
    wall, reused = {}, {}
    for stage, key, what, state, run in stages:
        ts = time.perf_counter()
        reused[key] = _stage(stage, files[key], what, force, state, run, emit)
        wall[stage] = time.perf_counter() - ts
        emit(stage, {"event": "finished", "wall_s": wall[stage]})
    ts = time.perf_counter()
    emit("analyse", {"event": "start"})
    high = next(v for v in camp.variants if v.name == HIGH)
    table, model_rows = model_targets()
    black_dot = _black_dot(sims, files["timeseries"])
    numbers = (campaign_targets(files["campaign"], float(high.config.instrument["alpha"]))
               + dropout_targets(files["dropout"]) + model_rows
               + black_dot_targets(black_dot))
    curves, phasors = _df_40hz(sims, files["timeseries"])
    wall["analyse"] = time.perf_counter() - ts
    emit("analyse", {"event": "finished", "wall_s": wall["analyse"]})
    wall["total"] = time.perf_counter() - t_start
    emit("done", {"event": "finished", "wall_s": wall["total"]})
    return Reproduction(files=files, numbers=tuple(numbers), table_i=table, df_40hz=curves,
                        df_40hz_phasor_m=phasors, records=tuple(sims), wall_s=wall,
                        reused=reused, points=points, dropout_points=dropout_points,
                        black_dot=black_dot)
