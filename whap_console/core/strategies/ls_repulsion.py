"""Least-squares repulsion: Eq. 3 of the paper, extended to several obstacles, and the stacked damped
least-squares form commonly used in practice.

Obstacle-avoidance points (Eq. 2). Every valid sensor i with estimated distance ``d_i < d_max`` is an
obstacle-avoidance point whose desired velocity along its normal (approach positive) is a retreat

    ẋ_o,i = −v_rep · clip((d_max − d_i) / (d_max − d_min), 0, 1)     [m/s]

i.e. 0 at ``d_max``, growing linearly to ``−v_rep`` at ``d_min`` and held there inside ``d_min``. ``J_o`` stacks
those sensors' rows of ``ctx.sensor_jacobian`` (Eq. 2: ``ẋ_o = J_o q̇``).

The operator's reference ``q̇_r`` (``ctx.qd_ref``, the control step's Eq. 4 solution) stands in for
``J_e⁺ ẋ_e`` and ``J_e q̇_r`` for ``ẋ_e`` (``ee_reference="qd_ref"``, default), so that with no obstacle both forms
return exactly what "none" returns; ``ee_reference="twist"`` uses ``ctx.twist`` and a fresh ``J_e⁺`` instead.

Forms:

* ``"eq3"`` — Eq. 3, the priority form ``q̇ = J_e⁺ẋ_e + [J_o(I − J_e⁺J_e)]⁺(ẋ_o − J_o J_e⁺ẋ_e)``. It is computed
  with an orthonormal basis N of the null space of ``J_e`` (``I − J_e⁺J_e = N Nᵀ`` and
  ``[J_o N Nᵀ]⁺ = N (J_o N)⁺``), with an absolute singular-value cut-off so numerical noise is not inverted.
  For a non-redundant, non-singular 6-DOF arm N is empty and Eq. 3 *is* ``J_e⁻¹ẋ_e``: the obstacle term
  vanishes and the arm drives straight into the obstacle ("the least squares solution can force the arm
  into the obstacle ... especially true for non-redundant arms", §4). Near an algorithmic singularity of
  ``J_o N`` the correction grows without bound (then the joint speed limit scales the whole command down).
* ``"stacked"`` — damped least squares over both tasks,
  ``min ‖J_e q̇ − ẋ_e‖² + w‖J_o q̇ − ẋ_o‖² + λ²‖q̇ − q̇_reg‖²`` (``q̇_reg = q̇_r``, or 0 with ``ee_reference="twist"``).
  On a 6-DOF arm it trades end-effector tracking for repulsion: it pushes the arm away when the operator
  lets go (zero command), and obstacles on opposite sides cancel (their ``J_oᵀẋ_o`` terms sum to ≈ 0) —
  the two failure modes §4 names.

``form="auto"`` (default) picks ``"stacked"`` for n ≤ 6, where Eq. 3 would be indistinguishable from "none"
and so be no comparison at all, and ``"eq3"`` for a redundant arm (n > 6), where Eq. 3 is the paper's method.
"""

from __future__ import annotations

import numpy as np

from whap_console.core.strategies.base import ControlContext, StrategyOutput
from whap_console.core.strategies.passthrough import limit_joint_speed, ratio_gains

_FORMS = ("auto", "stacked", "eq3")


def _pinv_abs(a: np.ndarray, tol: float) -> np.ndarray:
    """Moore–Penrose pseudo-inverse keeping singular values > ``tol`` (absolute, not relative, cut-off)."""
    if a.size == 0:
        return np.zeros((a.shape[1], a.shape[0]))
    u, s, vt = np.linalg.svd(a, full_matrices=False)
    keep = s > tol
    return (vt[keep].T / s[keep]) @ u[:, keep].T


def null_space_basis(jacobian: np.ndarray, tol: float = 1e-8) -> np.ndarray:
    """Orthonormal basis ``N (n, n − r)`` of the null space of ``J_e (6, n)``: ``I − J_e⁺J_e = N Nᵀ`` (Eq. 3)."""
    n = jacobian.shape[1]
    _, s, vt = np.linalg.svd(jacobian, full_matrices=True)
    rank = int(np.sum(s > tol))
    return vt[rank:].T.reshape(n, n - rank)


