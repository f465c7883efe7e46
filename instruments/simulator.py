"""Compiled sample-by-sample simulation kernels (numba, ``cache=True``).

No Python runs inside the per-sample loops. State arrays are updated in place, so a
simulation continues exactly where the previous block stopped (the streaming protocol).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def ss_siso_run(phi, g0, g1, c, d0, d1, x, u0, u1, y):  # pragma: no cover - compiled
    """Run a discrete SISO state-space model over one block.

    ``x[k+1] = phi x[k] + g0 u0[k] + g1 u1[k]``, ``y[k] = c x[k] + d0 u0[k] + d1 u1[k]``.

    Parameters
    ----------
    phi : ndarray, shape (n, n)
    g0, g1, c : ndarray, shape (n,)
    d0, d1 : float
    x : ndarray, shape (n,)
        State at the start of the block; overwritten with the state after it.
    u0, u1 : ndarray, shape (N,)
        The two input sequences (the current and the one-sample-older delayed input).
    y : ndarray, shape (N,)
        Output, written in place.
    """
    n = x.shape[0]
    xn = np.empty(n)
    for k in range(u0.shape[0]):
        a = u0[k]
        b = u1[k]
        acc = d0 * a + d1 * b
        for i in range(n):
            acc += c[i] * x[i]
        y[k] = acc
        for i in range(n):
            s = g0[i] * a + g1[i] * b
            for j in range(n):
                s += phi[i, j] * x[j]
            xn[i] = s
        for i in range(n):
            x[i] = xn[i]
