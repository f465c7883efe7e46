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


@njit(cache=True, nogil=True)
def loop_run(n, ops, s,
             sos, zst, blk_sec0, blk_nsec, blk_in, blk_delay, dbuf, blk_d0, dptr,
             term0, nterm, term_sig, term_coef,
             nl_code, nl_par, nl_in, nl_state,
             post_limit, limit_count,
             in_sig, exc, noise, gate,
             alarm_sig, alarm_thr, alarm_count,
             upd_blocks, rec_sig, rec):  # pragma: no cover - compiled
    """Run a compiled Lur'e loop for ``n`` samples (see :class:`sinelab.instruments.loop.Program`).

    Per sample: write the external inputs, execute ``ops`` in order. Each op produces one
    signal; its row is ``kind, index, output signal, noise row, gate row, limited``, kinds
    0 = delayed block output from its delay line, 1 = feed-through block computed now,
    2 = summing junction, 3 = the nonlinearity. The produced signal is post-processed (add
    noise, apply a gate mask, clip at its limit and count; -1/0 = none). Then count alarms,
    record (``rec`` is (n_record, n)), and advance every delayed block with its now known
    input. All state arrays are updated in place, so the next call continues exactly.
    """
    n_in = in_sig.shape[0]
    n_ops = ops.shape[0]
    n_alarm = alarm_sig.shape[0]
    n_rec = rec_sig.shape[0]
    n_upd = upd_blocks.shape[0]
    for k in range(n):
        for j in range(n_in):
            s[in_sig[j]] = exc[j, k]
        for o in range(n_ops):
            kind = ops[o, 0]
            idx = ops[o, 1]
            out = ops[o, 2]
            if kind == 0:
                y = dbuf[blk_d0[idx] + dptr[idx]]
            elif kind == 1:
                y = s[blk_in[idx]]
                for q in range(blk_sec0[idx], blk_sec0[idx] + blk_nsec[idx]):
                    x = y
                    y = sos[q, 0] * x + zst[q, 0]
                    zst[q, 0] = sos[q, 1] * x - sos[q, 3] * y + zst[q, 1]
                    zst[q, 1] = sos[q, 2] * x - sos[q, 4] * y
            elif kind == 2:
                y = 0.0
                for t in range(term0[idx], term0[idx] + nterm[idx]):
                    y += term_coef[t] * s[term_sig[t]]
            else:
                x = s[nl_in]
                if nl_code == 0:      # dead zone with gain limit
                    if x > nl_par[1]:
                        y = nl_par[0] * (x - nl_par[1])
                    elif x < -nl_par[1]:
                        y = nl_par[0] * (x + nl_par[1])
                    else:
                        y = 0.0
                elif nl_code == 1:    # saturation
                    y = nl_par[0] * x
                    if y > nl_par[1]:
                        y = nl_par[1]
                    elif y < -nl_par[1]:
                        y = -nl_par[1]
                else:                 # relay with hysteresis (state: last sign)
                    if x > nl_par[1]:
                        nl_state[0] = 1.0
                    elif x < -nl_par[1]:
                        nl_state[0] = -1.0
                    y = nl_par[0] * nl_state[0]
            if ops[o, 3] >= 0:
                y += noise[ops[o, 3], k]
            if ops[o, 4] >= 0:
                y *= gate[ops[o, 4], k]
            if ops[o, 5]:
                lim = post_limit[out]
                if y > lim:
                    y = lim
                    limit_count[out] += 1
                elif y < -lim:
                    y = -lim
                    limit_count[out] += 1
            s[out] = y
        for a in range(n_alarm):
            if abs(s[alarm_sig[a]]) > alarm_thr[a]:
                alarm_count[a] += 1
        for r in range(n_rec):
            rec[r, k] = s[rec_sig[r]]
        for u in range(n_upd):
            b = upd_blocks[u]
            y = s[blk_in[b]]
            for q in range(blk_sec0[b], blk_sec0[b] + blk_nsec[b]):
                x = y
                y = sos[q, 0] * x + zst[q, 0]
                zst[q, 0] = sos[q, 1] * x - sos[q, 3] * y + zst[q, 1]
                zst[q, 1] = sos[q, 2] * x - sos[q, 4] * y
            dbuf[blk_d0[b] + dptr[b]] = y
            dptr[b] += 1
            if dptr[b] == blk_delay[b]:
                dptr[b] = 0




#: samples per chunk of :func:`lifted_run` (its FIR work arrays)
LIFTED_CHUNK = 4096


@njit(cache=True, nogil=True)
def lifted_run(phi, gam, ct, beta, s, u_ext, first, lag, y):  # pragma: no cover - compiled
    """Run a state space whose input enters through FIR filters (a lifted multirate chain).

    With ``w[k] = u_ext[first + k]`` (so ``w[k - i]`` for ``i <= first`` is the history
    before the block)::

        y[k]   = ct s[k] + sum_i beta[i] w[k - i]
        s[k+1] = phi s[k] + sum_j gam[j] w[k - lag - j]

    The FIR sums, which do not depend on the state, are formed first for a chunk of
    :data:`LIFTED_CHUNK` samples (loops over samples innermost, so they vectorise), in
    the same order for every sample: the result does not depend on how the input is cut
    into blocks.

    Parameters
    ----------
    phi : ndarray, shape (n, n)
    gam : ndarray, shape (J, n)
    ct : ndarray, shape (n,)
    beta : ndarray, shape (I,)
    s : ndarray, shape (n,)
        State at the start of the block; overwritten with the state after it.
    u_ext : ndarray, shape (first + N,)
        The input history, then the block.
    first, lag : int
        ``u_ext`` index of the block's first input; the state's input lag.
    y : ndarray, shape (N,)
        Output, written in place.
    """
    n = s.shape[0]
    nj = gam.shape[0]
    ni = beta.shape[0]
    total = y.shape[0]
    chunk = LIFTED_CHUNK
    fir = np.empty(chunk)
    force = np.empty((n, chunk))
    sn = np.empty(n)
    for k0 in range(0, total, chunk):
        m = min(chunk, total - k0)
        b0 = first + k0
        # (slices, so that the inner loops index from 0 and vectorise)
        for k in range(m):
            fir[k] = 0.0
        for i in range(ni):
            c = beta[i]
            seg = u_ext[b0 - i:b0 - i + m]
            for k in range(m):
                fir[k] += c * seg[k]
        for r in range(n):
            row = force[r]
            for k in range(m):
                row[k] = 0.0
            for j in range(nj):
                c = gam[j, r]
                seg = u_ext[b0 - lag - j:b0 - lag - j + m]
                for k in range(m):
                    row[k] += c * seg[k]
        for k in range(m):
            acc = 0.0
            for i in range(n):
                acc += ct[i] * s[i]
            y[k0 + k] = acc + fir[k]
            for i in range(n):
                v = force[i, k]
                for j in range(n):
                    v += phi[i, j] * s[j]
                sn[i] = v
            for i in range(n):
                s[i] = sn[i]
