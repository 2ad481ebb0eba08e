"""P-norms, ellipsoids E(rho, c) = {v : ||v - c||_P^2 <= rho}, and the largest invariant ellipsoid."""

from __future__ import annotations

import math

import numpy as np

from sr_mav.control.solve_cache import disk_memo
from sr_mav.errors import ConfigError


def pnorm2(v: np.ndarray, p: np.ndarray) -> float:
    """``||v||_P^2 = v' P v``."""
    return float(v @ p @ v)


def pnorm(v: np.ndarray, p: np.ndarray) -> float:
    """``||v||_P = sqrt(v' P v)`` (paper, Preliminaries)."""
    return float(np.sqrt(max(v @ p @ v, 0.0)))


def p_unit(v: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``v / ||v||_P``: the direction of ``v`` with unit P-norm (zero stays zero)."""
    n = pnorm(v, p)
    return v / n if n > 0 else np.zeros_like(v)


def max_step_p(rho_s: float, rho_m: float) -> float:
    """The largest P-norm step any SR-respecting governor can take: ``sqrt(rho_s) + sqrt(rho_m)``.

    At CP the SC condition bounds ``||x_hat - x_sp||_P`` by ``sqrt(rho_s)`` and the safety condition asks
    ``||x_hat - x_sp'||_P <= sqrt(rho_m)``; the triangle inequality gives the sum.
    """
    return math.sqrt(rho_s) + math.sqrt(rho_m)


def largest_step(error: np.ndarray, direction: np.ndarray, p: np.ndarray, level: float) -> float | None:
    """The largest ``alpha >= 0`` with ``||e - alpha v||_P^2 <= level`` (v a P-unit direction), or None if none.

    ``||e - alpha v||_P^2 = e'Pe - 2 alpha e'Pv + alpha^2``, so the roots are ``e'Pv +- sqrt((e'Pv)^2 - e'Pe +
    level)``: the larger one, if real and not negative (e = x_hat - x_sp, x_sp' = x_sp + alpha v)."""
    e_pv = float(error @ p @ direction)
    disc = e_pv * e_pv - float(error @ p @ error) + level
    if disc < 0.0:
        return None
    alpha = e_pv + math.sqrt(disc)
    return alpha if alpha >= 0.0 else None


def min_governed_step_p(rho_s: float, rho_m: float, fraction: float) -> float:
    """``sc_exit = "governed"``: the shortest step a checkpoint may take, ``fraction`` of the conservative
    step ``sqrt(rho_m) - sqrt(rho_s)`` (docs/sr.md, the SC exit rules)."""
    return fraction * (math.sqrt(rho_m) - math.sqrt(rho_s))


def support(p: np.ndarray, rho: float, row: np.ndarray) -> float:
    """``max c'v over E(rho, 0)`` = ``sqrt(rho c' P^-1 c)``: how far a linear function reaches on an ellipsoid."""
    return float(np.sqrt(rho * row @ np.linalg.solve(p, row)))


@disk_memo
def invariant_ellipsoid(
    a_cl: np.ndarray,
    box: np.ndarray,
    extra_rows: np.ndarray | None = None,
    extra_bounds: np.ndarray | None = None,
) -> np.ndarray:
    """P of the largest-volume ellipsoid E(1) invariant for ``x_dot = A_cl x`` inside a box.

    Solves the semidefinite program (reference configuration, DESIGN.md)::

        maximize log det S   s.t.   A_cl S + S A_cl' <= 0,   S_ii <= box_i^2,   c_j S c_j' <= h_j^2

    and returns ``P = S^-1``. The rows ``c_j`` with bounds ``h_j`` are extra linear constraints
    ``|c_j v| <= h_j`` on E(1), e.g. rotor thrust deviations ``M^-1 K v`` within the rotor headroom.
    """
    import cvxpy as cp

    n = a_cl.shape[0]
    s = cp.Variable((n, n), symmetric=True)
    lyap = a_cl @ s + s @ a_cl.T
    constraints = [0.5 * (lyap + lyap.T) << 0, s >> 0, cp.diag(s) <= np.asarray(box, dtype=float) ** 2]
    if extra_rows is not None:
        for row, bound in zip(extra_rows, extra_bounds):
            constraints.append(row @ s @ row <= float(bound) ** 2)
    problem = cp.Problem(cp.Maximize(cp.log_det(s)), constraints)
    try:
        problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, max_iter=500)
    except cp.error.SolverError as exc:
        raise ConfigError(f"safe-set program failed: {exc}") from None
    if problem.status not in ("optimal", "optimal_inaccurate") or s.value is None:
        raise ConfigError(f"safe-set program is {problem.status}: no invariant ellipsoid fits the safety box")
    s_val = 0.5 * (s.value + s.value.T)
    return np.linalg.inv(s_val)
