"""Lur'e loops: linear blocks, one static nonlinearity, named signals, injection points.

A loop is a signal-flow graph of named scalar signals:

* **inputs**: external signals the instrument can drive (injection points, ``"i"``);
* **blocks**: continuous transfer functions from one signal to another, discretised by
  ``zoh`` (exact for a block driven through a DAC: the plant) or ``tustin`` (as a
  controller runs on a microcontroller), with an optional delay;
* **junctions**: ``out = sum(coef * signal)``;
* **one nonlinearity** (:mod:`sinelab.instruments.models`) from one signal to another;
* per-signal extras: additive white **noise** (seeded), a **limit** (clipping, flagged),
  and **alarms** (a flag raised when ``|signal|`` exceeds a threshold).

Every sample the signals are evaluated in an order where each signal's inputs are known;
blocks whose output is delayed by at least one sample break the loop (a loop without one
is an algebraic loop and is refused). :meth:`Loop.compile` turns the description into the
flat arrays of :func:`sinelab.instruments.simulator.loop_run`; :class:`LoopInstrument`
streams it (``kind = "sim:loop"``, configured in TOML, see :func:`loop_from_config`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section, check_name

from sinelab.instruments.base import Channel, InstrumentBase, Record
from sinelab.instruments.models import (DiscreteTF, Nonlinearity, TransferFunction, discretise_tustin,
                     discretise_zoh, nonlinearity_from_config)


@dataclass(frozen=True)
class Block:
    """A linear block ``output = tf(input)``, discretised by ``method``."""

    name: str
    input: str
    output: str
    tf: TransferFunction
    method: str = "tustin"
    prewarp_hz: float | None = None

    def __post_init__(self) -> None:
        if self.method not in ("zoh", "tustin"):
            raise ConfigError(f"block {self.name!r} discretisation = {self.method!r}: must be "
                              "'zoh' or 'tustin'")

    def discretise(self, sample_rate_hz: float) -> DiscreteTF:
        if self.method == "zoh":
            return discretise_zoh(self.tf, sample_rate_hz)
        return discretise_tustin(self.tf, sample_rate_hz, self.prewarp_hz)


@dataclass(frozen=True)
class Junction:
    """``output = sum(coef * signal for signal, coef in terms)``."""

    output: str
    terms: tuple[tuple[str, float], ...]


@dataclass(frozen=True)
class NonlinearElement:
    input: str
    output: str
    nonlinearity: Nonlinearity


@dataclass(frozen=True)
class Alarm:
    """Flag ``flag`` is raised for a block in which ``|signal| > threshold``."""

    flag: str
    signal: str
    threshold: float


@dataclass(frozen=True)
class Limit:
    """``signal`` is clipped to ``±limit``; clipping raises ``flag``."""

    signal: str
    limit: float
    flag: str = "saturated"


@dataclass(frozen=True, eq=False)
class Loop:
    """A Lur'e loop description (see the module docstring).

    Parameters
    ----------
    inputs : tuple of str
        External signals (injection points); the instrument's outputs.
    units : dict of str to str
        Unit of each signal (missing: ``""``).
    record : tuple of (channel name, signal) pairs
        What the instrument records; channel names may alias signals (``phi_in``).
    noise : dict of str to float
        White Gaussian noise RMS added to a signal when it is formed (not on inputs).
    """

    name: str
    inputs: tuple[str, ...]
    blocks: tuple[Block, ...]
    junctions: tuple[Junction, ...] = ()
    nonlinearity: NonlinearElement | None = None
    noise: Mapping[str, float] = field(default_factory=dict)
    limits: tuple[Limit, ...] = ()
    alarms: tuple[Alarm, ...] = ()
    units: Mapping[str, str] = field(default_factory=dict)
    record: tuple[tuple[str, str], ...] = ()
    gates: tuple[str, ...] = ()

    def producers(self) -> dict[str, object]:
        prod: dict[str, object] = {}

        def add(sig, what):
            if sig in prod:
                raise ConfigError(f"loop {self.name!r}: signal {sig!r} is produced twice")
            prod[sig] = what

        for sig in self.inputs:
            add(sig, "input")
        for b in self.blocks:
            add(b.output, b)
        for j in self.junctions:
            add(j.output, j)
        if self.nonlinearity is not None:
            add(self.nonlinearity.output, self.nonlinearity)
        return prod

    @property
    def signals(self) -> tuple[str, ...]:
        return tuple(self.producers())

    def compile(self, sample_rate_hz: float) -> "Program":
        return Program(self, sample_rate_hz)


class Program:
    """A loop compiled to the flat arrays of the simulation kernel, with its state.

    The discretised blocks are kept in :attr:`discrete` (name -> DiscreteTF), the exact
    discrete-time model of what is simulated (for predictions).
    """

    def __init__(self, loop: Loop, sample_rate_hz: float, generated: bool = True):
        #: run the loop-specific generated kernel (fast) rather than the generic one
        self.generated = bool(generated)
        self.loop = loop
        self.sample_rate_hz = float(sample_rate_hz)
        prod = loop.producers()
        names = list(prod)
        index = {s: i for i, s in enumerate(names)}
        self.index = index

        def need(sig, who):
            if sig not in index:
                raise ConfigError(f"loop {loop.name!r}: {who} uses signal {sig!r}, which nothing "
                                  f"produces; signals: {', '.join(names)}")
            return index[sig]

        self.discrete = {b.name: b.discretise(self.sample_rate_hz) for b in loop.blocks}
        # evaluation order: a node waits for the signals it needs in the same sample
        deps: dict[str, list[str]] = {}
        for b in loop.blocks:
            need(b.input, f"block {b.name!r}")
            deps[b.output] = [] if self.discrete[b.name].delay_samples >= 1 else [b.input]
        for j in loop.junctions:
            for sig, _ in j.terms:
                need(sig, f"junction {j.output!r}")
            deps[j.output] = [sig for sig, _ in j.terms]
        if loop.nonlinearity is not None:
            need(loop.nonlinearity.input, "the nonlinearity")
            deps[loop.nonlinearity.output] = [loop.nonlinearity.input]
        order: list[str] = []
        state: dict[str, int] = {}

        def visit(sig, path):
            if sig in loop.inputs or state.get(sig) == 2:
                return
            if state.get(sig) == 1:
                cycle = path[path.index(sig):] + [sig]
                raise ConfigError(
                    f"loop {loop.name!r}: algebraic loop {' -> '.join(cycle)}; some block on "
                    "it must delay by at least one sample (a zoh block, or delay_s)")
            state[sig] = 1
            for d in deps[sig]:
                visit(d, path + [sig])
            state[sig] = 2
            order.append(sig)

        for sig in deps:
            visit(sig, [])
        self.order = order

        blocks = list(loop.blocks)
        bidx = {b.output: i for i, b in enumerate(blocks)}
        jidx = {j.output: i for i, j in enumerate(loop.junctions)}
        ops = []
        for sig in order:
            if sig in bidx:
                d = self.discrete[blocks[bidx[sig]].name]
                ops.append([0 if d.delay_samples >= 1 else 1, bidx[sig], index[sig]])
            elif sig in jidx:
                ops.append([2, jidx[sig], index[sig]])
            else:
                ops.append([3, 0, index[sig]])

        sos, sec0, nsec, dl, d0 = [], [], [], [], []
        for b in blocks:
            d = self.discrete[b.name]
            sec0.append(len(sos))
            nsec.append(d.sos.shape[0])
            sos.extend(np.delete(d.sos, 3, axis=1))
            d0.append(sum(dl))
            dl.append(d.delay_samples)
        self.sos = np.array(sos, dtype=float).reshape(-1, 5)
        self.blk_sec0 = np.array(sec0, dtype=np.int64)
        self.blk_nsec = np.array(nsec, dtype=np.int64)
        self.blk_in = np.array([index[b.input] for b in blocks], dtype=np.int64)
        self.blk_out = np.array([index[b.output] for b in blocks], dtype=np.int64)
        self.blk_delay = np.array(dl, dtype=np.int64)
        self.blk_d0 = np.array(d0, dtype=np.int64)
        self.upd_blocks = np.array([i for i, b in enumerate(blocks) if dl[i] >= 1], dtype=np.int64)

        t0, nt, ts, tc = [], [], [], []
        for j in loop.junctions:
            t0.append(len(ts))
            nt.append(len(j.terms))
            for sig, coef in j.terms:
                ts.append(index[sig])
                tc.append(float(coef))
        self.term0 = np.array(t0, dtype=np.int64)
        self.nterm = np.array(nt, dtype=np.int64)
        self.term_sig = np.array(ts, dtype=np.int64)
        self.term_coef = np.array(tc, dtype=float)
        self.junc_out = np.array([index[j.output] for j in loop.junctions], dtype=np.int64)

        nle = loop.nonlinearity
        if nle is not None:
            code, par = nle.nonlinearity.kernel()
            self.nl_code, self.nl_par = int(code), np.asarray(par, dtype=float)
            self.nl_in, self.nl_out = index[nle.input], index[nle.output]
        else:
            self.nl_code, self.nl_par, self.nl_in, self.nl_out = 0, np.zeros(4), 0, 0

        n_sig = len(names)
        self.noise_signals = [sig for sig, rms in loop.noise.items() if rms > 0]
        self.noise_rms = np.array([loop.noise[s] for s in self.noise_signals], dtype=float)
        self.post_noise = np.full(n_sig, -1, dtype=np.int64)
        for i, sig in enumerate(self.noise_signals):
            need(sig, "noise")
            if sig in loop.inputs:
                raise ConfigError(f"loop {loop.name!r}: noise on input {sig!r}; put it on a "
                                  "produced signal")
            self.post_noise[index[sig]] = i
        self.post_gate = np.full(n_sig, -1, dtype=np.int64)
        for i, sig in enumerate(loop.gates):
            self.post_gate[need(sig, "gate")] = i
        self.post_limit = np.full(n_sig, np.inf)
        self.limit_flags: dict[str, list[int]] = {}
        for lim in loop.limits:
            i = need(lim.signal, "limit")
            self.post_limit[i] = lim.limit
            self.limit_flags.setdefault(lim.flag, []).append(i)
        self.alarm_sig = np.array([need(a.signal, f"alarm {a.flag!r}") for a in loop.alarms],
                                  dtype=np.int64)
        self.alarm_thr = np.array([a.threshold for a in loop.alarms], dtype=float)
        self.alarm_flags = [a.flag for a in loop.alarms]
        # op rows: kind, index, output, noise row, gate row, limited (see loop_run)
        self.ops = np.array([op + [self.post_noise[op[2]], self.post_gate[op[2]],
                                   int(np.isfinite(self.post_limit[op[2]]))] for op in ops],
                            dtype=np.int64).reshape(-1, 6)
        # the same without gates, for runs without gate masks (no mask array needed)
        self.ops_ungated = self.ops.copy()
        self.ops_ungated[:, 4] = -1
        self.in_sig = np.array([index[s] for s in loop.inputs], dtype=np.int64)
        record = loop.record or tuple((s, s) for s in names)
        self.record = tuple(record)
        self.rec_sig = np.array([need(sig, f"record {ch!r}") for ch, sig in record],
                                dtype=np.int64)
        self.flag_names = tuple(dict.fromkeys(list(self.limit_flags) + self.alarm_flags))
        self.reset()

    def reset(self) -> None:
        """Zero state: all signals, section states, delay lines and counters."""
        self.s = np.zeros(len(self.index))
        self.zst = np.zeros((self.sos.shape[0], 2))
        self.dbuf = np.zeros(int(self.blk_delay.sum()))
        self.dptr = np.zeros(len(self.blk_delay), dtype=np.int64)
        self.nl_state = np.ones(1)
        self.limit_count = np.zeros(len(self.index), dtype=np.int64)
        self.alarm_count = np.zeros(len(self.alarm_sig), dtype=np.int64)

    def run(self, excitation: np.ndarray, noise: np.ndarray, gate: np.ndarray | None = None):
        """Simulate ``excitation.shape[1]`` samples.

        Parameters
        ----------
        excitation : ndarray, shape (n_inputs, N)
        noise : ndarray, shape (n_noise, N)
            Unit-free samples already scaled to each noisy signal's RMS.
        gate : ndarray, shape (n_gates, N), optional
            Multiplicative masks of the gated signals (1 = pass).

        Returns
        -------
        rec : ndarray, shape (n_record, N)
        limit_hits, alarm_hits : dict of flag -> samples in this block
        """
        n = excitation.shape[1]
        if self.generated:
            from sinelab.instruments.codegen import run_generated

            if gate is not None and gate.shape != (len(self.loop.gates), n):
                raise ValueError(f"gate must have shape {(len(self.loop.gates), n)}")
            rec = np.empty((len(self.rec_sig), n))
            lim0 = self.limit_count.copy()
            al0 = self.alarm_count.copy()
            try:
                run_generated(self, excitation, noise, gate, rec)
                return rec, self._hits(lim0, al0)
            except OSError:
                # no writable kernel cache: the generic kernel computes the same samples
                self.generated = False
        from sinelab.instruments.simulator import loop_run

        ops = self.ops
        if gate is None:
            ops, gate = self.ops_ungated, np.empty((0, 0))
        elif gate.shape != (len(self.loop.gates), n):
            raise ValueError(f"gate must have shape {(len(self.loop.gates), n)}")
        rec = np.empty((len(self.rec_sig), n))
        lim0 = self.limit_count.copy()
        al0 = self.alarm_count.copy()
        loop_run(n, ops, self.s, self.sos, self.zst, self.blk_sec0, self.blk_nsec,
                 self.blk_in, self.blk_delay, self.dbuf, self.blk_d0, self.dptr,
                 self.term0, self.nterm, self.term_sig, self.term_coef,
                 self.nl_code, self.nl_par, self.nl_in, self.nl_state,
                 self.post_limit, self.limit_count,
                 self.in_sig, excitation, noise, gate,
                 self.alarm_sig, self.alarm_thr, self.alarm_count,
                 self.upd_blocks, self.rec_sig, rec)
        return rec, self._hits(lim0, al0)

    def _hits(self, lim0, al0) -> dict[str, int]:
        hits = {}
        for flag, sigs in self.limit_flags.items():
            hits[flag] = int(sum(self.limit_count[i] - lim0[i] for i in sigs))
        for flag, a in zip(self.alarm_flags, range(len(self.alarm_flags))):
            hits[flag] = hits.get(flag, 0) + int(self.alarm_count[a] - al0[a])
        return hits


class LoopInstrument(InstrumentBase):
    """Streaming simulation of a :class:`Loop` at ``sample_rate_hz``.

    Flags per block: each limit's flag when the limit clipped, each alarm's flag when it
    fired. The recorded channels are ``loop.record``.
    """

    kind = "sim:loop"

    def __init__(self, loop: Loop, sample_rate_hz: float, *, seed: int = 0,
                 full_scale: Mapping[str, float] | None = None,
                 description: Mapping[str, Any] | None = None):
        self.loop = loop
        self.sample_rate_hz = float(sample_rate_hz)
        self.seed = int(seed)
        self.program = loop.compile(self.sample_rate_hz)
        fs_map = dict(full_scale or {})
        self.outputs = tuple(Channel(s, loop.units.get(s, ""), "injection point",
                                     fs_map.get(s, math.inf)) for s in loop.inputs)
        self.channels = tuple(Channel(ch, loop.units.get(sig, ""), f"signal {sig}")
                              for ch, sig in self.program.record)
        self.flag_names = self.program.flag_names
        self._description = dict(description or {})
        self.reset()

    @property
    def linear(self) -> bool:
        """Whether the loop is LTI (no nonlinearity, or one that is a plain gain): its noise
        under the excitation is then its noise floor's (limits count as linear: where they
        clip, the point is flagged)."""
        nle = self.loop.nonlinearity
        return nle is None or nle.nonlinearity.linear

    def reset(self) -> None:
        self.program.reset()
        self._rng = np.random.default_rng(self.seed)
        self._noise_buf = np.empty((len(self.program.noise_signals), 0))
        self.samples = 0

    def run(self, excitation: Mapping[str, np.ndarray], gate: np.ndarray | None = None) -> Record:
        n = self._check_block(excitation)
        inputs = self.loop.inputs
        if len(inputs) == 1 and inputs[0] in excitation:
            exc = np.ascontiguousarray(excitation[inputs[0]], dtype=float).reshape(1, n)
        else:
            exc = np.zeros((len(inputs), n))
            for j, sig in enumerate(inputs):
                if sig in excitation:
                    exc[j] = excitation[sig]
        prog = self.program
        k = len(prog.noise_signals)
        if k:
            # one reused buffer: fresh pages for every block cost as much as the draws
            if self._noise_buf.shape[1] < n:
                self._noise_buf = np.empty((k, max(n, 2 * self._noise_buf.shape[1])))
            noise = self._noise_buf[:, :n]
            self._rng.standard_normal(out=noise)
            noise *= prog.noise_rms[:, None]
        else:
            noise = np.zeros((0, n))
        rec, hits = prog.run(exc, noise, gate)
        self.samples += n
        data = {ch: rec[i] for i, (ch, _) in enumerate(prog.record)}
        return Record(data, {k: v > 0 for k, v in hits.items()}, matrix=rec)

    def describe(self) -> dict[str, Any]:
        loop = self.loop
        out = {
            "kind": self.kind,
            "sample_rate_hz": self.sample_rate_hz,
            "seed": self.seed,
            "inputs": list(loop.inputs),
            "blocks": [{"name": b.name, "input": b.input, "output": b.output,
                        "numerator": list(b.tf.numerator), "denominator": list(b.tf.denominator),
                        "delay_s": b.tf.delay_s, "discretisation": b.method,
                        "prewarp_hz": b.prewarp_hz} for b in loop.blocks],
            "junctions": [{"output": j.output, "terms": dict(j.terms)} for j in loop.junctions],
            "nonlinearity": (None if loop.nonlinearity is None else
                             {"input": loop.nonlinearity.input,
                              "output": loop.nonlinearity.output,
                              **loop.nonlinearity.nonlinearity.describe()}),
            "noise": dict(loop.noise),
            "limits": [vars(x) for x in loop.limits],
            "alarms": [vars(x) for x in loop.alarms],
            "channels": [c.as_dict() for c in self.channels],
            "evaluation_order": self.program.order,
        }
        out.update(self._description)
        return out


def loop_from_config(config: Mapping[str, Any]) -> LoopInstrument:
    """``kind = "sim:loop"``: a user's loop in TOML.

    ::

        [instrument]
        kind = "sim:loop"
        sample_rate_hz = 90000.0
        inputs = ["i"]
        record = ["i", "e", "o", "u", "y"]      # default: every signal; or a table
                                                # channel = "signal" to alias signals
        gates = ["e"]                           # signals a scenario may mask (black dot)
        seed = 0
        [instrument.units]
        i = "N"
        [[instrument.blocks]]
        name = "P"
        input = "u"
        output = "y"
        numerator = [1.0]
        denominator = [7e-4, 0.04, 56.0]
        delay_s = 1.6667e-5
        discretisation = "zoh"                  # or "tustin" (default), prewarp_hz
        [[instrument.junctions]]
        output = "e"
        terms = { y = -1.0 }
        [instrument.nonlinearity]
        kind = "deadzone"                       # or "saturation", "relay"
        input = "e"
        output = "w"
        alpha = 10.0
        delta = 2e-8
        [instrument.noise]                      # RMS added where the signal is formed
        e = 1e-9
        [instrument.limits]
        o = 0.09                                # clip at ±0.09, flag "saturated"
        [instrument.alarms]
        track_loss = { signal = "e", threshold = 4e-7 }
    """
    sec = Section(config, "instrument")
    sec.string("kind")
    fs = sec.number("sample_rate_hz", unit="Hz", gt=0)
    inputs = sec.raw("inputs")
    if not (isinstance(inputs, list) and inputs and all(isinstance(s, str) for s in inputs)):
        raise ConfigError(f"instrument.inputs = {inputs!r}: must be a list of signal names")
    seed = sec.number("seed", 0, integer=True, ge=0)
    units = sec.raw("units", {})
    if not isinstance(units, Mapping) or not all(isinstance(v, str) for v in units.values()):
        raise ConfigError(f"instrument.units = {units!r}: must be a table of signal = \"unit\"")
    blocks = []
    raw_blocks = sec.raw("blocks")
    if not isinstance(raw_blocks, list) or not raw_blocks:
        raise ConfigError("instrument.blocks: must be a list of [[instrument.blocks]] tables")
    for i, tb in enumerate(raw_blocks):
        b = Section(tb, f"instrument.blocks[{i}]")
        name = b.string("name")
        tf = TransferFunction(tuple(b.numbers("numerator")), tuple(b.numbers("denominator")),
                              float(b.number("delay_s", 0.0, unit="s", ge=0)))
        method = b.string("discretisation", "tustin", choices=("tustin", "zoh"))
        prewarp = b.number("prewarp_hz", None, unit="Hz", gt=0) if b.has("prewarp_hz") else None
        b.raw("prewarp_hz", None)
        blocks.append(Block(name, b.string("input"), b.string("output"), tf, method, prewarp))
        b.finish()
    junctions = []
    for i, tj in enumerate(sec.raw("junctions", [])):
        j = Section(tj, f"instrument.junctions[{i}]")
        terms = j.raw("terms")
        if not isinstance(terms, Mapping) or not terms:
            raise ConfigError(f"instrument.junctions[{i}].terms = {terms!r}: must be a table "
                              "signal = coefficient")
        tt = Section(terms, f"instrument.junctions[{i}].terms")
        pairs = tuple((str(k), float(tt.number(k))) for k in terms)
        junctions.append(Junction(j.string("output"), pairs))
        j.finish()
    nle = None
    if sec.has("nonlinearity"):
        tn = sec.raw("nonlinearity")
        nl = nonlinearity_from_config(tn)
        nle = NonlinearElement(str(tn["input"]), str(tn["output"]), nl)
    noise_t = Section(sec.raw("noise", {}), "instrument.noise")
    noise = {k: float(noise_t.number(k, ge=0)) for k in list(noise_t.table)}
    noise_t.finish()
    limits = []
    for sig, v in dict(sec.raw("limits", {})).items():
        if isinstance(v, Mapping):
            lv = Section(v, f"instrument.limits.{sig}")
            limit = float(lv.number("limit", gt=0))
            flag = check_name(lv.string("flag", "saturated"), f"instrument.limits.{sig}.flag")
            limits.append(Limit(sig, limit, flag))
            lv.finish()
        else:
            ls = Section({sig: v}, "instrument.limits")
            limits.append(Limit(sig, float(ls.number(sig, gt=0))))
    alarms = []
    for flag, v in dict(sec.raw("alarms", {})).items():
        check_name(flag, f"instrument.alarms.{flag}")
        av = Section(v, f"instrument.alarms.{flag}")
        alarms.append(Alarm(flag, av.string("signal"), float(av.number("threshold", gt=0))))
        av.finish()
    record_raw = sec.raw("record", None)
    record: tuple[tuple[str, str], ...] = ()
    if isinstance(record_raw, list) and all(isinstance(s, str) for s in record_raw):
        record = tuple((s, s) for s in record_raw)
    elif isinstance(record_raw, Mapping) and all(isinstance(v, str) for v in record_raw.values()):
        record = tuple((str(k), v) for k, v in record_raw.items())
    elif record_raw is not None:
        raise ConfigError(f"instrument.record = {record_raw!r}: must be a list of signal names "
                          "or a table channel = \"signal\"")
    gates = sec.raw("gates", [])
    if not (isinstance(gates, list) and all(isinstance(g, str) for g in gates)):
        raise ConfigError(f"instrument.gates = {gates!r}: must be a list of signal names")
    full_scale = sec.raw("full_scale", {})
    sec.finish()
    loop = Loop(name=LoopInstrument.kind, inputs=tuple(inputs), blocks=tuple(blocks),
                junctions=tuple(junctions), nonlinearity=nle, noise=noise, limits=tuple(limits),
                alarms=tuple(alarms), units=dict(units), record=record, gates=tuple(gates))
    return LoopInstrument(loop, fs, seed=seed, full_scale=full_scale)


def loop_config(loop: Loop, sample_rate_hz: float, seed: int = 0) -> dict[str, Any]:
    """The ``[instrument]`` table of ``kind = "sim:loop"`` that describes ``loop``
    (the inverse of :func:`loop_from_config`; numbers are written exactly)."""
    nle = loop.nonlinearity
    table: dict[str, Any] = {
        "kind": LoopInstrument.kind,
        "sample_rate_hz": float(sample_rate_hz),
        "inputs": list(loop.inputs),
        "seed": int(seed),
        "units": dict(loop.units),
        "blocks": [],
        "junctions": [{"output": j.output, "terms": {s: float(c) for s, c in j.terms}}
                     for j in loop.junctions],
    }
    for b in loop.blocks:
        tb = {"name": b.name, "input": b.input, "output": b.output,
              "numerator": [float(v) for v in b.tf.numerator],
              "denominator": [float(v) for v in b.tf.denominator],
              "delay_s": float(b.tf.delay_s), "discretisation": b.method}
        if b.prewarp_hz is not None:
            tb["prewarp_hz"] = float(b.prewarp_hz)
        table["blocks"].append(tb)
    if nle is not None:
        d = nle.nonlinearity.describe()
        table["nonlinearity"] = {"input": nle.input, "output": nle.output,
                                 **{k: (float(v) if isinstance(v, (int, float)) else v)
                                    for k, v in d.items()}}
    if any(v > 0 for v in loop.noise.values()):
        table["noise"] = {k: float(v) for k, v in loop.noise.items()}
    if loop.limits:
        table["limits"] = {x.signal: {"limit": float(x.limit), "flag": x.flag} for x in loop.limits}
    if loop.alarms:
        table["alarms"] = {a.flag: {"signal": a.signal, "threshold": float(a.threshold)}
                           for a in loop.alarms}
    if loop.record:
        table["record"] = {ch: sig for ch, sig in loop.record}
    if loop.gates:
        table["gates"] = list(loop.gates)
    return table
