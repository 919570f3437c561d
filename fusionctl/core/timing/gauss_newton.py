"""A bounded least-squares minimiser of a few parameters that needs only the normal equations:
Gauss-Newton steps on J^T J and J^T r, damped (Levenberg-Marquardt) when a step does not
lower the cost. The residual vector and its Jacobian are never needed whole, so their sums
can be taken in blocks of samples (a one-hour recording: 1.8 M samples). Arrays only.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

DAMPING_START = 1e-3       # the damping after the first step that fails, relative to J^T J's scaled diagonal


def minimise(normal: Callable[[np.ndarray], tuple[float, np.ndarray, np.ndarray]], x0: np.ndarray,
             lo: np.ndarray, hi: np.ndarray, tol: float) -> np.ndarray:
    """argmin F(x) = 0.5 |r(x)|^2 within [lo, hi]; ``normal(x)`` gives (|r|^2, J^T J, J^T r).

    The stopping tests are scipy.optimize.least_squares' (method "trf") at xtol = ftol = gtol
    = ``tol``: a step that lowers F by less than tol F (and by at least a quarter of what the
    model predicted), a step shorter than tol (tol + |x|), or a gradient below tol once
    scaled by the distance to the bound it points to; at most 100 evaluations per parameter.
    Steps are taken in the variables scaled by J^T J's diagonal (least_squares' x_scale="jac")
    and clipped to the bounds; a parameter on a bound that the descent pushes against is held.
    """
    x = np.clip(np.asarray(x0, float), lo, hi)
    cost, A, g = normal(x)
    F = 0.5 * cost
    scale = np.sqrt(np.diag(A))
    damping = 0.0
    for _ in range(100 * x.size):
        towards = np.where(g < 0, hi - x, np.where(g > 0, x - lo, 1.0))   # Coleman-Li scaling
        if np.max(np.abs(g * towards)) < tol:
            break
        # a parameter on its bound that the descent pushes out stays there this step
        free = ~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))
        d = np.where(scale > 0, scale, 1.0)[free]
        As = A[np.ix_(free, free)] / np.outer(d, d) + damping * np.eye(d.size)
        step = np.zeros(x.size)
        step[free] = -np.linalg.lstsq(As, g[free] / d, rcond=None)[0] / d
        x_new = np.clip(x + step, lo, hi)
        step = x_new - x
        predicted = -(g @ step + 0.5 * step @ A @ step)
        cost_new, A_new, g_new = normal(x_new)
        F_new = 0.5 * cost_new
        reduction = F - F_new if np.isfinite(F_new) else -np.inf
        ratio = reduction / predicted if predicted > 0 else 0.0
        converged = ((reduction < tol * F and ratio > 0.25)
                     or np.linalg.norm(step) < tol * (tol + np.linalg.norm(x)))
        if reduction > 0:
            x, F, A, g = x_new, F_new, A_new, g_new
            scale = np.maximum(scale, np.sqrt(np.diag(A)))
        if converged:
            break
        if ratio < 0.25:
            damping = max(4.0 * damping, DAMPING_START)
        elif ratio > 0.75:
            damping = damping / 3.0 if damping > DAMPING_START else 0.0
    return x
