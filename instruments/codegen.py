"""Loop-specific simulation kernels, generated from a compiled loop's structure.

The generic kernel :func:`sinelab.instruments.simulator.loop_run` interprets the loop's
op list every sample, reading signals and filter states from arrays. For a given loop
*structure* (the op order, sections per block, junction terms, which signals carry
noise, gates, limits, alarms, what is recorded) this module writes the same computation as
straight-line Python, with every signal and filter state a local variable, and compiles it
with numba. Coefficients stay arguments, so one compiled kernel serves every parameter
set of that structure (the drive at any alpha, delta, noise level).

The arithmetic is the generic kernel's, operation for operation (no fastmath), so both
produce identical samples; the tests check that. Generated modules are written (atomically,
:func:`sinelab.data.atomic.write_atomically`) to a cache folder, :func:`cache_dir`
(``$SINELAB_CACHE/kernels``, else ``kernels`` in the user cache folder of platformdirs:
``$XDG_CACHE_HOME/sinelab`` or ``~/.cache/sinelab`` on Linux), named by a hash of the
structure, so numba's on-disk cache (``cache=True``) compiles each structure once per
machine.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from pathlib import Path

import numpy as np
import platformdirs

from sinelab.data.atomic import write_atomically

#: the kernels compiled in this process, by structure hash. A process-wide cache of code,
#: not per-run state: a kernel depends only on the loop's structure (coefficients and
#: states are arguments), so every run of that structure may share it.
_LOADED: dict[str, object] = {}


def cache_dir() -> Path:
    """The folder of the generated kernel modules, read from the environment at each call:
    ``$SINELAB_CACHE/kernels`` when that is set, else ``kernels`` under
    ``platformdirs.user_cache_dir("sinelab")`` (which honours ``$XDG_CACHE_HOME``)."""
    root = os.environ.get("SINELAB_CACHE")
    base = Path(root) if root else Path(platformdirs.user_cache_dir("sinelab", appauthor=False))
    return base / "kernels"


def structure(prog, gated: bool) -> tuple:
    """Everything about a compiled loop that shapes its kernel, except coefficients."""
    ops = prog.ops if gated else prog.ops_ungated
    return (tuple(map(tuple, ops.tolist())), tuple(prog.blk_sec0.tolist()),
            tuple(prog.blk_nsec.tolist()), tuple(prog.blk_in.tolist()),
            tuple(prog.blk_delay.tolist()), tuple(prog.blk_d0.tolist()),
            tuple(prog.term0.tolist()), tuple(prog.nterm.tolist()),
            tuple(prog.term_sig.tolist()), int(prog.nl_code), int(prog.nl_in),
            tuple(prog.in_sig.tolist()), tuple(prog.alarm_sig.tolist()),
            tuple(prog.upd_blocks.tolist()), tuple(prog.rec_sig.tolist()),
            len(prog.index), 2)  # trailing: generator version


def _source(prog, gated: bool, name: str) -> str:
    ops = (prog.ops if gated else prog.ops_ungated).tolist()
    nsec = int(prog.sos.shape[0])
    L = []
    w = L.append
    w("import numpy as np")
    w("from numba import njit")
    w("")
    w("")
    w("@njit(cache=True, nogil=True)")
    w(f"def {name}(n, sos, zst, dbuf, dptr, term_coef, nl_par, nl_state, post_limit,")
    w("        limit_count, exc, noise, gate, alarm_thr, alarm_count, rec):")
    # load coefficients and states into locals
    for q in range(nsec):
        w(f"    b0_{q} = sos[{q}, 0]; b1_{q} = sos[{q}, 1]; b2_{q} = sos[{q}, 2]; "
          f"a1_{q} = sos[{q}, 3]; a2_{q} = sos[{q}, 4]")
        w(f"    z1_{q} = zst[{q}, 0]; z2_{q} = zst[{q}, 1]")
    for t in range(len(prog.term_coef)):
        w(f"    tc_{t} = term_coef[{t}]")
    w("    nl0 = nl_par[0]; nl1 = nl_par[1]; nls = nl_state[0]")
    for b in range(len(prog.blk_delay)):
        if prog.blk_delay[b] >= 1:
            w(f"    p_{b} = dptr[{b}]")
    limited = sorted({op[2] for op in ops if op[5]})
    for sgn in limited:
        w(f"    lim_{sgn} = post_limit[{sgn}]; lc_{sgn} = 0")
    for a in range(len(prog.alarm_sig)):
        w(f"    thr_{a} = alarm_thr[{a}]; ac_{a} = 0")
    for sgn in range(len(prog.index)):
        w(f"    s{sgn} = 0.0")
    w("    for k in range(n):")
    I = "        "
    for j, sgn in enumerate(prog.in_sig.tolist()):
        w(f"{I}s{sgn} = exc[{j}, k]")

    def cascade(b, x):
        q0, nq = int(prog.blk_sec0[b]), int(prog.blk_nsec[b])
        w(f"{I}y = {x}")
        for q in range(q0, q0 + nq):
            w(f"{I}x = y")
            w(f"{I}y = b0_{q} * x + z1_{q}")
            w(f"{I}z1_{q} = b1_{q} * x - a1_{q} * y + z2_{q}")
            w(f"{I}z2_{q} = b2_{q} * x - a2_{q} * y")

    for kind, idx, out, noise_row, gate_row, lim in ops:
        if kind == 0:
            w(f"{I}y = dbuf[{int(prog.blk_d0[idx])} + p_{idx}]")
        elif kind == 1:
            cascade(idx, f"s{int(prog.blk_in[idx])}")
        elif kind == 2:
            t0, nt = int(prog.term0[idx]), int(prog.nterm[idx])
            w(f"{I}y = 0.0")
            for t in range(t0, t0 + nt):
                w(f"{I}y += tc_{t} * s{int(prog.term_sig[t])}")
        else:
            w(f"{I}x = s{int(prog.nl_in)}")
            if prog.nl_code == 0:
                w(f"{I}if x > nl1:")
                w(f"{I}    y = nl0 * (x - nl1)")
                w(f"{I}elif x < -nl1:")
                w(f"{I}    y = nl0 * (x + nl1)")
                w(f"{I}else:")
                w(f"{I}    y = 0.0")
            elif prog.nl_code == 1:
                w(f"{I}y = nl0 * x")
                w(f"{I}if y > nl1:")
                w(f"{I}    y = nl1")
                w(f"{I}elif y < -nl1:")
                w(f"{I}    y = -nl1")
            else:
                w(f"{I}if x > nl1:")
                w(f"{I}    nls = 1.0")
                w(f"{I}elif x < -nl1:")
                w(f"{I}    nls = -1.0")
                w(f"{I}y = nl0 * nls")
        if noise_row >= 0:
            w(f"{I}y += noise[{noise_row}, k]")
        if gate_row >= 0:
            w(f"{I}y *= gate[{gate_row}, k]")
        if lim:
            w(f"{I}if y > lim_{out}:")
            w(f"{I}    y = lim_{out}")
            w(f"{I}    lc_{out} += 1")
            w(f"{I}elif y < -lim_{out}:")
            w(f"{I}    y = -lim_{out}")
            w(f"{I}    lc_{out} += 1")
        w(f"{I}s{out} = y")
    for a, sgn in enumerate(prog.alarm_sig.tolist()):
        w(f"{I}if abs(s{sgn}) > thr_{a}:")
        w(f"{I}    ac_{a} += 1")
    for r, sgn in enumerate(prog.rec_sig.tolist()):
        w(f"{I}rec[{r}, k] = s{sgn}")
    for b in prog.upd_blocks.tolist():
        cascade(b, f"s{int(prog.blk_in[b])}")
        w(f"{I}dbuf[{int(prog.blk_d0[b])} + p_{b}] = y")
        w(f"{I}p_{b} += 1")
        w(f"{I}if p_{b} == {int(prog.blk_delay[b])}:")
        w(f"{I}    p_{b} = 0")
    # store the state back
    for q in range(nsec):
        w(f"    zst[{q}, 0] = z1_{q}; zst[{q}, 1] = z2_{q}")
    for b in range(len(prog.blk_delay)):
        if prog.blk_delay[b] >= 1:
            w(f"    dptr[{b}] = p_{b}")
    for sgn in limited:
        w(f"    limit_count[{sgn}] += lc_{sgn}")
    for a in range(len(prog.alarm_sig)):
        w(f"    alarm_count[{a}] += ac_{a}")
    w("    nl_state[0] = nls")
    w("")
    return "\n".join(L)


def kernel_for(prog, gated: bool):
    """The compiled kernel of ``prog``'s structure (generated and cached on first use)."""
    key = hashlib.sha256(repr(structure(prog, gated)).encode()).hexdigest()[:20]
    if key in _LOADED:
        return _LOADED[key]
    name = f"loop_{key}"
    folder = cache_dir()
    path = folder / f"{name}.py"
    src = _source(prog, gated, "kernel")
    if not path.is_file() or path.read_text(encoding="utf-8") != src:
        folder.mkdir(parents=True, exist_ok=True)
        write_atomically(path, src, parameter="kernel cache")
    spec = importlib.util.spec_from_file_location(f"sinelab_kernels.{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    _LOADED[key] = module.kernel
    return module.kernel


def run_generated(prog, excitation: np.ndarray, noise: np.ndarray, gate, rec: np.ndarray) -> None:
    """Run ``prog`` with its generated kernel (same contract as the generic one)."""
    gated = gate is not None
    kern = kernel_for(prog, gated)
    if gate is None:
        gate = np.empty((0, 0))
    kern(excitation.shape[1], prog.sos, prog.zst, prog.dbuf, prog.dptr, prog.term_coef,
         prog.nl_par, prog.nl_state, prog.post_limit, prog.limit_count, excitation, noise,
         gate, prog.alarm_thr, prog.alarm_count, rec)