class LeastSquaresRepulsion:
    """Least-squares repulsion from every valid sensor inside ``d_max`` (Eq. 2–3).

    Args:
        form: ``"auto"`` (stacked for n ≤ 6, eq3 for n > 6), ``"stacked"`` or ``"eq3"``.
        v_rep: repulsion speed [m/s] demanded along the normal at ``d_min`` (and inside it).
        weight: w, weight of the obstacle rows in the stacked form (ignored by eq3).
        damping: λ of the stacked form [dimensionless]; also keeps its normal matrix positive definite.
        ee_reference: ``"qd_ref"`` (``J_e⁺ẋ_e := q̇_r``) or ``"twist"`` (``ctx.twist`` with a fresh ``J_e⁺``).
        rank_tol: absolute singular-value cut-off of the pseudo-inverses [same units as the Jacobians].

    Stateless and deterministic. ``info["repulsion_joint"]`` is the joint-space repulsion ``w J_oᵀẋ_o``
    (stacked) whose cancellation for opposite obstacles §4 criticises.
    """

    name = "ls_repulsion"

    def __init__(
        self,
        form: str = "auto",
        v_rep: float = 0.2,
        weight: float = 1.0,
        damping: float = 0.01,
        ee_reference: str = "qd_ref",
        rank_tol: float = 1e-8,
    ):
        if form not in _FORMS:
            raise ValueError(f"form must be one of {_FORMS}, got {form!r}")
        if ee_reference not in ("qd_ref", "twist"):
            raise ValueError(f"ee_reference must be 'qd_ref' or 'twist', got {ee_reference!r}")
        if not v_rep >= 0.0 or not weight >= 0.0 or not damping >= 0.0:
            raise ValueError("v_rep, weight and damping must be ≥ 0")
        self.form = form
        self.v_rep = float(v_rep)
        self.weight = float(weight)
        self.damping = float(damping)
        self.ee_reference = ee_reference
        self.rank_tol = float(rank_tol)

    def obstacle_task(self, ctx: ControlContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(sensor indices (k,), J_o (k, n), ẋ_o (k,) [m/s])`` of the active obstacle-avoidance points (Eq. 2)."""
        dist = np.asarray(ctx.distance_estimate, dtype=float)
        active = np.flatnonzero(np.asarray(ctx.valid, dtype=bool) & (dist < ctx.d_max))
        band = max(ctx.d_max - ctx.d_min, 1e-12)
        ratio = np.clip((ctx.d_max - dist[active]) / band, 0.0, 1.0)
        return active, np.asarray(ctx.sensor_jacobian, dtype=float)[active], -self.v_rep * ratio

    def resolved_form(self, n: int) -> str:
        if self.form != "auto":
            return self.form
        return "stacked" if n <= 6 else "eq3"

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        qd_ref = np.asarray(ctx.qd_ref, dtype=float)
        j_e = np.asarray(ctx.jacobian_ee, dtype=float)
        n = qd_ref.shape[0]
        form = self.resolved_form(n)
        active, j_o, xd_o = self.obstacle_task(ctx)
        if self.ee_reference == "qd_ref":
            qd_primary = qd_ref  # stands for J_e⁺ ẋ_e
            xd_e = j_e @ qd_ref  # stands for ẋ_e
            qd_reg = qd_ref
        else:
            xd_e = np.asarray(ctx.twist, dtype=float)
            qd_primary = _pinv_abs(j_e, self.rank_tol) @ xd_e
            qd_reg = np.zeros(n)
        info: dict = {"form": form, "active_sensors": active, "xd_o": xd_o}

        if form == "eq3":
            if active.size == 0:
                qd = qd_primary.copy()
                info["null_space_dim"] = None
            else:
                basis = null_space_basis(j_e, self.rank_tol)  # I − J_e⁺J_e = N Nᵀ
                info["null_space_dim"] = basis.shape[1]
                if basis.shape[1] == 0:
                    qd = qd_primary.copy()  # non-redundant: Eq. 3 reduces to J_e⁻¹ ẋ_e
                else:
                    residual = xd_o - j_o @ qd_primary
                    qd = qd_primary + basis @ (_pinv_abs(j_o @ basis, self.rank_tol) @ residual)
        else:
            w, lam2 = self.weight, self.damping**2
            repulsion = w * (j_o.T @ xd_o)
            info["repulsion_joint"] = repulsion
            normal = j_e.T @ j_e + w * (j_o.T @ j_o) + lam2 * np.eye(n)
            rhs = j_e.T @ xd_e + repulsion + lam2 * qd_reg
            try:
                qd = np.linalg.solve(normal, rhs)
            except np.linalg.LinAlgError:  # λ = 0 and rank-deficient: minimum-norm least squares
                a = np.vstack([j_e, np.sqrt(w) * j_o])
                b = np.concatenate([xd_e, np.sqrt(w) * xd_o])
                qd = np.linalg.lstsq(a, b, rcond=None)[0]

        qd_f, speed_scale = limit_joint_speed(qd, ctx.qd_max)
        info["speed_scale"] = speed_scale
        gain_pos, gain_neg = ratio_gains(qd_ref, qd_f)
        return StrategyOutput(qd_filtered=qd_f, gain_pos=gain_pos, gain_neg=gain_neg, info=info)


__all__ = ["LeastSquaresRepulsion", "null_space_basis"]
