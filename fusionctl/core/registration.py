"""Registration of the laser tracker to the robot: ``T_tracker_base`` and the SMR offset.

The tracker measures the reflector (SMR) centre in its own frame. With the TCP pose
``(p_k, R_k)`` of a reference source (the controller's RPD or FK) in ``base`` and the SMR
offset ``s`` in ``tool``, the model of point k is

    y_k = R (p_k + R_k s) + t,        T_tracker_base = [R t; 0 1]                  (1)

and the fit minimises a robust loss of the residuals ``y_k(model) - y_k(measured)``.
Parameters (the order of the covariance): ``t`` (m, tracker axes), ``omega`` (rad, a
small rotation in base axes, ``R = R_hat Exp(omega)`` about the solution ``R_hat``) and
``s`` (m, tool axes).

Observability: when the tool orientation ``R_k`` is (nearly) the same at every point,
``R R_k s`` is a constant vector that ``t`` absorbs, so ``s`` along those directions
cannot be told apart from the translation (planar, translation-only motion leaves all
three unobservable; rotation about one axis leaves the component along it). Such
directions are found from the information matrix of ``s`` after marginalising
``(t, omega)`` and held at the prior (the tool file's value), and ``fixed`` says so.
Points on a line leave the rotation about it unobservable: that is refused.

Mapping tracker points to the TCP in base (the evaluation frame, paper section 3.2),
by inverting (1): ``p_tcp = R^T (y - t) - R_k s = T_base_tracker y - R_base_tool s``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from fusionctl.errors import EvaluationError

PARAMETERS = ("t_x", "t_y", "t_z", "omega_x", "omega_y", "omega_z",
              "smr_x", "smr_y", "smr_z")
MIN_POINTS = 6
LOSSES = ("soft_l1", "huber", "cauchy", "arctan", "linear")   # scipy.optimize.least_squares' losses


@dataclass(frozen=True)
class Registration:
    """A fitted ``T_tracker_base`` (4x4) and SMR offset in ``tool`` (m), with fit statistics.

    ``rms_m``/``max_m`` are the RMS and maximum of the 3-D residual norms (m);
    ``covariance`` is 9x9 in the order of ``PARAMETERS`` (zero rows for fixed
    directions), or None when not estimated. ``fixed`` names what was held at its
    prior; ``notes`` are plain sentences on degeneracy and outliers.
    """

    T_tracker_base: np.ndarray
    smr_tool: np.ndarray
    rms_m: float
    max_m: float
    n_points: int
    covariance: np.ndarray | None = None
    fixed: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    n_outliers: int = 0
    residuals_m: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def T_base_tracker(self) -> np.ndarray:
        return invert_transform(self.T_tracker_base)

    @property
    def std(self) -> np.ndarray | None:
        """Standard deviations of the parameters (order of ``PARAMETERS``)."""
        if self.covariance is None:
            return None
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))

    def tracker_to_tcp(self, y_tracker: np.ndarray, R_base_tool: np.ndarray) -> np.ndarray:
        """TCP positions in base (N, 3) from SMR points in the tracker frame (N, 3)."""
        return tracker_to_tcp(self.T_tracker_base, self.smr_tool, y_tracker, R_base_tool)

    def predict(self, p_tcp: np.ndarray, R_base_tool: np.ndarray) -> np.ndarray:
        """SMR points in the tracker frame (N, 3) predicted by model (1)."""
        R, t = self.T_tracker_base[:3, :3], self.T_tracker_base[:3, 3]
        v = np.asarray(p_tcp, float) + np.einsum("nij,j->ni", np.asarray(R_base_tool, float), self.smr_tool)
        return v @ R.T + t

    def to_dict(self) -> dict[str, Any]:
        """The fit part of registration.json (the stage adds mode, fitted_on, source)."""
        return {
            "maps": "T_tracker_base",
            "T_tracker_base": [[float(v) for v in row] for row in self.T_tracker_base],
            "smr_tool_m": [float(v) for v in self.smr_tool],
            "rms_m": float(self.rms_m),
            "max_m": float(self.max_m),
            "n_points": int(self.n_points),
            "n_outliers": int(self.n_outliers),
            "parameters": list(PARAMETERS),
            "covariance": None if self.covariance is None
            else [[float(v) for v in row] for row in self.covariance],
            "fixed": list(self.fixed),
            "notes": list(self.notes),
        }

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> "Registration":
        """The inverse of ``to_dict``; raises ValueError on a malformed document."""
        T = np.asarray(doc["T_tracker_base"], dtype=float)
        s = np.asarray(doc["smr_tool_m"], dtype=float)
        if T.shape != (4, 4) or s.shape != (3,) or not (np.all(np.isfinite(T)) and np.all(np.isfinite(s))):
            raise ValueError("T_tracker_base must be 4x4 and smr_tool_m 3 finite numbers")
        R = T[:3, :3]
        if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1) > 1e-6:
            raise ValueError("T_tracker_base is not a rigid transform")
        cov = doc.get("covariance")
        cov = None if cov is None else np.asarray(cov, dtype=float)
        if cov is not None and cov.shape != (9, 9):
            raise ValueError("covariance must be 9x9")
        return cls(T_tracker_base=T, smr_tool=s, rms_m=float(doc.get("rms_m", np.nan)),
                   max_m=float(doc.get("max_m", np.nan)), n_points=int(doc.get("n_points", 0)),
                   covariance=cov, fixed=tuple(doc.get("fixed", ())), notes=tuple(doc.get("notes", ())),
                   n_outliers=int(doc.get("n_outliers", 0)))


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def tracker_to_tcp(T_tracker_base: np.ndarray, smr_tool: np.ndarray, y_tracker: np.ndarray,
                   R_base_tool: np.ndarray) -> np.ndarray:
    """``p_tcp = T_base_tracker y - R_base_tool smr_tool`` (model (1) inverted), (N, 3) m."""
    R, t = T_tracker_base[:3, :3], T_tracker_base[:3, 3]
    y = np.asarray(y_tracker, float)
    return (y - t) @ R - np.einsum("nij,j->ni", np.asarray(R_base_tool, float), np.asarray(smr_tool, float))


def rigid_fit(a: np.ndarray, b: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The least-squares rigid transform T with ``b ~ R a + t`` (Kabsch/Umeyama, no scale)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    w = np.ones(len(a)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    return rigid_from_moments(ca, cb, (a - ca).T @ ((b - cb) * w[:, None]))


def rigid_from_moments(ca: np.ndarray, cb: np.ndarray, H: np.ndarray) -> np.ndarray:
    """``rigid_fit``'s transform from the centroids ``ca``, ``cb`` (3,) and the cross-covariance
    ``H`` = sum w (a - ca)(b - cb)^T (3, 3) (any positive scale): for sums taken in blocks."""
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def average_repeated(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Average repeated measurements of one point: (unique keys, means, counts, per-key std).

    Rows with a non-finite value are ignored. ``std`` uses N-1 (0 for single measurements).
    Keys keep the order of their first appearance.
    """
    keys = np.asarray(keys)
    values = np.asarray(values, float)
    ok = np.all(np.isfinite(values.reshape(len(values), -1)), axis=1)
    keys, values = keys[ok], values[ok]
    uniq, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    inverse = rank[inverse]
    uniq = uniq[order]
    counts = np.bincount(inverse, minlength=len(uniq))
    shape = (len(uniq),) + values.shape[1:]
    sums = np.zeros(shape)
    np.add.at(sums, inverse, values)
    means = sums / counts.reshape((-1,) + (1,) * (values.ndim - 1))
    sq = np.zeros(shape)
    np.add.at(sq, inverse, (values - means[inverse]) ** 2)
    dof = np.maximum(counts - 1, 1).reshape((-1,) + (1,) * (values.ndim - 1))
    std = np.where(counts.reshape((-1,) + (1,) * (values.ndim - 1)) > 1, np.sqrt(sq / dof), 0.0)
    return uniq, means, counts, std


