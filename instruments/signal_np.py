"""The few ``scipy.signal`` / ``scipy.linalg`` routines the simulators need, in numpy.

``import scipy.signal`` costs about 0.75 s (2 s under load) on this machine, more than a
whole short simulated sweep, and every campaign, worker and CLI call that builds a
simulated instrument paid it (``scipy.linalg`` alone 0.25 s). These are the
single-input single-output cases of scipy's algorithms (controller canonical form,
``poly`` of the state matrix, the bilinear map of zeros and poles, scipy's "nearest"
pairing of zeros and poles into second-order sections), the scaling-and-squaring
matrix exponential, the first-order-hold discretisation of ``cont2discrete`` and the Kaiser
window's ``beta``; ``tests/instruments/test_signal_np.py`` and
``tests/instruments/test_lti_analog.py`` check them against scipy itself.
"""

from __future__ import annotations

import numpy as np


def _normalize(num, den) -> tuple[np.ndarray, np.ndarray]:
    num = np.trim_zeros(np.atleast_1d(np.asarray(num, dtype=float)), "f")
    den = np.trim_zeros(np.atleast_1d(np.asarray(den, dtype=float)), "f")
    if den.size == 0:
        raise ValueError("denominator must have at least one nonzero coefficient")
    if num.size == 0:
        num = np.zeros(1)
    return num / den[0], den / den[0]


