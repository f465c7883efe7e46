"""Linear time-invariant blocks and their exact sampled-data discretisation.

A continuous transfer function ``num(s)/den(s) · exp(-s·delay_s)`` driven through a
zero-order hold (a DAC holding each sample for one period ``T``) and sampled every ``T`` is
*exactly* a discrete-time system. With the delay split as ``delay_s = d·T + tau`` (``d``
whole samples, ``0 <= tau < T``), the state update is (Franklin, Powell & Workman, *Digital
Control of Dynamic Systems*, §4.3.4, the modified z-transform)::

    x[k+1] = Phi x[k] + Gamma0 u[k-d] + Gamma1 u[k-d-1]
    Phi    = exp(A T)
    Gamma0 = ∫_0^{T-tau} exp(A s) ds B
    Gamma1 = exp(A (T-tau)) ∫_0^{tau} exp(A s) ds B

which for ``tau = 0`` is scipy's ``cont2discrete(..., method="zoh")`` followed by ``z^-d``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sinelab.data.errors import ConfigError


def _phi_gamma(a: np.ndarray, b: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """``exp(A h)`` and ``∫_0^h exp(A s) ds B`` from one augmented matrix exponential."""
    from sinelab.instruments.signal_np import expm

    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a * h
    m[:n, n] = b * h
    e = expm(m)
    return e[:n, :n], e[:n, n]


@dataclass(frozen=True)
class TransferFunction:
    """A continuous-time transfer function with an optional input delay.

    Parameters
    ----------
    numerator, denominator : tuple of float
        Polynomial coefficients in descending powers of ``s``.
    delay_s : float
        Pure time delay in seconds (>= 0).
    """

    numerator: tuple[float, ...]
    denominator: tuple[float, ...]
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        num = np.trim_zeros(np.asarray(self.numerator, dtype=float), "f")
        den = np.trim_zeros(np.asarray(self.denominator, dtype=float), "f")
        if den.size == 0:
            raise ConfigError(f"denominator = {list(self.denominator)!r}: must not be all zeros")
        if num.size == 0:
            raise ConfigError(f"numerator = {list(self.numerator)!r}: must not be all zeros")
        if num.size > den.size:
            raise ConfigError(
                f"numerator = {list(self.numerator)!r}: degree {num.size - 1} exceeds the "
                f"denominator's {den.size - 1}; the transfer function must be proper"
            )
        if not (self.delay_s >= 0 and np.isfinite(self.delay_s)):
            raise ConfigError(f"delay_s = {self.delay_s!r}: must be a number >= 0 (s)")
        object.__setattr__(self, "numerator", tuple(float(v) for v in num))
        object.__setattr__(self, "denominator", tuple(float(v) for v in den))

    def poles(self) -> np.ndarray:
        return np.roots(self.denominator)

    def is_stable(self) -> bool:
        p = self.poles()
        return bool(np.all(p.real < 0))

    def freqresp(self, frequency_hz) -> np.ndarray:
        """Complex response at ``frequency_hz`` (array, Hz) of the continuous system."""
        s = 2j * np.pi * np.asarray(frequency_hz, dtype=float)
        return (np.polyval(self.numerator, s) / np.polyval(self.denominator, s)
                * np.exp(-s * self.delay_s))

    def discretise(self, sample_rate_hz: float) -> "DiscreteSS":
        """Exact ZOH discretisation at ``sample_rate_hz``, delay included (see module doc)."""
        from sinelab.instruments.signal_np import tf2ss

        a, b, c, dd = tf2ss(self.numerator, self.denominator)
        b = b[:, 0] if b.size else np.zeros(0)
        c = c[0] if c.size else np.zeros(0)
        d_ff = float(dd[0, 0]) if dd.size else 0.0
        return zoh_state_space(a, b, c, d_ff, self.delay_s, sample_rate_hz)


def zoh_state_space(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: float, delay_s: float,
                    sample_rate_hz: float) -> "DiscreteSS":
    """Exact ZOH discretisation of ``x' = A x + b u(t - delay_s)``, ``y = c x + d u(t - delay_s)``
    (see the module docstring): the fractional part of the delay by the modified z-transform.
    """
    t = 1.0 / sample_rate_hz
    # Round the delay to whole samples when it is within 1e-9 of one, so that a delay
    # given as 2/fs in decimal is not split into 1 sample + 0.99999999 T.
    ratio = delay_s / t
    if abs(ratio - round(ratio)) < 1e-9:
        ratio = float(round(ratio))
    k = int(np.floor(ratio))
    tau = (ratio - k) * t
    n = a.shape[0]
    if n == 0:
        phi = np.zeros((0, 0))
        g0 = g1 = np.zeros(0)
    elif tau == 0.0:
        phi, g0 = _phi_gamma(a, b, t)
        g1 = np.zeros(n)
    else:
        phi, _ = _phi_gamma(a, b, t)
        phi_r, g0 = _phi_gamma(a, b, t - tau)
        _, gam_tau = _phi_gamma(a, b, tau)
        g1 = phi_r @ gam_tau
    # The feedthrough sees u((kT) - delay): u[k-d] for tau == 0, else u[k-d-1].
    d0, d1 = (d, 0.0) if tau == 0.0 else (0.0, d)
    return DiscreteSS(phi=phi, g0=g0, g1=g1, c=np.asarray(c, float), d0=d0, d1=d1,
                      delay_samples=k, sample_rate_hz=float(sample_rate_hz))


@dataclass(frozen=True)
class Mode:
    """One lightly damped mode ``(gain wn^2 + velocity_gain wn s) / (s^2 + 2 zeta wn s + wn^2)``.

    Parameters
    ----------
    frequency_hz : float
        Undamped natural frequency ``wn / 2 pi``, Hz (> 0).
    damping : float
        Damping ratio ``zeta``, 0 < zeta < 1.
    gain : float
        Static gain of the mode (its residue's sign included), output unit per input unit.
    velocity_gain : float
        Gain of the mode's ``s`` term at ``wn`` (a residue with a phase; 0 for a plain
        mode).
    """

    frequency_hz: float
    damping: float
    gain: float = 1.0
    velocity_gain: float = 0.0

    def __post_init__(self) -> None:
        if not (self.frequency_hz > 0 and np.isfinite(self.frequency_hz)):
            raise ConfigError(f"frequency_hz = {self.frequency_hz!r}: must be a number > 0 (Hz)")
        if not (0 < self.damping < 1):
            raise ConfigError(f"damping = {self.damping!r}: must be > 0 and < 1 (a stable, "
                              "oscillating mode)")
        for name in ("gain", "velocity_gain"):
            if not np.isfinite(getattr(self, name)):
                raise ConfigError(f"{name} = {getattr(self, name)!r}: must be a finite number")


@dataclass(frozen=True)
class ModalSystem:
    """A sum of modes, first-order lags and a feedthrough: the form of a structure's FRF.

    ``H(s) = (sum_modes + sum_k g_k w_k / (s + w_k) + direct) exp(-s delay_s)``. Simulated
    from its block-diagonal state space, which stays well conditioned for many modes over
    many decades (the coefficients of one polynomial of degree 12 over three decades span
    60 orders of magnitude; the controller form of such a polynomial is not simulable).

    Parameters
    ----------
    modes : tuple of Mode
    lags : tuple of (corner_hz, gain)
        Real poles at ``-2 pi corner_hz`` with static gain ``gain``.
    direct : float
        Feedthrough.
    delay_s : float
        Pure delay, s.
    """

    modes: tuple[Mode, ...] = ()
    lags: tuple[tuple[float, float], ...] = ()
    direct: float = 0.0
    delay_s: float = 0.0

    def __post_init__(self) -> None:
        if not self.modes and not self.lags and self.direct == 0.0:
            raise ConfigError("modes: a modal system needs at least one mode, lag or a "
                              "non-zero direct term")
        for corner, gain in self.lags:
            if not (corner > 0 and np.isfinite(corner)) or not np.isfinite(gain):
                raise ConfigError(f"lags: corner_hz = {corner!r}, gain = {gain!r}: the corner "
                                  "must be a number > 0 (Hz) and the gain finite")
        if not (self.delay_s >= 0 and np.isfinite(self.delay_s)):
            raise ConfigError(f"delay_s = {self.delay_s!r}: must be a number >= 0 (s)")

    def state_space(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """``(A, b, c, d)``: one balanced 2x2 block per mode, one state per lag."""
        n = 2 * len(self.modes) + len(self.lags)
        a = np.zeros((n, n))
        b = np.zeros(n)
        c = np.zeros(n)
        for i, m in enumerate(self.modes):
            w = 2.0 * np.pi * m.frequency_hz
            k = 2 * i
            # x1' = w x2, x2' = -w x1 - 2 zeta w x2 + w u: x1 = w^2 u / den, x2 = w s u / den
            a[k, k + 1] = w
            a[k + 1, k] = -w
            a[k + 1, k + 1] = -2.0 * m.damping * w
            b[k + 1] = w
            c[k] = m.gain
            c[k + 1] = m.velocity_gain
        for j, (corner, gain) in enumerate(self.lags):
            w = 2.0 * np.pi * corner
            k = 2 * len(self.modes) + j
            a[k, k] = -w
            b[k] = w
            c[k] = gain
        return a, b, c, float(self.direct)

    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.state_space()[0])

    def is_stable(self) -> bool:
        return True   # every mode is damped and every lag's corner positive

    def freqresp(self, frequency_hz) -> np.ndarray:
        """Complex response of the continuous system at ``frequency_hz`` (array, Hz)."""
        s = 2j * np.pi * np.asarray(frequency_hz, dtype=float)
        h = np.full(s.shape, complex(self.direct))
        for m in self.modes:
            w = 2.0 * np.pi * m.frequency_hz
            h += (m.gain * w * w + m.velocity_gain * w * s) / (s * s + 2 * m.damping * w * s
                                                               + w * w)
        for corner, gain in self.lags:
            w = 2.0 * np.pi * corner
            h += gain * w / (s + w)
        return h * np.exp(-s * self.delay_s)

    def discretise(self, sample_rate_hz: float) -> "DiscreteSS":
        """Exact ZOH discretisation at ``sample_rate_hz``, delay included."""
        a, b, c, d = self.state_space()
        return zoh_state_space(a, b, c, d, self.delay_s, sample_rate_hz)

    def transfer_function(self) -> TransferFunction:
        """The same system as one ratio of polynomials (ill conditioned for many modes over
        decades: for predictions of small systems)."""
        from sinelab.instruments.signal_np import ss2tf

        a, b, c, d = self.state_space()
        num, den = ss2tf(a, b, c, d)
        return TransferFunction(tuple(num[0]), tuple(den), self.delay_s)

    def describe(self) -> dict:
        return {"modes": [{"frequency_hz": m.frequency_hz, "damping": m.damping,
                           "gain": m.gain, "velocity_gain": m.velocity_gain}
                          for m in self.modes],
                "lags": [{"corner_hz": c, "gain": g} for c, g in self.lags],
                "direct": self.direct, "delay_s": self.delay_s}


@dataclass(frozen=True, eq=False)
class DiscreteSS:
    """Discrete SISO state space with a whole-sample input delay (see module docstring).

    ``x[k+1] = phi x + g0 u[k-d] + g1 u[k-d-1]``, ``y[k] = c x + d0 u[k-d] + d1 u[k-d-1]``.
    """

    phi: np.ndarray
    g0: np.ndarray
    g1: np.ndarray
    c: np.ndarray
    d0: float
    d1: float
    delay_samples: int
    sample_rate_hz: float

    @property
    def order(self) -> int:
        return self.phi.shape[0]

    def freqresp(self, frequency_hz) -> np.ndarray:
        """Complex response ``H(exp(j 2 pi f / fs))`` at ``frequency_hz`` (array, Hz)."""
        f = np.atleast_1d(np.asarray(frequency_hz, dtype=float))
        z = np.exp(2j * np.pi * f / self.sample_rate_hz)
        n = self.order
        out = np.empty(f.shape, dtype=complex)
        eye = np.eye(n)
        for i, zi in enumerate(z):
            zinv = 1.0 / zi
            if n:
                x = np.linalg.solve(zi * eye - self.phi, self.g0 + self.g1 * zinv)
                h = self.c @ x
            else:
                h = 0.0
            out[i] = (h + self.d0 + self.d1 * zinv) * zinv ** self.delay_samples
        return out.reshape(np.shape(frequency_hz))


# -- discrete transfer functions for the loop simulator --------------------------------


@dataclass(frozen=True, eq=False)
class DiscreteTF:
    """A discrete SISO block as the loop simulator runs it: a cascade of second-order
    sections (transposed direct form II), then a delay of ``delay_samples`` samples.

    ``sos`` has shape (n_sections, 6): ``b0 b1 b2 1 a1 a2`` per row (scipy's layout).
    The cascade itself is proper (it may feed through); a strictly proper block is
    written with its leading ``z^-1`` moved into the delay, so the simulator can compute
    every delayed block's output before its input is known.
    """

    sos: np.ndarray
    delay_samples: int
    sample_rate_hz: float

    @classmethod
    def from_ba(cls, b, a, sample_rate_hz: float, delay_samples: int = 0) -> "DiscreteTF":
        """From polynomials in ``z^-1`` (``b[0] + b[1] z^-1 + ...``)."""
        from sinelab.instruments.signal_np import tf2sos

        b = np.atleast_1d(np.asarray(b, dtype=float))
        a = np.atleast_1d(np.asarray(a, dtype=float))
        b = b / a[0]
        a = a / a[0]
        # move leading zeros of b (pure delays) into the delay line
        lead = 0
        while lead < b.size - 1 and b[lead] == 0.0:
            lead += 1
        b = b[lead:]
        n = max(b.size, a.size)
        b = np.concatenate((b, np.zeros(n - b.size)))
        a = np.concatenate((a, np.zeros(n - a.size)))
        if n == 1:
            sos = np.array([[b[0], 0.0, 0.0, 1.0, 0.0, 0.0]])
        else:
            sos = tf2sos(b, a)
        return cls(sos=np.ascontiguousarray(sos, dtype=float),
                   delay_samples=int(delay_samples) + lead, sample_rate_hz=float(sample_rate_hz))

    def freqresp(self, frequency_hz) -> np.ndarray:
        f = np.asarray(frequency_hz, dtype=float)
        z = np.exp(2j * np.pi * f / self.sample_rate_hz)
        zi = 1.0 / z
        h = np.ones(f.shape, dtype=complex)
        for b0, b1, b2, _, a1, a2 in self.sos:
            h *= (b0 + b1 * zi + b2 * zi * zi) / (1.0 + a1 * zi + a2 * zi * zi)
        return h * zi ** self.delay_samples


def discretise_tustin(tf: TransferFunction, sample_rate_hz: float,
                      prewarp_hz: float | None = None) -> DiscreteTF:
    """Bilinear (Tustin) discretisation, as a controller runs on a microcontroller.

    ``s = K (1 - z^-1)/(1 + z^-1)`` with ``K = 2 fs``, or, prewarped to be exact at
    ``prewarp_hz``, ``K = w_p / tan(w_p / (2 fs))``. A delay of the continuous block must
    be a whole number of samples (it becomes ``z^-d``).
    """
    from sinelab.instruments.signal_np import bilinear_zpk, tf2zpk, zpk2sos

    if prewarp_hz is None:
        k = 2.0 * sample_rate_hz
    else:
        wp = 2.0 * np.pi * prewarp_hz
        if not (0 < prewarp_hz < sample_rate_hz / 2):
            raise ConfigError(f"prewarp_hz = {prewarp_hz!r}: must be > 0 and below Nyquist")
        k = wp / np.tan(wp / (2.0 * sample_rate_hz))
    ratio = tf.delay_s * sample_rate_hz
    d = int(round(ratio))
    if abs(ratio - d) > 1e-9:
        raise ConfigError(
            f"delay_s = {tf.delay_s!r}: a Tustin block's delay must be a whole number of "
            f"samples (1/{sample_rate_hz:g} s); use a zoh block for fractional delays"
        )
    z, p, g = tf2zpk(tf.numerator, tf.denominator)
    zd, pd, gd = bilinear_zpk(z, p, g, k / 2.0)
    sos = zpk2sos(zd, pd, gd) if len(pd) else np.array([[gd, 0, 0, 1, 0, 0]], float)
    return DiscreteTF(sos=np.ascontiguousarray(sos, float), delay_samples=d,
                      sample_rate_hz=float(sample_rate_hz))


def discretise_zoh(tf: TransferFunction, sample_rate_hz: float) -> DiscreteTF:
    """Exact ZOH discretisation (fractional delay included, see the module docstring) as a
    cascade of sections and a delay line."""
    from sinelab.instruments.signal_np import ss2tf

    m = tf.discretise(sample_rate_hz)
    n = m.order
    if n == 0:
        b = np.array([m.d0, m.d1])
        return DiscreteTF.from_ba(b, [1.0], sample_rate_hz, m.delay_samples)
    # augment the state with u[k-1] (for Gamma1): x' = [x; u_prev]
    a = np.zeros((n + 1, n + 1))
    a[:n, :n] = m.phi
    a[:n, n] = m.g1
    bb = np.zeros((n + 1, 1))
    bb[:n, 0] = m.g0
    bb[n, 0] = 1.0
    c = np.concatenate((m.c, [m.d1]))[None, :]
    num, den = ss2tf(a, bb, c, np.array([[m.d0]]))
    # ss2tf gives polynomials in z (descending); as polynomials in z^-1 they are the same
    # coefficient lists (both of degree n + 1)
    return DiscreteTF.from_ba(num[0], den, sample_rate_hz, m.delay_samples)


# -- static nonlinearities ------------------------------------------------------------


class Nonlinearity:
    """A static (memoryless, or with relay memory) nonlinearity ``w = phi(x)``.

    Subclasses give ``phi`` (vectorised), the closed-form describing function
    ``describing_function(a)`` (the complex gain of the fundamental for ``x = a sin wt``),
    and ``kernel()``: a code and four parameters for the compiled simulator.
    """

    code: int = -1
    name: str = ""

    @property
    def linear(self) -> bool:
        """Whether ``phi`` is a plain gain for these parameters (a loop with it is LTI)."""
        return False

    def phi(self, x):
        raise TypeError(f"{type(self).__name__} does not define phi")

    def describing_function(self, amplitude):
        raise TypeError(f"{type(self).__name__} does not define a describing function")

    def kernel(self) -> tuple[int, np.ndarray]:
        raise TypeError(f"{type(self).__name__} cannot be simulated")

    def describe(self) -> dict:
        return {"kind": self.name, **{k: v for k, v in vars(self).items() if not k.startswith("_")}}


def _positive(name, value, allow_zero=True):
    ok = value >= 0 if allow_zero else value > 0
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not ok or not np.isfinite(value):
        raise ConfigError(f"nonlinearity.{name} = {value!r}: must be a number "
                          f"{'>= 0' if allow_zero else '> 0'}")
    return float(value)


class DeadZone(Nonlinearity):
    """Dead zone with gain limit: ``phi = 0`` for ``|x| <= delta``, else
    ``alpha (x - delta sign x)`` (the paper's variable gain, eqs. 5-7)."""

    code = 0
    name = "deadzone"

    def __init__(self, alpha: float, delta: float):
        self.alpha = _positive("alpha", alpha)
        self.delta = _positive("delta", delta)

    @property
    def linear(self) -> bool:
        return self.alpha == 0 or self.delta == 0   # phi = 0, or phi = alpha x

    def phi(self, x):
        x = np.asarray(x, dtype=float)
        return self.alpha * np.sign(x) * np.maximum(np.abs(x) - self.delta, 0.0)

    def describing_function(self, amplitude):
        """``alpha [1 - (2/pi)(asin(d/a) + (d/a) sqrt(1 - (d/a)^2))]`` for ``a > delta``, 0
        below (eq. 10)."""
        a = np.asarray(amplitude, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.clip(self.delta / a, 0.0, 1.0)
        d = self.alpha * (1.0 - (2.0 / np.pi) * (np.arcsin(r) + r * np.sqrt(1.0 - r * r)))
        return np.where(a > self.delta, d, 0.0) + 0j

    def kernel(self):
        return self.code, np.array([self.alpha, self.delta, 0.0, 0.0])


class Saturation(Nonlinearity):
    """Saturating gain: ``phi = clip(alpha x, -limit, limit)``."""

    code = 1
    name = "saturation"

    def __init__(self, alpha: float, limit: float):
        self.alpha = _positive("alpha", alpha, allow_zero=False)
        self.limit = _positive("limit", limit, allow_zero=False)

    def phi(self, x):
        return np.clip(self.alpha * np.asarray(x, dtype=float), -self.limit, self.limit)

    def describing_function(self, amplitude):
        a = np.asarray(amplitude, dtype=float)
        xs = self.limit / self.alpha
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.clip(xs / a, 0.0, 1.0)
        d = (2.0 * self.alpha / np.pi) * (np.arcsin(r) + r * np.sqrt(1.0 - r * r))
        return np.where(a <= xs, self.alpha, d) + 0j

    def kernel(self):
        return self.code, np.array([self.alpha, self.limit, 0.0, 0.0])


class Relay(Nonlinearity):
    """Relay of output ``±amplitude``, switching at ``±hysteresis`` (0: ideal relay).

    With hysteresis the output keeps its sign until the input crosses the opposite
    threshold, so the describing function is complex (a lag).
    """

    code = 2
    name = "relay"

    def __init__(self, amplitude: float, hysteresis: float = 0.0):
        self.amplitude = _positive("amplitude", amplitude, allow_zero=False)
        self.hysteresis = _positive("hysteresis", hysteresis)

    def phi(self, x, state: float = 1.0):
        """Sample by sample (the relay has memory); ``state`` is the initial output sign."""
        x = np.atleast_1d(np.asarray(x, dtype=float))
        out = np.empty_like(x)
        s = 1.0 if state >= 0 else -1.0
        h = self.hysteresis
        for i, v in enumerate(x):
            if v > h:
                s = 1.0
            elif v < -h:
                s = -1.0
            elif h == 0.0 and v == 0.0:
                s = 0.0 if h == 0.0 else s
            out[i] = self.amplitude * s
        return out

    def describing_function(self, amplitude):
        """``(4 M / (pi a)) (sqrt(1 - (h/a)^2) - j h/a)`` for ``a > h``, 0 below."""
        a = np.asarray(amplitude, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.clip(self.hysteresis / a, 0.0, 1.0)
            d = 4.0 * self.amplitude / (np.pi * a) * (np.sqrt(1.0 - r * r) - 1j * r)
        return np.where(a > self.hysteresis, d, 0.0 + 0j)

    def kernel(self):
        return self.code, np.array([self.amplitude, self.hysteresis, 0.0, 0.0])


NONLINEARITIES = {"deadzone": DeadZone, "saturation": Saturation, "relay": Relay}


def nonlinearity_from_config(table) -> Nonlinearity:
    """``{kind = "deadzone", alpha = 10, delta = 2e-8}`` and the like."""
    from sinelab.data.validate import Section

    sec = Section(table, "instrument.nonlinearity")
    kind = sec.string("kind", choices=tuple(NONLINEARITIES))
    if kind == "deadzone":
        nl = DeadZone(sec.number("alpha", ge=0), sec.number("delta", ge=0))
    elif kind == "saturation":
        nl = Saturation(sec.number("alpha", gt=0), sec.number("limit", gt=0))
    else:
        nl = Relay(sec.number("amplitude", gt=0), sec.number("hysteresis", 0.0, ge=0))
    sec.raw("input")
    sec.raw("output")
    sec.finish()
    return nl
