"""``kind = "sim:lti"``: a continuous transfer function, simulated exactly at the sample rate.

Config keys (in ``[instrument]``):

==================  ==========================================================  =============
key                 meaning                                                     default
==================  ==========================================================  =============
``sample_rate_hz``  sample rate, Hz                                             required
``numerator``       coefficients of ``s`` in descending powers                  required
``denominator``     coefficients of ``s`` in descending powers                  required
``modes``           instead of numerator/denominator: a list of modes           none
                    ``{frequency_hz, damping, gain = 1, velocity_gain = 0}``
``lags``            with ``modes``: first-order lags ``{corner_hz, gain}``        none
``direct``          with ``modes``: the feedthrough                              0
``delay_s``         pure delay, s (fractions of a sample are exact too)          0
``noise_rms``       white Gaussian noise added to the recorded ``y``, in units   0
``seed``            seed of the noise generator (an integer)                    0
``input_unit``      unit of ``x``                                               ``"V"``
``output_unit``     unit of ``y``                                               ``"V"``
``full_scale``      largest excitation amplitude the simulated output accepts   ``inf``
``measurement``     ``"sampled"``: the device behind a DAC's zero-order hold,    ``"sampled"``
                    sampled by an ADC (the ZOH-discretised H); ``"analog"``: as
                    an analog analyser measures it, H(jw) (see below)
``oversampling``    with ``measurement = "analog"``: the internal rate, in       64
                    multiples of ``sample_rate_hz`` (an integer, 4 to 256)
==================  ==========================================================  =============

Channels: ``x`` (the excitation, recorded as played) and ``y`` (the response).

**measurement = "sampled"** (the default). The DAC holds each excitation sample for one
period (zero-order hold) and ``y`` is sampled at the same instants, so what is measured is
the exact zero-order-hold discretisation of the transfer function
(:meth:`sinelab.instruments.models.TransferFunction.discretise`), as a digital controller
behind a DAC sees its plant. It differs from ``H(jw)`` by the hold: its droop, its half
sample of delay and the aliases of ``H``. For a 1 kHz first-order low-pass sampled at
50 kHz that is +0.58 dB and -36.8 deg at 10 kHz (0.2 fs); a rational fit of the
measurement finds the configured delay plus half a sample (``resonance.toml``: 350 us
for 300 us). The modal form
(:class:`sinelab.instruments.models.ModalSystem`: ``sum gain wn^2/(s^2 + 2 zeta wn s +
wn^2)`` plus lags and a feedthrough) is simulated from its block-diagonal state space, for
systems of many modes over decades that a single polynomial cannot represent.

**measurement = "analog"**: the device as an analog analyser measures it, the recorded
fundamentals' ratio equal to ``H(jw)`` (:class:`AnalogChain`). The excitation samples are
reconstructed into a band-limited signal (a DAC with a steep reconstruction filter), the
continuous system is simulated at ``M = oversampling`` times the sample rate, and ``y`` is
low-pass filtered and decimated (an ADC with a steep anti-alias filter). Both channels lag
the excitation by :data:`ANALOG_LATENCY` samples (``record_delay_samples``, which the
engine takes into account, as it does a sound card's). Accuracy, up to ``f = 0.4 fs``
(the engine's highest frequency, :data:`sinelab.instruments.base.MAX_FREQUENCY_RATIO`)::

    |H_measured / H(jw) - 1| <= (pi f / (M fs))^2 / 3 * (1 + rho) + 5e-5

``rho``: the largest ``|H|`` from ``M fs - f`` up, relative to ``|H(jw)|`` (about
``f / (M fs)`` for a first-order low-pass, less for a resonance below fs/2, 1 for a flat
response; the delay is exact). With the default ``M = 64`` and ``rho <= 1``: 3.1e-4 (0.003
dB, 0.018 deg) at 0.4 fs, 1.1e-4 (0.001 dB, 0.007 deg) at 0.2 fs; half that for a
low-pass. Nothing runs at the fast rate (the chain is lifted to one state
space at fs), so the cost per sample does not grow with ``M``: the system's state
update plus two short FIR filters on the input.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Mapping

import numpy as np

from sinelab.data.errors import ConfigError
from sinelab.data.validate import Section

from sinelab.instruments.base import Channel, InstrumentBase, Record
from sinelab.instruments.models import ModalSystem, Mode, TransferFunction

#: the values of ``measurement``: the sampled-data system (the default) or H(jw)
MEASUREMENTS = ("sampled", "analog")
#: ``oversampling`` of ``measurement = "analog"``: the default and the allowed range
ANALOG_OVERSAMPLING = 64
ANALOG_OVERSAMPLING_RANGE = (4, 256)
#: half-length of the reconstruction and the anti-alias filter, in samples (of fs)
ANALOG_HALF_WIDTH = 16
#: their stopband attenuation (Kaiser window), dB; it fixes the transition band
#: 0.4 fs .. 0.6 fs with ANALOG_HALF_WIDTH
ANALOG_ATTENUATION_DB = 100.0
#: the samples by which an analog measurement's record lags its excitation
ANALOG_LATENCY = 2 * ANALOG_HALF_WIDTH


class LTIInstrument(InstrumentBase):
    """Streaming simulation of a stable continuous LTI system (see module docstring)."""

    kind = "sim:lti"
    flag_names = ()
    #: an LTI system: its noise under the excitation is its noise floor's
    linear = True

    def __init__(self, tf: TransferFunction | ModalSystem, sample_rate_hz: float, *,
                 noise_rms: float = 0.0,
                 seed: int = 0, input_unit: str = "V", output_unit: str = "V",
                 full_scale: float = math.inf, measurement: str = "sampled",
                 oversampling: int = ANALOG_OVERSAMPLING):
        if not tf.is_stable():
            poles = ", ".join(f"{p:.4g}" for p in tf.poles() if p.real >= 0)
            raise ConfigError(
                f"instrument.denominator: poles {poles} are not in the open left half-plane; "
                f"{self.kind} simulates stable systems only"
            )
        self.tf = tf
        self.sample_rate_hz = float(sample_rate_hz)
        self.noise_rms = float(noise_rms)
        self.seed = int(seed)
        self.model = tf.discretise(self.sample_rate_hz)
        if measurement not in MEASUREMENTS:
            raise ConfigError(f"instrument.measurement = {measurement!r}: must be one of "
                              + ", ".join(repr(m) for m in MEASUREMENTS))
        self.measurement = measurement
        #: the oversampled analog front end (measurement = "analog"), else None
        self.chain = (AnalogChain(tf, self.sample_rate_hz, oversampling)
                      if measurement == "analog" else None)
        #: the record lags the excitation by this many samples (see the module docstring)
        self.record_delay_samples = ANALOG_LATENCY if self.chain is not None else 0
        self.outputs = (Channel("x", input_unit, "excitation", full_scale),)
        self.channels = (
            Channel("x", input_unit, "excitation, as played"),
            Channel("y", output_unit, "response" + (" with output noise" if noise_rms else "")),
        )
        self._rng = np.random.default_rng(self.seed)
        self.reset()

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "LTIInstrument":
        sec = Section(config, "instrument")
        sec.string("kind")
        fs = sec.number("sample_rate_hz", unit="Hz", gt=0)
        delay = sec.number("delay_s", 0.0, unit="s", ge=0)
        if sec.has("modes") or not (sec.has("numerator") or sec.has("denominator")):
            tf = _modal_from(sec, float(delay))
        else:
            num = sec.numbers("numerator")
            den = sec.numbers("denominator")
            try:
                tf = TransferFunction(tuple(num), tuple(den), float(delay))
            except ConfigError as exc:
                raise ConfigError(f"instrument.{exc}") from None
        noise = sec.number("noise_rms", 0.0, ge=0)
        seed = sec.number("seed", 0, integer=True, ge=0)
        in_unit = sec.string("input_unit", "V")
        out_unit = sec.string("output_unit", "V")
        fsc = sec.number("full_scale", math.inf, gt=0)
        measurement = sec.raw("measurement", "sampled")
        if not isinstance(measurement, str) or measurement not in MEASUREMENTS:
            raise sec.fail("measurement", measurement,
                           "must be 'sampled' (the zero-order-hold sampled-data system) or "
                           "'analog' (H(jw), as an analog analyser measures it)")
        lo, hi = ANALOG_OVERSAMPLING_RANGE
        over = sec.number("oversampling", ANALOG_OVERSAMPLING, integer=True, ge=lo, le=hi)
        if sec.has("oversampling") and measurement != "analog":
            raise ConfigError(f"instrument.oversampling = {over!r}: only with measurement = "
                              f"'analog' (measurement is {measurement!r})")
        sec.finish()
        return cls(tf, fs, noise_rms=noise, seed=seed, input_unit=in_unit,
                   output_unit=out_unit, full_scale=fsc, measurement=measurement,
                   oversampling=int(over))

    def reset(self) -> None:
        """Return to rest (zero state, empty delay line) and restart the noise sequence."""
        m = self.model
        self._x = np.zeros(m.order)
        self._history = np.zeros(m.delay_samples + 1)  # u[k-d-1], ..., u[k-1]
        self._rng = np.random.default_rng(self.seed)
        if self.chain is not None:
            self.chain.reset()

    def run(self, excitation: Mapping[str, np.ndarray]) -> Record:
        from sinelab.instruments.simulator import ss_siso_run

        n = self._check_block(excitation)
        u = np.ascontiguousarray(excitation["x"], dtype=float)
        if self.chain is not None:
            x, y = self.chain.run(u)
            if self.noise_rms:
                y += self.noise_rms * self._rng.standard_normal(n)
            return Record({"x": x, "y": y})
        m = self.model
        d = m.delay_samples
        full = np.concatenate((self._history, u))  # full[j] = u[j - d - 1] relative to block
        u0 = full[1:1 + n]          # u[k-d]
        u1 = full[:n]               # u[k-d-1]
        y = np.empty(n)
        ss_siso_run(m.phi, m.g0, m.g1, m.c, m.d0, m.d1, self._x, u0, u1, y)
        self._history = full[-(d + 1):].copy()
        if self.noise_rms:
            y += self.noise_rms * self._rng.standard_normal(n)
        return Record({"x": u.copy(), "y": y})

    @functools.cached_property
    def loop(self):
        """The system as a one-block loop ``x -> H -> y`` (the modal form as one
        polynomial ratio), for predictions; the simulation itself runs :attr:`model`
        (or :attr:`chain`). The block is the zero-order-hold one also with ``measurement
        = "analog"``: predictions are the sampled-data model's there, not ``H(jw)``
        (:meth:`AnalogChain.freqresp` is what an analog measurement measures)."""
        from sinelab.instruments.loop import Block, Loop

        tf = self.tf
        if isinstance(tf, ModalSystem):
            tf = tf.transfer_function()
        return Loop(name=self.kind, inputs=("x",), blocks=(Block("H", "x", "y", tf, "zoh"),),
                    units={"x": self.channels[0].unit, "y": self.channels[1].unit},
                    record=(("x", "x"), ("y", "y")))

    @functools.cached_property
    def program(self):
        """:attr:`loop` compiled at the sample rate."""
        from sinelab.instruments.loop import Program

        return Program(self.loop, self.sample_rate_hz)

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "sample_rate_hz": self.sample_rate_hz,
            **(self.tf.describe() if isinstance(self.tf, ModalSystem) else {
                "numerator": list(self.tf.numerator),
                "denominator": list(self.tf.denominator),
                "delay_s": self.tf.delay_s}),
            "noise_rms": self.noise_rms,
            "seed": self.seed,
            **({"discretisation": "exact zero-order hold, fractional delay by modified "
                                  "z-transform"} if self.chain is None else {
                "measurement": "analog", "oversampling": self.chain.oversampling,
                "record_delay_samples": self.record_delay_samples,
                "discretisation": self.chain.description}),
            "channels": [c.as_dict() for c in self.channels],
            "outputs": [c.as_dict() for c in self.outputs],
        }


class AnalogChain:
    """The device as an analog analyser measures it: band-limited in, sampled out.

    The chain, at ``M`` times the sample rate ``fs``:

    1. **Reconstruction** (the DAC and its filter): the samples ``u[k]`` are interpolated
       by ``M`` with a linear-phase low-pass at ``fs/2``, a Kaiser-windowed sinc of
       :data:`ANALOG_HALF_WIDTH` samples either side (:data:`ANALOG_ATTENUATION_DB` design,
       98 dB down from 0.6 fs, flat to 2e-5 up to 0.4 fs). Its zeros at the original
       sampling instants make it pass through every ``u[k]``: the fast signal is the
       band-limited signal whose samples were played.
    2. **The continuous system** by its first-order-hold equivalent at ``M fs``
       (:func:`sinelab.instruments.signal_np.cont2discrete_foh`, exact for an input linear
       between the fast samples, which the oversampled signal is to second order), after
       the delay's whole fast samples.
    3. **Anti-aliasing and sampling** (the ADC): the same windowed sinc, centred the
       delay's fraction of a fast sample later (a fractional delay, exact in the
       passband), and the last sample of every group of ``M`` kept.

    Both channels lag the excitation by :data:`ANALOG_LATENCY` samples (the filters'
    centres): ``y[k]`` is the continuous response at ``(k - ANALOG_LATENCY) / fs`` to the
    band-limited input whose samples are the recorded ``x[k] = u[k - ANALOG_LATENCY]``.
    The filters' product is flat (2.5e-5) and linear phase up to 0.4 fs, and their
    stopbands leave images below 1e-9, so what remains is the triangle hold of step 2: the
    droop ``sinc^2(f / (M fs)) - 1 = -(pi f / (M fs))^2 / 3`` on what the system passes,
    plus the hold's images ``sum_n sinc^2(f / (M fs) + n) H(f + n M fs)`` (together
    ``1 - sinc^2`` in size) where it passes those too. For a low-pass the droop is the
    error; for a constant gain the two cancel (the hold is exact); the module docstring
    gives the bound.

    **How it runs.** Upsampling, a linear system and downsampling by the same ``M`` are one
    linear time-invariant system at ``fs``. Lifting the fast state over one period
    (``x[k+1] = Phi^M x[k] + ...``) and expressing the decimator's window of fast states
    by the state :data:`ANALOG_HALF_WIDTH` * 2 samples back gives it exactly as a state
    space at ``fs`` whose input enters through two FIR filters (of 34 and 67 taps):
    ``y[k] = ct s[k] + sum_i beta[i] u[k-i]``, ``s[k+1] = Phi^M s[k] + sum_j gam[j]
    u[k-Q-j]`` (:func:`sinelab.instruments.simulator.lifted_run`). Nothing runs at
    ``M fs``: the cost per sample is the system's ``n^2`` plus ``34 n + 67``, whatever
    ``M``; the coefficients are computed once (``M`` powers of the fast ``Phi``).

    **Why this method.** Compensating the zero-order hold after the fact (dividing by
    its droop and advancing by half a sample) is exact only for a steady sinusoid and
    needs the future. Reconstructing the input band-limited, as a DAC's interpolation
    filter does, also makes transients (the engine's frequency steps and ramps)
    physical: the system sees the smooth signal a reconstruction filter puts out,
    including a linear-phase filter's pre-ringing at a step (a delta-sigma DAC's). The
    record lag is the price of that filter's look-ahead; the engine removes it
    (``record_delay_samples``), as it does a sound card's. A first-order hold at the fast
    rate has no systematic phase error (a zero-order hold there leaves half a fast sample
    of delay) and its error falls as ``1/M^2``; bilinear maps warp the frequency. Noise
    (``noise_rms``) is the ADC's, added to the recorded ``y`` as in the sampled
    measurement.
    """

    def __init__(self, tf: TransferFunction | ModalSystem, sample_rate_hz: float,
                 oversampling: int = ANALOG_OVERSAMPLING):
        from sinelab.instruments.signal_np import cont2discrete_foh, tf2ss

        lo, hi = ANALOG_OVERSAMPLING_RANGE
        if (isinstance(oversampling, bool) or not isinstance(oversampling, (int, np.integer))
                or not lo <= oversampling <= hi):
            raise ConfigError(f"instrument.oversampling = {oversampling!r}: must be an integer "
                              f">= {lo} and <= {hi}")
        m = int(oversampling)
        self.oversampling = m
        self.sample_rate_hz = float(sample_rate_hz)
        if isinstance(tf, ModalSystem):
            a, b, c, d = tf.state_space()
        else:
            a, b, c, dd = tf2ss(tf.numerator, tf.denominator)
            b, c, d = b[:, 0], c[0], float(dd[0, 0])
        # the fast system (first-order hold at M fs) and the delay in fast samples
        phi, g0, c, d0 = cont2discrete_foh(a, b, c, d, 1.0 / (m * self.sample_rate_hz))
        self.fast = (phi, g0, c, d0)
        ratio = tf.delay_s * m * self.sample_rate_hz
        if abs(ratio - round(ratio)) < 1e-9:
            ratio = float(round(ratio))
        fast_delay = int(math.floor(ratio))
        alpha = ratio - fast_delay
        #: the delay: whole samples (at fs), whole fast samples of the rest (in the
        #: interpolator), and the fraction of a fast sample (in the decimator)
        self.delay_samples, self.delay_rest = divmod(fast_delay, m)
        self.delay_alpha = alpha
        # the filters: one prototype, sinc(t / M) in a Kaiser window of half-width W
        w = ANALOG_HALF_WIDTH * m
        q1 = 2 * ANALOG_HALF_WIDTH + 1                      # Q + 1 taps per phase
        #: interpolator taps f[i], i = 0 .. (Q+1) M - 1 (gain M; centred at W), and the
        #: decimator's a[i] (gain 1; centred at W + M - 1 + alpha: the output is the last
        #: fast sample of each group)
        self.interpolator = self.prototype(np.arange(q1 * m) - float(w))
        self.decimator = self.prototype(np.arange(q1 * m) - (w + m - 1 + alpha)) / m
        self._lift(self.delay_rest)
        self.description = (
            f"analog: band-limited reconstruction (Kaiser-windowed sinc, "
            f"{ANALOG_ATTENUATION_DB:g} dB), first-order hold at {m} x the sample rate, "
            f"anti-alias filter and decimation; records {ANALOG_LATENCY} samples late")
        self.reset()

    def prototype(self, t: np.ndarray) -> np.ndarray:
        """The filters' continuous prototype at ``t`` fast samples from its centre:
        ``sinc(t / M)`` in a Kaiser window of half-width ``ANALOG_HALF_WIDTH M`` (gain ``M``
        at DC: the interpolator's; the decimator divides it by ``M``)."""
        from sinelab.instruments.signal_np import kaiser_beta

        t = np.asarray(t, dtype=float)
        w = ANALOG_HALF_WIDTH * self.oversampling
        beta = kaiser_beta(ANALOG_ATTENUATION_DB)
        r = np.clip(1.0 - (t / w) ** 2, 0.0, None)
        win = np.where(np.abs(t) <= w, np.i0(beta * np.sqrt(r)) / np.i0(beta), 0.0)
        return np.sinc(t / self.oversampling) * win

    def _lift(self, rest: int) -> None:
        """The chain as one state space at fs (see the class docstring).

        Fast indices ``kM + p``. With ``u'`` the input after the whole-sample delay, the
        fast input is ``v[kM + p] = sum_j E[j, p] u'[k - j]`` (``E``: the interpolator
        delayed by ``rest`` fast samples, J = Q + 2 rows). With ``x_k = x[kM]``::

            x_{k+1}    = Phi^M x_k + sum_j Gam_j u'[k - j]
            w[kM + p]  = c Phi^p x_k + sum_j Psi[j, p] u'[k - j]
            y[k]       = sum_q sum_r A[q, r] w[(k - q) M + r] = sum_q rho_q x_{k-q} + ...

        and ``x_{k-q}`` from ``s_k = x_{k-Q}`` forwards, so ``y[k] = ct s_k + sum_i beta_i
        u'[k - i]`` and ``s_{k+1} = Phi^M s_k + sum_j Gam_j u'[k - Q - j]``.
        """
        phi, g0, c, d0 = self.fast
        m = self.oversampling
        n = phi.shape[0]
        q = 2 * ANALOG_HALF_WIDTH                            # Q
        nj = q + 2
        f = np.concatenate((np.zeros(rest), self.interpolator))
        e = np.zeros(nj * m)
        e[:f.size] = f
        e = e.reshape(nj, m)                                  # E[j, p]
        amat = self.decimator.reshape(q + 1, m)[:, ::-1]      # A[q, r]: on w[(k-q)M + r]
        powers = [np.eye(n)]
        for _ in range(m):
            powers.append(powers[-1] @ phi)
        phi_m = powers[m]
        # Markov parameters of the fast system: h[0] = d0, h[t] = c Phi^(t-1) g0
        h = np.array([d0] + [c @ powers[t - 1] @ g0 for t in range(1, m)])
        gam = e @ np.array([powers[m - 1 - p] @ g0 for p in range(m)]).reshape(m, n)
        toeplitz = np.zeros((m, m))
        for p in range(m):
            toeplitz[p, :p + 1] = h[p::-1]
        psi = e @ toeplitz.T                                  # Psi[j, p]
        cp = np.array([c @ powers[r] for r in range(m)]).reshape(m, n)
        rho = amat @ cp                                       # rho_q, (Q+1, n)
        ct = np.zeros(n)
        for qq in range(q + 1):                               # sum_q rho_q Phi_M^(Q-q)
            ct = ct @ phi_m + rho[qq]
        beta = np.zeros(q + nj)
        direct = amat @ psi.T                                 # (Q+1, J): on u'[k - q - j]
        for qq in range(q + 1):
            beta[qq:qq + nj] += direct[qq]
            r_e = rho[qq]
            for ee in range(q - qq):                          # rho_q Phi_M^e Gam_j
                beta[qq + 1 + ee:qq + 1 + ee + nj] += gam @ r_e
                r_e = r_e @ phi_m
        self.phi = np.ascontiguousarray(phi_m)
        self.gam = np.ascontiguousarray(gam)
        self.ct = np.ascontiguousarray(ct)
        self.beta = beta
        self.state_lag = q
        #: input samples the chain looks back (after the whole-sample delay)
        self.memory = q + nj - 1

    def reset(self) -> None:
        """Zero state and an input history of zeros."""
        self._u = np.zeros(self.delay_samples + self.memory)
        self._s = np.zeros(self.phi.shape[0])

    def run(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` recorded for the excitation block ``u`` (both ANALOG_LATENCY late)."""
        from sinelab.instruments.simulator import lifted_run

        n = u.shape[0]
        hist = self._u.size
        u_ext = np.concatenate((self._u, u))
        y = np.empty(n)
        lifted_run(self.phi, self.gam, self.ct, self.beta, self._s, u_ext,
                   hist - self.delay_samples, self.state_lag, y)
        self._u = u_ext[n:].copy()
        return u_ext[hist - ANALOG_LATENCY:hist - ANALOG_LATENCY + n].copy(), y

    def freqresp(self, frequency_hz) -> np.ndarray:
        """The chain's steady-state response to a sinusoid at ``frequency_hz`` (Hz, below
        fs/2), the record lag removed and the filters' stopband leakage (below 1e-5)
        neglected: the interpolator's and the decimator's response, the fast system's and
        the delay. What a noise-free sweep measures."""
        f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
        m = self.oversampling
        phi, g0, c, d0 = self.fast
        zi = np.exp(-2j * np.pi * f / (m * self.sample_rate_hz))   # z^-1 at the fast rate
        idx = np.arange(self.interpolator.size)
        hf = (self.interpolator[None, :] * zi[:, None] ** idx).sum(axis=1) / m
        ha = (self.decimator[None, :] * zi[:, None] ** idx).sum(axis=1)
        n = phi.shape[0]
        g = np.array([(c @ np.linalg.solve(eye_z * np.eye(n) - phi, g0) if n else 0.0) + d0
                      for eye_z in 1.0 / zi])
        lag = ANALOG_LATENCY * m + m - 1      # the output is the group's last fast sample
        whole = self.delay_samples * m + self.delay_rest
        return (hf * ha * g * zi ** (whole - lag)).reshape(np.shape(frequency_hz))


def _modal_from(sec: Section, delay_s: float) -> ModalSystem:
    """The modal form of ``[instrument]``: ``modes``, ``lags``, ``direct``."""
    if sec.has("numerator") or sec.has("denominator"):
        raise ConfigError("instrument.modes: give either modes (with lags, direct) or "
                          "numerator and denominator, not both")
    if not sec.has("modes"):
        raise ConfigError("instrument.numerator is missing: give numerator and denominator, "
                          "or modes")
    raw = sec.raw("modes")
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"instrument.modes = {raw!r}: must be a list of tables "
                          "{frequency_hz = ..., damping = ..., gain = ...}")
    modes = []
    for i, entry in enumerate(raw):
        m = Section(entry, f"instrument.modes[{i}]")
        modes.append(Mode(m.number("frequency_hz", unit="Hz", gt=0),
                          m.number("damping", gt=0, lt=1),
                          float(m.number("gain", 1.0)),
                          float(m.number("velocity_gain", 0.0))))
        m.finish()
    raw_lags = sec.raw("lags", [])
    if not isinstance(raw_lags, list):
        raise ConfigError(f"instrument.lags = {raw_lags!r}: must be a list of tables "
                          "{corner_hz = ..., gain = ...}")
    lags = []
    for i, entry in enumerate(raw_lags):
        g = Section(entry, f"instrument.lags[{i}]")
        lags.append((float(g.number("corner_hz", unit="Hz", gt=0)), float(g.number("gain"))))
        g.finish()
    direct = float(sec.number("direct", 0.0))
    return ModalSystem(tuple(modes), tuple(lags), direct, delay_s)