def tf2ss(num, den) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Controller canonical form ``(A, B, C, D)`` of ``num(s)/den(s)`` (as scipy)."""
    num, den = _normalize(num, den)
    k = den.size
    if num.size > k:
        raise ValueError("improper transfer function: numerator longer than denominator")
    num = np.concatenate((np.zeros(k - num.size), num))
    d = np.array([[num[0]]])
    if k == 1:
        return np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), d
    a = np.vstack((-den[None, 1:], np.eye(k - 2, k - 1)))
    b = np.eye(k - 1, 1)
    c = (num[1:] - num[0] * den[1:])[None, :]
    return a, b, c, d


def ss2tf(a, b, c, d) -> tuple[np.ndarray, np.ndarray]:
    """``(num[None, :], den)`` of a single-input single-output state-space model."""
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.asarray(b, dtype=float).reshape(-1, 1)
    c = np.asarray(c, dtype=float).reshape(1, -1)
    d = float(np.asarray(d, dtype=float).reshape(-1)[0])
    den = np.poly(a)
    num = np.poly(a - b @ c) + (d - 1.0) * den
    return num[None, :], den


def tf2zpk(num, den) -> tuple[np.ndarray, np.ndarray, float]:
    num, den = _normalize(num, den)
    k = float(num[0])
    return np.roots(num / num[0]), np.roots(den), k


def bilinear_zpk(z, p, k: float, fs: float) -> tuple[np.ndarray, np.ndarray, float]:
    """``s = 2 fs (z - 1)/(z + 1)`` applied to zeros, poles and gain (as scipy)."""
    z = np.atleast_1d(np.asarray(z, dtype=complex))
    p = np.atleast_1d(np.asarray(p, dtype=complex))
    degree = p.size - z.size
    if degree < 0:
        raise ValueError("improper transfer function: more zeros than poles")
    fs2 = 2.0 * fs
    zz = np.concatenate(((fs2 + z) / (fs2 - z), -np.ones(degree)))
    pz = (fs2 + p) / (fs2 - p)
    return zz, pz, float(k * np.real(np.prod(fs2 - z) / np.prod(fs2 - p)))


def _cplxreal(z, tol=None) -> tuple[np.ndarray, np.ndarray]:
    """Complex roots (one of each conjugate pair, averaged) and real roots, sorted."""
    z = np.atleast_1d(np.asarray(z, dtype=complex))
    if z.size == 0:
        return z, z.real
    tol = 100 * np.finfo(float).eps if tol is None else tol
    z = z[np.lexsort((abs(z.imag), z.real))]
    real = abs(z.imag) <= tol * abs(z)
    zr = z[real].real
    if real.all():
        return np.array([], dtype=complex), zr
    z = z[~real]
    zp, zn = z[z.imag > 0], z[z.imag < 0]
    if zp.size != zn.size:
        raise ValueError("complex root without its conjugate")
    same = np.diff(zp.real) <= tol * abs(zp[:-1])
    diffs = np.diff(np.concatenate(([0], same, [0])))
    for start, stop in zip(np.nonzero(diffs > 0)[0], np.nonzero(diffs < 0)[0] + 1):
        for chunk in (zp[start:stop], zn[start:stop]):
            chunk[...] = chunk[np.lexsort([abs(chunk.imag)])]
    if np.any(abs(zp - zn.conj()) > tol * abs(zn)):
        raise ValueError("complex root without its conjugate")
    return (zp + zn.conj()) / 2, zr


def _nearest(fro: np.ndarray, to: complex, which: str) -> int:
    order = np.argsort(np.abs(fro - to))
    if which == "any":
        return int(order[0])
    mask = np.isreal(fro[order])
    if which == "complex":
        mask = ~mask
    return int(order[np.nonzero(mask)[0][0]])


def _section(z, p) -> np.ndarray:
    sos = np.zeros(6)
    b = np.real_if_close(np.poly(z)) if len(z) else np.ones(1)
    a = np.real_if_close(np.poly(p)) if len(p) else np.ones(1)
    sos[3 - len(b):3] = np.real(b)
    sos[6 - len(a):6] = np.real(a)
    return sos


def zpk2sos(z, p, k: float) -> np.ndarray:
    """Digital second-order sections, scipy's "nearest" pairing: the pole closest to the
    unit circle goes last, with the zeros nearest to it."""
    z = np.atleast_1d(np.asarray(z, dtype=complex))
    p = np.atleast_1d(np.asarray(p, dtype=complex))
    if z.size == p.size == 0:
        return np.array([[k, 0.0, 0.0, 1.0, 0.0, 0.0]])
    p = np.concatenate((p, np.zeros(max(z.size - p.size, 0))))
    z = np.concatenate((z, np.zeros(max(p.size - z.size, 0))))
    n_sections = (p.size + 1) // 2
    if p.size % 2 == 1:
        p = np.concatenate((p, [0.0]))
        z = np.concatenate((z, [0.0]))
    z = np.concatenate(_cplxreal(z))
    p = np.concatenate(_cplxreal(p))

    def worst(v):
        return int(np.argmin(np.abs(1 - np.abs(v))))

    sos = np.zeros((n_sections, 6))
    for si in range(n_sections - 1, -1, -1):
        i = worst(p)
        p1 = p[i]
        p = np.delete(p, i)
        if np.isreal(p1) and np.isreal(p).sum() == 0:
            j = _nearest(z, p1, "real")
            z1 = z[j]
            z = np.delete(z, j)
            sos[si] = _section([z1, 0], [p1, 0])
        elif (len(p) + 1 == len(z) and not np.isreal(p1) and np.isreal(p).sum() == 1
              and np.isreal(z).sum() == 1):
            j = _nearest(z, p1, "complex")
            z1 = z[j]
            z = np.delete(z, j)
            sos[si] = _section([z1, z1.conj()], [p1, p1.conj()])
        else:
            if np.isreal(p1):
                reals = np.flatnonzero(np.isreal(p))
                i2 = reals[worst(p[reals])]
                p2 = p[i2]
                p = np.delete(p, i2)
            else:
                p2 = p1.conj()
            if len(z):
                j = _nearest(z, p1, "any")
                z1 = z[j]
                z = np.delete(z, j)
                if not np.isreal(z1):
                    sos[si] = _section([z1, z1.conj()], [p1, p2])
                elif len(z):
                    j = _nearest(z, p1, "real")
                    z2 = z[j]
                    z = np.delete(z, j)
                    sos[si] = _section([z1, z2], [p1, p2])
                else:
                    sos[si] = _section([z1], [p1, p2])
            else:
                sos[si] = _section([], [p1, p2])
    sos[0, :3] *= k
    return sos


def tf2sos(num, den) -> np.ndarray:
    return zpk2sos(*tf2zpk(num, den))


_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0,
           1187353796428800.0, 129060195264000.0, 10559470521600.0, 670442572800.0,
           33522128640.0, 1323241920.0, 40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


def expm(a) -> np.ndarray:
    """Matrix exponential: Higham's scaling and squaring with the [13/13] Padé
    approximant (N. J. Higham, SIAM J. Matrix Anal. Appl. 26 (2005) 1179-1193), backward
    error below double precision's unit roundoff for any matrix."""
    a = np.asarray(a, dtype=float)
    n = a.shape[0]
    if n == 0:
        return a.copy()
    def norm1(m):
        return float(np.max(np.sum(np.abs(m), axis=0)))

    # The scaling follows ||A^k||^(1/k) (k = 8, 10; exact, the matrices are small)
    # instead of ||A||: a badly scaled A (a companion matrix with coefficients up to
    # w^n) is not scaled and squared far more often than its spectrum needs (Al-Mohy &
    # Higham, SIAM J. Matrix Anal. Appl. 31 (2009) 970-989).
    a2 = a @ a
    a4 = a2 @ a2
    a8 = a4 @ a4
    eta = max(norm1(a8) ** (1 / 8), norm1(a8 @ a2) ** (1 / 10))
    s = max(0, int(np.ceil(np.log2(eta / _THETA13)))) if eta > 0 else 0
    if s:
        a, a2, a4 = a / 2.0 ** s, a2 / 4.0 ** s, a4 / 16.0 ** s
    b = _PADE13
    eye = np.eye(n)
    a6 = a4 @ a2
    u = a @ (a6 @ (b[13] * a6 + b[11] * a4 + b[9] * a2) + b[7] * a6 + b[5] * a4
             + b[3] * a2 + b[1] * eye)
    v = a6 @ (b[12] * a6 + b[10] * a4 + b[8] * a2) + b[6] * a6 + b[4] * a4 + b[2] * a2 \
        + b[0] * eye
    r = np.linalg.solve(v - u, v + u)
    for _ in range(s):
        r = r @ r
    return r


