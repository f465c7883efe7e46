"""Sweep plans: grids, amplitudes, directions, block timing and validation.

Truths: numpy's ``geomspace``/``linspace``, hand-computed log-frequency interpolation and
hand-computed timings of a small plan, and the invariants the plan promises (whole periods
rounded to the nearest sample, enough periods and blocks, settling bounds, Nyquist).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sinelab.data.errors import ConfigError
from sinelab.instruments.base import MAX_FREQUENCY_RATIO
from sinelab.sweep.plan import (
    Integration,
    Ramp,
    Settling,
    amplitude_at,
    frequency_grid,
    make_plans,
)


def plans(freqs, fs=10_000.0, amplitude=1.0, direction="up", **kw):
    return make_plans(name="s", sample_rate_hz=fs, excitation_channel="x",
                      frequency_hz=np.asarray(freqs, float), amplitude=amplitude,
                      direction=direction, **kw)


# -- grids -----------------------------------------------------------------------------------

@pytest.mark.parametrize("start,stop,points", [(10.0, 1000.0, 8), (1.0, 2.0, 2), (3.3, 4321.0, 57)])
def test_log_and_lin_grids_equal_numpy(start, stop, points):
    log = frequency_grid(start_hz=start, stop_hz=stop, points=points)
    np.testing.assert_array_equal(log, np.geomspace(start, stop, points))
    np.testing.assert_array_equal(
        frequency_grid(start_hz=start, stop_hz=stop, points=points, spacing="log"), log)
    lin = frequency_grid(start_hz=start, stop_hz=stop, points=points, spacing="lin")
    np.testing.assert_array_equal(lin, np.linspace(start, stop, points))
    assert log[0] == start and log[-1] == pytest.approx(stop, rel=1e-15)
    # log spacing: constant ratio
    np.testing.assert_allclose(np.diff(np.log(log)), math.log(stop / start) / (points - 1),
                               rtol=1e-9)


def test_list_hz_is_kept_exactly():
    values = [1.0, 2.5, 3.14159, 1e3 / 3, 4000.0]
    f = frequency_grid(list_hz=values)
    assert f.tolist() == values
    assert frequency_grid(list_hz=[7.0]).tolist() == [7.0]
    # and the plan measures exactly those frequencies
    p = plans(values)[0]
    assert p.frequency_hz.tolist() == values


@pytest.mark.parametrize("kwargs,key", [
    ({"list_hz": [1.0, 3.0, 2.0]}, "frequencies.list_hz"),
    ({"list_hz": [1.0, 1.0, 2.0]}, "frequencies.list_hz"),
    ({"list_hz": [-1.0, 2.0]}, "frequencies.list_hz"),
    ({"list_hz": [0.0, 2.0]}, "frequencies.list_hz"),
    ({"list_hz": [1.0, float("nan")]}, "frequencies.list_hz"),
    ({"list_hz": []}, "frequencies.list_hz"),
    ({"list_hz": [1.0, 2.0], "start_hz": 1.0}, "frequencies.list_hz"),
    ({"start_hz": -10.0, "stop_hz": 100.0, "points": 5}, "frequencies.start_hz"),
    ({"start_hz": 0.0, "stop_hz": 100.0, "points": 5}, "frequencies.start_hz"),
    ({"start_hz": True, "stop_hz": 100.0, "points": 5}, "frequencies.start_hz"),
    ({"start_hz": 10.0, "stop_hz": float("inf"), "points": 5}, "frequencies.stop_hz"),
    ({"start_hz": 100.0, "stop_hz": 100.0, "points": 5}, "frequencies.stop_hz"),
    ({"start_hz": 100.0, "stop_hz": 10.0, "points": 5}, "frequencies.stop_hz"),
    ({"start_hz": 10.0, "stop_hz": 100.0, "points": 1}, "frequencies.points"),
    ({"start_hz": 10.0, "stop_hz": 100.0, "points": 0}, "frequencies.points"),
    ({"start_hz": 10.0, "stop_hz": 100.0, "points": 5.0}, "frequencies.points"),
    ({"start_hz": 10.0, "stop_hz": 100.0}, "frequencies.points"),
    ({"stop_hz": 100.0, "points": 5}, "frequencies.start_hz"),
    ({"start_hz": 10.0, "stop_hz": 100.0, "points": 5, "spacing": "octave"},
     "frequencies.spacing"),
])
def test_bad_grid_names_the_key(kwargs, key):
    with pytest.raises(ConfigError) as info:
        frequency_grid(**kwargs)
    assert key in str(info.value)
    assert isinstance(info.value, ValueError)


# -- directions ----------------------------------------------------------------------------

def test_directions_order_and_names():
    f = np.geomspace(20.0, 2000.0, 6)
    (up,) = plans(f, direction="up")
    assert up.name == "s" and up.direction == "up"
    np.testing.assert_array_equal(up.frequency_hz, f)
    (down,) = plans(f, direction="down")
    assert down.name == "s" and down.direction == "down"
    np.testing.assert_array_equal(down.frequency_hz, f[::-1])
    both = plans(f, direction="up-down")
    assert [p.name for p in both] == ["s-up", "s-down"]
    assert [p.direction for p in both] == ["up", "down"]
    np.testing.assert_array_equal(both[0].frequency_hz, f)
    np.testing.assert_array_equal(both[1].frequency_hz, f[::-1])
    for p in (up, down, *both):
        assert [pt.index for pt in p.points] == list(range(f.size))
    # the same point has the same timing in either direction
    for a, b in zip(both[0].points, both[1].points[::-1]):
        assert (a.block_samples, a.integration_blocks, a.settle_blocks_min) == (
            b.block_samples, b.integration_blocks, b.settle_blocks_min)


def test_bad_direction_and_sample_rate():
    with pytest.raises(ConfigError, match="frequencies.direction"):
        plans([10.0, 20.0], direction="sideways")
    for fs in (0.0, -1.0, "8000", float("inf"), float("nan")):
        with pytest.raises(ConfigError, match="instrument.sample_rate_hz"):
            plans([10.0, 20.0], fs=fs)


# -- amplitudes ----------------------------------------------------------------------------

def test_scalar_amplitude():
    f = np.array([10.0, 100.0, 1000.0])
    np.testing.assert_array_equal(amplitude_at(0.25, f), [0.25, 0.25, 0.25])
    np.testing.assert_array_equal(amplitude_at(2, f), [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(plans(f, amplitude=0.7)[0].amplitude, [0.7] * 3)


def test_amplitude_table_interpolates_linearly_in_log_frequency():
    table = {"frequency_hz": [10.0, 1000.0, 2000.0], "value": [1.0, 3.0, 0.5]}
    f = np.array([10.0, 20.0, 100.0, 10 ** 1.5, 1000.0, 1500.0, 2000.0])
    got = amplitude_at(table, f)
    # by hand: on 10..1000 the value rises by 2 per two decades, i.e. 1 per decade
    expected = [
        1.0,
        1.0 + math.log10(2.0),               # 20 Hz: 0.30103 decade above 10 Hz
        2.0,                                 # 100 Hz: one decade above
        1.5,                                 # 10^1.5 Hz: half a decade
        3.0,
        3.0 - 2.5 * math.log(1.5) / math.log(2.0),   # 1500 Hz on the 1000..2000 segment
        0.5,
    ]
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    # the plan carries the table values per point, in measurement order
    (down,) = plans([20.0, 100.0, 1500.0], amplitude=table, direction="down")
    np.testing.assert_allclose(down.amplitude, [expected[5], 2.0, expected[1]], rtol=1e-12)
    # a one-row table is a constant at that frequency
    np.testing.assert_array_equal(amplitude_at({"frequency_hz": [50.0], "value": [0.3]},
                                               np.array([50.0])), [0.3])


@pytest.mark.parametrize("amplitude", [
    {"frequency_hz": [20.0, 1000.0], "value": [1.0, 2.0]},   # misses 10 Hz
    {"frequency_hz": [10.0, 500.0], "value": [1.0, 2.0]},    # misses 1000 Hz
    {"frequency_hz": [50.0], "value": [1.0]},
])
def test_amplitude_table_not_covering_the_plan(amplitude):
    with pytest.raises(ConfigError, match=r"excitation\.amplitude") as info:
        plans([10.0, 100.0, 1000.0], amplitude=amplitude)
    assert "cover" in str(info.value)


@pytest.mark.parametrize("amplitude,key", [
    (0.0, "excitation.amplitude"),
    (-1.0, "excitation.amplitude"),
    (float("nan"), "excitation.amplitude"),
    (True, "excitation.amplitude"),
    ("1 V", "excitation.amplitude"),
    ({"frequency_hz": [10.0, 1000.0], "value": [1.0]}, "excitation.amplitude"),
    ({"frequency_hz": [1000.0, 10.0], "value": [1.0, 2.0]}, "excitation.amplitude.frequency_hz"),
    ({"frequency_hz": [10.0, 1000.0], "value": [1.0, -2.0]}, "excitation.amplitude.value"),
    ({"frequency_hz": [10.0, 1000.0], "value": [1.0, 2.0], "units": "V"},
     "excitation.amplitude.units"),
    ({"frequency_hz": ["a", "b"], "value": [1.0, 2.0]}, "excitation.amplitude"),
])
def test_bad_amplitude_names_the_key(amplitude, key):
    with pytest.raises(ConfigError) as info:
        amplitude_at(amplitude, np.array([10.0, 1000.0]))
    assert key in str(info.value)


# -- stage validation ----------------------------------------------------------------------

@pytest.mark.parametrize("make,key", [
    (lambda: Settling(mode="slow"), "settling.mode"),
    (lambda: Settling(periods=-1.0), "settling.periods"),
    (lambda: Settling(periods=float("inf")), "settling.periods"),
    (lambda: Settling(min_s=-0.1), "settling.min_s"),
    (lambda: Settling(tolerance=0.0), "settling.tolerance"),
    (lambda: Settling(tolerance=1e-10), "settling.tolerance"),
    (lambda: Settling(tolerance=1.0), "settling.tolerance"),
    (lambda: Settling(tolerance=2.0), "settling.tolerance"),
    (lambda: Settling(max_s=0.0), "settling.max_s"),
    (lambda: Integration(periods=-1), "integration.periods"),
    (lambda: Integration(periods=0), "integration.periods"),
    (lambda: Integration(periods=2.5), "integration.periods"),
    (lambda: Integration(min_s=-1.0), "integration.min_s"),
    (lambda: Integration(harmonics=-1), "integration.harmonics"),
    (lambda: Integration(harmonics=51), "integration.harmonics"),
    (lambda: Integration(blocks=0), "integration.blocks"),
    (lambda: Ramp(periods=-1.0), "excitation.ramp_periods"),
    (lambda: Ramp(min_s=-1.0), "excitation.ramp_min_s"),
])
def test_bad_stage_names_the_key(make, key):
    with pytest.raises(ConfigError) as info:
        make()
    assert key in str(info.value)


def test_stage_bounds_are_inclusive_where_documented():
    Settling(tolerance=1e-9)
    Settling(periods=0.0, min_s=0.0)
    Integration(periods=1, harmonics=0, blocks=1)
    Integration(harmonics=50, blocks=1000)
    Ramp(periods=0.0)


def test_frequency_above_0_4_fs_is_rejected():
    fs = 8000.0
    plans([100.0, MAX_FREQUENCY_RATIO * fs], fs=fs)        # the limit itself is allowed
    with pytest.raises(ConfigError) as info:
        plans([100.0, 3300.0], fs=fs)
    msg = str(info.value)
    assert "sample_rate_hz" in msg and "3300" in msg and "3200" in msg


# -- block timing --------------------------------------------------------------------------

FS = 10_000.0
GRID = np.concatenate((np.geomspace(0.5, 4000.0, 40), [33.3, 1234.567, 3999.0]))
GRID.sort()

CASES = [
    (Settling(mode="fixed", periods=20), Integration(periods=10, harmonics=2)),
    (Settling(mode="fixed", periods=0.0, min_s=0.05), Integration(periods=3, harmonics=0,
                                                                  blocks=1)),
    (Settling(mode="adaptive", periods=5, max_s=2.0), Integration(periods=50, min_s=0.2,
                                                                  harmonics=6, blocks=7)),
    (Settling(mode="adaptive", periods=1, max_s=0.3), Integration(periods=1, harmonics=10,
                                                                  blocks=20)),
]


@pytest.mark.parametrize("settling,integration", CASES)
def test_point_timing_invariants(settling, integration):
    (plan,) = plans(GRID, fs=FS, settling=settling, integration=integration)
    assert len(plan.points) == GRID.size
    for p in plan.points:
        f = p.frequency_hz
        period_samples = FS / f
        # a block is ppb whole periods, rounded to the nearest sample
        assert isinstance(p.block_samples, int) and p.periods_per_block >= 1
        assert abs(p.block_samples - p.periods_per_block * period_samples) <= 0.5
        # long enough for the fit: spare samples beyond dc + sin/cos of every order
        assert p.block_samples - 1 - 2 * p.harmonics_valid > 0
        # integration covers at least the periods and the time asked for
        covered = p.integration_blocks * p.periods_per_block
        assert covered >= integration.periods
        assert covered / f >= integration.min_s * (1 - 1e-9)
        # and not wastefully more: one block fewer would not cover it
        need = max(integration.periods, integration.min_s * f)
        assert (p.integration_blocks - 1) * p.periods_per_block < need
        # settling covers its minimum in periods and time
        assert p.settle_blocks_min * p.periods_per_block >= settling.periods * (1 - 1e-9)
        assert p.settle_blocks_min * p.periods_per_block / f >= settling.min_s * (1 - 1e-9)
        # the steady-state check needs 8 block estimates in all
        assert p.settle_blocks_min + p.integration_blocks >= 8
        if settling.mode == "fixed":
            assert p.settle_blocks_min == p.settle_blocks_max
        else:
            assert p.settle_blocks_max >= p.settle_blocks_min
            block_s = p.block_samples / FS
            if p.settle_blocks_min * block_s <= settling.max_s:
                assert p.settle_blocks_max * block_s <= settling.max_s + 1e-12
                # ... and uses the time up to within one block
                assert (p.settle_blocks_max + 1) * block_s > settling.max_s
            else:   # the minimum alone exceeds max_s: the minimum wins
                assert p.settle_blocks_max == p.settle_blocks_min
        # harmonic orders 1 .. H+1, counted only below Nyquist
        orders = np.arange(1, integration.harmonics + 2)
        assert p.harmonics_valid == int(np.sum(orders * f < FS / 2))
        assert 1 <= p.harmonics_valid <= integration.harmonics + 1


def test_harmonics_valid_counts_orders_below_nyquist_by_hand():
    fs = 1000.0
    integ = Integration(periods=4, harmonics=4)   # orders 1..5
    (plan,) = plans([50.0, 99.0, 100.0, 150.0, 249.0, 250.0, 400.0], fs=fs,
                    integration=integ)
    # Nyquist 500 Hz: 50 -> 5 orders (250 Hz), 99 -> 5 (495), 100 -> 4 (500 is not below),
    # 150 -> 3 (450), 249 -> 2 (498), 250 -> 1 (500 is not below), 400 -> 1
    assert [p.harmonics_valid for p in plan.points] == [5, 5, 4, 3, 2, 1, 1]


def test_block_of_one_period_when_periods_are_long():
    # at 2 Hz and 10 kHz a period has 5000 samples: blocks of 1 period, 10 of them
    (plan,) = plans([2.0, 3.0], fs=FS, integration=Integration(periods=10, blocks=10))
    p = plan.points[0]
    assert (p.periods_per_block, p.block_samples, p.integration_blocks) == (1, 5000, 10)
    # at 3 Hz a period is 3333.33 samples: rounded to 3333
    assert plan.points[1].block_samples == 3333


def test_estimate_s_equals_hand_computed_sum():
    fs = 1000.0
    kw = dict(fs=fs, settling=Settling(mode="fixed", periods=5),
              integration=Integration(periods=10, harmonics=1, blocks=10),
              ramp=Ramp(periods=10))
    up, down = plans([10.0, 100.0], direction="up-down", **kw)
    # 10 Hz: orders 1, 2 -> blocks need >= max(16, 4 * 5) = 20 samples; 1 period = 100
    #   samples is enough: ppb 1, 10 integration blocks, settle ceil(5 / 1) = 5 blocks,
    #   (5 + 10) * 100 samples = 1.5 s
    # 100 Hz: 1 period = 10 samples < 20: ppb 2 (20 samples), ceil(10 / 2) = 5 blocks,
    #   settle max(ceil(5 / 2), 8 - 5) = 3 blocks, (3 + 5) * 20 samples = 0.16 s
    # ramps of 10 periods at the first point and at the last: 1.0 s (10 Hz), 0.1 s (100 Hz)
    p10, p100 = up.points
    assert (p10.periods_per_block, p10.block_samples, p10.integration_blocks,
            p10.settle_blocks_min) == (1, 100, 10, 5)
    assert (p100.periods_per_block, p100.block_samples, p100.integration_blocks,
            p100.settle_blocks_min) == (2, 20, 5, 3)
    # an up-down run ramps in before its up sweep (at 10 Hz) and out after its down
    # sweep (at 10 Hz again), nowhere in between
    assert (up.ramp_in, up.ramp_out, down.ramp_in, down.ramp_out) == (True, False, False, True)
    # the noise floor before the run's first sweep: 6 integrations and 8 blocks of the
    # slowest point, (6 * 10 + 8) * 100 samples = 6.8 s (more than noise_floor_s = 1 s)
    assert (up.floor_samples, down.floor_samples) == (6800, 0)
    for plan, floor_s in ((up, 6.8), (down, 0.0)):
        lo, hi = plan.estimate_s()
        assert lo == pytest.approx(1.5 + 0.16 + 1.0 + floor_s, rel=1e-12), plan.name
        assert hi == lo
    # a single sweep ramps in at its first point (10 Hz) and out at its last (100 Hz)
    (single,) = plans([10.0, 100.0], **kw)
    assert single.estimate_s()[0] == pytest.approx(1.5 + 0.16 + 1.0 + 0.1 + 6.8, rel=1e-12)
    # without ramps, the points and the floor
    (bare,) = plans([10.0, 100.0], **{**kw, "ramp": Ramp(periods=0)})
    assert bare.estimate_s() == pytest.approx((1.66 + 6.8, 1.66 + 6.8), rel=1e-12)


def test_estimate_s_adaptive_range():
    fs = 1000.0
    (plan,) = plans([10.0], fs=fs, settling=Settling(mode="adaptive", periods=5, max_s=2.05),
                    integration=Integration(periods=10, harmonics=1, blocks=10),
                    ramp=Ramp(periods=0))
    p = plan.points[0]
    # 100-sample blocks: at least 5, at most floor(2.05 s / 0.1 s) = 20 settling blocks
    assert (p.settle_blocks_min, p.settle_blocks_max) == (5, 20)
    lo, hi = plan.estimate_s()
    floor_s = (6 * 10 + 8) * 0.1   # the noise floor: 6 integrations and 8 blocks
    assert lo == pytest.approx((5 + 10) * 0.1 + floor_s, rel=1e-12)
    assert hi == pytest.approx((20 + 10) * 0.1 + floor_s, rel=1e-12)


def test_plans_are_frozen():
    (plan,) = plans([10.0, 100.0])
    with pytest.raises(AttributeError):
        plan.points[0].block_samples = 3
    with pytest.raises(AttributeError):
        plan.name = "other"