def _skew(v: np.ndarray) -> np.ndarray:
    """Skew matrices [v]x for v (N, 3) -> (N, 3, 3)."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1),
                     np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], axis=1)


def _right_jacobian(w: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3) at rotation vector w: Exp(w + d) ~ Exp(w) Exp(Jr d)."""
    th = np.linalg.norm(w)
    K = _skew(w[None])[0]
    if th < 1e-8:
        return np.eye(3) - 0.5 * K
    return np.eye(3) - (1 - np.cos(th)) / th**2 * K + (th - np.sin(th)) / th**3 * K @ K


class _Model:
    """Model (1) with ``s = s_prior + B u`` (B: basis of the observable SMR directions)."""

    def __init__(self, p, Rk, y, R0, s_prior, B):
        self.p, self.Rk, self.y, self.R0, self.s_prior, self.B = p, Rk, y, R0, s_prior, B
        self.k = B.shape[1]

    def unpack(self, x):
        t, w, u = x[:3], x[3:6], x[6:6 + self.k]
        R = self.R0 @ Rotation.from_rotvec(w).as_matrix()
        return t, w, R, self.s_prior + self.B @ u

    def residuals(self, x):
        t, _, R, s = self.unpack(x)
        v = self.p + np.einsum("nij,j->ni", self.Rk, s)
        return (v @ R.T + t - self.y).ravel()

    def jacobian(self, x):
        t, w, R, s = self.unpack(x)
        n = len(self.p)
        v = self.p + np.einsum("nij,j->ni", self.Rk, s)
        J = np.zeros((n, 3, 6 + self.k))
        J[:, :, :3] = np.eye(3)
        J[:, :, 3:6] = -np.einsum("ij,njk,kl->nil", R, _skew(v), _right_jacobian(w))
        if self.k:
            J[:, :, 6:] = np.einsum("ij,njk,kl->nil", R, self.Rk, self.B)
        return J.reshape(3 * n, 6 + self.k)


