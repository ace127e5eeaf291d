"""QP velocity damper (Faverjon & Tournassoud 1987), as used by NEO (Haviland & Corke 2021, Robotics Toolbox
``link_collision_damper``) and mink's ``CollisionAvoidanceLimit``.

Per valid sensor i whose estimated distance is inside the influence distance (``d_i < d_influence``), the
approach speed along the sensor's normal is bounded by a damper that reaches zero at the stopping distance:

    J_i q̇ ≤ ξ (d_i − d_s) / (d_influence − d_s)

(``J_i`` = row i of ``ctx.sensor_jacobian``, positive = approach, so ``J_i q̇ = −ḋ_i`` to first order —
the same inequality as NEO's ``−ḋ ≤ ξ (d − d_s)/(d_i − d_s)``). The filtered command is the QP

    minimise ½‖q̇ − q̇_r‖² + ½ρ‖q̇‖²   s.t.  the damper rows above,  −q̇_max ≤ q̇ ≤ q̇_max,

solved with Clarabel (interior point, sparse CSC data from ``scipy.sparse``). Differences from NEO: NEO's
objective is an end-effector-twist slack plus manipulability; here the objective stays in joint space so
that, like WHAP, the strategy filters the operator's ``q̇_r`` (Eq. 4) and nothing else.

Defaults: ``d_s = ctx.d_min``, ``d_influence = ctx.d_max`` (the same band as WHAP) and ξ = 1.0 m/s, the default
``xi`` of Robotics Toolbox's ``link_collision_damper`` (mink's gain is a different, per-step quantity).
With ξ = 1 m/s and a 70 mm band the damper lets the distance decay toward ``d_s`` with a time constant of
(d_influence − d_s)/ξ = 70 ms.

Inside ``d_s`` the bound is negative: the QP *demands* motion away (NEO's behaviour), also under zero
command — a repulsion of its own. ``allow_repulsion=False`` clips the bounds at 0 instead (pure stop).
A demanded retreat can be infeasible within the joint speed limits (e.g. obstacles on opposite sides
inside ``d_s``); then the output is zero (fail-safe, ``info["status"]`` says why), or with
``on_infeasible="relax"`` the QP is re-solved with the bounds clipped at 0 (always feasible: q̇ = 0).

Shortcuts (exact, and they keep the cost at zero when nothing binds): no sensor within influence → q̇_r
clipped to the box; q̇_r already satisfying every row → q̇_r itself. Otherwise Clarabel runs with its default
tolerances (1e-8), which leaves the solution ~1e-5 rad/s from the exact one when a bound is active at 0.
"""

from __future__ import annotations

import clarabel
import numpy as np
import scipy.sparse as sp

from whap_console.core.strategies.base import ControlContext, StrategyOutput
from whap_console.core.strategies.passthrough import ratio_gains

_OK = (clarabel.SolverStatus.Solved,)


