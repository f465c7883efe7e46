"""The engine's support for instruments that stream through buffers (sound cards): a
record that lags the excitation (``record_delay_samples``), and flags that invalidate a
point so it is measured again (``repeat_flags``). The instrument here is the exact
``sim:lti`` behind a delay line, so scipy's ZOH response is the truth."""

from __future__ import annotations

import numpy as np

from sinelab.instruments.base import InstrumentBase, Record
from sinelab.sweep.plan import Integration, Settling, frequency_grid, make_plans
from sinelab.sweep.scheduler import MAX_REPEATS

from test_engine import FS, errors, resonance_instrument, run


class Buffered(InstrumentBase):
    """A simulator whose record lags by ``delay`` samples, like a sound card's; it raises
    ``input_overflow`` on the ``run`` calls numbered in ``faults``."""

    kind = "test:buffered"
    flag_names = ("input_overflow",)
    repeat_flags = ("input_overflow",)

    def __init__(self, inner, delay: int, declare: bool = True, faults=()):
        self.inner = inner
        self.sample_rate_hz = inner.sample_rate_hz
        self.channels, self.outputs = inner.channels, inner.outputs
        self.line = np.zeros((len(self.channels), delay))
        if declare:
            self.record_delay_samples = delay
        self.faults = set(faults)
        self.calls = 0

    def run(self, excitation):
        rec = self.inner.run(excitation)
        data = np.concatenate((self.line, np.stack([rec.data[c.name] for c in self.channels])),
                              axis=1)
        n = data.shape[1] - self.line.shape[1]
        self.line = data[:, n:]
        self.calls += 1
        return Record(data={c.name: data[i, :n] for i, c in enumerate(self.channels)},
                      flags={"input_overflow": self.calls in self.faults})


def plans(points=30, mode="adaptive", periods=5, noise_floor_s=1.0):
    return make_plans(name="res", sample_rate_hz=FS, excitation_channel="x",
                      frequency_hz=frequency_grid(start_hz=10, stop_hz=1000, points=points),
                      amplitude=1.0, settling=Settling(mode=mode, tolerance=3e-5,
                                                      periods=periods,
                                                      noise_floor_s=noise_floor_s),
                      integration=Integration(periods=10, harmonics=2))


def output_response(pts):
    """The recorded output's phasor over the excitation amplitude: the device's response
    only when the record's lag is compensated (a ratio of two recorded channels, y/x,
    would cancel the lag whatever the engine does)."""
    return np.array([p.phasor["y"][0] / p.amplitude for p in pts])


def test_a_declared_record_delay_is_compensated_exactly():
    """Delay of 1234 samples (longer than most blocks): the output's phasor is the
    device's response to 1e-3 dB and 0.01 deg, settled everywhere, in both settling
    modes (the fixed one lengthened by the delay)."""
    from test_engine import zoh_reference

    for mode in ("adaptive", "fixed"):
        inner, num, den = resonance_instrument()
        # fixed: 60 periods, so that a good part of the points settles (5 did before the
        # steady-state check became strict about the resonance's slow decay)
        sink, _ = run(Buffered(inner, 1234), plans(mode=mode,
                                                   periods=5 if mode == "adaptive" else 60))
        pts = sink.points["res"]
        f = np.array([p.frequency_hz for p in pts])
        r = output_response(pts) / zoh_reference(num, den, FS, 3, f)
        settled = np.array([p.settled for p in pts])
        if mode == "adaptive":
            assert settled.all()
        assert settled.sum() >= (30 if mode == "adaptive" else 5), mode
        assert np.abs(20 * np.log10(np.abs(r[settled]))).max() < 1e-3, mode
        assert np.abs(np.degrees(np.angle(r[settled]))).max() < 0.01, mode


def test_an_undeclared_delay_shows_as_its_phase_slope():
    """Without the declaration the same record gives the phase of a 1234-sample delay:
    the compensation is what makes the first test pass."""
    inner, num, den = resonance_instrument()
    sink, _ = run(Buffered(inner, 1234, declare=False), plans(points=8))
    pts = sink.points["res"]
    f = np.array([p.frequency_hz for p in pts])
    from test_engine import zoh_reference

    h = output_response(pts) / zoh_reference(num, den, FS, 3, f)
    # H / truth = exp(-j w D) modulo 2 pi at the points below 300 Hz, whose settling
    # outlasts the delay (above, with blocks of a few samples, the steady-state check can
    # take the previous point's record for a steady one: the lag must be declared)
    expect = np.exp(-2j * np.pi * f * 1234 / FS)
    low = f < 300
    assert low.sum() >= 5
    np.testing.assert_allclose(h[low], expect[low], atol=2e-3)


def test_invalidated_points_are_measured_again_and_counted():
    inner, num, den = resonance_instrument()
    # a fault on every 17th call: some points hit once, some twice in a row (no noise
    # floor, whose calls would take some of the faults: see the next test)
    inst = Buffered(inner, 400, faults={k for k in range(1, 2000) if k % 17 in (0, 1)})
    sink, stats = run(inst, plans(points=12, mode="fixed", noise_floor_s=0.0))
    pts = sink.points["res"]
    repeats = [p.extra["repeats"] for p in pts]
    assert sum(repeats) == stats.repeats >= 2 and max(repeats) <= MAX_REPEATS
    assert not any(p.flags["input_overflow"] for p in pts)   # each ended on a clean record
    f, err_db, err_deg, settled = errors(pts, num, den)
    assert err_db[settled].max() < 1e-3


def test_a_fault_during_the_noise_floor_records_it_again():
    """A stream fault in the noise floor's record (calls 2 and 3 of its chunks): the
    floor is recorded again, counted, and the sweep's points are as without the fault
    (the delay line is the same zeros), bit for bit."""
    clean_inner, _, _ = resonance_instrument()
    clean, _ = run(Buffered(clean_inner, 100), plans(points=3, mode="fixed"))
    inner, _, _ = resonance_instrument()
    inst = Buffered(inner, 100, faults={2, 3})
    sink, stats = run(inst, plans(points=3, mode="fixed"))
    assert stats.floor_repeats == 1 and stats.repeats == 0
    for a, b in zip(sink.points["res"], clean.points["res"]):
        assert a.response["H"] == b.response["H"] and a.noise_floor == b.noise_floor


def test_a_floor_that_stays_faulty_is_not_used():
    inner, _, _ = resonance_instrument()
    from sinelab.sweep.plan import floor_samples
    n_calls = -(-floor_samples(plans(points=2, mode="fixed")) // int(FS // 4))
    # every call of every attempt at the floor faults, none of the points' calls
    inst = Buffered(inner, 100, faults=set(range(1, 4 * n_calls + 1)))
    sink, stats = run(inst, plans(points=2, mode="fixed"))
    assert stats.floor_repeats == 3
    assert all(np.isnan(v) for p in sink.points["res"] for v in p.noise_floor.values())


def test_a_persistent_fault_gives_up_after_max_repeats_and_stays_flagged():
    inner, _, _ = resonance_instrument()
    inst = Buffered(inner, 100, faults=set(range(1, 10_000)))
    sink, stats = run(inst, plans(points=2, mode="fixed", noise_floor_s=0.0))
    pts = sink.points["res"]
    assert [p.extra["repeats"] for p in pts] == [MAX_REPEATS, MAX_REPEATS]
    assert all(p.flags["input_overflow"] for p in pts)
    assert stats.repeats == 2 * MAX_REPEATS
