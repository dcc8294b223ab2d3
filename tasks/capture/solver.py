"""Levenberg-Marquardt for dense least squares, float64, on normal equations from analytic Jacobians.

Minimises ``0.5 * ||r(x)||^2``. Damping follows Ceres' trust-region LM: solve ``(J^T J + mu D) dx = -J^T r`` with
``D = diag(J^T J)`` clipped to ``[min_diagonal, max_diagonal]``; the step is accepted when the gain ratio
``rho = (actual decrease) / (decrease predicted by the linear model) > 0``; then
``mu *= max(1/3, 1 - (2 rho - 1)^3)``, ``nu = 2`` (Nielsen), otherwise ``mu *= nu``, ``nu *= 2``.
Stops on relative cost decrease below `ftol`, step size below `xtol * (||x|| + xtol)`, gradient max-norm below
`gtol`, or `max_iterations`.

The residual function returns either the dense Jacobian or, to skip stacking it, the normal equations
(`NormalEquations`: ``J^T J`` and ``J^T r`` over all parameters, e.g. assembled term by term from sparse or
diagonal blocks); the solver only ever needs those two. ``J^T J`` may also come in a structure of its own
(`StructuredNormal`: its diagonal, products, damped solves), e.g. the block-arrow system of a sequence identity
solved by a Schur complement. It asks for the Jacobian only at accepted points, and at
a point it has just evaluated without one, so a function may reuse its last model evaluation.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Protocol

import numpy as np
import scipy.linalg
import scipy.linalg.lapack


@dataclasses.dataclass(frozen=True)
class LMSettings:
    max_iterations: int = 30
    ftol: float = 1e-6
    xtol: float = 1e-8
    gtol: float = 1e-10
    initial_mu: float = 1e-4
    min_diagonal: float = 1e-6
    max_diagonal: float = 1e32
    model_stop: bool = False
    """Also stop after an accepted step of small damping (at most `initial_mu`) whose decrease the linear model
    predicted to within `ftol` of the cost: the model is then exact to that precision along the step, and the next
    step would gain about `ftol` or less (this saves the Jacobian evaluation that would only show it)."""


@dataclasses.dataclass(frozen=True)
class LMResult:
    x: np.ndarray
    """(P,) float64 solution."""
    cost: float
    """0.5 * ||r||^2 at the solution."""
    initial_cost: float
    iterations: int
    """Accepted + rejected iterations."""
    evaluations: int
    """Residual/Jacobian evaluations."""
    reason: str


@dataclasses.dataclass(frozen=True)
class NormalEquations:
    """``J^T J`` (P, P) and ``J^T r`` (P,) of a residual vector, over all P parameters. ``jtj`` may instead be a
    `StructuredNormal` (every parameter free): the solver then never forms the dense matrix."""

    jtj: np.ndarray | StructuredNormal
    jtr: np.ndarray


class StructuredNormal(Protocol):
    """A ``J^T J`` kept in a structure of its own (e.g. block-arrow: `tasks.capture.identity`), for problems whose
    dense Cholesky would cost most of the solve."""

    def diagonal(self) -> np.ndarray:
        """(P,) the diagonal."""

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """(P,) ``J^T J x``."""

    def solve_damped(self, damping: np.ndarray, b: np.ndarray) -> np.ndarray | None:
        """(P,) the solution of ``(J^T J + diag(damping)) x = b``; None where that is not positive definite."""


ResidualFn = Callable[[np.ndarray, bool], tuple[np.ndarray, "np.ndarray | NormalEquations | None"]]
"""fn(x (P,), want_jacobian) -> (r (M,), J (M, P) or NormalEquations, or None without want_jacobian)."""


def _normal(jac, r: np.ndarray, free: np.ndarray, all_free: bool) -> tuple[np.ndarray, np.ndarray]:
    """J^T J and J^T r restricted to the free parameters."""
    if isinstance(jac, NormalEquations):
        if all_free:
            return jac.jtj, jac.jtr
        if not isinstance(jac.jtj, np.ndarray):
            raise ValueError("levenberg_marquardt: a structured J^T J needs every parameter free")
        return jac.jtj[np.ix_(free, free)], jac.jtr[free]
    jf = jac if all_free else jac[:, free]
    return jf.T @ jf, jf.T @ r


def levenberg_marquardt(
    fn: ResidualFn, x0: np.ndarray, settings: LMSettings = LMSettings(), free: np.ndarray | None = None
) -> LMResult:
    """Minimise 0.5 ||fn(x)||^2 from `x0`; only the entries where `free` (P,) bool is True move."""
    x = np.asarray(x0, dtype=np.float64).copy()
    free = np.ones(x.size, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    if free.shape != x.shape:
        raise ValueError(f"free: shape {free.shape}, expected {x.shape}")
    r, jac = fn(x, True)
    evaluations = 1
    cost = 0.5 * float(r @ r)
    if not np.isfinite(cost):
        raise FloatingPointError(f"levenberg_marquardt: non-finite initial cost {cost}")
    initial_cost = cost
    mu, nu = settings.initial_mu, 2.0
    reason = "max_iterations"
    iterations = 0
    all_free = bool(free.all())
    jtj, g = _normal(jac, r, free, all_free)
    structured = not isinstance(jtj, np.ndarray)
    for iterations in range(1, settings.max_iterations + 1):  # noqa: B007 (reported after the loop)
        if np.max(np.abs(g), initial=0.0) <= settings.gtol:
            reason = "gradient"
            break
        if structured:
            diag = np.clip(jtj.diagonal(), settings.min_diagonal, settings.max_diagonal)
            sol = jtj.solve_damped(mu * diag, g)
            info = 1 if sol is None else 0
        else:
            diag = np.clip(np.diag(jtj), settings.min_diagonal, settings.max_diagonal)
            a = jtj.copy()
            a.flat[:: a.shape[0] + 1] += mu * diag
            _, sol, info = scipy.linalg.lapack.dposv(a, g)  # Cholesky solve; info > 0: not positive definite
        if info != 0 or not np.all(np.isfinite(sol)):
            mu, nu = mu * nu, nu * 2
            continue
        step = -sol
        jtj_step = jtj.matvec(step) if structured else jtj @ step
        predicted = -(g @ step + 0.5 * step @ jtj_step)  # decrease of the linear model
        x_new = x.copy()
        x_new[free] += step
        try:
            r_new, _ = fn(x_new, False)
            cost_new = 0.5 * float(r_new @ r_new)
        except (ValueError, FloatingPointError):  # the step left the valid domain (e.g. a bone scale <= 0)
            cost_new = np.inf
        evaluations += 1
        actual = cost - cost_new
        rho = actual / predicted if predicted > 0 else -1.0
        if np.isfinite(cost_new) and rho > 0:
            mu_step = mu
            x_norm = np.linalg.norm(x[free])
            x, cost = x_new, cost_new
            mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
            nu = 2.0
            if actual <= settings.ftol * (cost + actual):
                reason = "ftol"
                break
            if (
                settings.model_stop
                and mu_step <= settings.initial_mu
                and abs(actual - predicted) <= settings.ftol * cost
            ):
                reason = "model"
                break
            if np.linalg.norm(step) <= settings.xtol * (x_norm + settings.xtol):
                reason = "xtol"
                break
            r, jac = fn(x, True)
            evaluations += 1
            jtj, g = _normal(jac, r, free, all_free)
        else:
            mu, nu = mu * nu, nu * 2.0
            if mu > 1e16:
                reason = "damping"
                break
    return LMResult(x, cost, initial_cost, iterations, evaluations, reason)