class QPVelocityDamper:
    """Velocity-damper QP filter (one constraint per valid sensor within influence), solved with Clarabel.

    Args:
        xi: damper gain ξ [m/s] (approach speed allowed at the influence distance).
        d_s: stopping distance [m]; ``None`` → ``ctx.d_min``.
        d_influence: influence distance [m]; ``None`` → ``ctx.d_max``.
        regularization: ρ ≥ 0, extra ½ρ‖q̇‖² in the objective (0: P = I is already strictly convex).
        allow_repulsion: keep negative bounds inside ``d_s`` (NEO) — False clips them at 0.
        on_infeasible: ``"zero"`` (fail-safe q̇ = 0) or ``"relax"`` (retry with bounds clipped at 0).

    Stateless (a new solver is built each call; no warm start), so deterministic.
    ``gain_pos``/``gain_neg`` are ``q̇_f,j / q̇_r,j`` clipped to [0, 1] in the commanded direction and 1 in the
    other direction (see :func:`~whap_console.core.strategies.passthrough.ratio_gains`).
    """

    name = "qp_damper"

    def __init__(
        self,
        xi: float = 1.0,
        d_s: float | None = None,
        d_influence: float | None = None,
        regularization: float = 0.0,
        allow_repulsion: bool = True,
        on_infeasible: str = "zero",
    ):
        if not xi > 0.0:
            raise ValueError(f"xi must be > 0 [m/s], got {xi!r}")
        if regularization < 0.0:
            raise ValueError(f"regularization must be ≥ 0, got {regularization!r}")
        if on_infeasible not in ("zero", "relax"):
            raise ValueError(f"on_infeasible must be 'zero' or 'relax', got {on_infeasible!r}")
        self.xi = float(xi)
        self.d_s = d_s
        self.d_influence = d_influence
        self.regularization = float(regularization)
        self.allow_repulsion = bool(allow_repulsion)
        self.on_infeasible = on_infeasible
        self._settings = clarabel.DefaultSettings()
        self._settings.verbose = False
        self._p_cache: dict[int, sp.csc_matrix] = {}

    def constraints(self, ctx: ControlContext) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The damper rows: ``(sensor indices (k,), J rows (k, n), bounds (k,) [m/s])``, ``J_rows q̇ ≤ bounds``."""
        d_s = ctx.d_min if self.d_s is None else self.d_s
        d_i = ctx.d_max if self.d_influence is None else self.d_influence
        if not d_i > d_s:
            raise ValueError(f"need d_influence > d_s, got {d_i!r} ≤ {d_s!r}")
        dist = np.asarray(ctx.distance_estimate, dtype=float)
        active = np.flatnonzero(np.asarray(ctx.valid, dtype=bool) & (dist < d_i))
        bounds = self.xi * (dist[active] - d_s) / (d_i - d_s)
        if not self.allow_repulsion:
            bounds = np.maximum(bounds, 0.0)
        return active, np.asarray(ctx.sensor_jacobian, dtype=float)[active], bounds

    def _objective_matrix(self, n: int) -> sp.csc_matrix:
        """``P = (1 + ρ) I`` in CSC (diagonal: its upper triangle is itself, as Clarabel expects). Cached per n —
        a constant, so the strategy's output still depends on ``ctx`` only."""
        P = self._p_cache.get(n)
        if P is None:
            P = sp.csc_matrix(
                (np.full(n, 1.0 + self.regularization), np.arange(n, dtype=np.int32), np.arange(n + 1, dtype=np.int32)),
                shape=(n, n),
            )
            self._p_cache[n] = P
        return P

    def _solve(self, qd_ref, rows, bounds, qd_max):
        """Solve the QP with Clarabel: ``A q̇ + s = b, s ≥ 0`` with ``A = [J_active; I; −I]`` (box rows only for
        finite limits)."""
        n = qd_ref.shape[0]
        box = np.flatnonzero(np.isfinite(qd_max))
        eye = np.eye(n)[box]
        dense = np.vstack([rows, eye, -eye])  # (k + 2 nb, n)
        r = dense.shape[0]
        # Dense → CSC directly (column-major data, every entry stored; the explicit zeros of ±I cost the solver
        # nothing noticeable), ~10× cheaper than scipy.sparse.vstack at this size.
        row_index = np.tile(np.arange(r, dtype=np.int32), n)
        col_start = np.arange(0, r * n + 1, r, dtype=np.int32)
        A = sp.csc_matrix((dense.ravel(order="F"), row_index, col_start), shape=(r, n))
        b = np.concatenate([bounds, qd_max[box], qd_max[box]])
        P = self._objective_matrix(n)
        solver = clarabel.DefaultSolver(P, -qd_ref, A, b, [clarabel.NonnegativeConeT(b.shape[0])], self._settings)
        sol = solver.solve()
        x = np.asarray(sol.x, dtype=float)
        return sol.status, x, int(sol.iterations)

    def __call__(self, ctx: ControlContext) -> StrategyOutput:
        qd_ref = np.asarray(ctx.qd_ref, dtype=float)
        qd_max = np.abs(np.asarray(ctx.qd_max, dtype=float))
        n = qd_ref.shape[0]
        active, rows, bounds = self.constraints(ctx)
        info: dict = {"active_sensors": active, "bounds": bounds}
        if active.size == 0:
            # The QP without damper rows is separable: its solution is q̇_r clipped to the box.
            qd_f = np.clip(qd_ref, -qd_max, qd_max)
            info.update(status="no_active_constraint", solver="skipped", iterations=0)
        elif np.all(rows @ qd_ref <= bounds) and np.all(np.abs(qd_ref) <= qd_max):
            # q̇_r feasible → it is the unique minimiser; exact, whereas the interior point method would
            # return it only to within ~sqrt(gap tolerance) (≈ 1e-5 rad/s) when a bound is exactly active.
            qd_f = qd_ref.copy()
            info.update(status="reference_feasible", solver="skipped", iterations=0)
        else:
            status, x, iters = self._solve(qd_ref, rows, bounds, qd_max)
            info.update(solver="clarabel", status=str(status), iterations=iters)
            if status not in _OK or x.shape != (n,) or not np.all(np.isfinite(x)):
                if self.on_infeasible == "relax" and np.any(bounds < 0.0):
                    status, x, iters2 = self._solve(qd_ref, rows, np.maximum(bounds, 0.0), qd_max)
                    info.update(relaxed=True, relaxed_status=str(status), iterations=iters + iters2)
                if status not in _OK or x.shape != (n,) or not np.all(np.isfinite(x)):
                    x = np.zeros(n)
                    info["fail_safe"] = "solver did not return Solved: commanding zero velocity"
            # Interior-point output sits inside the box up to solver tolerance; make the limit exact.
            qd_f = np.clip(x, -qd_max, qd_max)
        gain_pos, gain_neg = ratio_gains(qd_ref, qd_f)
        return StrategyOutput(qd_filtered=qd_f, gain_pos=gain_pos, gain_neg=gain_neg, info=info)


__all__ = ["QPVelocityDamper"]
