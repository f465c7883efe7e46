"""The paper's Fig. 16 on the simulated drive: the recovery from a black dot of both linear
limits and of the nonlinear drive, from the same state.

:func:`black_dot_study` takes the three simulations (their configs and records; the
reproduction's ``black-dot-*`` records of ``examples/cd-black-dot-step.toml``) and returns
a :class:`~sinelab.identify.recovery.BlackDotStudy`:

* the dominant closed-loop poles of both linear limits from the simulator's exact
  discrete model (:func:`~sinelab.identify.recovery.closed_loop_poles`);
* the modes fitted to each linear limit's recovery (matrix pencil,
  :func:`~sinelab.identify.recovery.fit_free_response`) over :data:`FIT_LENGTH_S` from
  :data:`FIT_SKIP_SAMPLES` after the dot, and the fit's dominant mode with its envelope;
* the nonlinear drive's local dynamics against both limits (:func:`branch_likeness`): at
  every sample after the dot both linear limits are started from the nonlinear loop's
  exact state and run for :data:`HORIZON_S`; the transition is where the nonlinear loop
  stops moving more like the high-gain limit than the low-gain one, and its error level
  there is compared with the dead zone's length delta.

Why these conditions: the scenario starts the drive at rest on the track and pushes the
lens with a constant force only while the dot lasts. The blind controller's input is 0,
so its output stays 0 whatever alpha and delta are, and every setting finds the lens at
the same place and speed when the dot ends: the recovery is each loop's own response from
one common state (a step of e, from 0 to -232 nm, at the controller's input). Under the
40 Hz force of ``examples/cd-black-dot.toml`` the error before the dot, and so the drift
during it, differs by setting (the low-gain drive's larger error even makes it lose track),
which compares the disturbance rejection before the dot rather than the recovery.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError, SinelabError

from sinelab.identify.recovery import (BlackDotStudy, Likeness, Response, closed_loop_poles,
                                       fit_free_response, likeness)

#: samples after the dot before the fit: the two-sample loop delay (with the hold) has
#: flushed, so the response is a free response of the closed loop's modes from then on
FIT_SKIP_SAMPLES = 3
#: fitted span, s: 5.5 decay times of the slowest dominant pair (alpha = 10: 1/1369 s)
FIT_LENGTH_S = 4e-3
#: horizon of the linear continuations, s: long enough for a change of the nonlinearity's
#: output to reach e through the loop (2 samples of delay, then the lens), short against
#: the half period of the fastest dominant oscillation (pi / 1.1e4 rad/s = 0.29 ms)
HORIZON_S = 1e-4
#: the program state a branch copies (every array the loop kernel keeps between samples)
_STATE = ("s", "zst", "dbuf", "dptr", "nl_state")
ROLES = ("low", "high", "nonlinear")


def _copy_state(src, dst) -> None:
    for name in _STATE:
        a, b = getattr(src.program, name), getattr(dst.program, name)
        if a.shape != b.shape:
            raise ConfigError(f"instrument: the linear limit's loop differs in structure from "
                              f"the nonlinear drive's ({name} {b.shape} against {a.shape})")
        np.copyto(b, a)


def branch_likeness(nonlinear_cfg, high_instrument: Mapping[str, Any],
                    low_instrument: Mapping[str, Any], *, from_s: float,
                    horizon_s: float = HORIZON_S, signal: str = "e"):
    """The nonlinear drive's local dynamics against its linear limits (see
    :class:`~sinelab.identify.recovery.Likeness`).

    The scenario of ``nonlinear_cfg`` (a SimulationConfig) is run sample by sample; at every
    sample from ``from_s`` on the loop's state is copied into the two linear limits
    (``high_instrument``, ``low_instrument``: ``[instrument]`` tables of the same loop) and
    each is run for ``horizon_s`` with the scenario's own inputs.

    Returns
    -------
    likeness : Likeness
    e : ndarray
        The nonlinear drive's recorded ``signal`` (the record's samples), to compare with
        its stored record.
    """
    from sinelab.instruments import open_instrument
    from sinelab.sweep.simulate import scenario_inputs

    for name, table in (("nonlinear", nonlinear_cfg.instrument), ("high", high_instrument),
                        ("low", low_instrument)):
        if float(table.get("noise_rms", 0.0) or 0.0) > 0:
            raise ConfigError(f"{name} instrument.noise_rms = {table['noise_rms']!r}: the "
                              "continuations need a noise-free drive (noise_rms = 0)")
    insts = [open_instrument(dict(t)) for t in (nonlinear_cfg.instrument, high_instrument,
                                                low_instrument)]
    try:
        nl, hi, lo = insts
        inp = scenario_inputs(nl, nonlinear_cfg.scenario)
        fs = float(nl.sample_rate_hz)
        h = max(1, int(round(horizon_s * fs)))
        x, gate, out = inp.excitation, inp.gate, inp.channel
        n_all = len(x)
        k0 = inp.settle_samples + int(math.ceil(from_s * fs - 1e-9))
        if not inp.settle_samples <= k0 <= n_all - h:
            raise ConfigError(f"from_s = {from_s!r}: must leave {horizon_s!r} s of the record")

        def run(inst, a, b):
            g = None if gate is None else gate[:, a:b]
            return inst.run({out: x[a:b]}, gate=g).data[signal]

        e_all = np.empty(n_all)
        e_all[:k0] = run(nl, 0, k0) if k0 else np.zeros(0)
        times, cont_hi, cont_lo = [], [], []
        for k in range(k0, n_all - h + 1):
            for inst, store in ((hi, cont_hi), (lo, cont_lo)):
                _copy_state(nl, inst)
                store.append(run(inst, k, k + h))
            times.append(inp.time_s[k])
            e_all[k] = run(nl, k, k + 1)[0]
        e_all[n_all - h + 1:] = run(nl, n_all - h + 1, n_all)
        e = e_all[inp.settle_samples:]
        k_rec = np.arange(k0, n_all - h + 1) - inp.settle_samples
        segs = np.stack([e[k:k + h] for k in k_rec])
        return likeness(np.array(times), segs, np.array(cont_hi), np.array(cont_lo), h), e
    finally:
        for inst in insts:
            inst.close()


def _label(alpha: float, delta: float) -> str:
    if alpha == 0:
        return "α = 0 (low-gain limit)"
    if delta == 0:
        return f"α = {alpha:g}, δ = 0 (high-gain limit)"
    return f"α = {alpha:g}, δ = {delta * 1e9:g} nm (nonlinear)"


def black_dot_study(configs: Mapping[str, Any], records: Mapping[str, Any], *,
                    model: str = "discrete") -> BlackDotStudy:
    """Fig. 16 from three black-dot simulations.

    Parameters
    ----------
    configs : mapping
        ``"low"``, ``"high"``, ``"nonlinear"`` -> SimulationConfig: the same black-dot
        scenario on the ``sim:cd-drive`` with alpha = 0; alpha with delta = 0; alpha with
        delta > 0.
    records : mapping
        The same keys -> TimeSeries (their simulations, with the channel ``e``).
    model : {"discrete", "continuous"}
        Model of the closed-loop poles (default: the simulator's exact discrete blocks).

    Returns
    -------
    BlackDotStudy
    """
    from sinelab.instruments import open_instrument

    missing = [r for r in ROLES if r not in configs or r not in records]
    if missing:
        raise ConfigError(f"configs: needs {', '.join(ROLES)}; missing {', '.join(missing)}")
    scen = {r: configs[r].scenario for r in ROLES}
    if any(s.kind != "black-dot" for s in scen.values()):
        raise ConfigError("configs: every scenario must be a black dot (kind = 'black-dot')")
    if len({repr(s.as_dict()) for s in scen.values()}) != 1:
        raise ConfigError("configs: the three simulations must share one black-dot scenario")
    sc = scen["nonlinear"]
    inst = {r: configs[r].instrument for r in ROLES}
    alpha = {r: float(inst[r].get("alpha", 0.0)) for r in ROLES}
    delta = {r: float(inst[r].get("delta", 0.0)) for r in ROLES}
    if not (alpha["low"] == 0 and alpha["high"] > 0 and delta["high"] == 0
            and alpha["nonlinear"] == alpha["high"] and delta["nonlinear"] > 0):
        raise ConfigError(f"configs: need alpha = 0 (low), alpha > 0 with delta = 0 (high) and "
                          f"the same alpha with delta > 0 (nonlinear); got alpha = {alpha}, "
                          f"delta = {delta}")
    resp = {}
    for r in ROLES:
        ts = records[r]
        t, e = np.asarray(ts.time_s), np.asarray(ts.channel("e"))
        kw: dict[str, Any] = {}
        if r != "nonlinear":
            with open_instrument(dict(inst[r])) as dev:
                poles = closed_loop_poles(dev, alpha[r] if r == "high" else 0.0, model=model)
            fit = fit_free_response(t, e, start_s=sc.end_s + FIT_SKIP_SAMPLES / ts.sample_rate_hz,
                                    length_s=FIT_LENGTH_S)
            kw = dict(poles=poles, model_pole=poles.dominant(), fit=fit, mode=fit.dominant())
        resp[r] = Response(name=ts.name, label=_label(alpha[r], delta[r]), alpha=alpha[r],
                           delta=delta[r], time_s=t, e=e, dot_start_s=sc.start_s,
                           dot_end_s=sc.end_s, **kw)
    lk, e_nl = branch_likeness(configs["nonlinear"], inst["high"], inst["low"],
                               from_s=sc.end_s)
    stored = resp["nonlinear"].e
    scale = float(np.max(np.abs(stored))) or 1.0
    if e_nl.shape != stored.shape or np.max(np.abs(e_nl - stored)) > 1e-9 * scale:
        raise SinelabError(f"record {records['nonlinear'].name!r}: the re-run of its config "
                           "does not reproduce the stored record")
    t_tr = lk.transition_s()
    level = (float(abs(np.interp(t_tr, resp["nonlinear"].time_s, stored)))
             if math.isfinite(t_tr) else math.nan)
    first = lk.time_s < sc.end_s + lk.horizon_s - 1e-12
    start = float(np.nanmean(lk.value[first])) if first.any() else math.nan
    return BlackDotStudy(low=resp["low"], high=resp["high"], nonlinear=resp["nonlinear"],
                         likeness=lk, transition_s=t_tr, transition_level_m=level,
                         start_likeness=start,
                         settings={"model": model, "fit_skip_samples": FIT_SKIP_SAMPLES,
                                   "fit_length_s": FIT_LENGTH_S, "horizon_s": lk.horizon_s})