def cont2discrete_foh(a, b, c, d: float, dt: float):
    """First-order-hold (triangle-hold) discretisation of ``x' = A x + b u``, ``y = c x + d u``
    at step ``dt``: scipy's ``cont2discrete(..., method="foh")`` for one input and one
    output. Returns ``(Ad, bd, c, dd)`` of ``x[k+1] = Ad x[k] + bd u[k]``, ``y[k] = c x[k] +
    dd u[k]``, exact for an input that is linear between the samples (Franklin, Powell &
    Workman, *Digital Control of Dynamic Systems*, §6.3.2)."""
    a = np.atleast_2d(np.asarray(a, dtype=float))
    b = np.asarray(b, dtype=float).reshape(-1)
    c = np.asarray(c, dtype=float).reshape(-1)
    n = a.shape[0]
    em = np.zeros((n + 2, n + 2))
    em[:n, :n] = a * dt
    em[:n, n] = b * dt
    em[n, n + 1] = 1.0
    ms = expm(em)
    ms11, ms12, ms13 = ms[:n, :n], ms[:n, n], ms[:n, n + 1]
    return ms11, ms12 - ms13 + ms11 @ ms13, c, float(d) + float(c @ ms13)


def kaiser_beta(attenuation_db: float) -> float:
    """Kaiser's window parameter for a stopband ``attenuation_db`` down (scipy's
    ``signal.kaiser_beta``)."""
    a = float(attenuation_db)
    if a > 50:
        return 0.1102 * (a - 8.7)
    if a > 21:
        return 0.5842 * (a - 21) ** 0.4 + 0.07886 * (a - 21)
    return 0.0
