"""What every model fit returns: estimates with their uncertainty and the residuals.

A fit is weighted nonlinear least squares: residuals ``r = W (model - data)`` whose
weights are the measured standard uncertainties, so that at the optimum ``cost =
sum(r^2)`` is chi-square distributed with ``dof = n_residuals - n_free`` degrees of
freedom when the model is right. The covariance is ``(J^T J)^-1`` from the Jacobian of
the residuals at the optimum, scaled by the reduced chi-square ``cost / dof`` when that is
above 1 (a model or noise estimate that does not explain the scatter widens the intervals
instead of hiding it). 95 % intervals are ``estimate ± t(0.975, dof) · stderr``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np


@dataclass(frozen=True, eq=False)
class ParameterEstimate:
    """One free parameter: estimate, standard error and 95 % interval, in ``unit``."""

    name: str
    value: float
    stderr: float
    ci_low: float
    ci_high: float
    unit: str = ""
    true_value: float | None = None   # set by tests / simulated studies only

    def contains(self, value: float) -> bool:
        return bool(self.ci_low <= value <= self.ci_high)


@dataclass(frozen=True, eq=False)
class FitResult:
    """The outcome of a parametric fit.

    Attributes
    ----------
    model : str
        The model family (``"cd-drive"``, ``"cd-drive-nonlinearity"``, ...).
    estimates : dict of str to ParameterEstimate
        The free parameters, in the order they were given.
    fixed : dict of str to float
        Every other parameter of the model, at the value the fit used.
    covariance : ndarray, shape (n_free, n_free)
        Of the free parameters, in their units.
    cost : float
        ``sum(r^2)`` of the weighted residuals at the optimum.
    n_residuals, dof : int
    residual_rms_db, residual_rms_deg : float
        RMS magnitude and phase differences, model minus measurement, over the fitted
        points (dB and degrees, unweighted).
    responses : tuple of str
        The measured responses fitted (``"P"`` for the plant estimate ``OL/C = y/u``).
    sweeps : tuple of str
        The measured sweeps used.
    info : dict
        Optimiser details (iterations, status message, start values).
    """

    model: str
    estimates: dict[str, ParameterEstimate]
    fixed: dict[str, float]
    covariance: np.ndarray
    cost: float
    n_residuals: int
    dof: int
    residual_rms_db: float
    residual_rms_deg: float
    responses: tuple[str, ...]
    sweeps: tuple[str, ...]
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def reduced_chi2(self) -> float:
        return self.cost / self.dof if self.dof > 0 else float("nan")

    def values(self) -> dict[str, float]:
        """Every parameter of the model, the free ones at their estimates."""
        out = dict(self.fixed)
        out.update({k: e.value for k, e in self.estimates.items()})
        return out

    def table(self) -> str:
        """The estimates, one line each, with their intervals and the residuals."""
        lines = [f"{'parameter':<12} {'estimate':>14} {'std error':>12} "
                 f"{'95% interval':>31}  unit"]
        for e in self.estimates.values():
            lines.append(f"{e.name:<12} {e.value:14.6g} {e.stderr:12.3g} "
                         f"[{e.ci_low:14.6g}, {e.ci_high:14.6g}]  {e.unit}")
        lines.append(f"residuals: {self.n_residuals} ({', '.join(self.responses)} of "
                     f"{len(self.sweeps)} sweep(s)), rms {self.residual_rms_db:.3g} dB / "
                     f"{self.residual_rms_deg:.3g} deg, chi2/dof {self.reduced_chi2:.3g}")
        return "\n".join(lines)


def estimates_from_jacobian(names, units: Mapping[str, str], x: np.ndarray,
                            jac: np.ndarray, cost: float, n_residuals: int,
                            scale: np.ndarray | None = None):
    """Estimates, covariance and dof from the residuals' Jacobian at the optimum.

    ``x`` and ``jac`` may be in scaled coordinates ``x = value / scale`` (``scale``
    given): the covariance is mapped back to the parameters' units.
    """
    from scipy.stats import t as student_t

    names = list(names)
    n = len(names)
    dof = max(n_residuals - n, 0)
    jtj = jac.T @ jac
    cov = np.linalg.pinv(jtj)
    red = cost / dof if dof > 0 else float("nan")
    if np.isfinite(red) and red > 1.0:
        cov = cov * red
    s = np.ones(n) if scale is None else np.asarray(scale, dtype=float)
    cov = cov * np.outer(s, s)
    values = np.asarray(x, dtype=float) * s
    tq = float(student_t.ppf(0.975, dof)) if dof > 0 else float("inf")
    out = {}
    for i, name in enumerate(names):
        se = float(np.sqrt(max(cov[i, i], 0.0)))
        out[name] = ParameterEstimate(name, float(values[i]), se, float(values[i] - tq * se),
                                      float(values[i] + tq * se), units.get(name, ""))
    return out, cov, dof
