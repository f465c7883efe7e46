"""Run a sweep config into an HDF5 file: the library function behind ``sweep run``.

Everything that can be refused is refused before the output file is touched: the config,
the instrument's keys (by opening it), the plan against the instrument's limits, and
sweep names that the file already holds.

Also what every measured sweep group is made of, for :func:`run_config` and campaigns
alike: :func:`layout_for` (its datasets) and :func:`sweep_attrs` (its config and
instrument description).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Sequence

from sinelab.data.errors import ConfigError, StoreError
from sinelab.data.store import (ChannelInfo, Store, StoreSink, SweepLayout, check_new_names,
                                stored_points)
from sinelab.instruments import open_instrument

from sinelab.sweep.config import SweepConfig
from sinelab.sweep.level import LEVEL_EXTRA, LEVEL_FLAG
from sinelab.sweep.observe import ObservedSink
from sinelab.sweep.resolution import PLACEMENT_EXTRA
from sinelab.sweep.scheduler import Engine, ProgressFn, RunStats, check_plans

#: flags the engine adds to the instrument's own
ENGINE_FLAGS = ("excess_scatter",)


def layout_for(instrument, cfg: SweepConfig) -> SweepLayout:
    """The datasets of a measured sweep of ``cfg`` on ``instrument``: a levelled sweep
    (``[excitation.level]``) also has the ``level_unreached`` flag and the diagnostics
    :data:`~sinelab.sweep.level.LEVEL_EXTRA`; an instrument with repeat flags the
    ``repeats`` count; an auto-resolution sweep the per-point ``placement``
    (:data:`~sinelab.sweep.resolution.PLACEMENT_EXTRA`)."""
    out = next(o for o in instrument.outputs if o.name == cfg.excitation_channel)
    levelled = cfg.level is not None
    return SweepLayout(
        channels=tuple(ChannelInfo(c.name, c.unit) for c in instrument.channels),
        responses=cfg.responses,
        flags=tuple(instrument.flag_names) + ENGINE_FLAGS + ((LEVEL_FLAG,) if levelled else ()),
        harmonics=cfg.integration.harmonics,
        excitation_channel=cfg.excitation_channel,
        excitation_unit=out.unit,
        extra=(REPEATS_EXTRA if getattr(instrument, "repeat_flags", ()) else ())
        + (LEVEL_EXTRA if levelled else ())
        + (PLACEMENT_EXTRA if cfg.resolution.auto else ()))


#: the per-point count of repetitions (instruments with repeat flags; see the scheduler)
REPEATS_EXTRA = (("repeats", "i8", "1"),)


def sweep_attrs(instrument, cfg: SweepConfig) -> dict[str, Any]:
    """The attributes every measured sweep group gets: the config (TOML and JSON), the
    instrument's description (JSON) and the config's description."""
    return {"config_toml": cfg.source, "config_json": cfg.to_json(),
            "instrument_json": json.dumps(instrument.describe(), default=str),
            "description": cfg.description}


def resume_state(cfg: SweepConfig, output) -> tuple[list, dict[str, list], set[str]]:
    """What ``sweep run --resume`` measures: the plans still to do (a sweep stored complete
    is skipped, a partial one goes on after its points, one not in the file is measured
    whole), the stored points of each partial sweep (the engine's ``prior``) and their
    names. Refuses a file that does not exist, and a stored sweep measured with another
    config (its ``config_json`` differs)."""
    output = Path(output)
    if not output.is_file():
        raise StoreError(f"--resume: {output} does not exist; run without --resume")
    todo, prior, partial = [], {}, set()
    with Store(output, "r") as store:
        for plan in cfg.plans():
            attrs = store.sweep_attrs(plan.name, ("status", "config_json", "kind"))
            if attrs is None:
                todo.append(plan)
                continue
            if attrs.get("kind", "measurement") != "measurement" or json.loads(
                    attrs.get("config_json", "{}")) != json.loads(cfg.to_json()):
                raise StoreError(f"--resume: sweep {plan.name!r} in {output} was measured with "
                                 "another config; resume with the config it was measured "
                                 "with, or use --force to measure it again")
            if attrs["status"] == "complete":
                continue
            partial.add(plan.name)
            prior[plan.name] = stored_points(store.read(plan.name))
            todo.append(plan)
    return todo, prior, partial


def run_config(cfg: SweepConfig, output, *, append: bool = False, overwrite: bool = False,
               resume: bool = False, progress: ProgressFn | None = None,
               on_start=None, observers: Sequence[Any] = ()) -> RunStats:
    """Measure every sweep of ``cfg`` and write it to ``output``.

    Parameters
    ----------
    cfg : SweepConfig
    output : path
        HDF5 file. A new file is created unless ``append`` (add the sweeps to an existing
        sinelab file) or ``overwrite`` (replace an existing file, once everything else has
        been validated) or ``resume`` (continue an interrupted run of the same config: a
        partial sweep goes on after its stored points, as it would have; complete ones are
        kept; :func:`resume_state`).
    progress : callable, optional
        Called after every point (see :data:`sinelab.sweep.scheduler.ProgressFn`).
    on_start : callable, optional
        Called once everything is validated and the file is open, just before the
        instrument plays anything (the CLI says then that the noise floor comes first).
    observers : sequence, optional
        Objects that watch the run (the live view, :class:`sinelab.sweep.live.LiveFeed`):
        ``begin(plan)``, ``point(plan, point)``, ``end(plan, status)`` and, if they have
        them, ``planned(plans)``, ``describe(plan, layout)`` and ``noise_floor(plan,
        summary)`` (:mod:`sinelab.sweep.observe`). Each is told after the file has the
        point; what an observer raises is logged, never raised into the measurement.

    Returns
    -------
    RunStats
        Timing of the run. On Ctrl-C or an error the exception propagates; the completed
        points are in the file and the interrupted sweep is marked ``partial``.
    """
    output = Path(output)
    plans = cfg.plans()
    prior: dict[str, list] = {}
    partial: set[str] = set()
    if resume:
        if append or overwrite:
            raise ConfigError("--resume: excludes --append and --force")
        plans, prior, partial = resume_state(cfg, output)
    with open_instrument(cfg.instrument) as inst:
        check_plans(inst, plans, cfg.responses)
        layout = layout_for(inst, cfg)
        if output.exists() and not output.is_file():
            raise StoreError(f"{output}: exists and is not a file")
        if output.exists() and not (append or overwrite or resume):
            raise StoreError(f"{output}: exists; use --append to add sweeps, --resume to "
                             "continue an interrupted run or --force to replace it")
        if resume:
            mode = "a"
        elif append and output.exists():
            check_new_names(output, [p.name for p in plans])
            mode = "a"
        else:
            if output.exists():
                output.unlink()
            mode = "w"
        attrs: dict[str, Any] = {**sweep_attrs(inst, cfg),
                                 "config_path": str(cfg.path) if cfg.path else ""}
        with Store(output, mode) as store:
            sink = StoreSink(store, layout, attrs, resuming=partial)
            if observers:
                sink = ObservedSink(sink, observers, layout, prior)
                sink.planned(plans)
            if on_start is not None:
                on_start()
            return Engine(inst, cfg.responses, progress).run(plans, sink, prior=prior)
