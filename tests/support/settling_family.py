"""A torture family for the per-point verdicts: random modal systems, swept adaptively.

Random systems (:func:`random_system`): 2 to 6 lightly damped modes (damping 0.002 to
0.05, log-uniform) spread over three decades, gains of both signs (zeros between modes),
now and then a mode beside another of opposite sign (a zero near a mode), a velocity term
(a residue with a phase), and slow real poles below the sweep. They are simulated as
``sim:lti`` in modal form (exact ZOH of the block-diagonal state space), so the truth of
every point is the discrete model's own response, ``ModalSystem.discretise().freqresp``.

What a run gives (:func:`sweep`): per point the response, its uncertainty, the verdict
and the flags; and, from the simulator's twin (a deep copy of the instrument taken when
each point starts, see :class:`TwinEngine`), two references that need no model:

* :func:`replay`: the same point with the same settling, noise-free: the difference from
  the noisy measurement is exactly the noise's part (``sim:lti`` adds its noise to ``y``
  only), for coverage;
* :func:`oracle`: the shortest settling after which the point stays within the tolerance,
  for the measurement-time ratio.

Used by ``tests/sweep/test_verdicts.py`` and ``bench/bench_settling.py``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from sinelab.data.frf import ResponseSpec
from sinelab.instruments.lti import LTIInstrument
from sinelab.instruments.models import ModalSystem, Mode
from sinelab.sweep.demod import Demodulator
from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
from sinelab.sweep.scheduler import Engine
from sinks import ListSink

FS = 20_000.0
#: modes between these frequencies: three decades
F_MODES = (8.0, 8000.0)
#: the sweep
F_SWEEP = (5.0, 7000.0)
RESPONSES = (ResponseSpec("H", "y/x"),)


def random_system(rng: np.random.Generator) -> ModalSystem:
    """One random modal system (see the module docstring): 2 to 6 modes in all."""
    n = int(rng.integers(2, 7))
    lo, hi = np.log(F_MODES[0]), np.log(F_MODES[1])
    f = np.sort(np.exp(rng.uniform(lo, hi, n)))
    modes = []
    for fi in f:
        zeta = float(np.exp(rng.uniform(np.log(0.002), np.log(0.05))))
        gain = float(rng.choice([-1.0, 1.0]) * np.exp(rng.uniform(np.log(0.05), 0.0)))
        vel = float(0.3 * gain * rng.standard_normal()) if rng.random() < 0.3 else 0.0
        modes.append(Mode(float(fi), zeta, gain, vel))
    if rng.random() < 0.5 and n < 6:
        # a zero near a mode: a neighbour within 2..8 % of opposite sign
        m = modes[int(rng.integers(len(modes)))]
        ratio = 1.0 + rng.choice([-1, 1]) * rng.uniform(0.02, 0.08)
        modes.append(Mode(m.frequency_hz * ratio, m.damping, -m.gain * rng.uniform(0.3, 1.0)))
    lags = []
    for _ in range(int(rng.integers(0, 3))):
        # slow real poles: corners at 0.1 .. 2 Hz, below the sweep
        lags.append((float(np.exp(rng.uniform(np.log(0.1), np.log(2.0)))),
                     float(rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.5))))
    return ModalSystem(tuple(modes), tuple(lags))


def family(n: int, seed: int) -> list[ModalSystem]:
    rng = np.random.default_rng(seed)
    return [random_system(rng) for _ in range(n)]


class TwinEngine(Engine):
    """An engine that keeps, for every point, a copy of the instrument and the excitation
    phase as they were when the point started (the simulator's twin)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.starts: list[tuple[LTIInstrument, float]] = []

    def measure_point(self, plan, p):
        self.starts.append((copy.deepcopy(self.instrument), self.theta))
        return super().measure_point(plan, p)


@dataclass
class Run:
    system: ModalSystem
    plan: object
    noise_rms: float
    frequency_hz: np.ndarray
    h: np.ndarray
    u: np.ndarray
    truth: np.ndarray
    settled: np.ndarray
    transient: np.ndarray
    flagged: np.ndarray
    settle_blocks: np.ndarray
    signal_s: float
    starts: list = field(repr=False, default_factory=list)
    points: list = field(repr=False, default_factory=list)

    @property
    def error(self) -> np.ndarray:
        """|H - H_true| / |H_true|."""
        return np.abs(self.h - self.truth) / np.abs(self.truth)

    def false_claims(self, tolerance: float) -> np.ndarray:
        """Settled points whose error exceeds 3 x tolerance + 3.5 u (relative)."""
        allowed = 3.0 * tolerance + (3.5 * self.u / np.abs(self.truth) if self.noise_rms
                                     else 0.0)
        return self.settled & (self.error > allowed)


def plans_for(name="family", *, points=60, tolerance=1e-4, max_s=20.0, mode="adaptive",
              periods=5.0, integration=Integration(periods=10, harmonics=4)):
    return make_plans(name=name, sample_rate_hz=FS, excitation_channel="x",
                      frequency_hz=frequency_grid(start_hz=F_SWEEP[0], stop_hz=F_SWEEP[1],
                                                  points=points),
                      amplitude=1.0, settling=Settling(mode=mode, periods=periods,
                                                      tolerance=tolerance, max_s=max_s),
                      integration=integration)


def noise_for(system: ModalSystem, level: float, frequency_hz) -> float:
    """Output noise RMS of ``level`` times the median response magnitude (amplitude 1)."""
    return float(level * np.median(np.abs(system.discretise(FS).freqresp(frequency_hz))))


def sweep(system: ModalSystem, *, noise_level: float = 0.0, seed: int = 0, plans=None,
          engine_kw=None) -> Run:
    plans = plans or plans_for()
    plan = plans[0]
    noise = noise_for(system, noise_level, plan.frequency_hz) if noise_level else 0.0
    inst = LTIInstrument(system, FS, noise_rms=noise, seed=seed)
    eng = TwinEngine(inst, RESPONSES, **(engine_kw or {}))
    sink = ListSink()
    stats = eng.run(plans, sink)
    pts = sink.only()
    f = np.array([p.frequency_hz for p in pts])
    flagged = np.array([any(p.flags.values()) for p in pts])
    return Run(system=system, plan=plan, noise_rms=noise, frequency_hz=f,
               h=np.array([p.response["H"] for p in pts]),
               u=np.array([p.response_uncertainty["H"] for p in pts]),
               truth=inst.model.freqresp(f),
               settled=np.array([p.settled for p in pts]),
               transient=np.array([p.transient for p in pts]), flagged=flagged,
               settle_blocks=np.array([p.settle_blocks for p in pts]),
               signal_s=stats.signal_s, starts=eng.starts, points=pts)


def twin_responses(run: Run, k: int, n_blocks: int, responses=RESPONSES,
                   noise_free=True) -> np.ndarray:
    """Block estimates of every response over ``n_blocks`` blocks of point ``k``, from the
    state the point started in, shape (n_blocks, responses); noise-free by default."""
    inst, theta = run.starts[k]
    twin = copy.deepcopy(inst)
    if noise_free:
        _silence(twin)
    p = run.plan.points[k]
    dem = Demodulator(p.frequency_hz, twin.sample_rate_hz, p.block_samples, 1)
    phases = (theta + dem.step * np.arange(n_blocks)) % (2 * np.pi)
    rec = twin.run({run.plan.excitation_channel: dem.excitation_blocks(p.amplitude, phases)})
    names = [c.name for c in twin.channels]
    data = np.stack([rec.data[c] for c in names]).reshape(len(names), n_blocks,
                                                          p.block_samples)
    z = dem.blocks(data, phases).z[:, :, 0]
    out = np.empty((n_blocks, len(responses)), dtype=complex)
    for j, r in enumerate(responses):
        out[:, j] = r.sign * z[:, names.index(r.numerator)] / z[:, names.index(r.denominator)]
    return out


def _silence(inst) -> None:
    """Turn a simulator's noise off (sim:lti's output noise, a loop's signal noise)."""
    if hasattr(inst, "noise_rms"):
        inst.noise_rms = 0.0
    prog = getattr(inst, "program", None)
    if prog is not None and len(getattr(prog, "noise_rms", ())):
        prog.noise_rms = np.zeros_like(prog.noise_rms)


def replay(run: Run) -> np.ndarray:
    """Every point again with the settling the run used, noise-free: H per point."""
    out = np.empty(len(run.points), dtype=complex)
    for k, pt in enumerate(run.points):
        p = run.plan.points[k]
        z = twin_responses(run, k, pt.settle_blocks + p.integration_blocks)[:, 0]
        out[k] = z[-p.integration_blocks:].mean()
    return out


def first_staying_within(z: np.ndarray, truth: complex, p, tolerance: float) -> int:
    """The fewest settling blocks after which the mean of the next ``integration_blocks``
    block estimates ``z`` stays within ``tolerance`` of ``truth`` (relative) up to the
    longest settling the plan allows; ``settle_blocks_max + 1`` when it never gets there."""
    nb = p.integration_blocks
    c = np.concatenate(([0.0], np.cumsum(z)))
    s = np.arange(p.settle_blocks_min, p.settle_blocks_max + 1)
    means = (c[s + nb] - c[s]) / nb
    bad = np.flatnonzero(np.abs(means - truth) > tolerance * abs(truth))
    return int(s[0] if bad.size == 0 else s[bad[-1]] + 1)


def oracle(run: Run, tolerance: float) -> np.ndarray:
    """Per point, the fewest settling blocks after which the integrated H stays within
    ``tolerance`` (relative) of the truth (noise-free twin; see `first_staying_within`)."""
    out = np.empty(len(run.points), dtype=int)
    for k in range(len(run.points)):
        p = run.plan.points[k]
        z = twin_responses(run, k, p.settle_blocks_max + p.integration_blocks)[:, 0]
        out[k] = first_staying_within(z, run.truth[k], p, tolerance)
    return out


def block_seconds(plan, blocks: np.ndarray) -> float:
    """Excitation time of the given settling blocks plus each point's integration."""
    return float(sum((b + p.integration_blocks) * p.block_samples
                     for b, p in zip(blocks, plan.points)) / plan.sample_rate_hz)


def shipped_truth(cfg, inst_cfg, plan) -> dict:
    """The exact response of every response of a shipped linear sweep at its plan's
    points: the exact discrete response (sim:lti), or the loop's exact discrete model
    (the drive's linear limits, through its prediction: the dead zone is linear there)."""
    from sinelab.identify.df.predict import predict_plan
    from sinelab.instruments import open_instrument
    from sinelab.instruments.models import TransferFunction

    if inst_cfg["kind"] == "sim:lti":
        tf = TransferFunction(tuple(inst_cfg["numerator"]), tuple(inst_cfg["denominator"]),
                              float(inst_cfg.get("delay_s", 0.0)))
        return {"H": tf.discretise(cfg.sample_rate_hz).freqresp(plan.frequency_hz)}
    with open_instrument(inst_cfg) as inst:
        pred, _ = predict_plan(inst, plan, cfg.responses)
    return {r.name: np.array([p.response[r.name] for p in pred]) for r in cfg.responses}


def fixed_plans(periods: float, **kw):
    return plans_for(mode="fixed", periods=periods, **kw)


__all__ = ["FS", "random_system", "family", "sweep", "replay", "oracle", "Run",
           "plans_for", "fixed_plans", "block_seconds", "noise_for", "twin_responses",
           "first_staying_within", "TwinEngine", "shipped_truth"]