def _solve(model: _Model, x0: np.ndarray, loss: str, f_scale: float) -> np.ndarray:
    sol = least_squares(model.residuals, x0, jac=model.jacobian, loss=loss, f_scale=f_scale,
                        x_scale="jac", method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    return sol.x


def _axis_name(v: np.ndarray) -> str:
    v = v / np.linalg.norm(v)
    i = int(np.argmax(np.abs(v)))
    if abs(v[i]) > 0.99:
        return f"smr_tool_m[{i}]"
    return "smr_tool_m along tool (" + ", ".join(f"{c:.2f}" for c in v * np.sign(v[i])) + ")"


def fit_registration(p_tcp: np.ndarray, R_base_tool: np.ndarray, y_tracker: np.ndarray, *,
                     smr_prior: np.ndarray | None = None, fix_smr: bool = False,
                     loss: str = "soft_l1", f_scale_m: float = 1e-4,
                     smr_tolerance_m: float = 2e-4, sigma_floor_m: float = 1e-5) -> Registration:
    """Fit ``T_tracker_base`` and the SMR offset to TCP poses in base and SMR points in the tracker.

    p_tcp (N, 3) m and R_base_tool (N, 3, 3) from the reference source; y_tracker (N, 3) m.
    Rows with a non-finite value are skipped. ``loss``/``f_scale_m`` are the robust loss of
    ``scipy.optimize.least_squares`` (per residual component, scale in m). An SMR direction
    whose standard deviation would exceed ``smr_tolerance_m`` (noise taken as at least
    ``sigma_floor_m``) is unobservable and held at ``smr_prior`` (default 0); ``fix_smr``
    holds all three. Raises EvaluationError on too few or collinear points.
    """
    p = np.asarray(p_tcp, float).reshape(-1, 3)
    Rk = np.asarray(R_base_tool, float).reshape(-1, 3, 3)
    y = np.asarray(y_tracker, float).reshape(-1, 3)
    if not (len(p) == len(Rk) == len(y)):
        raise ValueError("p_tcp, R_base_tool and y_tracker must have the same number of rows")
    ok = np.all(np.isfinite(p), 1) & np.all(np.isfinite(y), 1) & np.all(np.isfinite(Rk.reshape(-1, 9)), 1)
    p, Rk, y = p[ok], Rk[ok], y[ok]
    n = len(p)
    if n < MIN_POINTS:
        raise EvaluationError(f"too few tracker points to register ({n}; at least {MIN_POINTS} needed)")
    s_prior = np.zeros(3) if smr_prior is None else np.asarray(smr_prior, float)

    P0 = p + np.einsum("nij,j->ni", Rk, s_prior)
    spread = np.linalg.svd(P0 - P0.mean(0), compute_uv=False) / np.sqrt(n)
    if spread[1] < max(1e-5, 1e-4 * spread[0]):
        raise EvaluationError(
            f"degenerate registration: the {n} points lie on a line (spread {spread[0] * 1e3:.3g} mm "
            f"by {spread[1] * 1e3:.2g} mm), so the rotation about it is unobservable")
    T0 = rigid_fit(P0, y)
    notes: list[str] = []
    fixed: list[str] = []

    B = np.zeros((3, 0)) if fix_smr else np.eye(3)
    model = _Model(p, Rk, y, T0[:3, :3], s_prior, B)
    x = _solve(model, np.r_[T0[:3, 3], np.zeros(3 + model.k)], loss, f_scale_m)

    if not fix_smr:
        r = model.residuals(x)
        sigma = max(np.sqrt(np.mean(r**2)), sigma_floor_m)
        J = model.jacobian(x)
        A = J.T @ J
        Aoo, Aos, Ass = A[:6, :6], A[:6, 6:], A[6:, 6:]
        info = Ass - Aos.T @ np.linalg.solve(Aoo, Aos)  # information of s with (t, omega) marginalised
        lam, V = np.linalg.eigh(0.5 * (info + info.T))
        std = sigma / np.sqrt(np.clip(lam, 1e-300, None))
        bad = std > smr_tolerance_m
        if bad.any():
            if bad.all():
                fixed.append("smr_tool_m")
                notes.append("The tool orientation hardly changes, so the SMR offset cannot be told apart "
                             "from the tracker translation; it is held at its prior value "
                             f"{np.round(s_prior * 1e3, 3).tolist()} mm and the translation absorbs it.")
            else:
                for v in V[:, bad].T:
                    fixed.append(_axis_name(v))
                notes.append(f"The SMR offset is unobservable along {', '.join(fixed)} (the tool rotates "
                             "about one axis only); that part is held at its prior value.")
            B = V[:, ~bad]
            _, _, _, s_now = model.unpack(x)
            u0 = B.T @ (s_now - s_prior)
            model = _Model(p, Rk, y, T0[:3, :3], s_prior, B)
            x = _solve(model, np.r_[x[:6], u0], loss, f_scale_m)
    else:
        fixed.append("smr_tool_m")

    # Re-centre the rotation so that omega = 0 at the solution, then the statistics.
    t, _, R, s = model.unpack(x)
    model = _Model(p, Rk, y, R, s_prior, model.B)
    x = np.r_[t, np.zeros(3), model.B.T @ (s - s_prior)]
    r = model.residuals(x).reshape(n, 3)
    norms = np.linalg.norm(r, axis=1)
    dof = 3 * n - len(x)
    sigma2 = float(np.sum(r**2) / dof) if dof > 0 else float("nan")
    J = model.jacobian(x)
    try:
        cov_red = sigma2 * np.linalg.inv(J.T @ J)
        A_full = np.zeros((9, len(x)))
        A_full[:6, :6] = np.eye(6)
        A_full[6:, 6:] = model.B
        cov = A_full @ cov_red @ A_full.T
    except np.linalg.LinAlgError:
        cov = None
    med = np.median(norms)
    mad_sigma = 1.4826 * np.median(np.abs(norms - med))
    n_out = int(np.sum(norms > med + 5 * max(mad_sigma, 1e-9)))
    if n_out:
        notes.append(f"{n_out} of {n} points are outliers (residual above median + 5 MAD) and were "
                     "down-weighted by the robust loss.")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return Registration(T_tracker_base=T, smr_tool=s, rms_m=float(np.sqrt(np.mean(norms**2))),
                        max_m=float(norms.max()), n_points=n, covariance=cov, fixed=tuple(fixed),
                        notes=tuple(notes), n_outliers=n_out, residuals_m=norms)
