"""A point's uncertainty: the noise of its integrated phasors, jointly over channels.

The integrated estimate is the mean of ``B`` block estimates. Its noise comes from the
**noise floor** (:mod:`sinelab.sweep.noise_floor`): the floor demodulated exactly as the
point is, averaged over every window of ``B`` successive blocks, gives the covariance of
the integrated fundamentals between channels (the noise that enters a loop once moves
``o`` and ``e`` together, so a ratio's error is not that of independent channels; and
coloured noise cancels between successive blocks, so the mean's variance is not one
block's over ``B``). Responses take their uncertainty from it
(:meth:`sinelab.data.frf.ResponseSpec.evaluate_joint`). The floor's covariance is itself an
estimate (``K`` blocks, or about ``1.5 K / B`` overlapping windows): it is widened by the
Student factor of its degrees of freedom (:func:`student_factor`, 1.02-1.08), so that
``1.73 u`` covers 95 % of the errors as it would for a known noise.

The point itself checks the floor: the **residual** of the steady-state check's model of
its block estimates (:class:`sinelab.sweep.steady.Verdict`: the estimates minus their
steady value and decaying transient) against one floor block's noise. When the residual
is significantly larger than the floor explains (F test, 99.9 %) and larger than the
tolerance (a deterministic misfit that a settled point can have is no finding), the
point is flagged ``excess_scatter`` and its uncertainty comes from that residual instead:
something moves the estimates that the quiet floor did not show (a disturbance, noise that
grows with the excitation, a persistent oscillation of a nonlinear loop). A settling
transient is not in the residual, so it never raises the flag. A channel silent at rest
can be noisy under the excitation: the output of a dead zone that the noise alone does not
open.

Harmonics: the floor's noise of each order (``HARMONIC_BLOCKS`` blocks, taken as
independent), or the blocks' scatter when the point is flagged. Without a floor
(``settling.noise_floor_s = 0``) the check's residual is all there is
(:func:`residual_uncertainty`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sinelab.sweep.noise_floor import FloorAt
from sinelab.sweep.quantiles import f_quantile

#: the F test's level for excess scatter
P_EXCESS = 0.999
#: relative round-off of a block fit in double precision: the least uncertainty stated
#: (a noise-free simulation's phasors are exact to about this, not to zero)
U_ROUNDOFF = 1e-14
#: on a noise-free channel, a residual is excess when it leaves the integrated estimate
#: uncertain by more than this fraction of the tolerance
EXCESS_FLOOR = 1.0


@dataclass(frozen=True, eq=False)
class Uncertainty:
    """Standard uncertainties of one point's integrated estimate.

    Attributes
    ----------
    u : ndarray, shape (C, H)
        ``sqrt(E|Z_est - Z|^2)`` of every phasor, channel units.
    cov : ndarray, complex, shape (C, C)
        ``E[dZ_a conj(dZ_b)]`` of the fundamentals.
    u_floor : ndarray, shape (C,)
        The floor's standard uncertainty of the integrated fundamental alone.
    excess : ndarray of bool, shape (C,)
        Residual significantly above the floor (``excess_scatter``).
    """

    u: np.ndarray
    cov: np.ndarray
    u_floor: np.ndarray
    excess: np.ndarray


def point_uncertainty(z_blocks: np.ndarray, z_mean: np.ndarray, floor: FloorAt,
                      residual: np.ndarray, residual_dof: np.ndarray,
                      tolerance: float) -> Uncertainty:
    """The uncertainty of a point from its floor and its check's residual.

    Parameters
    ----------
    z_blocks : ndarray, complex, shape (B, C, H)
        The integrated blocks' phasors.
    z_mean : ndarray, complex, shape (C, H)
        Their mean.
    floor : FloorAt
        The floor at this point, for an integration of ``B`` blocks.
    residual : ndarray, complex, shape (W, C)
        The check's residual of each channel's fundamental.
    residual_dof : ndarray of int, shape (C,)
    tolerance : float
        The settling tolerance (relative).
    """
    b = z_blocks.shape[0]
    k = floor.blocks
    nu = np.maximum(np.asarray(residual_dof, dtype=int), 1)
    r = np.asarray(residual)
    var_r = np.sum(np.abs(r) ** 2, axis=0) / nu                 # (C,)
    var_f = np.real(np.diag(floor.cov_block))
    crit = np.array([f_quantile(P_EXCESS, 2.0 * n, 2.0 * k) for n in nu])
    mag = np.abs(z_mean[:, 0])
    tiny = (U_ROUNDOFF * mag) ** 2
    # a residual the floor does not explain. Where the floor is silent everywhere (a
    # noise-free simulation), only a scatter beyond the tolerance counts: below it is a
    # settled point's deterministic misfit, and there is no noise model to be wrong. Where
    # some channel is noisy, a channel that was silent at rest can carry noise under the
    # excitation (the output of a dead zone the noise alone does not open)
    noisy = bool(np.any(var_f > tiny))
    excess = (var_r > crit * var_f + tiny) & (noisy | (var_r / b > (EXCESS_FLOOR * tolerance
                                                                     * mag) ** 2))
    if np.any(excess):
        # something the floor did not show moves the estimates: their own scatter about
        # the check's model, successive blocks taken as independent
        nu_all = int(np.min(nu))
        cov = np.einsum("wa,wb->ab", r, np.conj(r)) / nu_all / b
        u = np.sqrt(np.maximum(floor.u_mean ** 2, _scatter(z_blocks, z_mean) / b))
    else:
        # the floor's covariance is an estimate of ``dof`` degrees of freedom: widened by
        # the Student factor of that, 1.73 u covers 95 %, as it does for a known noise
        cov = floor.cov_mean * student_factor(floor.dof) ** 2
        u = floor.u_mean.copy()
    # round-off: a noise-free channel's phasors are exact to about U_ROUNDOFF, not to 0
    r2 = (U_ROUNDOFF * np.abs(z_mean)) ** 2
    cov = cov + np.diag(r2[:, 0])
    u = np.sqrt(u ** 2 + r2)
    u[:, 0] = np.sqrt(np.maximum(np.real(np.diag(cov)), 0.0))
    return Uncertainty(u=u, cov=cov, u_floor=floor.u_mean[:, 0].copy(), excess=excess)


def student_factor(dof: float) -> float:
    """How much a standard uncertainty estimated with ``dof`` complex degrees of freedom
    is widened so that ``COVERAGE_95 u`` still covers 95 % of circular Gaussian errors:
    ``sqrt(F_0.95(2, 2 dof) / -ln 0.05)`` (the error over the estimated ``u`` is F
    distributed); 1 for a known noise. 1.08 at 10, 1.02 at 40."""
    if not np.isfinite(dof) or dof >= 1e6:
        return 1.0
    d = max(float(dof), 1.0)
    return float(np.sqrt(f_quantile(0.95, 2.0, 2.0 * d) / -np.log(0.05)))


def residual_uncertainty(z_blocks: np.ndarray, z_mean: np.ndarray, residual: np.ndarray,
                         residual_dof: np.ndarray) -> Uncertainty:
    """The uncertainty of a point measured without a noise floor
    (``settling.noise_floor_s = 0``): the covariance of its check's residual over the
    integrated blocks (successive blocks taken as independent), the harmonics' from the
    blocks' scatter; never excess (there is no floor to exceed)."""
    b = z_blocks.shape[0]
    nu = int(np.min(np.maximum(np.asarray(residual_dof, dtype=int), 1)))
    r = np.asarray(residual)
    r2 = (U_ROUNDOFF * np.abs(z_mean)) ** 2
    cov = np.einsum("wa,wb->ab", r, np.conj(r)) / nu / b + np.diag(r2[:, 0])
    u = np.sqrt(_scatter(z_blocks, z_mean) / b + r2)
    u[:, 0] = np.sqrt(np.maximum(np.real(np.diag(cov)), 0.0))
    c = z_mean.shape[0]
    return Uncertainty(u=u, cov=cov, u_floor=np.full(c, np.nan),
                       excess=np.zeros(c, dtype=bool))


def _scatter(z_blocks: np.ndarray, z_mean: np.ndarray) -> np.ndarray:
    """Variance of one block's phasors about their mean, (C, H); 0 for one block."""
    b = z_blocks.shape[0]
    if b < 2:
        return np.zeros(z_mean.shape)
    return np.sum(np.abs(z_blocks - z_mean) ** 2, axis=0) / (b - 1)
